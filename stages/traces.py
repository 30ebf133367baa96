"""``traces.rrd``: the Rerun recording of a run (the writer is ``reports.rerun_traces``; this stage is pure)."""

from __future__ import annotations

import polars as pl

from reports.rerun_traces import build_rrd

from .physics.geometry import EngineGeometry
from .registry import NoParams, stage
from .tables import rows_matching


@stage("traces", kind="table", params=NoParams,
       inputs=("cycles", "blocks", "resonance", "temperatures", "windows", "info", "engine"), outputs=("rrd",), version="1")
def traces(cycles: pl.DataFrame, blocks: pl.DataFrame, resonance: pl.DataFrame, temperatures: pl.DataFrame,
           windows: pl.DataFrame, info: dict, engine: EngineGeometry, params: NoParams) -> dict:
    """``rrd``: per-cycle mass, quality, outliers and temperatures, the kept blocks with their spectrogram, the
    turbine-inlet temperatures with their band, the CAN signals used and the steady windows, and a blueprint."""
    if resonance.height and blocks.height:  # the kept blocks' slices only: not the whole per-cycle table
        resonance = rows_matching(resonance.select("cylinder", "log_time_ns", "f_slices_Hz", "theta_slices_deg"),
                                  blocks.select("cylinder", "log_time_ns"))
    return {"rrd": build_rrd(cycles, blocks, resonance, temperatures, windows, info.get("first_log_time_ns") or 0,
                             engine.volume_m3, recording_id=str(info.get("sha256") or info.get("recording") or "recording"))}
