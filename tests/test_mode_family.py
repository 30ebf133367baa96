"""The mode family (issue 31): which line is the chamber's (1,0) is decided over the cycles of a condition from
how the lines follow the gas, and every cycle is read with it.

Closed-form traces as in ``test_any_engine.py`` (gas law with a known mass, a (1,0) mode at Draper's frequency
with an effective k_b of 2.2), with what measured traces show: a structural line stronger than the chamber
modes that combustion excites but that keeps its frequency, a (2,0) partner that a bowl pulls 5-10 % below the
flat chamber's ratio, and cycles that show only part of the family.
"""

import numpy as np
import polars as pl
import pytest

from test_any_engine import K_TRUE, R, chain, gas_law_cycle, geometry

from resotherm.ingest.recording import PressureBatch
from resotherm.stages.physics import gas, modes
from resotherm.stages.physics.resonance import BESSEL_10

RATIO_BOWL = 1.55  # (2,0)/(1,0) of a bowl-shaped chamber (the flat chamber's: 1.659)


def trace(engine, res_deg, rpm, cycles, *, a10, a20=None, structural=None, T_window_K=1100.0, k_true=K_TRUE,
          chamber_follows=True, seed=0):
    """(PressureBatch, true mass kg) of one cylinder. ``a10`` / ``a20``: per-cycle amplitudes (bar) of the (1,0) mode
    and of its (2,0) partner at RATIO_BOWL; ``structural``: (frequency Hz, amplitude bar) of a line combustion
    excites but that keeps its frequency. ``chamber_follows=False`` holds the (1,0) at its mid-window frequency."""
    rng = np.random.default_rng(seed)
    theta, t, dt, T, p_bar, m = gas_law_cycle(engine, res_deg, rpm, T_window_K)
    p = np.repeat(p_bar[None, :], cycles, axis=0)
    c = np.sqrt(gas.gamma_from_lambda(T, 2.0) * R * T)
    f10 = k_true * c / (np.pi * engine.bore_m)
    if not chamber_follows:
        f10 = np.full(theta.size, f10[np.argmin(np.abs(theta - 115.0))])
    on = theta >= 10.0
    phase = np.cumsum(np.where(on, f10, 0.0)) * dt
    env = np.where(on, np.exp(-np.clip(t - t[np.argmax(on)], 0.0, None) / 6e-3), 0.0)
    psi = rng.uniform(0, 1, (cycles, 3))
    a10 = np.broadcast_to(np.asarray(a10, dtype=float), (cycles,))[:, None]
    p += a10 * env * np.sin(2 * np.pi * (phase + psi[:, :1]))
    if a20 is not None:
        a20 = np.broadcast_to(np.asarray(a20, dtype=float), (cycles,))[:, None]
        p += a20 * env * np.sin(2 * np.pi * (phase * RATIO_BOWL + psi[:, 1:2]))
    if structural is not None:
        f_s, a_s = structural
        ring = np.where(on, np.exp(-np.clip(t - t[np.argmax(on)], 0.0, None) / 12e-3), 0.0)  # rings longer than the gas
        p += a_s * ring * np.sin(2 * np.pi * (f_s * t + psi[:, 2:3]))
    p += 0.004 * rng.standard_normal(p.shape) + 0.4
    duration = 720.0 / (6.0 * rpm)
    batch = PressureBatch(1, -360.0, res_deg, np.arange(cycles), np.arange(cycles, dtype=np.int64) * int(duration * 1e9),
                          np.full(cycles, duration), np.zeros(cycles, bool), p.astype(np.float32))
    return batch, m


def f10_window_Hz(engine, T_K=1100.0):
    return K_TRUE * np.sqrt(gas.gamma_from_lambda(T_K, 2.0) * R * T_K) / (np.pi * engine.bore_m)


