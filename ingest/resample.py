"""CAN signals onto the pressure blocks' time stamps (each block's mean time)."""

from __future__ import annotations

import numpy as np
import polars as pl


def sample_at(t_s: np.ndarray, values: np.ndarray, at_s: np.ndarray, how: str = "hold") -> np.ndarray:
    """Values of a signal sampled at ``t_s``, taken at the times ``at_s``.

    ``how="hold"``: the last value at or before each time (what an ECU would have seen);
    ``how="linear"``: linear interpolation. Outside the signal's span the first/last value
    is held; NaN where the signal has no sample at all. Times that go backwards (a clock
    step) are sorted first, which is exact away from the step.
    """
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(values, dtype=float)
    at = np.asarray(at_s, dtype=float)
    if t.size == 0:
        return np.full(at.shape, np.nan)
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
    if how == "linear":
        return np.interp(at, t, v)
    if how != "hold":
        raise ValueError(f"unknown resampling {how!r}: hold or linear")
    idx = np.searchsorted(t, at, side="right") - 1
    return v[np.clip(idx, 0, t.size - 1)]


def signals_at(table: pl.DataFrame, at_s: np.ndarray, how: str = "hold") -> dict[str, np.ndarray]:
    """Every signal column of a decoded CAN table (see ``Recording.can_tables``) at ``at_s``."""
    t = table["t_s"].to_numpy()
    return {c: sample_at(t, table[c].to_numpy(), at_s, how) for c in table.columns if c != "t_s"}
