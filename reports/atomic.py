"""Atomic file replacement: a reader sees the old file or the new one, never half of one.

One place for every output the batch rewrites in place (``index.html``, ``trends.html``, ``plotly.min.js``, the
catalogue's tables): the content goes to a hidden ``.NAME.PID.partial`` beside the target, is flushed to disk, and
``os.replace`` swaps it in (atomic on POSIX within one file system). A crash leaves at most a hidden partial file.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def write_atomic(path: str | os.PathLike, content: str | bytes | Callable[[Path], None]) -> Path:
    """Replace ``path`` by ``content``: text (UTF-8), bytes, or a function that writes the file it is given."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        if callable(content):
            content(tmp)
        else:
            tmp.write_bytes(content.encode("utf-8") if isinstance(content, str) else content)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