@pytest.mark.parametrize("bore, res, rpm", [(86.0, 0.2, 1800.0), (104.0, 0.2, 1500.0)])
def test_a_structural_line_stronger_than_the_mode_inside_the_band_does_not_take_the_reading(bore, res, rpm):
    engine = geometry(bore)
    f_struct = 1.3 * f10_window_Hz(engine)  # where a hotter gas's (1,0) could be: inside the admissible range
    batch, m_true = trace(engine, res, rpm, 40, a10=0.3, a20=0.15, structural=(f_struct, 1.2))
    out = chain(batch, engine)
    lines = np.asarray(out["lines_Hz"].to_numpy())
    assert (np.abs(lines[:, 0] / f_struct - 1.0) < 0.03).mean() > 0.8  # it is the strongest line
    assert (out["mode"] == "1,0").mean() >= 0.9
    assert out["family_k_eff"].median() == pytest.approx(K_TRUE, rel=0.10)  # k_eff at the bracket's mass, not the truth's
    assert out["resonance_valid"].mean() >= 0.85
    assert out["mass_raw_kg"].median() / m_true == pytest.approx((BESSEL_10 / K_TRUE) ** 2, rel=0.06)
    labels = np.array([s.split(";") for s in out["lines_mode"]])
    at_struct = np.abs(lines / f_struct - 1.0) < 0.03
    assert set(labels[at_struct]) <= {"fixed", "other", "drifting"}  # never read as a mode


def test_a_steady_point_where_each_cycle_shows_part_of_the_family_reads_one_mass():
    engine = geometry(104.0)
    n = 60
    shows_10 = np.arange(n) % 3 != 0  # a third of the cycles show only the (2,0) partner, the rest only the (1,0)
    batch, m_true = trace(engine, 0.2, 1500.0, n, a10=np.where(shows_10, 0.5, 0.0), a20=np.where(shows_10, 0.0, 0.5))
    out = chain(batch, engine)
    valid = out.filter(pl.col("resonance_valid"))
    assert out["resonance_valid"].mean() >= 0.85
    assert set(valid["mode"].to_list()) == {"1,0", "2,0"}
    # the partner is read with the family's own measured ratio: one mass, not two clusters a ratio^2 apart
    assert out["family_ratio"].median() == pytest.approx(RATIO_BOWL, rel=0.02)
    by_mode = valid.group_by("mode").agg(pl.col("mass_raw_kg").median()).sort("mode")["mass_raw_kg"].to_numpy()
    assert by_mode[1] / by_mode[0] == pytest.approx(1.0, abs=0.03)
    q25, q75 = np.quantile(valid["mass_raw_kg"].to_numpy(), [0.25, 0.75])
    assert (q75 - q25) / np.median(valid["mass_raw_kg"].to_numpy()) < 0.04
    assert valid["mass_raw_kg"].median() / m_true == pytest.approx((BESSEL_10 / K_TRUE) ** 2, rel=0.06)


@pytest.mark.parametrize("rpm", [1000.0, 1800.0])
def test_a_line_that_does_not_follow_the_gas_is_never_valid(rpm):
    engine = geometry(86.0)
    # a combustion-excited line at the (1,0)'s mid-window frequency, held there while the gas cools
    batch, _ = trace(engine, 0.2, rpm, 40, a10=0.6, chamber_follows=False)
    out = chain(batch, engine)
    assert not out["resonance_valid"].any()
    assert set(out["resonance_reason"].to_list()) <= {"not_gas_following", "mode_unconfirmed"}
    # the slope of log f on log sqrt(gamma p V): at 1,000 rpm each cycle's window holds enough of the gas's change to
    # read it, and a fixed line's is near 0; at 1,800 rpm (four slices, gamma p V 5.6 % apart) one cycle cannot tell
    # (NaN), and the condition's pooled track, which keeps no window where it follows the gas, rejects the line
    beta = out["line_gas_following"].to_numpy()
    if rpm < 1500.0:
        assert (np.abs(beta) < 0.5).mean() > 0.8
    else:
        assert np.isnan(beta).all()


def test_a_cycle_that_fits_no_member_of_the_family_is_mode_unconfirmed():
    engine = geometry(95.8)
    n = 60
    odd = (np.arange(n) >= 40) & (np.arange(n) % 2 == 0)  # late cycles whose only line is at 1.25 x the family's k_eff
    batch, _ = trace(engine, 0.1, 1600.0, n, a10=np.where(odd, 0.0, 0.5))
    other, _ = trace(engine, 0.1, 1600.0, n, a10=0.5, k_true=1.25 * K_TRUE, seed=1)
    samples = np.where(odd[:, None], other.samples, batch.samples)
    batch = PressureBatch(1, batch.start_angle_deg, batch.resolution_deg, batch.cycle, batch.log_time_ns,
                          batch.duration_s, batch.pegged, samples)
    out = chain(batch, engine)
    assert (out.filter(pl.Series(odd))["resonance_reason"] == "mode_unconfirmed").all()
    assert out.filter(pl.Series(~odd))["resonance_valid"].mean() >= 0.9


