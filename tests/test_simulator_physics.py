"""The simulator's physics against closed forms and against itself (gas law, Draper, isentrope)."""

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from recordings.simulator import programme
from recordings.simulator.cycle import CycleInputs, solve_cycles
from recordings.simulator.engine import Engine, hidden_constants
from recordings.simulator.trace import TraceLayout, bessel_factor, cubic_resample, synthesize
from stages.physics import gas, geometry
from stages.physics.resonance import BESSEL_10, draper_frequency_Hz, trapped_mass_draper_kg

ENGINE = Engine("test-engine")


def inputs(B=16, speed=2000.0, fuel=22e-6, misfire=False, egr=0.1):
    full = lambda v: np.full(B, float(v))  # noqa: E731
    return CycleInputs(speed_rpm=full(speed), p_int_Pa=full(1.5e5), T_int_K=full(315.0), egr_fraction=full(egr),
                       fuel_kg=full(fuel), soi_deg=full(-4.0), p_rail_Pa=full(1000e5), p_exh_Pa=full(1.7e5),
                       T_wall_K=full(450.0), T_residual_K=full(800.0), misfire=np.full(B, misfire))


def closed_part(engine, theta):
    g = engine.geometry
    return (theta >= g.ivc_deg) & (theta <= g.evo_deg)


