"""The error tables: each steady window measured against the model and the look-up table (first paper,
Table 3), and the transient criteria of the whole recording (second paper: IAE, ISE, correlation).

A window's temperatures are means over the ``/automation/point`` window. The model is compared as
the thermocouple would see it (eq. 13) and so is the table, so that a point that has not fully
settled is judged like for like; errors are signed, in percent of the measured temperature in
kelvin. Totals by kind and cluster are laid out as the paper's Table 3.
"""

from __future__ import annotations

import polars as pl

from .physics.thermal import criteria
from .registry import NoParams, stage

KINDS = ("nominal", "SOI", "EGR", "p_int", "p_rail")
CONTRACT_COLUMNS = ["point_id", "kind", "cluster", "speed_rpm", "bmep_bar", "measured_K", "model_K", "lut_K",
                    "err_model_pct", "err_lut_pct"]
MEANS = {"measured_K": "t_turbine_measured_K", "model_K": "t_turbine_sensor_model_K", "lut_K": "t_turbine_lut_sensor_K",
         "lut_adapted_K": "t_turbine_lut_adapted_sensor_K", "model_gas_K": "t_turbine_model_K", "t_exp_K": "t_exp_K",
         "mdot_exh_kg_s": "mdot_exh_kg_s", "model_u_K": "t_turbine_model_u_K"}


def _mean_abs(x: pl.Series) -> float | None:
    x = x.drop_nulls().drop_nans()
    return float(x.abs().mean()) if x.len() else None


def _max_abs(x: pl.Series) -> float | None:
    x = x.drop_nulls().drop_nans()
    return float(x.abs().max()) if x.len() else None


def table3(points: pl.DataFrame) -> dict:
    """Mean |relative error| (%) by kind and in all, for the model, the table and the adapted table; counts."""
    out = {"columns": [*KINDS, "all"], "count": {}}
    for name, col in (("model", "err_model_pct"), ("lut", "err_lut_pct"), ("lut_adapted", "err_lut_adapted_pct")):
        row = {k: _mean_abs(points.filter(pl.col("kind") == k)[col]) for k in KINDS}
        row["all"] = _mean_abs(points[col])
        out[name] = row
    out["count"] = {k: int((points["kind"] == k).sum()) for k in KINDS} | {"all": points.height}
    return out


@stage("points", kind="table", params=NoParams, inputs=("temperatures", "windows"), outputs=("points", "errors"), version="2")
def points(temperatures: pl.DataFrame, windows: pl.DataFrame, params: NoParams) -> dict:
    """``points``: one row per steady window (the interface's columns, then the adapted table, the gas
    temperature, T_exp, m_dot and the samples averaged); ``errors``: Table 3, per cluster, and the criteria."""
    cols = [c for c in MEANS.values() if c in temperatures.columns]
    if windows.height and temperatures.height:
        joined = temperatures.select("t_s", *cols).join_where(
            windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"), pl.col("t_s") <= pl.col("t_end_s"))
        means = joined.group_by("point_id").agg(*(pl.col(src).mean().alias(dst) for dst, src in MEANS.items() if src in cols),
                                                pl.len().alias("samples"))
    else:
        means = pl.DataFrame(schema={"point_id": pl.String, "samples": pl.UInt32})
    keep = [c for c in ("point_id", "kind", "cluster", "speed_rpm", "bmep_bar", "t_start_s", "t_end_s") if c in windows.columns]
    table = windows.select(keep).join(means, on="point_id", how="left") if windows.height else pl.DataFrame(
        schema={"point_id": pl.String, "kind": pl.String, "cluster": pl.Int64, "speed_rpm": pl.Float64, "bmep_bar": pl.Float64})
    for dst in MEANS:
        if dst not in table.columns:
            table = table.with_columns(pl.lit(None, dtype=pl.Float64).alias(dst))
    for c in ("kind", "cluster", "speed_rpm", "bmep_bar"):
        if c not in table.columns:
            table = table.with_columns(pl.lit(None).alias(c))
    pct = lambda col: (100.0 * (pl.col(col) - pl.col("measured_K")) / pl.col("measured_K"))  # noqa: E731
    table = table.with_columns(pct("model_K").alias("err_model_pct"), pct("lut_K").alias("err_lut_pct"),
                               pct("lut_adapted_K").alias("err_lut_adapted_pct"),
                               (pl.col("model_K") - pl.col("measured_K")).alias("err_model_K"),
                               (pl.col("lut_K") - pl.col("measured_K")).alias("err_lut_K"))
    table = table.select(CONTRACT_COLUMNS + [c for c in table.columns if c not in CONTRACT_COLUMNS])
    clusters = {}
    for c in sorted({v for v in table["cluster"].to_list() if v is not None}) if table.height else []:
        sub = table.filter(pl.col("cluster") == c)
        clusters[str(c)] = {"model": _mean_abs(sub["err_model_pct"]), "lut": _mean_abs(sub["err_lut_pct"]), "count": sub.height}
    t = temperatures
    has = lambda c: c in t.columns and t[c].null_count() < t.height  # noqa: E731
    series = lambda a, b: criteria(t["t_s"].to_numpy(), t[a].to_numpy().astype(float), t[b].to_numpy().astype(float)) \
        if has(a) and has(b) else criteria([], [], [])  # noqa: E731
    errors = {
        "table3": table3(table) if table.height else None,
        "mean_abs_err_model_pct": _mean_abs(table["err_model_pct"]), "max_abs_err_model_pct": _max_abs(table["err_model_pct"]),
        "mean_abs_err_lut_pct": _mean_abs(table["err_lut_pct"]), "max_abs_err_lut_pct": _max_abs(table["err_lut_pct"]),
        "clusters": clusters,
        "points_mae_model_K": _mean_abs(table["err_model_K"]) if table.height else None,
        "points_max_abs_err_model_K": _max_abs(table["err_model_K"]) if table.height else None,
        "points_mae_lut_K": _mean_abs(table["err_lut_K"]) if table.height else None,
        "model": series("t_turbine_measured_K", "t_turbine_sensor_model_K"),
        "lut": series("t_turbine_measured_K", "t_turbine_lut_sensor_K"),
        "lut_adapted": series("t_turbine_measured_K", "t_turbine_lut_adapted_sensor_K"),
        "ekf": series("t_turbine_measured_K", "t_turbine_sensor_model_ekf_K") if has("t_turbine_sensor_model_ekf_K") else None,
        "relative_mean_abs_err_model_pct": None,
    }
    if has("t_turbine_measured_K") and has("t_turbine_sensor_model_K"):
        e = (t["t_turbine_sensor_model_K"] - t["t_turbine_measured_K"]) / t["t_turbine_measured_K"] * 100.0
        errors["relative_mean_abs_err_model_pct"] = _mean_abs(e)
    return {"points": table, "errors": errors}
