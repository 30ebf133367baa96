"""The exhaust probe between the gas and its reading (stages/physics/probe.py) and the probe sheet (contract 1.2)."""

from dataclasses import replace

import numpy as np
import pytest

from resotherm.ingest.contract import probe_sheet
from resotherm.recordings.simulator.engine import Engine
from resotherm.recordings.simulator.engine import probe_sheet as simulator_sheet
from resotherm.stages.physics import probe as pb

SHEET = {"turbine_inlet_sheath_mm": 3.0, "turbine_inlet_immersion_mm": 25.0, "turbine_inlet_junction": "grounded",
         "turbine_inlet_sheath_material": "inconel600", "turbine_inlet_pipe_id_mm": 50.0, "turbine_inlet_boss_length_mm": 30.0}
P = pb.prior(SHEET, 2.0e-3).centre


def test_hilpert_nusselt_is_the_tables_at_a_reynolds_number_of_each_range():
    """h d / k = C Re^m Pr^(1/3) with Incropera's C and m of the range Re falls in (h_scale 1)."""
    p = replace(P, h_scale=1.0)
    T = 800.0
    for Re, C, m in ((1.0e3, 0.683, 0.466), (1.0e4, 0.193, 0.618)):
        G = Re * pb.viscosity_Pa_s(T) / p.sheath_m
        mdot = G * 0.25 * np.pi * p.pipe_id_m**2
        h = pb.film_h_W_per_m2_K(np.array([mdot]), np.array([T]), p)[0]
        assert h * p.sheath_m / pb.conductivity_W_per_m_K(T) == pytest.approx(C * Re**m * 0.7 ** (1 / 3), rel=1e-9)
    # air's tables at 600 K (Incropera A.4: mu 305.8e-7 Pa s, k 46.9e-3 W/(m K)): a two-point power law is 2.5 % and 4 %
    # off there, well inside the correlation's own 15-20 %
    assert pb.viscosity_Pa_s(600.0) == pytest.approx(305.8e-7, rel=0.03)
    assert pb.conductivity_W_per_m_K(600.0) == pytest.approx(46.9e-3, rel=0.05)


def test_conduction_alone_is_the_pin_fin_with_an_active_tip():
    """No radiation (emissivity 0): the tip reads T_g - (T_g - T_root) / cosh(m (L + d/4)), m = sqrt(4 h / (k d))."""
    p = replace(P, emissivity=0.0)
    T_g, T_w, T_a, mdot = np.array([900.0]), np.array([700.0]), 298.0, np.array([0.05])
    T, h, _ = pb.steady_reading_K(T_g, T_w, T_a, mdot, p)
    m = np.sqrt(4.0 * h / (p.sheath_k_W_per_m_K * p.sheath_m))
    root = T_w - p.root_link * (T_w - T_a)
    assert T == pytest.approx(T_g - (T_g - root) / np.cosh(m * (p.immersion_m + p.sheath_m / 4.0)), abs=1e-9)
    assert 0.0 < (T_g - T)[0] < 40.0  # a 3 mm sheath 25 mm deep: a few kelvin to tens of kelvin low


def test_radiation_alone_balances_the_film():
    """A probe deep in the flow (no conduction): h (T_g - T) = eps sigma (T^4 - T_w^4) to 1e-6 K, and colder walls
    pull the reading further below the gas."""
    p = replace(P, immersion_m=1.0)
    T_g, mdot = np.array([950.0, 950.0]), np.array([0.04, 0.04])
    T_w = np.array([850.0, 500.0])
    T, h, _ = pb.steady_reading_K(T_g, T_w, 298.0, mdot, p)
    balance = h * (T_g - T) - p.emissivity * pb.STEFAN_BOLTZMANN_W_PER_M2_K4 * (T**4 - T_w**4)
    assert np.all(np.abs(balance / h) < 1e-6)
    assert T[1] < T[0] < T_g[0]
    # the gas for a reading inverts it
    np.testing.assert_allclose(pb.steady_reading_K(pb.gas_for_reading_K(T, T_w, 298.0, mdot, p), T_w, 298.0, mdot, p)[0], T,
                               atol=1e-3)


def test_the_reading_lags_with_a_time_constant_that_follows_the_flow():
    """Held inputs: the reading is 1 - 1/e of a step after tau; an idle's tau is several times a full load's (h grows
    as Re^0.47-0.62: 15 x the flow gives 3-5 x the lag)."""
    dt, n = 0.01, 3000
    T_g, T_w, mdot = np.full(n, 900.0), np.full(n, 900.0), np.full(n, 0.03)
    r = pb.reading_K(T_g, 298.0, mdot, dt, P, T0_K=300.0, T_wall_K=T_w)
    steady, tau = r["steady_K"][0], r["tau_s"][0]
    i = int(round(tau / dt)) - 1
    assert (r["t_probe_K"][i] - 300.0) / (steady - 300.0) == pytest.approx(1.0 - np.exp(-1.0), abs=2e-3)
    _, h_idle, hr_idle = pb.steady_reading_K(np.array([700.0]), np.array([650.0]), 298.0, np.array([0.008]), P)
    _, h_full, hr_full = pb.steady_reading_K(np.array([1000.0]), np.array([950.0]), 298.0, np.array([0.12]), P)
    ratio = pb.time_constant_s(h_idle, hr_idle, P)[0] / pb.time_constant_s(h_full, hr_full, P)[0]
    assert 2.5 < ratio < 6.0
    # a heavier tip (insulated junction) is slower in proportion
    heavy = replace(P, capacity_factor=2.0 * P.capacity_factor)
    assert pb.time_constant_s(h_full, hr_full, heavy) == pytest.approx(2.0 * pb.time_constant_s(h_full, hr_full, P))


