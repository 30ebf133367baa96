"""The simulator makes other engines: geometry options, 1-6 cylinders, 0.1-0.5 deg, 70-140 mm bores,
and engine-specific acoustics drawn from the name (issue 17, part 5)."""

from __future__ import annotations

import ast
import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from resotherm.ingest import contract
from resotherm.ingest.recording import Recording
from resotherm.recordings.simulator import programme
from resotherm.recordings.simulator.cycle import CycleInputs, solve_cycles
from resotherm.recordings.simulator.engine import Engine, Geometry, hidden_constants
from resotherm.recordings.simulator.trace import BESSEL_10, BESSEL_20, TraceLayout, synthesize
from resotherm.recordings.simulator.writer import SimulationOptions, _Recording, _segment_physics, simulate, truth_paths
from resotherm.cli import app

SIMULATOR = Path(__file__).resolve().parents[1] / "recordings" / "simulator"
NAMES = [f"engine-{i}" for i in range(40)]


def free(tmp_path, name="free", duration_s=1.0, **options) -> tuple[Path, dict]:
    out = tmp_path / f"{name}.mcap"
    record = simulate(SimulationOptions(test="free", out=out, duration_s=duration_s, engine="eng-test", seed=1, **options))
    return out, record


def test_engine_metadata_carries_the_geometry_options(tmp_path):
    out, record = free(tmp_path, cylinders=3, bore_mm=95.8, stroke_mm=100.0, conrod_mm=160.0, compression_ratio=16.5,
                       evo_deg=140.0, ivc_deg=-140.0, evc_deg=370.0, ivo_deg=350.0, resolution_deg=0.25)
    rec = Recording(out)
    rec.read()
    assert rec.metadata["engine"] == {
        "cylinders": "3", "bore_mm": "95.8", "stroke_mm": "100", "conrod_mm": "160", "compression_ratio": "16.5",
        "firing_order": "1-3-2", "evo_deg": "140", "ivc_deg": "-140", "evc_deg": "370", "ivo_deg": "350",
    }
    sim = json.loads(truth_paths(out)["sim"].read_text())
    assert sim["options"]["bore_mm"] == 95.8 and sim["options"]["resolution_deg"] == 0.25
    assert sim["engine"]["cylinders"] == 3 and sim["engine"]["bore_mm"] == 95.8 and sim["engine"]["evc_deg"] == 370.0
    assert sim["engine"]["samples_per_block"] == 2880
    assert record["engine"] == sim["engine"]


def test_the_default_engine_is_the_cells():
    g = Geometry.build()
    assert g == Geometry()
    assert g.metadata() == {"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5",
                            "compression_ratio": "17", "firing_order": "1-3-4-2", "evo_deg": "150", "ivc_deg": "-150",
                            "evc_deg": "365", "ivo_deg": "355"}
    assert g.speed_scale == 1.0 and g.unit_size == 1.0 and g.size == 1.0


@pytest.mark.parametrize("cylinders, resolution_deg, bore_mm, stroke_mm", [
    (1, 0.1, 70.0, 84.0),
    (1, 0.5, 140.0, 160.0),
    (6, 0.5, 70.0, 84.0),
    (6, 0.1, 140.0, 160.0),
])
def test_other_engines_simulate_and_ingest_reads_them(tmp_path, cylinders, resolution_deg, bore_mm, stroke_mm):
    out, record = free(tmp_path, cylinders=cylinders, resolution_deg=resolution_deg, bore_mm=bore_mm, stroke_mm=stroke_mm)
    n = int(round(720.0 / resolution_deg))
    rec = Recording(out)
    blocks = rec.read()
    assert sorted(blocks) == list(range(1, cylinders + 1))
    for batch in blocks.values():
        assert batch.samples.shape[1] == n
        assert batch.resolution_deg == pytest.approx(resolution_deg) and batch.start_angle_deg == -360.0
        # the free point runs at the cell's 2000 rpm mean piston speed: 2000 x 88.3 / stroke, to 10 rpm
        assert np.median(batch.speed_rpm) == pytest.approx(round(2000.0 * 88.3 / stroke_mm / 10.0) * 10.0, abs=5.0)
    assert not [p for p in rec.problems if p.kind != "info"]
    assert rec.metadata["engine"]["cylinders"] == str(cylinders)
    truth = pl.read_parquet(truth_paths(out)["truth"])
    assert truth.height == record["counts"]["pressure"] == sum(len(b) for b in blocks.values())
    assert truth["imep_bar"].median() == pytest.approx(8.0 + 1.2, abs=1.5)  # BMEP 8 bar plus friction, any size


