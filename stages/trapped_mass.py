"""Trapped mass from the resonance (eq. 1): which line is the chamber's mode, its mass, and whether it can be.

For each candidate line of ``resotherm.stages.resonance`` and each mode it may be read as ((1,0) or (2,0)), every
slice's frequency gives the gas temperature through Draper, T = (pi D f / k_b)^2 / (gamma(T, lambda) R)
(gamma iterated on T, Lapuerta), and the mass follows from the gas law with the pegged slice pressure and
volume, m = p V / (R T): eq. 1, m = gamma p V k_b^2 / (f pi D)^2. A cycle's mass is the median over its
slices (robust to the slices where another line or a spike won); its standard uncertainty is the
median's own, sqrt(pi/2) x 1.4826 MAD over the square root of the independent slices (overlapping slices are
not independent; a median's efficiency is 2/pi),
combined with the uncertainty of k_b itself (the mass scales with k_b^2).

The compression stroke brackets the mass independently of the resonance: at the middle of the
polytropic window, m = p V / (R T), with T from a bounded temperature at IVC (the CAN intake
temperature plus the heating by walls and residual gas, or a wide range without CAN) compressed
polytropically with a bounded exponent, widened by a pegging margin and by the fuel injected after.

Which line is the mode is decided over the cycles of a condition, not cycle by cycle
(``resotherm.stages.physics.modes``): each line's k_eff, the Bessel root it would need at the bracket's mass,
slice by slice; an exponentially weighted histogram of the lines' k_eff over the cylinder's recent cycles
(``family_cycles``); the (1,0) member the peak inside the admissible range that, with its (2,0) partner,
explains most of it. The crank-angle window is the family's too: the longest run of slices where the recent
cycles' member lines, pooled, stay within ``window_tolerance`` of the family's k_eff and keep it as a chamber mode
keeps it (their pooled slope against the gas passes the members' own test: an early-distorted mode, low and rising
until the bowl's effect fades, is left out where it rises; ``modes.flat_window``); the other slices are left out of
the mass. Where the condition has no such run yet, the slices near the family's k_eff. Every cycle is
then read with the family: its line within ``family_tolerance`` of the (1,0) member (else of the (2,0)
partner, read with the family's measured ratio), found in enough of the window's slices and keeping its
k_eff there (a line that does not follow the gas is not the mode: its own slope over the window, or, where the
gas changes too little there for one cycle to tell, the condition's pooled track). A cycle with an excited line that fits no
member is ``mode_unconfirmed``, never read as another mode.

A cycle is valid only if its line was excited (standing ``min_prominence`` above the window's own spectral
floor, with ``min_excitation_ratio`` (1.5) times the energy at the mirrored compression angles, or
``min_member_excitation_ratio`` (1.0) at the family's own k_eff), read with the family,
and both its Draper temperature and its mass are possible: inside the admissible gas temperatures of the
window and inside the bracket, given the k_b in use and its uncertainty (uncalibrated: the whole admissible
range of k_b). ``resonance_reason`` says why not (``missing_samples``: the window holds NaN or infinite samples, which the
filters would have read as zeros; ``not_excited``, ``mode_unconfirmed``, ``not_gas_following``,
``few_slices``, ``impossible_temperature``, ``outside_mass_bracket``).

``k_b`` defaults to the (1,0) root (scipy.special.jnp_zeros); a calibration (``resotherm calibrate``,
reference [28] of the paper) scales it per engine, with its relative standard uncertainty.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field, field_validator

from .physics import gas, modes
from .physics.geometry import EngineGeometry
from .physics.resonance import BESSEL_10
from .physics.robust import centred_pairs, nanmedian_rows
from .registry import Params, stage
from .tables import INTAKE_TEMP_DEGC, INTAKE_TEMP_TC_DEGC, array_column, by_row, lambda_at, signal_at

MODES = ("1,0", "2,0")  # the family's members a line is read as
ANGLE_BIN_DEG = 2.0  # the window's pooled track, by crank angle: bins finer than a slice's hop at any speed
REPEAT_TOLERANCE = 0.02  # a line's k_eff or Hz repeats within this (one cycle's line is known to 1-3 %)
REPEAT_MARGIN = 1.25  # ... and k_eff repeats clearly better than Hz when its evidence there is this many times more
LINE_C_RANGE_M_PER_S = (300.0, 1100.0)  # speeds of sound of any chamber gas: the Hz histogram spans k_eff 1-12 of them
HZ_BINS = int(np.ceil(np.log(12.0 * LINE_C_RANGE_M_PER_S[1] / LINE_C_RANGE_M_PER_S[0]) / modes.LOG_K_STEP)) + 1
POOLED_SLOPE_SE_FLOOR = 0.02  # the pooled slope's error from the cycles' scatter, never below this
MEDIAN_SE_FACTOR = float(np.sqrt(np.pi / 2.0))  # standard error of a median over that of a mean, normal samples


class TrappedMassParams(Params):
    k_b: float = Field(BESSEL_10, gt=0.5, lt=5.0, description="Bessel constant of the (1,0) mode")
    k_b_factor: float = Field(1.0, gt=0.3, lt=3.0, description="per-engine calibration of k_b (1 = uncalibrated)")
    k_b_factor_u: float = Field(0.0, ge=0.0, le=0.5, description="relative standard uncertainty of k_b_factor")
    k_b_point_u: float = Field(0.0, ge=0.0, le=0.5, description="relative scatter of the factor between operating "
                               "points (set by resotherm calibrate)")
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0)
    lambda_default: float = Field(1.6, ge=1.0, le=20.0, description="lambda when CAN gives none")
    gamma_iterations: int = Field(4, ge=1, le=20)
    min_excitation_ratio: float = Field(1.5, ge=0.0, description="expansion over compression energy at the line: a "
                                        "line combustion did not strengthen is the compression stroke's or the mount's")
    min_member_excitation_ratio: float = Field(1.0, ge=0.0, description="... or this much, for a line at the family's "
                                               "own k_eff (within half of family_tolerance): the pooled evidence names it")
    min_prominence: float = Field(2.0, ge=1.0, description="a line's amplitude over the window's own median spectral "
                                  "level in the band (6 dB), for a valid cycle")
    min_slice_share: float = Field(0.25, gt=0.0, le=1.0, description="share of the window's slices with the line "
                                   "for a valid cycle (a real (1,0) stands clear in a quarter of the slices of 80 % of "
                                   "cycles, in half of them of only 20 %)")
    intake_heating_K: tuple[float, float] = Field((-10.0, 100.0), description="gas at IVC minus the CAN intake "
                                                  "temperature (walls, residual gas), K")
    intake_temperature_range_K: tuple[float, float] = Field((275.0, 450.0), description="gas at IVC without a CAN "
                                                            "intake temperature, K")
    compression_exponent_range: tuple[float, float] = Field((1.28, 1.40), description="polytropic exponent IVC to "
                                                            "the bracket's angle")
    bracket_pressure_margin: float = Field(0.08, ge=0.0, lt=0.5, description="relative pegging and gain margin of "
                                           "the bracket's pressure")
    calibrated_k_sigmas: float = Field(3.0, gt=0.0, le=10.0, description="k_b range of a calibrated run: this many "
                                       "standard uncertainties (at least 2 %)")
    family_cycles: float = Field(250.0, ge=1.0, le=10000.0, description="memory of the pooled line evidence, cycles "
                                 "of the cylinder (forgetting factor 1 - 1 / family_cycles)")
    family_tolerance: float = Field(0.10, gt=0.0, lt=0.3, description="a line is a member within this relative "
                                    "distance of the family's k_eff")
    family_ratio_range: tuple[float, float] = Field((1.45, 1.72), description="(2,0)/(1,0) k_eff ratio of the "
                                                    "partner: a bowl lowers the flat chamber's 1.659 by 5-10 %")
    max_drift: float = Field(0.10, gt=0.0, lt=1.0, description="the pooled evidence weighs a line by how little its "
                             "k_eff changes over the window (Gaussian of this relative width)")
    min_gas_following: float = Field(0.5, ge=0.0, le=1.0, description="the slope of log f against 0.5 log(gamma p V) "
                                     "over the window: 1 a chamber mode (Draper), 0 a line that keeps its frequency; "
                                     "a member's lies within 1 - this of 1, give or take two standard errors")
    min_gas_span: float = Field(0.03, gt=0.0, le=0.5, description="the gas-following slope is judged only where "
                                "log sqrt(gamma p V) changes by this much over the line's slices (else: all slices)")
    slope_se_floor: float = Field(0.25, gt=0.0, le=1.0, description="the condition's pooled gas-following slope weighs "
                                  "a cycle's by 1 / max(u, this)^2 (a short window's slope is noise-limited: a few "
                                  "cycles with three clean slices do not outweigh the rest)")
    fixed_slope: float = Field(0.25, ge=0.0, lt=0.5, description="a line whose slope pooled over the condition lies "
                               "within this of 0 keeps its frequency as a structural line does (one drifts 3 % while the "
                               "gas cools 30-45 %: a slope of 0.1-0.2)")
    min_agree_share: float = Field(0.5, gt=0.0, le=1.0, description="share of a member's slices within "
                                   "family_tolerance of its median k_eff")
    window_tolerance: float = Field(0.05, gt=0.0, lt=0.3, description="a slice is in the window where the recent "
                                    "members' k_eff there is within this of the family's")
    window_cycles: float = Field(1000.0, ge=1.0, le=100000.0, description="memory of the window's pooled track by crank "
                                 "angle, cycles of the cylinder (where a bowl distorts the mode is the chamber's geometry, "
                                 "not the operating point's: longer than the family's)")
    fixed_line_ratio: float = Field(2.0, ge=1.0, description="a line that is no member, with less expansion over "
                                    "compression energy than this, is labelled fixed (in every stroke)")
    min_family_cycles: float = Field(3.0, ge=0.0, description="the family's (1,0) member needs the pooled evidence "
                                     "of this many cycles' lines (each line weighs at most 1)")
    min_family_share: float = Field(0.2, ge=0.0, le=1.0, description="... and to explain this share of all the "
                                    "lines' pooled evidence")
    seed_cycles: int = Field(16, ge=0, le=256, description="a recording's first cycles are read with the evidence of "
                             "its first this many cycles too (the runner's chunks hold thousands)")
    smoothing_bins: float = Field(1.5, gt=0.2, le=10.0, description="Gaussian width of the k_eff histogram, 1 % bins")

    @field_validator("intake_heating_K", "intake_temperature_range_K", "compression_exponent_range", "family_ratio_range")
    @classmethod
    def _ordered(cls, v):
        if not v[0] < v[1]:
            raise ValueError("must be (low, high) with low < high")
        return v


def draper_temperature_K(f_Hz, bore_m: float, k_b, R_J_per_kg_K: float, lambda_, iterations: int = 4):
    """Gas temperature from the resonant frequency, K: Draper solved for T with gamma(T, lambda)."""
    c2 = (np.pi * bore_m * np.asarray(f_Hz) / k_b) ** 2  # (gamma R T)
    T = c2 / (1.35 * R_J_per_kg_K)
    for _ in range(iterations):
        T = c2 / (gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lambda_) * R_J_per_kg_K)
    return T


def mass_bracket_kg(p_Pa, V_m3, V_ivc_m3, T_ivc_range_K, exponent_range, pressure_margin: float, lambda_min: float = 1.0):
    """Lower and upper trapped mass, kg, from one compression-stroke pressure (Pa) and volume (m^3): the gas law
    (eq. 2 solved for m) m = p V / (R_air T) with the polytrope T = T_ivc (V_ivc / V)^(n - 1) (K) over the
    bounded T_ivc and n; the upper bound adds the fuel injected later
    (at lambda >= ``lambda_min``), since the resonance sees the gas after combustion."""
    ratio = np.maximum(np.asarray(V_ivc_m3) / np.asarray(V_m3), 1.0)
    T_lo = np.asarray(T_ivc_range_K[0]) * ratio ** (exponent_range[0] - 1.0)
    T_hi = np.asarray(T_ivc_range_K[1]) * ratio ** (exponent_range[1] - 1.0)
    pV = np.asarray(p_Pa) * np.asarray(V_m3) / gas.R_AIR_J_PER_KG_K
    lo = pV * (1.0 - pressure_margin) / T_hi
    hi = pV * (1.0 + pressure_margin) / T_lo * (1.0 + gas.F_STOICH / lambda_min)
    return np.where(pV > 0, lo, np.nan), np.where(pV > 0, hi, np.nan)


def _intake_temperature_K(can, t_s: np.ndarray) -> np.ndarray:
    """The intake gas temperature, K, at ``t_s``: the test cell's thermocouple, else the ECU's sensor, else NaN."""
    for signal in (INTAKE_TEMP_TC_DEGC, INTAKE_TEMP_DEGC):
        T = signal_at(can, signal, t_s)
        if T is not None:
            return T + gas.ZERO_CELSIUS_K
    return np.full(t_s.size, np.nan)


def _overlaps(value, lo_factor, hi_factor, lo, hi):
    """Whether [value lo_factor, value hi_factor] meets [lo, hi] (NaN: no)."""
    with np.errstate(invalid="ignore"):
        return (value * hi_factor >= lo) & (value * lo_factor <= hi)



@stage("trapped_mass", kind="rows", params=TrappedMassParams, inputs=("resonance", "cycles", "can", "info", "engine"),
       outputs=("mass",), version="11")
def trapped_mass(resonance: pl.DataFrame, cycles: pl.DataFrame, can: dict, info: dict, engine: EngineGeometry,
                 params: TrappedMassParams, state: dict | None = None) -> dict:
    """Per cycle: ``mass_raw_kg`` (eq. 1, median over the window's slices of the line read with the family), its
    uncertainty, the Draper temperature, the ``mode`` read, the family (``family_k_eff``, ``family_ratio``,
    ``family_share``), the window used, the compression bracket, the paper's ``quality`` index, the excitation
    ratio, ``resonance_valid`` and ``resonance_reason``. ``state`` carries each cylinder's pooled evidence across
    chunks (None: the whole recording in one call)."""
    state = {} if state is None else state
    table = cycles.select("cylinder", "cycle", "log_time_ns", "t_s", "offset_bar", "p_comp_raw_bar", "comp_angle_deg").join(
        resonance, on=["cylinder", "log_time_ns"], how="left", maintain_order="left")
    n = table.height
    lines = array_column(table["lines_Hz"])  # (n, K), K >= 1
    K = lines.shape[1]
    f_all = array_column(table["lines_f_slices_Hz"]).reshape(n, K, -1)  # (n, K, S)
    S = f_all.shape[2]
    p_raw = array_column(table["p_raw_slices_bar"])
    V = array_column(table["v_slices_m3"])
    theta = array_column(table["theta_slices_deg"])
    amp = array_column(table["lines_amplitude_bar"])
    excitation = array_column(table["lines_excitation"])
    prominence = array_column(table["lines_prominence"])
    slope = array_column(table["lines_slope_Hz_per_deg"])
    k_range = array_column(table["k_b_range"])
    t_range = array_column(table["t_range_K"])
    t_s = table["t_s"].to_numpy()
    lam = lambda_at(can, t_s)
    lambda_assumed = ~np.isfinite(lam)  # counted in the summary: "lambda 1.6 assumed on N cycles"
    lam = np.where(lambda_assumed, params.lambda_default, np.clip(lam, 1.0, 20.0))
    offset = table["offset_bar"].to_numpy()
    rows = np.arange(n)

    # the compression-stroke bracket
    T_int = _intake_temperature_K(can, t_s)
    T_ivc_lo = np.where(np.isfinite(T_int), T_int + params.intake_heating_K[0], params.intake_temperature_range_K[0])
    T_ivc_hi = np.where(np.isfinite(T_int), T_int + params.intake_heating_K[1], params.intake_temperature_range_K[1])
    p_comp = (table["p_comp_raw_bar"].to_numpy() - offset) * 1e5
    V_comp = engine.volume_m3(table["comp_angle_deg"].to_numpy())
    bracket_lo, bracket_hi = mass_bracket_kg(p_comp, V_comp, engine.volume_m3(engine.ivc_deg), (T_ivc_lo, T_ivc_hi),
                                             params.compression_exponent_range, params.bracket_pressure_margin)
    centre = np.sqrt(bracket_lo * bracket_hi)

    # every line's k_eff slice by slice at the bracket's mass (the gas law gives the temperature for gamma)
    p_Pa = (p_raw - offset[:, None]) * 1e5
    with np.errstate(invalid="ignore", divide="ignore"):
        T_gas = p_Pa * V / (centre[:, None] * params.R_J_per_kg_K)
    gamma = gas.gamma_from_lambda(np.clip(np.nan_to_num(T_gas, nan=1000.0), 250.0, 4000.0), lam[:, None])
    k_all = modes.k_eff(f_all, p_Pa[:, None, :], V[:, None, :], centre[:, None, None], gamma[:, None, :], engine.bore_m)
    excited = ((excitation >= params.min_excitation_ratio) & (prominence >= params.min_prominence)
               & np.isfinite(lines) & np.isfinite(centre)[:, None])

    # the admissible (1,0) k_eff at the bracket's mass: the true k_b anywhere in k_b_range, the mass anywhere in the bracket
    with np.errstate(invalid="ignore", divide="ignore"):
        log_lo = np.log(k_range[:, 0]) + 0.5 * np.log(centre / bracket_hi)
        log_hi = np.log(k_range[:, 1]) + 0.5 * np.log(centre / bracket_lo)
    calibrated = params.k_b_factor != 1.0 or params.k_b_factor_u > 0.0 or params.k_b_point_u > 0.0
    factor = params.k_b_factor * params.k_b / BESSEL_10

    # how each line follows the gas over the whole window (1: Draper's chamber mode, 0: a fixed line)
    gamma_pV = gamma * p_Pa * V
    beta_all, se_all = modes.gas_following(f_all, gamma_pV[:, None, :], params.min_gas_span)
    with np.errstate(invalid="ignore", divide="ignore"):
        gas_x = 0.5 * np.log(np.where(gamma_pV > 0, gamma_pV, np.nan))  # what Draper's frequency follows, per slice
        logV = np.log(np.where(V > 0, V, np.nan))
    logV_bins = np.log(engine.volume_m3((np.arange(int(round(180.0 / ANGLE_BIN_DEG))) + 0.5) * ANGLE_BIN_DEG))
    family = {k: np.full(n, np.nan) for k in ("k10", "k20", "share")}
    window = np.zeros((n, S), dtype=bool)
    flat = np.zeros(n, dtype=bool)
    cylinders = table["cylinder"].to_numpy()
    for cyl in np.unique(cylinders):
        at = np.flatnonzero(cylinders == cyl)
        memory = state.setdefault(int(cyl), {})
        k10, k20, share, win, flat[at] = _family(k_all[at], beta_all[at], se_all[at], excited[at], log_lo[at],
                                                 log_hi[at], gas_x[at], theta[at], logV[at], logV_bins, params, memory)
        family["k10"][at], family["k20"][at], family["share"][at], window[at] = k10, k20, share, win

    # every line read against the family, over the window's slices
    k_win = np.where(window[:, None, :], k_all, np.nan)
    k_med, agree, drift = modes.line_tracks(k_win, params.family_tolerance)
    ratio = family["k20"] / family["k10"]
    tol = np.log1p(params.family_tolerance)
    with np.errstate(invalid="ignore", divide="ignore"):
        off_member = np.abs(np.log(k_med[:, :, None] / np.stack([family["k10"], family["k20"]], axis=1)[:, None, :]))
        member = off_member <= tol  # (n, K, 2): within the tolerance of the (1,0) member, of the (2,0) partner
        # a line at the family's own k_eff (within half the tolerance) is named by the condition's pooled evidence: it
        # needs only to stand above the window's floor and not to be weaker after combustion than before (a cycle's
        # excitation scatters by a factor of three; a compression-stroke line or noise in the band lifts the reference)
        at_family = (off_member <= np.log1p(0.5 * params.family_tolerance)).any(axis=2)
    excited = excited | (at_family & (excitation >= params.min_member_excitation_ratio)
                         & (prominence >= params.min_prominence) & np.isfinite(lines) & np.isfinite(centre)[:, None])
    found = np.isfinite(np.where(window[:, None, :], f_all, np.nan)).sum(axis=2)
    in_window = window.sum(axis=1)
    enough = found >= params.min_slice_share * np.maximum(in_window, 1)[:, None]
    # the gas-following test, over the window. Where the gas changes too little there to tell (NaN): a window where the
    # condition's pooled members follow the gas (``_family``) is the evidence itself (the slices left out of it are
    # where an early-distorted mode rises against the gas); any other window is judged over every slice
    beta, se = modes.gas_following(np.where(window[:, None, :], f_all, np.nan), gamma_pV[:, None, :], params.min_gas_span)
    fallback = ~np.isfinite(beta) & ~flat[:, None]
    beta, se = np.where(fallback, beta_all, beta), np.where(fallback, se_all, se)
    # a member fails where its slope is, beyond two standard errors, nearer a fixed line's 0 than Draper's 1 (or as far
    # above); where the cycle's own slope cannot tell (NaN), the condition's does: its pooled members follow the gas over
    # the window (flat), or the line is not shown to be the mode
    beta_ok = np.where(np.isnan(beta), flat[:, None], np.abs(beta - 1.0) - 2.0 * se <= 1.0 - params.min_gas_following)
    # the same test on the condition's slope at the line's k_eff, pooled over the cylinder's recent cycles: over a short
    # window one cycle cannot tell a line fixed in Hz from the mode (0.2-0.5 uncertain), their pooled slope can
    beta_pool = np.full((n, K), np.nan)
    se_pool = np.full((n, K), np.nan)
    sharp_k, sharp_f = np.zeros((n, K)), np.zeros((n, K))
    f_med = nanmedian_rows(np.where(window[:, None, :], f_all, np.nan).reshape(n * K, S)).reshape(n, K)
    f_origin = float(np.log(LINE_C_RANGE_M_PER_S[0] / (np.pi * engine.bore_m)))  # the lowest line of k_eff 1
    excited_beta = np.where(excited, beta, np.nan)
    forget = 1.0 - 1.0 / params.family_cycles
    for cyl in np.unique(cylinders):
        at = np.flatnonzero(cylinders == cyl)
        memory = state[int(cyl)]
        sums = []  # one histogram at a time, binned by k_eff, pooled and summed near each line (memory: chunk-sized)
        for i, q in enumerate(modes.slope_weights(excited_beta[at], se[at], params.slope_se_floor)):
            H = modes.line_evidence(k_med[at][:, :, None], q, params.smoothing_bins)  # a NaN k_eff adds nothing
            H, memory[f"slope{i}"] = modes.pooled(H, forget, memory.get(f"slope{i}"), params.seed_cycles)
            sums.append(modes.near_sum(H, k_med[at], 0.5 * params.family_tolerance))
        beta_pool[at], se_pool[at] = modes.pooled_slope(*sums, POOLED_SLOPE_SE_FLOOR)
        # over the recent points, how repeatable each line's k_eff is against its frequency in Hz: a mode keeps its
        # k_eff from point to point as the gas changes, a structural line its Hz; within one steady point they tie
        sharp_k[at], sharp_f[at] = _repeatability(k_med[at], f_med[at], excited[at], f_origin, params,
                                                  1.0 - 1.0 / params.window_cycles, memory)
    # a line whose pooled slope keeps its frequency is the mode only if its k_eff repeats clearly better than its Hz
    # (a tie, as within one steady point, does not show it)
    k_repeats = sharp_k > REPEAT_MARGIN * sharp_f
    pooled_ok = ~(modes.keeps_its_frequency(beta_pool, se_pool, params.fixed_slope, 1.0 - params.min_gas_following)
                  & ~k_repeats)
    follows = (agree >= params.min_agree_share) & beta_ok & pooled_ok
    beta_near = np.isnan(beta) | (np.abs(beta - 1.0) <= 1.0 - params.min_gas_following)  # the labels: its slope alone
    usable = member & (excited & enough & follows)[:, :, None]
    # the strongest usable (1,0) member, else the strongest usable (2,0) member
    score = np.where(usable, amp[:, :, None] + np.array([1.0, 0.0]) * (1.0 + amp.max(initial=0.0)), -1.0)
    flat = np.argmax(score.reshape(n, K * 2), axis=1)
    c_pick, h_pick = flat // 2, flat % 2
    read = score.reshape(n, K * 2)[rows, flat] >= 0.0

    # eq. 1 over the window's slices of the line read, with the family's k_b (the (2,0) partner's measured ratio)
    k_b = BESSEL_10 * factor * np.where(h_pick == 1, ratio, 1.0)
    f_pick = np.where(window, f_all[rows, c_pick, :], np.nan)
    T = draper_temperature_K(f_pick, engine.bore_m, k_b[:, None], params.R_J_per_kg_K, lam[:, None], params.gamma_iterations)
    m = p_Pa * V / (params.R_J_per_kg_K * T)
    m = np.where(np.isfinite(m) & (m > 0) & read[:, None], m, np.nan)
    m_pick = nanmedian_rows(m)
    t_pick = nanmedian_rows(np.where(np.isfinite(m), T, np.nan))
    # the median's own standard error: sqrt(pi / 2) sigma / sqrt(n) for a normal scatter (its efficiency is 2 / pi),
    # sigma from 1.4826 MAD; the independent slices give n below
    scatter = MEDIAN_SE_FACTOR * 1.4826 * nanmedian_rows(np.abs(m - m_pick[:, None]))
    used = np.isfinite(m).sum(axis=1)

    # the k_b the check allows for, relative to the one in use: uncalibrated, the admissible range
    if calibrated:
        u = params.calibrated_k_sigmas * max(float(np.hypot(params.k_b_factor_u, params.k_b_point_u)),
                                             0.02 / params.calibrated_k_sigmas)
        k_lo_rel, k_hi_rel = np.full(n, 1.0 - u), np.full(n, 1.0 + u)
    else:
        k_lo_rel, k_hi_rel = k_range[:, 0] / (BESSEL_10 * factor), k_range[:, 1] / (BESSEL_10 * factor)
    T_ok = _overlaps(t_pick, 1.0 / k_hi_rel**2, 1.0 / k_lo_rel**2, t_range[:, 0], t_range[:, 1])
    m_ok = _overlaps(m_pick, k_lo_rel**2, k_hi_rel**2, bracket_lo, bracket_hi)
    missing = table["missing_in_window"].fill_null(0).to_numpy() > 0
    valid = read & T_ok & m_ok & ~missing
    is_member = member.any(axis=2)
    reason = np.select(
        [valid, missing, ~excited.any(axis=1), ~np.isfinite(family["k10"]) | ~(excited & is_member).any(axis=1),
         ~(excited & is_member & enough).any(axis=1), ~read, ~T_ok, ~m_ok],
        ["", "missing_samples", "not_excited", "mode_unconfirmed", "few_slices", "not_gas_following", "impossible_temperature",
         "outside_mass_bracket"], default="")

    independent = np.maximum(used * np.nan_to_num(table["independent_share"].to_numpy(), nan=1.0), 1.0)
    u_k = float(np.hypot(params.k_b_factor_u, params.k_b_point_u)) if calibrated else 0.0
    u_mass = np.sqrt((scatter / np.sqrt(independent)) ** 2 + (2.0 * u_k * m_pick) ** 2)
    mode = np.where(read, np.array(MODES)[h_pick], "")
    # what an unread cycle shows: its line nearest the family's (1,0) member (the strongest without a family)
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.abs(np.log(k_med / family["k10"][:, None]))
    c_show = np.where(read, c_pick, np.argmin(np.where(np.isfinite(off), off, np.inf), axis=1))
    f_show = np.where(window, f_all[rows, c_show, :], np.nan)
    th_win = np.where(window, theta, np.nan)
    window_deg = (by_row(np.nanmin, th_win), by_row(np.nanmax, th_win))  # NaN: a cycle without slices has no window
    out = table.select("cylinder", "cycle", "t_s", "quality").with_columns(
        pl.Series("mass_raw_kg", m_pick),
        pl.Series("mass_raw_u_kg", u_mass),
        pl.Series("mass_k_b_u_kg", 2.0 * u_k * m_pick),  # the part of it common to all cycles (k_b's uncertainty)
        pl.Series("t_res_K", t_pick),
        pl.Series("lambda", lam),
        pl.Series("lambda_assumed", lambda_assumed),
        pl.Series("resonance_valid", valid),
        pl.Series("resonance_reason", reason.astype(str), dtype=pl.String).replace("", None),
        pl.Series("mode", mode.astype(str), dtype=pl.String).replace("", None),
        pl.Series("excitation_ratio", excitation[rows, c_show]),
        pl.Series("line_Hz", nanmedian_rows(f_show)),
        pl.Series("line_slope_Hz_per_deg", slope[rows, c_show]),
        pl.Series("line_k_eff", k_med[rows, c_show]),
        pl.Series("line_drift", drift[rows, c_show]),
        pl.Series("line_gas_following", beta[rows, c_show]),
        pl.Series("line_gas_following_u", se[rows, c_show]),
        pl.Series("line_gas_following_pooled", beta_pool[rows, c_show]),
        pl.Series("line_gas_following_pooled_u", se_pool[rows, c_show]),
        pl.Series("line_agree_share", agree[rows, c_show]),
        pl.Series("lines_Hz", lines),
        pl.Series("lines_k_eff", k_med),
        pl.Series("lines_mode", _line_classes(lines, excited & (excitation >= params.fixed_line_ratio) & beta_near, excited, member,
                                               follows, read, c_pick, h_pick), dtype=pl.String),
        pl.Series("line_ratio", ratio),
        pl.Series("family_k_eff", family["k10"]),
        pl.Series("family_ratio", ratio),
        pl.Series("family_share", family["share"]),
        pl.Series("window_lo_deg", window_deg[0]).fill_nan(None),
        pl.Series("window_hi_deg", window_deg[1]).fill_nan(None),
        pl.Series("fixed_lines_Hz", array_column(table["notched_Hz"]).reshape(n, -1)),  # in every stroke: notched
        pl.Series("mass_raw_lo_kg", m_pick * k_lo_rel**2),  # the raw mass at the lowest and highest k_b the checks
        pl.Series("mass_raw_hi_kg", m_pick * k_hi_rel**2),  # allow (uncalibrated: all of k_b_range)
        pl.Series("mass_bracket_lo_kg", bracket_lo),
        pl.Series("mass_bracket_hi_kg", bracket_hi),
        pl.Series("k_b", k_b),
        pl.Series("spikes_in_window", table["spikes_in_window"].fill_null(0).to_numpy()),
        pl.Series("missing_in_window", table["missing_in_window"].fill_null(0).to_numpy()),
        pl.lit(calibrated).alias("calibrated"),
    )
    return {"mass": out}


def _family(k_all, beta, se, excited, log_lo, log_hi, gas_x, theta, logV, logV_bins, params: TrappedMassParams,
            memory: dict):
    """One cylinder's cycles in time order: the pooled family ((1,0) and (2,0) k_eff, the share it explains), the
    window (the cycle's slices inside the crank-angle run where the members, pooled by angle over ``window_cycles``,
    keep the family's k_eff as the gas cools: ``modes.flat_window``) and whether that run was found (``flat``; else
    the slices near the family's k_eff, else all), each cycle's decided from the evidence of its own and the earlier
    cycles (``memory`` carries it across chunks). ``gas_x`` is 0.5 log(gamma p V) per slice, ``theta`` the slices'
    centres (deg), ``logV`` their log volume and ``logV_bins`` that at the angle bins' centres (V in m^3)."""
    n, K, S = k_all.shape
    forget = 1.0 - 1.0 / params.family_cycles
    _, _, drift = modes.line_tracks(k_all, params.family_tolerance)
    # a line weighs by how little its k_eff drifts and how closely its frequency follows the gas (beta near 1 within
    # two standard errors; a fixed line's is 0; where the gas changed too little to tell, the drift alone)
    off = np.maximum(np.abs(np.nan_to_num(beta, nan=1.0) - 1.0) - 2.0 * np.nan_to_num(se, nan=0.0), 0.0)
    follows = np.exp(-np.square(off / (1.0 - params.min_gas_following)))
    weight = np.where(excited, np.exp(-np.square(np.nan_to_num(drift, nan=np.inf) / params.max_drift)) * follows, 0.0)
    weight = weight / np.maximum(np.isfinite(k_all).sum(axis=2), 1)  # each line counts once, however many slices found it
    seed = params.seed_cycles
    H, memory["evidence"] = modes.pooled(modes.line_evidence(k_all, weight, params.smoothing_bins), forget,
                                         memory.get("evidence"), seed)
    k10, k20, share = modes.decide_family(H, log_lo, log_hi, params.family_ratio_range, params.family_tolerance,
                                          params.min_family_cycles, params.min_family_share)
    # per slice: how far the members' k_eff lies from the family's, pooled over the recent cycles
    with np.errstate(invalid="ignore", divide="ignore"):
        dev10 = np.log(k_all / k10[:, None, None])
        dev20 = np.log(k_all / k20[:, None, None])
    near = 2.0 * np.log1p(params.family_tolerance)
    dev = np.where(np.abs(dev10) <= near, dev10, np.where(np.abs(dev20) <= near, dev20, np.nan))
    dev = np.where(excited[:, :, None], dev, np.nan)
    w = np.isfinite(dev).sum(axis=1).astype(float)  # (n, S)
    total = np.nansum(dev, axis=1)
    # pooled by crank angle (the slices are durations: their angles move with the speed), over the window's memory:
    # where a bowl distorts the mode is the chamber's geometry, not the operating point's
    A = int(round(180.0 / ANGLE_BIN_DEG))
    b = np.floor(np.nan_to_num(theta, nan=-1.0) / ANGLE_BIN_DEG).astype(np.int64)
    at = np.isfinite(theta) & (b >= 0) & (b < A)
    flat_index = (np.arange(n)[:, None] * A + b)[at]

    def by_angle(values):
        return np.bincount(flat_index, weights=values[at], minlength=n * A).astype(float).reshape(n, A)

    forget_w = 1.0 - 1.0 / params.window_cycles
    sums, memory["dev"] = modes.pooled(by_angle(total), forget_w, memory.get("dev"), seed)
    counts, memory["count"] = modes.pooled(by_angle(w), forget_w, memory.get("count"), seed)
    # the gas's change along the stroke: each cycle's slope of 0.5 log(gamma p V) on log V, pooled, times log V
    gas_slope = _slope_on(gas_x, logV)
    slope_x, memory["gas_slope"] = modes.pooled(np.nan_to_num(gas_slope), forget_w, memory.get("gas_slope"), seed)
    slope_n, memory["gas_count"] = modes.pooled(np.isfinite(gas_slope).astype(float), forget_w, memory.get("gas_count"),
                                                seed)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_dev = np.where(counts >= params.min_family_cycles, sums / counts, np.nan)
        x_bins = (slope_x / slope_n)[:, None] * logV_bins[None, :]
    cols = np.flatnonzero(np.isfinite(mean_dev).any(axis=0))  # the bins the window's slices reach
    in_run = np.zeros((n, A), dtype=bool)
    # the window: where the pooled members keep the family's k_eff as a chamber mode does (their slope against the gas
    # within the members' own test); where no such run is known yet, the angles near the family's k_eff, else all
    in_run[:, cols] = modes.flat_window(mean_dev[:, cols], x_bins[:, cols], np.log1p(params.window_tolerance),
                                        1.0 - params.min_gas_following)
    rows = np.broadcast_to(np.arange(n)[:, None], b.shape)
    window = at & in_run[rows, np.clip(b, 0, A - 1)]
    flat = window.sum(axis=1) >= 2
    with np.errstate(invalid="ignore"):
        near_family = np.abs(mean_dev) <= np.log1p(params.window_tolerance)
    near = at & near_family[rows, np.clip(b, 0, A - 1)]
    window[~flat] = near[~flat]
    narrow = window.sum(axis=1) < 2  # too few slices agree yet: the whole window
    window[narrow] = True
    return k10, k20, share, window, flat


def _repeatability(k_line, f_line, excited, f_origin: float, params: TrappedMassParams, forget: float, memory: dict):
    """Per line of one cylinder's cycles (time order): how tightly the recent excited lines cluster at its k_eff and at
    its frequency (Hz): the peak of their pooled histograms (1 % bins, each line counting once, forgetting ``forget``:
    the window's long memory, over several points; ``memory`` carries it across chunks) within 2 % of the line's
    value. A chamber mode's k_eff repeats from point to point as the gas changes, a structural line's Hz; within one
    steady point the two tie. ``f_origin`` is the log of the Hz histogram's first bin."""
    w = (excited & np.isfinite(k_line) & np.isfinite(f_line)).astype(float)
    H, memory["repeat_k"] = modes.pooled(modes.line_evidence(k_line[:, :, None], w, params.smoothing_bins), forget,
                                         memory.get("repeat_k"), params.seed_cycles)
    sharp_k = modes.near_peak(H, k_line, REPEAT_TOLERANCE)
    H, memory["repeat_f"] = modes.pooled(modes.line_evidence(f_line[:, :, None], w, params.smoothing_bins, f_origin,
                                                             HZ_BINS), forget, memory.get("repeat_f"), params.seed_cycles)
    return sharp_k, modes.near_peak(H, f_line, REPEAT_TOLERANCE, f_origin)


def _slope_on(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Least-squares slope of each row of ``y`` on ``x`` (same shape), over the finite pairs; NaN under two."""
    k, _, _, dx, dy = centred_pairs(x, y)
    var = (dx * dx).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((k >= 2) & (var > 0), (dx * dy).sum(axis=1) / var, np.nan)


def _line_classes(lines, strong, excited, member, follows, read, c_pick, h_pick) -> np.ndarray:
    """What each candidate line was read as, joined with ';' in the candidates' order (strongest first): the line read
    (its mode), another member of the family (``1,0`` or ``2,0``), ``drifting`` (at a member's k_eff but not keeping
    it), ``fixed`` (no member, and not ``strong``: about as strong in the compression stroke, below the floor, or
    not following the gas),
    ``other`` (excited, no member of the family) or empty (no line)."""
    n, K = lines.shape
    rows = np.arange(n)
    label = np.where(strong, "other", "fixed").astype(object)
    for h, mode in enumerate(MODES):
        label = np.where(excited & member[:, :, h], np.where(follows, mode, "drifting"), label)
    label[rows[read], c_pick[read]] = np.array(MODES, dtype=object)[h_pick[read]]
    label = np.where(np.isfinite(lines), label, "")
    if n == 0:
        return np.full(n, "", dtype=object)
    columns = pl.DataFrame({f"l{c}": label[:, c].astype(str) for c in range(K)})
    return columns.select(pl.concat_str(pl.all(), separator=";")).to_series().to_numpy()