def test_the_k_eff_of_a_chamber_mode_is_its_bessel_root_and_a_fixed_lines_drifts_with_the_gas():
    # closed form: f = k sqrt(gamma p V / m) / (pi D) gives back k in every slice; a fixed f drifts as T^-1/2
    bore, m = 0.1, 1.2e-3
    V = np.linspace(3e-4, 7e-4, 12)
    T = 1300.0 * (V[0] / V) ** 0.3
    p = m * R * T / V
    gamma = gas.gamma_from_lambda(T, 2.0)
    f_mode = 2.3 * np.sqrt(gamma * p * V / m) / (np.pi * bore)
    k = modes.k_eff(np.stack([f_mode, np.full(12, f_mode[6])])[None], p, V, m, gamma, bore)
    med, share, drift = modes.line_tracks(k, 0.02)
    assert med[0, 0] == pytest.approx(2.3, rel=1e-9) and share[0, 0] == 1.0 and abs(drift[0, 0]) < 1e-9
    assert drift[0, 1] == pytest.approx(-0.5 * np.log(T[-1] / T[0]), rel=0.1)  # a least-squares slope, not the ends
    beta, se = modes.gas_following(np.stack([f_mode, np.full(12, f_mode[6])]), gamma * p * V, 0.01)
    assert beta == pytest.approx([1.0, 0.0], abs=1e-9) and se == pytest.approx([0.0, 0.0], abs=1e-6)


def test_a_cycle_with_missing_samples_in_its_window_is_invalid_with_its_reason():
    engine = geometry(86.0)
    batch, _ = trace(engine, 0.2, 1800.0, 30, a10=0.6, a20=0.2)
    samples = batch.samples.copy()
    theta = batch.start_angle_deg + batch.resolution_deg * np.arange(samples.shape[1])
    samples[5, np.argmin(np.abs(theta - 110.0))] = np.nan  # one lost sample inside the analysis window
    samples[9, np.argmin(np.abs(theta - 300.0))] = np.nan  # one in the exhaust stroke, outside both windows
    batch = PressureBatch(1, batch.start_angle_deg, batch.resolution_deg, batch.cycle, batch.log_time_ns,
                          batch.duration_s, batch.pegged, samples)
    out = chain(batch, engine)
    assert out["resonance_reason"][5] == "missing_samples" and not out["resonance_valid"][5]
    assert out["resonance_valid"][9]  # the resonance never read that sample
    assert out["resonance_valid"].mean() >= 0.9


def test_a_chamber_modes_slope_against_the_gas_is_drapers_and_its_mass_does_not_move_with_speed():
    """A slice spans 10-40 deg, where p falls by a third: the gas its spectrum saw is the window-weighted mean of p V,
    not the centre's V times the mean p. With the latter the slope read 0.70 at 3,000 rpm and 0.95 at 1,000, and the
    mass 8 % apart between the two speeds: now Draper's 1 within 0.05 at both, the masses within 0.5 %."""
    engine = geometry(100.0)
    masses = []
    for rpm in (1000.0, 3000.0):
        batch, m = trace(engine, 0.1, rpm, 30, a10=np.full(30, 0.5))
        out = chain(batch, engine)
        assert out["resonance_valid"].all()
        assert abs(float(np.median(out["line_gas_following"].to_numpy())) - 1.0) < 0.05, rpm
        masses.append(float(np.median(out["mass_raw_kg"].to_numpy())) / m)
    assert abs(masses[1] / masses[0] - 1.0) < 0.005


def test_the_window_is_where_the_pooled_mode_keeps_its_k_eff_as_the_gas_cools():
    """An early-distorted mode: k_eff 12 % low and rising 3 % a slice, then flat (the bowl's effect faded), while the
    gas cools 1 % a slice. The window is the flat run; a line fixed in Hz (its k_eff rises as the gas cools) keeps no
    window; a run shorter than two slices is none."""
    x = -0.01 * np.arange(10.0)[None, :]  # 0.5 log(gamma p V) per slice
    rising = np.array([[-0.12, -0.09, -0.06, -0.03, 0.0, 0.0, 0.001, -0.001, 0.0, 0.0]])
    window = modes.flat_window(rising, x, np.log1p(0.15), 0.5)
    assert window[0].tolist() == [False] * 4 + [True] * 6
    fixed = -(x - x.mean())  # keeps its frequency: k_eff = f / sqrt(gamma p V / m) moves against the gas
    assert not modes.flat_window(fixed, x, np.log1p(0.15), 0.5).any()
    gaps = rising.copy()
    gaps[0, [5, 7]] = np.nan  # angle bins no slice reached at this speed: skipped, not a break
    assert modes.flat_window(gaps, x, np.log1p(0.15), 0.5)[0].tolist() == [False] * 4 + [True] * 6
    lone = np.full((1, 10), np.nan)
    lone[0, 4] = 0.0
    assert not modes.flat_window(lone, x, np.log1p(0.15), 0.5).any()


