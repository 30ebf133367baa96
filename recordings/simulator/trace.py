"""The measured pressure trace of a cycle: acoustics, instrument lines, noise and offset.

From the coarse thermodynamic solution (``cycle.py``) to the crank-angle samples that the
indicating system writes, vectorised over cycles and samples:

- the thermodynamic pressure, interpolated onto the block's crank-angle grid (cubic);
- the chamber resonance after combustion onset: a decaying oscillation whose
  instantaneous frequency follows Draper, f = k_b(theta) sqrt(gamma R T) / (pi D), with an
  engine-specific effective k_b (not 1.8412) and a bowl departure near TDC that fades with
  piston distance (its decay length in proportion to the bore); the (1,0) mode dominant, (2,0)
  and (0,1) weaker, except on engines whose (2,0) rings harder all through the expansion; random
  amplitude and phase per cycle and a share of poorly excited cycles;
- none, one or two fixed non-acoustic lines (sensor passage or mount, 5-14 kHz) in every stroke,
  and an instrument noise band (12-25 kHz) or none; white sensor noise; occasional spikes;
- the indicating system's anti-aliasing: tones within 20 % of the Nyquist frequency of the
  crank-angle sampling (3 n / resolution) fade out, and none above it is written;
- the piezo chain: transducer gain error, a drifting charge-amplifier offset (the block
  is not pegged) and a 16-bit-like quantisation.

``acoustics="realistic"`` (``--acoustics realistic``) makes the chamber as hard to read as measured
traces are (method notes, contract 1.2), with the engine's :class:`~.engine.RealisticAcoustics`:

- a structural or transducer line stronger than the (1,0) after combustion, nearly fixed in frequency
  (it drifts by at most 3 % over the stroke, it does not follow the gas), where a chamber mode could be
  (2.2-3.2 x the (1,0) at mid-expansion, or between the (1,0) and the (2,0)), decaying slowly;
- a compression-stroke line in the (1,0)'s band, motored too, stronger in the compression than in the
  expansion, whose frequency moves with the piston, against the gas;
- band noise over the (1,0)'s band in the compression stroke: the (1,0) stands only 1.5-3 x above the
  same band at the mirrored compression angles;
- on some engines an early (1,0) below Draper's (k_eff 5-15 % low from 40 deg, rising, a step to the
  true value at 80-110 deg): clean late only;
- the (2,0) at a bowl-shifted 1.49-1.62 x the (1,0) (a flat chamber's 1.659), on some engines as a
  partner of 0.2-0.8 of the (1,0)'s amplitude ringing as long;
- dropouts of the (1,0) over 20-60 % of a cycle's window, and a factor-of-three cycle-to-cycle scatter
  of its excitation;
- a 12-16-bit ADC over a 200-250 bar full scale instead of the fixed 2^-8 bar step.

``classic`` (the default) is the synthesis above, bit for bit as before ``realistic`` came.

The Bessel roots are scipy's (``jnp_zeros``), the piston distance the simulator's own
(``slider_crank``): nothing here is the estimator's.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.special import jnp_zeros

from . import slider_crank
from .cycle import CycleSolution
from .engine import REFERENCE_GAS, Engine, RealisticAcoustics

# Roots of J_m'(x) = 0 for the rigid-wall cylinder's modes (m, n) = (1,0), (2,0), (0,1)
BESSEL_10 = float(jnp_zeros(1, 1)[0])  # 1.8412
BESSEL_20 = float(jnp_zeros(2, 1)[0])  # 3.0542
BESSEL_01 = float(jnp_zeros(0, 1)[0])  # 3.8317

ADC_STEP_BAR = 2.0**-8  # quantisation of the indicating channel, bar
NOISE_BAND_WIDTH_HZ = 1200.0
TAPER_DEG = (280.0, 300.0)  # the acoustic synthesis fades out here (the gas has left)
HIGHER_MODES_DEG = 90.0  # (2,0) and (0,1) decay twice as fast: synthesised this far past onset
NOISE_TABLE_SIZE = 1 << 22
MAX_EXCITATION_BAR = 2.0  # saturation of the (1,0) amplitude at combustion onset
ANTI_ALIAS_PASS = 0.8  # the indicating system's anti-aliasing filter passes up to this share of Nyquist
TRUTH_MID_DEG = 115.0  # where the truth gives the (1,0) frequency (mid of the 90-140 deg window)
TRUTH_ANGLES_DEG = (60.0, 80.0, 100.0, 115.0, 130.0)  # ... and the synthesised (1,0)'s frequency along the expansion
ACOUSTICS = ("classic", "realistic")  # synthesize's acoustics, --acoustics
# realistic acoustics
DISTORTION_FROM_DEG = 40.0  # the early (1,0)'s deficit is full up to here, half of it at clean_from_deg
DROPOUT_SLICE_DEG = 8.0  # the (1,0)'s amplitude is gated slice by slice (linear between slice centres) ...
DROPOUT_SPAN_DEG = (40.0, 200.0)  # ... over this span
DROPOUT_LEVEL = (0.05, 0.3)  # a dropout's gain
DROPOUT_MEAN_LEVEL = 0.5 * (DROPOUT_LEVEL[0] + DROPOUT_LEVEL[1])
STRUCT_DRIFT_DEG = 150.0  # the structural line's drift is spread over TDC to here
STRUCT_ONSET_MAX = 8.0  # the structural line at onset at most this many times its amplitude at TRUTH_MID_DEG (slow engines)
COMP_SPAN_DEG = (-180.0, 180.0)  # the compression line is synthesised here (tapered at both ends)
COMP_NOISE_DEG = (-178.0, -2.0)  # the compression noise, tapered over COMP_NOISE_TAPER_DEG at both ends
COMP_NOISE_TAPER_DEG = 6.0
COMP_NOISE_BAND = (0.7, 1.35)  # the band of the compression noise, relative to the cycle's (1,0) at 115 deg
MOTORED_REF_BAR = 0.04  # the typical (1,0) amplitude the compression lines scale with when no cycle burns


@dataclass
class TraceLayout:
    start_angle_deg: float = -360.0
    resolution_deg: float = 0.1
    n_samples: int = 7200

    @classmethod
    def for_resolution(cls, resolution_deg: float) -> "TraceLayout":
        """720 deg from -360 at ``resolution_deg`` (which must divide 720)."""
        n = int(round(720.0 / resolution_deg))
        return cls(-360.0, float(resolution_deg), n)

    @property
    def theta_deg(self) -> np.ndarray:
        return self.start_angle_deg + self.resolution_deg * np.arange(self.n_samples)


@dataclass
class TraceExtras:
    """Per-cycle truth about the synthesised trace (B,)."""

    excitation_bar: np.ndarray  # initial (1,0) amplitude at combustion onset
    amplitude_window_bar: np.ndarray  # mean (1,0) amplitude over 90-140 deg aTDC
    poorly_excited: np.ndarray  # bool: barely excited at combustion, or its ring in the window below the sensor's noise
    spikes: np.ndarray  # number of spike samples in the block
    offset_bar: np.ndarray  # charge-amplifier offset at the block start
    f10_mid_Hz: np.ndarray  # the true (1,0) frequency at TRUTH_MID_DEG, k_b sqrt(gamma R T) / (pi D)
    f10_at_Hz: np.ndarray | None = None  # (B, TRUTH_ANGLES_DEG): the (1,0) as synthesised there (an early distortion in)


def catmull_rom_matrix(grid_deg: np.ndarray, at_deg: np.ndarray) -> sparse.csr_matrix:
    """Sparse (len(grid), len(at)) matrix M with ``values @ M`` the Catmull-Rom cubic
    interpolation of rows sampled on the uniform ``grid_deg`` at ``at_deg`` (ends extrapolated linearly)."""
    n = grid_deg.size
    step = grid_deg[1] - grid_deg[0]
    pos = (np.asarray(at_deg, dtype=float) - grid_deg[0]) / step
    i = np.clip(np.floor(pos).astype(np.int64), 0, n - 2)
    t = pos - i
    t2, t3 = t * t, t * t * t
    w = 0.5 * np.stack([-t + 2 * t2 - t3, 2 - 5 * t2 + 3 * t3, t + 4 * t2 - 3 * t3, -t2 + t3])
    rows = np.stack([i - 1, i, i + 1, i + 2])
    cols = np.broadcast_to(np.arange(t.size), rows.shape)
    # linear extrapolation at the ends: v[-1] = 2 v[0] - v[1], v[n] = 2 v[n-1] - v[n-2]
    lo, hi = rows < 0, rows > n - 1
    extra_rows = np.concatenate([np.zeros(lo.sum(), int), np.ones(lo.sum(), int),
                                 np.full(hi.sum(), n - 1), np.full(hi.sum(), n - 2)])
    extra_cols = np.concatenate([cols[lo], cols[lo], cols[hi], cols[hi]])
    extra_w = np.concatenate([2 * w[lo], -w[lo], 2 * w[hi], -w[hi]])
    keep = ~(lo | hi)
    m = sparse.coo_matrix(
        (np.concatenate([w[keep], extra_w]), (np.concatenate([rows[keep], extra_rows]), np.concatenate([cols[keep], extra_cols]))),
        shape=(n, t.size),
    )
    return m.tocsc()


@functools.lru_cache(maxsize=16)
def _resampler(grid: tuple[float, float, int], at: tuple[float, float, int]) -> sparse.csc_matrix:
    g0, gstep, gn = grid
    a0, astep, an = at
    return catmull_rom_matrix(g0 + gstep * np.arange(gn), a0 + astep * np.arange(an)).T.tocsr()


@functools.lru_cache(maxsize=16)
def _resampler32(grid: tuple[float, float, int], at: tuple[float, float, int]) -> sparse.csr_matrix:
    return _resampler(grid, at).astype(np.float32)


def cubic_resample(values: np.ndarray, grid_deg: np.ndarray, at_deg: np.ndarray) -> np.ndarray:
    """Catmull-Rom interpolation of the rows of ``values`` (uniform ``grid_deg``) at the uniform ``at_deg``."""
    key_grid = (float(grid_deg[0]), float(grid_deg[1] - grid_deg[0]), int(grid_deg.size))
    step = float(at_deg[1] - at_deg[0]) if at_deg.size > 1 else 1.0
    key_at = (float(at_deg[0]), step, int(at_deg.size))
    matrix = _resampler32(key_grid, key_at) if values.dtype == np.float32 else _resampler(key_grid, key_at)
    return (matrix @ values.T).T


@functools.lru_cache(maxsize=4)
def _noise_table(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(NOISE_TABLE_SIZE, dtype=np.float32)


def gaussian_rows(rng: np.random.Generator, table_seed: int, rows: int, n: int) -> np.ndarray:
    """(rows, n) standard normal float32 noise: windows at random offsets of a large table.

    Drawing 10^9 fresh normals costs more than the rest of the trace; windows of a 4 M
    sample table are as good for sensor noise (rows overlap with probability ~ n / 4 M).
    """
    table = _noise_table(table_seed)
    view = np.lib.stride_tricks.sliding_window_view(table, n)
    return view[rng.integers(0, table.size - n, rows)]


def bessel_factor(engine: Engine, theta_deg: np.ndarray) -> np.ndarray:
    """Effective k_b(theta) of the (1,0) mode: the engine's k_eff with the bowl departure near TDC,
    fading over ``bowl_x_per_bore`` bores of piston travel."""
    g, h = engine.geometry, engine.hidden
    x = slider_crank.piston_distance_m(theta_deg, g.stroke_m, g.conrod_m)
    return h.k_eff * (1.0 + h.bowl_shift * np.exp(-x / (h.bowl_x_per_bore * g.bore_m)) + h.k_slope * (x / g.stroke_m - 0.5))


def nyquist_Hz(speed_rpm, resolution_deg: float) -> np.ndarray:
    """Half the crank-angle sampling rate 6 n / resolution, Hz."""
    return 3.0 * np.asarray(speed_rpm, dtype=float) / resolution_deg


def anti_alias_gain(f_Hz, f_nyquist_Hz) -> np.ndarray:
    """The anti-aliasing filter's gain: 1 below ANTI_ALIAS_PASS of Nyquist, a cosine taper to 0 at Nyquist."""
    z = np.clip((np.asarray(f_Hz) / f_nyquist_Hz - ANTI_ALIAS_PASS) / (1.0 - ANTI_ALIAS_PASS), 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * z))


