"""In-cylinder EGR per cycle and cylinder: what the resonance weighs beyond the metered air, fuel and residual.

egr = (m_resonance - m_air+fuel - m_residual) / m_resonance, with the laboratory meters' air and fuel per
cylinder and cycle (contract 1.1, 0x304; ``resotherm.stages.sensor_mass``), the residual gas from the trace
(``resotherm.stages.residual_gas``) and the filtered resonance mass (calibrated k_b). Null where the air is not
metered by the laboratory meter (the hot film's 5 % would swamp an EGR fraction of a few percent) and where k_b
is not calibrated (the uncalibrated resonance mass reads 0.5-0.9 of the truth).
Its standard uncertainty combines the three masses' (independent).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from .registry import NoParams, stage


def egr_fraction(m_total, m_metered, m_residual):
    """(m_total - m_metered - m_residual) / m_total (dimensionless; NaN where m_total is not positive)."""
    m_total = np.asarray(m_total, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(m_total > 0, (m_total - np.asarray(m_metered) - np.asarray(m_residual)) / m_total, np.nan)


@stage("egr", kind="rows", params=NoParams, inputs=("mass", "filtered", "sensor", "residual"), outputs=("egr",),
       version="2")
def egr(mass: pl.DataFrame, filtered: pl.DataFrame, sensor: pl.DataFrame, residual: pl.DataFrame, params: NoParams) -> dict:
    """Per cycle: ``egr_fraction`` and ``egr_fraction_u`` (NaN without laboratory-metered air or a calibrated k_b)."""
    key = ["cylinder", "cycle"]
    t = (filtered.select(*key, "mass_kg", "mass_u_kg")
         .join(mass.select(*key, "calibrated"), on=key, how="left", maintain_order="left")
         .join(sensor.select(*key, "mass_ref_kg", "mass_ref_source", "mass_ref_u_rel"), on=key, how="left", maintain_order="left")
         .join(residual.select(*key, "mass_residual_kg", "mass_residual_u_kg"), on=key, how="left", maintain_order="left"))
    lab = ((t["mass_ref_source"] == "lab") & t["calibrated"]).fill_null(False).to_numpy()
    m, u_m = t["mass_kg"].to_numpy(), t["mass_u_kg"].to_numpy()
    ref = t["mass_ref_kg"].to_numpy().astype(float)
    u_ref = ref * t["mass_ref_u_rel"].to_numpy().astype(float)
    res, u_res = t["mass_residual_kg"].to_numpy(), t["mass_residual_u_kg"].to_numpy()
    x = np.where(lab, egr_fraction(m, ref, res), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        # d x / d m = (ref + res) / m^2, d x / d ref = d x / d res = -1 / m
        u = np.sqrt(((ref + res) / m**2 * u_m) ** 2 + (u_ref / m) ** 2 + (u_res / m) ** 2)
    return {"egr": t.select(*key).with_columns(pl.Series("egr_fraction", x), pl.Series("egr_fraction_u", np.where(lab, u, np.nan)))}
