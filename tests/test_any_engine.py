"""Any engine, any acoustics (issue 17): the chain on closed-form traces of engines it was never run on.

Each trace is built from the gas law with a known trapped mass and gas temperature, a chamber (1,0) mode at
Draper's frequency with an effective k_b of 2.2 (a bowl, as measured engines show), and whatever lines a
real cell adds: a strong fixed line in every stroke, a noise band at the top of the band, a (2,0) mode
stronger than the (1,0). The estimator is run with its defaults, which come from the engine metadata alone.
"""

import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from resotherm.ingest.recording import PressureBatch
from resotherm.stages import registry
from resotherm.stages.cycle_metrics import CycleMetricsParams, cycle_metrics
from resotherm.stages.pegging import PeggingParams, pegging
from resotherm.stages.physics import gas
from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.physics.resonance import BESSEL_10, BESSEL_20
from resotherm.stages.resonance import ResonanceParams, band_from_engine_Hz, resonance
from resotherm.stages.trapped_mass import TrappedMassParams, trapped_mass

K_TRUE = 2.2  # the chamber's effective (1,0) constant: uncalibrated Draper reads the mass (1.8412 / 2.2)^2 = 0.70 x
R = gas.R_AIR_J_PER_KG_K


def geometry(bore_mm: float, evo_deg: float = 140.0) -> EngineGeometry:
    stroke = 1.2 * bore_mm
    return EngineGeometry.from_metadata({"cylinders": "1", "bore_mm": f"{bore_mm}", "stroke_mm": f"{stroke}",
                                         "conrod_mm": f"{2.0 * stroke}", "compression_ratio": "17", "firing_order": "1",
                                         "evo_deg": f"{evo_deg}", "ivc_deg": "-150"})


def gas_law_cycle(engine: EngineGeometry, res_deg: float, rpm: float, T_window_K: float, fired: bool = True):
    """One cycle from the gas law with a known mass: crank angle (deg), time (s) and step, gas temperature (K),
    pressure (bar) and the trapped mass (kg); compression polytropic from IVC, a 10 deg burn, expansion at
    ``T_window_K`` at 115 deg."""
    theta = -360.0 + res_deg * np.arange(int(round(720.0 / res_deg)))
    dt = res_deg / (6.0 * rpm)
    t = np.arange(theta.size) * dt
    V = engine.volume_m3(theta)
    V_ivc = engine.volume_m3(engine.ivc_deg)
    T_ivc, p_ivc = 340.0, 1.5e5
    m = p_ivc * V_ivc / (R * T_ivc)
    T_comp = T_ivc * np.maximum(V_ivc / V, 1.0) ** 0.35
    T_exp = T_window_K * (engine.volume_m3(115.0) / V) ** 0.3
    burn = np.clip(theta / 10.0, 0.0, 1.0) if fired else np.zeros(theta.size)
    T = np.where(theta < 0, T_comp, (1 - burn) * T_comp + burn * np.maximum(T_exp, T_comp))
    return theta, t, dt, T, m * R * T / V * 1e-5, m


def trace(engine: EngineGeometry, res_deg: float, rpm: float, cycles: int, *, T_window_K=1100.0, fired=True,
          mode_bar=1.0, mode20_bar=0.0, fixed=(), noise_band=None, k_true=K_TRUE, f_override_Hz=None, seed=0):
    """(PressureBatch, true mass kg): pressure blocks of one cylinder, -360..360 deg, bar, with an offset."""
    rng = np.random.default_rng(seed)
    theta, t, dt, T, p_bar, m = gas_law_cycle(engine, res_deg, rpm, T_window_K, fired)
    p = np.repeat(p_bar[None, :], cycles, axis=0)
    if fired:
        c = np.sqrt(gas.gamma_from_lambda(T, 2.0) * R * T)
        f10 = k_true * c / (np.pi * engine.bore_m) if f_override_Hz is None else np.full(theta.size, f_override_Hz)
        on = theta >= 10.0
        phase = np.cumsum(np.where(on, f10, 0.0)) * dt
        env = np.where(on, np.exp(-np.clip(t - t[np.argmax(on)], 0.0, None) / 6e-3), 0.0)
        psi = rng.uniform(0, 1, (cycles, 2))
        amp = rng.uniform(0.7, 1.3, (cycles, 1))
        p += amp * env * (mode_bar * np.sin(2 * np.pi * (phase + psi[:, :1]))
                          + mode20_bar * np.sin(2 * np.pi * (phase * BESSEL_20 / BESSEL_10 + psi[:, 1:])))
    for f_Hz, a_bar in fixed:
        p += a_bar * np.sin(2 * np.pi * f_Hz * t + rng.uniform(0, 2 * np.pi, (cycles, 1)))
    if noise_band is not None:
        f_nb, a_nb, width = noise_band
        walk = np.cumsum(rng.standard_normal((cycles, theta.size)), axis=1) * np.sqrt(2 * np.pi * width * dt)
        p += a_nb * np.sqrt(2.0) * np.cos(2 * np.pi * f_nb * t + walk)
    p += 0.004 * rng.standard_normal(p.shape) + 0.4  # sensor noise, an unknown charge-amplifier offset
    duration = 720.0 / (6.0 * rpm)
    batch = PressureBatch(1, -360.0, res_deg, np.arange(cycles), np.arange(cycles, dtype=np.int64) * int(duration * 1e9),
                          np.full(cycles, duration), np.zeros(cycles, bool), p.astype(np.float32))
    return batch, m