def test_a_single_cylinder_pressure_only_recording_has_no_can_channel(tmp_path):
    out, record = free(tmp_path, cylinders=1, bore_mm=104.0, stroke_mm=120.0, resolution_deg=0.2, can=False,
                       duration_s=2.0)
    rec = Recording(out)
    blocks = rec.read()
    assert contract.CAN_TOPIC not in rec.topics and contract.PRESSURE_TOPIC in rec.topics
    assert list(blocks) == [1] and blocks[1].samples.shape[1] == 3600
    assert record["counts"]["can"] == 0


def test_cylinders_without_a_runner_thermocouple_read_the_cell_air(tmp_path):
    out, _ = free(tmp_path, cylinders=2, duration_s=2.0)
    rec = Recording(out)
    rec.read()
    tables = rec.can_tables()
    runners, ambient = tables["TC_RunnerTemps"], tables["TC_ExhaustTemps"]["AmbientTemp_degC"].mean()
    assert runners["RunnerTemp1_degC"].mean() > 300.0 and runners["RunnerTemp2_degC"].mean() > 300.0
    for c in (3, 4):  # the DBC's channels for cylinders this engine lacks
        assert runners[f"RunnerTemp{c}_degC"].mean() == pytest.approx(ambient, abs=1.0)


def test_a_worker_process_simulates_the_same_engine(tmp_path):
    """--jobs N sends each segment's task to a worker by pickle: it must carry the geometry and the layout
    (tests/test_faults.py checks the bytes for the cell's engine with real workers)."""
    opt = SimulationOptions(test="free", out=tmp_path / "x.mcap", duration_s=1.0, engine="eng-test", cylinders=5,
                            bore_mm=120.0, stroke_mm=140.0, resolution_deg=0.5)
    task = _Recording(opt).physics_task(0)
    shipped = pickle.loads(pickle.dumps(task))
    assert shipped["geometry"] == Geometry.build(cylinders=5, bore_mm=120.0, stroke_mm=140.0)
    assert shipped["layout"].n_samples == 1440
    here, there = _segment_physics(task), _segment_physics(shipped)
    assert there["pressure"].shape[1] == 1440
    np.testing.assert_array_equal(here["pressure"], there["pressure"])


@pytest.mark.parametrize("args, message", [
    (["--cylinders", "7"], "--cylinders 7 is outside 1-6"),
    (["--bore-mm", "200"], "--bore-mm 200 is outside"),
    (["--resolution-deg", "0.6"], "--resolution-deg 0.6 is outside 0.1-0.5"),
    (["--resolution-deg", "0.35"], "does not divide the 720 deg block"),
    (["--stroke-mm", "100", "--conrod-mm", "100"], "--conrod-mm 100 is outside"),
    (["--evc-deg", "10"], "--evc-deg 10 is outside"),
])
def test_geometry_options_out_of_range_end_in_one_line(tmp_path, args, message):
    out = tmp_path / "x.mcap"
    test = [] if "--test" in args else ["--test", "free"]
    result = CliRunner().invoke(app, ["simulate", *test, *args, "--duration-s", "1", "--out", str(out), "--quiet"])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.output
    assert not out.exists()


