"""Resonance tracking and the trapped mass (eq. 1): closed forms, then the simulator's truth."""

import numpy as np
import polars as pl
import pytest
from scipy.stats import mannwhitneyu

from resotherm.ingest.recording import PressureBatch, Recording
from resotherm.recordings import SAMPLES_DIR
from resotherm.recordings.simulator.engine import Engine, hidden_constants
from resotherm.recordings.simulator.trace import bessel_factor
from resotherm.recordings.simulator.writer import SimulationOptions, simulate
from resotherm.stages.cycle_metrics import CycleMetricsParams, cycle_metrics
from resotherm.stages.pegging import PeggingParams, pegging
from resotherm.stages.physics import gas
from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.physics.resonance import BESSEL_10, draper_frequency_Hz
from resotherm.stages.resonance import ResonanceParams, resonance
from resotherm.stages.trapped_mass import TrappedMassParams, draper_temperature_K, trapped_mass

ENGINE = EngineGeometry.from_metadata({"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5",
                                       "compression_ratio": "17", "firing_order": "1-3-4-2", "evo_deg": "150",
                                       "ivc_deg": "-150"})
THETA = -360.0 + 0.1 * np.arange(7200)
DURATION = 0.06  # 2000 rpm: 120 kHz sampling


def synthetic_batch(expansion: np.ndarray) -> PressureBatch:
    return PressureBatch(1, -360.0, 0.1, np.arange(expansion.shape[0]), np.zeros(expansion.shape[0], np.int64),
                         np.full(expansion.shape[0], DURATION), np.zeros(expansion.shape[0], bool),
                         expansion.astype(np.float32))


def test_a_known_chirp_comes_back_to_half_a_percent():
    t = np.arange(7200) * DURATION / 7200
    win = (THETA >= 90) & (THETA < 140)
    t0 = t[win][0]
    # 7000 Hz falling by 600 Hz over the window: f(t) = f0 + a (t - t0)
    f0, a = 7000.0, -600.0 / (t[win][-1] - t0)
    phase = 2 * np.pi * (f0 * (t - t0) + 0.5 * a * (t - t0) ** 2)
    p = 5.0 + np.where(THETA >= 20, 0.2 * np.sin(phase), 0.0)
    out = resonance(synthetic_batch(p[None, :]), ENGINE, ResonanceParams())
    used = np.isfinite(out["theta_slices_deg"][0])  # the slices of the window (the rest is padding)
    assert used.sum() >= 5
    t_c = (out["theta_slices_deg"][0][used] + 360.0) * DURATION / 720.0  # each slice's centre
    expected = f0 + a * (t_c - t0)
    np.testing.assert_allclose(out["f_slices_Hz"][0][used], expected, rtol=5e-3)
    assert out["quality"][0] < 0.1
    assert out["lines_slope_Hz_per_deg"][0, 0] < 0  # falls as the gas cools


def test_the_fixed_line_of_every_stroke_does_not_win_over_a_weaker_chamber_mode():
    t = np.arange(7200) * DURATION / 7200
    line = 0.05 * np.sin(2 * np.pi * 7700.0 * t)  # in compression and expansion alike
    mode = np.where(THETA >= 20, 0.02 * np.sin(2 * np.pi * 6000.0 * t), 0.0)  # only after combustion
    p = 5.0 + line + mode
    out = resonance(synthetic_batch(p[None, :]), ENGINE, ResonanceParams())
    assert np.nanmedian(out["f_slices_Hz"][0]) == pytest.approx(6000.0, rel=5e-3)
    assert out["lines_excitation"][0, 0] > TrappedMassParams().min_excitation_ratio
    motored = resonance(synthetic_batch((5.0 + line)[None, :]), ENGINE, ResonanceParams())
    # a clean line, but nothing combustion excited: no line passes the excitation test
    assert (motored["lines_excitation"][0] < TrappedMassParams().min_excitation_ratio).all()


def test_draper_temperature_inverts_draper_with_gamma_of_t():
    T = np.array([700.0, 1000.0, 1400.0, 1900.0])
    gamma = gas.gamma_from_lambda(T, 1.6)
    f = draper_frequency_Hz(T, gamma, 286.0, ENGINE.bore_m, BESSEL_10)
    np.testing.assert_allclose(draper_temperature_K(f, ENGINE.bore_m, BESSEL_10, 286.0, 1.6, iterations=12), T, rtol=1e-6)


