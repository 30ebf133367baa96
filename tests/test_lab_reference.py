"""The laboratory mass reference (contract 1.1, CAN 0x304 ``TC_AirFuel``) and the calibration against it.

The simulator's meters see what enters the engine (fresh air, the fuel injected) with hidden biases inside their
classes (1 % and 0.5 %); the truth's ``mass_air_kg + mass_fuel_kg`` is what they should give, never the trapped
mass (residual gas and EGR are invisible to both). The truth is only compared with, never fed to the estimator.
"""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest
import yaml
from typer.testing import CliRunner

from resotherm.ingest.recording import Recording
from resotherm.recordings.simulator.sensors import lab_meters_default
from resotherm.cli import app
from resotherm.stages.sensor_mass import SensorMassParams, sensor_mass
from resotherm.stages.physics.geometry import EngineGeometry

ENGINE = "lab-reference-engine-3"  # used nowhere else: its own hidden meter biases
KEY = ["cylinder", "cycle"]


def _cli(*args: str) -> None:
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output


def _can_tables(path) -> dict[str, pl.DataFrame]:
    rec = Recording(path)
    for _ in rec.stream():
        pass
    return rec.can_tables()


def _calibrate(folder, stem: str, monkeypatch) -> dict:
    """``resotherm calibrate`` on one recording, the resonance only: the thermal identification (half a minute
    here) is test_thermal's subject."""
    import resotherm.runner.calibrate

    monkeypatch.setattr(resotherm.runner.calibrate, "THERMAL_STAGE", "no thermal identification in this test")
    _cli("calibrate", folder / f"{stem}.mcap", "--out", folder / "cal.yaml", "--cache", folder / "cache")
    return yaml.safe_load((folder / "cal.yaml").read_text())


def _in_windows(d, stem: str) -> pl.DataFrame:
    cycles = pl.read_parquet(d / "res" / stem / "cycles.parquet")
    truth = pl.read_parquet(d / f"{stem}.truth.parquet")
    windows = pl.read_parquet(d / "res" / stem / "windows.parquet")
    j = cycles.join(truth.select(*KEY, "mass_air_kg", "mass_fuel_kg", "mass_residual_kg", "mass_true_kg"), on=KEY)
    return j.join_where(windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"),
                        pl.col("t_s") <= pl.col("t_end_s"))


# The two recordings' tests come first and third: pytest-xdist gives each of its two workers two tests in file
# order, so each recording is simulated once.
def test_a_steady_cell_with_lab_meters_gives_air_plus_fuel_and_calibrate_records_that_reference(tmp_path, monkeypatch):
    # three steady points, EGR closed, in a cell with the meters (the steady default); settling 5 s: the meters
    # report valid again about 3.5 s after each 3 s ramp
    d = tmp_path
    _cli("simulate", "--test", "steady", "--points", "3", "--window-s", "2.5", "--settle-s", "5", "--egr-mode", "closed",
         "--engine", ENGINE, "--seed", "4", "--out", d / "lab.mcap", "--quiet")
    af = _can_tables(d / "lab.mcap")["TC_AirFuel"]
    period = float(np.median(np.diff(af["t_s"].to_numpy())))
    assert period == pytest.approx(0.1, rel=0.05)  # the contract's 100 ms
    assert set(af["RefStatus"].unique().to_list()) == {0.0, 1.0}  # not settled on the ramps, valid on the points

    _cli("run", d / "lab.mcap", "--out", d / "res", "--cache", d / "cache", "--rrd", "none", "--quiet")
    j = _in_windows(d, "lab")
    assert (j["mass_ref_source"] == "lab").mean() > 0.95  # the windows start after the meters have settled
    labref = j.filter(pl.col("mass_ref_source") == "lab")
    air_fuel = labref["mass_air_kg"] + labref["mass_fuel_kg"]
    err = (labref["mass_ref_kg"] / air_fuel - 1.0).median()
    # 1.5 %: the meters' classes (1 % air, 0.5 % fuel, hidden biases inside them) and the per-cylinder split of the
    # engine's total (injector bias per cylinder, 2 % of a fuel share of a few %)
    assert abs(err) < 0.015, err
    # no residual gas in it: against the trapped mass it reads low by about the residual's share
    residual_share = float((labref["mass_residual_kg"] / labref["mass_true_kg"]).median())
    assert (labref["mass_ref_kg"] / labref["mass_true_kg"]).median() == pytest.approx(1.0 - residual_share, abs=0.015)
    # the stated accuracy: both classes as uniform bounds, weighted by the shares of air and fuel in the mass
    u = labref["mass_ref_u_rel"].to_numpy()
    assert np.all((u > 0.005 / math.sqrt(3)) & (u < 0.01 / math.sqrt(3)))
    # mass_sensor_kg (the output contract's hot film + lambda) is still there beside it
    assert j["mass_sensor_kg"].null_count() == 0

    doc = _calibrate(d, "lab", monkeypatch)
    res = doc["resonance"]
    assert res["reference_source"] == "lab" and doc["stage_params"]["summary"] == {"calibration_reference": "lab"}
    assert res["reference_accuracy"]["classes"] == {"air": 0.01, "fuel": 0.005}
    mass = doc["stage_params"]["trapped_mass"]
    assert mass["k_b_factor"] > 1.0 and mass["k_b_factor_u"] == pytest.approx(res["k_b_factor_u"]["value"], abs=1e-6)
    u = res["k_b_factor_u"]
    # the reference's share: its mass uncertainty over the mass's sensitivity to the factor (about 2: m ~ k_b^2)
    assert 1.9 < u["mass_exponent"] < 2.3
    assert u["reference"] == pytest.approx(res["reference_accuracy"]["u_rel"] / u["mass_exponent"], rel=1e-9)
    assert 0.0 < u["scatter"] and u["value"] == pytest.approx(math.hypot(u["scatter"], u["reference"]), rel=1e-9)
    assert 0.0 < u["value"] < 0.02
    assert res["fit"]["windows"] == 3


