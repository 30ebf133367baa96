"""The pressure resonance of each cycle: tracked frequency per slice, quality, excitation.

First paper, section 2 step 1 (eq. 1 needs f_res); ``../shared/method-notes.md`` (last
section) for what measured traces add. Per block, vectorised over the cycles of a batch:

1. the analysis window (crank degrees, default 90-140 deg aTDC: after combustion, before EVO,
   away from the bowl's TDC distortion) is high-passed (scipy sos Butterworth, zero phase) and
   cut into short slices (scipy ShortTimeFFT, Hann window; length and hop in samples);
2. the same is done on a compression window of the same cycle (before combustion), whose
   mean spectrum is the cycle's non-acoustic background: the fixed mount line near 7-8 kHz and
   the instrument noise band are there as much as in the expansion, the chamber mode is not;
3. per slice the background is subtracted (what combustion excited remains) and the highest
   peak inside the band (kept below the 15-17 kHz noise band) is the resonance, refined by
   parabolic interpolation of the log spectrum;
4. the paper's quality index: second-highest over highest peak of the window's (background-
   subtracted) mean spectrum, in [0, 1] (0 clean, 1 noise); the evidence that the mode was
   excited at all: the expansion-to-compression energy ratio at the tracked line, since a
   motored trace can look clean.

The per-slice frequencies, raw (unpegged) mean pressures and volumes are returned; the
mass (eq. 1) is formed after pegging by ``stages.trapped_mass``.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
from pydantic import Field, field_validator
from scipy import signal

from .physics.geometry import EngineGeometry
from .registry import Params, stage

_FS_GROUP = 0.04  # cycles whose sampling rates differ by < 4 % share one filter design


class ResonanceParams(Params):
    window_deg: tuple[float, float] = Field((90.0, 140.0), description="analysis window, deg aTDC")
    reference_window_deg: tuple[float, float] = Field((-110.0, -40.0), description="compression window, deg")
    band_Hz: tuple[float, float] = Field((3000.0, 14000.0), description="where the (1,0) line may be, Hz")
    slice_samples: int = Field(128, ge=16, le=4096)
    hop_samples: int = Field(32, ge=1, le=4096)
    highpass_order: int = Field(4, ge=1, le=10)
    peak_exclusion_Hz: float = Field(600.0, gt=0.0, description="half-width around the first peak ignored for the second")
    notch_background_lines: int = Field(1, ge=0, le=3, description="strongest compression-stroke lines notched out")
    notch_q: float = Field(12.0, gt=1.0, le=100.0, description="quality factor of those notches")
    notch_prominence: float = Field(4.0, ge=1.0, description="a line must stand this far above the band's mean level")

    @field_validator("window_deg", "reference_window_deg", "band_Hz")
    @classmethod
    def _ordered(cls, v):
        if not v[0] < v[1]:
            raise ValueError("must be (low, high) with low < high")
        return v


@functools.lru_cache(maxsize=512)
def _highpass_sos(order: int, wn: float) -> np.ndarray:
    return signal.butter(order, wn, btype="highpass", output="sos")


@functools.lru_cache(maxsize=512)
def _notch_ba(w0: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    return signal.iirnotch(w0, q, fs=2.0)


@functools.lru_cache(maxsize=512)
def _cascade(order: int, wn: float, notches: tuple[float, ...], q: float) -> np.ndarray:
    """High-pass sections followed by one notch section per line (normalised frequencies)."""
    sections = [_highpass_sos(order, wn)]
    for w0 in notches:
        b, a = _notch_ba(w0, q)
        sections.append(signal.tf2sos(b, a))
    return np.concatenate(sections)


@functools.lru_cache(maxsize=512)
def _initial_state(order: int, wn: float, notches: tuple[float, ...], q: float) -> np.ndarray:
    """scipy's ``sosfilt_zi`` of the cascade, (sections, 1, 2): a linear solve per section, half of what a
    ``sosfiltfilt`` call on a few hundred samples costs when it is redone on every call."""
    zi = signal.sosfilt_zi(_cascade(order, wn, notches, q))
    return zi.reshape(zi.shape[0], 1, 2)


def zero_phase(sos: np.ndarray, zi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``scipy.signal.sosfiltfilt(sos, x, axis=-1)`` (odd padding of scipy's default length) of each row of ``x``,
    with the initial state ``zi`` (:func:`_initial_state`) given: the same operations in the same order, so the
    same numbers (``tests/test_stage_resonance.py`` checks them bit for bit)."""
    taps = 2 * sos.shape[0] + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    edge = 3 * taps
    if x.shape[-1] <= edge:
        raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    ext = np.concatenate((2 * x[:, :1] - x[:, edge:0:-1], x, 2 * x[:, -1:] - x[:, -2:-(edge + 2):-1]), axis=-1)
    y, _ = signal.sosfilt(sos, ext, axis=-1, zi=zi * ext[:, :1])
    y, _ = signal.sosfilt(sos, y[:, ::-1], axis=-1, zi=zi * y[:, -1:])
    return y[:, ::-1][:, edge:-edge]


