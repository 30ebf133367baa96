"""The exhaust's inputs on a uniform time grid: mass flow, cylinder-outlet temperature and the CAN signals.

Each cylinder's cycle leaves at its exhaust stroke: its trapped mass (after the filter), less the
residual gas that stays (``mass_residual_kg``, the ``residual_gas`` stage's gas law at EVC, when ``residual`` is
``gas_law``: computed there once for the EGR balance and here), and its outlet temperature are held per cylinder
from then on. On the grid:
m_dot = sum over cylinders of m n / 120 (4-stroke; the method notes (``docs/method.md``)), T_exp the
mass-weighted mean of the cylinders, and the CAN signals the thermal model and the look-up table
need (coolant, ambient, intake thermocouple, lambda, torque, exhaust pressure, the turbine-inlet
thermocouple), each held at the grid times. SI units; temperatures in K.
"""

from __future__ import annotations

import warnings
from typing import Literal

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.geometry import EngineGeometry
from .registry import Params, stage
from .tables import (
    AMBIENT_DEGC,
    BRAKE_TORQUE_NM,
    COOLANT_DEGC,
    EXHAUST_PRESSURE_KPA,
    INTAKE_TEMP_TC_DEGC,
    TURBINE_INLET_DEGC,
    lambda_at,
    signal_at,
)


class ExhaustFlowParams(Params):
    grid_hz: float = Field(10.0, gt=0.0, le=100.0, description="the time grid of temperatures.parquet")
    residual: Literal["gas_law", "none"] = Field("gas_law", description="gas_law: the cycles' mass_residual_kg (the "
                                                 "residual_gas stage) stays in the cylinder; none: all of it leaves")
    outlet: Literal["massavg", "window"] = Field("massavg", description="what drives the exhaust: the mass-averaged "
                                                 "temperature of the gas leaving the cylinder, or the exhaust window's mean "
                                                 "(the paper's; also where the outflow's is not computed)")
    lambda_default: float = Field(1.6, gt=1.0, description="where the lambda sensor is absent or not valid")
    coolant_default_K: float = Field(363.15, gt=250.0, description="without CAN")
    ambient_default_K: float = Field(298.15, gt=200.0, description="without CAN")
    exhaust_pressure_default_Pa: float = Field(1.1e5, gt=0.0, description="without CAN")


def hold_per_cylinder(t_event, cylinder, value, t_grid, cylinders: int) -> np.ndarray:
    """Zero-order hold of each cylinder's event values onto the grid, (len(t_grid), cylinders); NaN before its first."""
    out = np.full((t_grid.size, cylinders), np.nan)
    for c in range(cylinders):
        sel = (cylinder == c + 1) & np.isfinite(value)
        t_c, v_c = t_event[sel], value[sel]
        order = np.argsort(t_c, kind="stable")
        t_c, v_c = t_c[order], v_c[order]
        idx = np.searchsorted(t_c, t_grid, side="right") - 1
        out[:, c] = np.where(idx >= 0, v_c[np.clip(idx, 0, None)] if v_c.size else np.nan, np.nan)
    return out


