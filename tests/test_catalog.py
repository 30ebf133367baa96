"""The results catalogue across nights: rows, queries with polars and DuckDB, drift warning, replacement, kill -9."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
import yaml
from typer.testing import CliRunner

from resotherm.cli import app
from resotherm.runner import catalog
from resotherm.runner.calibrate import _thermal_inputs, identify_thermal
from resotherm.runner.pipeline import load

ROOT = Path(__file__).resolve().parents[1]
NIGHTS = 4
DRIFT_FROM = 3  # the simulator's thermocouple drifts from the third night on
POINTS = 4


def night_args(n: int) -> list[str]:
    fault = ["--fault", "thermocouple-drift=0.3"] if n >= DRIFT_FROM else []
    return ["simulate", "--test", "steady", "--points", str(POINTS), "--window-s", "20", "--settle-s", "10", "--seed", str(70 + n),
            "--started-at", f"2026-03-0{n}T20:00:00Z", "--engine", "catalog-engine", "--quiet", "--jobs", "2", *fault]


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    """Four nights of one cell; the thermal model calibrated on the first night (the reference night)."""
    d = tmp_path_factory.mktemp("nights")
    runner = CliRunner()
    for n in range(1, NIGHTS + 1):
        r = runner.invoke(app, [*night_args(n), "--out", str(d / f"night{n}.mcap")])
        assert r.exit_code == 0, r.output
    ref = d / "reference"
    r = runner.invoke(app, ["run", str(d / "night1.mcap"), "--out", str(ref), "--no-cache", "--quiet", "--rrd", "none"])
    assert r.exit_code == 0, r.output
    params, section = identify_thermal(load(ROOT / "pipeline.yaml"), _thermal_inputs(ref, ["night1"]))
    (d / "cal.yaml").write_text(yaml.safe_dump({"calibration_version": 1, "id": "night1-thermal", "created_at": "2026-03-01T12:00:00+00:00",
                                                "stage_params": params, "thermal": {"identified": True, **section}}))
    results = d / "RESULTS"
    r = runner.invoke(app, ["run", *(str(d / f"night{n}.mcap") for n in range(1, NIGHTS + 1)), "--out", str(results),
                            "--cache", str(d / "cache"), "--calibration", str(d / "cal.yaml"), "--quiet", "--rrd", "none"])
    assert r.exit_code == 0, r.output
    return d, results


def test_catalogue_holds_one_file_and_row_per_recording(nights):
    d, results = nights
    assert len(list((results / "catalog" / "recordings").glob("*.parquet"))) == NIGHTS
    rec = pl.scan_parquet(str(results / "catalog" / "recordings" / "*.parquet")).collect()  # plain polars, no server
    assert rec.height == NIGHTS and rec["recording"].n_unique() == NIGHTS
    assert set(rec["status"]) == {"ok"} and set(rec["calibration_id"]) == {"night1-thermal"}
    assert sorted(str(x) for x in rec["night"]) == [f"2026-03-0{n}" for n in range(1, NIGHTS + 1)]
    pts = pl.scan_parquet(str(results / "catalog" / "points" / "*.parquet")).collect()
    assert pts.height == NIGHTS * POINTS
    summary = json.loads((results / "night2" / "summary.json").read_text())
    assert rec.filter(pl.col("recording") == "night2")["mean_abs_err_model_pct"][0] == pytest.approx(summary["mean_abs_err_model_pct"])


def test_duckdb_and_polars_agree_on_a_per_night_aggregate(nights):
    duckdb = pytest.importorskip("duckdb")
    _, results = nights
    glob = str(results / "catalog" / "points" / "*.parquet")
    sql = duckdb.sql(f"select night, count(*) as n, avg(abs(err_model_pct)) as err from '{glob}' group by night order by night").pl()
    pol = (pl.scan_parquet(glob).group_by("night").agg(pl.len().alias("n"), pl.col("err_model_pct").abs().mean().alias("err"))
           .sort("night").collect())
    assert sql["n"].to_list() == pol["n"].to_list() == [POINTS] * NIGHTS
    assert sql["err"].to_list() == pytest.approx(pol["err"].to_list(), rel=1e-12)


def test_drift_warning_names_the_night_it_started(nights):
    d, results = nights
    batch = json.loads((results / "batch.json").read_text())
    drift = [w for w in batch["warnings"] if "thermocouple" in w]
    assert len(drift) == 1 and f"2026-03-0{DRIFT_FROM}" in drift[0], batch["warnings"]
    rec = catalog.read_catalog(results)
    status = dict(zip(rec["recording"], rec["thermocouple_status"]))
    assert [status[f"night{n}"] for n in range(1, NIGHTS + 1)] == ["ok"] * (DRIFT_FROM - 1) + ["drift"] * (NIGHTS - DRIFT_FROM + 1)
    page = (results / "trends.html").read_text()
    assert f"since 2026-03-0{DRIFT_FROM}" in page
    out = CliRunner().invoke(app, ["catalog", str(results), "--json", "--since", "2026-03-02", "--cell", "TC01"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output[out.output.index("{"):])
    assert len(doc["recordings"]) == NIGHTS - 1
    assert any(w["check"] == "thermocouple" and w["night"] == f"2026-03-0{DRIFT_FROM}" for w in doc["warnings"])


def test_reprocessing_replaces_the_rows(nights):
    d, results = nights
    before = catalog.read_catalog(results).filter(pl.col("recording") == "night2")["processed_at"][0]
    r = CliRunner().invoke(app, ["run", str(d / "night2.mcap"), "--out", str(results), "--cache", str(d / "cache"), "--calibration",
                                 str(d / "cal.yaml"), "--quiet", "--rrd", "none", "--force"])
    assert r.exit_code == 0, r.output
    rec = catalog.read_catalog(results)
    assert rec.height == NIGHTS and (rec["recording"] == "night2").sum() == 1
    assert rec.filter(pl.col("recording") == "night2")["processed_at"][0] > before
    assert catalog.read_catalog(results, "points").height == NIGHTS * POINTS


def test_an_older_schema_stays_readable(nights, tmp_path):
    _, results = nights
    import shutil

    shutil.copytree(results / "catalog", tmp_path / "catalog")
    old = pl.read_parquet(results / "catalog" / "recordings" / "night1.parquet").drop("thermocouple_rate_K_per_s", "mae_lut_K")
    old.with_columns(pl.lit(0).cast(pl.Int64).alias("schema_version"), pl.lit("old-night").alias("recording")).write_parquet(
        tmp_path / "catalog" / "recordings" / "old-night.parquet")
    rec = catalog.read_catalog(tmp_path)
    assert rec.height == NIGHTS + 1
    row = rec.filter(pl.col("recording") == "old-night")
    assert row["schema_version"][0] == 0 and row["thermocouple_rate_K_per_s"][0] is None and row["mae_lut_K"][0] is None
    duckdb = pytest.importorskip("duckdb")
    n = duckdb.sql(f"select count(*) as n from read_parquet('{tmp_path}/catalog/recordings/*.parquet', union_by_name = true)").pl()["n"][0]
    assert n == NIGHTS + 1


def test_kill_during_the_catalogue_write_leaves_the_previous_catalogue(nights, tmp_path):
    """SIGKILL a process that rewrites one recording's rows over and over: every file is always whole."""
    import shutil

    _, results = nights
    work = tmp_path / "R"
    shutil.copytree(results, work, ignore=shutil.ignore_patterns("*.rrd"))
    reference = pl.read_parquet(work / "catalog" / "points" / "night2.parquet")
    loop = f"from resotherm.runner import catalog\nfrom pathlib import Path\nwhile True:\n    catalog.update(Path({str(work)!r}), 'night2', 'ok')\n"
    for trial in range(5):
        proc = subprocess.Popen([sys.executable, "-c", loop], cwd=ROOT)
        time.sleep(0.8 + 0.37 * trial)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        rec = pl.scan_parquet(str(work / "catalog" / "recordings" / "*.parquet")).collect()
        assert rec.height == NIGHTS and (rec["recording"] == "night2").sum() == 1, f"trial {trial}"
        pts = pl.read_parquet(work / "catalog" / "points" / "night2.parquet")
        assert pts.drop("schema_version").equals(reference.drop("schema_version")), f"trial {trial}"


