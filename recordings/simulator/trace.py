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
from .engine import Engine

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
) -> tuple[np.ndarray, TraceExtras]:
    """Pressure blocks in bar, float32 (B, n_samples), as the piezo chain delivers them."""
    h = engine.hidden
    B = speed_rpm.shape[0]
    theta = layout.theta_deg
    N = theta.size
    dt = layout.resolution_deg / (6.0 * speed_rpm)  # s per sample (constant speed in a block)
    f_nyq = nyquist_Hz(speed_rpm, layout.resolution_deg)
    p_bar = cubic_resample((sol.p_Pa * 1e-5).astype(np.float32), sol.theta_deg, theta)
    f10_coarse = mode10_frequency_Hz(engine, sol)
    f10_mid = f10_coarse[:, int(np.argmin(np.abs(sol.theta_deg - TRUTH_MID_DEG)))]

    # --- chamber acoustics after combustion onset
    burning = np.isfinite(sol.soc_deg)
    soc = np.where(burning, sol.soc_deg, 1e9)
    poor = rng.random(B) < h.poor_excitation_share * (1.6 - np.clip(sol.mass_fuel_kg / 40e-6, 0.0, 1.0))
    # the chamber rings harder with a steeper premixed burn, but saturates (as measured traces do)
    drive = h.excitation_bar_per_bar_deg * sol.premixed_rise_bar_per_deg
    excitation = (MAX_EXCITATION_BAR * np.tanh(drive / MAX_EXCITATION_BAR) * rng.lognormal(0.0, 0.45, B)
                  * np.where(poor, rng.uniform(0.02, 0.15, B), 1.0))
    psi = rng.uniform(0.0, 1.0, (3, B, 1))
    a20 = h.mode20_ratio * rng.uniform(0.5, 1.5, (B, 1))
    a01 = h.mode01_ratio * rng.uniform(0.5, 1.5, (B, 1))
    amp_window = np.zeros(B)
    lo = int(np.searchsorted(theta, max(float(soc[burning].min()) - 1.0, theta[0]))) if burning.any() else N
    hi = int(np.searchsorted(theta, TAPER_DEG[1]))
    if lo < hi:
        th = theta[lo:hi]
        f_coarse = f10_coarse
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
        w20 = np.ones_like(dhead) if h.mode20_dominant else dhead
        higher = (w20 * a20 * np.sin(two_pi * ((head * ratio20 + psi[1]) % 1.0)) * (1.0 if gains is None else gains["20"][:, :m])
                  + dhead * a01 * np.sin(two_pi * ((head * ratio01 + psi[2]) % 1.0)) * (1.0 if gains is None else gains["01"][:, :m]))
        acoustic[:, :m] += higher.astype(np.float32)
        if h.mode20_dominant and m < th.size:
            tail = cycles[:, m:]
            acoustic[:, m:] += (a20 * np.sin(two_pi * ((tail * ratio20 + psi[1]) % 1.0))
                                * (1.0 if gains is None else gains["20"][:, m:])).astype(np.float32)
        acoustic *= env
        p_bar[:, lo:hi] += acoustic
        w = (th >= 90.0) & (th <= 140.0)
        if w.any():
            amp_window = env[:, w].mean(axis=1)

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
    p_bar *= np.float32(1.0 / ADC_STEP_BAR)
    np.round(p_bar, out=p_bar)
    p_bar *= np.float32(ADC_STEP_BAR)
    # a ring that has decayed below the sensor's own noise by the window cannot be measured, however it started
    poor = poor | (burning & (amp_window < h.sensor_noise_bar))
    extras = TraceExtras(excitation_bar=excitation, amplitude_window_bar=amp_window, poorly_excited=poor,
                         spikes=n_spikes, offset_bar=offset_bar, f10_mid_Hz=f10_mid)
    return p_bar, extras