def filtered_window(x: np.ndarray, fs_Hz: np.ndarray, cutoff_Hz: float, order: int, lines_Hz: list[float], q: float) -> np.ndarray:
    """Zero-phase Butterworth high-pass and notches at ``lines_Hz`` of each row (one sos cascade,
    as scipy sosfiltfilt), designed per group of similar sampling rates."""
    out = np.empty_like(x)
    group = np.round(np.log(fs_Hz) / _FS_GROUP)
    for g in np.unique(group):
        rows = group == g
        fs = float(np.exp(g * _FS_GROUP))
        notches = tuple(round(f0 / (0.5 * fs), 4) for f0 in lines_Hz if f0 < 0.45 * fs)
        design = (order, round(min(cutoff_Hz / (0.5 * fs), 0.95), 4), notches, q)
        out[rows] = zero_phase(_cascade(*design), _initial_state(*design), x[rows])
    return out


def background_lines_Hz(x_ref: np.ndarray, fs_Hz: np.ndarray, band_Hz, count: int, prominence: float) -> list[float]:
    """The strongest lines of the compression stroke in the band (Hz), shared by the batch: the
    non-acoustic lines (sensor passage, mount) that are there whether or not combustion happened."""
    if count == 0 or x_ref.shape[0] == 0:
        return []
    n = x_ref.shape[1]
    spec = np.abs(np.fft.rfft(x_ref * signal.windows.hann(n, sym=False), axis=1))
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


def stft_slices(x: np.ndarray, slice_samples: int, hop: int):
    """|STFT| of each row over slices that lie wholly inside it: (rows, freqs, slices), and the slice centres."""
    sft = signal.ShortTimeFFT(signal.windows.hann(slice_samples, sym=False), hop, fs=1.0)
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


