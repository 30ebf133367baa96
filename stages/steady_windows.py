"""The recording's steady windows and metadata, handed on as outputs (for calibration and points)."""

from __future__ import annotations

import polars as pl

from .registry import NoParams, stage


@stage("steady_windows", kind="table", params=NoParams, inputs=("automation", "metadata", "info"),
       outputs=("windows", "recording"), version="1")
def steady_windows(automation: pl.DataFrame, metadata: dict, info: dict, params: NoParams) -> dict:
    """``windows``: the paired /automation/point windows; ``recording``: metadata, time origin and problems."""
    return {"windows": automation,
            "recording": {"metadata": metadata, "first_log_time_ns": info.get("first_log_time_ns"),
                          "problems": info.get("problems", []), "quality": info.get("quality", {})}}