def test_the_lab_meters_are_in_the_steady_and_steps_cells_only():
    assert lab_meters_default("steady") and lab_meters_default("steps")
    assert not lab_meters_default("wltp") and not lab_meters_default("free")


def test_without_lab_meters_the_reference_is_the_hot_film_and_a_calibration_from_it_says_so(tmp_path, monkeypatch):
    d = tmp_path
    _cli("simulate", "--test", "steady", "--points", "2", "--window-s", "2.0", "--settle-s", "1", "--egr-mode", "closed",
         "--engine", ENGINE, "--seed", "5", "--no-lab-meters", "--out", d / "hot.mcap", "--quiet")
    assert _can_tables(d / "hot.mcap")["TC_AirFuel"].height == 0
    assert json.loads((d / "hot.sim.json").read_text())["can_frames"].get("0x304") is None  # the cell does not send it
    _cli("run", d / "hot.mcap", "--out", d / "res", "--cache", d / "cache", "--rrd", "none", "--quiet")
    cycles = pl.read_parquet(d / "res" / "hot" / "cycles.parquet")
    valid = cycles.filter(pl.col("mass_sensor_kg").is_not_null())
    assert valid.height and set(valid["mass_ref_source"].unique().to_list()) == {"hot_film"}
    assert (valid["mass_ref_kg"] == valid["mass_sensor_kg"]).all()
    assert valid["mass_ref_u_rel"].to_numpy() == pytest.approx(0.05 / math.sqrt(3))  # the 5 % class, uniform
    assert json.loads((d / "res" / "hot" / "summary.json").read_text())["calibration_reference"] is None

    doc = _calibrate(d, "hot", monkeypatch)
    assert doc["resonance"]["reference_source"] == "hot_film"
    assert doc["resonance"]["reference_accuracy"]["classes"] == {"hot_film": 0.05}
    # the hot film's class dominates: 2.9 % of the mass, about 1.4 % of the factor
    assert doc["stage_params"]["trapped_mass"]["k_b_factor_u"] > 0.05 / math.sqrt(3) / 2.3
    _cli("run", d / "hot.mcap", "--out", d / "cal-res", "--cache", d / "cache", "--rrd", "none", "--quiet",
         "--calibration", d / "cal.yaml")
    summary = json.loads((d / "cal-res" / "hot" / "summary.json").read_text())
    assert summary["calibrated"] and summary["calibration_reference"] == "hot_film"
    assert "hot film + lambda only" in (d / "cal-res" / "hot" / "report.html").read_text()


