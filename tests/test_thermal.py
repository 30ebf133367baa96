"""The exhaust thermal model (first paper eq. 4-15), its identification and adaptation (second paper)."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from scipy.interpolate import RegularGridInterpolator
from typer.testing import CliRunner

from resotherm.cli import app
from resotherm.ingest.contract import probe_sheet as parse_probe_sheet
from resotherm.recordings.simulator.engine import probe_sheet
from resotherm.recordings.simulator.exhaust import layout
from resotherm.recordings.simulator.exhaust_truth import estimator_series, exhaust_truth, exhaust_truth_wltp
from resotherm.stages.physics import exhaust as ex
from resotherm.stages.physics import gas
from resotherm.stages.physics import probe as pb
from resotherm.stages.physics.maps import (
    Map2D,
    adapt_lut,
    bilinear_weights,
    correction_at,
    fit_map,
    nearest_node,
)
from resotherm.stages.physics.thermal import (
    ThermalConstants,
    cold_start,
    criteria,
    ekf_k_w1_scale,
    identify,
    predict,
    running_rms_K,
    time_step_s,
    turbine_inlet_u_K,
    window_means,
)
from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.thermal_model import ThermalModelParams, constants, port_level

SAMPLES = Path(__file__).resolve().parent.parent / "recordings" / "samples"
SPEEDS = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0)
LOADS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0)


# ---------------------------------------------------------------- closed forms
def test_heat_exchanger_limits_are_inlet_and_wall():
    """Eq. 4: no exchange leaves the gas as it came; an infinite one brings it to the wall."""
    T_in, T_w, mdot, cp = 900.0, 360.0, 0.05, 1150.0
    assert ex.heat_exchanger_outlet_K(T_in, T_w, 1e-9, mdot, cp) == pytest.approx(T_in, abs=1e-6)
    assert ex.heat_exchanger_outlet_K(T_in, T_w, 1e9, mdot, cp) == pytest.approx(T_w, abs=1e-6)
    T_out = ex.heat_exchanger_outlet_K(T_in, T_w, 70.0, mdot, cp)
    assert T_w < T_out < T_in  # the corrected sign: the outlet between wall and inlet
    assert ex.heat_exchanger_constant(T_in, T_out, T_w, mdot, cp) == pytest.approx(70.0, rel=1e-12)


def test_wall_node_converges_to_its_analytic_steady_state():
    """Eq. 10 at constant inputs: T_w2 -> (a T_gas + k_amb T_amb) / (a + k_amb), exponentially at rate a + k_amb."""
    dt, mdot, k_wg, k_amb = 0.1, 0.04, 0.1, 1.5e-3
    t = np.arange(1, 40001) * dt  # 4000 s: 36 time constants
    T = ex.wall_node_K(np.full(t.size, 800.0), np.full(t.size, 298.0), np.full(t.size, mdot), k_wg, k_amb, dt, 298.0)
    a = k_wg * mdot**0.8
    steady = (a * 800.0 + k_amb * 298.0) / (a + k_amb)
    assert T[-1] == pytest.approx(steady, abs=1e-6)
    assert ex.wall_steady_state_K(800.0, 298.0, mdot, k_wg, k_amb) == pytest.approx(steady, rel=1e-12)
    # exact for held inputs: the solution of the ODE at every step, not only in the limit
    np.testing.assert_allclose(T, steady + (298.0 - steady) * np.exp(-(a + k_amb) * t), rtol=1e-10)


def test_thermocouple_step_reaches_63_percent_at_tau():
    """Eq. 13: a unit step through K / (1 + tau s) is at 1 - 1/e after tau, also with a flow-dependent tau at the reference flow."""
    dt, tau = 0.01, 3.1
    t = np.arange(1, 1001) * dt
    for tau_s in (tau, ex.thermocouple_tau_s(tau, np.full(t.size, 0.05), 0.5)):
        y = ex.first_order_sensor_K(np.ones(t.size), tau_s, dt, 0.0)
        assert y[np.argmin(np.abs(t - tau))] == pytest.approx(1.0 - np.exp(-1.0), abs=1e-9)
    fast = ex.first_order_sensor_K(np.ones(t.size), ex.thermocouple_tau_s(tau, np.full(t.size, 0.2), 0.5), dt, 0.0)
    assert fast[np.argmin(np.abs(t - tau / 2.0))] == pytest.approx(1.0 - np.exp(-1.0), abs=1e-9)  # 4x the flow: tau / 2


def test_chain_at_steady_state_matches_the_nodes_in_closed_form():
    """Eq. 9-11 held long enough: T_ti from T_st through the wall's steady state, each node per eq. 4."""
    n = 30000
    s = {k: np.full(n, v) for k, v in (("T_exp_K", 850.0), ("mdot", 0.06), ("lam", 1.8), ("T_cool", 363.0), ("T_amb", 298.0))}
    T_st, T_w2, T_ti = ex.turbine_inlet_K(s["T_exp_K"], s["mdot"], s["lam"], s["T_cool"], s["T_amb"], 60.0, 200.0, 0.1, 1.5e-3, 0.1,
                                          T_wall0_K=298.0)
    st = ex.heat_exchanger_outlet_K(850.0, 363.0, 60.0, 0.06, gas.cp_J_per_kg_K(850.0, 1.8))
    w = ex.wall_steady_state_K(st, 298.0, 0.06, 0.1, 1.5e-3)
    assert T_st[-1] == pytest.approx(st, rel=1e-12)
    assert T_w2[-1] == pytest.approx(w, abs=1e-6)
    assert T_ti[-1] == pytest.approx(ex.heat_exchanger_outlet_K(st, w, 200.0, 0.06, gas.cp_J_per_kg_K(st, 1.8)), abs=1e-6)