def test_programme_speeds_keep_the_cells_mean_piston_speeds():
    truck = Geometry.build(cylinders=6, bore_mm=140.0, stroke_mm=160.0)
    short = dict(points=20, window_s=1.0, settle_s=1.0)
    cell = programme.build("steady", speed_scale=1.0, **short)
    scaled = programme.build("steady", speed_scale=truck.speed_scale, **short)
    piston_cell = 2.0 * 0.0883 * cell.speed_rpm / 60.0
    piston_truck = 2.0 * 0.160 * scaled.speed_rpm / 60.0
    np.testing.assert_allclose(piston_truck, piston_cell, rtol=0.01, atol=0.05)  # speeds rounded to 10 rpm
    assert scaled.speed_rpm.max() < 1700.0  # a truck engine runs slower
    np.testing.assert_array_equal(scaled.bmep_bar, cell.bmep_bar)  # BMEP: the same loads for any size
    steps = programme.build("steps", speed_scale=truck.speed_scale, duration_s=30.0)
    assert steps.speed_rpm.max() <= 0.56 * 3000.0


def test_acoustic_draws_cover_the_promised_ranges_over_forty_engines():
    hs = [hidden_constants(name) for name in NAMES]
    lines = [(h.mount_line_bar > 0) + (h.mount_line2_bar > 0) for h in hs]
    assert {0, 1, 2} <= set(lines)
    assert all(5000.0 <= h.mount_line_Hz <= 14000.0 and 5000.0 <= h.mount_line2_Hz <= 14000.0 for h in hs)
    assert min(h.mount_line_Hz for h in hs) < 7000.0 and max(h.mount_line_Hz for h in hs) > 12000.0
    bands = [h.noise_band_Hz for h in hs if h.noise_band_bar > 0]
    assert 0 < len(bands) < len(hs)  # some instruments have no noise band
    assert all(12000.0 <= f <= 25000.0 for f in bands) and min(bands) < 15000.0 and max(bands) > 20000.0
    dominant = [h for h in hs if h.mode20_dominant]
    assert 4 <= len(dominant) <= 18  # about one in four
    assert all(h.mode20_ratio > 1.0 for h in dominant) and all(h.mode20_ratio < 1.0 for h in hs if not h.mode20_dominant)
    k = [h.k_eff for h in hs]
    assert 1.95 <= min(k) < 2.05 and 2.35 < max(k) <= 2.45
    bowl = [h.bowl_shift for h in hs]
    assert 0.15 <= min(bowl) < 0.2 and 0.4 < max(bowl) <= 0.45
    # the damping and the poorly excited share stay as before
    assert all(3.5e-3 <= h.acoustic_decay_s <= 5.5e-3 and 0.12 <= h.poor_excitation_share <= 0.22 for h in hs)
    assert hidden_constants("engine-3") == hidden_constants("engine-3")  # deterministic in the name


def test_the_bowl_departure_fades_over_a_length_in_proportion_to_the_bore():
    from resotherm.recordings.simulator.trace import bessel_factor

    h = hidden_constants("eng-test")
    small = Engine("eng-test", Geometry.build(bore_mm=70.0, stroke_mm=84.0))
    large = Engine("eng-test", Geometry.build(bore_mm=140.0, stroke_mm=168.0))
    # the same crank angle is twice the piston travel on the engine twice as large: the same share of the bowl's effect
    for theta in (10.0, 20.0, 40.0):
        ks, kl = (bessel_factor(e, np.array([theta]))[0] / h.k_eff for e in (small, large))
        assert ks == pytest.approx(kl, rel=1e-9)
    assert bessel_factor(small, np.array([0.0]))[0] == pytest.approx(h.k_eff * (1 + h.bowl_shift - 0.5 * h.k_slope))


def test_truth_f10_scales_as_one_over_the_bore(tmp_path):
    out70, _ = free(tmp_path, "b70", bore_mm=70.0, stroke_mm=100.0)
    out140, _ = free(tmp_path, "b140", bore_mm=140.0, stroke_mm=100.0)
    f70 = pl.read_parquet(truth_paths(out70)["truth"])["f10_mid_Hz"].median()
    f140 = pl.read_parquet(truth_paths(out140)["truth"])["f10_mid_Hz"].median()
    # same stroke and speed, same lambda: the gas at 115 deg differs only by the heat loss (a larger bore loses less)
    assert f70 / f140 == pytest.approx(2.0, rel=0.04)
    assert 3000.0 < f140 < 4000.0 < 6000.0 < f70 < 8000.0


