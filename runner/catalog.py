"""``RESULTS/catalog/``: every processed recording's figures and steady points, across nights, as open Parquet.

Two tables, one file per recording in each (written atomically, replaced when the recording is
processed again): ``recordings/<stem>.parquet`` (one row: the recording's identity, status, provenance
and every scalar of ``summary.json``) and ``points/<stem>.parquet`` (every row of ``points.parquet``
with the recording key and ``started_at``). Files of one schema version share one schema, so a
plain ``pl.scan_parquet("RESULTS/catalog/recordings/*.parquet")`` or DuckDB's
``select ... from 'RESULTS/catalog/points/*.parquet'`` reads them; ``read_catalog`` (and DuckDB's
``union_by_name = true``) also reads a catalogue that mixes versions, missing columns as null.

The health checks look across nights: a turbine-inlet thermocouple whose residual to the model
shifts or drifts (the night it started), a calibration older than its age limit or whose residuals
grew beyond its fit, a cell whose valid-cycle share dropped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import polars as pl

from resotherm.reports.atomic import write_atomic

SCHEMA_VERSION = 1
RECORDING_SCHEMA = {
    "schema_version": pl.Int64, "recording": pl.String, "content_sha256": pl.String, "test_id": pl.String,
    "test_type": pl.String, "egr_mode": pl.String, "cell_id": pl.String, "engine_id": pl.String, "started_at": pl.Datetime("us", "UTC"),
    "night": pl.Date, "status": pl.String, "reason": pl.String, "processed_at": pl.Datetime("us", "UTC"), "tool_version": pl.String,
    "pipeline_hash": pl.String, "calibration_id": pl.String, "calibration_created_at": pl.Datetime("us", "UTC"),
    "thermal_fit_residual_K": pl.Float64,
    # summary.json
    "cycles": pl.Int64, "valid_share": pl.Float64, "outlier_share": pl.Float64, "can_gaps": pl.Int64,
    "mean_abs_err_model_pct": pl.Float64, "max_abs_err_model_pct": pl.Float64, "mean_abs_err_lut_pct": pl.Float64,
    "max_abs_err_lut_pct": pl.Float64, "mae_model_K": pl.Float64, "iae_K_s": pl.Float64, "ise_K2_s": pl.Float64,
    "correlation": pl.Float64, "calibrated": pl.Boolean, "thermal_calibrated": pl.Boolean, "k_b": pl.Float64,
    "problems": pl.Int64, "can": pl.Boolean, "mass_kg_median": pl.Float64, "points": pl.Int64,
    "points_mae_model_K": pl.Float64, "points_max_abs_err_model_K": pl.Float64, "points_mae_lut_K": pl.Float64,
    "mean_rel_err_model_series_pct": pl.Float64, "mae_lut_K": pl.Float64, "mae_lut_adapted_K": pl.Float64,
    "thermocouple_status": pl.String, "thermocouple_onset_s": pl.Float64, "thermocouple_rate_K_per_s": pl.Float64,
    "thermocouple_residual_mean_K": pl.Float64, "thermocouple_residual_std_K": pl.Float64, "thermocouple_model_calibrated": pl.Boolean,
}
POINT_SCHEMA = {
    "schema_version": pl.Int64, "recording": pl.String, "content_sha256": pl.String, "cell_id": pl.String, "engine_id": pl.String,
    "started_at": pl.Datetime("us", "UTC"), "night": pl.Date, "point_id": pl.String, "kind": pl.String, "cluster": pl.Int64,
    "speed_rpm": pl.Float64, "bmep_bar": pl.Float64, "measured_K": pl.Float64, "model_K": pl.Float64, "lut_K": pl.Float64,
    "err_model_pct": pl.Float64, "err_lut_pct": pl.Float64, "lut_adapted_K": pl.Float64, "err_lut_adapted_pct": pl.Float64,
}


def _time(text) -> datetime | None:
    if not text:
        return None
    try:
        t = datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None
    return t if t.tzinfo else t.replace(tzinfo=timezone.utc)


def _write_atomic(table: pl.DataFrame, path: Path) -> None:
    write_atomic(path, table.write_parquet)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def recording_row(stem: str, status: str, reason: str, folder: Path) -> dict:
    """The catalogue row of one recording from its published folder (whatever of it exists)."""
    summary = _read_json(folder / "summary.json") if status != "failed" else {}
    manifest = _read_json(folder / "manifest.json")
    meta = (_read_json(folder / "recording.json").get("metadata") or {}) if status != "failed" else {}
    test = meta.get("test") or {}
    cal = manifest.get("calibration") or {}
    started = _time(test.get("started_at"))
    tc = summary.get("thermocouple") or {}
    crit = summary.get("criteria") or {}
    row = {k: summary.get(k) for k in RECORDING_SCHEMA if k in summary}
    row.update({
        "schema_version": SCHEMA_VERSION, "recording": stem, "content_sha256": (manifest.get("input") or {}).get("sha256"),
        "test_id": test.get("test_id"), "test_type": test.get("test_type"), "egr_mode": test.get("egr_mode"),
        "cell_id": test.get("cell_id"), "engine_id": test.get("engine_id"), "started_at": started,
        "night": started.date() if started else None, "status": status, "reason": reason or None,
        "processed_at": datetime.now(timezone.utc), "tool_version": manifest.get("tool_version"),
        "pipeline_hash": manifest.get("pipeline_hash"), "calibration_id": cal.get("id"),
        "calibration_created_at": _time(cal.get("created_at")),
        "thermal_fit_residual_K": ((cal.get("thermal") or {}).get("fit") or {}).get("residual_rms_K"),
        "mae_lut_K": (crit.get("lut") or {}).get("mae_K"), "mae_lut_adapted_K": (crit.get("lut_adapted") or {}).get("mae_K"),
        "thermocouple_status": tc.get("status"), "thermocouple_onset_s": tc.get("onset_s"),
        "thermocouple_rate_K_per_s": tc.get("rate_K_per_s"), "thermocouple_residual_mean_K": tc.get("residual_mean_K"),
        "thermocouple_residual_std_K": tc.get("residual_std_K"), "thermocouple_model_calibrated": tc.get("model_calibrated"),
    })
    return row


def update(results: Path, stem: str, status: str, reason: str = "") -> None:
    """Write (or replace) the recording's rows in ``results/catalog``; a failed recording keeps a row, no points."""
    folder = results / stem
    row = recording_row(stem, status, reason, folder)
    cat = results / "catalog"
    _write_atomic(pl.DataFrame([row], schema=RECORDING_SCHEMA), cat / "recordings" / f"{stem}.parquet")
    points_file = cat / "points" / f"{stem}.parquet"
    if status == "failed" or not (folder / "points.parquet").exists():
        points_file.unlink(missing_ok=True)
        return
    pts = pl.read_parquet(folder / "points.parquet")
    key = {"schema_version": SCHEMA_VERSION, "recording": stem, "content_sha256": row["content_sha256"], "cell_id": row["cell_id"],
           "engine_id": row["engine_id"], "started_at": row["started_at"], "night": row["night"]}
    table = pts.with_columns(*(pl.lit(v).alias(k) for k, v in key.items()))
    table = table.select(*(pl.col(c).cast(t) if c in table.columns else pl.lit(None, dtype=t).alias(c) for c, t in POINT_SCHEMA.items()))
    _write_atomic(table, points_file)