def masses(path, k_b_factor=1.0):
    rec = Recording(path)
    cm, rs = [], []
    for b in rec.stream():
        cm.append(pl.DataFrame(cycle_metrics(b, ENGINE, CycleMetricsParams())))
        rs.append(pl.DataFrame(resonance(b, ENGINE, ResonanceParams())))
    can, info = rec.can_tables(), {"first_log_time_ns": rec.first_log_time_ns}
    cycles = pegging(pl.concat(cm), can, info, PeggingParams())["cycles"]
    mass = trapped_mass(pl.concat(rs), cycles, can, info, ENGINE, TrappedMassParams(k_b_factor=k_b_factor))["mass"]
    truth = pl.read_parquet(str(path).replace(".mcap", ".truth.parquet"))
    return mass.join(truth.select("cylinder", "cycle", "mass_true_kg", "poorly_excited", "misfire"), on=["cylinder", "cycle"])


def auc(score, positive):
    u = mannwhitneyu(score[positive], score[~positive]).statistic / (positive.sum() * (~positive).sum())
    return float(u)


def test_quality_and_excitation_separate_well_from_poorly_excited_cycles():
    j = masses(SAMPLES_DIR / "steady-2pt.mcap")
    poor = j["poorly_excited"].to_numpy()
    assert 0.1 < poor.mean() < 0.4
    assert 1.0 - auc(j["quality"].to_numpy(), ~poor) >= 0.9  # low quality index = well excited; the goal 0.9
    assert auc(j["excitation_ratio"].to_numpy(), ~poor) >= 0.9


def test_uncalibrated_mass_is_off_like_on_a_real_engine_and_the_detector_is_sound():
    j = masses(SAMPLES_DIR / "steady-2pt.mcap").filter(pl.col("resonance_valid"))
    k_eff = hidden_constants("cell-A").k_eff
    ratio = (j["mass_raw_kg"] / j["mass_true_kg"]).median()
    assert 0.55 < ratio < 0.85  # measured traces: 0.69
    assert ratio == pytest.approx((BESSEL_10 / k_eff) ** 2, rel=0.05)
    # A check of the detector, not of the method: with the simulator's own effective k_b over the slices' angles
    # (its k_eff with the bowl's departure and slope) the slices' median mass is within 3 % of the truth (the rest:
    # R 286 vs the mixture's, the slice-mean pressure). Calibrating k_b is resotherm calibrate's job.
    theta = masses_theta(SAMPLES_DIR / "steady-2pt.mcap")
    k_window = float(np.mean(bessel_factor(Engine("cell-A"), theta)))
    oracle = masses(SAMPLES_DIR / "steady-2pt.mcap", k_window / BESSEL_10).filter(pl.col("resonance_valid"))
    err = (oracle["mass_raw_kg"] / oracle["mass_true_kg"] - 1.0).abs()
    assert err.median() < 0.03


def masses_theta(path) -> np.ndarray:
    """The slice centres the resonance stage analyses in the first batch of ``path`` (deg aTDC)."""
    rec = Recording(path)
    batch = next(iter(rec.stream()))
    theta = resonance(batch, ENGINE, ResonanceParams())["theta_slices_deg"][0]
    return theta[np.isfinite(theta)]


def test_a_motored_recording_is_rated_invalid(tmp_path):
    out = tmp_path / "motored.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=3.0, faults=("misfire=1",)))
    j = masses(out)
    assert j["misfire"].all()
    assert (~j["resonance_valid"]).mean() >= 0.99


@pytest.mark.parametrize("kernel", ["scipy's kernel", "sosfilt"])
def test_zero_phase_filter_equals_scipy_sosfiltfilt_bit_for_bit(kernel, monkeypatch):
    """The cached initial state and the call of scipy's compiled kernel (or of sosfilt, where a scipy lacks the
    kernel) change the cost, not one bit of the result: random designs and lengths."""
    from scipy import signal

    from resotherm.stages import resonance as R

    assert R._sosfilt_kernel() is not None  # this scipy (the pinned range) has it
    if kernel == "sosfilt":
        monkeypatch.setattr(R, "_sosfilt_kernel", lambda: None)

    rng = np.random.default_rng(0)
    compared = 0
    for _ in range(200):
        design = (int(rng.integers(1, 7)), round(float(rng.uniform(0.01, 0.9)), 4),
                  tuple(sorted(round(float(v), 4) for v in rng.uniform(0.05, 0.9, size=int(rng.integers(0, 3))))),
                  float(rng.uniform(2.0, 50.0)))
        sos = R._cascade(*design)
        x = rng.normal(size=(int(rng.integers(1, 40)), int(rng.integers(100, 800)))) * rng.uniform(0.1, 1e3)
        if x.shape[1] <= 3 * (2 * sos.shape[0] + 1):
            with pytest.raises(ValueError, match="padlen"):
                R.zero_phase(sos, R._initial_state(*design), x)
            continue
        assert np.array_equal(R.zero_phase(sos, R._initial_state(*design), x), signal.sosfiltfilt(sos, x, axis=-1))
        compared += 1
    assert compared > 150


