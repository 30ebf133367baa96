"""Residual gas per cycle from the pressure trace: what the previous exhaust stroke left in the cylinder.

No meter sees it (``../shared/method-notes.md``, mass references), yet it is part of what the resonance
weighs: 2-4 % of the trapped mass at high load, more at idle. At the previous cycle's EVC (the block
starts at the gas-exchange TDC before its firing TDC, so EVC lies just after the block's start) the gas
left is m_res = p V / (R T): the pegged pressure there, the cylinder volume at EVC (the clearance volume
and a little), and the gas at the cylinder-outlet temperature the chain estimates for the cylinder
(its previous cycle's, carried across chunks in ``state``; the same cycle's for the first one).
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .registry import Params, stage


class ResidualGasParams(Params):
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0, description="burned gas")
    pressure_u_bar: float = Field(0.05, ge=0.0, description="standard uncertainty of the pegged pressure at EVC, bar")


def residual_mass_kg(p_Pa, V_m3, T_K, R_J_per_kg_K: float):
    """Gas left at exhaust closing, kg: the gas law (eq. 2 solved for m) m = p V / (R T), p in Pa, V in m^3, T in K
    (NaN where p or T is not positive)."""
    p, T = np.asarray(p_Pa, dtype=float), np.asarray(T_K, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((p > 0) & (T > 0), p * np.asarray(V_m3) / (R_J_per_kg_K * T), np.nan)


@stage("residual_gas", kind="rows", params=ResidualGasParams, inputs=("bins", "cycles", "temperatures"),
       outputs=("residual",), version="1")
def residual_gas(bins: pl.DataFrame, cycles: pl.DataFrame, temperatures: pl.DataFrame, params: ResidualGasParams,
                 state: dict | None = None) -> dict:
    """Per cycle: ``mass_residual_kg`` and its standard uncertainty ``mass_residual_u_kg``, ``t_residual_K``."""
    state = {} if state is None else state  # None: the whole recording in one call
    table = (cycles.select("cylinder", "cycle", "log_time_ns", "offset_bar")
             .join(bins.select("cylinder", "log_time_ns", "p_evc_raw_bar", "v_evc_m3"), on=["cylinder", "log_time_ns"],
                   how="left", maintain_order="left")
             .join(temperatures.select("cylinder", "cycle", "t_exh_cyl_K", "t_exh_cyl_u_K"), on=["cylinder", "cycle"],
                   how="left", maintain_order="left")
             .sort(["cylinder", "cycle"], maintain_order=True))
    T_own = table["t_exh_cyl_K"].to_numpy().astype(float)
    T_prev = np.full(table.height, np.nan)
    cylinders = table["cylinder"].to_numpy()
    for cyl in np.unique(cylinders):  # the previous cycle of the same cylinder left the gas
        rows = np.flatnonzero(cylinders == cyl)
        own = T_own[rows]
        prev = np.concatenate([[state.get(int(cyl), np.nan)], own[:-1]])
        T_prev[rows] = np.where(np.isfinite(prev), prev, own)
        if rows.size:
            state[int(cyl)] = own[-1] if np.isfinite(own[-1]) else state.get(int(cyl), np.nan)
    p = (table["p_evc_raw_bar"].to_numpy() - table["offset_bar"].to_numpy()) * 1e5
    m = residual_mass_kg(p, table["v_evc_m3"].to_numpy(), T_prev, params.R_J_per_kg_K)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel_T = table["t_exh_cyl_u_K"].to_numpy() / T_prev
        u = m * np.sqrt(np.nan_to_num(rel_T) ** 2 + (params.pressure_u_bar * 1e5 / p) ** 2)
    return {"residual": table.select("cylinder", "cycle").with_columns(
        pl.Series("mass_residual_kg", m), pl.Series("mass_residual_u_kg", u), pl.Series("t_residual_K", T_prev))}