def chain(batch, engine, **mass_params) -> pl.DataFrame:
    """cycle_metrics, pegging (polytropic: no CAN), resonance and trapped_mass with their defaults."""
    info = {"first_log_time_ns": 0}
    cycles = pegging(pl.DataFrame(cycle_metrics(batch, engine, CycleMetricsParams())), {}, info, PeggingParams())["cycles"]
    res = pl.DataFrame(resonance(batch, engine, ResonanceParams()))
    return trapped_mass(res, cycles, {}, info, engine, TrappedMassParams(**mass_params))["mass"]


def test_the_band_follows_the_bore_and_contains_the_mode_at_every_admissible_temperature():
    for bore in (70.0, 86.0, 104.0, 140.0):
        engine = geometry(bore)
        lo, hi = band_from_engine_Hz(engine, ResonanceParams())
        for T in (450.0, 2200.0):
            for k in (BESSEL_10, 2.5):
                f = k * np.sqrt(gas.gamma_from_lambda(T, 1.5) * 286.0 * T) / (np.pi * engine.bore_m)
                assert lo <= f <= hi
    lo70, hi70 = band_from_engine_Hz(geometry(70.0), ResonanceParams())
    lo140, hi140 = band_from_engine_Hz(geometry(140.0), ResonanceParams())
    assert lo70 / lo140 == pytest.approx(2.0) and hi70 / hi140 == pytest.approx(2.0)  # f ~ 1 / bore


@pytest.mark.parametrize("bore, res, rpm", [(86.0, 0.2, 1800.0), (104.0, 0.2, 1500.0), (140.0, 0.5, 1200.0), (73.5, 0.1, 2000.0)])
def test_a_strong_fixed_line_and_a_noise_band_at_the_top_edge_do_not_capture_the_tracker(bore, res, rpm):
    engine = geometry(bore)
    lo, hi = band_from_engine_Hz(engine, ResonanceParams())
    f10 = K_TRUE * np.sqrt(gas.gamma_from_lambda(1100.0, 2.0) * R * 1100.0) / (np.pi * engine.bore_m)
    fixed = 1.4 * f10  # inside the (1,0) band, stronger than the mode in the window
    batch, m_true = trace(engine, res, rpm, 24, fixed=[(fixed, 0.4)], noise_band=(hi, 0.1, 800.0))
    out = chain(batch, engine)
    assert (out["mode"] == "1,0").mean() >= 0.9
    assert out["line_Hz"].median() == pytest.approx(f10, rel=0.05)
    assert out["resonance_valid"].mean() >= 0.9
    # uncalibrated Draper reads the mass (1.8412 / k_b)^2 of the truth, whatever the lines around it
    assert out["mass_raw_kg"].median() / m_true == pytest.approx((BESSEL_10 / K_TRUE) ** 2, rel=0.06)
    lines = np.asarray(out["lines_Hz"].to_numpy())
    labels = np.array([s.split(";") for s in out["lines_mode"]])
    at_fixed = np.abs(lines / fixed - 1.0) < 0.03
    assert set(labels[at_fixed]) <= {"fixed"}  # among the candidates, said to be fixed, or notched out as one
    notched = np.abs(np.asarray(out["fixed_lines_Hz"].to_numpy()) / fixed - 1.0) < 0.03
    assert (at_fixed.any(axis=1) | notched.any(axis=1)).mean() > 0.9
    assert (out["mass_bracket_lo_kg"].to_numpy() <= m_true).all() and (m_true <= out["mass_bracket_hi_kg"].to_numpy()).all()  # the compression bracket holds the truth