# ---------------------------------------------------------------- maps
def test_turbine_inlet_band_adds_its_parts_in_quadrature():
    """Closed form: chain 3 K, model 4 K (the fit's, or the running check where larger) and the thermocouple's 2 % of
    its degC reading (500 degC: 10 K), in quadrature."""
    T = np.full(4, 773.15)
    u = turbine_inlet_u_K(np.full(4, 3.0), T, 4.0, 0.02)
    assert u == pytest.approx(np.full(4, np.sqrt(9 + 16 + 100)))
    check = np.array([1.0, 4.0, 12.0, np.nan])  # below the fit's: the fit's; above: the check's; no reading: the fit's
    assert turbine_inlet_u_K(0.0, T, 4.0, 0.0, check) == pytest.approx([4.0, 4.0, 12.0, 4.0])
    r = np.r_[np.full(50, 3.0), np.full(50, np.nan), np.full(50, -3.0)]
    rms = running_rms_K(r, 0.1, 2.0)
    assert rms[np.isfinite(rms)] == pytest.approx(np.full(int(np.isfinite(rms).sum()), 3.0))
    assert np.isnan(rms[75])  # 2 s wide: no finite sample around the gap's middle
    assert running_rms_K(np.full(5, 2.0), 0.1, 60.0) == pytest.approx(np.full(5, 2.0))  # a window longer than the series
    assert running_rms_K(np.array([]), 0.1, 60.0).size == 0
    for dt, window in ((0.0, 2.0), (np.nan, 2.0), (0.1, 0.0)):
        with pytest.raises(ValueError, match="must be positive"):
            running_rms_K(r, dt, window)


def test_the_head_ports_take_a_port_sized_share_of_the_drop():
    """``exhaust.port_k_w1_W_per_K`` against what an exhaust port does: at 2,000 rpm and mid load a 2 l, 4-cylinder
    diesel (86 mm bore, 0.04 kg/s, gas 800 K, coolant 360 K) loses 15-80 K in its head (port heat transfer 1.5-3 x
    Dittus-Boelter, Caton and Heywood 1981; the paper's step 1 put 160 K on one of thermal-holdout-3's engines); k grows
    as B^0.2 (h A ~ L D^-0.8 with L, D ~ B) and (C delta)^0.2 (the pulse flow)."""
    k = ex.port_k_w1_W_per_K(0.086, 4, 235.0 / 720.0)
    drop = (800.0 - 360.0) * (1.0 - np.exp(-k * 0.04**-0.2 / gas.cp_J_per_kg_K(800.0, 1.8)))
    assert 15.0 <= drop <= 80.0
    assert ex.port_k_w1_W_per_K(0.172, 4, 235.0 / 720.0) / k == pytest.approx(2.0**0.2)
    assert ex.port_k_w1_W_per_K(0.086, 1, 235.0 / 720.0) / k == pytest.approx(4.0**-0.2)


def test_the_coolant_ties_uncertainty_is_eq_9s_change_at_a_level_one_sd_away():
    """``exhaust.coolant_tie_u_K``: with the level off by e^(+-u) (the other constants making up for it at the
    calibration's coolant), eq. 9's sensitivity to the coolant, 1 - exp(-NTU), changes by exp(-NTU) - exp(-NTU e^(+-u));
    the first-order band lies between the exact changes a standard deviation either side (11 % from each at 0.25), is
    nil at the calibration's coolant and linear in the coolant's departure from it."""
    k, mdot, cp, u = 50.0, 0.03, 1150.0, 0.25
    ntu = k * mdot**-0.2 / cp
    # eq. 9 at 800 K gas and 300 K coolant gives the outlet share the stage hands over
    T_st = ex.heat_exchanger_outlet_K(800.0, 300.0, k, mdot, cp)
    share = (T_st - 300.0) / (800.0 - 300.0)
    up, down = (60.0 * abs(np.exp(-ntu) - np.exp(-ntu * np.exp(sign * u))) for sign in (1.0, -1.0))
    cold = ex.coolant_tie_u_K(share, 300.0, 360.0, u)
    assert down < cold < up
    assert cold == pytest.approx(0.5 * (up + down), rel=0.02)
    assert ex.coolant_tie_u_K(share, 360.0, 360.0, u) == 0.0
    assert ex.coolant_tie_u_K(share, 330.0, 360.0, u) == pytest.approx(0.5 * cold)
    assert ex.coolant_tie_u_K(0.0, 300.0, 360.0, u) == 0.0 and np.isnan(ex.coolant_tie_u_K(np.nan, 300.0, 360.0, u))


def test_bilinear_map_equals_scipy_inside_and_clamps_outside():
    rng = np.random.default_rng(0)
    values = rng.uniform(40.0, 90.0, (len(SPEEDS), len(LOADS)))
    m = Map2D(SPEEDS, LOADS, tuple(map(tuple, values)))
    x, y = rng.uniform(1000.0, 3000.0, 500), rng.uniform(0.0, 25.0, 500)
    np.testing.assert_allclose(m(x, y), RegularGridInterpolator((SPEEDS, LOADS), values)(np.column_stack([x, y])), rtol=1e-12)
    assert m(5000.0, 40.0) == pytest.approx(values[-1, -1])  # the edge value, not an extrapolation
    idx, w = bilinear_weights(SPEEDS, LOADS, x, y)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_fit_map_recovers_a_bilinear_surface():
    """Data from a surface the grid can represent exactly, noise-free: the fit returns it (smoothing does not bend a plane)."""
    rng = np.random.default_rng(1)
    x, y = rng.uniform(1000.0, 3000.0, 400), rng.uniform(0.0, 25.0, 400)
    plane = lambda x, y: 70.0 - 0.004 * (x - 2000.0) - 1.2 * y  # noqa: E731
    m = fit_map(SPEEDS, LOADS, x, y, plane(x, y), smoothing=1.0)
    np.testing.assert_allclose(m(x, y), plane(x, y), rtol=1e-6)  # a plane is in the grid's space: exact to rounding


