"""A content-addressed cache of stage outputs, safe to share between runs.

An entry lives in ``<root>/<key[:2]>/<key>/``: one file per output (polars tables as
Parquet, a cycle stage's spilled table as its Arrow IPC file, memory-mapped when read back,
dicts of tables as a folder of Parquet files, everything else as JSON) and an
``entry.json`` that lists them. It is written in a temporary folder beside it and renamed
into place, so a reader sees a whole entry or none, whatever is killed when; two runs that
compute the same entry keep the first. The key is a hash of the stage's name, version and
source, its parameters and its inputs' keys (see ``runner.execute``). Clear it by deleting
the folder (``resotherm run --cache DIR``; default ``$RESOTHERM_CACHE`` or ``~/.cache/resotherm``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import polars as pl

from stages.registry import FileOutput

from .spill import ArrowFile, StoredFile, TableParts, read_parts

ENTRY = "entry.json"


def default_root() -> Path:
    env = os.environ.get("RESOTHERM_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "resotherm"


def make_key(*parts: Any) -> str:
    """sha256 of the parts' canonical JSON."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str, separators=(",", ":")).encode()).hexdigest()


class Cache:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def _dir(self, key: str) -> Path:
        return self.root / key[:2] / key

    def has(self, key: str) -> bool:
        return (self._dir(key) / ENTRY).is_file()

    def get(self, key: str) -> dict[str, Any] | None:
        """The outputs stored under ``key``, or None (a damaged entry counts as absent and is removed)."""
        folder = self._dir(key)
        try:
            text = (folder / ENTRY).read_text()
        except FileNotFoundError:  # no entry
            self.misses += 1
            return None
        except OSError:
            text = ""
        try:  # from here anything missing or unreadable is a damaged entry: removed, so that it is stored again
            entry = json.loads(text)
            out = {}
            for name, kind in entry["outputs"].items():
                if kind == "table":
                    out[name] = pl.read_parquet(folder / f"{name}.parquet")
                elif kind == "arrow":
                    out[name] = ArrowFile(folder / f"{name}.arrow")
                    out[name].check()  # reads the footer: a damaged file is a miss here, not a failure later
                elif kind == "bytes":
                    out[name] = (folder / f"{name}.bin").read_bytes()
                elif kind == "file":
                    if not (folder / f"{name}.bin").is_file():
                        raise ValueError(f"{name}.bin is missing")  # damaged: removed below
                    out[name] = StoredFile(folder / f"{name}.bin")
                elif kind == "parts":
                    files = sorted((folder / name).glob("*.parquet"))
                    if len(files) != entry["parts"][name]:
                        raise ValueError(f"{name}: {len(files)} parts of {entry['parts'][name]}")
                    out[name] = read_parts(files)
                elif kind == "tables":
                    sub = folder / name
                    out[name] = {p.stem: pl.read_parquet(p) for p in sorted(sub.glob("*.parquet"))}
                else:
                    out[name] = json.loads((folder / f"{name}.json").read_text())
        except (OSError, ValueError, KeyError, pl.exceptions.PolarsError):
            shutil.rmtree(folder, ignore_errors=True)
            self.misses += 1
            return None
        self.hits += 1
        return out

    def put(self, key: str, outputs: dict[str, Any]) -> None:
        folder = self._dir(key)
        if folder.exists():
            return
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key[:12]}.", suffix=".partial", dir=folder.parent))
        try:
            kinds, parts = {}, {}
            for name, value in outputs.items():
                if isinstance(value, ArrowFile):  # a spilled cycle table: copied, never read into memory
                    shutil.copyfile(value.path, tmp / f"{name}.arrow")
                    kinds[name] = "arrow"
                elif isinstance(value, pl.DataFrame):
                    value.write_parquet(tmp / f"{name}.parquet")
                    kinds[name] = "table"
                elif isinstance(value, bytes):
                    (tmp / f"{name}.bin").write_bytes(value)
                    kinds[name] = "bytes"
                elif isinstance(value, TableParts):  # a rows stage's table, chunk by chunk
                    (tmp / name).mkdir()
                    for part in value.files():
                        shutil.copyfile(part, tmp / name / part.name)
                    kinds[name] = "parts"
                    parts[name] = value.count
                elif isinstance(value, FileOutput):  # built once, into the cache; the output copies it
                    value.write(tmp / f"{name}.bin")
                    kinds[name] = "file"
                elif isinstance(value, dict) and value and all(isinstance(v, pl.DataFrame) for v in value.values()):
                    (tmp / name).mkdir()
                    for sub, table in value.items():
                        table.write_parquet(tmp / name / f"{sub}.parquet")
                    kinds[name] = "tables"
                else:
                    (tmp / f"{name}.json").write_text(json.dumps(value, default=_json))
                    kinds[name] = "json"
            (tmp / ENTRY).write_text(json.dumps({"outputs": kinds, "parts": parts}))
            for path in tmp.rglob("*"):
                if path.is_file():
                    with open(path, "rb") as f:
                        os.fsync(f.fileno())
            try:
                os.rename(tmp, folder)
            except OSError:  # another run stored the same entry first
                shutil.rmtree(tmp, ignore_errors=True)
            for name, value in outputs.items():
                if isinstance(value, FileOutput):
                    value.write_done(folder / f"{name}.bin")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def _json(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot store {type(o).__name__} in the cache")