def _can(t_s, air_kg_h, fuel_kg_h, status, maf_kg_h, lam):
    """CAN tables as ingest gives them: the hot film, lambda and (when given) 0x304."""
    t_s = np.asarray(t_s, dtype=float)
    can = {"ECU_AirPath": pl.DataFrame({"t_s": t_s, "MassAirFlow_kg_per_h": np.full(t_s.size, maf_kg_h)}),
           "TC_Lambda": pl.DataFrame({"t_s": t_s, "Lambda": np.full(t_s.size, lam), "SensorStatus": np.zeros(t_s.size)})}
    if air_kg_h is not None:
        can["TC_AirFuel"] = pl.DataFrame({"t_s": t_s, "AirMassFlowRef_kg_per_h": np.full(t_s.size, air_kg_h),
                                          "FuelMassFlow_kg_per_h": np.full(t_s.size, fuel_kg_h),
                                          "RefStatus": np.asarray(status, dtype=float)})
    return can


def test_the_reference_falls_back_to_the_hot_film_where_the_meters_are_not_valid_or_silent():
    engine = EngineGeometry.from_metadata({"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5",
                                           "compression_ratio": "17", "firing_order": "1-3-4-2", "evo_deg": "150",
                                           "ivc_deg": "-150"})
    # 0x304 every 0.1 s up to 1 s, 'not settled' from 0.5 s; cycles at 0.3 s (lab), 0.7 s (status 1) and 2 s (silent)
    t = np.arange(0.0, 1.0, 0.1)
    can = _can(t, 120.0, 6.0, t >= 0.5, 110.0, 1.5)
    cycles = pl.DataFrame({"cylinder": [1, 1, 1], "cycle": [0, 1, 2], "t_s": [0.3, 0.7, 2.0], "speed_rpm": [2000.0] * 3,
                           "log_time_ns": [0, 0, 0], "mid_time_ns": [0, 0, 0]})
    out = sensor_mass(cycles, can, engine, SensorMassParams())["mass"]
    per_cycle = 120.0 / (3600.0 * 2000.0 * 4)  # engine kg/h -> kg per cylinder and cycle: / 3600 s/h, n / 120 cycles/s, 4 cyl
    lab_kg = (120.0 + 6.0) * per_cycle
    hot_kg = 110.0 * per_cycle * (1.0 + SensorMassParams().F_stoich / 1.5)
    assert out["mass_ref_source"].to_list() == ["lab", "hot_film", "hot_film"]
    np.testing.assert_allclose(out["mass_ref_kg"].to_numpy(), [lab_kg, hot_kg, hot_kg], rtol=1e-12)
    np.testing.assert_allclose(out["mass_sensor_kg"].to_numpy(), hot_kg, rtol=1e-12)  # unchanged by the meters
    w_air, w_fuel = 120.0 / 126.0, 6.0 / 126.0
    assert out["mass_ref_u_rel"][0] == pytest.approx(math.hypot(w_air * 0.01, w_fuel * 0.005) / math.sqrt(3), rel=1e-12)


def test_the_k_b_factor_solve_reads_the_run_factor_whatever_mode_its_first_cycle_was_read_as():
    """solve_factor: the factor the uncalibrated run used comes from every cycle's k_b over its mode's root, so a
    first reference cycle read as the (2,0) mode (k_b 3.054 at factor 1) does not make the written k_b_factor 1.66 x."""
    from resotherm.runner.calibrate import solve_factor
    from resotherm.stages.physics.resonance import BESSEL_10, MODE_ROOTS

    n = 60
    rng = np.random.default_rng(3)
    mass = 4e-4 * (1.0 + 0.01 * rng.standard_normal(n))
    modes = ["2,0"] + ["1,0"] * (n - 1)
    ref = pl.DataFrame({"mass_raw_kg": mass, "t_res_K": np.full(n, 900.0), "lambda": np.full(n, 1.8),
                        "mass_ref_kg": mass * 1.10, "mass_ref_u_rel": np.full(n, 0.005), "recording": ["r"] * n,
                        "point_id": [f"p{i % 3}" for i in range(n)], "mode": modes,
                        "k_b": [MODE_ROOTS[m] for m in modes]})
    got = solve_factor(ref)
    plain = solve_factor(ref.with_columns(pl.lit("1,0").alias("mode"), pl.lit(BESSEL_10).alias("k_b")))
    assert got["k_b_factor"] == pytest.approx(plain["k_b_factor"], rel=1e-12)
    assert 1.02 < got["k_b_factor"] < 1.08  # a 10 % heavier reference: the factor of about sqrt(1.1)
