"""The gas after EVO (stages/physics/exhaust_stroke.py) against an independent ODE solution and closed forms."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from resotherm.stages.physics import exhaust_stroke as xs
from resotherm.stages.physics import gas
from resotherm.stages.physics.geometry import cylinder_volume_m3

BORE, STROKE, CONROD, CR = 0.0735, 0.0883, 0.1405, 17.0
R, LAM, N, T_WALL = 286.0, 1.8, 2400.0, 430.0
EVO = 150.0


def blowdown_Pa(theta):
    """A blow-down from 5 bar at EVO to 1.3 bar by 210 deg, then a displacement at 1.3 bar with a small pulsation."""
    x = np.clip((theta - EVO) / 60.0, 0.0, None)
    return 1.3e5 + 3.7e5 * np.exp(-3.0 * x**2) + 0.03e5 * np.sin(np.deg2rad(2.0 * theta))


def reference_K(theta_end, T_evo, h_scale):
    """d ln T / d theta = (R / c_p) d ln p / d theta - wall term, by solve_ivp at rtol 1e-10 (the oracle)."""
    S_p = 2.0 * STROKE * N / 60.0
    dt_per_deg = 1.0 / (6.0 * N)
    y = gas.burned_fraction_from_lambda(LAM)

    def rhs(th, lnT):
        T = np.exp(lnT[0])
        d = 1e-4
        dlnp = (np.log(blowdown_Pa(th + d)) - np.log(blowdown_Pa(th - d))) / (2 * d)
        p, V = blowdown_Pa(th), cylinder_volume_m3(th, BORE, STROKE, CONROD, CR)
        cp = gas.cp_mixture_J_per_kg_K(T, y)
        h = h_scale * xs.hohenberg_h_W_per_m2_K(p, T, V, S_p)
        return [R / cp * dlnp - h * xs.wall_area_m2(V, BORE) * (T - T_WALL) * R * dt_per_deg / (p * V * cp)]

    sol = solve_ivp(rhs, (EVO, theta_end[-1]), [np.log(T_evo)], t_eval=theta_end, rtol=1e-10, atol=1e-12, max_step=0.5)
    return np.exp(sol.y[0])


@pytest.mark.parametrize("h_scale", [0.0, 1.0, 1.8], ids=["isentrope", "hohenberg", "more-loss"])
def test_the_exhaust_stroke_follows_the_first_law_of_the_remaining_gas(h_scale):
    """On 2 deg bins (what the expansion stage gives) within 0.1 K of a fine ODE solution of the same law (measured
    0.02 K), from the isentrope (no wall) to 1.8 x Hohenberg's heat loss; and more loss, a colder gas. The band's
    first-order sensitivity to h gives the change for h x 1.4 within 15 % (an uncertainty's own accuracy)."""
    bin_deg = 2.0
    theta = EVO + bin_deg * np.arange(104)
    p = blowdown_Pa(theta)[None, :]
    V = cylinder_volume_m3(theta, BORE, STROKE, CONROD, CR)
    T, wall_part = xs.exhaust_stroke_K(p, V, np.array([1150.0]), np.array([LAM]), np.array([N]), bin_deg, BORE, STROKE,
                                       T_WALL, R, h_scale)
    ref = reference_K(theta, 1150.0, h_scale)
    np.testing.assert_allclose(T[0], ref, atol=0.1)
    assert (wall_part[0, -1] == 0.0) if h_scale == 0.0 else (wall_part[0, -1] < -0.01)
    if h_scale == 1.0:  # the first-order sensitivity the band uses: h x 1.4 against T exp(0.4 wall part)
        T_hi, _ = xs.exhaust_stroke_K(p, V, np.array([1150.0]), np.array([LAM]), np.array([N]), bin_deg, BORE, STROKE,
                                      T_WALL, R, 1.4)
        change, first_order = T_hi[0] - T[0], T[0] * (np.exp(0.4 * wall_part[0]) - 1.0)
        assert change[-1] < -5.0
        np.testing.assert_allclose(first_order[1:], change[1:], rtol=0.15)


def test_the_outflow_mean_weights_by_the_mass_that_leaves():
    """Constant temperature: the mean is it; a hot first half that loses three times the mass of a cold second half
    weighs three to one; mass that comes back (the port's pulsation) counts nothing, and no outflow is NaN."""
    V = np.full(5, 1e-4)
    T = np.full((1, 5), 700.0)
    p = np.array([[5e5, 4e5, 3e5, 2e5, 1e5]])
    assert xs.outflow_mean_K(p, V, T, R)[0] == pytest.approx(700.0)
    p2 = np.array([[4e5, 1e5, 1e5]]) * np.array([[900.0, 900.0, 300.0]]) / 900.0  # m: 4, 1, 1/3 (in p V / (R 900) units)
    T2 = np.array([[900.0, 900.0, 300.0]])
    m = p2 * 1e-4 / (R * T2)
    dm = -np.diff(m[0])
    expected = (dm[0] * 900.0 + dm[1] * 600.0) / dm.sum()
    assert xs.outflow_mean_K(p2, np.full(3, 1e-4), T2, R)[0] == pytest.approx(expected)
    back = np.array([[2e5, 3e5, 1e5]])
    assert xs.outflow_mean_K(back, np.full(3, 1e-4), np.full((1, 3), 700.0), R)[0] == pytest.approx(700.0)
    assert np.isnan(xs.outflow_mean_K(np.array([[1e5, 2e5]]), np.full(2, 1e-4), np.full((1, 2), 700.0), R)[0])


def test_hohenberg_is_the_published_correlation():
    """h = 130 V^-0.06 (p / bar)^0.8 T^-0.4 (S_p + 1.4)^0.8 at one point, by hand."""
    h = xs.hohenberg_h_W_per_m2_K(30e5, 1200.0, 2e-4, 9.0)
    assert h == pytest.approx(130.0 * 2e-4**-0.06 * 30.0**0.8 * 1200.0**-0.4 * 10.4**0.8, rel=1e-12)


# ------------------------------------------------------------ the engine's level of heat transfer, read from the trace
def _simulated_cycles(name: str, gas_exchange_heat_scale: float, bore_mm: float = 73.5, stroke_mm: float = 88.3):
    """Eight operating points (1,000-3,000 rpm, light to full load) of one simulated engine: its cycle solution, with
    the hidden gas-exchange factor set (1: Woschni's own ratio, the estimator's assumption)."""
    import dataclasses

    from resotherm.recordings.simulator import cycle
    from resotherm.recordings.simulator.engine import Engine, Geometry, hidden_constants

    engine = Engine(name, Geometry.build(bore_mm=bore_mm, stroke_mm=stroke_mm), hidden_override=dataclasses.replace(
        hidden_constants(name), gas_exchange_heat_scale=gas_exchange_heat_scale))
    g, B = engine.geometry, 8
    speed = np.array([1000, 1500, 2000, 2500, 1500, 2000, 2500, 3000.0]) * g.speed_scale
    fuel = np.array([5, 10, 20, 30, 40, 45, 50, 40.0]) * 1e-6 * g.unit_size
    x = cycle.CycleInputs(speed_rpm=speed, p_int_Pa=np.array([1.0, 1.1, 1.3, 1.6, 2.0, 2.3, 2.5, 2.3]) * 1e5,
                          T_int_K=np.full(B, 310.0), egr_fraction=np.zeros(B), fuel_kg=fuel, soi_deg=np.full(B, -5.0),
                          p_rail_Pa=np.full(B, 1e8), p_exh_Pa=np.array([1.1, 1.2, 1.5, 1.9, 2.3, 2.6, 2.9, 2.6]) * 1e5,
                          T_wall_K=np.full(B, 450.0), misfire=np.zeros(B, bool))
    return engine, speed, cycle.solve_cycles(engine, x)


def _bins(sol, lo: float, hi: float, step: float, g):
    th = sol.theta_deg
    edges = np.arange(lo, hi + 1e-9, step)
    means = np.stack([sol.p_Pa[:, (th >= a) & (th < b)].mean(axis=1) for a, b in zip(edges[:-1], edges[1:])], axis=1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    return means, cylinder_volume_m3(centres, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio), centres


@pytest.mark.parametrize("name,bore,stroke", [("xs-a", 73.5, 88.3), ("xs-b", 73.5, 88.3), ("xs-c", 125.0, 140.0)])
def test_the_closed_expansion_reads_the_engines_heat_transfer_and_the_outlet_follows(name, bore, stroke):
    """On the simulator's own cycles (its Woschni, its NASA c_p: not the estimator's Hohenberg and Lapuerta) with the
    true mass and pressure, and the gas exchange stirring as Woschni's ratio says (the hidden factor 1): the pooled
    scale the closed expansion reads moves with the engine's hidden Woschni scale (their ratio 0.7-0.85: Hohenberg
    and Woschni differ by that much on this chamber), and the first law after EVO with it lands the outlet window
    within 15 K of the truth at every point (measured -8.8 to +3.6 K), where Hohenberg's closed-cycle h alone is more
    than 15 K high at full load on an engine of high heat transfer. The hidden factor then moves the outlet, in the
    direction of the gas exchange's own heat loss: the estimator cannot see it (the thermal bench measures it)."""
    R, T_wall = 286.0, 453.0
    engine, speed, sol = _simulated_cycles(name, 1.0, bore, stroke)
    g = engine.geometry
    p_fit, V_fit, _ = _bins(sol, g.evo_deg - 50.0, g.evo_deg, 1.0, g)
    num, den = xs.expansion_heat_loss_terms(p_fit, V_fit[None, :], sol.mass_trapped_kg, sol.lambda_, speed, 1.0,
                                            g.bore_m, g.stroke_m, T_wall, R)
    scale = num.sum() / den.sum()
    assert 0.7 <= scale / engine.hidden.woschni_scale <= 0.85, (scale, engine.hidden.woschni_scale)

    def outlet(sol_, h_scale):
        p, V, centres = _bins(sol_, g.evo_deg, 358.0, 2.0, g)
        T_evo = p_fit[:, -1] * V_fit[-1] / (sol_.mass_trapped_kg * R)
        T, _ = xs.exhaust_stroke_K(p, V[None, :], T_evo, sol_.lambda_, speed, 2.0, g.bore_m, g.stroke_m, T_wall, R,
                                   h_scale)
        return T[:, (centres >= 250.0) & (centres <= 300.0)].mean(axis=1) - sol_.T_exh_cyl_K

    factor = xs.gas_exchange_factor(2.0 * g.stroke_m * speed / 60.0)
    err = outlet(sol, scale * factor)
    assert np.abs(err).max() <= 15.0, err
    if engine.hidden.woschni_scale > 1.1:
        assert outlet(sol, 1.0)[-4:].min() > 15.0
    _, _, stirred = _simulated_cycles(name, 1.3, bore, stroke)
    assert (outlet(stirred, scale * factor) > err + 3.0)[2:].all()  # more heat lost in truth: the estimate reads high


def test_the_gas_exchange_factor_is_woschnis_velocity_ratio_in_hohenbergs_term():
    """((6.18 / 2.28) S_p + 1.4)^0.8 / (S_p + 1.4)^0.8: 1 at rest, 1.9-2.1 at 4-14 m/s, and 1 for a ratio of 1."""
    assert xs.gas_exchange_factor(0.0) == pytest.approx(1.0)
    f = xs.gas_exchange_factor(np.array([4.0, 14.0]))
    assert 1.85 <= f[0] < f[1] <= 2.15
    assert xs.gas_exchange_factor(9.0, 1.0) == pytest.approx(1.0)
    assert xs.gas_exchange_factor(9.0) == pytest.approx(((6.18 / 2.28) * 9.0 + 1.4) ** 0.8 / 10.4**0.8)
