"""The pressure resonance of each cycle: candidate lines, their per-slice frequencies, quality, excitation.

First paper, section 2 step 1 (eq. 1 needs f_res); the method notes (``docs/method.md``) (its last sections)
for what measured traces of three engines add. Nothing here is a number in Hz: every default follows
from the recording's engine metadata and physics, so that any bore, resolution and speed works.

Per block, vectorised over the cycles of a batch:

1. The analysis window starts where the piston has travelled ``piston_travel`` of its stroke from TDC
   (the bowl's distortion of the mode fades with the piston's distance) and ends ``evo_margin_deg``
   before the metadata's EVO; the compression window mirrors it before TDC (after IVC). The search band
   of the (1,0) mode is Draper's equation over the admissible effective k_b (a flat chamber's
   1.8412 up to a deep bowl's) and the admissible gas temperatures of the window, with gamma(T, lambda)
   at their extremes; candidates are looked for up to the (2,0) mode's band, so that a line can be
   told from its neighbours. Slices are a duration (``slice_periods`` periods of the band's lowest
   frequency) turned into samples at the batch's sampling rate.
2. Both windows are high-passed (scipy sos Butterworth, zero phase) and cut into slices (scipy
   ShortTimeFFT, Hann window); the compression window's mean spectrum is the cycle's non-acoustic
   background (mount and passage lines, instrument noise are there as much as in the expansion, the
   chamber mode is not), and its strongest lines are notched out.
3. Per cycle the ``candidates`` strongest lines of the window's mean background-subtracted spectrum are
   kept (not one peak), each with its frequency, amplitude, excitation ratio (expansion over
   compression energy at the line), slope and per-slice frequencies (the peak within
   ``track_tolerance`` of the line in each slice, refined by parabolic interpolation of the log spectrum).
   Which line is the chamber's (1,0) mode is decided after pegging, in ``resotherm.stages.trapped_mass``, with
   the compression-stroke mass bracket.
4. The paper's quality index: second-highest over highest peak of the window's mean spectrum (high-passed,
   the fixed lines notched), inside the (1,0) band, in [0, 1] (0 clean, 1 noise); a peak at the (2,0)/(1,0) ratio
   of the highest (the other strong mode of the same chamber) is not counted as the second.

The per-slice raw (unpegged) pressures and volumes are returned too, weighted as the slice's window weighs the
samples (``slice_gas_means``: the gas the slice's spectrum saw); the mass (eq. 1) is formed after pegging by
``resotherm.stages.trapped_mass``.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from pydantic import Field, field_validator

from .physics import gas
from .physics.geometry import EngineGeometry, piston_distance_m
from .physics.resonance import BESSEL_10, BESSEL_20, admissible_band_Hz
from .cycle_metrics import spike_count
from .physics.robust import centred_pairs, nanmedian_rows
from .registry import Params, stage

_FS_GROUP = 0.04  # without notches, cycles whose sampling rates differ by < 4 % share one high-pass design
_NOTCH_RESIDUAL = 0.01  # with notches, the groups are narrow enough that a line keeps at most 1 % of its amplitude


class ResonanceParams(Params):
    window_deg: tuple[float, float] | None = Field(None, description="analysis window, deg aTDC (default: from the "
                                                   "piston travel and the metadata's EVO)")
    reference_window_deg: tuple[float, float] | None = Field(None, description="compression window, deg (default: "
                                                             "the analysis window mirrored before TDC, after IVC)")
    band_Hz: tuple[float, float] | None = Field(None, description="where the (1,0) line may be, Hz (default: from the "
                                                "bore, k_b_range and gas_temperature_range_K)")
    k_b_range: tuple[float, float] = Field((BESSEL_10, 2.6), description="admissible effective k_b of the (1,0) mode: "
                                           "a flat chamber's root up to a deep bowl's (25-40 % above near TDC)")
    gas_temperature_range_K: tuple[float, float] = Field((400.0, 2300.0), description="admissible mean gas "
                                                         "temperature in the analysis window, K")
    piston_travel: float = Field(0.5, gt=0.05, lt=0.95, description="the window starts at this share of the stroke from TDC")
    evo_margin_deg: float = Field(10.0, ge=0.0, le=60.0, description="the window ends this far before EVO")
    slice_periods: float = Field(6.0, ge=2.0, le=50.0, description="slice length in periods of the band's lowest frequency")
    hop_fraction: float = Field(0.25, gt=0.0, le=1.0, description="hop between slices, share of the slice")
    max_slices: int = Field(16, ge=1, le=64, description="slices per cycle at most (the hop grows instead)")
    candidates: int = Field(6, ge=1, le=8, description="strongest lines kept per cycle (a real chamber's (1,0) is rarely "
                            "the strongest: structural, transducer and higher lines stand above it)")
    line_separation: float = Field(0.08, gt=0.0, lt=0.5, description="relative distance between two lines")
    track_tolerance: float = Field(0.12, gt=0.0, lt=0.5, description="a slice's peak is searched this close to its line (relative)")
    highpass_order: int = Field(4, ge=1, le=10)
    notch_background_lines: int = Field(2, ge=0, le=4, description="strongest compression-stroke lines notched out")
    background_factor: float = Field(1.0, ge=0.0, le=10.0, description="what combustion excited: the expansion "
                                     "spectrum less this many times the compression stroke's mean spectrum (a real "
                                     "(1,0) stands only 1.5-3 x above its level at the mirrored compression angles)")
    spike_threshold_bar: float = Field(5.0, gt=0.0, description="|second difference| above which a sample of the "
                                       "analysis window is a spike (cycle_metrics' test, inside the window only)")
    notch_q: float = Field(12.0, gt=1.0, le=100.0, description="quality factor of those notches")
    notch_prominence: float = Field(4.0, ge=1.0, description="a line must stand this far above the band's mean level")
    slice_prominence: float = Field(2.0, ge=1.0, description="a slice reads a line only where it stands this far (6 dB) "
                                    "above that slice's median level in the band")

    @field_validator("window_deg", "reference_window_deg", "band_Hz", "k_b_range", "gas_temperature_range_K")
    @classmethod
    def _ordered(cls, v):
        if v is not None and not v[0] < v[1]:
            raise ValueError("must be (low, high) with low < high")
        return v


def _signal():
    """``scipy.signal``, imported at first use: about 0.8 s of imports (it brings ``scipy.stats``) that the reading
    process of a run whose blocks go to worker processes never needs (the workers have it before work comes:
    ``resotherm.runner.parallel.WORKER_IMPORTS``)."""
    from scipy import signal

    return signal


@functools.lru_cache(maxsize=512)
def _highpass_sos(order: int, wn: float) -> np.ndarray:
    return _signal().butter(order, wn, btype="highpass", output="sos")


@functools.lru_cache(maxsize=512)
def _notch_ba(w0: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    return _signal().iirnotch(w0, q, fs=2.0)


@functools.lru_cache(maxsize=512)
def _cascade(order: int, wn: float, notches: tuple[float, ...], q: float) -> np.ndarray:
    """High-pass sections followed by one notch section per line (normalised frequencies)."""
    sections = [_highpass_sos(order, wn)]
    for w0 in notches:
        b, a = _notch_ba(w0, q)
        sections.append(_signal().tf2sos(b, a))
    return np.concatenate(sections)


@functools.lru_cache(maxsize=512)
def _initial_state(order: int, wn: float, notches: tuple[float, ...], q: float) -> np.ndarray:
    """scipy's ``sosfilt_zi`` of the cascade, (sections, 1, 2): a linear solve per section, half of what a
    ``sosfiltfilt`` call on a few hundred samples costs when it is redone on every call."""
    zi = _signal().sosfilt_zi(_cascade(order, wn, notches, q))
    return zi.reshape(zi.shape[0], 1, 2)


@functools.lru_cache(maxsize=1)
def _sosfilt_kernel():
    """scipy's compiled kernel behind ``sosfilt`` (``scipy.signal._sosfilt._sosfilt(sos, x, zi)``, in place on
    C-contiguous rows), or None where a scipy lacks it. ``sosfilt`` itself spends 110-130 us a call on checks,
    axis moves and copies before it calls the kernel, at about 100 calls per batch of 256 blocks: without
    them the stage takes 62 against 68 ms a batch of the 150 s WLTP. ``tests/test_stage_resonance.py`` holds
    both ways to ``sosfiltfilt`` bit for bit."""
    _signal()
    try:
        from scipy.signal._sosfilt import _sosfilt
    except ImportError:  # another scipy's layout: the public function
        return None
    return _sosfilt


def _sosfilt_rows(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """``scipy.signal.sosfilt(sos, x, axis=-1, zi=zi)[0]`` of the float64 rows of ``x`` (``zi``: (sections, rows,
    2)), by scipy's own kernel where there is one: the same arithmetic on the same numbers."""
    kernel = _sosfilt_kernel()
    if kernel is None or sos.dtype != np.float64 or x.dtype != np.float64:
        return _signal().sosfilt(sos, x, axis=-1, zi=zi)[0]
    y = np.array(x, dtype=np.float64, order="C")  # filtered in place, as sosfilt does its copy
    kernel(np.ascontiguousarray(sos), y, np.ascontiguousarray(np.moveaxis(zi, 0, -2), dtype=np.float64))
    return y