def test_lut_adaptation_is_the_papers_recursion_per_element():
    """delta(i,j) <- sigma delta(i,j) + (1 - sigma) delta, each element on its own events (a loop is the oracle)."""
    rng = np.random.default_rng(2)
    node = rng.integers(0, 5, 300)
    err = rng.normal(10.0, 3.0, 300)
    sigma = 0.98
    got = adapt_lut(node, err, sigma)
    table = np.zeros(5)
    for i, (k, e) in enumerate(zip(node, err)):
        table[k] = sigma * table[k] + (1.0 - sigma) * e
        assert got[i] == pytest.approx(table[k], rel=1e-12)
    t = np.arange(300.0)
    # in force at t + 0.5 for element k: the value after its last event at or before t
    at = correction_at(t, node, got, t + 0.5, node)
    np.testing.assert_allclose(at, got)
    assert correction_at(t, node, got, np.array([-1.0]), node[:1])[0] == 0.0
    assert nearest_node(SPEEDS, LOADS, 1740.0, 11.0) == 1 * len(LOADS) + 2


# ---------------------------------------------------------------- identification against the simulator's exhaust
# The simulator's exhaust is its own physics (recordings/simulator/exhaust.py: distributed walls, a cold-started
# housing, pulsating-flow Nusselt, a radiating thermocouple), not eq. 9-13: there are no hidden eq. 9-13 constants
# to recover. What counts is how well the identified model predicts a recording it was not fitted on.
PAPER_STEADY_MEAN_PCT, PAPER_STEADY_MAX_PCT, PAPER_WLTP_MAE_K = 2.08, 7.4, 9.62  # first paper, Table 3 and section 5


def sheet_prior(engine):
    """The probe prior the stage would read from this engine's recordings: the simulator's probe sheet as the writer
    writes it, parsed as ingest parses it (None when the engine's cell keeps no sheet)."""
    sheet = probe_sheet(engine.hidden.probe, layout(engine).D_m * 1e3, engine.hidden.runner_tc_diameter_mm)
    parsed, problems = parse_probe_sheet({} if sheet is None else {"probes": sheet})
    assert problems == []
    return pb.prior(parsed, engine.geometry.swept_volume_m3 * engine.geometry.cylinders)


def _identified(held_level: bool):
    engine, truth, windows = exhaust_truth("thermal-test-engine", seed=3)
    s = estimator_series(truth)
    prior = sheet_prior(engine)
    initial = replace(constants(ThermalModelParams(speed_nodes_rpm=SPEEDS, load_nodes_bar=LOADS)), probe=prior.centre)
    level = (port_level(EngineGeometry.from_metadata(engine.geometry.metadata()))["value_W_per_K"],
             ThermalModelParams().port_level_log_sd) if held_level else None
    return engine, s, windows, identify([s], [windows], SPEEDS, LOADS, initial, stride=10, probe_prior=prior,  # 1 s: half the cost of 0.5 s
                                        k_w1_level=level)


@pytest.fixture(scope="module")
def identified():
    """The calibration's defaults (the probe's physics, its prior from the engine's probe sheet; the map's level
    pulled towards the head's ports), identified on the engine's warm map points and steps."""
    return _identified(held_level=True)


@pytest.fixture(scope="module")
def identified_paper_level():
    """The same with the map's level as the paper's step 1 leaves it (eq. 14: the whole steady drop to the coolant)."""
    return _identified(held_level=False)


@pytest.fixture(scope="module")
def held_out():
    """Another recording of the same engine: the map points in another order, other hold times, another seed."""
    engine, truth, windows = exhaust_truth("thermal-test-engine", seed=5, hold_map_s=75.0, hold_steps_s=90.0, shuffle=True)
    return truth, estimator_series(truth), windows


def held_out_errors(ident, held_out) -> dict:
    """The identified model on the held-out recording: steady and transient errors against the thermocouple's
    noise-free truth and, for the model's gas temperature, against the true turbine-inlet gas."""
    truth, s, windows = held_out
    out = predict(s, ident.constants)
    every = truth["t_s"].size // s["t_s"].size
    tc, gas_T = truth["t_turbine_thermocouple_K"][::every], truth["t_turbine_true_K"][::every]
    w = window_means({"t_s": s["t_s"], "model": out["t_sensor_K"], "tc": tc, "model_gas": out["t_ti_K"], "gas": gas_T},
                     [(a, b - 1.0) for a, b in windows], ("model", "tc", "model_gas", "gas"))  # the last second: the dyno moves
    steady = 100.0 * np.abs(w["model"] - w["tc"]) / w["tc"]
    steady_gas = 100.0 * np.abs(w["model_gas"] - w["gas"]) / w["gas"]
    return {"steady_mean_pct": float(steady.mean()), "steady_max_pct": float(steady.max()),
            "transient_mae_K": criteria(s["t_s"], tc, out["t_sensor_K"])["mae_K"],
            "gas_steady_mean_pct": float(steady_gas.mean()), "gas_mae_K": float(np.mean(np.abs(out["t_ti_K"] - gas_T)))}


def test_identified_model_meets_the_papers_steady_anchors_on_a_recording_it_was_not_fitted_on(identified, held_out):
    """Calibrated on one recording (true T_exp and m_dot: the estimator's inputs without their errors), scored on
    another: the steady mean and maximum relative error against the thermocouple within the paper's 2.08 % and 7.4 %
    (measured 2026-12: 0.3 % and 1.6 %: the walls and the thermocouple's radiation are not eq. 9-13, yet close)."""
    e = held_out_errors(identified[3], held_out)
    assert e["steady_mean_pct"] < PAPER_STEADY_MEAN_PCT
    assert e["steady_max_pct"] < PAPER_STEADY_MAX_PCT


