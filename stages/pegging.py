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


@stage("pegging", kind="table", params=PeggingParams, inputs=("cycles", "can", "info"), outputs=("cycles",), version="1")
def pegging(cycles: pl.DataFrame, can: dict, info: dict, params: PeggingParams) -> dict:
    """Adds ``offset_bar``, ``pegging`` (intake / polytropic), ``p_int_bar``, ``pmax_bar``; numbers the
    cycles from 0 per cylinder in time order and gives ``t_s`` from the recording's first message."""
    cycles = cycles.sort(["cylinder", "log_time_ns"])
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
        pl.int_range(pl.len()).over("cylinder").alias("cycle"),
        pl.Series("t_s", t_s),
        pl.Series("offset_bar", offset),
        pl.lit(method).alias("pegging"),
        pl.Series("p_int_bar", p_int),
        (pl.col("pmax_raw_bar") - pl.Series(offset)).alias("pmax_bar"),
    )
    first = ["cylinder", "cycle", "t_s", "speed_rpm", "imep_bar", "pmax_bar", "pmax_angle_deg", "offset_bar", "pegging"]
    return {"cycles": table.select(first + [c for c in table.columns if c not in first])}
