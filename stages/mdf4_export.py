"""``results.mf4`` (``resotherm run --export mdf4``): the results for MDF tools (the writer is ``resotherm.reports.mdf4``)."""

from __future__ import annotations

import polars as pl

from resotherm.reports.mdf4 import build_mdf4

from .registry import NoParams, stage


@stage("mdf4_export", kind="table", params=NoParams, inputs=("cycles", "temperatures", "info"), outputs=("mf4",), version="1")
def mdf4_export(cycles: pl.DataFrame, temperatures: pl.DataFrame, info: dict, params: NoParams) -> dict:
    """``mf4``: per-cylinder channel groups of the per-cycle results and one of the time series, with units."""
    return {"mf4": build_mdf4(cycles, temperatures, str(info.get("recording") or "recording"))}