# --- the health checks on small synthetic catalogues (no recording is run) ---------------------------------------------

def _rows(n: int = 4, cell: str = "A", per_night: int = 1, **changes) -> list[dict]:
    """``n`` healthy nights of one cell (2026-03-01...), ``per_night`` recordings each; ``changes``: column -> {night: value}
    (night 1-based; a list of values for the recordings of that night)."""
    from datetime import datetime, timedelta, timezone

    rows = []
    for k in range(1, n + 1):
        started = datetime(2026, 3, k, 20, tzinfo=timezone.utc)
        for j in range(per_night):
            row = {"recording": f"{cell}-n{k}-{j}", "status": "ok", "cell_id": cell, "started_at": started + timedelta(minutes=j),
                   "night": started.date(), "calibration_id": "cal", "calibration_created_at": started - timedelta(days=10 + k),
                   "thermal_fit_residual_K": 2.0, "thermocouple_residual_std_K": 3.0, "thermocouple_residual_mean_K": 1.0 + 0.5 * (k % 2),
                   "thermocouple_status": "ok", "valid_share": 0.95}
            for col, by_night in changes.items():
                if k in by_night:
                    v = by_night[k]
                    row[col] = v[j] if isinstance(v, list) else v
            rows.append(row)
    return rows


def _health(rows: list[dict], **limits) -> list[dict]:
    return catalog.health(pl.DataFrame(rows, schema=catalog.RECORDING_SCHEMA), catalog.HealthLimits(**limits))


def _checks(warnings: list[dict]) -> list[tuple[str, str]]:
    return sorted((w["check"], w["night"]) for w in warnings)


def test_health_is_quiet_on_a_healthy_catalogue():
    assert _health(_rows(6)) == []
    assert _health(_rows(1)) == []  # one night: nothing to compare with, and nothing wrong