def fill_gaps(x: np.ndarray, default: float) -> np.ndarray:
    """Forward fill NaN, then back fill the start, then ``default`` if nothing is finite."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    if not ok.any():
        return np.full(x.shape, default)
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = x[idx]
    return np.where(np.arange(x.size) < np.argmax(ok), x[np.argmax(ok)], filled)


def _signal_K(can, signal, t, default):
    """The signal in K on the grid, gaps held, and whether it was recorded at all (else ``default`` throughout)."""
    v = signal_at(can, signal, t)
    recorded = v is not None and bool(np.isfinite(v).any())
    return (fill_gaps(v + gas.ZERO_CELSIUS_K, default) if recorded else np.full(t.shape, default)), recorded


@stage("exhaust_flow", kind="table", params=ExhaustFlowParams, inputs=("cycles", "can", "engine"), outputs=("series",),
       version="4")
def exhaust_flow(cycles: pl.DataFrame, can: dict | None, engine: EngineGeometry, params: ExhaustFlowParams) -> dict:
    """``series``: on a uniform grid, ``t_s``, ``mdot_exh_kg_s``, ``t_exp_K`` (and ``t_exp_u_K``), ``speed_rpm``,
    ``imep_bar``, ``bmep_bar``, ``lambda``, ``t_cool_K``, ``t_amb_K``, ``t_int_K``, ``p_exh_Pa``,
    ``t_turbine_measured_K`` (null without CAN), ``inputs_held`` (true where no cylinder had exhausted yet) and
    ``inputs_assumed`` (the inputs the recording does not have, each with the default used: ``lambda=1.6``,
    ``exhaust_pressure_Pa=110000``, ``coolant_K=363.15``, ``ambient_K=298.15``; null when all were recorded)."""
    ok = cycles.filter(pl.col("speed_rpm").is_finite() & (pl.col("speed_rpm") > 0))
    if ok.height == 0:
        return {"series": pl.DataFrame(schema={"t_s": pl.Float64})}
    n = ok["speed_rpm"].to_numpy()
    # the block starts 360 deg before firing TDC: the gas leaves from EVO on
    t_exh = ok["t_s"].to_numpy() + (360.0 + engine.evo_deg) / (6.0 * n)
    step = 1.0 / params.grid_hz
    t = np.arange(np.ceil(t_exh.min() / step) * step, ok["t_s"].max() + 720.0 / (6.0 * n[-1]), step)
    cyl = ok["cylinder"].to_numpy()
    C = engine.cylinders
    hold = lambda col: hold_per_cylinder(t_exh, cyl, ok[col].to_numpy().astype(float), t, C)  # noqa: E731
    m, T_win, speed, imep = hold("mass_kg"), hold("t_exh_cyl_K"), hold("speed_rpm"), hold("imep_bar")
    outflow = params.outlet == "massavg" and "t_exh_massavg_K" in ok.columns and bool(ok["t_exh_massavg_K"].is_finite().any())
    T, T_u = (hold("t_exh_massavg_K"), hold("t_exh_massavg_u_K")) if outflow else (T_win, hold("t_exh_cyl_u_K"))
    lam = lambda_at(can, t)
    assumed = {} if np.isfinite(lam).any() else {"lambda": params.lambda_default}
    lam = fill_gaps(lam, params.lambda_default)
    p_exh = signal_at(can, EXHAUST_PRESSURE_KPA, t)
    if p_exh is None or not np.isfinite(p_exh).any():
        assumed["exhaust_pressure_Pa"] = params.exhaust_pressure_default_Pa
    p_exh = np.full(t.shape, params.exhaust_pressure_default_Pa) if p_exh is None else fill_gaps(p_exh * 1e3, params.exhaust_pressure_default_Pa)
    if params.residual == "gas_law":
        if "mass_residual_kg" not in ok.columns:
            raise ValueError("exhaust_flow: residual gas_law needs the cycles' mass_residual_kg (the residual_gas "
                             "stage in cycle_table's inputs); or set exhaust_flow.residual: none")
        m = m - hold("mass_residual_kg")  # each cylinder's own residual, held like its mass (a NaN keeps the last)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # grid rows before any cylinder has exhausted
        held = ~np.isfinite(m).any(axis=1) | ~np.isfinite(T).any(axis=1)
        m = np.where(np.isfinite(m), np.clip(m, 0.0, None), np.nanmean(np.clip(m, 0.0, None), axis=1, keepdims=True))
        n_grid = np.nanmean(speed, axis=1)
        mdot = fill_gaps(np.where(held, np.nan, np.nansum(m, axis=1) * n_grid / 120.0), 0.0)
        w = np.where(np.isfinite(T) & np.isfinite(m), m, 0.0)
        T_exp = fill_gaps(np.where(w.sum(axis=1) > 0, (w * np.nan_to_num(T)).sum(axis=1) / w.sum(axis=1), np.nanmean(T, axis=1)), np.nan)
        T_exp_u = fill_gaps(np.where(w.sum(axis=1) > 0, (w * np.nan_to_num(T_u)).sum(axis=1) / w.sum(axis=1), np.nan), np.nan)
        imep_grid = fill_gaps(np.nanmean(imep, axis=1), 0.0)
    t_cool, has_cool = _signal_K(can, COOLANT_DEGC, t, params.coolant_default_K)
    t_amb, has_amb = _signal_K(can, AMBIENT_DEGC, t, params.ambient_default_K)
    assumed.update({} if has_cool else {"coolant_K": params.coolant_default_K})
    assumed.update({} if has_amb else {"ambient_K": params.ambient_default_K})
    t_int, has_int = _signal_K(can, INTAKE_TEMP_TC_DEGC, t, np.nan)
    measured = signal_at(can, TURBINE_INLET_DEGC, t)
    torque = signal_at(can, BRAKE_TORQUE_NM, t)
    bmep = None if torque is None else fill_gaps(4.0 * np.pi * torque / (C * engine.swept_volume_m3) * 1e-5, 0.0)
    series = pl.DataFrame({
        "t_s": t, "mdot_exh_kg_s": mdot, "t_exp_K": T_exp, "t_exp_u_K": T_exp_u, "speed_rpm": fill_gaps(n_grid, 0.0),
        "imep_bar": imep_grid, "bmep_bar": bmep, "lambda": lam, "t_cool_K": t_cool, "t_amb_K": t_amb,
        "t_int_K": t_int if has_int else None, "p_exh_Pa": p_exh,
        "t_turbine_measured_K": None if measured is None else measured + gas.ZERO_CELSIUS_K, "inputs_held": held,
        # what the recording does not have, at the value used instead ("lambda=1.6,coolant_K=363.15"; null: none)
        "inputs_assumed": ",".join(f"{k}={v:g}" for k, v in assumed.items()) or None,
    }, schema_overrides={"bmep_bar": pl.Float64, "t_int_K": pl.Float64, "t_turbine_measured_K": pl.Float64,
                         "inputs_assumed": pl.String})
    return {"series": series}