def test_identified_model_follows_the_thermocouple_of_a_held_out_recording(identified, held_out):
    """Transient MAE against the thermocouple below the paper's WLTP 9.62 K (measured 2026-12-24: 3.6 K on these
    steps); its gas temperature, against the true gas, within the paper's 2.08 % steady mean (measured 0.83 %; with
    eq. 13 for the thermocouple, calibrated on a probe that reads low, it was about 2 %: the probe's physics puts its
    installation error between the gas and the reading)."""
    e = held_out_errors(identified[3], held_out)
    assert e["transient_mae_K"] < PAPER_WLTP_MAE_K
    assert e["gas_steady_mean_pct"] < PAPER_STEADY_MEAN_PCT
    assert identified[3].residual_rms_K < 6.0  # eq. 9-12 and a probe model cannot follow every wall effect: K, not 0.1 K


def test_identified_model_fits_its_own_recording_better_than_a_held_out_one(identified, held_out):
    engine, s, windows, ident = identified
    out = predict(s, ident.constants)
    own = criteria(s["t_s"], s["t_measured_K"], out["t_sensor_K"])
    assert own["correlation"] > 0.995
    assert own["mae_K"] <= held_out_errors(ident, held_out)["transient_mae_K"] + 0.5


def test_the_ports_prior_yields_where_the_warm_data_tell(identified, identified_paper_level):
    """The map's level pulled towards the head's ports (43.5 W/K/(kg/s)^0.8 here) decides only where the warm data
    cannot: on this engine they can (the paper's fit moves step 1's 41 to 17; held at the ports, the thermocouple
    residual went from 5.3 to 12.7 K). With the prior the level still lands more than two prior standard deviations
    below the ports (measured 21), and the residual stays within 0.5 K of the paper's fit (5.5 against 5.3 K)."""
    port = port_level(EngineGeometry.from_metadata(identified[0].geometry.metadata()))["value_W_per_K"]
    with_prior, paper = identified[3], identified_paper_level[3]
    assert paper.level_W_per_K < 0.5 * port  # the data speak here: this test means something
    assert with_prior.level_W_per_K < port * np.exp(-2.0 * ThermalModelParams().port_level_log_sd)
    assert with_prior.residual_rms_K <= paper.residual_rms_K + 0.5
    assert with_prior.coolant_K == pytest.approx(paper.coolant_K) and 340.0 < with_prior.coolant_K < 380.0


# ---------------------------------------------------------------- a shortened cold-start WLTP
WLTP_S, COLD_START_S = 600.0, 300.0
WLTP_CORRELATION = 0.99  # measured 0.998; the warm look-up table 0.83 over 600 s, 0.92 over the first 300 s, a constant 0


@pytest.fixture(scope="module")
def cold_wltp(identified):
    """The identified model (fitted on the warm map points and steps of the same engine) on the first 600 s of a
    cold-start WLTC of that engine (seed 11: no other test's), with the eq. 15 look-up table of its steady windows."""
    engine, s_fit, windows, ident = identified
    _, truth = exhaust_truth_wltp("thermal-test-engine", seed=11, duration_s=WLTP_S)
    s = estimator_series(truth)
    out = predict(s, ident.constants)
    # the look-up table (eq. 15) identified on the same steady windows, ambient for T_int (no intake thermocouple
    # here), seen through the identified thermocouple lag like the model: the trivial model the thresholds must beat
    m = window_means({"t_s": s_fit["t_s"], "dT": s_fit["t_measured_K"] - s_fit["t_amb_K"], "n": s_fit["speed_rpm"],
                      "load": s_fit["load_bar"]}, windows, ("dT", "n", "load"))
    table = fit_map(SPEEDS, LOADS, m["n"], m["load"], m["dT"], smoothing=1.0)
    c = ident.constants
    tau = out["probe_tau_s"]
    lut = ex.first_order_sensor_K(s["t_amb_K"] + table(s["speed_rpm"], s["load_bar"]), tau, time_step_s(s["t_s"]),
                                  s["t_measured_K"][0])
    return truth, s, out, lut, c


def _wltp_figures(s, model, lut, until_s):
    sel = s["t_s"] < until_s
    t, meas = s["t_s"][sel], s["t_measured_K"][sel]
    return criteria(t, meas, model[sel]), criteria(t, meas, lut[sel]), t.size * time_step_s(t)


@pytest.mark.parametrize("until_s", [WLTP_S, COLD_START_S], ids=["600s", "first-300s"])
def test_identified_model_follows_the_thermocouple_through_a_cold_start_wltp(cold_wltp, until_s):
    """A cold start (coolant, walls, housing and thermocouple at ambient; the model's states from the recording:
    :func:`cold_start`, the first reading) the identification never saw, driven by the WLTC's speed and BMEP with
    fuel cuts in overrun. Against the thermocouple, over 600 s and over the first 300 s alone (the warm-up, where a
    WLTP is won or lost; judged like the rest): MAE within the first paper's WLTP 9.62 K and correlation >= 0.99.

    Measured 2026-12-25 with the ports' prior on the map's level: MAE 5.7 K over 600 s, 6.8 K over the first 300 s,
    correlation 0.995 and 0.998 (2026-12, the paper's level, seeds 11-13 alike: 5.9 and 5.2 K, 0.998 both)
    (the warm look-up table: MAE 65 K and 84 K, correlation 0.83 and 0.92). With the paper's level the model read
    below the thermocouple all along: by 10.6 K in the first minute, then 2.8-5 K in minutes 2-6 and 6.5-7.9 K in minutes 7-10. Its gas
    is 6-44 K below the true gas and its wall 28-85 K above the true manifold wall: calibrated on a thermocouple
    that reads low by radiation and lag (56 K in the first minute against cold walls, +4 to -24 K per minute after),
    eq. 9-13's single wall node stands for the runners, collector and a housing that warms over many minutes."""
    truth, s, out, lut, c = cold_wltp
    assert cold_start(s, c.cold_soak_K)  # the recording says cold: the model starts from it
    model, table, duration = _wltp_figures(s, out["t_sensor_K"], lut, until_s)
    assert model["mae_K"] <= PAPER_WLTP_MAE_K
    assert model["correlation"] >= WLTP_CORRELATION
    # the thresholds mean something: the trivial model misses them
    assert table["mae_K"] > PAPER_WLTP_MAE_K and table["correlation"] < WLTP_CORRELATION