def test_a_fixed_line_just_above_the_mode_over_a_short_window_is_never_read_as_it():
    """A structural line 12 % above the (1,0), three times as strong, on a 120 mm bore at 0.4 deg with EVO at 127 deg:
    the window holds two to four slices, where one cycle's slope against the gas is 0.3-0.6 uncertain and a fixed
    line passes its own test. The condition's slope at the line's k_eff, pooled over the cycles, reads it fixed: the
    chain reads the (1,0) or nothing (before the pooled test: the fixed line on most valid cycles)."""
    engine = geometry(120.0, evo_deg=127.0)
    rng = np.random.default_rng(3)
    n = 120
    a10 = 0.25 * np.exp(0.5 * rng.standard_normal(n))  # a factor of three cycle to cycle
    f_struct = 1.12 * f10_window_Hz(engine)
    batch, _ = trace(engine, 0.4, 1550.0, n, a10=a10, structural=(f_struct, 0.75), seed=3)
    out = chain(batch, engine)
    valid = out.filter(pl.col("resonance_valid"))
    on_struct = (np.abs(valid["line_Hz"].to_numpy() / f_struct - 1.0) < 0.04).mean() if valid.height else 0.0
    assert on_struct <= 0.05
    at_struct = out.filter((pl.col("line_Hz") / f_struct - 1.0).abs() < 0.04)
    assert at_struct.height > 0 and not at_struct["resonance_valid"].any()
    pooled = at_struct["line_gas_following_pooled"].drop_nans().drop_nulls().to_numpy()
    assert pooled.size and np.median(pooled) < 0.3  # the fixed line's pooled slope: near a fixed line's 0


def test_the_pooled_slope_tells_a_fixed_line_from_the_mode_that_one_cycle_cannot():
    """Closed form: 300 cycles, each with a chamber mode at k_eff 2.0 (slope 1) and a fixed line at 2.3 (slope 0),
    each cycle's slope 0.4 uncertain. Pooled by k_eff over the cycles (forgetting 1 - 1/250), each reads its own slope
    to about 0.05 and its error from its own scatter; no slope where no line was."""
    rng = np.random.default_rng(0)
    n = 300
    k = np.tile([2.0, 2.3, np.nan], (n, 1))
    beta = np.stack([1.0 + 0.4 * rng.standard_normal(n), 0.4 * rng.standard_normal(n), np.full(n, np.nan)], axis=1)
    se = np.full((n, 3), 0.4)
    at = np.tile([2.0, 2.3, 3.0], (n, 1))
    sums = [modes.near_sum(modes.pooled(modes.line_evidence(k[:, :, None], q, 1.5),
                                        1.0 - 1.0 / 250.0)[0], at, 0.05)
            for q in modes.slope_weights(beta, se, 0.25)]
    mean, u = modes.pooled_slope(*sums, 0.02)
    assert abs(mean[-1, 0] - 1.0) < 0.1 and abs(mean[-1, 1]) < 0.1
    assert 0.02 <= u[-1, 0] <= 0.06 and 0.02 <= u[-1, 1] <= 0.06  # about 0.4 / sqrt(n_eff), n_eff ~ 130
    assert np.isnan(mean[-1, 2]) and np.isnan(mean[0, 0])  # nothing at 3.0; one cycle is not a condition


