"""In-cylinder and cylinder-outlet temperature of each cycle (first paper, eq. 2 and 3, and the exhaust stroke).

T_cyl = p V / (m R) (eq. 2) with the filtered mass over the fit window (default 100-150 deg
aTDC, valves closed, combustion over); ln T = ln k1 + ((k2 - 1) / k2) ln p fitted there by least
squares (eq. 3, p in Pa). After EVO the gas left in the cylinder follows the measured pressure by the first law
with Hohenberg's wall heat loss (``physics/exhaust_stroke.py``), from eq. 2's temperature at EVO: the
cylinder-outlet temperature ``t_exh_cyl_K`` is its mean over the exhaust window (default 250-300 deg, the paper's),
``t_exh_massavg_K`` the mass-averaged temperature of the gas that leaves between EVO and the gas-exchange TDC (what
carries enthalpy into the exhaust), and ``t_exh_cyl_eq3_K`` the paper's eq. 3 over the window, kept beside them
(``exhaust_stroke: eq3`` makes it the outlet temperature again).
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from typing import Literal, Optional

from .expansion import ExpansionParams
from .physics import exhaust_stroke as xs
from .physics import gas
from .physics.geometry import EngineGeometry
from .physics.recurrence import linear_recurrence
from .physics.resonance import gas_law_temperature_K, polytropic_temperature_K
from .physics.robust import centred_pairs
from .registry import Params, stage
from .tables import COOLANT_DEGC, array_column, by_row, signal_at


class TemperatureParams(Params):
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0, description="eq. 2")
    min_pressure_bar: float = Field(0.2, gt=0.0, description="bins below this absolute pressure are not fitted")
    exhaust_stroke: Literal["first_law", "eq3"] = Field("first_law", description="the outlet temperature: the first law "
                                                        "after EVO, or the paper's eq. 3 polytrope")
    wall_above_coolant_K: float = Field(90.0, ge=0.0, lt=400.0, description="the chamber's mean wall after EVO over the "
                                        "coolant, K: liner 30-60 K above it, head and piston 150-250 K (Heywood, section "
                                        "12.1), area-weighted; an assumption")
    wall_K: float = Field(450.0, gt=300.0, lt=900.0, description="the chamber's mean wall where CAN has no coolant "
                          "temperature, K (a warm engine's; an assumption)")
    heat_loss_u_rel: float = Field(0.4, ge=0.0, le=2.0, description="relative standard uncertainty of h after EVO (the "
                                   "gas exchange's stirring over the closed cycle's is Woschni's ratio, which the trace "
                                   "cannot check)")
    heat_transfer_scale: Optional[float] = Field(None, gt=0.0, le=10.0, description="Hohenberg's h times this in the "
                                                 "exhaust stroke (None: the engine's own level, read from the closed "
                                                 "expansion and pooled over the cylinder's recent cycles)")
    heat_transfer_cycles: float = Field(500.0, ge=1.0, le=1e5, description="memory of the pooled scale, cycles of the "
                                        "cylinder (forgetting factor 1 - 1 / heat_transfer_cycles)")
    min_heat_transfer_cycles: float = Field(20.0, ge=0.0, description="until this many cycles (forgetting-weighted) "
                                            "have read the scale, Hohenberg's own level (1) is used")
    heat_transfer_scale_range: tuple[float, float] = Field((0.3, 3.0), description="a pooled scale outside this is not "
                                                           "believed (a window that still burns, a wrong wall): 1 is used")
    gas_exchange_velocity_ratio: float = Field(xs.WOSCHNI_GAS_EXCHANGE_RATIO, ge=1.0, le=5.0, description="Hohenberg's "
                                               "velocity term after EVO: S_p times this (Woschni's C1 6.18 / 2.28)")
    lambda_default: float = Field(1.6, gt=1.0, lt=20.0, description="lambda where the cycle has none (c_p only)")
    k2_range: tuple[float, float] = Field((1.05, 1.8), description="admissible exponent of eq. 3's fit; outside it the "
                                          "cycle's k1, k2 and t_exh_cyl_eq3_K are null")
    expansion: Optional[ExpansionParams] = Field(None, description="the expansion stage's parameters, set by the pipeline")


def polytropic_fit(p_Pa: np.ndarray, T_K: np.ndarray, k2_range: tuple[float, float] = (1.05, 1.8)):
    """Least squares of ln T on ln p per row (eq. 3): returns (k1, k2) with T = k1 p^((k2 - 1) / k2).

    k2 = 1 / (1 - slope) has a pole at slope 1 and is negative beyond: a row whose exponent falls outside
    ``k2_range`` (an expansion polytrope is 1.1-1.5; a fit on a burning or a noisy window gives anything) is NaN,
    k1 with it, so that eq. 3 is not carried on with an absurd exponent."""
    with np.errstate(divide="ignore", invalid="ignore"):
        n, xm, ym, dx, dy = centred_pairs(np.log(p_Pa), np.log(T_K))
        sxx = (dx * dx).sum(axis=1)
        slope = np.where(n >= 3, (dx * dy).sum(axis=1) / np.where(sxx > 0, sxx, np.nan), np.nan)
        k1 = np.exp(ym - slope * xm)
        k2 = 1.0 / (1.0 - slope)  # a slope of 1 or more gives k2 infinite or negative: outside any k2_range
        ok = (k2 >= k2_range[0]) & (k2 <= k2_range[1])
    return np.where(ok, k1, np.nan), np.where(ok, k2, np.nan)


def _conditions(table: pl.DataFrame, can: dict | None, params: TemperatureParams):
    """Per cycle: lambda (``lambda_default`` where none), speed (rpm) and the chamber's wall (K, from the coolant)."""
    lam = table["lambda"].fill_null(params.lambda_default).fill_nan(params.lambda_default).to_numpy() \
        if "lambda" in table.columns else np.full(table.height, params.lambda_default)
    speed = table["speed_rpm"].to_numpy().astype(float)
    coolant = signal_at(can, COOLANT_DEGC, table["t_s"].to_numpy()) if "t_s" in table.columns else None
    wall = np.full(table.height, params.wall_K) if coolant is None else np.where(
        np.isfinite(coolant), coolant + gas.ZERO_CELSIUS_K + params.wall_above_coolant_K, params.wall_K)
    return lam, speed, wall