def test_health_thermocouple_drift_within_a_night_names_the_night_it_began():
    w = _health(_rows(5, thermocouple_status={3: "drift", 4: "drift", 5: "drift"}))
    assert _checks(w) == [("thermocouple", "2026-03-03")] and "since 2026-03-03 (3 night(s))" in w[0]["message"]
    # a drift that is over (the sensor was replaced) is no warning
    assert _health(_rows(5, thermocouple_status={2: "drift", 3: "drift"})) == []


def test_health_thermocouple_residual_shift_beyond_the_limit():
    w = _health(_rows(5, thermocouple_residual_mean_K={4: 12.0, 5: 11.0}))
    assert _checks(w) == [("thermocouple", "2026-03-04")] and "cell A" in w[0]["message"]
    assert _health(_rows(5, thermocouple_residual_mean_K={4: 7.0, 5: 7.5})) == []  # within 8 K of the earlier nights
    assert _health(_rows(5, thermocouple_residual_mean_K={4: 12.0, 5: 11.0}), residual_shift_K=12.0) == []


def test_health_valid_share_drop_on_the_latest_night():
    w = _health(_rows(4, valid_share={4: 0.80}))
    assert _checks(w) == [("valid_share", "2026-03-04")]
    assert "0.80" in w[0]["message"] and "0.95" in w[0]["message"]
    assert _health(_rows(4, valid_share={4: 0.88})) == []  # 0.07 below: within the 0.10 limit
    assert _health(_rows(4, valid_share={2: 0.50})) == []  # an earlier bad night that recovered
    assert _health(_rows(1, valid_share={1: 0.10})) == []  # no earlier night to compare with


def test_health_calibration_older_than_its_limit():
    from datetime import datetime, timezone

    old = datetime(2026, 2, 1, tzinfo=timezone.utc)  # 34 days before the latest night (2026-03-07)
    w = _health(_rows(7, calibration_created_at={k: old for k in range(1, 8)}))
    assert _checks(w) == [("calibration", "2026-03-07")] and "34 days old (limit 30)" in w[0]["message"]
    assert _health(_rows(7, calibration_created_at={k: old for k in range(1, 8)}), calibration_max_age_days=40) == []
    assert _health(_rows(7)) == []  # the default rows' calibration is 17 days old on the latest night


def test_health_calibration_residual_grew_beyond_its_fit():
    w = _health(_rows(4, thermocouple_residual_std_K={4: 7.0}))  # 3.5 times the fit's 2.0 K
    assert _checks(w) == [("calibration", "2026-03-04")] and "residual 7.0 K against 2.0 K" in w[0]["message"]
    assert _health(_rows(4, thermocouple_residual_std_K={4: 5.0})) == []  # 2.5 times
    assert _health(_rows(4, thermocouple_residual_std_K={3: 9.0})) == []  # an earlier night only: the latest counts
    assert _health(_rows(4, thermocouple_residual_std_K={4: 7.0}, thermal_fit_residual_K={4: None})) == []  # no fit residual


def test_health_no_calibration_on_the_latest_night():
    w = _health(_rows(3, calibration_created_at={3: None}, calibration_id={3: None}))
    assert _checks(w) == [("calibration", "2026-03-03")]
    assert "every recording of the latest night (2026-03-03) ran without a calibration" in w[0]["message"]
    # earlier nights without one do not matter once the cell runs calibrated again
    assert _health(_rows(3, calibration_created_at={1: None, 2: None})) == []


def test_health_no_calibration_names_the_night_it_began():
    w = _health(_rows(5, calibration_created_at={3: None, 4: None, 5: None}))
    assert _checks(w) == [("calibration", "2026-03-03")] and "(3 nights since 2026-03-03)" in w[0]["message"]


def test_health_no_calibration_counts_every_recording_of_the_night_not_only_the_newest_calibration():
    """A night where one recording ran calibrated and another did not: the uncalibrated one is still a warning
    (the night's newest calibration date no longer hides it)."""
    w = _health(_rows(3, per_night=3, calibration_created_at={3: [None, None, None], 2: [None, None, None]}))
    assert _checks(w) == [("calibration", "2026-03-02")]
    from datetime import datetime, timezone

    cal = datetime(2026, 2, 25, tzinfo=timezone.utc)
    w = _health(_rows(3, per_night=3, calibration_created_at={3: [cal, None, cal]}))
    assert _checks(w) == [("calibration", "2026-03-03")] and "1 of 3 recordings of the latest night" in w[0]["message"]


def test_health_is_per_cell_and_ignores_failed_recordings():
    rows = _rows(3, cell="A") + _rows(3, cell="B", valid_share={3: 0.5})
    assert [(w["check"], w["cell_id"]) for w in _health(rows)] == [("valid_share", "B")]
    # a failed recording has no figures and no calibration of its own: it is neither a drop nor a missing calibration
    failed = {"recording": "A-bad", "status": "failed", "cell_id": "A", "started_at": rows[2]["started_at"], "night": rows[2]["night"]}
    assert _health(_rows(3, cell="A") + [failed]) == []
