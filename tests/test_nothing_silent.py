"""Nothing silent (issue 35, item 1): every fill, default and untested check is counted where the user reads it,
an unknown value is null in the output tables, a linked parameter never falls back to a default unseen."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

import toy_stages  # noqa: F401  (registers the toy stages)
from resotherm.cli import app
from resotherm.runner.pipeline import PipelineError, load
from resotherm.stages.exhaust_flow import ExhaustFlowParams, exhaust_flow
from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.summary import assumption_text, assumptions
from resotherm.stages.temperatures import polytropic_fit

ROOT = Path(__file__).resolve().parents[1]
ENGINE = {"bore_mm": "86", "stroke_mm": "90", "conrod_mm": "145", "compression_ratio": "16.5", "cylinders": "2",
          "firing_order": "1-2", "ivc_deg": "-150", "evo_deg": "130"}


def _cycles(n: int = 10) -> pl.DataFrame:
    assumed = np.arange(n) < 3  # the first three without a valid lambda
    return pl.DataFrame({
        "cylinder": np.ones(n, int), "cycle": np.arange(n), "lambda": np.where(assumed, 1.6, 2.1), "lambda_assumed": assumed,
        "mass_raw_kg": np.where(np.arange(n) == 9, np.nan, 5e-4), "ve_raw": np.where(np.arange(n) < 4, np.nan, 0.9),
        "mass_kg": np.full(n, 5e-4), "k2": np.where(np.arange(n) == 5, np.nan, 1.35),
        "mass_ref_source": ["lab"] * 5 + ["hot_film"] * 3 + [None] * 2,
        "egr_fraction": np.where(np.arange(n) < 5, 0.1, np.nan)})


def test_every_assumption_is_counted_with_its_value():
    temps = pl.DataFrame({"t_s": np.arange(50) * 0.1, "inputs_assumed": ["lambda=1.6,coolant_K=363.15"] * 50})
    got = [(a["what"], a.get("value"), a.get("cycles"), a.get("seconds")) for a in assumptions(_cycles(), temps)]
    assert got == [("lambda", 1.6, 3, None),  # three cycles at the default
                   ("volumetric_efficiency_test", None, 4, None),  # four with a mass and no ve (cycle 9 has no mass)
                   ("eq3_exponent", None, 1, None),
                   ("mass_reference", "hot_film", 3, None), ("mass_reference", None, 2, None),
                   ("egr_fraction", None, 5, None),
                   ("lambda", 1.6, None, 5.0), ("coolant_K", 363.15, None, 5.0)]  # the thermal model's 5 s
    assert assumption_text(assumptions(_cycles(), temps)[0]) == "lambda 1.6 on 3 cycles"
    assert assumptions(_cycles().with_columns(pl.lit(False).alias("lambda_assumed"), pl.lit(1.0).alias("ve_raw"),
                                              pl.lit(1.3).alias("k2"), pl.lit("lab").alias("mass_ref_source"),
                                              pl.lit(0.1).alias("egr_fraction")), temps.clear()) == []


def test_the_exhaust_strokes_heat_transfer_at_hohenbergs_own_level_is_counted():
    """Cycles whose exhaust stroke used Hohenberg's level (1: the closed expansion not yet read on 20 of the cylinder's
    cycles, or its scale out of range) are counted as an assumption; those with the expansion's scale are not, nor a
    cycle without a mass."""
    cycles = _cycles().with_columns(pl.Series("heat_transfer_scale", [1.0] * 4 + [0.8] * 6),
                                    pl.Series("heat_transfer_cycles", np.arange(10) * 6.0),
                                    pl.Series("mass_kg", [np.nan] + [5e-4] * 9))
    got = [a for a in assumptions(cycles, pl.DataFrame()) if a["what"] == "exhaust_heat_transfer_scale"]
    assert [(a["value"], a["cycles"], a["of_cycles"]) for a in got] == [(1.0, 3, 10)]
    assert not [a for a in assumptions(cycles.with_columns(pl.lit(0.8).alias("heat_transfer_scale")), pl.DataFrame())
                if a["what"] == "exhaust_heat_transfer_scale"]


def test_the_exhaust_flow_says_which_inputs_it_assumed():
    engine = EngineGeometry.from_metadata(ENGINE)
    n = 40
    cycles = pl.DataFrame({"cylinder": np.tile([1, 2], n // 2), "cycle": np.repeat(np.arange(n // 2), 2),
                           "t_s": np.arange(n) * 0.06, "speed_rpm": np.full(n, 2000.0), "imep_bar": np.full(n, 8.0),
                           "mass_kg": np.full(n, 6e-4), "t_exh_cyl_K": np.full(n, 800.0), "t_exh_cyl_u_K": np.full(n, 10.0),
                           "mass_residual_kg": np.full(n, 2e-5)})
    params = ExhaustFlowParams()
    series = exhaust_flow(cycles, None, engine, params)["series"]
    # the residual gas is the cycles' own (the residual_gas stage's), not recomputed here: 2 x (6e-4 - 2e-5) x n / 120
    assert np.allclose(series.filter(~pl.col("inputs_held"))["mdot_exh_kg_s"], 2 * 5.8e-4 * 2000.0 / 120.0)
    with pytest.raises(ValueError, match="mass_residual_kg"):
        exhaust_flow(cycles.drop("mass_residual_kg"), None, engine, params)
    assert set(series["inputs_assumed"]) == {"lambda=1.6,exhaust_pressure_Pa=110000,coolant_K=363.15,ambient_K=298.15"}
    assert np.allclose(series["t_cool_K"], params.coolant_default_K) and np.allclose(series["lambda"], 1.6)


def test_an_absurd_polytropic_exponent_is_refused():
    p = np.geomspace(40e5, 5e5, 20)
    rows = [(p, 1500.0 * (p / p[0]) ** s) for s in (0.26, 0.99, -0.2, 0.5)]  # k2 1.35, 100, 0.83, 2.0
    k1, k2 = polytropic_fit(np.vstack([r[0] for r in rows]), np.vstack([r[1] for r in rows]))
    assert k2[0] == pytest.approx(1.0 / 0.74, rel=1e-9) and np.isfinite(k1[0])
    assert np.isnan(k2[1:]).all() and np.isnan(k1[1:]).all()


def test_a_linked_parameter_without_its_stage_is_an_error_at_its_line(tmp_path):
    ok = ("version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.can}\n    params: {scale: 4}\n"
          "  l:\n    function: toy_linked\n    inputs: {total: s.total}\n")
    (tmp_path / "ok.yaml").write_text(ok)
    assert load(tmp_path / "ok.yaml").stages["l"].params.summed.scale == 4.0
    lost = ("version: 1\nstages:\n  s:\n    function: toy_double\n    inputs: {total: recording.can}\n"
            "  l:\n    function: toy_linked\n    inputs: {total: s.doubled}\n")
    (tmp_path / "lost.yaml").write_text(lost)
    with pytest.raises(PipelineError) as err:
        load(tmp_path / "lost.yaml")
    [issue] = err.value.issues
    assert issue.line == 6 and "'toy_sum'" in issue.message and "no stage runs it" in issue.message
    twice = ok + "  t:\n    function: toy_sum\n    inputs: {counts: recording.can}\n"
    (tmp_path / "twice.yaml").write_text(twice)
    with pytest.raises(PipelineError, match="stages s, t all run it"):
        load(tmp_path / "twice.yaml")


def test_the_run_leads_with_the_used_share_and_the_tables_hold_null_not_nan(tmp_path):
    res = CliRunner().invoke(app, ["run", "--out", str(tmp_path / "r"), "--cache", str(tmp_path / "c"), "--uncalibrated"])
    assert res.exit_code == 0, res.output
    for stem in ("steady-2pt", "wltp-tipout"):
        summary = json.loads((tmp_path / "r" / stem / "summary.json").read_text())
        cycles = pl.read_parquet(tmp_path / "r" / stem / "cycles.parquet")
        used = cycles["invalid_reason"].is_null().mean()
        line = next(x for x in res.output.splitlines() if x.startswith("ok") and stem in x)
        assert f"s); {100 * used:.1f} % of {cycles.height:,} cycles used" in line  # first after the line's own figures
        for a in summary["assumptions"]:
            assert assumption_text(a) in line
        floats = [c for c, t in cycles.schema.items() if t in (pl.Float32, pl.Float64)]
        assert floats and all(cycles[c].is_nan().sum() == 0 for c in floats), [c for c in floats if cycles[c].is_nan().any()]
        assert cycles["egr_fraction"].null_count() > 0  # the samples have no calibrated lab reference throughout
    # the WLTP excerpt has no valid lambda: every cycle says so, and so does the thermal model's series
    wltp = json.loads((tmp_path / "r" / "wltp-tipout" / "summary.json").read_text())
    lam = [a for a in wltp["assumptions"] if a["what"] == "lambda"]
    assert lam[0]["cycles"] == wltp["cycles"] and lam[1]["seconds"] > 5.0