def test_duct_wall_settles_where_the_gas_and_the_cell_balance():
    """Held inputs: the wall tends to h_i T_g + h_o T_a over h_i + h_o (h_o with its radiation at the wall), between
    gas and ambient, and a better-lagged duct (smaller outer loss) runs hotter."""
    n = 20000
    T_g, mdot = np.full(n, 900.0), np.full(n, 0.05)
    T = pb.duct_wall_K(T_g, 298.0, mdot, 1.0, P, T0_K=298.0)
    h_i = pb.duct_h_W_per_m2_K(mdot[:1], T_g[:1], P)[0]
    Tw = T[-1]
    h_o = pb.WALL["outer_h_W_per_m2_K"] + pb.WALL["emissivity"] * pb.STEFAN_BOLTZMANN_W_PER_M2_K4 * (Tw**2 + 298.0**2) * (Tw + 298.0)
    assert Tw == pytest.approx((h_i * 900.0 + h_o * 298.0) / (h_i + h_o), abs=0.5)
    assert 298.0 < Tw < 900.0
    lagged = pb.duct_wall_K(T_g, 298.0, mdot, 1.0, replace(P, wall_loss_scale=0.3), T0_K=298.0)
    assert lagged[-1] > Tw


def test_prior_is_tight_where_the_sheet_speaks_and_wide_where_it_is_silent():
    """The stated keys set the centres; without a sheet the assumptions widen the probe's error band."""
    full, none = pb.prior(SHEET, 2.0e-3), pb.prior(None, 2.0e-3)
    assert full.sheet and not none.sheet
    assert full.centre.sheath_m == pytest.approx(3.0e-3) and full.centre.pipe_id_m == pytest.approx(0.050)
    assert full.centre.capacity_factor == pb.CAPACITY["grounded"][0]
    assert set(none.assumed) >= {"sheath_m", "immersion_m", "pipe_id_m", "root_link", "emissivity"}
    assert "sheath_m" not in full.assumed and "emissivity" in full.assumed  # the sheet never states it
    assert 0.03 < none.centre.pipe_id_m < 0.08  # the assumed bore of a 2 l engine's exhaust
    args = (np.array([950.0]), np.array([800.0]), 298.0, np.array([0.03]))
    u_full = pb.error_u_K(*args, full.centre, pb.prior_covariance(full))[0]
    u_none = pb.error_u_K(*args, none.centre, pb.prior_covariance(none))[0]
    assert 0.5 < u_full < u_none


def test_error_u_is_the_linear_propagation_of_one_parameter():
    """One parameter's variance alone: u = |d reading / d x| sd, the derivative by its own finite difference."""
    cov = np.zeros((len(pb.IDENTIFIED), len(pb.IDENTIFIED)))
    i = pb.IDENTIFIED.index("emissivity")
    cov[i, i] = 0.1**2
    args = (np.array([950.0]), np.array([800.0]), 298.0, np.array([0.03]))
    lo = pb.steady_reading_K(*args, replace(P, emissivity=P.emissivity - 0.005))[0]
    hi = pb.steady_reading_K(*args, replace(P, emissivity=P.emissivity + 0.005))[0]
    assert pb.error_u_K(*args, P, cov)[0] == pytest.approx(abs(hi - lo)[0] / 0.01 * 0.1, rel=0.02)


def test_probe_sheet_parses_the_contract_and_names_what_it_ignores():
    sheet, problems = probe_sheet({"probes": {"turbine_inlet_sheath_mm": "3", "turbine_inlet_junction": "Insulated",
                                              "runner_sheath_mm": "1.5", "turbine_inlet_immersion_mm": "-4",
                                              "turbine_inlet_sheath_material": "copper", "turbine_inlet_colour": "red"}})
    assert sheet == {"turbine_inlet_sheath_mm": 3.0, "turbine_inlet_junction": "insulated", "runner_sheath_mm": 1.5}
    assert len(problems) == 3
    assert any("turbine_inlet_immersion_mm" in p and "positive length" in p for p in problems)
    assert any("turbine_inlet_sheath_material" in p and "inconel600" in p for p in problems)
    assert any("turbine_inlet_colour" in p and "not a key of contract 1.2" in p for p in problems)
    assert probe_sheet({"engine": {}}) == (None, [])  # a 1.1 file: no record, nothing wrong


def test_simulated_installations_vary_around_their_sheets():
    """1.5-6 mm sheaths, 5-40 mm immersions, three junctions, some engines without a sheet, and every sheet within
    the contract (what ingest parses without a problem)."""
    probes = [Engine(f"probe-draw-{i}").hidden.probe for i in range(60)]
    sheets = [simulator_sheet(p, 48.3, 1.5) for p in probes]
    assert 5 <= sum(s is None for s in sheets) <= 30
    assert {p.sheet and dict(p.sheet).get("turbine_inlet_junction") for p in probes} >= {"exposed", "grounded", "insulated"}
    for p, s in zip(probes, sheets):
        assert 1.4 < p.diameter_mm < 6.2 and 2.0 < p.immersion_mm < 43.0 and 0.45 < p.emissivity < 0.95
        if s is None:
            continue
        parsed, problems = probe_sheet({"probes": s})
        assert problems == []
        if "turbine_inlet_immersion_mm" in parsed:  # the installation within 3 mm of the sheet's nominal immersion
            assert abs(parsed["turbine_inlet_immersion_mm"] - p.immersion_mm) <= 3.0 + 1e-9 or p.immersion_mm == 3.0
        if "turbine_inlet_pipe_id_mm" in parsed:
            assert parsed["turbine_inlet_pipe_id_mm"] == 48.0
