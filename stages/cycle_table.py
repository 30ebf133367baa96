"""``cycles.parquet``: one row per cylinder and cycle, the columns of the output interface first."""

from __future__ import annotations

import polars as pl

from .registry import NoParams, stage

CONTRACT_COLUMNS = ["cylinder", "cycle", "t_s", "speed_rpm", "imep_bar", "pmax_bar", "mass_raw_kg", "quality", "outlier",
                    "mass_kg", "t_cyl_evo_K", "k1", "k2", "t_exh_cyl_K", "mass_sensor_kg",
                    # added with recording contract 1.1 (those that this version computes)
                    "mode", "invalid_reason", "mass_bracket_lo_kg", "mass_bracket_hi_kg", "mass_u_kg", "mass_residual_kg",
                    "mass_ref_kg", "egr_fraction"]


@stage("cycle_table", kind="rows", params=NoParams,
       inputs=("cycles", "mass", "filtered", "temperatures", "sensor", "speed_density", "residual", "egr"),
       outputs=("cycles",), version="2")
def cycle_table(cycles: pl.DataFrame, mass: pl.DataFrame, filtered: pl.DataFrame, temperatures: pl.DataFrame,
                sensor: pl.DataFrame, speed_density: pl.DataFrame, residual: pl.DataFrame, egr: pl.DataFrame,
                params: NoParams) -> dict:
    """Join the per-cycle results; interface columns in order, then every extra column."""
    key = ["cylinder", "cycle"]
    table = cycles.join(mass.drop("t_s"), on=key, how="left", maintain_order="left")
    for other in (filtered, temperatures, sensor, speed_density, residual, egr):
        table = table.join(other, on=key, how="left", maintain_order="left")
    table = table.sort(key, maintain_order=True)
    extras = [c for c in table.columns if c not in CONTRACT_COLUMNS]
    return {"cycles": table.select(CONTRACT_COLUMNS + extras)}