@stage("resonance", kind="cycle", params=ResonanceParams, inputs=("batch", "engine"), outputs=("resonance",), version="1")
def resonance(batch, engine: EngineGeometry, params: ResonanceParams) -> dict[str, np.ndarray]:
    """Per cycle: per-slice resonant frequency (Hz), raw pressure (bar) and volume (m^3) at the
    slice centres, the quality index, the excitation ratio and the tracked line's frequency and slope."""
    theta = batch.theta_deg
    fs = 1.0 / (batch.duration_s / batch.n_samples)  # samples per second of each block
    p = batch.samples  # float32; the windows are converted, not the block
    n = len(batch)
    win = (theta >= params.window_deg[0]) & (theta < params.window_deg[1])
    ref = (theta >= params.reference_window_deg[0]) & (theta < params.reference_window_deg[1])
    if win.sum() < params.slice_samples or ref.sum() < params.slice_samples:
        raise ValueError(f"the windows hold fewer than {params.slice_samples} samples at "
                         f"{batch.resolution_deg} deg resolution")
    cutoff = 0.7 * params.band_Hz[0]
    p_win = np.nan_to_num(p[:, win].astype(np.float64), copy=False)
    xr = filtered_window(np.nan_to_num(p[:, ref].astype(np.float64), copy=False), fs, cutoff, params.highpass_order, [], params.notch_q)
    lines = background_lines_Hz(xr, fs, params.band_Hz, params.notch_background_lines, params.notch_prominence)
    x = filtered_window(p_win, fs, cutoff, params.highpass_order, lines, params.notch_q)
    if lines:
        xr = filtered_window(np.nan_to_num(p[:, ref].astype(np.float64), copy=False), fs, cutoff, params.highpass_order, lines, params.notch_q)
    spec, f_norm, centres = stft_slices(x, params.slice_samples, params.hop_samples)  # (n, F, S)
    spec_ref, _, _ = stft_slices(xr, params.slice_samples, params.hop_samples)
    background = spec_ref.mean(axis=2, keepdims=True)  # the cycle's non-acoustic lines
    excited = np.clip(spec - background, 0.0, None)

    f_Hz = f_norm[None, :] * fs[:, None]  # (n, F)
    in_band = (f_Hz >= params.band_Hz[0]) & (f_Hz <= params.band_Hz[1])
    masked = np.where(in_band[:, :, None], excited, 0.0)
    k = np.argmax(masked, axis=1)  # (n, S)
    peak = np.take_along_axis(masked, k[:, None, :], axis=1)[:, 0, :]
    k_ref = _refine(np.where(in_band[:, :, None], spec, 1e-30), k)
    step = f_Hz[:, 1] - f_Hz[:, 0]
    f_slice = f_Hz[:, :1] + k_ref * step[:, None]
    f_slice = np.where(peak > 0.0, f_slice, np.nan)

    # quality index on the window's mean excited spectrum: second-highest over highest peak
    mean = masked.mean(axis=2)
    k1 = np.argmax(mean, axis=1)
    first = mean[np.arange(n), k1]
    far = np.abs(f_Hz - f_Hz[np.arange(n), k1][:, None]) > params.peak_exclusion_Hz
    local_max = np.zeros_like(mean, dtype=bool)
    local_max[:, 1:-1] = (mean[:, 1:-1] >= mean[:, :-2]) & (mean[:, 1:-1] >= mean[:, 2:])
    second = np.where(far & local_max & in_band, mean, 0.0).max(axis=1)
    quality = np.where(first > 0.0, np.clip(second / np.where(first > 0, first, 1.0), 0.0, 1.0), 1.0)
    # excitation: expansion over compression energy around the tracked line
    near = np.abs(f_Hz - f_Hz[np.arange(n), k1][:, None]) <= params.peak_exclusion_Hz
    e_exp = np.where(near, spec.mean(axis=2) ** 2, 0.0).sum(axis=1)
    e_ref = np.where(near, background[:, :, 0] ** 2, 0.0).sum(axis=1)
    excitation = e_exp / np.maximum(e_ref, 1e-30)

    first_index = np.flatnonzero(win)[0]
    idx = first_index + centres
    theta_c = theta[idx]
    V_c = engine.volume_m3(theta_c)
    # slice-mean raw pressure (the mass needs p at the slice: averaged over its own length)
    p_mean = _window_means(p_win, centres, params.slice_samples)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a cycle without any line: NaN
        tracked = np.nanmedian(f_slice, axis=1) if n else np.zeros(0)
    ok = np.isfinite(f_slice)
    slope = _slope(theta_c, f_slice)
    return {
        "cylinder": np.full(n, batch.cylinder, dtype=np.int64),
        "log_time_ns": batch.log_time_ns,
        "f_slices_Hz": f_slice,
        "p_raw_slices_bar": p_mean,
        "v_slices_m3": np.broadcast_to(V_c, (n, V_c.size)).copy(),
        "theta_slices_deg": np.broadcast_to(theta_c, (n, theta_c.size)).copy(),
        "quality": quality,
        "excitation_ratio": excitation,
        "line_Hz": tracked,
        "line_slope_Hz_per_deg": slope,
        "slices_found": ok.sum(axis=1),
        "notched_Hz": np.full(n, lines[0] if lines else np.nan),
    }


def _window_means(p: np.ndarray, centres: np.ndarray, width: int) -> np.ndarray:
    """Mean of each row over ``width`` samples centred on each of ``centres`` (cumulative sums)."""
    c = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(np.nan_to_num(p), axis=1)], axis=1)
    lo = np.clip(centres - width // 2, 0, p.shape[1])
    hi = np.clip(centres + width - width // 2, 0, p.shape[1])
    return (c[:, hi] - c[:, lo]) / (hi - lo)


def _slope(theta: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Least-squares slope of f against theta per row, ignoring NaN slices (Hz per deg)."""
    ok = np.isfinite(f)
    w = ok.astype(float)
    n = w.sum(axis=1)
    tm = (w * theta).sum(axis=1) / np.maximum(n, 1)
    fm = np.where(ok, f, 0.0).sum(axis=1) / np.maximum(n, 1)
    dt = (theta[None, :] - tm[:, None]) * w
    num = (dt * (np.where(ok, f, 0.0) - fm[:, None])).sum(axis=1)
    den = (dt * dt).sum(axis=1)
    return np.where((n >= 3) & (den > 0), num / np.where(den > 0, den, 1.0), np.nan)