def mode10_frequency_Hz(engine: Engine, sol: CycleSolution) -> np.ndarray:
    """Draper's (1,0) frequency with the engine's k_b(theta) on the coarse grid (B, n_theta); 0 where T is unknown."""
    with np.errstate(invalid="ignore"):
        c = np.sqrt(sol.gamma * sol.R_J_per_kg_K * sol.T_K)
    return np.nan_to_num(bessel_factor(engine, sol.theta_deg) * c / (np.pi * engine.geometry.bore_m))


def early_distortion(ra: RealisticAcoustics, theta_deg: np.ndarray) -> np.ndarray:
    """Factor on Draper's (1,0) frequency of an early-distorted engine: 1 - deficit up to DISTORTION_FROM_DEG,
    1 - deficit / 2 at clean_from_deg (rising linearly), then a step to 1 (clean)."""
    theta = np.asarray(theta_deg, dtype=float)
    rise = np.clip((theta - DISTORTION_FROM_DEG) / (ra.clean_from_deg - DISTORTION_FROM_DEG), 0.0, 1.0)
    return np.where(theta < ra.clean_from_deg, 1.0 - ra.early_deficit * (1.0 - 0.5 * rise), 1.0)


def reference_f10_Hz(engine: Engine) -> float:
    """The engine's (1,0) at TRUTH_MID_DEG for the reference gas: what the realistic fixed lines are placed by."""
    gamma, R, T = REFERENCE_GAS
    k_b = float(bessel_factor(engine, np.array([TRUTH_MID_DEG]))[0])
    return k_b * float(np.sqrt(gamma * R * T)) / (np.pi * engine.geometry.bore_m)