def heat_transfer_scale(table: pl.DataFrame, p_fit_Pa, V_fit_m3, engine: EngineGeometry, conditions,
                        params: TemperatureParams, state: dict) -> tuple[np.ndarray, np.ndarray]:
    """The exhaust stroke's scale on Hohenberg's h per cycle, and the forgetting-weighted count of cycles behind it.

    Each cycle with a mass gives the closed expansion's least-squares terms (``exhaust_stroke.expansion_heat_loss_terms``
    over eq. 3's fit window); per cylinder, in order, their sums with the forgetting factor 1 - 1 / ``heat_transfer_cycles``
    (``state`` carries them across chunks) give the pooled scale num / den. Where fewer than ``min_heat_transfer_cycles``
    have counted, or the scale falls outside ``heat_transfer_scale_range``, 1 (Hohenberg's own level)."""
    n = table.height
    if params.heat_transfer_scale is not None:
        return np.full(n, params.heat_transfer_scale), np.zeros(n)
    lam, speed, wall = conditions
    ex_params = params.expansion or ExpansionParams()
    mass = table["mass_kg"].to_numpy()
    num, den = xs.expansion_heat_loss_terms(p_fit_Pa, V_fit_m3, mass, lam, speed, ex_params.bin_deg, engine.bore_m,
                                            engine.stroke_m, wall, params.R_J_per_kg_K)
    counted = (den > 0).astype(float)
    forget = 1.0 - 1.0 / params.heat_transfer_cycles
    scale, count = np.ones(n), np.zeros(n)
    cylinders = table["cylinder"].to_numpy()
    for cyl in np.unique(cylinders):
        rows = np.flatnonzero(cylinders == cyl)
        sums, state[int(cyl)] = linear_recurrence(forget, np.stack([num[rows], den[rows], counted[rows]]),
                                                  carry=state.get(int(cyl)), return_carry=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            pooled = sums[0] / sums[1]
        lo, hi = params.heat_transfer_scale_range
        ok = (sums[2] >= params.min_heat_transfer_cycles) & (pooled >= lo) & (pooled <= hi)
        scale[rows], count[rows] = np.where(ok, pooled, 1.0), sums[2]
    return scale, count


def _rows(table: pl.DataFrame, engine: EngineGeometry | None, can: dict | None, params: TemperatureParams,
          state: dict) -> dict[str, np.ndarray]:
    """Eq. 2, eq. 3 and the exhaust stroke for the cycles of ``table`` (the runner's chunk bounds the work arrays)."""
    offset = table["offset_bar"].to_numpy()[:, None]
    p_fit = (array_column(table["p_fit_raw_bar"]) - offset) * 1e5
    V = array_column(table["v_fit_m3"])
    p_exh = (array_column(table["p_exh_raw_bar"]) - offset) * 1e5
    m = table["mass_kg"].to_numpy()[:, None]
    p_fit = np.where(p_fit > params.min_pressure_bar * 1e5, p_fit, np.nan)
    T = gas_law_temperature_K(p_fit, V, m, params.R_J_per_kg_K)  # eq. 2
    k1, k2 = polytropic_fit(p_fit, T, params.k2_range)
    with np.errstate(invalid="ignore"):  # cycles without a mass yet: NaN
        t_eq3 = by_row(np.nanmean, polytropic_temperature_K(np.where(p_exh > 0, p_exh, np.nan), k1[:, None], k2[:, None])) \
            if p_exh.size else np.full(table.height, np.nan)
    last = np.where(np.isfinite(T), np.arange(T.shape[1])[None, :], -1).max(axis=1) if T.size else np.zeros(0, int)
    t_evo = np.where(last >= 0, T[np.arange(T.shape[0]), np.clip(last, 0, None)], np.nan) if T.size else np.zeros(0)
    # both temperatures go as 1 / m (eq. 2, and k1 of eq. 3): the mass's relative uncertainty carries over
    rel_u = (table["mass_u_kg"] / table["mass_kg"]).to_numpy()
    out = {"t_cyl_evo_K": t_evo, "k1": k1, "k2": k2, "t_exh_cyl_eq3_K": t_eq3, "t_cyl_evo_u_K": t_evo * rel_u,
           "R_J_per_kg_K": np.full(table.height, params.R_J_per_kg_K)}
    conditions = _conditions(table, can, params)
    nan = np.full(table.height, np.nan)
    scale, counted = (nan, nan) if engine is None else heat_transfer_scale(table, p_fit, V, engine, conditions, params, state)
    out.update(heat_transfer_scale=scale, heat_transfer_cycles=counted)
    stroke = _exhaust_stroke(table, engine, offset, m, conditions, scale, params)
    if stroke is None or params.exhaust_stroke == "eq3":
        out.update(t_exh_cyl_K=t_eq3, t_exh_cyl_u_K=t_eq3 * rel_u, t_exh_massavg_K=nan, t_exh_massavg_u_K=nan,
                   t_exh_end_K=nan, t_exh_end_u_K=nan)
        return out
    window, massavg, end, window_u, massavg_u, end_u = stroke
    out.update(t_exh_cyl_K=window, t_exh_cyl_u_K=np.hypot(window * rel_u, window_u),
               t_exh_massavg_K=massavg, t_exh_massavg_u_K=np.hypot(massavg * rel_u, massavg_u),
               t_exh_end_K=end, t_exh_end_u_K=np.hypot(end * rel_u, end_u))
    return out


def _exhaust_stroke(table, engine, offset, m, conditions, scale, params: TemperatureParams):
    """The first law after EVO (``physics/exhaust_stroke.py``) from eq. 2 at the first bin, with Hohenberg's h times
    ``scale`` (the engine's level) and the gas exchange's factor: the exhaust window's mean, the outflow's
    mass-averaged temperature, and each one's part of the heat loss's uncertainty (the change for h times 1 +
    ``heat_loss_u_rel``, to first order); None where the bins or the engine are missing."""
    if engine is None or "p_post_raw_bar" not in table.columns:
        return None
    ex_params = params.expansion or ExpansionParams()
    p = (array_column(table["p_post_raw_bar"]) - offset) * 1e5
    V = array_column(table["v_post_m3"])
    if p.size == 0:
        return None
    step = ex_params.exhaust_stroke_bin_deg
    centres = engine.evo_deg + step * (np.arange(p.shape[1]) + 0.5)
    in_window = (centres >= ex_params.exhaust_window_deg[0]) & (centres <= ex_params.exhaust_window_deg[1])
    p = np.where(p > params.min_pressure_bar * 1e5, p, np.nan)
    T_evo = gas_law_temperature_K(p[:, 0], V[:, 0], m[:, 0], params.R_J_per_kg_K)
    lam, speed, wall = conditions
    S_p = 2.0 * engine.stroke_m * speed / 60.0
    h_scale = scale * xs.gas_exchange_factor(S_p, params.gas_exchange_velocity_ratio)
    T, wall_part = xs.exhaust_stroke_K(p, V, T_evo, lam, speed, step, engine.bore_m, engine.stroke_m, wall,
                                       params.R_J_per_kg_K, h_scale)
    # h times 1 + u: ln T moves by u times the wall's part (first order; the outflow's weights barely move)
    T_hi = T * np.exp(params.heat_loss_u_rel * wall_part)
    results = []
    last = np.where(np.isfinite(T), np.arange(T.shape[1])[None, :], -1).max(axis=1)
    rows = np.arange(T.shape[0])
    for temps in (T, T_hi):
        with np.errstate(invalid="ignore"):
            window = by_row(np.nanmean, temps[:, in_window]) if in_window.any() else np.full(table.height, np.nan)
        end = np.where(last >= 0, temps[rows, np.clip(last, 0, None)], np.nan)  # the gas the stroke leaves behind
        results.append((window, xs.outflow_mean_K(p, V, temps, params.R_J_per_kg_K), end))
    (w0, m0, e0), (w_hi, m_hi, e_hi) = results
    return w0, m0, e0, np.abs(w_hi - w0), np.abs(m_hi - m0), np.abs(e_hi - e0)


@stage("temperatures", kind="rows", params=TemperatureParams, inputs=("bins", "cycles", "mass", "resonance", "engine", "can"),
       outputs=("temperatures",), version="5", params_from={"expansion": "expansion"})
def temperatures(bins: pl.DataFrame, cycles: pl.DataFrame, mass: pl.DataFrame, resonance: pl.DataFrame,
                 engine: EngineGeometry | None, can: dict | None, params: TemperatureParams,
                 state: dict | None = None) -> dict:
    """Per cycle: ``t_cyl_evo_K`` (eq. 2 at the end of the fit window), ``k1``, ``k2``, the cylinder-outlet
    ``t_exh_cyl_K`` (the exhaust window's mean after EVO), ``t_exh_massavg_K`` (the outflow's), ``t_exh_end_K`` (the
    gas the stroke leaves in the cylinder: its last bin, what the residual gas is), ``t_exh_cyl_eq3_K``
    (the paper's eq. 3) and their standard uncertainties (``*_u_K``: the mass's, and after EVO the heat loss's).
    ``resonance``: the trapped-mass table, for each cycle's lambda (c_p); ``can``: the coolant, for the chamber's
    wall (``wall_above_coolant_K`` over it; ``wall_K`` without it). ``heat_transfer_scale`` is the scale on
    Hohenberg's h the exhaust stroke used (the closed expansion's, pooled: ``heat_transfer_cycles`` cycles behind it);
    ``state`` carries each cylinder's pooled sums across chunks (None: the whole recording in one call)."""
    state = {} if state is None else state
    table = cycles.select("cylinder", "cycle", "t_s", "log_time_ns", "offset_bar", "speed_rpm").join(
        bins, on=["cylinder", "log_time_ns"], how="left", maintain_order="left").join(
        mass.select("cylinder", "cycle", "mass_kg", "mass_u_kg"), on=["cylinder", "cycle"], how="left", maintain_order="left")
    if "lambda" in resonance.columns:
        table = table.join(resonance.select("cylinder", "cycle", "lambda"), on=["cylinder", "cycle"], how="left",
                           maintain_order="left")
    # row blocks: every quantity is per cycle, so blocks give the same numbers with a bounded working set
    out = table.select("cylinder", "cycle").with_columns(*(pl.Series(k, v) for k, v in _rows(table, engine, can, params, state).items()))
    return {"temperatures": out}
