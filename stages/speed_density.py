"""Speed-density comparator: m = VE(n, p_int) rho_int V_d (1 + F_st / lambda), with the volumetric
efficiency identified on steady points by least squares (the second paper's method; ``resotherm
calibrate`` identifies the coefficients). The intake density comes from the manifold pressure and
temperature, so unlike the hot-film it sees the EGR in the charge; it cannot see the residual gas
and depends on the slow intake-temperature sensor and on the VE table staying true.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.geometry import EngineGeometry
from .registry import Params, stage
from .tables import INTAKE_PRESSURE_KPA, INTAKE_TEMP_DEGC, lambda_at, signal_at

TERMS = ("1", "n", "n^2", "p_int", "n*p_int")  # n in krpm, p_int in bar


class SpeedDensityParams(Params):
    ve_coefficients: tuple[float, ...] = Field((), description=f"VE = sum c_i term_i, terms {TERMS}; empty: not identified")


def ve_terms(speed_rpm, p_int_bar) -> np.ndarray:
    """The regressors of the VE table, (n, len(TERMS)), speed in krpm and intake pressure in bar."""
    n = np.asarray(speed_rpm, dtype=float) / 1000.0
    p = np.asarray(p_int_bar, dtype=float)
    return np.stack([np.ones_like(n), n, n * n, p, n * p], axis=-1)


def intake_density_kg_m3(p_int_Pa, T_int_K):
    """rho = p / (R T) of the intake charge (R of air)."""
    return np.asarray(p_int_Pa) / (gas.R_AIR_J_PER_KG_K * np.asarray(T_int_K))


@stage("speed_density", kind="rows", params=SpeedDensityParams, inputs=("cycles", "can", "engine"), outputs=("mass",),
       version="1")
def speed_density(cycles: pl.DataFrame, can: dict, engine: EngineGeometry, params: SpeedDensityParams) -> dict:
    """Per cycle: ``rho_int_kg_m3`` and ``mass_speed_density_kg`` (null until the VE table is identified,
    or without CAN)."""
    n = cycles.height
    rho = np.full(n, np.nan)
    mass = np.full(n, np.nan)
    t = cycles["t_s"].to_numpy()
    p_kPa, T_degC = signal_at(can, INTAKE_PRESSURE_KPA, t), signal_at(can, INTAKE_TEMP_DEGC, t)
    if p_kPa is not None and T_degC is not None:
        p = p_kPa * 1e3
        rho = intake_density_kg_m3(p, T_degC + gas.ZERO_CELSIUS_K)
        if params.ve_coefficients:
            ve = (ve_terms(cycles["speed_rpm"].to_numpy(), p * 1e-5) * np.asarray(params.ve_coefficients)).sum(axis=1)
            lam = np.clip(lambda_at(can, t), 1.0, 20.0)  # NaN where lambda is not valid: so is the mass
            mass = ve * rho * engine.swept_volume_m3 * (1.0 + gas.F_STOICH / lam)
    out = cycles.select("cylinder", "cycle").with_columns(
        pl.Series("rho_int_kg_m3", rho).fill_nan(None), pl.Series("mass_speed_density_kg", mass).fill_nan(None))
    return {"mass": out}