@pytest.mark.parametrize("q", [6.0, 12.0, 30.0])
def test_a_background_notch_takes_its_line_out_at_every_sampling_rate(q):
    """Issue 35 item 4: the notch is designed per group of sampling rates; the groups are narrow enough that a line
    at the notch keeps at most 1 % of its amplitude in every row (the 4 % groups left up to 18.5 % at q 12)."""
    from resotherm.stages import resonance as res

    f0 = 5_000.0
    fs = np.linspace(50_000.0, 60_000.0, 97)  # a transient's spread of rates (per crank angle sampling)
    n = 2_400
    t = np.arange(n)[None, :] / fs[:, None]
    x = np.sin(2 * np.pi * f0 * t + 0.3)
    y = res.filtered_window(x, fs, 1_000.0, 4, [f0], q)
    mid = slice(n // 4, 3 * n // 4)  # away from the edges' transients
    kept = np.sqrt(2.0) * y[:, mid].std(axis=1)
    assert kept.max() <= 0.0105, (kept.max(), fs[np.argmax(kept)])
    # and a line 20 % away passes as the notch's own response says (analog second order, twice): the notch is on
    # its line, not wider
    z = res.filtered_window(np.sin(2 * np.pi * 1.2 * f0 * t), fs, 1_000.0, 4, [f0], q)
    d = 0.5 * res.notch_group_width(q)  # how far a row's notch may sit off f0 (its group's rate, not its own)

    def response(ratio):
        w2 = ratio**2
        return (1.0 - w2) ** 2 / ((1.0 - w2) ** 2 + w2 / q**2)

    got = np.sqrt(2.0) * z[:, mid].std(axis=1)
    assert (got >= 0.995 * response(1.2 / (1.0 + d))).all() and (got <= 1.005 * response(1.2 / (1.0 - d))).all()
    # the design the width follows from: at the group's edge the residual is the stated one
    x2 = (2 * q * d) ** 2
    assert x2 / (1 + x2) == pytest.approx(res._NOTCH_RESIDUAL, rel=1e-9)


def test_trace_blocks_shows_the_spectrum_the_resonance_analysed():
    """Issue 35 item 3: the kept spectrogram is notched at the batch's background lines as the resonance notched them
    (the samples carry one near 11.9 kHz), whether or not the resonance ran first on the batch; without the notch the
    line stands out of it."""
    from resotherm.stages import resonance as res_mod
    from resotherm.stages.trace_blocks import TraceBlocksParams, trace_blocks

    rec = Recording(SAMPLES_DIR / "steady-2pt.mcap")
    batch = next(iter(rec.stream()))
    engine = EngineGeometry.from_metadata(rec.metadata["engine"])
    params = ResonanceParams()
    tb = TraceBlocksParams(every_cycles=1, resonance=params)
    analysed = resonance(batch, engine, params)
    after = trace_blocks(batch, engine, tb)
    res_mod._LINES_MEMO.clear()
    alone = trace_blocks(batch, engine, tb)  # computed afresh: the same answer
    notched = analysed["notched_Hz"][0]
    assert np.isfinite(notched).sum() >= 1 and abs(np.nanmin(notched) - 11_885.0) < 50.0
    np.testing.assert_array_equal(after["notched_Hz"], analysed["notched_Hz"][: after["notched_Hz"].shape[0]])
    np.testing.assert_array_equal(after["spectrogram"], alone["spectrogram"])
    plain = trace_blocks(batch, engine, TraceBlocksParams(every_cycles=1, resonance=params.model_copy(update={"notch_background_lines": 0})))
    bins = int(after["spec_bins"][0])
    f = after["spec_f_Hz"][0]
    at = np.argmin(np.abs(f - np.nanmin(notched)))
    level = lambda out: np.median(out["spectrogram"].reshape(out["spectrogram"].shape[0], bins, -1)[:, at, :])  # noqa: E731
    # measured 0.24: what is left in the bin is the Hann slices' leakage of the band around the line, not the line
    assert level(after) < 0.5 * level(plain), (level(after), level(plain))