def struct_frequency_factor(ra: RealisticAcoustics, theta_deg: np.ndarray) -> np.ndarray:
    """The structural line's frequency over its nominal: a drift of ``struct_drift`` from TDC to STRUCT_DRIFT_DEG."""
    return 1.0 + ra.struct_drift * np.clip(np.asarray(theta_deg, dtype=float) / STRUCT_DRIFT_DEG, 0.0, 1.0)


def comp_frequency_factor(engine: Engine, theta_deg: np.ndarray) -> np.ndarray:
    """The compression line's frequency over its mid-stroke value: 1 + slope (x / S - 0.5), x the piston distance
    (it falls while compression heats the gas, rises while expansion cools it)."""
    g = engine.geometry
    x = slider_crank.piston_distance_m(np.asarray(theta_deg, dtype=float), g.stroke_m, g.conrod_m)
    return 1.0 + engine.hidden.realistic.comp_slope * (x / g.stroke_m - 0.5)


def comp_envelope(ra: RealisticAcoustics, theta_deg: np.ndarray) -> np.ndarray:
    """The compression line's relative amplitude: 1 in the compression stroke, ``comp_expansion_share`` in the
    expansion (a cosine from -10 to +25 deg), tapered over the first and last 15 deg of COMP_SPAN_DEG."""
    theta = np.asarray(theta_deg, dtype=float)
    lo, hi = COMP_SPAN_DEG
    fall = 0.5 * (1.0 + np.cos(np.pi * np.clip((theta + 10.0) / 35.0, 0.0, 1.0)))
    level = ra.comp_expansion_share + (1.0 - ra.comp_expansion_share) * fall
    edge = np.clip(np.minimum(theta - lo, hi - theta) / 15.0, 0.0, 1.0)
    return level * 0.5 * (1.0 - np.cos(np.pi * edge))


