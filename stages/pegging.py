"""Pegging: the absolute pressure reference of each block, and the cycle table it completes.

With CAN, the in-cylinder pressure at intake BDC equals the intake manifold pressure (the
valves are open and the flow slow): offset = p_raw(BDC) - p_int(t_BDC). Without CAN, the
compression polytrope from ``cycle_metrics``. ``reference: auto`` takes the first when the
recording has intake pressure, the second otherwise, and the table says which was used.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import polars as pl

from .registry import Params, stage
from .tables import INTAKE_PRESSURE_KPA, signal_at


class PeggingParams(Params):
    reference: Literal["auto", "intake", "polytropic"] = "auto"


@stage("pegging", kind="rows", params=PeggingParams, inputs=("cycles", "can", "info"), outputs=("cycles",), version="2")
def pegging(cycles: pl.DataFrame, can: dict, info: dict, params: PeggingParams, state: dict | None = None) -> dict:
    """Adds ``offset_bar``, ``pegging`` (intake / polytropic), ``p_int_bar``, ``pmax_bar``; numbers the
    cycles from 0 per cylinder in time order (``state`` counts them across chunks) and gives ``t_s`` from the
    recording's first message."""
    state = {} if state is None else state  # None: the whole recording in one call
    cycles = cycles.sort(["cylinder", "log_time_ns"], maintain_order=True)
    cylinders = cycles["cylinder"].to_numpy()
    ids, where = np.unique(cylinders, return_inverse=True)
    before = np.array([state.get(int(c), 0) for c in ids], dtype=np.int64)[where]  # numbered in earlier chunks
    t_bdc = (cycles["bdc_time_ns"].to_numpy() - info["first_log_time_ns"]) * 1e-9
    p_int_kPa = signal_at(can, INTAKE_PRESSURE_KPA, t_bdc)
    if params.reference == "intake" and p_int_kPa is None:
        raise ValueError("reference 'intake' needs CAN intake pressure, and this recording has none")
    if p_int_kPa is not None and params.reference in ("auto", "intake"):
        p_int = p_int_kPa * 1e-2
        offset = cycles["p_bdc_raw_bar"].to_numpy() - p_int
        method = "intake"
    else:
        p_int = np.full(cycles.height, np.nan)
        offset = cycles["offset_polytropic_bar"].to_numpy()
        method = "polytropic"
    t_s = (cycles["log_time_ns"].to_numpy() - info["first_log_time_ns"]) * 1e-9
    table = cycles.with_columns(
        (pl.int_range(pl.len()).over("cylinder") + pl.Series(before)).alias("cycle"),
        pl.Series("t_s", t_s),
        pl.Series("offset_bar", offset),
        pl.lit(method).alias("pegging"),
        pl.Series("p_int_bar", p_int),
        (pl.col("pmax_raw_bar") - pl.Series(offset)).alias("pmax_bar"),
    )
    for c, n in zip(*np.unique(cylinders, return_counts=True)):
        state[int(c)] = state.get(int(c), 0) + int(n)
    first = ["cylinder", "cycle", "t_s", "speed_rpm", "imep_bar", "pmax_bar", "pmax_angle_deg", "offset_bar", "pegging"]
    return {"cycles": table.select(first + [c for c in table.columns if c not in first])}