@pytest.mark.parametrize("until_s", [WLTP_S, COLD_START_S], ids=["600s", "first-300s"])
def test_identified_gas_follows_the_true_gas_through_a_cold_start_wltp(cold_wltp, until_s):
    """The gas estimate, not the probe's reading: against the simulator's true turbine-inlet gas the MAE is within
    the first paper's 9.62 K (which it measured against its thermocouple), over 600 s and over the first 300 s.
    Measured 2026-12-25 with the ports' prior on the map's level: 6.6 K both (bias +0.3 and +4.6 K); with the paper's
    level, 4.7 and 7.4 K (bias +4.0 and +6.8 K): on this engine the warm data move the level away from the ports (see
    above), and the prior costs it 1.9 K over 600 s. The probe reads 0-60 K below the gas."""
    truth, s, out, lut, c = cold_wltp
    every = truth["t_s"].size // s["t_s"].size
    sel = s["t_s"] < until_s
    gas_T = truth["t_turbine_true_K"][::every][: s["t_s"].size]
    assert np.mean(np.abs(out["t_ti_K"] - gas_T)[sel]) <= PAPER_WLTP_MAE_K
    probe_error = (truth["t_turbine_thermocouple_K"][::every][: s["t_s"].size] - gas_T)[sel]
    assert np.mean(np.abs(probe_error)) > 3.0  # what the probe's physics had to take out: the reading is not the gas


def test_turbine_inlet_band_holds_the_true_gas_through_a_cold_start_wltp(cold_wltp, identified):
    """The 95 % band of the model's gas temperature (chain, model, probe and wire parts as the stage computes them:
    the inputs here are the truth's, so the chain's is nil) holds the simulator's true turbine-inlet gas for at
    least 90 % of the 600 s. Measured 2026-12-24: 100 % (the band is wider than it needs: its model part, the
    identification's 5.2 K residual against the thermocouple, is mostly the probe's dynamics, not the gas's error);
    with eq. 13 it was 45.3 %."""
    truth, s, out, lut, c = cold_wltp
    every = truth["t_s"].size // s["t_s"].size
    gas_T = truth["t_turbine_true_K"][::every][: s["t_s"].size]
    defaults = ThermalModelParams()  # the stage's own window and wire tolerance, not copies of them
    check = running_rms_K(out["t_sensor_K"] - s["t_measured_K"], time_step_s(s["t_s"]), defaults.check_window_s)
    probe_u = pb.error_u_K(out["t_ti_K"], s["t_amb_K"], s["mdot_exh_kg_s"], time_step_s(s["t_s"]), c.probe, identified[3].probe_cov,
                           out["probe_wall_start_K"])
    u = turbine_inlet_u_K(0.0, out["t_ti_K"], identified[3].residual_rms_K, defaults.wire_u_rel, check, probe_u)
    held = np.abs(out["t_ti_K"] - gas_T) <= 1.96 * u
    assert held.mean() >= 0.90, f"the band holds the true gas {100 * held.mean():.1f} % of the time"


def _fouled_steps(engine, nusselt_factor: float, hold_s: float = 90.0, seed: int = 21):
    """The simulator's exhaust over the steps test twice: the engine as it is, then (its walls and housing carried
    on, not restarted) with every pipe's heat transfer times ``nusselt_factor`` (soot on the walls): the change
    happens in the simulator's own physics (pipes, housing, probe), not in the estimator's model."""
    from scipy.ndimage import uniform_filter1d

    from resotherm.recordings.simulator.engine import Engine
    from resotherm.recordings.simulator.exhaust import ExhaustState
    from resotherm.recordings.simulator.exhaust_truth import _drive_exhaust
    from resotherm.recordings.simulator.programme import DT_S, STEP_LEVELS

    fouled = Engine(engine.name, engine.geometry, replace(engine.hidden, nusselt_scale=engine.hidden.nusselt_scale * nusselt_factor))
    state, rng, parts = ExhaustState(engine.geometry.cylinders), np.random.default_rng(seed), []
    t = np.arange(int(round(hold_s * len(STEP_LEVELS) / DT_S))) * DT_S
    k = np.minimum((t // hold_s).astype(int), len(STEP_LEVELS) - 1)
    n = uniform_filter1d(np.array([lv[0] for lv in STEP_LEVELS], float)[k], 50)
    b = uniform_filter1d(np.array([lv[1] for lv in STEP_LEVELS], float)[k], 20)
    for i, which in enumerate((engine, fouled)):
        part = _drive_exhaust(which, state, t + i * t.size * DT_S, n, b, np.full(t.size, 363.0), np.full(t.size, 298.0), rng)
        parts.append(part)
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0] if np.ndim(parts[0][key]) == 1}