def dropout_gate(rng: np.random.Generator, ra: RealisticAcoustics, theta_deg: np.ndarray, B: int) -> np.ndarray:
    """(B, len(theta)) float32 gain on the (1,0): per cycle a share of DROPOUT_SLICE_DEG slices (ra.dropout_share
    +- 0.15) down to 5-30 %, linear between slice centres, 1 outside DROPOUT_SPAN_DEG."""
    g0, g1 = DROPOUT_SPAN_DEG
    n = int(np.ceil((g1 - g0) / DROPOUT_SLICE_DEG)) + 1
    share = np.clip(ra.dropout_share + rng.uniform(-0.15, 0.15, (B, 1)), 0.1, 0.75)
    off = rng.random((B, n)) < share
    level = np.where(off, rng.uniform(*DROPOUT_LEVEL, (B, n)), 1.0).astype(np.float32)
    level[:, 0] = level[:, -1] = 1.0
    pos = np.clip((np.asarray(theta_deg, dtype=float) - g0) / DROPOUT_SLICE_DEG, 0.0, n - 1.0)
    i0 = np.minimum(pos.astype(np.int64), n - 2)
    t = (pos - i0).astype(np.float32)
    gate = level[:, i0] * (np.float32(1.0) - t)
    gate += level[:, i0 + 1] * t
    return gate