def read_catalog(results: Path, table: str = "recordings", problems: list[str] | None = None) -> pl.DataFrame:
    """All of ``results/catalog/<table>/*.parquet`` in this version's schema (a column an older file lacks is null).
    A file that does not read is left out and named in ``problems``: one bad file does not hide the others."""
    schema = RECORDING_SCHEMA if table == "recordings" else POINT_SCHEMA
    frames = []
    for f in sorted((results / "catalog" / table).glob("*.parquet")):
        try:
            frames.append(pl.read_parquet(f))
        except (OSError, pl.exceptions.PolarsError) as exc:
            if problems is not None:
                problems.append(f"{f}: unreadable, left out of the catalogue ({type(exc).__name__})")
    frames = [t.select(*(pl.col(c).cast(d, strict=False) if c in t.columns else pl.lit(None, dtype=d).alias(c)
                         for c, d in schema.items()), *(c for c in t.columns if c not in schema)) for t in frames]
    return pl.concat(frames, how="diagonal_relaxed") if frames else pl.DataFrame(schema=schema)


def count_points(results: Path) -> int:
    """Rows in ``results/catalog/points`` (from the files' metadata, without reading the rows)."""
    files = sorted((results / "catalog" / "points").glob("*.parquet"))
    return int(pl.scan_parquet(files, missing_columns="insert", extra_columns="ignore").select(pl.len()).collect().item()) \
        if files else 0


@dataclass(frozen=True)
class HealthLimits:
    residual_shift_K: float = 8.0  # a thermocouple residual this far from its cell's earlier nights
    calibration_max_age_days: float = 30.0
    residual_growth: float = 3.0  # residual std over the calibration's own fit residual
    valid_share_drop: float = 0.10