def test_ekf_follows_a_change_of_the_exhaust_heat_transfer_and_its_gas_with_it(identified):
    """The second paper's on-line adaptation, judged on the simulator: halfway through two passes of the steps test the
    simulated exhaust's pipes lose 25 % of their heat transfer (its own Nusselt physics, walls carried on). The EKF's
    factor on k_w1 stays near 1 before (the identification fits this engine) and falls after; and its adapted gas
    ``t_ti_K`` is then nearer the simulator's **true gas** than the static model's (what the adaptation is for),
    while before the change it is no worse than the static model's. Measured 2026-12-25: after the change the adapted
    gas 11.5 K from the true gas, the static model's 14.3 K (what is left is the probe's part, which a factor on
    k_w1 cannot carry)."""
    engine, _, _, ident = identified
    c = ident.constants
    truth = _fouled_steps(engine, 0.75)
    s = estimator_series(truth)
    out = ekf_k_w1_scale(s, c, q_log_per_s=1e-4, r_K2=0.25)
    factor = np.exp(out["theta"])
    gas_true = np.interp(out["t_s"], truth["t_s"], truth["t_turbine_true_K"])
    static = np.interp(out["t_s"], s["t_s"], predict(s, c)["t_ti_K"])
    half = out["t_s"][-1] / 2.0
    first = (out["t_s"] > 0.3 * half) & (out["t_s"] < half)  # settled, before the change
    after = out["t_s"] > 1.3 * half  # settled after it
    err = lambda est, sel: float(np.mean(np.abs(est[sel] - gas_true[sel])))  # noqa: E731
    assert np.median(factor[first]) == pytest.approx(1.0, abs=0.1), np.median(factor[first])
    assert np.median(factor[after]) < np.median(factor[first]) - 0.1, (np.median(factor[first]), np.median(factor[after]))
    # 1 K: the thermocouple's quantisation and noise seen through a second of events, either way
    assert err(out["t_ti_K"], first) <= err(static, first) + 1.0, (err(out["t_ti_K"], first), err(static, first))
    assert err(out["t_ti_K"], after) <= err(static, after) - 1.0, (err(out["t_ti_K"], after), err(static, after))


# ---------------------------------------------------------------- the pipeline's outputs
def test_run_writes_the_thermal_outputs_with_the_interface_columns(tmp_path):
    result = CliRunner().invoke(app, ["run", "--out", str(tmp_path), "--cache", str(tmp_path / "cache"), "--quiet",
                                      "--uncalibrated"])  # the uncalibrated samples: no look-up table (asserted below)
    assert result.exit_code == 0, result.output
    steady, wltp = tmp_path / "steady-2pt", tmp_path / "wltp-tipout"
    temps = pl.read_parquet(steady / "temperatures.parquet")
    assert temps.columns[:6] == ["t_s", "t_turbine_model_K", "t_turbine_sensor_model_K", "t_turbine_lut_K", "t_turbine_measured_K",
                                 "mdot_exh_kg_s"]
    assert np.allclose(np.diff(temps["t_s"].to_numpy()), 0.1)  # the default 10 Hz grid
    pts = pl.read_parquet(steady / "points.parquet")
    assert pts.columns[:10] == ["point_id", "kind", "cluster", "speed_rpm", "bmep_bar", "measured_K", "model_K", "lut_K",
                                "err_model_pct", "err_lut_pct"]
    assert pts["point_id"].to_list() == ["M01", "C12-p_int-6"]
    csv = pl.read_csv(steady / "points.csv")
    np.testing.assert_allclose(csv["measured_K"].to_numpy(), pts["measured_K"].to_numpy())
    err = 100 * (pts["model_K"] - pts["measured_K"]) / pts["measured_K"]
    np.testing.assert_allclose(pts["err_model_pct"].to_numpy(), err.to_numpy())
    summary = json.loads((steady / "summary.json").read_text())
    assert summary["mean_abs_err_model_pct"] == pytest.approx(float(err.abs().mean()))
    assert summary["mean_abs_err_lut_pct"] is None  # no look-up table without a calibration
    assert summary["thermal_calibrated"] is False
    w = json.loads((wltp / "summary.json").read_text())
    assert w["mean_abs_err_model_pct"] is None and w["mae_model_K"] is not None  # no steady window, a thermocouple
    assert pl.read_parquet(wltp / "points.parquet").height == 0