def compression_noise(rng: np.random.Generator, f_centre_Hz: np.ndarray, dt: np.ndarray, n: int) -> np.ndarray:
    """(B, n) float32 unit-rms noise band-limited per row to COMP_NOISE_BAND x ``f_centre_Hz``."""
    from scipy import fft

    B = f_centre_Hz.shape[0]
    spec = fft.rfft(rng.standard_normal((B, n), dtype=np.float32), axis=1)
    bins = np.arange(spec.shape[1], dtype=float)[None, :]
    scale = (n * dt)[:, None]  # bin k is k / (n dt) Hz
    keep = (bins >= COMP_NOISE_BAND[0] * f_centre_Hz[:, None] * scale) & (bins <= COMP_NOISE_BAND[1] * f_centre_Hz[:, None] * scale)
    spec *= keep
    noise = fft.irfft(spec, n, axis=1).astype(np.float32)
    rms = np.sqrt(np.mean(noise.astype(np.float64) ** 2, axis=1))
    noise *= (1.0 / np.where(rms > 0.0, rms, 1.0)).astype(np.float32)[:, None]
    return noise


def synthesize(
    engine: Engine,
    sol: CycleSolution,
    speed_rpm: np.ndarray,
    cylinder: np.ndarray,
    offset_bar: np.ndarray,
    rng: np.random.Generator,
    layout: TraceLayout,
    spike_rate_per_cycle: float,
    noise_seed: int,
    acoustics: str = "classic",
) -> tuple[np.ndarray, TraceExtras]:
    """Pressure blocks in bar, float32 (B, n_samples), as the piezo chain delivers them.

    ``acoustics``: ``classic`` or ``realistic`` (the module's docstring)."""
    if acoustics not in ACOUSTICS:
        raise ValueError(f"unknown acoustics {acoustics!r}: expected classic or realistic")
    realistic = acoustics == "realistic"
    h = engine.hidden
    ra = h.realistic
    B = speed_rpm.shape[0]
    theta = layout.theta_deg
    N = theta.size
    dt = layout.resolution_deg / (6.0 * speed_rpm)  # s per sample (constant speed in a block)
    f_nyq = nyquist_Hz(speed_rpm, layout.resolution_deg)
    p_bar = cubic_resample((sol.p_Pa * 1e-5).astype(np.float32), sol.theta_deg, theta)
    f10_coarse = mode10_frequency_Hz(engine, sol)
    f10_mid = f10_coarse[:, int(np.argmin(np.abs(sol.theta_deg - TRUTH_MID_DEG)))]
    f10_synth = f10_coarse * early_distortion(ra, sol.theta_deg)[None, :] if realistic and ra.early_deficit > 0.0 else f10_coarse
    f10_at = np.stack([f10_synth[:, int(np.argmin(np.abs(sol.theta_deg - a)))] for a in TRUTH_ANGLES_DEG], axis=1)

    # --- chamber acoustics after combustion onset
    burning = np.isfinite(sol.soc_deg)
    soc = np.where(burning, sol.soc_deg, 1e9)
    poor = rng.random(B) < h.poor_excitation_share * (1.6 - np.clip(sol.mass_fuel_kg / 40e-6, 0.0, 1.0))
    # the chamber rings harder with a steeper premixed burn, but saturates (as measured traces do)
    drive = h.excitation_bar_per_bar_deg * sol.premixed_rise_bar_per_deg
    typical = MAX_EXCITATION_BAR * np.tanh(drive / MAX_EXCITATION_BAR)
    scatter = rng.lognormal(0.0, ra.excitation_sigma if realistic else 0.45, B)
    weak = np.where(poor, rng.uniform(0.02, 0.15, B), 1.0)
    excitation = typical * scatter * weak
    psi = rng.uniform(0.0, 1.0, (3, B, 1))
    a20 = (ra.mode20_gain if realistic else h.mode20_ratio) * rng.uniform(0.5, 1.5, (B, 1))
    # a (2,0) that rings as long as the (1,0): the dominant one (classic), the family partner (realistic)
    long20 = (ra.mode20_gain > 0.0) if realistic else h.mode20_dominant
    typical_window = np.zeros(B)  # the (1,0)'s mean amplitude over 90-140 deg without its cycle's scatter and dropouts
    a01 = h.mode01_ratio * rng.uniform(0.5, 1.5, (B, 1))
    amp_window = np.zeros(B)
    lo = int(np.searchsorted(theta, max(float(soc[burning].min()) - 1.0, theta[0]))) if burning.any() else N
    hi = int(np.searchsorted(theta, TAPER_DEG[1]))
    if lo < hi:
        th = theta[lo:hi]
        f_coarse = f10_coarse
        if realistic and ra.early_deficit > 0.0:
            f_coarse = f10_coarse * early_distortion(ra, sol.theta_deg)[None, :]
        cycles = np.cumsum(cubic_resample(f_coarse, sol.theta_deg, th) * dt[:, None], axis=1)  # phase in cycles
        t_after = ((th[None, :] - soc[:, None]) * (dt / layout.resolution_deg)[:, None]).astype(np.float32)
        np.clip(t_after, 0.0, None, out=t_after)
        decay = np.exp(t_after * np.float32(-1.0 / h.acoustic_decay_s))
        diffusion = cubic_resample(sol.diffusion_rate, sol.theta_deg, th).astype(np.float32)
        np.clip(diffusion, 0.0, None, out=diffusion)
        diffusion *= np.float32(0.25)
        diffusion += decay
        np.clip(t_after, 0.0, 1.5e-4, out=t_after)  # onset ramp over 0.15 ms
        diffusion *= t_after
        taper = 0.5 * (1.0 + np.cos(np.pi * np.clip((th - TAPER_DEG[0]) / (TAPER_DEG[1] - TAPER_DEG[0]), 0.0, 1.0)))
        env = diffusion
        env *= (excitation[:, None] / 1.5e-4).astype(np.float32)
        env *= taper.astype(np.float32)[None, :]
        two_pi = np.float32(2.0 * np.pi)
        ratio20, ratio01 = BESSEL_20 / BESSEL_10, BESSEL_01 / BESSEL_10
        w = (th >= 90.0) & (th <= 140.0)
        if realistic:
            ratio20 = ra.mode20_freq_ratio
            if w.any():
                typical_window = env[:, w].mean(axis=1) / (scatter * weak)
            env *= dropout_gate(rng, ra, th, B)
        # the anti-aliasing filter, per mode along the block (all ones in the usual case: skipped)
        f_top = float(np.max(f_coarse, initial=0.0)) * ratio01
        aliased = f_top > ANTI_ALIAS_PASS * float(np.min(f_nyq))
        gains = ({k: cubic_resample(anti_alias_gain(f_coarse * r, f_nyq[:, None]), sol.theta_deg, th).astype(np.float32)
                  for k, r in (("10", 1.0), ("20", ratio20), ("01", ratio01))} if aliased else None)
        acoustic = np.sin(two_pi * ((cycles + psi[0]) % 1.0).astype(np.float32))
        if gains is not None:
            acoustic *= gains["10"]
        # the weaker modes decay twice as fast (their amplitude also carries the (1,0) decay) and are
        # synthesised HIGHER_MODES_DEG past onset; a dominant (2,0) rings as long as the (1,0) does
        m = int(np.searchsorted(th, min(float(soc[burning].max()) + HIGHER_MODES_DEG, th[-1])))
        head, dhead = cycles[:, :m], decay[:, :m]
        w20 = np.ones_like(dhead) if long20 else dhead
        higher = (w20 * a20 * np.sin(two_pi * ((head * ratio20 + psi[1]) % 1.0)) * (1.0 if gains is None else gains["20"][:, :m])
                  + dhead * a01 * np.sin(two_pi * ((head * ratio01 + psi[2]) % 1.0)) * (1.0 if gains is None else gains["01"][:, :m]))
        acoustic[:, :m] += higher.astype(np.float32)
        if long20 and m < th.size:
            tail = cycles[:, m:]
            acoustic[:, m:] += (a20 * np.sin(two_pi * ((tail * ratio20 + psi[1]) % 1.0))
                                * (1.0 if gains is None else gains["20"][:, m:])).astype(np.float32)
        acoustic *= env
        p_bar[:, lo:hi] += acoustic
        if w.any():
            amp_window = env[:, w].mean(axis=1)

    if realistic:
        _realistic_lines(p_bar, engine, sol, rng, theta, dt, f_nyq, burning, soc, typical_window, scatter * weak, f10_mid)

    # --- instrument lines and noise over the whole block, in float32: a phase error of
    # 1e-3 rad after 7200 samples is far below what either line needs
    k = np.arange(N, dtype=np.float32)
    two_pi = np.float32(2.0 * np.pi)
    # the mount lines: the draws are made for both (amplitude 0: the engine lacks that line), so a
    # recording's randomness does not depend on how many lines its engine has
    for line_Hz, line_bar in ((h.mount_line_Hz, h.mount_line_bar), (h.mount_line2_Hz, h.mount_line2_bar)):
        line_amp = (line_bar * anti_alias_gain(line_Hz, f_nyq)[:, None] * rng.uniform(0.7, 1.3, (B, 1))).astype(np.float32)
        line_step = (2.0 * np.pi * line_Hz * dt).astype(np.float32)[:, None]
        line_phase = two_pi * rng.random((B, 1), dtype=np.float32)
        if line_bar > 0.0:
            p_bar += line_amp * np.sin(line_step * k + line_phase)
    band_noise = gaussian_rows(rng, noise_seed, B, N)  # drawn with or without a band (same randomness after it)
    if h.noise_band_bar > 0.0:
        walk = np.cumsum(band_noise, axis=1)
        band_step = (2.0 * np.pi * h.noise_band_Hz * dt).astype(np.float32)[:, None]
        walk *= np.sqrt(2.0 * np.pi * NOISE_BAND_WIDTH_HZ * dt).astype(np.float32)[:, None]
        walk += band_step * k
        band_amp = (h.noise_band_bar * np.sqrt(2.0) * anti_alias_gain(h.noise_band_Hz, f_nyq)).astype(np.float32)[:, None]
        p_bar += band_amp * np.cos(walk)
    p_bar += np.float32(h.sensor_noise_bar) * gaussian_rows(rng, noise_seed, B, N)

    # --- piezo chain: gain, offset with a slow drift inside the block, spikes, quantisation
    gain = np.asarray(h.gain, dtype=np.float32)[cylinder - 1]
    drift = rng.normal(0.0, 0.01, B).astype(np.float32)
    p_bar *= gain[:, None]
    p_bar += drift[:, None] * (k / np.float32(N))
    p_bar += offset_bar.astype(np.float32)[:, None]
    n_spikes = rng.poisson(spike_rate_per_cycle, B) if spike_rate_per_cycle > 0 else np.zeros(B, dtype=np.int64)
    rows = np.repeat(np.arange(B), n_spikes)
    if rows.size:
        cols = rng.integers(0, N, rows.size)
        p_bar[rows, cols] += (rng.choice([-1.0, 1.0], rows.size) * rng.uniform(3.0, 15.0, rows.size)).astype(np.float32)
    step = ra.adc_step_bar if realistic else ADC_STEP_BAR
    p_bar *= np.float32(1.0 / step)
    np.round(p_bar, out=p_bar)
    p_bar *= np.float32(step)
    # a ring that has decayed below the sensor's own noise by the window cannot be measured, however it started
    poor = poor | (burning & (amp_window < h.sensor_noise_bar))
    extras = TraceExtras(excitation_bar=excitation, amplitude_window_bar=amp_window, poorly_excited=poor,
                         spikes=n_spikes, offset_bar=offset_bar, f10_mid_Hz=f10_mid, f10_at_Hz=f10_at)
    return p_bar, extras