def zero_phase(sos: np.ndarray, zi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``scipy.signal.sosfiltfilt(sos, x, axis=-1)`` (odd padding of scipy's default length) of each row of ``x``,
    with the initial state ``zi`` (:func:`_initial_state`) given: the same operations in the same order, so the
    same numbers (``tests/test_stage_resonance.py`` checks them bit for bit)."""
    taps = 2 * sos.shape[0] + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    edge = 3 * taps
    if x.shape[-1] <= edge:
        raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    ext = np.concatenate((2 * x[:, :1] - x[:, edge:0:-1], x, 2 * x[:, -1:] - x[:, -2:-(edge + 2):-1]), axis=-1)
    y = _sosfilt_rows(sos, ext, zi * ext[:, :1])
    y = _sosfilt_rows(sos, y[:, ::-1], zi * y[:, -1:])
    return y[:, ::-1][:, edge:-edge]


def notch_group_width(q: float, residual: float = _NOTCH_RESIDUAL) -> float:
    """The width in ln(fs) of a group of rows that share one notch design, such that a line at the notch's frequency
    in any row of the group keeps at most ``residual`` of its amplitude after the zero-phase pass.

    A row's rate off the group's by a relative d puts the notch off the line by d; a second-order notch of quality
    q then passes |H| = x / sqrt(1 + x^2) with x = 2 q d (near the notch), twice in a zero-phase pass: |H|^2 =
    ``residual`` gives x, the group's half-width d = x / (2 q). At q 12: 0.84 % wide, where 4 % left 18.5 %."""
    x = math.sqrt(residual / (1.0 - residual))
    return 2.0 * x / (2.0 * q)


def filtered_window(x: np.ndarray, fs_Hz: np.ndarray, cutoff_Hz: float, order: int, lines_Hz: list[float], q: float) -> np.ndarray:
    """Zero-phase Butterworth high-pass and notches at ``lines_Hz`` of each row (one sos cascade,
    as scipy sosfiltfilt), designed per group of similar sampling rates: 4 % wide for the high-pass alone, which
    does not mind, and :func:`notch_group_width` where there are notches, so that each notch sits on its line."""
    out = np.empty_like(x)
    width = min(_FS_GROUP, notch_group_width(q)) if lines_Hz else _FS_GROUP
    group = np.round(np.log(fs_Hz) / width)
    for g in np.unique(group):
        rows = group == g
        fs = float(np.exp(g * width))
        notches = tuple(float(f"{f0 / (0.5 * fs):.6g}") for f0 in lines_Hz if f0 < 0.45 * fs)
        design = (order, round(min(cutoff_Hz / (0.5 * fs), 0.95), 4), notches, q)
        out[rows] = zero_phase(_cascade(*design), _initial_state(*design), x[rows])
    return out


def background_lines_Hz(x_ref: np.ndarray, fs_Hz: np.ndarray, band_Hz, count: int, prominence: float) -> list[float]:
    """The strongest lines of the compression stroke in the band (Hz), shared by the batch: the
    non-acoustic lines (sensor passage, mount) that are there whether or not combustion happened."""
    if count == 0 or x_ref.shape[0] == 0:
        return []
    n = x_ref.shape[1]
    spec = np.abs(np.fft.rfft(x_ref * _signal().windows.hann(n, sym=False), axis=1))
    f = np.fft.rfftfreq(n, 1.0)[None, :] * fs_Hz[:, None]
    lines: list[float] = []
    in_band = (f >= band_Hz[0]) & (f <= band_Hz[1])
    work = np.where(in_band, spec, 0.0)
    bins = in_band.sum(axis=1)
    floor = np.where(bins > 0, work.sum(axis=1) / np.maximum(bins, 1), np.inf)  # the band's mean level
    for _ in range(count):
        k = np.argmax(work, axis=1)
        rows = np.arange(x_ref.shape[0])
        strong = work[rows, k] > prominence * floor
        if strong.mean() < 0.5:  # not a line of this engine, just noise
            break
        f_line = float(np.median(f[rows, k][strong]))
        lines.append(f_line)
        work = np.where(np.abs(f - f_line) < 0.05 * f_line, 0.0, work)
    return lines


_LINES_MEMO: list = []  # [samples array, key, lines, high-passed compression window]: the last batch's


def compression_lines(batch, fs_Hz: np.ndarray, ref: np.ndarray, band_Hz, cutoff_Hz: float, params: ResonanceParams):
    """The batch's background lines (:func:`background_lines_Hz` on its high-passed compression window) and that
    window, high-passed without notches: what the resonance notches, and what ``trace_blocks`` must notch to show
    what the resonance analysed. The last batch's answer is kept, held by the batch's own sample array (identity,
    not a hash: the array stays alive while it is held, so no other batch can be taken for it), so that
    ``trace_blocks``, run on the same batch after the resonance, does not filter the window again."""
    key = (int(np.argmax(ref)), int(ref.sum()), tuple(band_Hz), cutoff_Hz, params.highpass_order, params.notch_q,
           params.notch_background_lines, params.notch_prominence, fs_Hz.tobytes())
    if _LINES_MEMO and _LINES_MEMO[0] is batch.samples and _LINES_MEMO[1] == key:
        return _LINES_MEMO[2], _LINES_MEMO[3]
    p_ref = np.nan_to_num(batch.samples[:, ref].astype(np.float64), copy=False)
    xr = filtered_window(p_ref, fs_Hz, cutoff_Hz, params.highpass_order, [], params.notch_q)
    lines = background_lines_Hz(xr, fs_Hz, band_Hz, params.notch_background_lines, params.notch_prominence)
    _LINES_MEMO[:] = [batch.samples, key, lines, xr]
    return lines, xr


def stft_slices(x: np.ndarray, slice_samples: int, hop: int):
    """|STFT| of each row over slices that lie wholly inside it: (rows, freqs, slices), and the slice centres."""
    sft = _signal().ShortTimeFFT(_signal().windows.hann(slice_samples, sym=False), hop, fs=1.0)
    n = x.shape[-1]
    p0, p1 = sft.lower_border_end[1], sft.upper_border_begin(n)[1]
    if p1 <= p0:
        raise ValueError(f"the window holds {n} samples, fewer than one slice of {slice_samples}")
    return np.abs(sft.stft(x, p0=p0, p1=p1, axis=-1)), sft.f, np.arange(p0, p1) * hop


def _refine(spec: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Parabolic interpolation of log |S| around bin k along axis 1 (bins), any leading shape."""
    n = spec.shape[1]
    k = np.clip(k, 1, n - 2)
    take = lambda d: np.take_along_axis(spec, (k + d)[:, None, ...], axis=1)[:, 0, ...]  # noqa: E731
    a, b, c = (np.log(np.maximum(take(d), 1e-30)) for d in (-1, 0, 1))
    denom = a - 2 * b + c
    shift = np.where(denom < 0, 0.5 * (a - c) / np.where(denom < 0, denom, -1.0), 0.0)
    return k + np.clip(shift, -0.5, 0.5)


@functools.lru_cache(maxsize=64)
def _travel_angle_deg(stroke_m: float, conrod_m: float, travel: float) -> float:
    """Crank angle after TDC (deg) where the piston is ``travel`` of its stroke below TDC."""
    theta = np.linspace(0.0, 180.0, 18001)
    x = piston_distance_m(theta, stroke_m, conrod_m) / stroke_m
    return float(theta[np.searchsorted(x, travel)])


def band_from_engine_Hz(engine: EngineGeometry, params: ResonanceParams) -> tuple[float, float]:
    """The (1,0) mode's admissible band, Hz: the user's ``band_Hz``, else Draper over ``k_b_range`` and
    ``gas_temperature_range_K`` with gamma at the extremes (lean air at the coolest, stoichiometric
    products at the hottest), R of the paper's mixture."""
    if params.band_Hz is not None:
        return params.band_Hz
    T = params.gas_temperature_range_K
    gamma_hot = float(gas.gamma_from_lambda(T[1], 1.0))
    gamma_cold = float(gas.gamma_from_lambda(T[0], 1e3))
    return admissible_band_Hz(engine.bore_m, params.k_b_range, T, (gamma_hot, gamma_cold), gas.R_MIXTURE_PAPER_J_PER_KG_K)


def windows_deg(engine: EngineGeometry, params: ResonanceParams, slice_deg: float):
    """(analysis, compression) windows in deg aTDC for slices of ``slice_deg``: from the metadata unless given.

    The analysis window runs from the piston travel angle to EVO less the margin, reaching back towards TDC
    (not before 20 deg) when that is shorter than two slices; the compression window mirrors it, after IVC."""
    if params.window_deg is not None:
        win = params.window_deg
    else:
        end = engine.evo_deg - params.evo_margin_deg
        start = _travel_angle_deg(engine.stroke_m, engine.conrod_m, params.piston_travel)
        start = min(start, end - 2.0 * slice_deg)
        win = (max(start, 20.0), end)
    if params.reference_window_deg is not None:
        ref = params.reference_window_deg
    else:
        lo, hi = max(-win[1], engine.ivc_deg + 5.0), -win[0]
        hi = max(hi, min(lo + 2.0 * slice_deg, -20.0))
        ref = (lo, hi)
    return win, ref


def _even(x: float) -> int:
    return max(16, 2 * int(round(0.5 * x)))


def layout(batch, engine: EngineGeometry, params: ResonanceParams):
    """What the resonance analyses in a batch: the (1,0) band and the candidates' top (Hz), the analysis window
    (deg) and both windows' sample masks, the slice length and hop (samples, from durations at the batch's
    median sampling rate; at most ``max_slices`` slices)."""
    theta = batch.theta_deg
    fs = 1.0 / (batch.duration_s / batch.n_samples)
    band = band_from_engine_Hz(engine, params)
    cand_hi = band[1] * BESSEL_20 / BESSEL_10  # candidates up to the (2,0) mode's band
    fs_ref = float(np.median(fs)) if len(batch) else 1.0
    slice_n = _even(params.slice_periods / band[0] * fs_ref)
    win_deg, ref_deg = windows_deg(engine, params, slice_n * batch.resolution_deg)
    win = (theta >= win_deg[0]) & (theta < win_deg[1])
    ref = (theta >= ref_deg[0]) & (theta < ref_deg[1])
    slice_n = min(slice_n, 2 * (int(win.sum()) // 2), 2 * (int(ref.sum()) // 2))
    if slice_n < 16:
        raise ValueError(f"the windows {win_deg} and {ref_deg} deg hold fewer than 16 samples at "
                         f"{batch.resolution_deg} deg resolution")
    hop = max(1, int(round(slice_n * params.hop_fraction)))
    if 1 + (int(win.sum()) - slice_n) // hop > params.max_slices and params.max_slices > 1:
        hop = math.ceil((int(win.sum()) - slice_n) / (params.max_slices - 1))
    return band, cand_hi, win_deg, win, ref, slice_n, hop


@stage("resonance", kind="cycle", params=ResonanceParams, inputs=("batch", "engine"), outputs=("resonance",), version="6")
def resonance(batch, engine: EngineGeometry, params: ResonanceParams) -> dict[str, np.ndarray]:
    """Per cycle: the candidate lines (Hz), their amplitudes, excitation ratios, slopes and per-slice
    frequencies (Hz), the raw pressure (bar) and volume (m^3) at the slice centres, the quality index and
    the admissible ranges the choice among the lines uses."""
    theta = batch.theta_deg
    fs = 1.0 / (batch.duration_s / batch.n_samples)  # samples per second of each block
    p = batch.samples  # float32; the windows are converted, not the block
    n = len(batch)
    K = params.candidates
    band, cand_hi, win_deg, win, ref, slice_n, hop = layout(batch, engine, params)
    cutoff = 0.7 * band[0]
    p_win = np.nan_to_num(p[:, win].astype(np.float64), copy=False)
    lines, xr = compression_lines(batch, fs, ref, (band[0], cand_hi), cutoff, params)
    x = filtered_window(p_win, fs, cutoff, params.highpass_order, lines, params.notch_q)
    if lines:
        p_ref = np.nan_to_num(p[:, ref].astype(np.float64), copy=False)
        xr = filtered_window(p_ref, fs, cutoff, params.highpass_order, lines, params.notch_q)
    spec, f_norm, centres = stft_slices(x, slice_n, hop)  # (n, F, S)
    spec_ref, _, _ = stft_slices(xr, slice_n, hop)
    centres = centres[: params.max_slices]
    spec = spec[:, :, : params.max_slices]
    S = centres.size
    background = spec_ref.mean(axis=2, keepdims=True)  # the cycle's non-acoustic lines
    excited = np.clip(spec - params.background_factor * background, 0.0, None)

    f_Hz = f_norm[None, :] * fs[:, None]  # (n, F)
    step = f_Hz[:, 1] - f_Hz[:, 0]
    rows = np.arange(n)
    searchable = (f_Hz >= band[0]) & (f_Hz <= np.minimum(cand_hi, 0.45 * fs)[:, None])
    mean = excited.mean(axis=2)  # (n, F)
    free = searchable & _local_maxima(mean) & (mean > 0.0)
    cand = np.full((n, K), np.nan)
    amp = np.zeros((n, K))
    mean_full = spec.mean(axis=2)
    for c in range(K):  # K strongest lines, each at least line_separation from the others
        k = np.argmax(np.where(free, mean, 0.0), axis=1)
        a = mean[rows, k]
        got = free[rows, k]
        f_c = f_Hz[:, 0] + _refine(mean_full[:, :, None], k[:, None])[:, 0] * step  # on the spectrum itself
        cand[:, c] = np.where(got, f_c, np.nan)
        amp[:, c] = np.where(got, a, 0.0)
        free &= ~(np.abs(f_Hz - np.where(got, f_c, -1.0)[:, None]) <= params.line_separation * np.where(got, f_c, 0.0)[:, None])

    # prominence: each line's mean amplitude over the window's own median level in the band (its noise floor)
    masked_bg = np.where(searchable, mean_full, np.nan)
    floor = nanmedian_rows(masked_bg) if n and searchable.any() else np.full(n, np.nan)
    prominence = np.zeros((n, K))
    for c in range(K):
        k = np.clip(np.round(np.nan_to_num(cand[:, c]) / np.where(step > 0, step, 1.0)).astype(int), 0, mean_full.shape[1] - 1)
        prominence[:, c] = np.where(np.isfinite(cand[:, c]), mean_full[rows, k] / np.maximum(floor, 1e-30), 0.0)

    # per slice and candidate: the peak near the line, where it stands slice_prominence above the slice's own floor
    # (the median level of the band in that slice): a line that drops out of a slice leaves noise there, not a reading
    slice_floor = nanmedian_rows(np.where(searchable[:, :, None], spec, np.nan).transpose(0, 2, 1).reshape(n * S, -1)
                                 ).reshape(n, S) if n and searchable.any() else np.full((n, S), np.nan)
    # per slice and candidate: the peak near the line
    theta_c = theta[np.flatnonzero(win)[0] + centres]
    f_slices = np.full((n, K, params.max_slices), np.nan)
    excitation = np.zeros((n, K))
    slope = np.full((n, K), np.nan)
    # each line's slices are searched within track_tolerance of it, and never past half-way to another candidate:
    # a stronger neighbour (a structural line 10-20 % off the (1,0)) would otherwise take the weaker line's slices
    others = np.where(np.isfinite(cand), cand, np.nan)
    for c in range(K):
        fc = cand[:, c]
        with np.errstate(invalid="ignore"):
            below = np.nanmax(np.where(others < fc[:, None], others, -np.inf), axis=1, initial=-np.inf)
            above = np.nanmin(np.where(others > fc[:, None], others, np.inf), axis=1, initial=np.inf)
        lo_edge = np.maximum((1.0 - params.track_tolerance) * np.nan_to_num(fc), 0.5 * (np.nan_to_num(fc) + below))
        hi_edge = np.minimum((1.0 + params.track_tolerance) * np.nan_to_num(fc), 0.5 * (np.nan_to_num(fc) + above))
        near = (f_Hz >= lo_edge[:, None]) & (f_Hz <= hi_edge[:, None])
        masked = np.where(near[:, :, None], excited, 0.0)
        k = np.argmax(masked, axis=1)  # (n, S)
        peak = np.take_along_axis(masked, k[:, None, :], axis=1)[:, 0, :]
        f_sl = f_Hz[:, :1] + _refine(spec, k) * step[:, None]  # on the spectrum itself, not the searched part
        standing = np.take_along_axis(spec, k[:, None, :], axis=1)[:, 0, :] >= params.slice_prominence * slice_floor
        f_slices[:, c, :S] = np.where((peak > 0.0) & standing & np.isfinite(fc)[:, None], f_sl, np.nan)
        close = np.abs(f_Hz - np.nan_to_num(fc)[:, None]) <= np.maximum(0.5 * params.line_separation * np.nan_to_num(fc),
                                                                       step)[:, None]
        e_exp = np.where(close, mean_full**2, 0.0).sum(axis=1)
        e_ref = np.where(close, background[:, :, 0] ** 2, 0.0).sum(axis=1)
        excitation[:, c] = np.where(np.isfinite(fc), e_exp / np.maximum(e_ref, 1e-30), 0.0)
        slope[:, c] = _slope(theta_c, f_slices[:, c, :S])

    # the paper's quality index inside the (1,0) band: second-highest over highest peak of the window's mean spectrum
    # (high-passed, the compression stroke's strongest lines notched): how pure the line is against everything else
    in10 = (f_Hz >= band[0]) & (f_Hz <= band[1]) & _local_maxima(mean_full)
    k1 = np.argmax(np.where(in10, mean_full, 0.0), axis=1)
    first = np.where(in10, mean_full, 0.0)[rows, k1]
    f1 = f_Hz[rows, k1]
    far = np.abs(f_Hz - f1[:, None]) > params.line_separation * f1[:, None]
    # the chamber's other strong mode is the same resonance, not noise: a peak at the (2,0)/(1,0) ratio of the first
    # (above it, or below it where the (2,0) is the stronger) is left out
    for target in (f1 * (BESSEL_20 / BESSEL_10), f1 / (BESSEL_20 / BESSEL_10)):
        far &= np.abs(f_Hz / np.where(target > 0, target, 1.0)[:, None] - 1.0) > 0.5 * params.line_separation
    second = np.where(far & in10, mean_full, 0.0).max(axis=1)
    quality = np.where(first > 0.0, np.clip(second / np.where(first > 0, first, 1.0), 0.0, 1.0), 1.0)

    # the gas each slice's spectrum saw: pV weighted as the slice's window weighs the samples (a slice spans 10-40 deg,
    # where p falls by a third: the centre's V times the mean p is not the mean pV the line's frequency follows)
    V_c = np.full(params.max_slices, np.nan)
    p_mean = np.full((n, params.max_slices), np.nan)
    p_mean[:, :S], V_c[:S] = slice_gas_means(p_win, engine.volume_m3(theta[win]), centres, slice_n)
    th = np.full(params.max_slices, np.nan)
    th[:S] = theta_c
    return {
        "cylinder": np.full(n, batch.cylinder, dtype=np.int64),
        "log_time_ns": batch.log_time_ns,
        "lines_Hz": cand,
        "lines_amplitude_bar": amp,
        "lines_excitation": excitation,
        "lines_prominence": prominence,
        "lines_slope_Hz_per_deg": slope,
        "lines_f_slices_Hz": f_slices.reshape(n, K * params.max_slices),
        "f_slices_Hz": f_slices[:, 0, :],  # the strongest line's, for inspection; trapped_mass decides
        "p_raw_slices_bar": p_mean,
        "v_slices_m3": np.broadcast_to(V_c, (n, V_c.size)).copy(),
        "theta_slices_deg": np.broadcast_to(th, (n, th.size)).copy(),
        "quality": quality,
        "spikes_in_window": spike_count(p[:, win], params.spike_threshold_bar),
        # samples the analysis or compression window lacks (NaN, inf): zero-filled for the filters, so the cycle
        # cannot be read (trapped_mass: missing_samples)
        "missing_in_window": (~np.isfinite(p[:, win])).sum(axis=1) + (~np.isfinite(p[:, ref])).sum(axis=1),
        "independent_share": np.full(n, min(1.0, hop / slice_n)),  # slices overlap: independent ones per slice
        "band_Hz": np.broadcast_to(np.array(band, dtype=float), (n, 2)).copy(),
        "window_deg": np.broadcast_to(np.array(win_deg, dtype=float), (n, 2)).copy(),
        "k_b_range": np.broadcast_to(np.array(params.k_b_range, dtype=float), (n, 2)).copy(),
        "t_range_K": np.broadcast_to(np.array(params.gas_temperature_range_K, dtype=float), (n, 2)).copy(),
        "notched_Hz": np.broadcast_to(np.array(lines + [np.nan] * (params.notch_background_lines - len(lines))),
                                      (n, params.notch_background_lines)).copy(),  # the compression stroke's lines
    }


def _local_maxima(x: np.ndarray) -> np.ndarray:
    """Bins of each row at least as high as the bin below and higher than the bin above (the ends never)."""
    peaks = np.zeros_like(x, dtype=bool)
    peaks[:, 1:-1] = (x[:, 1:-1] >= x[:, :-2]) & (x[:, 1:-1] > x[:, 2:])
    return peaks


def slice_gas_means(p: np.ndarray, V_m3: np.ndarray, centres: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The gas of each slice as its spectrum weighs it: per row of ``p`` (bar) and slice centred on ``centres``
    (``width`` samples, the slices' Hann window w), the window-weighted mean volume V_s = sum(w V) / sum(w) (m^3, the
    same for every row) and the pressure p_s = sum(w p V) / sum(w V) (bar), so that p_s V_s is the window-weighted mean
    of p V (the Draper frequency a slice reads follows sqrt(gamma p V / m) sample by sample) and (p_s - offset) V_s that
    of the pegged pressure's. A loop over the slices (at most ``max_slices``), each a weighted sum vectorised over rows
    (numpy's own sums, not a BLAS product: the same bits in every process, whatever its BLAS threads)."""
    w = _signal().windows.hann(width, sym=False)
    pv = np.nan_to_num(p) * V_m3[None, :]
    p_s, V_s = np.empty((p.shape[0], centres.size)), np.empty(centres.size)
    for s, c in enumerate(centres):
        a = c - width // 2
        lo, hi = max(a, 0), min(a + width, p.shape[1])
        ws = w[lo - a : hi - a]
        wv = ws * V_m3[lo:hi]
        V_s[s] = wv.sum() / ws.sum()
        p_s[:, s] = (pv[:, lo:hi] * ws).sum(axis=1) / wv.sum()
    return p_s, V_s


def _slope(theta: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Least-squares slope of f against theta per row, ignoring NaN slices (Hz per deg)."""
    n, _, _, dt, df = centred_pairs(theta, f)
    num, den = (dt * df).sum(axis=1), (dt * dt).sum(axis=1)
    return np.where((n >= 3) & (den > 0), num / np.where(den > 0, den, 1.0), np.nan)