@pytest.fixture(scope="module")
def calibrated_samples(tmp_path_factory):
    out = tmp_path_factory.mktemp("samples")
    result = CliRunner().invoke(app, ["run", "--out", str(out), "--cache", str(out / "cache"), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.xfail(strict=True, reason=(
    "measured 2026-12-25 at e519555 (issue 32's exhaust stroke, its heat transfer read from the closed expansion and "
    "raised by Woschni's gas-exchange ratio; the simulator's hidden gas-exchange factor, 0.84 on the samples' engine "
    "cell-A): the gas 12.1 K (wltp-tipout) and 12.9 K (steady-2pt) from the true gas, beyond the paper's 9.62 K; with "
    "the exhaust stroke of before on the same recordings and campaign, 7.3 and 8.0 K. On this engine the stroke now "
    "cools 16 % too much (the outlet 12.6 K low on steady-2pt, 2.1 K before), and the 71 s campaign's thermal "
    "constants (15-90 % relative standard deviation) carry that to the gas. On the eight engines of the thermal bench "
    "the new stroke halves the outlet's error: bench/results/thermal-thermal-holdout-2.json. Not loosened: said here"))
@pytest.mark.parametrize("sample", ["wltp-tipout", "steady-2pt"])
def test_the_whole_chain_estimates_the_gas_not_the_thermocouple_on_the_calibrated_samples(calibrated_samples, sample):
    """From the pressure recordings through the whole chain (the bundled samples and their calibration, made by
    resotherm calibrate on simulated recordings): the turbine-inlet estimate against the simulator's **true gas**
    within the first paper's 9.62 K, while the thermocouple itself is tens of kelvin from the gas (lagging a warm-up
    and a tip-out, reading low by its installation) and the model of it within 3 K of it. Measured 2026-12-25 at 36a4179
    (the slices' window-weighted gas): gas 6.4 K (wltp-tipout) and 9.0 K (steady-2pt, 9.8 K before, when it was a
    strict xfail); the thermocouple 112 K and 100 K off the gas; its model 1.4 and 0.8 K."""
    t = pl.read_parquet(calibrated_samples / sample / "temperatures.parquet")
    truth = pl.read_parquet(SAMPLES / f"{sample}.truth-series.parquet").sort("t_s")
    j = t.join_asof(truth.select("t_s", "t_turbine_true_K"), on="t_s").drop_nulls(["t_turbine_model_K", "t_turbine_true_K"])
    gas = (j["t_turbine_model_K"] - j["t_turbine_true_K"]).abs().mean()
    probe_off = (j["t_turbine_measured_K"] - j["t_turbine_true_K"]).abs().mean()
    seen = (j["t_turbine_sensor_model_K"] - j["t_turbine_measured_K"]).abs().mean()
    assert json.loads((calibrated_samples / sample / "summary.json").read_text())["probe"]["model"] == "physical"
    assert probe_off > 3 * PAPER_WLTP_MAE_K and seen < 3.0  # not the thermocouple's figure in disguise
    assert gas <= PAPER_WLTP_MAE_K


def test_exhaust_mass_flow_is_the_sum_of_the_cylinders_masses_times_n_over_120(tmp_path):
    """Method notes: m_dot = sum over cylinders of m n / 120 (4-stroke). Without the residual correction the
    steady window's mean m_dot equals 4 x the mean filtered mass x n / 120 of the cycles inside it."""
    r = CliRunner().invoke(app, ["run", "recordings/samples/steady-2pt.mcap", "--out", str(tmp_path), "--no-cache", "--quiet",
                                 "--rrd", "none", "--set", "exhaust_flow.residual=none"])
    assert r.exit_code == 0, r.output
    folder = tmp_path / "steady-2pt"
    w = pl.read_parquet(folder / "windows.parquet").row(0, named=True)
    inside = lambda t: t.filter((pl.col("t_s") >= w["t_start_s"]) & (pl.col("t_s") <= w["t_end_s"]))  # noqa: E731
    temps, cycles = inside(pl.read_parquet(folder / "temperatures.parquet")), inside(pl.read_parquet(folder / "cycles.parquet"))
    expected = 4 * cycles["mass_kg"].mean() * cycles["speed_rpm"].mean() / 120.0
    # 1 %: the grid holds each cylinder's last cycle, the window mean of cycles weighs them alike
    assert temps["mdot_exh_kg_s"].mean() == pytest.approx(expected, rel=0.01)
    # the residual correction takes each cycle's own residual gas off (the residual_gas stage's mass_residual_kg, the one
    # place it is computed), to the same 1 %; a few percent of the flow
    r = CliRunner().invoke(app, ["run", "recordings/samples/steady-2pt.mcap", "--out", str(tmp_path / "res"), "--no-cache",
                                 "--quiet", "--rrd", "none"])
    with_residual = inside(pl.read_parquet(tmp_path / "res" / "steady-2pt" / "temperatures.parquet"))["mdot_exh_kg_s"].mean()
    cycles = inside(pl.read_parquet(tmp_path / "res" / "steady-2pt" / "cycles.parquet"))
    leaving = 4 * (cycles["mass_kg"] - cycles["mass_residual_kg"]).mean() * cycles["speed_rpm"].mean() / 120.0
    assert with_residual == pytest.approx(leaving, rel=0.01)
    assert 0.9 * expected < with_residual < 0.99 * expected


@pytest.fixture(scope="module")
def drift_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("drift")
    runner = CliRunner()
    for name, extra in (("drift", ["--fault", "thermocouple-drift=0.1"]), ("clean", [])):
        r = runner.invoke(app, ["simulate", "--test", "free", "--duration-s", "240", "--seed", "5", "--engine", "drift-engine",
                                "--out", str(d / f"{name}.mcap"), "--quiet", "--jobs", "2", *extra])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["run", str(d / "drift.mcap"), str(d / "clean.mcap"), "--out", str(d / "res"), "--cache",
                            str(d / "cache"), "--quiet"])
    assert r.exit_code == 0, r.output
    return d


def test_drifting_thermocouple_is_flagged_with_its_onset(drift_runs):
    """--fault thermocouple-drift: detected, onset within 60 s of the simulator's (the issue's criterion)."""
    d = drift_runs
    truth = json.loads((d / "drift.sim.json").read_text())["thermocouple_drift"]
    onset = truth["onset_s"]
    tc = json.loads((d / "res" / "drift" / "summary.json").read_text())["thermocouple"]
    assert tc["status"] == "drift"
    assert abs(tc["onset_s"] - onset) < 60.0
    assert tc["rate_K_per_s"] == pytest.approx(truth["rate_K_per_s"], rel=0.05)


def test_healthy_thermocouple_is_not_flagged(drift_runs):
    """Run without a calibration: no drift, no failure, and against the uncalibrated model 'not judged' (never 'ok')."""
    tc = json.loads((drift_runs / "res" / "clean" / "summary.json").read_text())["thermocouple"]
    assert tc["status"] == "not judged", tc


def test_calibration_file_sets_the_thermal_model_and_the_table(tmp_path):
    """``run --calibration`` applies a thermal section like the one calibrate writes: maps as nested lists."""
    import yaml

    cal = {"calibration_version": 1, "stage_params": {
        "thermal_model": {"speed_nodes_rpm": list(SPEEDS), "load_nodes_bar": list(LOADS),
                          "k_w1_map_W_per_K": [[60.0 + i + j for j in range(len(LOADS))] for i in range(len(SPEEDS))],
                          "k_w2_W_per_K": 200.0, "k_wg": 0.1, "k_amb_per_s": 1.5e-3, "sensor_tau_s": 3.0,
                          "sensor_flow_exponent": 0.5, "calibrated": True},
        "lut_baseline": {"speed_nodes_rpm": [1000.0, 3000.0], "load_nodes_bar": [0.0, 20.0],
                         "delta_T_K": [[150.0, 450.0], [200.0, 500.0]], "sensor_tau_s": 9.0}}}  # an old file's copy
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(cal))
    result = CliRunner().invoke(app, ["run", "recordings/samples/steady-2pt.mcap", "--out", str(tmp_path / "res"), "--cache",
                                      str(tmp_path / "cache"), "--calibration", str(path), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "res" / "steady-2pt" / "summary.json").read_text())
    assert summary["thermal_calibrated"] is True
    t = pl.read_parquet(tmp_path / "res" / "steady-2pt" / "temperatures.parquet")
    # eq. 15 by hand at one instant: T_int + the bilinear Delta T at that speed and BMEP
    row = t.row(len(t) // 2, named=True)
    dT = Map2D((1000.0, 3000.0), (0.0, 20.0), ((150.0, 450.0), (200.0, 500.0)))(row["speed_rpm"], row["bmep_bar"])
    assert row["t_turbine_lut_K"] == pytest.approx(row["t_int_K"] + dT, rel=1e-12)
    assert summary["mean_abs_err_lut_pct"] is not None
    assert t["k_w1_eff"].min() >= 60.0 and t["k_w1_eff"].max() <= 60.0 + len(SPEEDS) + len(LOADS) - 2
    # the table is seen through the thermal model's thermocouple (tau 3 s, exponent 0.5), linked by the pipeline,
    # not through the lut_baseline's own copy (9 s)
    tau = ex.thermocouple_tau_s(3.0, t["mdot_exh_kg_s"].to_numpy(), 0.5)
    lut = t["t_turbine_lut_K"].to_numpy()
    lagged = ex.first_order_sensor_K(lut, tau, time_step_s(t["t_s"].to_numpy()), lut[0])
    assert t["t_turbine_lut_sensor_K"].to_numpy() == pytest.approx(lagged, rel=1e-12)


def test_flat_or_implausible_thermocouple_is_reported_failed():
    from resotherm.stages.thermocouple_check import ThermocoupleParams, thermocouple_check

    t = np.arange(0.0, 600.0, 0.1)
    model = 800.0 + 60.0 * np.sin(2 * np.pi * t / 120.0)
    stuck = np.where(t < 200.0, model, model[np.searchsorted(t, 200.0)])  # the reading freezes at 200 s
    table = pl.DataFrame({"t_s": t, "t_turbine_measured_K": stuck, "t_turbine_sensor_model_K": model,
                          "thermal_calibrated": np.full(t.size, True)})
    out = thermocouple_check(table, ThermocoupleParams())["thermocouple"]
    assert out["status"] == "failed" and 200.0 <= out["failed_from_s"] <= 200.0 + ThermocoupleParams().flat_s
    broken = table.with_columns(pl.when(pl.col("t_s") > 300.0).then(-50.0).otherwise(pl.col("t_turbine_measured_K"))
                                .alias("t_turbine_measured_K"))  # an open circuit reads far below ambient
    assert thermocouple_check(broken, ThermocoupleParams())["thermocouple"]["status"] == "failed"
    assert thermocouple_check(table.with_columns(pl.col("t_turbine_sensor_model_K").alias("t_turbine_measured_K")),
                              ThermocoupleParams())["thermocouple"]["status"] == "ok"


@pytest.mark.parametrize("name", ["thermal-test-engine-197", "thermal-test-engine-99"])
def test_a_sheath_the_sheet_leaves_out_is_read_from_the_lag(name):
    """Two engines whose probe sheets state the junction but not the sheath (a 6.1 mm exposed probe, a 1.5 mm grounded
    one, assumed 3 mm): the lag identified with the sheath at 3 mm, split between the tip's capacity and the sheath by
    their priors (``probe.sheath_from_lag``), puts the sheath at least half-way (in log) from 3 mm to the hidden
    diameter, and its 95 % interval holds it."""
    engine, truth, windows = exhaust_truth(name, seed=3)
    s = estimator_series(truth)
    prior = sheet_prior(engine)
    assert "sheath_m" in prior.assumed and "junction" in prior.stated
    initial = replace(constants(ThermalModelParams(speed_nodes_rpm=SPEEDS, load_nodes_bar=LOADS)), probe=prior.centre)
    first = identify([s], [windows], SPEEDS, LOADS, initial, stride=10, probe_prior=prior)
    n = pb.lag_sheath_exponent(s["t_measured_K"][::20], s["mdot_exh_kg_s"][::20], first.constants.probe)
    assert 1.2 < n < 1.6
    split = pb.sheath_from_lag(prior, first.constants.probe.capacity_factor, n)
    hidden = engine.hidden.probe.diameter_mm * 1e-3
    off = abs(np.log(split.sheath_m / hidden))
    assert off <= 0.5 * abs(np.log(prior.centre.sheath_m / hidden)), (split, hidden)
    assert off <= 1.96 * split.log_sd
    # the lag is the one identified: the capacity takes the rest
    assert split.capacity_factor * split.sheath_m**n == pytest.approx(first.constants.probe.capacity_factor * prior.centre.sheath_m**n)
