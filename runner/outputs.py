"""Output folders that appear atomically, and the lock that keeps two runs off one folder.

A recording's outputs are written into a temporary folder beside ``DIR/<stem>`` and then
exchanged with it in one step (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two
renames), so a reader sees the previous complete set or the new complete set. A failed
recording keeps its previous good set and gets an ``error.txt`` beside it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import os
import re
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


class LockBusy(Exception):
    pass


def safe_stem(path: str | os.PathLike) -> str:
    """An output folder name from a recording's stem: letters, digits, ``._-`` only, never ``..``."""
    stem = Path(path).name
    for suffix in (".mcap",):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "recording"
    return stem[:120]


def _exchange(a: Path, b: Path) -> bool:
    fn = getattr(_libc, "renameat2", None)
    if fn is None:
        return False
    res = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if res == 0:
        return True
    if ctypes.get_errno() in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()), str(a))


def publish(tmp: Path, final: Path) -> None:
    """Make the finished folder ``tmp`` the folder ``final`` in one step."""
    if final.exists():
        if _exchange(tmp, final):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old set
            return
        old = final.with_name(f".{final.name}.old-{os.getpid()}-{time.monotonic_ns()}")
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)


def new_folder(out_root: Path, stem: str) -> Path:
    """A private temporary folder beside the output (given the usual permissions: mkdtemp makes 0700)."""
    out_root.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=f".{stem}~", suffix=".partial", dir=out_root))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(folder, 0o777 & ~umask)
    return folder


def fsync_tree(folder: Path) -> None:
    for path in folder.rglob("*"):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())


def sweep_partials(out_root: Path, stem: str) -> None:
    """Remove the temporary folders a killed run of ``stem`` left (call under that stem's lock).

    ``~`` never occurs in a stem, so another stem's folders never match."""
    for p in out_root.glob(f".{stem}~*.partial"):
        shutil.rmtree(p, ignore_errors=True)
    for p in out_root.glob(f".{stem}.old-*"):
        shutil.rmtree(p, ignore_errors=True)


@contextmanager
def lock(out_root: Path, stem: str, wait: bool):
    """An exclusive lock on ``out_root/<stem>`` (a lock file under ``out_root/.locks``).

    The kernel drops the lock when its process dies, so a killed run leaves no stale lock.
    """
    folder = out_root / ".locks"
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / f"{stem}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another run"
            raise LockBusy(f"{out_root / stem} is being written by {holder}; rerun with --wait to wait for it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}".encode(), 0)
        yield
    finally:
        os.close(fd)
