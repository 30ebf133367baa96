"""Which line is the chamber's mode: evidence from the gas, pooled over cycles (SI units, pure functions).

A chamber mode's frequency follows the gas: Draper, f = k c / (pi D) with c^2 = gamma p V / m, so the Bessel
root a line would need at a mass m,

    k_eff = pi D f sqrt(m / (gamma p V)),

is the same in every slice of the expansion (the gas cools, f falls with it) and from cycle to cycle at any
operating condition: it is the chamber's (its bowl moves it off the flat cylinder's roots), not the cycle's.
A structural or transducer line holds its frequency while the gas cools, so its k_eff drifts through the
stroke and moves with the load; noise keeps no k_eff at all. the method notes (``docs/method.md``) (its last
section) says what measured traces show of this.

The mass m here is the compression-stroke bracket's (``trapped_mass.mass_bracket_kg``), independent of the
resonance; its error is common to every line of a cycle, so it moves the lines' k_eff together and leaves
their ratios alone. The family, (1,0) and its (2,0) partner, is decided over the cycles of a condition: an
exponentially weighted histogram of the lines' k_eff (a forgetting factor, as the second paper's adaptation
of a look-up table, eq. 30-31 there), the (1,0) member the peak inside the admissible range that, with its
partner at a (2,0)/(1,0) ratio (a bowl lowers it 5-10 % from the flat chamber's 1.659), explains most lines.
"""

from __future__ import annotations

import numpy as np

from .recurrence import linear_recurrence
from .robust import centred_pairs, nanmedian_rows

LOG_K_RANGE = (np.log(1.0), np.log(12.0))  # histogram of k_eff: from below every (1,0) root to above (3,0) of a deep bowl
LOG_K_STEP = 0.01  # bins of 1 % in k_eff


def k_eff(f_Hz, p_Pa, V_m3, mass_kg, gamma, bore_m: float):
    """The Bessel root a line at ``f_Hz`` would need if it were a chamber mode of gas of mass ``mass_kg`` (kg) at
    pressure ``p_Pa`` (Pa) in volume ``V_m3`` (m^3): k = pi D f sqrt(m / (gamma p V)) (Draper, eq. 1 solved for k_b).
    NaN where the pressure or volume is not positive."""
    pV = np.asarray(gamma) * np.asarray(p_Pa) * np.asarray(V_m3)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.pi * bore_m * np.asarray(f_Hz) * np.sqrt(np.asarray(mass_kg) / pV)
    return np.where(pV > 0, k, np.nan)


def line_tracks(k: np.ndarray, tolerance: float):
    """Per line of ``k`` (..., slices): its median k_eff over the slices where it was found, the share of those
    slices within ``tolerance`` (relative) of that median, and its drift: the least-squares change of log k_eff from
    the first to the last slice (a chamber mode's is near 0; a fixed line's follows the gas's temperature, 10-30 %
    over an expansion). Lines found in fewer than 3 slices have NaN drift."""
    shape = k.shape
    flat = k.reshape(-1, shape[-1])
    med = nanmedian_rows(flat)
    logk = np.log(np.where(flat > 0, flat, np.nan))
    found = np.isfinite(logk)
    with np.errstate(invalid="ignore"):
        agree = (np.abs(logk - np.log(med)[:, None]) <= np.log1p(tolerance)) & found
    n = found.sum(axis=1)
    share = np.where(n > 0, agree.sum(axis=1) / np.maximum(n, 1), 0.0)
    s = np.arange(shape[-1], dtype=float)
    w = found.astype(float)
    sm = (w * s).sum(axis=1) / np.maximum(n, 1)
    ym = np.where(found, logk, 0.0).sum(axis=1) / np.maximum(n, 1)
    ds = (s[None, :] - sm[:, None]) * w
    num = (ds * (np.where(found, logk, 0.0) - ym[:, None])).sum(axis=1)
    den = (ds * ds).sum(axis=1)
    width = np.where(found, s, -np.inf).max(axis=1, initial=-np.inf) - np.where(found, s, np.inf).min(axis=1, initial=np.inf)
    drift = np.where((n >= 3) & (den > 0), num / np.where(den > 0, den, 1.0) * np.maximum(width, 0.0), np.nan)
    return med.reshape(shape[:-1]), share.reshape(shape[:-1]), drift.reshape(shape[:-1])