def health(rec: pl.DataFrame, limits: HealthLimits = HealthLimits()) -> list[dict]:
    """Warnings across nights: ``{"check", "cell_id", "night", "message"}`` (the night where the trouble began)."""
    out: list[dict] = []
    ok = rec.filter(pl.col("status") != "failed").sort("started_at")
    for (cell,), g in ok.group_by("cell_id", maintain_order=True):
        nights = g.group_by("night", maintain_order=True).agg(
            pl.col("thermocouple_residual_mean_K").median(), pl.col("valid_share").median(),
            (pl.col("thermocouple_status") == "drift").any().alias("drift"),
            pl.col("calibration_created_at").max(), pl.col("thermocouple_residual_std_K").median(),
            pl.col("thermal_fit_residual_K").max(), pl.len().alias("recordings"),
            pl.col("calibration_created_at").is_null().sum().alias("uncalibrated")).sort("night")
        out += _thermocouple_trend(cell, nights, limits) + _valid_share(cell, nights, limits) + _calibration(cell, nights, limits)
    return out


def _thermocouple_trend(cell, nights: pl.DataFrame, limits: HealthLimits) -> list[dict]:
    """The first night of the run of nights, up to the latest, whose thermocouple drifted within the night or whose
    residual left the median of the nights before that run by more than the limit."""
    if nights.height == 0:
        return []
    r = nights["thermocouple_residual_mean_K"].to_list()
    drift = nights["drift"].to_list()
    flagged = [False] * nights.height
    for i in range(nights.height):
        earlier = [v for v, f in zip(r[:i], flagged[:i]) if v is not None and not f]
        base = sorted(earlier)[len(earlier) // 2] if earlier else None
        shifted = base is not None and r[i] is not None and abs(r[i] - base) > limits.residual_shift_K
        flagged[i] = bool(drift[i]) or shifted
    if not flagged[-1]:
        return []
    start = nights.height - 1
    while start > 0 and flagged[start - 1]:
        start -= 1
    night = nights["night"][start]
    return [{"check": "thermocouple", "cell_id": cell, "night": str(night),
             "message": f"cell {cell}: the turbine-inlet thermocouple's residual to the model has drifted since {night} "
                        f"({nights.height - start} night(s)); check or replace the sensor"}]


def _valid_share(cell, nights: pl.DataFrame, limits: HealthLimits) -> list[dict]:
    v = nights["valid_share"].to_list()
    if len(v) < 2 or v[-1] is None:
        return []
    earlier = sorted(x for x in v[:-1] if x is not None)
    if not earlier or v[-1] >= earlier[len(earlier) // 2] - limits.valid_share_drop:
        return []
    return [{"check": "valid_share", "cell_id": cell, "night": str(nights["night"][-1]),
             "message": f"cell {cell}: valid-cycle share {v[-1]:.2f} on {nights['night'][-1]}, "
                        f"against {earlier[len(earlier) // 2]:.2f} before: check the pressure transducers"}]


def _calibration(cell, nights: pl.DataFrame, limits: HealthLimits) -> list[dict]:
    """The calibration the cell runs on now: recordings of the latest night without one (with the night the run of
    nights with such recordings began: a calibration that was never there or went missing, not one night's slip),
    then the age of the latest night's calibration against its limit and its thermocouple residual against the
    residual of its own fit."""
    last = nights.row(-1, named=True)
    created, night = last["calibration_created_at"], last["night"]
    out = []
    if last["uncalibrated"]:
        missing = nights["uncalibrated"].to_list()
        start = nights.height - 1
        while start > 0 and missing[start - 1]:
            start -= 1
        since = nights["night"][start]
        which = "every recording" if last["uncalibrated"] == last["recordings"] else \
            f"{last['uncalibrated']} of {last['recordings']} recordings"
        span = f" ({nights.height - start} nights since {since})" if start < nights.height - 1 else ""
        out.append({"check": "calibration", "cell_id": cell, "night": str(since),
                    "message": f"cell {cell}: {which} of the latest night ({night}) ran without a calibration{span}"})
    if created is None:
        return out
    age = (datetime.combine(night, datetime.min.time(), tzinfo=timezone.utc) - created).total_seconds() / 86400 if night else 0
    if age > limits.calibration_max_age_days:
        out.append({"check": "calibration", "cell_id": cell, "night": str(night),
                    "message": f"cell {cell}: the calibration is {age:.0f} days old (limit {limits.calibration_max_age_days:.0f}): "
                               f"time to recalibrate"})
    fit, std = last["thermal_fit_residual_K"], last["thermocouple_residual_std_K"]
    if fit and std and std > limits.residual_growth * fit:
        out.append({"check": "calibration", "cell_id": cell, "night": str(night),
                    "message": f"cell {cell}: residual {std:.1f} K against {fit:.1f} K in the calibration's fit: time to recalibrate"})
    return out
