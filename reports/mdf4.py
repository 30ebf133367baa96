"""``results.mf4``: the per-cycle and time-series results as ASAM MDF 4 (asammdf), for AVL Concerto, ETAS and
Vector users. One channel group per cylinder (its cycles on the time of each block) and one for the
time grid of ``temperatures.parquet``; channel names carry the cylinder, units come from the column
names' unit suffixes."""

from __future__ import annotations

import importlib
import io
from collections.abc import Sequence

import numpy as np
import polars as pl

UNITS = (("_kg_s", "kg/s"), ("_kg_m3", "kg/m^3"), ("_kg", "kg"), ("_K", "K"), ("_bar", "bar"), ("_rpm", "rpm"),
         ("_Hz", "Hz"), ("_Pa", "Pa"), ("_pct", "%"), ("_deg", "deg"), ("_s", "s"))
LIBRARY = "asammdf"  # optional, the extra resotherm[mdf4]: `resotherm run --export mdf4` checks for it before any work
NOT_INSTALLED = f"{LIBRARY}, which is not installed: pip install 'resotherm[mdf4]' (or pip install -e '.[mdf4]' from a checkout)"


def unit_of(name: str) -> str:
    return next((u for suffix, u in UNITS if name.endswith(suffix)), "")


def _asammdf():
    """asammdf, an optional dependency: without it the MDF4 export says which extra brings it."""
    try:
        return importlib.import_module(LIBRARY)
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(f"the MDF4 export needs {NOT_INSTALLED}") from exc


def _signals(table: pl.DataFrame, columns, t: np.ndarray, suffix: str = ""):
    Signal = _asammdf().Signal

    out = []
    for col in columns:
        if col not in table.columns or not table[col].dtype.is_numeric() and table[col].dtype != pl.Boolean:
            continue
        values = table[col].cast(pl.Float64).fill_null(np.nan).to_numpy()
        out.append(Signal(values, t, name=f"{col}{suffix}", unit=unit_of(col), comment=f"resotherm {col}"))
    return out


def build_mdf4(cycles: pl.DataFrame, temperatures: pl.DataFrame, recording: str, cycle_channels: Sequence[str]) -> bytes:
    """The MDF 4.10 file as bytes: per cylinder the numeric and boolean ``cycle_channels`` of ``cycles`` (others are
    left out), and every column of ``temperatures``."""
    MDF = _asammdf().MDF

    mdf = MDF(version="4.10")
    for c in sorted(set(cycles["cylinder"].to_list())) if cycles.height else []:
        mine = cycles.filter(pl.col("cylinder") == c).sort("t_s")
        signals = _signals(mine, cycle_channels, mine["t_s"].to_numpy(), f"_cyl{c}")
        if signals:
            mdf.append(signals, comment=f"{recording}: cylinder {c}, one sample per engine cycle", common_timebase=True)
    if temperatures.height:
        cols = [c for c in temperatures.columns if c != "t_s"]
        signals = _signals(temperatures, cols, temperatures["t_s"].to_numpy())
        if signals:
            mdf.append(signals, comment=f"{recording}: time series (temperatures.parquet)", common_timebase=True)
    buffer = io.BytesIO()
    mdf.save(buffer)
    return buffer.getvalue()