def histogram_bins() -> np.ndarray:
    """Centres of the k_eff histogram's bins (log k_eff)."""
    return np.arange(LOG_K_RANGE[0], LOG_K_RANGE[1] + 0.5 * LOG_K_STEP, LOG_K_STEP)


def line_evidence(k: np.ndarray, weight: np.ndarray, smoothing_bins: float, origin: float = LOG_K_RANGE[0],
                  bins: int | None = None) -> np.ndarray:
    """(cycles, bins) evidence of one chunk of cycles: every slice of every line (``k``, (cycles, lines, slices),
    k_eff) adds its line's ``weight`` (cycles, lines; any sign) to the bin of its k_eff, the histogram then smoothed
    by a Gaussian of ``smoothing_bins`` bins (the slices' frequency resolution). ``origin`` and ``bins`` give another
    histogram of 1 % bins from exp(``origin``) (a line's frequency in Hz, say); by default the k_eff histogram's."""
    centres = histogram_bins() if bins is None else origin + LOG_K_STEP * np.arange(bins)
    n, B = k.shape[0], centres.size
    logk = np.log(np.where(k > 0, k, np.nan))
    w = np.broadcast_to(weight[:, :, None], k.shape)
    ok = np.isfinite(logk) & (w != 0) & (logk >= centres[0]) & (logk <= centres[-1])
    b = np.rint((np.where(ok, logk, centres[0]) - centres[0]) / LOG_K_STEP).astype(np.int64)
    rows = np.broadcast_to(np.arange(n)[:, None, None], k.shape)
    H = np.bincount((rows * B + b)[ok], weights=w[ok], minlength=n * B).astype(float).reshape(n, B)  # int when empty
    half = int(np.ceil(3.0 * smoothing_bins))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / smoothing_bins) ** 2)
    out = np.zeros_like(H)
    for d, g in zip(range(-half, half + 1), kernel / kernel.sum()):  # a few shifted adds, vectorised over cycles
        if d >= 0:
            out[:, d:] += g * H[:, : B - d]
        else:
            out[:, :d] += g * H[:, -d:]
    return out


def pooled(evidence: np.ndarray, forgetting: float, carry=None, seed_cycles: int = 0):
    """Exponentially weighted sum of the cycles' evidence along axis 0: H[k] = forgetting H[k-1] + e[k], continuing
    ``carry`` (the second paper's forgetting factor). At the start (no ``carry``) the sum starts from the evidence of
    the first ``seed_cycles`` cycles, so that the first cycles of a recording are read with more than their own
    evidence (a look ahead of that many cycles at the start only). Returns (H, carry)."""
    alpha = np.full(evidence.shape, forgetting)
    x0 = evidence[:seed_cycles].sum(axis=0) if carry is None and seed_cycles > 0 else 0.0
    return linear_recurrence(alpha, evidence, x0=x0, axis=0, carry=carry, return_carry=True)


