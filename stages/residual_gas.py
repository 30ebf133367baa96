"""Residual gas per cycle from the pressure trace: what the previous exhaust stroke left in the cylinder.

No meter sees it (the method notes (``docs/method.md``), mass references), yet it is part of what the resonance
weighs: 2-4 % of the trapped mass at high load, more at idle. At the previous cycle's EVC (the block
starts at the gas-exchange TDC before its firing TDC, so EVC lies just after the block's start) the gas
left is m_res = p V / (R T): the pegged pressure there, the cylinder volume at EVC (the clearance volume
and a little), and the gas at the temperature the previous cycle's exhaust stroke leaves it: ``t_exh_end_K``, the
first law after EVO (``temperatures``) at its last bin, the wall's heat loss through the stroke included. Where a
cycle has no exhaust stroke (``temperatures.exhaust_stroke: eq3``, or no bins after EVO), its eq. 3 polytrope
T = k1 p^((k2 - 1) / k2) carried on from the exhaust window down to the EVC pressure (the paper's isentropic
expansion through the valves, blind to that heat loss: on the simulator's cycles it left the gas 5-15 % too hot),
and without a polytrope its outlet temperature. The previous cycle of the same cylinder is carried across chunks
in ``state``; the first cycle uses its own. This is the one place the residual gas is computed: the EGR balance and
the exhaust's mass flow (``exhaust_flow``) take it from here.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.resonance import polytropic_temperature_K
from .registry import Params, stage


STROKE_END = ("t_exh_end_K", "t_exh_end_u_K")  # temperatures' end of the exhaust stroke, where it has one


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
       outputs=("residual",), version="3")
def residual_gas(bins: pl.DataFrame, cycles: pl.DataFrame, temperatures: pl.DataFrame, params: ResidualGasParams,
                 state: dict | None = None) -> dict:
    """Per cycle: ``mass_residual_kg`` and its standard uncertainty ``mass_residual_u_kg``, ``t_residual_K``."""
    state = {} if state is None else state  # None: the whole recording in one call
    table = (cycles.select("cylinder", "cycle", "log_time_ns", "offset_bar")
             .join(bins.select("cylinder", "log_time_ns", "p_evc_raw_bar", "v_evc_m3"), on=["cylinder", "log_time_ns"],
                   how="left", maintain_order="left")
             .join(temperatures.select("cylinder", "cycle", "t_exh_cyl_K", "t_exh_cyl_u_K", "k1", "k2",
                                       *[c for c in STROKE_END if c in temperatures.columns]),
                   on=["cylinder", "cycle"], how="left", maintain_order="left")
             .sort(["cylinder", "cycle"], maintain_order=True))
    carried = ("t_exh_cyl_K", "k1", "k2", *STROKE_END, "t_exh_cyl_u_K")
    own = np.column_stack([table[c].to_numpy().astype(float) if c in table.columns else np.full(table.height, np.nan)
                           for c in carried])  # (n, 6): what the cycle's exhaust stroke leaves to the next
    prev = np.full_like(own, np.nan)
    cylinders = table["cylinder"].to_numpy()
    for cyl in np.unique(cylinders):  # the previous cycle of the same cylinder left the gas
        rows = np.flatnonzero(cylinders == cyl)
        before = np.vstack([np.asarray(state.get(int(cyl), (np.nan,) * len(carried)), dtype=float)[None, :], own[rows][:-1]])
        prev[rows] = np.where(np.isfinite(before[:, :1]), before, own[rows])
        last = own[rows][-1] if rows.size else None
        if last is not None and np.isfinite(last[0]):
            state[int(cyl)] = tuple(last)
    p = (table["p_evc_raw_bar"].to_numpy() - table["offset_bar"].to_numpy()) * 1e5
    with np.errstate(invalid="ignore", divide="ignore"):
        T_poly = polytropic_temperature_K(np.where(p > 0, p, np.nan), prev[:, 1], prev[:, 2])  # eq. 3 down to EVC
    T = np.where(np.isfinite(T_poly) & (T_poly > 0) & (T_poly <= prev[:, 0]), T_poly, prev[:, 0])
    end, end_u = prev[:, 3], prev[:, 4]
    stroke = np.isfinite(end) & (end > 0)
    T = np.where(stroke, end, T)
    m = residual_mass_kg(p, table["v_evc_m3"].to_numpy(), T, params.R_J_per_kg_K)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel_T = np.where(stroke, end_u / end, prev[:, 5] / prev[:, 0])
        u = m * np.sqrt(np.nan_to_num(rel_T) ** 2 + (params.pressure_u_bar * 1e5 / p) ** 2)
    return {"residual": table.select("cylinder", "cycle").with_columns(
        pl.Series("mass_residual_kg", m), pl.Series("mass_residual_u_kg", u), pl.Series("t_residual_K", T))}
