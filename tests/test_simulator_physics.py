"""The simulator's physics against closed forms and against itself (gas law, Draper, isentrope, the exhaust)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from resotherm.recordings.simulator import programme, thermo
from resotherm.recordings.simulator.cycle import CycleInputs, solve_cycles
from resotherm.recordings.simulator.engine import Engine, hidden_constants
from resotherm.recordings.simulator.exhaust import ExhaustState, exhaust_segment, layout, thermocouple_tau_s
from resotherm.recordings.simulator.trace import TraceLayout, bessel_factor, cubic_resample, synthesize
from resotherm.stages.physics import gas, geometry
from resotherm.stages.physics.resonance import BESSEL_10, draper_frequency_Hz, trapped_mass_draper_kg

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
    # the burned fraction of the charge before combustion: what the simulator uses for c_v (its own gas, thermo.py)
    y_b = (R - thermo.R_AIR_J_PER_KG_K) / (thermo.R_PRODUCTS_J_PER_KG_K - thermo.R_AIR_J_PER_KG_K)
    assert 0.0 <= y_b <= y0 + 1e-9
    lnV = np.log(V)

    def dlnT_dtheta(th, lnT):
        dlnV = geometry.cylinder_volume_derivative_m3_per_deg(th, g.bore_m, g.stroke_m, g.conrod_m) / geometry.cylinder_volume_m3(
            th, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
        return -R / thermo.cv_mixture_J_per_kg_K(np.exp(lnT), y_b) * dlnV

    th = theta[sel]
    ref = solve_ivp(dlnT_dtheta, (th[0], th[-1]), [np.log(T0)], t_eval=th, rtol=1e-10, atol=1e-12, method="DOP853")
    T_ref = np.exp(ref.y[0])
    p_ref = sol.p_Pa[0, sel][0] * (T_ref / T0) * (V[0] / V)
    np.testing.assert_allclose(sol.p_Pa[0, sel], p_ref, rtol=5e-3)
    # and the local polytropic exponent -dlnp/dlnV is gamma(T) (p V^gamma constant, locally)
    with np.errstate(invalid="ignore", divide="ignore"):  # 0/0 exactly at TDC, masked below
        n_local = -np.gradient(np.log(sol.p_Pa[0, sel]), th) / np.gradient(lnV, th)
    gamma = 1.0 + R / thermo.cv_mixture_J_per_kg_K(sol.T_K[0, sel], y_b)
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


def _operating_point(B, speed, p_int, p_exh, fuel):
    full = lambda v: np.full(B, float(v))  # noqa: E731
    return CycleInputs(speed_rpm=full(speed), p_int_Pa=full(p_int), T_int_K=full(315.0), egr_fraction=full(0.0),
                       fuel_kg=np.broadcast_to(np.asarray(fuel, dtype=float), (B,)).copy(), soi_deg=full(-4.0),
                       p_rail_Pa=full(1000e5), p_exh_Pa=full(p_exh), T_wall_K=full(450.0), misfire=np.full(B, False))


def test_the_residual_is_the_gas_the_previous_exhaust_stroke_left_at_evc():
    """The truth's residual is m = p V / (R T) at EVC: p the pressure the trace shows there, T and R the end of the
    same cylinder's previous exhaust stroke (T_K, p_Pa at +360) taken isentropically to that pressure."""
    g = ENGINE.geometry
    B = 12
    cylinder = np.tile([1, 2], B // 2)
    fuel = np.where(np.arange(B) % 4 < 2, 10e-6, 40e-6)  # each cylinder alternates light and heavy cycles
    x = _operating_point(B, 1500.0, 1.6e5, 1.8e5, fuel)
    sol = solve_cycles(ENGINE, x, cylinder=cylinder)
    evc = g.evc_deg - 720.0  # the previous cycle's EVC, in this cycle's gas exchange
    i_evc = int(np.flatnonzero(sol.theta_deg == evc)[0])
    V_evc = geometry.cylinder_volume_m3(evc, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    p_evc = sol.p_Pa[:, i_evc]
    np.testing.assert_allclose(sol.p_evc_Pa, p_evc, rtol=1e-12)
    # the trace is the coarse pressure resampled: at EVC it shows the same pressure
    trace_p = cubic_resample(sol.p_Pa, sol.theta_deg, np.array([evc]))[:, 0]
    np.testing.assert_allclose(trace_p, p_evc, rtol=1e-3)
    prev = np.concatenate([[0, 1], np.arange(B - 2)])  # the same cylinder's previous cycle (the first: itself)
    R_end = sol.R_J_per_kg_K[prev, -1]
    y_end = (R_end - thermo.R_AIR_J_PER_KG_K) / (thermo.R_PRODUCTS_J_PER_KG_K - thermo.R_AIR_J_PER_KG_K)
    T_end, p_end = sol.T_K[prev, -1], sol.p_Pa[prev, -1]
    T_res = T_end * (p_evc / p_end) ** (R_end / thermo.cp_mixture_J_per_kg_K(T_end, y_end))
    np.testing.assert_allclose(sol.T_residual_K, T_res, rtol=5e-3)  # the pre-pass's grid and guess
    np.testing.assert_allclose(sol.R_residual_J_per_kg_K, R_end, rtol=1e-3)
    np.testing.assert_allclose(sol.mass_residual_kg, p_evc * V_evc / (R_end * T_res), rtol=5e-3)
    # meaningful: the previous cycle's state, not the cycle's own (a heavy cycle after a light one differs by far
    # more), and the end of the exhaust stroke, cooler than the 250-300 deg mean after a heavy cycle
    heavy_after_light = (fuel > 20e-6) & (fuel[prev] < 20e-6)
    assert np.all(sol.T_K[heavy_after_light, -1] > 1.2 * sol.T_residual_K[heavy_after_light])
    after_heavy = fuel[prev] > 20e-6
    assert np.all(sol.T_residual_K[after_heavy] < 0.97 * sol.T_exh_cyl_K[prev][after_heavy])
    # T = p V / (m R) still holds at EVO with the residual in the mass
    i_evo = int(np.flatnonzero(sol.theta_deg == g.evo_deg)[0])
    V_evo = geometry.cylinder_volume_m3(g.evo_deg, g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)
    m = sol.p_Pa[:, i_evo] * V_evo / (sol.R_J_per_kg_K[:, i_evo] * sol.T_K[:, i_evo])
    np.testing.assert_allclose(m, sol.mass_trapped_kg, rtol=1e-12)


def test_residual_share_is_a_few_percent_at_full_load_more_at_idle_and_rises_with_back_pressure():
    share = lambda sol: sol.mass_residual_kg / sol.mass_trapped_kg  # noqa: E731
    idle = share(solve_cycles(ENGINE, _operating_point(4, 800.0, 1.0e5, 1.05e5, 6e-6)))
    full = share(solve_cycles(ENGINE, _operating_point(4, 2000.0, 2.5e5, 2.3e5, 50e-6)))
    part = share(solve_cycles(ENGINE, _operating_point(4, 1500.0, 1.3e5, 1.4e5, 20e-6)))
    back = share(solve_cycles(ENGINE, _operating_point(4, 1500.0, 1.3e5, 2.2e5, 20e-6)))
    assert np.all((full > 0.015) & (full < 0.04)), full
    assert np.all((idle > 0.04) & (idle < 0.10)), idle
    assert np.all(idle > 1.5 * full)
    assert np.all(back > 1.1 * part), (part, back)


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


# ---------------------------------------------------------------- the simulator's own gas and exhaust
def test_simulator_imports_no_stage_and_no_runner():
    """The judge does not share the estimator's code: importing the whole simulator with every ``resotherm.stages``,
    ``resotherm.runner`` or CLI (``resotherm.cli``, ``resotherm.progress``) import refused must work (the import-linter
    contract checks the same statically)."""
    probe = (
        "import sys\n"
        "REFUSED = [['resotherm', 'stages'], ['resotherm', 'runner'], ['resotherm', 'cli'], ['resotherm', 'progress']]\n"
        "class Refuse:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[:2] in REFUSED:\n"
        "            raise ImportError('the simulator imported ' + name)\n"
        "sys.meta_path.insert(0, Refuse())\n"
        "import resotherm.recordings.simulator.writer, resotherm.recordings.simulator.exhaust\n"
        "import resotherm.recordings.simulator.sensors\n"
        "print(sorted(m for m in sys.modules if m.split('.')[:2] in REFUSED))\n"
    )
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", probe], cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_gas_properties_are_nasa_polynomials_close_to_but_not_the_estimators():
    """NASA-7 (GRI-Mech 3.0) species c_p against the JANAF tables (Chase 1998) to 0.5 %, and the mixtures within
    2.5 % of the estimator's Lapuerta fits: two independent writings of the same physics that agree, not one shared."""
    R = thermo.R_UNIVERSAL_J_PER_MOL_K
    janaf = {"N2": (29.125, 32.698), "O2": (29.387, 34.878), "H2O": (33.596, 41.268), "CO2": (37.220, 54.308)}  # J/(mol K) at 300, 1000 K
    for species, (c300, c1000) in janaf.items():
        lo = np.array(thermo._NASA7[species][0])
        assert R * thermo._poly(lo, 300.0) == pytest.approx(c300, rel=5e-3)
        assert R * thermo._poly(lo, 1000.0) == pytest.approx(c1000, rel=5e-3)
    assert thermo.R_AIR_J_PER_KG_K == pytest.approx(287.05, rel=1e-3)
    assert thermo.AF_STOICH == pytest.approx(14.5, rel=0.01)
    T = np.linspace(300.0, 2500.0, 50)
    for y in (0.0, 0.3, 1.0):
        mine, theirs = thermo.cp_mixture_J_per_kg_K(T, y), gas.cp_mixture_J_per_kg_K(T, y)
        assert np.max(np.abs(mine / theirs - 1.0)) < 0.025
        assert np.max(np.abs(mine / theirs - 1.0)) > 1e-4  # not the same formula
    # continuous where the two temperature ranges meet
    assert thermo.cp_mixture_J_per_kg_K(999.999, 0.5) == pytest.approx(thermo.cp_mixture_J_per_kg_K(1000.001, 0.5), rel=1e-4)


SEG = 400  # the writer's 4 s segments


def run_exhaust(engine, seconds, n_rpm=2000.0, mass_kg=1.0e-3, T_K=900.0, lam=2.0, warm=True, T_cool=361.0, T_amb=298.0,
                state=None, seed=0):
    """The exhaust at a constant point (every cylinder's events alike, evenly fired), in the writer's segments."""
    C = engine.geometry.cylinders
    t = np.arange(int(round(seconds / programme.DT_S))) * programme.DT_S
    period = 120.0 / n_rpm
    ev_t = np.concatenate([np.arange(c * period / C, t[-1] + programme.DT_S, period) for c in range(C)])
    ev_c = np.concatenate([np.full(np.arange(c * period / C, t[-1] + programme.DT_S, period).size, c + 1) for c in range(C)])
    full = lambda v: np.full(ev_t.size, float(v))  # noqa: E731
    events = {"t_s": ev_t, "cylinder": ev_c, "T_exh_K": full(T_K), "mass_kg": full(mass_kg), "imep_Pa": full(10e5), "lambda": full(lam)}
    state = state or ExhaustState(C, warm_start=warm)
    rng = np.random.default_rng(seed)
    parts = []
    for a in range(0, t.size, SEG):
        sl = slice(a, a + SEG)
        sel = (ev_t >= t[sl][0]) & (ev_t < t[sl][-1] + programme.DT_S)
        g = np.full(t[sl].size, 1.0)
        parts.append(exhaust_segment(engine, state, t[sl], n_rpm * g, T_cool * g, T_amb * g, 1.0 * g,
                                     {k: v[sel] for k, v in events.items()}, rng))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, state


def test_warm_exhaust_starts_at_its_equilibrium_and_cools_the_gas_on_the_way():
    """Warm start: the walls at the first point's equilibrium, so nothing drifts at a constant point; the gas cools
    from the blow-down temperature to the turbine, the walls lie between gas and cell, the housing warm."""
    out, state = run_exhaust(ENGINE, 120.0)
    T = out["t_turbine_true_K"]
    assert abs(T[-1] - T[0]) < 0.5 and abs(out["t_wall2_true_K"][-1] - out["t_wall2_true_K"][0]) < 0.5
    assert 900.0 > out["t_st_true_K"][-1] > T[-1] > out["t_wall2_true_K"][-1] > 298.0
    assert 800.0 < T[-1] < 880.0  # 20-100 K lost on the way (the first paper's engine: T_exp - T_ti of that order)
    tc = out["t_turbine_thermocouple_K"]
    assert abs(tc[-1] - tc[0]) < 0.5
    assert -40.0 < tc[-1] - T[-1] < 0.0  # reads low: radiation to the cooler wall and conduction along the sheath
    assert out["mdot_exh_true_kg_s"][-1] == pytest.approx(4 * 1.0e-3 * 2000.0 / 120.0, rel=1e-9)


def test_cold_exhaust_heats_from_the_cell_over_minutes():
    """Cold start (the WLTP's): walls, housing and thermocouple start at the cell's ambient; the manifold wall takes
    minutes, the housing longer, and the turbine-inlet gas rises towards the warm equilibrium."""
    out, state = run_exhaust(ENGINE, 900.0, warm=False, T_cool=300.0)
    warm, _ = run_exhaust(ENGINE, 4.0, T_cool=300.0)
    wall, housing, T = out["t_wall2_true_K"], out["t_housing_true_K"], out["t_turbine_true_K"]
    assert wall[0] == pytest.approx(298.0, abs=0.5) and housing[0] == pytest.approx(298.0, abs=0.5)
    assert out["t_turbine_thermocouple_K"][0] < 310.0
    i60, i300 = int(60 / programme.DT_S), int(300 / programme.DT_S)
    frac = lambda x, i: (x[i] - x[0]) / (warm[k][0] - x[0])  # noqa: E731
    for k, x in (("t_wall2_true_K", wall), ("t_housing_true_K", housing)):
        assert 0.05 < frac(x, i60) < 0.8  # not a step, not a year: a time constant of minutes
        assert frac(x, -1) > 0.75
    assert frac(housing, i300) < frac(wall, i300)  # the heavy housing lags the manifold
    assert T[0] < T[i300] < T[-1] < warm["t_turbine_true_K"][0] + 1.0


def test_thermocouple_time_constant_comes_from_a_cross_flow_nusselt():
    """2-5 s at mid flow (the paper's 3.1 s), faster at high flow (tau ~ Re^-0.5), and temperature-dependent."""
    lay = layout(ENGINE)
    d = ENGINE.hidden.probe.diameter_mm * 1e-3
    mid = float(thermocouple_tau_s(0.06 * ENGINE.geometry.size, lay.D_m, 850.0, d))
    # the paper's 3.1 s is a 1.8-2.6 mm sheath's: tau = rho c d / (4 h) with h ~ d^(m - 1), so tau ~ d^(2 - m), m 0.5-0.6
    assert 2.0 * (d / 2.2e-3) ** 1.4 < mid < 5.5 * (d / 2.2e-3) ** 1.5
    fast = float(thermocouple_tau_s(0.24 * ENGINE.geometry.size, lay.D_m, 850.0, d))
    assert 0.4 < fast / mid < 0.65  # 4x the flow: tau / 4^0.5 within the Reynolds exponent's range 0.3-0.6
    assert thermocouple_tau_s(0.06, lay.D_m, 650.0, d) != pytest.approx(mid, rel=0.01)
    # the thermocouple's step response after a load step: 63 % within 1.5 x that constant (radiation speeds it up)
    base, state = run_exhaust(ENGINE, 60.0, mass_kg=0.8e-3, T_K=800.0)
    step, _ = run_exhaust(ENGINE, 30.0, mass_kg=0.8e-3, T_K=900.0, state=state)
    tc, gas_T = step["t_turbine_thermocouple_K"], step["t_turbine_true_K"]
    i63 = int(np.argmax(tc - tc[0] > 0.63 * (tc[-1] - tc[0])))
    tau_here = float(thermocouple_tau_s(4 * 0.8e-3 * 2000 / 120, lay.D_m, gas_T[-1], d)) * ENGINE.hidden.probe.capacity_factor
    assert 0.5 * tau_here < i63 * programme.DT_S < 1.5 * tau_here


def test_heat_loss_depends_on_speed_and_load_in_no_bilinear_way():
    """The gas's cooling from the blow-down to the turbine, written as the estimator's k = -ln(ratio) c_p m_dot^0.2 with
    the coolant as its wall: a bilinear surface in (speed, load) fitted over a 4 x 4 grid leaves a residual
    (pulsation, gas conductivity and radiation are not bilinear), and the effective k varies over the map."""
    ks, X = [], []
    for n in (1000.0, 1800.0, 2600.0, 3400.0):
        for load in (0.25, 0.5, 0.75, 1.0):
            m, T = (0.5 + 0.7 * load) * 1e-3, 650.0 + 500.0 * load
            out, _ = run_exhaust(ENGINE, 4.0, n_rpm=n, mass_kg=m, T_K=T, lam=1.3 + 2.0 * (1 - load))
            mdot = out["mdot_exh_true_kg_s"][-1]
            cp = float(thermo.cp_mixture_J_per_kg_K(T, thermo.burned_fraction_from_lambda(1.3 + 2.0 * (1 - load))))
            ratio = (out["t_turbine_true_K"][-1] - 361.0) / (T - 361.0)
            ks.append(-np.log(ratio) * cp * mdot**0.2)
            X.append((1.0, n, load, n * load))
    ks, X = np.array(ks), np.array(X)
    coef, *_ = np.linalg.lstsq(X, ks, rcond=None)
    resid = ks - X @ coef
    assert ks.max() / ks.min() > 1.15
    assert np.sqrt(np.mean(resid**2)) / ks.mean() > 0.002


def test_the_exhausted_mass_is_the_net_outflow():
    """Mass balance of the exhaust event: what leaves EVO..360 is the trapped mass less what the cylinder still holds at
    the gas-exchange TDC (p V / (R T) there), fired or motored; the port's pulsation pushing gas back and out again
    does not count twice (it did: 1.15 x the trapped mass on motored WLTP cycles)."""
    g = ENGINE.geometry
    for misfire in (False, True):
        sol = solve_cycles(ENGINE, inputs(B=4, misfire=misfire))
        V_end = geometry.cylinder_volume_m3(np.array([360.0]), g.bore_m, g.stroke_m, g.conrod_m, g.compression_ratio)[0]
        m_end = sol.p_Pa[:, -1] * V_end / (sol.R_J_per_kg_K[:, -1] * sol.T_K[:, -1])
        np.testing.assert_allclose(sol.mass_exhausted_kg, sol.mass_trapped_kg - m_end, rtol=1e-9)
        assert ((sol.mass_exhausted_kg > 0.8 * sol.mass_trapped_kg) & (sol.mass_exhausted_kg < sol.mass_trapped_kg)).all()
