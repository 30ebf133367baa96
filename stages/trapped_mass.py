"""Trapped mass from the resonance (eq. 1), per slice and per cycle, after pegging.

For each slice the tracked frequency gives the gas temperature directly through Draper,
T = (pi D f / k_b)^2 / (gamma(T, lambda) R) (gamma iterated on T, Lapuerta), and the mass
follows from the gas law with the pegged slice pressure and volume: m = p V / (R T), which
is eq. 1, m = gamma p V k_b^2 / (f pi D)^2. The cycle's mass is the median over its slices:
robust to the slices where another line or a spike won the peak search (a mean is not).
Its standard uncertainty is 1.4826 MAD / sqrt(slices).

``k_b`` defaults to the (1,0) root (scipy.special.jnp_zeros); a calibration
(``resotherm calibrate``, reference [28] of the paper) scales it per engine.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.geometry import EngineGeometry
from .physics.resonance import BESSEL_10
from .registry import Params, stage
from .tables import array_column, by_row, lambda_at


class TrappedMassParams(Params):
    k_b: float = Field(BESSEL_10, gt=0.5, lt=5.0, description="Bessel constant of the tracked mode")
    k_b_factor: float = Field(1.0, gt=0.3, lt=3.0, description="per-engine calibration of k_b (1 = uncalibrated)")
    R_J_per_kg_K: float = Field(gas.R_MIXTURE_PAPER_J_PER_KG_K, gt=250.0, lt=320.0)
    lambda_default: float = Field(1.6, ge=1.0, le=20.0, description="lambda when CAN gives none")
    gamma_iterations: int = Field(4, ge=1, le=20)
    min_excitation_ratio: float = Field(4.0, ge=1.0, description="expansion/compression energy for a valid cycle")
    min_slice_share: float = Field(0.5, gt=0.0, le=1.0, description="share of slices with a line for a valid cycle")


def draper_temperature_K(f_Hz, bore_m: float, k_b: float, R_J_per_kg_K: float, lambda_, iterations: int = 4):
    """Gas temperature from the resonant frequency, K: Draper solved for T with gamma(T, lambda)."""
    c2 = (np.pi * bore_m * np.asarray(f_Hz) / k_b) ** 2  # (gamma R T)
    T = c2 / (1.35 * R_J_per_kg_K)
    for _ in range(iterations):
        T = c2 / (gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lambda_) * R_J_per_kg_K)
    return T


@stage("trapped_mass", kind="rows", params=TrappedMassParams, inputs=("resonance", "cycles", "can", "info", "engine"),
       outputs=("mass",), version="1")
def trapped_mass(resonance: pl.DataFrame, cycles: pl.DataFrame, can: dict, info: dict, engine: EngineGeometry,
                 params: TrappedMassParams) -> dict:
    """Per cycle: ``mass_raw_kg`` (eq. 1, median of slices), its uncertainty, the Draper temperature,
    the paper's ``quality`` index, the excitation ratio and ``resonance_valid``."""
    table = cycles.select("cylinder", "cycle", "log_time_ns", "t_s", "offset_bar").join(
        resonance, on=["cylinder", "log_time_ns"], how="left", maintain_order="left")
    f = array_column(table["f_slices_Hz"])
    p_raw = array_column(table["p_raw_slices_bar"])
    V = array_column(table["v_slices_m3"])
    lam = lambda_at(can, table["t_s"].to_numpy())
    lam = np.where(np.isfinite(lam), np.clip(lam, 1.0, 20.0), params.lambda_default)
    k_b = params.k_b * params.k_b_factor
    T = draper_temperature_K(f, engine.bore_m, k_b, params.R_J_per_kg_K, lam[:, None], params.gamma_iterations)
    p_Pa = (p_raw - table["offset_bar"].to_numpy()[:, None]) * 1e5
    m = p_Pa * V / (params.R_J_per_kg_K * T)
    m = np.where(np.isfinite(m) & (m > 0), m, np.nan)
    found = np.isfinite(m).sum(axis=1)
    mass = by_row(np.nanmedian, m)  # cycles without any slice: NaN, flagged invalid
    mad = by_row(np.nanmedian, np.abs(m - mass[:, None]))
    t_res = by_row(np.nanmedian, T)
    share = found / max(f.shape[1], 1)
    valid = (table["excitation_ratio"].to_numpy() >= params.min_excitation_ratio) & (share >= params.min_slice_share)
    out = table.select("cylinder", "cycle", "t_s", "quality", "excitation_ratio", "line_Hz", "line_slope_Hz_per_deg").with_columns(
        pl.Series("mass_raw_kg", mass),
        pl.Series("mass_raw_u_kg", 1.4826 * mad / np.sqrt(np.maximum(found, 1))),
        pl.Series("t_res_K", t_res),
        pl.Series("lambda", lam),
        pl.Series("resonance_valid", valid),
        pl.lit(k_b).alias("k_b"),
        pl.lit(params.k_b_factor != 1.0).alias("calibrated"),
    )
    return {"mass": out}
