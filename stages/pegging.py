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

from ingest.resample import sample_at

from .registry import Params, stage

INTAKE_TABLE, INTAKE_COLUMN = "ECU_AirPath", "IntakePressure_kPa"


class PeggingParams(Params):
    reference: Literal["auto", "intake", "polytropic"] = "auto"


@stage("pegging", kind="table", params=PeggingParams, inputs=("cycles", "can", "info"), outputs=("cycles",), version="1")
def pegging(cycles: pl.DataFrame, can: dict, info: dict, params: PeggingParams) -> dict:
    """Adds ``offset_bar``, ``pegging`` (intake / polytropic), ``p_int_bar``, ``pmax_bar``; numbers the
    cycles from 0 per cylinder in time order and gives ``t_s`` from the recording's first message."""
    cycles = cycles.sort(["cylinder", "log_time_ns"])
    intake = can.get(INTAKE_TABLE) if can else None
    has_intake = intake is not None and intake.height > 0
    if params.reference == "intake" and not has_intake:
        raise ValueError("reference 'intake' needs CAN intake pressure, and this recording has none")
    use_intake = has_intake and params.reference in ("auto", "intake")
    t_bdc = (cycles["bdc_time_ns"].to_numpy() - info["first_log_time_ns"]) * 1e-9
    if use_intake:
        p_int = sample_at(intake["t_s"].to_numpy(), intake[INTAKE_COLUMN].to_numpy() * 1e-2, t_bdc)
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