def test_motored_cycle_without_heat_loss_is_isentropic():
    """Without combustion or wall heat, p follows the isentrope of a gas with c_v(T).

    The reference integrates dlnT/dlnV = -R / c_v(T) independently (scipy solve_ivp, tight
    tolerances) from IVC; the simulator's pressure must match p = m R T / V to 0.5 %.
    """
    sol = solve_cycles(ENGINE, inputs(B=2, misfire=True), heat_loss=False)
    g = ENGINE.geometry
    theta = sol.theta_deg
    sel = closed_part(ENGINE, theta)
    V = geometry.cylinder_volume_m3(theta[sel], g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    R = sol.R_J_per_kg_K[0, sel][0]
    T0 = sol.T_K[0, sel][0]
    y0 = float((sol.mass_egr_kg[0] + sol.mass_residual_kg[0]) / (sol.mass_trapped_kg[0]))
    # the burned fraction of the charge before combustion: what the simulator uses for c_v
    y_b = (R - gas.R_AIR_J_PER_KG_K) / (gas.R_PRODUCTS_J_PER_KG_K - gas.R_AIR_J_PER_KG_K)
    assert 0.0 <= y_b <= y0 + 1e-12
    lnV = np.log(V)

    def dlnT_dtheta(th, lnT):
        dlnV = geometry.cylinder_volume_derivative_m3_per_deg(th, g.bore_m, g.stroke_m, g.conrod_m) / geometry.cylinder_volume_m3(
            th, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
        return -R / gas.cv_mixture_J_per_kg_K(np.exp(lnT), y_b) * dlnV

    th = theta[sel]
    ref = solve_ivp(dlnT_dtheta, (th[0], th[-1]), [np.log(T0)], t_eval=th, rtol=1e-10, atol=1e-12, method="DOP853")
    T_ref = np.exp(ref.y[0])
    p_ref = sol.p_Pa[0, sel][0] * (T_ref / T0) * (V[0] / V)
    np.testing.assert_allclose(sol.p_Pa[0, sel], p_ref, rtol=5e-3)
    # and the local polytropic exponent -dlnp/dlnV is gamma(T) (p V^gamma constant, locally)
    with np.errstate(invalid="ignore", divide="ignore"):  # 0/0 exactly at TDC, masked below
        n_local = -np.gradient(np.log(sol.p_Pa[0, sel]), th) / np.gradient(lnV, th)
    gamma = 1.0 + R / gas.cv_mixture_J_per_kg_K(sol.T_K[0, sel], y_b)
    inner = np.abs(np.gradient(lnV, th)) > 2e-3  # away from TDC, where dlnV -> 0 makes the ratio ill-posed
    inner[:5] = inner[-5:] = False  # one-sided differences at the ends
    np.testing.assert_allclose(n_local[inner], gamma[inner], rtol=5e-3)


def test_temperature_is_the_gas_law_of_pressure_and_mass():
    sol = solve_cycles(ENGINE, inputs(B=4))
    g = ENGINE.geometry
    i_evo = int(np.flatnonzero(sol.theta_deg == g.evo_deg)[0])
    V_evo = geometry.cylinder_volume_m3(g.evo_deg, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    m = sol.p_Pa[:, i_evo] * V_evo / (sol.R_J_per_kg_K[:, i_evo] * sol.T_K[:, i_evo])
    np.testing.assert_allclose(m, sol.mass_trapped_kg, rtol=1e-12)
    np.testing.assert_allclose(sol.T_K[:, i_evo], sol.T_evo_K, rtol=1e-12)
    # the mass after combustion is air + EGR + residual + the fuel burned by EVO
    parts = sol.mass_air_kg + sol.mass_egr_kg + sol.mass_residual_kg + sol.mass_fuel_kg
    assert np.all(sol.mass_trapped_kg <= parts * (1 + 1e-12))
    np.testing.assert_allclose(sol.mass_trapped_kg, parts, rtol=1e-3)  # combustion is over by EVO here


def test_fired_cycle_is_plausible_for_a_small_diesel():
    sol = solve_cycles(ENGINE, inputs(B=1))
    assert 8.0 < sol.imep_Pa[0] / 1e5 < 14.0  # 22 mg of fuel in 375 cc at lambda 1.6
    assert 60e5 < sol.p_Pa[0].max() < 140e5
    assert 1.3 < sol.lambda_[0] < 2.0
    assert 700.0 < sol.T_exh_cyl_K[0] < 1000.0
    assert sol.T_exh_cyl_K[0] < sol.T_exh_massavg_K[0] < sol.T_evo_K[0]  # blow-down gas leaves hotter


def quiet_engine(name="test-engine"):
    """The engine with its instrument lines, noise, spikes and offsets off: only the acoustics, its (1,0)
    mode the strongest (some engines' (2,0) is stronger: tests/test_simulator_engines.py)."""
    h = hidden_constants(name)
    return Engine(name, hidden_override=dataclasses.replace(
        h, mount_line_bar=0.0, mount_line2_bar=0.0, noise_band_bar=0.0, sensor_noise_bar=0.0, gain=(1.0,) * 6,
        poor_excitation_share=0.0, mode20_dominant=False, mode20_ratio=0.3))


def acoustic_part(engine, x, seed=0):
    sol = solve_cycles(engine, x)
    layout = TraceLayout()
    rng = np.random.default_rng(seed)
    B = x.speed_rpm.size
    trace, extras = synthesize(engine, sol, x.speed_rpm, np.ones(B, int), np.zeros(B), rng, layout, 0.0, 1)
    smooth = cubic_resample(sol.p_Pa * 1e-5, sol.theta_deg, layout.theta_deg)
    # what remains once the thermodynamic pressure is removed: the modes, drift and quantisation
    return sol, layout.theta_deg, trace - smooth, extras


def peak_frequency_Hz(signal, dt):
    n = 1 << 16
    spec = np.abs(np.fft.rfft((signal - signal.mean()) * np.hanning(signal.size), n))
    f = np.fft.rfftfreq(n, dt)
    k = int(np.argmax(spec[1:])) + 1
    a, b, c = np.log(spec[k - 1 : k + 2])
    return (f[k] + 0.5 * (a - c) / (a - 2 * b + c) * (f[1] - f[0]))  # parabolic interpolation


def test_resonance_frequency_matches_draper_at_the_true_temperature_far_from_tdc():
    engine = quiet_engine()
    x = inputs(B=8)
    sol, theta, acoustic, _ = acoustic_part(engine, x)
    g = engine.geometry
    dt = 0.1 / (6.0 * 2000.0)
    win = (theta >= 110.0) & (theta < 130.0)
    coarse = (sol.theta_deg >= 110.0) & (sol.theta_deg < 130.0)
    k_b = bessel_factor(engine, sol.theta_deg[coarse])
    for i in range(x.speed_rpm.size):
        f_true = draper_frequency_Hz(sol.T_K[i, coarse], sol.gamma[i, coarse], sol.R_J_per_kg_K[i, coarse], g.bore_m, k_b)
        measured = peak_frequency_Hz(acoustic[i, win], dt)
        assert measured == pytest.approx(f_true.mean(), rel=0.01)  # the 1 % far from TDC


def test_uncalibrated_draper_reads_the_mass_as_wrong_as_on_a_real_engine():
    """With k_b = 1.8412 the mass reads (1.8412 / k_eff)^2 of the truth: 0.6-0.8 (real: 0.69)."""
    engine = quiet_engine()
    x = inputs(B=4)
    sol, theta, acoustic, _ = acoustic_part(engine, x)
    g = engine.geometry
    dt = 0.1 / (6.0 * 2000.0)
    win = (theta >= 110.0) & (theta < 130.0)
    mid = int(np.flatnonzero(sol.theta_deg == 120.0)[0])
    V = geometry.cylinder_volume_m3(120.0, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    ratios = []
    for i in range(x.speed_rpm.size):
        f = peak_frequency_Hz(acoustic[i, win], dt)
        m = trapped_mass_draper_kg(sol.p_Pa[i, mid], V, f, sol.gamma[i, mid], g.bore_m, BESSEL_10)
        ratios.append(m / sol.mass_trapped_kg[i])
    assert 0.55 < np.median(ratios) < 0.85
    assert np.median(ratios) == pytest.approx((BESSEL_10 / engine.hidden.k_eff) ** 2, rel=0.03)


@pytest.mark.parametrize("name", ["cell-A", "cell-B", "engine-7", "test-engine"])
def test_engine_constants_are_real_engine_like_and_depend_on_the_name_only(name):
    h = hidden_constants(name)
    assert h == hidden_constants(name)
    assert 1.95 <= h.k_eff <= 2.45  # real traces: about 2.2, never the textbook 1.8412
    # the bowl raises k_b by 15-45 % at TDC, fading with piston distance: < 1 % at 90 deg
    tdc, far = bessel_factor(Engine(name), np.array([0.0, 90.0])) / h.k_eff
    assert 1.15 - 0.05 <= tdc <= 1.45 + 0.05  # plus the small linear slope term
    assert abs(far - 1.0 - h.k_slope * (geometry.piston_distance_m(90.0, 0.0883, 0.1405) / 0.0883 - 0.5)) < 0.01
    assert 5000.0 <= h.mount_line_Hz <= 14000.0 and 5000.0 <= h.mount_line2_Hz <= 14000.0
    assert 12000.0 <= h.noise_band_Hz <= 25000.0
    assert hidden_constants(name) != hidden_constants(name + "x")


def test_mount_line_is_in_every_stroke_and_the_mode_only_after_combustion():
    # one mount line and a noise band, as on the 86 mm engine of the method notes (the draws: test_simulator_engines.py)
    h = dataclasses.replace(hidden_constants("test-engine"), mount_line_Hz=7500.0, mount_line_bar=0.02, mount_line2_bar=0.0,
                            noise_band_Hz=16000.0, noise_band_bar=0.025, mode20_dominant=False, mode20_ratio=0.3)
    engine = Engine("test-engine", hidden_override=h)
    x = inputs(B=16)
    sol = solve_cycles(engine, x)
    rng = np.random.default_rng(5)
    layout = TraceLayout()
    trace, extras = synthesize(engine, sol, x.speed_rpm, np.ones(16, int), np.zeros(16), rng, layout, 0.0, 1)
    rest = trace - cubic_resample(sol.p_Pa * 1e-5, sol.theta_deg, layout.theta_deg)
    theta = layout.theta_deg
    dt = 0.1 / (6.0 * 2000.0)
    comp = (theta >= -120.0) & (theta < -40.0)
    expa = (theta >= 30.0) & (theta < 110.0)
    band = lambda f: (f > 3000) & (f < 12000)  # noqa: E731
    f = np.fft.rfftfreq(1 << 14, dt)
    lines, excitation_ratio = [], []
    for i in range(16):
        spec_c = np.abs(np.fft.rfft(rest[i, comp] * np.hanning(comp.sum()), 1 << 14))
        spec_e = np.abs(np.fft.rfft(rest[i, expa] * np.hanning(expa.sum()), 1 << 14))
        lines.append(f[band(f)][np.argmax(spec_c[band(f)])])
        if not extras.poorly_excited[i]:
            k = np.argmax(np.where(band(f), spec_e, 0.0))  # the line that dominates the expansion
            excitation_ratio.append(spec_e[k] / spec_c[k])
    # combustion excites the chamber mode: at its frequency the compression stroke is far weaker
    assert np.median(excitation_ratio) > 10.0
    assert np.median(lines) == pytest.approx(h.mount_line_Hz, rel=0.02)  # the fixed line rules compression
    high = f > 12000
    spec = np.abs(np.fft.rfft(rest[:, comp] * np.hanning(comp.sum()), 1 << 14, axis=1)).mean(axis=0)
    assert f[high][np.argmax(spec[high])] == pytest.approx(h.noise_band_Hz, abs=1000.0)


def test_poorly_excited_cycles_have_a_small_amplitude():
    engine = Engine("test-engine")
    x = inputs(B=400)
    sol = solve_cycles(engine, x)
    _, extras = synthesize(engine, sol, x.speed_rpm, np.ones(400, int), np.zeros(400), np.random.default_rng(1),
                           TraceLayout(), 0.0, 1)
    share = extras.poorly_excited.mean()
    assert 0.5 * engine.hidden.poor_excitation_share < share < 2.0 * engine.hidden.poor_excitation_share
    assert np.median(extras.excitation_bar[extras.poorly_excited]) < 0.2 * np.median(extras.excitation_bar[~extras.poorly_excited])


def test_the_steady_campaign_is_the_papers():
    points = programme.campaign("nominal")
    assert len(points) == 342  # 39 map points + 303 variations (Table 2)
    kinds = [p.kind for p in points]
    assert kinds.count("nominal") == 39
    assert {p.cluster for p in points if p.cluster is not None} == set(range(1, 13))
    # clusters without a range in Table 2 are not varied in that setting
    assert not [p for p in points if p.cluster == 1 and p.kind in ("EGR", "p_rail")]
    assert not [p for p in points if p.cluster == 12 and p.kind == "p_rail"]
    nominal = [p for p in points if p.kind == "nominal"]
    assert min(p.speed_rpm for p in nominal) == 1000 and max(p.speed_rpm for p in nominal) == 3000
    assert min(p.bmep_bar for p in nominal) == 2.5 and max(p.bmep_bar for p in nominal) > 20.0
    closed = programme.campaign("closed")
    assert "EGR" not in [p.kind for p in closed] and len(closed) == 342 - kinds.count("EGR")
    assert len(programme.campaign("nominal", points=5)) == 5
