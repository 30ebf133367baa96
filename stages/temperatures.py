"""In-cylinder and cylinder-outlet temperature of each cycle (first paper, eq. 2 and 3).

T_cyl = p V / (m R) (eq. 2) with the filtered mass over the fit window (default 100-150 deg
aTDC, valves closed, combustion over); ln T = ln k1 + ((k2 - 1) / k2) ln p fitted there by least
squares (eq. 3, p in Pa); the cylinder-outlet temperature is eq. 3 averaged over the exhaust
window (default 250-300 deg), where expansion is finished and the exhaust valve still open.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.resonance import gas_law_temperature_K, polytropic_temperature_K
from .registry import Params, stage
from .tables import array_column, by_row


class TemperatureParams(Params):
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0, description="eq. 2")
    min_pressure_bar: float = Field(0.2, gt=0.0, description="bins below this absolute pressure are not fitted")


def polytropic_fit(p_Pa: np.ndarray, T_K: np.ndarray):
    """Least squares of ln T on ln p per row (eq. 3): returns (k1, k2) with T = k1 p^((k2 - 1) / k2)."""
    x, y = np.log(p_Pa), np.log(T_K)
    ok = np.isfinite(x) & np.isfinite(y)
    w = ok.astype(float)
    n = w.sum(axis=1)
    xm = np.where(ok, x, 0).sum(axis=1) / np.maximum(n, 1)
    ym = np.where(ok, y, 0).sum(axis=1) / np.maximum(n, 1)
    dx = np.where(ok, x - xm[:, None], 0.0)
    slope = (dx * np.where(ok, y - ym[:, None], 0.0)).sum(axis=1) / np.where((dx * dx).sum(axis=1) > 0, (dx * dx).sum(axis=1), np.nan)
    slope = np.where(n >= 3, slope, np.nan)
    k1 = np.exp(ym - slope * xm)
    with np.errstate(divide="ignore", invalid="ignore"):
        k2 = 1.0 / (1.0 - slope)
    return k1, k2


def _rows(table: pl.DataFrame, params: TemperatureParams) -> dict[str, np.ndarray]:
    """Eq. 2 and eq. 3 for the cycles of ``table`` (the runner's chunk bounds the work arrays: about 7 kB a cycle)."""
    offset = table["offset_bar"].to_numpy()[:, None]
    p_fit = (array_column(table["p_fit_raw_bar"]) - offset) * 1e5
    V = array_column(table["v_fit_m3"])
    p_exh = (array_column(table["p_exh_raw_bar"]) - offset) * 1e5
    m = table["mass_kg"].to_numpy()[:, None]
    p_fit = np.where(p_fit > params.min_pressure_bar * 1e5, p_fit, np.nan)
    T = gas_law_temperature_K(p_fit, V, m, params.R_J_per_kg_K)  # eq. 2
    k1, k2 = polytropic_fit(p_fit, T)
    with np.errstate(invalid="ignore"):  # cycles without a mass yet: NaN
        t_exh = by_row(np.nanmean, polytropic_temperature_K(np.where(p_exh > 0, p_exh, np.nan), k1[:, None], k2[:, None])) \
            if p_exh.size else np.full(table.height, np.nan)
    last = np.where(np.isfinite(T), np.arange(T.shape[1])[None, :], -1).max(axis=1) if T.size else np.zeros(0, int)
    t_evo = np.where(last >= 0, T[np.arange(T.shape[0]), np.clip(last, 0, None)], np.nan) if T.size else np.zeros(0)
    # both temperatures go as 1 / m (eq. 2, and k1 of eq. 3): the mass's relative uncertainty carries over
    rel_u = (table["mass_u_kg"] / table["mass_kg"]).to_numpy()
    return {"t_cyl_evo_K": t_evo, "k1": k1, "k2": k2, "t_exh_cyl_K": t_exh, "t_cyl_evo_u_K": t_evo * rel_u,
            "t_exh_cyl_u_K": t_exh * rel_u, "R_J_per_kg_K": np.full(table.height, params.R_J_per_kg_K)}


@stage("temperatures", kind="rows", params=TemperatureParams, inputs=("bins", "cycles", "mass"), outputs=("temperatures",),
       version="1")
def temperatures(bins: pl.DataFrame, cycles: pl.DataFrame, mass: pl.DataFrame, params: TemperatureParams) -> dict:
    """Per cycle: ``t_cyl_evo_K`` (eq. 2 at the end of the fit window), ``k1``, ``k2``, ``t_exh_cyl_K`` and
    their standard uncertainties from the mass's (``*_u_K``)."""
    table = cycles.select("cylinder", "cycle", "log_time_ns", "offset_bar").join(
        bins, on=["cylinder", "log_time_ns"], how="left", maintain_order="left").join(
        mass.select("cylinder", "cycle", "mass_kg", "mass_u_kg"), on=["cylinder", "cycle"], how="left", maintain_order="left")
    # row blocks: every quantity is per cycle, so blocks give the same numbers with a bounded working set
    out = table.select("cylinder", "cycle").with_columns(*(pl.Series(k, v) for k, v in _rows(table, params).items()))
    return {"temperatures": out}