def decide_family(H: np.ndarray, log_k10_lo: np.ndarray, log_k10_hi: np.ndarray, ratio_range: tuple[float, float],
                  tolerance: float, min_evidence: float = 0.0, min_share: float = 0.0):
    """The (1,0) member's k_eff and its (2,0) partner's, per row of pooled evidence ``H`` (cycles, bins).

    Each bin inside the row's admissible (1,0) range [``log_k10_lo``, ``log_k10_hi``] is a hypothesis; its score is
    the evidence within ``tolerance`` of it plus the strongest evidence at a (2,0)/(1,0) ratio in ``ratio_range``
    above it, the latter counted up to the former (the family's lines together; a partner confirms a member, and a
    (1,0) line never becomes the partner of an empty hypothesis below it). The best hypothesis's (1,0) k_eff, its partner's (NaN when no partner
    stands at a fifth of the (1,0)'s evidence), and the share of the row's evidence the family explains. No family
    (NaN) where the (1,0) member's evidence is below ``min_evidence`` (a line's weight is at most 1 a cycle: lines of
    that many cycles) or the family explains less than ``min_share`` of the evidence (noise agrees by chance only)."""
    centres = histogram_bins()
    n, B = H.shape
    half = max(1, int(round(np.log1p(tolerance) / LOG_K_STEP)))
    c = np.concatenate([np.zeros((n, 1)), np.cumsum(H, axis=1)], axis=1)
    idx = np.arange(B)
    lo, hi = np.clip(idx - half, 0, B), np.clip(idx + half + 1, 0, B)
    near = c[:, hi] - c[:, lo]  # evidence within the tolerance of each bin
    # the partner's evidence within half the tolerance: a chamber mode's k_eff is sharp over a campaign, a fixed line's
    # smears over 10-20 % as the load moves the gas temperature
    q = max(1, half // 2)
    narrow = c[:, np.clip(idx + q + 1, 0, B)] - c[:, np.clip(idx - q, 0, B)]
    r_lo = int(np.floor(np.log(ratio_range[0]) / LOG_K_STEP))
    r_hi = int(np.ceil(np.log(ratio_range[1]) / LOG_K_STEP))
    partner = np.zeros((n, B))
    partner_at = np.full((n, B), -1)
    for d in range(r_lo, r_hi + 1):  # a few tens of offsets, each vectorised over cycles and bins
        shifted = np.full((n, B), 0.0)
        if d < B:
            shifted[:, : B - d] = narrow[:, d:]
        better = shifted > partner
        partner = np.where(better, shifted, partner)
        partner_at = np.where(better, idx[None, :] + d, partner_at)
    admissible = (centres[None, :] >= log_k10_lo[:, None]) & (centres[None, :] <= log_k10_hi[:, None])
    score = np.where(admissible, near + np.minimum(partner, near), -1.0)  # a partner confirms a member, never makes one
    best = np.argmax(score, axis=1)
    rows = np.arange(n)
    total = H.sum(axis=1)
    share = np.clip(score[rows, best] / np.where(total > 0, total, 1.0), 0.0, 1.0)
    got = (score[rows, best] > 0) & (total > 0) & (near[rows, best] >= min_evidence) & (share >= min_share)
    has_partner = got & (partner[rows, best] >= 0.2 * near[rows, best])
    # a hypothesis scores the evidence within the tolerance of it: the member is the peak of H there
    b10 = _peak_near(H, best, -half, half)
    k10 = np.where(got, np.exp(centres[b10]), np.nan)
    k20 = np.where(has_partner, np.exp(centres[_peak_near(H, b10, r_lo, r_hi)]), np.nan)
    return k10, k20, np.where(got, share, 0.0)


SLOPE_CLIP = (-2.0, 3.0)  # a slice's line can jump to a neighbour: one cycle's slope counts at most this far out


def slope_weights(beta: np.ndarray, se: np.ndarray, se_floor: float) -> tuple[np.ndarray, ...]:
    """What each line adds to the pooled gas-following slope: w, w beta, w beta^2 and w^2 (cycles, lines), with the
    weight w = 1 / max(``se``, ``se_floor``)^2 (a short window's slope is noise-limited; a floor keeps a few cycles with
    three clean slices from outweighing the rest) and ``beta`` clipped to SLOPE_CLIP; 0 where a line has no slope."""
    ok = np.isfinite(beta) & np.isfinite(se)
    w = np.where(ok, 1.0 / np.square(np.maximum(np.nan_to_num(se), se_floor)), 0.0)
    b = np.clip(np.where(ok, beta, 0.0), *SLOPE_CLIP)
    return w, w * b, w * b * b, w * w


def _bins_of(value: np.ndarray, origin: float, bins: int):
    """The 1 % bins (from exp(``origin``), ``bins`` of them) of ``value``, and where they exist (finite and inside)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        b = np.rint((np.log(value) - origin) / LOG_K_STEP)
    ok = np.isfinite(b) & (b >= 0) & (b < bins)
    return np.where(ok, b, 0).astype(np.int64), ok


def near_sum(H: np.ndarray, value: np.ndarray, tolerance: float, origin: float = LOG_K_RANGE[0]) -> np.ndarray:
    """Per row of the pooled histogram ``H`` (cycles, bins of 1 % from exp(``origin``)) and each of its ``value``
    (cycles, lines): the evidence within ``tolerance`` (relative) of the value; 0 where the value is NaN or outside."""
    n, B = H.shape
    half = max(1, int(round(np.log1p(tolerance) / LOG_K_STEP)))
    b, ok = _bins_of(value, origin, B)
    c = np.concatenate([np.zeros((n, 1)), np.cumsum(H, axis=1)], axis=1)
    rows = np.arange(n)[:, None]
    return np.where(ok, c[rows, np.clip(b + half + 1, 0, B)] - c[rows, np.clip(b - half, 0, B)], 0.0)


def near_peak(H: np.ndarray, value: np.ndarray, tolerance: float, origin: float = LOG_K_RANGE[0]) -> np.ndarray:
    """Per row of the pooled histogram ``H`` (cycles, bins of 1 % from exp(``origin``)) and each of its ``value``
    (cycles, lines): the highest evidence within ``tolerance`` (relative) of the value, the height of the cluster the
    value belongs to wherever in it the value lies; 0 where the value is NaN or outside."""
    B = H.shape[1]
    half = max(1, int(round(np.log1p(tolerance) / LOG_K_STEP)))
    b, ok = _bins_of(value, origin, B)
    cols = np.clip(b[:, :, None] + np.arange(-half, half + 1)[None, None, :], 0, B - 1)  # (n, lines, 2 half + 1)
    return np.where(ok, np.take_along_axis(H[:, None, :], cols, axis=2).max(axis=2), 0.0)


def pooled_slope(sw: np.ndarray, swb: np.ndarray, swb2: np.ndarray, sww: np.ndarray, se_floor: float):
    """The pooled gas-following slope and its standard error from the recent cycles' sums near a line's k_eff (each
    (cycles, lines): :func:`slope_weights` binned by k_eff, pooled, summed with :func:`near_sum`): the weighted mean of
    the slopes, its error from their own weighted scatter over the effective number of cycles (sum w)^2 / sum w^2.
    Over a short window one cycle's slope is 0.2-0.5 uncertain; pooled over a condition's cycles, a line fixed in Hz
    reads 0 to a few hundredths. NaN where fewer than three cycles' slopes were pooled there; the error is at least
    ``se_floor``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        n_eff = np.where(sww > 0, sw * sw / sww, 0.0)
        known = (sw > 0) & (n_eff >= 3.0)
        mean = np.where(known, swb / sw, np.nan)
        var = np.maximum(swb2 / sw - mean * mean, 0.0)
        se = np.where(known, np.maximum(np.sqrt(var / n_eff), se_floor), np.nan)
    return mean, se


def keeps_its_frequency(beta, se, fixed_slope: float, draper_tolerance: float) -> np.ndarray:
    """Whether a line's pooled gas-following slope ``beta`` (standard error ``se``) shows a line that keeps its
    frequency: it could be a fixed line's (within ``fixed_slope`` of 0, give or take two standard errors: a structural
    line drifts 3 % while the gas cools 30-45 %) and cannot be Draper's (farther than ``draper_tolerance`` from 1,
    beyond two standard errors). A chamber mode the bowl distorts rises against the gas (a slope well below 0) and is
    not such a line; neither is a slope too uncertain to exclude Draper's. False where ``beta`` is NaN."""
    with np.errstate(invalid="ignore"):
        fixed_like = np.abs(beta) - 2.0 * se <= fixed_slope
        not_draper = np.abs(beta - 1.0) - 2.0 * se > draper_tolerance
    return np.isfinite(beta) & fixed_like & not_draper


def _peak_near(H: np.ndarray, at: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Per row, the bin of the highest ``H`` from ``lo`` to ``hi`` bins off ``at``."""
    B = H.shape[1]
    offsets = np.arange(lo, hi + 1)
    cols = np.clip(at[:, None] + offsets[None, :], 0, B - 1)
    return cols[np.arange(H.shape[0]), np.argmax(np.take_along_axis(H, cols, axis=1), axis=1)]


def gas_following(f_Hz: np.ndarray, gamma_pV: np.ndarray, min_span: float):
    """How a line's frequency moves with the gas over the slices where it was found: the least-squares slope beta of
    log f against 0.5 log(gamma p V) (``f_Hz`` (..., slices), ``gamma_pV`` broadcast to it, J). Draper's chamber
    mode has beta = 1 (f^2 proportional to gamma p V / m, the mass fixed while the valves are closed); a line that
    keeps its frequency (structural, transducer) has beta = 0. Returns beta and its standard error (from the fit's
    residuals: a slice's frequency is a few per cent uncertain, the gas changes 5-15 % over a window); both NaN
    where the gas's own change over those slices is below ``min_span`` (of log sqrt(gamma p V)): too little to tell
    the two apart."""
    y = np.log(np.where(f_Hz > 0, f_Hz, np.nan))
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.broadcast_to(0.5 * np.log(np.where(gamma_pV > 0, gamma_pV, np.nan)), y.shape)
    ok = np.isfinite(x) & np.isfinite(y)
    n, _, _, dx, dy = centred_pairs(x, y)
    var = (dx * dx).sum(axis=-1)
    span = np.where(ok, x, -np.inf).max(axis=-1, initial=-np.inf) - np.where(ok, x, np.inf).min(axis=-1, initial=np.inf)
    beta = (dx * dy).sum(axis=-1) / np.where(var > 0, var, 1.0)
    residual = np.where(ok, dy - beta[..., None] * dx, 0.0)
    se = np.sqrt((residual * residual).sum(axis=-1) / np.maximum(n - 2, 1) / np.where(var > 0, var, np.inf))
    judged = (n >= 3) & (span >= min_span) & (var > 0)
    return np.where(judged, beta, np.nan), np.where(judged, se, np.nan)


def flat_window(dev: np.ndarray, x: np.ndarray, near: float, slope_tolerance: float) -> np.ndarray:
    """The crank-angle window where the mode holds, per row: the longest run of consecutive bins (most bins with a
    value; the later one of equal length) where the pooled members' log k_eff off the family's (``dev``, (rows, bins),
    NaN where unknown: skipped, neither breaking a run nor counted) stays within ``near`` of it and keeps it as a
    chamber mode keeps it: its spread over the run (max - min) at most ``slope_tolerance`` times the gas's change over
    the run (``x`` = 0.5 log(gamma p V) per bin), i.e. the pooled track's slope against the gas within
    ``slope_tolerance`` of Draper's 1, the test a member's own slope must pass. An early-distorted mode (k_eff low and
    rising until the bowl's effect fades) is left out where it rises. A run starts and ends on a known bin; rows where
    no run holds two known bins: no bin (``False``)."""
    n, S = dev.shape
    known = np.isfinite(dev) & np.isfinite(x)
    ok = known & (np.abs(np.where(known, dev, 0.0)) <= near)
    best_len, best_a, best_b = np.zeros(n, dtype=int), np.zeros(n, dtype=int), np.full(n, -1)
    for a in range(S):  # at most bins^2 / 2 runs, each vectorised over rows
        alive = ok[:, a].copy()
        if not alive.any():
            continue
        hi, lo = np.where(alive, dev[:, a], -np.inf), np.where(alive, dev[:, a], np.inf)
        length = alive.astype(int)
        for b in range(a + 1, S):
            alive &= ok[:, b] | ~known[:, b]  # an unknown bin is skipped
            if not alive.any():
                break
            at = alive & known[:, b]
            hi, lo = np.where(at, np.maximum(hi, dev[:, b]), hi), np.where(at, np.minimum(lo, dev[:, b]), lo)
            length = length + at
            with np.errstate(invalid="ignore"):
                good = at & (hi - lo <= slope_tolerance * np.abs(x[:, b] - x[:, a]))
            better = good & (length >= best_len)
            best_len, best_a, best_b = (np.where(better, length, best_len), np.where(better, a, best_a),
                                        np.where(better, b, best_b))
    s = np.arange(S)[None, :]
    return (best_len[:, None] >= 2) & (s >= best_a[:, None]) & (s <= best_b[:, None])
