"""``results.mf4`` (``resotherm run --export mdf4``): the results for MDF tools (the writer is ``resotherm.reports.mdf4``)."""

from __future__ import annotations

import polars as pl

from resotherm.reports.mdf4 import LIBRARY, build_mdf4

from .cycle_table import CONTRACT_COLUMNS
from .registry import NoParams, stage

# the interface's per-cycle columns (the time is the channels' time base), then the uncertainty and the line the
# outlet temperature and the mass rest on
CHANNELS = (*(c for c in CONTRACT_COLUMNS if c not in ("cylinder", "t_s")), "t_exh_cyl_u_K", "line_Hz", "excitation_ratio")


@stage("mdf4_export", kind="table", params=NoParams, inputs=("cycles", "temperatures", "info"), outputs=("mf4",), version="2",
       imports=(LIBRARY,))
def mdf4_export(cycles: pl.DataFrame, temperatures: pl.DataFrame, info: dict, params: NoParams) -> dict:
    """``mf4``: per-cylinder channel groups of the per-cycle results (:data:`CHANNELS`, the strings left out) and one
    of the time series, with units."""
    return {"mf4": build_mdf4(cycles, temperatures, str(info.get("recording") or "recording"), CHANNELS)}