def test_a_stronger_2_0_mode_does_not_make_the_tracker_read_it_as_1_0():
    engine = geometry(95.8)
    batch, m_true = trace(engine, 0.1, 1600.0, 24, mode_bar=0.4, mode20_bar=0.9)
    out = chain(batch, engine)
    assert (out["mode"] == "1,0").mean() >= 0.9
    # the family's ratio as measured: the k_eff histogram's bins are 1 % wide
    assert np.nanmedian(out["line_ratio"].to_numpy()) == pytest.approx(BESSEL_20 / BESSEL_10, rel=0.015)
    assert out["mass_raw_kg"].median() / m_true == pytest.approx((BESSEL_10 / K_TRUE) ** 2, rel=0.06)


def test_a_motored_recording_is_invalid():
    engine = geometry(86.0)
    batch, _ = trace(engine, 0.2, 1800.0, 24, fired=False, fixed=[(7500.0, 0.05)], noise_band=(15000.0, 0.03, 800.0))
    out = chain(batch, engine)
    assert not out["resonance_valid"].any()
    # no line combustion excited, or lines that noise makes excited now and then that no family explains
    assert set(out["resonance_reason"].to_list()) <= {"not_excited", "few_slices", "mode_unconfirmed"}
    assert (out["resonance_reason"] == "not_excited").mean() > 0.5


@pytest.mark.parametrize("calibrated", [False, True])
def test_a_line_that_implies_5000_K_is_invalid_with_its_reason(calibrated):
    engine = geometry(86.0)
    k_used = BESSEL_10 * (K_TRUE / BESSEL_10 if calibrated else 1.0)
    T_impossible = 5000.0
    f = k_used * np.sqrt(gas.gamma_from_lambda(T_impossible, 2.0) * 286.0 * T_impossible) / (np.pi * engine.bore_m)
    # a cool, light-load gas (500 K): read as the (2,0) mode instead, the line would give half the bracket's mass
    batch, _ = trace(engine, 0.2, 1800.0, 24, T_window_K=500.0, f_override_Hz=f)
    params = {"k_b_factor": K_TRUE / BESSEL_10, "k_b_factor_u": 0.02} if calibrated else {}
    out = chain(batch, engine, **params)
    assert not out["resonance_valid"].any()
    # at its k_eff the line cannot be the (1,0) member of any admissible chamber (mode_unconfirmed), and, read as one,
    # its temperature or mass would be impossible
    assert set(out["resonance_reason"].to_list()) <= {"impossible_temperature", "outside_mass_bracket", "mode_unconfirmed"}


def test_nothing_in_stages_names_a_frequency_in_Hz_as_a_default():
    for name, spec in registry.registry().items():
        for field, info in spec.params.model_fields.items():
            if "Hz" in field:
                assert info.default is None, f"{name}.{field} defaults to {info.default!r} Hz"
    source = "\n".join(p.read_text() for p in (Path(registry.__file__).parent).rglob("*.py"))
    assert not re.search(r"_Hz\s*=\s*[0-9]", source)


def test_a_single_cylinder_pressure_only_recording_at_0_2_deg_runs_end_to_end_with_the_defaults(tmp_path):
    from resotherm.recordings.simulator.writer import SimulationOptions, simulate
    from resotherm.runner.execute import RunOptions, run_recording
    from resotherm.runner.pipeline import load

    out = tmp_path / "genset.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=4.0, engine="genset-any-engine-2", can=False, cylinders=1,
                               bore_mm=104.0, stroke_mm=120.0, resolution_deg=0.2, seed=5))
    pipe = load(Path(__file__).resolve().parent.parent / "pipeline.yaml")
    result = run_recording(pipe, out, tmp_path / "res", RunOptions(cache_root=None))
    assert result.status == "ok", result.reason
    cycles = pl.read_parquet(tmp_path / "res" / result.stem / "cycles.parquet")
    truth = pl.read_parquet(tmp_path / "genset.truth.parquet")
    j = cycles.join(truth.select("cylinder", "cycle", "f10_mid_Hz", "misfire"), on=["cylinder", "cycle"])
    fired = j.filter(~pl.col("misfire"))
    assert fired.height > 20 and fired["resonance_valid"].mean() > 0.6
    assert set(fired.filter(pl.col("resonance_valid"))["mode"].unique().to_list()) <= {"1,0", "2,0"}
    read_as_10 = fired["line_Hz"] / fired["mode"].replace_strict({"1,0": 1.0, "2,0": 3.0542 / 1.8412}, default=None)
    assert ((read_as_10 / fired["f10_mid_Hz"] - 1.0).abs() < 0.08).mean() > 0.9  # the chamber's own (1,0) line
    assert cycles["mass_sensor_kg"].is_null().all()  # no CAN: no comparator, and the summary says so
    summary = (tmp_path / "res" / result.stem / "summary.json").read_text()
    assert '"can": false' in summary
