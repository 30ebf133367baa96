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
    args = (np.array([950.0]), 298.0, np.array([0.03]), 1.0)
    u_full = pb.error_u_K(*args, full.centre, pb.prior_covariance(full))[0]
    u_none = pb.error_u_K(*args, none.centre, pb.prior_covariance(none))[0]
    assert 0.5 < u_full < u_none


def _error_K(T_g, mdot, q: pb.Probe) -> np.ndarray:
    """The steady error (reading less gas) of installation ``q`` over a held gas, its duct wall settled."""
    wall = pb.duct_wall_K(T_g, 298.0, mdot, 1.0, q)
    return pb.steady_reading_K(T_g, wall, 298.0, mdot, q)[0] - T_g


def test_error_u_of_one_parameter_is_its_larger_excursion_at_one_sd():
    """One parameter's variance alone: u is the larger of the error's two changes at +- one standard deviation,
    the duct wall recomputed for each (for the emissivity, nearly linear, the secant's derivative times sd)."""
    T_g, mdot = np.array([950.0]), np.array([0.03])
    for name, sd in (("emissivity", 0.1), ("sheath_m", 0.45), ("wall_loss_scale", 0.7)):
        cov = np.zeros((len(pb.IDENTIFIED), len(pb.IDENTIFIED)))
        i = pb.IDENTIFIED.index(name)
        cov[i, i] = sd**2
        x = pb.to_vector(P)
        moved = [_error_K(T_g, mdot, pb.from_vector(x + s * sd * np.eye(len(x))[i], P)) - _error_K(T_g, mdot, P) for s in (1, -1)]
        u = pb.error_u_K(T_g, 298.0, mdot, 1.0, P, cov)[0]
        assert u == pytest.approx(max(abs(m[0]) for m in moved), rel=1e-6)
        assert u > 0.3  # each moves the error: the wall's outer loss too (the wall is the one the sheath radiates to)
    # the sheath: the error grows faster than linearly with d (the fin's cosh, the film's d^-0.5), so the
    # thicker side's excursion is the larger
    cov = np.zeros((len(pb.IDENTIFIED), len(pb.IDENTIFIED)))
    cov[0, 0] = 0.45**2
    thick, thin = (_error_K(T_g, mdot, replace(P, sheath_m=P.sheath_m * np.exp(s * 0.45))) - _error_K(T_g, mdot, P) for s in (1, -1))
    assert abs(thick[0]) > abs(thin[0])


def test_the_band_of_an_unstated_sheath_holds_a_probe_twice_as_thick():
    """A sheet that leaves the sheath out (the prior: 3 mm, log sd 0.45): the 95 % band of the probe's error holds
    the error of a 6 mm probe of the same installation (1.5 sd away) at idle, part and full load, and of a 1.5 mm
    one. The first-order band at the prior (before) missed the 6 mm probe at part load: 32.8 K off, its 95 % half
    width 31.7 K."""
    sheet = {k: v for k, v in SHEET.items() if k != "turbine_inlet_sheath_mm"}
    pr = pb.prior(sheet, 2.0e-3)
    T_g, mdot = np.array([650.0, 850.0, 1000.0]), np.array([0.008, 0.04, 0.12])
    u = pb.error_u_K(T_g, 298.0, mdot, 1.0, pr.centre, pb.prior_covariance(pr))
    for d in (1.5e-3, 6.0e-3):
        shift = _error_K(T_g, mdot, replace(pr.centre, sheath_m=d)) - _error_K(T_g, mdot, pr.centre)
        assert np.all(np.abs(shift) <= 1.96 * u), (d, shift, u)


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