def test_a_weakly_excited_line_at_the_familys_own_k_eff_is_read_and_by_its_ratio_alone_it_is_not():
    """A third of the cycles carry, at the mirrored compression angles (before the pegging's window), a tone at the
    (1,0)'s own frequency almost as strong as the mode after combustion (a compression-stroke line, noise in the band):
    their excitation ratio is 1.0-1.4, below the 1.5 a line needs on its own. At the family's own k_eff the pooled
    evidence names the line, and such a cycle is read, with the mass of the others; by the ratio alone it is not."""
    engine = geometry(95.8)
    n = 60
    weak = np.arange(n) % 3 == 0
    batch, _ = trace(engine, 0.1, 1600.0, n, a10=np.full(n, 0.5), seed=4)
    theta = batch.start_angle_deg + batch.resolution_deg * np.arange(batch.samples.shape[1])
    dt = batch.resolution_deg / (6.0 * 1600.0)
    phase = np.random.default_rng(1).uniform(0.0, 2.0 * np.pi, (n, 1))
    tone = 0.12 * np.sin(2 * np.pi * f10_window_Hz(engine) * dt * np.arange(theta.size)[None, :] + phase)
    tone *= (theta > -140.0) & (theta < -101.0)
    samples = batch.samples + np.where(weak[:, None], tone, 0.0).astype(np.float32)
    batch = PressureBatch(1, batch.start_angle_deg, batch.resolution_deg, batch.cycle, batch.log_time_ns,
                          batch.duration_s, batch.pegged, samples)
    out = chain(batch, engine)
    ratio = out["excitation_ratio"].to_numpy()
    assert 1.0 <= np.median(ratio[weak]) < 1.5 <= np.median(ratio[~weak])  # the weak cycles fail the ratio on their own
    assert out.filter(pl.Series(weak))["resonance_valid"].mean() >= 0.9
    m = out["mass_raw_kg"].to_numpy()
    assert np.median(m[weak]) / np.median(m[~weak]) == pytest.approx(1.0, abs=0.01)
    strict = chain(batch, engine, min_member_excitation_ratio=1.5)  # the ratio alone: the weak cycles are lost
    assert strict.filter(pl.Series(weak))["resonance_valid"].mean() <= 0.1
    assert set(strict.filter(pl.Series(weak))["resonance_reason"].to_list()) == {"not_excited"}


def test_a_pooled_slope_near_zero_is_a_fixed_line_and_one_rising_against_the_gas_is_not():
    """The pooled test rejects what keeps its frequency, not what the bowl distorts: a slope of 0.1 known to 0.02 is a
    structural line's; -1.0 (a mode whose frequency rises against the gas until the bowl's effect fades), Draper's 0.9,
    and a slope of 0.2 known only to 0.3 (it may be Draper's) are not; NaN (nothing pooled) is not."""
    beta = np.array([0.1, -0.15, -1.0, 0.9, 0.2, np.nan])
    se = np.array([0.02, 0.03, 0.05, 0.02, 0.3, np.nan])
    assert modes.keeps_its_frequency(beta, se, 0.25, 0.5).tolist() == [True, True, False, False, False, False]


def test_a_modes_k_eff_repeats_over_points_where_a_fixed_lines_hz_does():
    """Two steady points, 60 cycles each, the gas 20 % hotter (in c) in the second: a chamber line keeps its k_eff (2.2,
    1 % scatter) while its Hz moves with the gas; a structural line keeps its Hz (4,000 Hz, 0.5 % scatter) while its
    k_eff moves. Within the first point the two measures tie for either line (neither shows a mode); in the second,
    over the window's memory of 1,000 cycles, the chamber line's k_eff clusters clearly tighter than its Hz (by more
    than REPEAT_MARGIN), the fixed line's not."""
    from resotherm.stages.trapped_mass import REPEAT_MARGIN, TrappedMassParams, _repeatability

    rng = np.random.default_rng(2)
    n = 60
    c = np.r_[np.full(n, 1.0), np.full(n, 1.2)]  # the speed of sound, relative
    k_mode = 2.2 * np.exp(0.01 * rng.standard_normal(2 * n))
    f_fixed = 4000.0 * np.exp(0.005 * rng.standard_normal(2 * n))
    k = np.stack([k_mode, f_fixed / (2000.0 * c)], axis=1)  # (cycles, lines)
    f = np.stack([k_mode * 2000.0 * c, f_fixed], axis=1)
    sharp_k, sharp_f = _repeatability(k, f, np.ones((2 * n, 2), bool), float(np.log(1000.0)), TrappedMassParams(),
                                      1.0 - 1.0 / 1000.0, {})
    ratio = sharp_k / sharp_f
    assert np.all(np.abs(np.log(ratio[20:n])) < np.log(REPEAT_MARGIN))  # a tie within one point
    assert np.all(ratio[n + 20:, 0] > REPEAT_MARGIN) and np.all(ratio[n + 20:, 1] < 1.0)
