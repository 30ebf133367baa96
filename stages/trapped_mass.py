"""Trapped mass from the resonance (eq. 1): which line is the chamber's mode, its mass, and whether it can be.

For each candidate line of ``resotherm.stages.resonance`` and each mode it may be read as ((1,0) or (2,0)), every
slice's frequency gives the gas temperature through Draper, T = (pi D f / k_b)^2 / (gamma(T, lambda) R)
(gamma iterated on T, Lapuerta), and the mass follows from the gas law with the pegged slice pressure and
volume, m = p V / (R T): eq. 1, m = gamma p V k_b^2 / (f pi D)^2. A cycle's mass is the median over its
slices (robust to the slices where another line or a spike won); its standard uncertainty is
1.4826 MAD over the square root of the independent slices (overlapping slices are not independent),
combined with the uncertainty of k_b itself (the mass scales with k_b^2).

The compression stroke brackets the mass independently of the resonance: at the middle of the
polytropic window, m = p V / (R T), with T from a bounded temperature at IVC (the CAN intake
temperature plus the heating by walls and residual gas, or a wide range without CAN) compressed
polytropically with a bounded exponent, widened by a pegging margin and by the fuel injected after.

The line and mode chosen are the excited ones whose mass sits nearest the bracket's centre, a line
that another excited line stands above at the (2,0)/(1,0) ratio of Bessel roots being the (1,0) mode.
A cycle is valid only if its chosen line was excited, tracked in enough slices, and both its Draper
temperature and its mass are possible: inside the admissible gas temperatures of the window and inside
the bracket, given the k_b in use and its uncertainty (uncalibrated: the whole admissible range of k_b).
``resonance_reason`` says why not (``not_excited``, ``few_slices``, ``impossible_temperature``,
``outside_mass_bracket``).

``k_b`` defaults to the (1,0) root (scipy.special.jnp_zeros); a calibration (``resotherm calibrate``,
reference [28] of the paper) scales it per engine, with its relative standard uncertainty.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field, field_validator

from .physics import gas
from .physics.geometry import EngineGeometry
from .physics.resonance import BESSEL_10, MODE_ROOTS
from .physics.robust import nanmedian_rows
from .registry import Params, stage
from .tables import INTAKE_TEMP_DEGC, INTAKE_TEMP_TC_DEGC, array_column, lambda_at, signal_at

HYPOTHESES = ("1,0", "2,0")  # the modes a tracked line is read as
RATIO_MODES = ("2,0", "0,1", "3,0")  # lines above a (1,0) line that confirm it


class TrappedMassParams(Params):
    k_b: float = Field(BESSEL_10, gt=0.5, lt=5.0, description="Bessel constant of the (1,0) mode")
    k_b_factor: float = Field(1.0, gt=0.3, lt=3.0, description="per-engine calibration of k_b (1 = uncalibrated)")
    k_b_factor_u: float = Field(0.0, ge=0.0, le=0.5, description="relative standard uncertainty of k_b_factor")
    k_b_point_u: float = Field(0.0, ge=0.0, le=0.5, description="relative scatter of the factor between operating "
                               "points (set by resotherm calibrate)")
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0)
    lambda_default: float = Field(1.6, ge=1.0, le=20.0, description="lambda when CAN gives none")
    gamma_iterations: int = Field(4, ge=1, le=20)
    min_excitation_ratio: float = Field(10.0, ge=1.0, description="expansion/compression energy for a valid cycle")
    min_prominence: float = Field(2.0, ge=1.0, description="a line's amplitude over the band's median level in the "
                                  "expansion, for a valid cycle")
    min_slice_share: float = Field(0.5, gt=0.0, le=1.0, description="share of slices with a line for a valid cycle")
    intake_heating_K: tuple[float, float] = Field((-10.0, 100.0), description="gas at IVC minus the CAN intake "
                                                  "temperature (walls, residual gas), K")
    intake_temperature_range_K: tuple[float, float] = Field((275.0, 450.0), description="gas at IVC without a CAN "
                                                            "intake temperature, K")
    compression_exponent_range: tuple[float, float] = Field((1.28, 1.40), description="polytropic exponent IVC to "
                                                            "the bracket's angle")
    bracket_pressure_margin: float = Field(0.08, ge=0.0, lt=0.5, description="relative pegging and gain margin of "
                                           "the bracket's pressure")
    min_relative_amplitude: float = Field(0.2, gt=0.0, le=1.0, description="a line weaker than this share of the "
                                          "strongest excited line is not the mode (unless a Bessel-root ratio confirms it)")
    ratio_tolerance: float = Field(0.04, gt=0.0, lt=0.2, description="relative match of two lines to a Bessel-root ratio")
    calibrated_k_sigmas: float = Field(3.0, gt=0.0, le=10.0, description="k_b range of a calibrated run: this many "
                                       "standard uncertainties (at least 2 %)")

    @field_validator("intake_heating_K", "intake_temperature_range_K", "compression_exponent_range")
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
       outputs=("mass",), version="2")
def trapped_mass(resonance: pl.DataFrame, cycles: pl.DataFrame, can: dict, info: dict, engine: EngineGeometry,
                 params: TrappedMassParams) -> dict:
    """Per cycle: ``mass_raw_kg`` (eq. 1, median of slices of the chosen line), its uncertainty, the Draper
    temperature, the ``mode`` read, the compression bracket, the paper's ``quality`` index, the excitation
    ratio, ``resonance_valid`` and ``resonance_reason``."""
    table = cycles.select("cylinder", "cycle", "log_time_ns", "t_s", "offset_bar", "p_comp_raw_bar", "comp_angle_deg").join(
        resonance, on=["cylinder", "log_time_ns"], how="left", maintain_order="left")
    n = table.height
    lines = array_column(table["lines_Hz"])  # (n, K), K >= 1
    K = lines.shape[1]
    f_all = array_column(table["lines_f_slices_Hz"]).reshape(n, K, -1)  # (n, K, S)
    p_raw = array_column(table["p_raw_slices_bar"])
    V = array_column(table["v_slices_m3"])
    S_used = np.isfinite(V).sum(axis=1)
    amp = array_column(table["lines_amplitude_bar"])
    excitation = array_column(table["lines_excitation"])
    slope = array_column(table["lines_slope_Hz_per_deg"])
    k_range = array_column(table["k_b_range"])
    t_range = array_column(table["t_range_K"])
    t_s = table["t_s"].to_numpy()
    lam = lambda_at(can, t_s)
    lam = np.where(np.isfinite(lam), np.clip(lam, 1.0, 20.0), params.lambda_default)
    offset = table["offset_bar"].to_numpy()

    # the compression-stroke bracket
    T_int = _intake_temperature_K(can, t_s)
    T_ivc_lo = np.where(np.isfinite(T_int), T_int + params.intake_heating_K[0], params.intake_temperature_range_K[0])
    T_ivc_hi = np.where(np.isfinite(T_int), T_int + params.intake_heating_K[1], params.intake_temperature_range_K[1])
    p_comp = (table["p_comp_raw_bar"].to_numpy() - offset) * 1e5
    V_comp = engine.volume_m3(table["comp_angle_deg"].to_numpy())
    bracket_lo, bracket_hi = mass_bracket_kg(p_comp, V_comp, engine.volume_m3(engine.ivc_deg), (T_ivc_lo, T_ivc_hi),
                                             params.compression_exponent_range, params.bracket_pressure_margin)

    # every candidate under every hypothesis: slice masses and temperatures
    calibrated = params.k_b_factor != 1.0 or params.k_b_factor_u > 0.0 or params.k_b_point_u > 0.0
    factor = params.k_b_factor * params.k_b / BESSEL_10
    p_Pa = (p_raw - offset[:, None]) * 1e5
    H = len(HYPOTHESES)
    mass = np.full((n, K, H), np.nan)
    temp = np.full((n, K, H), np.nan)
    mad = np.full((n, K, H), np.nan)
    found = np.zeros((n, K), dtype=np.int64)
    for c in range(K):
        for h, mode in enumerate(HYPOTHESES):
            k_b = MODE_ROOTS[mode] * factor
            T = draper_temperature_K(f_all[:, c, :], engine.bore_m, k_b, params.R_J_per_kg_K, lam[:, None],
                                     params.gamma_iterations)
            m = p_Pa * V / (params.R_J_per_kg_K * T)
            m = np.where(np.isfinite(m) & (m > 0), m, np.nan)
            mass[:, c, h] = nanmedian_rows(m)
            temp[:, c, h] = nanmedian_rows(T)
            mad[:, c, h] = nanmedian_rows(np.abs(m - mass[:, c, h][:, None]))
        found[:, c] = np.isfinite(m).sum(axis=1)  # the same under every hypothesis (T differs by a constant factor)

    # the k_b the check allows for, relative to the one in use: uncalibrated, the admissible range
    if calibrated:
        u = params.calibrated_k_sigmas * max(float(np.hypot(params.k_b_factor_u, params.k_b_point_u)),
                                             0.02 / params.calibrated_k_sigmas)
        k_lo_rel, k_hi_rel = np.full(n, 1.0 - u), np.full(n, 1.0 + u)
    else:
        k_lo_rel, k_hi_rel = k_range[:, 0] / (BESSEL_10 * factor), k_range[:, 1] / (BESSEL_10 * factor)
    T_ok = _overlaps(temp, (1.0 / k_hi_rel**2)[:, None, None], (1.0 / k_lo_rel**2)[:, None, None],
                     t_range[:, 0, None, None], t_range[:, 1, None, None])
    m_ok = _overlaps(mass, (k_lo_rel**2)[:, None, None], (k_hi_rel**2)[:, None, None],
                     bracket_lo[:, None, None], bracket_hi[:, None, None])
    prominence = array_column(table["lines_prominence"])
    excited = (excitation >= params.min_excitation_ratio) & (prominence >= params.min_prominence) & np.isfinite(lines)
    enough = found >= params.min_slice_share * np.maximum(S_used, 1)[:, None]

    # Bessel-root ratios: a line with an excited line above it at (2,0)/(1,0), (0,1)/(1,0) or (3,0)/(1,0)
    ratio = lines[:, None, :] / lines[:, :, None]  # [i, a, b] = f_b / f_a
    confirmed = np.zeros((n, K), dtype=bool)
    best_ratio = np.full(n, np.nan)
    for mode in RATIO_MODES:
        target = MODE_ROOTS[mode] / MODE_ROOTS["1,0"]
        with np.errstate(invalid="ignore"):
            match = (np.abs(ratio / target - 1.0) <= params.ratio_tolerance) & excited[:, None, :] & excited[:, :, None]
        confirmed |= match.any(axis=2)
        hit = match.any(axis=(1, 2))
        best_ratio = np.where(hit & ~np.isfinite(best_ratio), target, best_ratio)

    # choose: excited, possible, mass nearest the bracket's centre (at the middle of the allowed k_b)
    centre = np.sqrt(bracket_lo * bracket_hi)
    k_mid2 = (k_lo_rel * k_hi_rel)[:, None, None]  # (k_mid / k_used)^2, geometric middle
    with np.errstate(invalid="ignore", divide="ignore"):
        distance = np.abs(np.log(mass * k_mid2 / centre[:, None, None]))
    distance = np.where(np.isfinite(distance), distance, 50.0)
    distance[:, :, 1] += 0.3  # the (1,0) mode is the one combustion excites most
    distance[:, :, 0] -= np.where(confirmed, 0.3, 0.0)
    strongest = np.where(excited, amp, 0.0).max(axis=1, initial=0.0)
    standing = (amp >= params.min_relative_amplitude * strongest[:, None]) | confirmed
    usable = np.broadcast_to((excited & enough & standing)[:, :, None], (n, K, H))
    possible = usable & T_ok & m_ok
    score = np.where(possible, distance, np.where(usable, 100.0 + distance, 1000.0 - amp[:, :, None] / (1.0 + amp.max())))
    flat = np.argmin(score.reshape(n, K * H), axis=1)
    c_pick, h_pick = flat // H, flat % H
    rows = np.arange(n)
    any_line = np.isfinite(lines).any(axis=1)
    valid = possible[rows, c_pick, h_pick]
    reason = np.select(
        [valid, ~excited.any(axis=1), ~(excited & enough).any(axis=1), ~T_ok[rows, c_pick, h_pick],
         ~m_ok[rows, c_pick, h_pick]],
        ["", "not_excited", "few_slices", "impossible_temperature", "outside_mass_bracket"], default="")

    m_pick = mass[rows, c_pick, h_pick]
    scatter = 1.4826 * mad[rows, c_pick, h_pick]
    independent = np.maximum(found[rows, c_pick] * np.nan_to_num(table["independent_share"].to_numpy(), nan=1.0), 1.0)
    u_k = float(np.hypot(params.k_b_factor_u, params.k_b_point_u)) if calibrated else 0.0
    u_mass = np.sqrt((scatter / np.sqrt(independent)) ** 2 + (2.0 * u_k * m_pick) ** 2)
    f_pick = f_all[rows, c_pick, :]
    mode = np.where(any_line, np.array(HYPOTHESES)[h_pick], "")
    classes = _line_classes(lines, excited, possible, c_pick, h_pick, params.ratio_tolerance)
    out = table.select("cylinder", "cycle", "t_s", "quality").with_columns(
        pl.Series("mass_raw_kg", m_pick),
        pl.Series("mass_raw_u_kg", u_mass),
        pl.Series("mass_k_b_u_kg", 2.0 * u_k * m_pick),  # the part of it common to all cycles (k_b's uncertainty)
        pl.Series("t_res_K", temp[rows, c_pick, h_pick]),
        pl.Series("lambda", lam),
        pl.Series("resonance_valid", valid),
        pl.Series("resonance_reason", reason.astype(str), dtype=pl.String).replace("", None),
        pl.Series("mode", mode.astype(str), dtype=pl.String).replace("", None),
        pl.Series("excitation_ratio", excitation[rows, c_pick]),
        pl.Series("line_Hz", nanmedian_rows(f_pick)),
        pl.Series("line_slope_Hz_per_deg", slope[rows, c_pick]),
        pl.Series("lines_Hz", lines),
        pl.Series("lines_mode", classes.astype(str), dtype=pl.String),
        pl.Series("line_ratio", best_ratio),
        pl.Series("fixed_lines_Hz", array_column(table["notched_Hz"]).reshape(n, -1)),  # in every stroke: notched
        pl.Series("mass_bracket_lo_kg", bracket_lo),
        pl.Series("mass_bracket_hi_kg", bracket_hi),
        pl.Series("k_b", np.array([MODE_ROOTS[m] for m in HYPOTHESES])[h_pick] * factor),
        pl.lit(calibrated).alias("calibrated"),
    )
    return {"mass": out}


def _line_classes(lines, excited, possible, c_pick, h_pick, tolerance: float) -> np.ndarray:
    """What each candidate line was read as, joined with ';' in the candidates' order (strongest first):
    the chosen line's mode, a higher mode at a Bessel-root ratio above the chosen (1,0) line, ``fixed``
    (not excited by combustion: as strong in the compression stroke), ``possible`` (excited and possible as
    another reading), ``other`` (excited, impossible as a chamber mode) or empty (no line)."""
    n, K = lines.shape
    rows = np.arange(n)
    label = np.where(excited, np.where(possible.any(axis=2), "possible", "other"), "fixed").astype(object)
    f10 = np.where(h_pick == 0, lines[rows, c_pick], lines[rows, c_pick] * MODE_ROOTS["1,0"] / MODE_ROOTS["2,0"])
    for mode in ("2,0", "0,1", "3,0"):
        with np.errstate(invalid="ignore"):
            at = np.abs(lines / f10[:, None] / (MODE_ROOTS[mode] / MODE_ROOTS["1,0"]) - 1.0) <= tolerance
        label = np.where(at & excited, mode, label)
    label[rows, c_pick] = np.array(HYPOTHESES, dtype=object)[h_pick]
    label = np.where(np.isfinite(lines), label, "")
    if n == 0:
        return np.full(n, "", dtype=object)
    columns = pl.DataFrame({f"l{c}": label[:, c].astype(str) for c in range(K)})
    return columns.select(pl.concat_str(pl.all(), separator=";")).to_series().to_numpy()