def _realistic_lines(p_bar: np.ndarray, engine: Engine, sol: CycleSolution, rng: np.random.Generator, theta: np.ndarray,
                     dt: np.ndarray, f_nyq: np.ndarray, burning: np.ndarray, soc: np.ndarray, typical_window: np.ndarray,
                     cycle_scatter: np.ndarray, f10_mid: np.ndarray) -> None:
    """Add the realistic acoustics' structural line, compression line and compression noise to ``p_bar`` (in place)."""
    ra = engine.hidden.realistic
    B = p_bar.shape[0]
    two_pi = np.float32(2.0 * np.pi)
    f_ref = reference_f10_Hz(engine)
    # what the lines scale with: the cycle's typical (1,0) at mid-expansion (motored: the burning cycles' median, or
    # MOTORED_REF_BAR); the compression's with the dropouts' expected loss too (the (1,0)'s expected window amplitude)
    fired = burning & (typical_window > 0.0)
    ref = np.where(fired, typical_window, float(np.median(typical_window[fired])) if fired.any() else MOTORED_REF_BAR)
    ref_gated = ref * (1.0 - ra.dropout_share * (1.0 - DROPOUT_MEAN_LEVEL))

    # --- the structural line: from combustion onset, decaying slowly, nearly fixed in Hz
    f_s = ra.struct_ratio * f_ref
    s_amp = (ra.struct_gain * ref * np.sqrt(cycle_scatter) * rng.lognormal(0.0, 0.2, B) * anti_alias_gain(f_s, f_nyq))
    s_phase = rng.random((B, 1))
    if burning.any():
        lo = int(np.searchsorted(theta, max(float(soc[burning].min()) - 1.0, theta[0])))
        hi = int(np.searchsorted(theta, TAPER_DEG[1]))
        th = theta[lo:hi]
        cum = np.cumsum(struct_frequency_factor(ra, th))
        line = np.sin(two_pi * ((f_s * dt[:, None] * cum[None, :] + s_phase) % 1.0).astype(np.float32))
        t_rel = (th[None, :] - TRUTH_MID_DEG) * (dt / (th[1] - th[0] if th.size > 1 else 1.0))[:, None]
        t_on = (th[None, :] - soc[:, None]) * (dt / (th[1] - th[0] if th.size > 1 else 1.0))[:, None]
        env = np.exp(np.minimum(-t_rel / ra.struct_decay_s, np.log(STRUCT_ONSET_MAX))) * np.clip(t_on / 1.5e-4, 0.0, 1.0)
        taper = 0.5 * (1.0 + np.cos(np.pi * np.clip((th - TAPER_DEG[0]) / (TAPER_DEG[1] - TAPER_DEG[0]), 0.0, 1.0)))
        env *= (np.where(burning, s_amp, 0.0)[:, None] * taper[None, :])
        line *= env.astype(np.float32)
        p_bar[:, lo:hi] += line

    # --- the compression line: motored too, its frequency with the piston (against the gas)
    f_c = ra.comp_ratio * f_ref
    c_amp = ra.comp_gain * ref_gated * rng.uniform(0.7, 1.3, B) * anti_alias_gain(f_c * (1.0 + 0.5 * ra.comp_slope), f_nyq)
    c_phase = rng.random((B, 1))
    lo, hi = (int(i) for i in np.searchsorted(theta, COMP_SPAN_DEG))
    if lo < hi:
        th = theta[lo:hi]
        cum = np.cumsum(comp_frequency_factor(engine, th))
        line = np.sin(two_pi * ((f_c * dt[:, None] * cum[None, :] + c_phase) % 1.0).astype(np.float32))
        line *= (c_amp[:, None] * comp_envelope(ra, th)[None, :]).astype(np.float32)
        p_bar[:, lo:hi] += line

    # --- band noise over the (1,0)'s band in the compression stroke
    lo, hi = (int(i) for i in np.searchsorted(theta, COMP_NOISE_DEG))
    if lo < hi:
        th = theta[lo:hi]
        edge = np.clip(np.minimum(th - COMP_NOISE_DEG[0], COMP_NOISE_DEG[1] - th) / COMP_NOISE_TAPER_DEG, 0.0, 1.0)
        noise = compression_noise(rng, f10_mid, dt, th.size)
        gain = ra.comp_noise_share * ref_gated * anti_alias_gain(f10_mid, f_nyq)
        noise *= (gain[:, None] * (0.5 * (1.0 - np.cos(np.pi * edge)))[None, :]).astype(np.float32)
        p_bar[:, lo:hi] += noise