def test_the_wall_the_probe_stands_in_counts_after_a_cold_start_and_not_at_a_steady_point():
    """No sheet states the duct wall's mass (a thin runner, a cast manifold, a turbine housing's flange): after a cold
    start (the wall at ambient, the gas held at 850 K) a wall three times or 0.4 times the assumed 6 mm pipe's
    changes what the probe reads for minutes, by kelvin that the 95 % band holds; once the wall has settled it
    changes nothing and the band's part from it is nil."""
    n, dt = 3000, 1.0
    T_g, mdot = np.full(n, 850.0), np.full(n, 0.03)
    pr = pb.prior(SHEET, 2.0e-3)
    assert "wall_mass_scale" in pr.assumed

    def error(q):
        wall = pb.duct_wall_K(T_g, 298.0, mdot, dt, q, T0_K=298.0)
        return pb.steady_reading_K(T_g, wall, 298.0, mdot, q)[0] - T_g

    only = np.zeros((len(pb.IDENTIFIED), len(pb.IDENTIFIED)))
    i = pb.IDENTIFIED.index("wall_mass_scale")
    only[i, i] = pr.sd["wall_mass_scale"] ** 2
    u_wall = pb.error_u_K(T_g, 298.0, mdot, dt, pr.centre, only, T_wall0_K=298.0)
    u_all = pb.error_u_K(T_g, 298.0, mdot, dt, pr.centre, pb.prior_covariance(pr), T_wall0_K=298.0)
    for scale in (3.0, 0.4):
        shift = error(replace(pr.centre, wall_mass_scale=scale)) - error(pr.centre)
        assert np.abs(shift[60:600]).max() > 2.0  # it matters during the warm-up
        assert np.all(np.abs(shift) <= 1.96 * u_all + 1e-9)
    assert u_wall[60:600].max() > 2.0 and u_wall[-1] < 0.05  # and not once the wall has settled


def test_the_lag_split_keeps_the_lag_and_leaves_a_stated_sheath_alone():
    """``sheath_from_lag``: a stated sheath is not moved; an unstated one moves the way the lag's excess says, the
    capacity taking the rest so that f_j d^n is the identified lag's; its spread is the two priors' along the ridge.
    The exponent is the model's own d ln tau / d ln d, between 1 (radiation only) and 1.53 (film only, m = 0.466)."""
    T, mdot = np.array([650.0, 850.0, 1000.0]), np.array([0.008, 0.04, 0.12])
    n = pb.lag_sheath_exponent(T, mdot, P)
    assert 1.0 < n < 1.54
    stated = pb.prior(SHEET, 2.0e-3)
    assert pb.sheath_from_lag(stated, 2.0, n).sheath_m == stated.centre.sheath_m
    pr = pb.prior({k: v for k, v in SHEET.items() if k != "turbine_inlet_sheath_mm"}, 2.0e-3)
    s_d, s_f = pr.sd["sheath_m"], pr.sd["capacity_factor"]
    for fit in (0.4, 1.0, 2.5):
        split = pb.sheath_from_lag(pr, fit, n)
        assert np.sign(np.log(split.sheath_m / pr.centre.sheath_m)) == np.sign(np.log(fit / pr.centre.capacity_factor))
        assert split.capacity_factor * split.sheath_m**n == pytest.approx(fit * pr.centre.sheath_m**n)
        assert split.log_sd == pytest.approx((1 / s_d**2 + n**2 / s_f**2) ** -0.5)


def test_an_unknown_covariance_or_no_condition_gives_nan_not_a_number_made_up():
    """A covariance with a NaN entry (a fit whose covariance could not be formed) makes the probe's band unknown, and
    the lag's sheath exponent without one usable condition is NaN, not a typed-in value."""
    pr = pb.prior(None, 2.0e-3)
    cov = pb.prior_covariance(pr)
    cov[5, 5] = np.nan
    assert np.isnan(pb.error_u_K(np.array([800.0, 900.0]), 298.0, np.array([0.03, 0.05]), 1.0, pr.centre, cov)).all()
    assert np.isnan(pb.lag_sheath_exponent(np.array([np.nan]), np.array([0.03]), pr.centre))
    assert np.isnan(pb.lag_sheath_exponent(np.array([800.0]), np.array([0.0]), pr.centre))
