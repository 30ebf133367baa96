"""``temperatures.parquet``: the turbine-inlet temperatures on the time grid, the interface's columns first."""

from __future__ import annotations

import polars as pl

from .registry import NoParams, stage

CONTRACT_COLUMNS = ["t_s", "t_turbine_model_K", "t_turbine_sensor_model_K", "t_turbine_lut_K", "t_turbine_measured_K",
                    "mdot_exh_kg_s"]


@stage("turbine_table", kind="table", params=NoParams, inputs=("series", "model", "lut"), outputs=("temperatures",),
       version="1")
def turbine_table(series: pl.DataFrame, model: pl.DataFrame, lut: pl.DataFrame, params: NoParams) -> dict:
    """Join the exhaust inputs, the thermal model and the look-up table on ``t_s``; every extra column after."""
    if series.height == 0:
        return {"temperatures": pl.DataFrame(schema={c: pl.Float64 for c in CONTRACT_COLUMNS})}
    table = series.join(model, on="t_s", how="left").join(lut, on="t_s", how="left")
    extras = [c for c in table.columns if c not in CONTRACT_COLUMNS]
    return {"temperatures": table.select(CONTRACT_COLUMNS + extras)}
