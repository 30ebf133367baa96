"""Strict JSON for every JSON output: NaN and infinities become null, nothing falls back to a Python repr.

``json.dumps`` writes ``NaN`` and ``Infinity`` by default, which ``JSON.parse`` and every strict parser
reject; :func:`dumps` converts first (:func:`clean`) and then serialises with ``allow_nan=False``, so a
value that slipped through fails loudly here rather than in a user's notebook.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from pathlib import PurePath
from typing import Any


def clean(value: Any) -> Any:
    """``value`` as plain JSON types: non-finite floats as None, NumPy scalars and arrays as Python numbers and
    lists, tuples and sets as lists, paths as strings, dates and times as ISO 8601, mapping keys as strings."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {_key(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return [clean(v) for v in sorted(value, key=str)]
    if isinstance(value, (PurePath, os.PathLike)):
        return os.fspath(value)
    if isinstance(value, (_dt.datetime, _dt.date, _dt.time)):
        return value.isoformat()
    if isinstance(value, _dt.timedelta):
        return value.total_seconds()
    item = getattr(value, "item", None)  # NumPy scalars (and 0-d arrays)
    tolist = getattr(value, "tolist", None)  # NumPy arrays, polars / pandas series
    if callable(tolist):
        return clean(tolist())
    if callable(item):
        return clean(item())
    if hasattr(value, "model_dump"):  # pydantic models
        return clean(value.model_dump(mode="json"))
    return str(value)


def _key(k: Any) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, float) and not math.isfinite(k):
        return "null"
    if isinstance(k, (bool, int, float)) or k is None:
        return json.dumps(k)
    return str(clean(k))


def dumps(value: Any, **kwargs) -> str:
    """Strict JSON text of ``value`` (``json.dumps`` keywords such as ``indent`` pass through)."""
    return json.dumps(clean(value), allow_nan=False, **kwargs)


def _reject(name: str):
    raise ValueError(f"not strict JSON: {name}")


def loads_strict(text: str) -> Any:
    """Parse JSON, refusing ``NaN``, ``Infinity`` and ``-Infinity`` (what a browser's ``JSON.parse`` does)."""
    return json.loads(text, parse_constant=_reject)
