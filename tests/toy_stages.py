"""Toy stages for the runner's tests (registered when this module is imported)."""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from resotherm.stages.registry import Params, stage


class CountParams(Params):
    threshold_bar: float = Field(0.0, description="samples above this count")


@stage("toy_count", kind="cycle", params=CountParams, inputs=("batch",), outputs=("counts",), version="1")
def toy_count(batch, params: CountParams) -> dict:
    return {"cylinder": np.full(len(batch), batch.cylinder), "above": (batch.samples > params.threshold_bar).sum(axis=1)}


class ScaleParams(Params):
    scale: float = Field(1.0, gt=0.0, le=100.0)


@stage("toy_sum", kind="table", params=ScaleParams, inputs=("counts",), outputs=("total", "spare"), version="1")
def toy_sum(counts: pl.DataFrame, params: ScaleParams) -> dict:
    total = counts.group_by("cylinder").agg((pl.col("above").sum() * params.scale).alias("total")).sort("cylinder")
    return {"total": total, "spare": {"rows": counts.height}}


class NoParams(Params):
    pass


@stage("toy_double", kind="table", params=NoParams, inputs=("total",), outputs=("doubled",), version="1")
def toy_double(total: pl.DataFrame, params: NoParams) -> dict:
    return {"doubled": total.with_columns((pl.col("total") * 2).alias("doubled"))}


@stage("toy_windows", kind="table", params=NoParams, inputs=("automation", "info"), outputs=("windows",), version="1")
def toy_windows(automation: pl.DataFrame, info: dict, params: NoParams) -> dict:
    return {"windows": automation.with_columns(pl.lit(info["first_log_time_ns"]).alias("origin_ns"))}


def worker_probe(batch, params) -> dict:
    """Run in a cycle worker: its parent's pid and the CPU seconds the worker process has used so far."""
    import os
    import time

    return {"parent": np.array([os.getppid()]), "cpu_s": np.array([time.process_time()]), "n": np.array([len(batch)])}


class LinkedParams(Params):
    summed: ScaleParams = Field(default_factory=ScaleParams, description="the toy_sum stage's parameters (linked)")


@stage("toy_linked", kind="table", params=LinkedParams, inputs=("total",), outputs=("scaled",), version="1",
       params_from={"summed": "toy_sum"})
def toy_linked(total: pl.DataFrame, params: LinkedParams) -> dict:
    return {"scaled": total.with_columns((pl.col("total") / params.summed.scale).alias("scaled"))}