def quiet(name: str, geometry: Geometry, **changes) -> Engine:
    h = hidden_constants(name)
    return Engine(name, geometry, hidden_override=dataclasses.replace(
        h, mount_line_bar=0.0, mount_line2_bar=0.0, noise_band_bar=0.0, sensor_noise_bar=0.0, gain=(1.0,) * 6,
        poor_excitation_share=0.0, **changes))


def window_peak_Hz(engine: Engine, speed_rpm: float, theta_lo: float, theta_hi: float, B: int = 4):
    full = lambda v: np.full(B, float(v))  # noqa: E731
    x = CycleInputs(speed_rpm=full(speed_rpm), p_int_Pa=full(1.5e5), T_int_K=full(315.0), egr_fraction=full(0.0),
                    fuel_kg=full(22e-6 * engine.geometry.unit_size), soi_deg=full(-4.0), p_rail_Pa=full(1000e5),
                    p_exh_Pa=full(1.7e5), T_wall_K=full(450.0), T_residual_K=full(800.0), misfire=np.full(B, False))
    sol = solve_cycles(engine, x)
    layout = TraceLayout.for_resolution(0.1)
    trace, extras = synthesize(engine, sol, x.speed_rpm, np.ones(B, int), np.zeros(B), np.random.default_rng(3),
                               layout, 0.0, 1)
    theta = layout.theta_deg
    win = (theta >= theta_lo) & (theta < theta_hi)
    dt = 0.1 / (6.0 * speed_rpm)
    spec = np.abs(np.fft.rfft(np.diff(trace[:, win], axis=1) * np.hanning(win.sum() - 1), 1 << 16, axis=1))
    f = np.fft.rfftfreq(1 << 16, dt)
    return f[np.argmax(np.where(f > 1500.0, spec, 0.0), axis=1)], extras


def test_truth_f10_is_the_frequency_in_the_trace():
    engine = quiet("eng-test", Geometry.build(bore_mm=130.0, stroke_mm=150.0), mode20_dominant=False, mode20_ratio=0.3)
    peaks, extras = window_peak_Hz(engine, 1200.0, 105.0, 125.0)
    np.testing.assert_allclose(peaks, extras.f10_mid_Hz, rtol=0.02)  # the frequency drifts over the window


def test_a_dominant_20_mode_is_the_strongest_line_of_the_expansion():
    engine = quiet("eng-test", Geometry.build(bore_mm=110.0, stroke_mm=130.0), mode20_dominant=True, mode20_ratio=1.6)
    peaks, extras = window_peak_Hz(engine, 1400.0, 90.0, 140.0)
    np.testing.assert_allclose(peaks, extras.f10_mid_Hz * BESSEL_20 / BESSEL_10, rtol=0.05)


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_the_simulator_has_its_own_slider_crank_and_bessel_roots():
    """The judge and the judged do not share code: no simulator module imports the estimator's geometry or resonance."""
    banned = {"resotherm.stages.physics.geometry", "resotherm.stages.physics.resonance"}
    for path in sorted(SIMULATOR.glob("*.py")):
        assert not (_imports(path) & banned), path.name


def test_a_wltp_of_another_engine_is_the_cars_bmep_at_the_cars_mean_piston_speed():
    """The WLTC for any geometry: a vehicle matched to the engine (the cell car's BMEP trace, its engine speed times
    the ratio of strokes); the cell's own engine keeps the car's trace exactly."""
    from resotherm.recordings.simulator import programme

    cell, truck = programme.build("wltp", duration_s=120.0), programme.build("wltp", duration_s=120.0, speed_scale=0.55)
    np.testing.assert_array_equal(cell.bmep_bar, truck.bmep_bar)
    np.testing.assert_allclose(truck.speed_rpm, 0.55 * cell.speed_rpm)
    assert cell.cold_start and truck.cold_start and cell.speed_rpm.max() > 1500.0
