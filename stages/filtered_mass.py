"""Outlier rejection (eq. 16-17) and the IIR filter (eq. 18-19) of the resonance mass, per cylinder.

An outlier is a cycle whose resonance was not valid (not excited, too few slices), whose block
holds a spike (``cycle_metrics``' second-difference test), whose raw mass jumps from its neighbours (relative to a running median of the valid raw masses), or whose
volumetric efficiency is implausible (when CAN gives intake pressure and temperature). It takes
the previous valid mass scaled by the intake-pressure ratio (eq. 16) and the previous quality
index (eq. 17). The filter: m_f[k] = a m_f[k-1] + (1 - a) m[k] with a = I_q (eq. 18-19), a
vectorised first-order recurrence.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field, field_validator
from scipy.ndimage import median_filter

from .physics import gas
from .physics.geometry import EngineGeometry
from .physics.recurrence import linear_recurrence
from .registry import Params, stage
from .tables import INTAKE_TEMP_TC_DEGC, signal_at


class FilteredMassParams(Params):
    max_change: float = Field(0.12, gt=0.0, le=1.0, description="largest relative jump from the running median")
    median_cycles: int = Field(9, ge=3, le=201, description="length of the running median, cycles (odd)")
    ve_range: tuple[float, float] = Field((0.5, 1.4), description="plausible volumetric efficiency of the raw mass")

    @field_validator("ve_range")
    @classmethod
    def _ordered(cls, v):
        if not 0.0 < v[0] < v[1]:
            raise ValueError("must be (low, high) with 0 < low < high")
        return v


def _forward_fill_index(ok: np.ndarray) -> np.ndarray:
    """For each position the index of the last True at or before it (-1 before the first)."""
    idx = np.where(ok, np.arange(ok.size), -1)
    return np.maximum.accumulate(idx) if idx.size else idx


def reject_and_filter(m_raw: np.ndarray, quality: np.ndarray, outlier: np.ndarray, p_int: np.ndarray):
    """Eq. 16-19 for one cylinder in cycle order: (mass used, quality used, filtered mass)."""
    last = _forward_fill_index(~outlier)
    have = last >= 0
    src = np.clip(last, 0, None)
    ratio = np.where(np.isfinite(p_int) & np.isfinite(p_int[src]) & (p_int[src] > 0), p_int / p_int[src], 1.0)
    m = np.where(have, np.where(outlier, m_raw[src] * ratio, m_raw), np.nan)  # eq. 16
    q = np.where(have, quality[src], 1.0)  # eq. 17 (and "no information" before the first valid cycle)
    a = np.clip(np.where(np.isfinite(q), q, 1.0), 0.0, 1.0)  # eq. 19: a = I_q
    first = int(np.argmax(have)) if have.any() else m.size
    filt = np.full(m.size, np.nan)
    if first < m.size:
        filt[first:] = linear_recurrence(a[first:], (1.0 - a[first:]) * m[first:], x0=m[first])  # eq. 18
    return m, q, filt


@stage("filtered_mass", kind="table", params=FilteredMassParams, inputs=("mass", "cycles", "can", "engine"),
       outputs=("mass",), version="1")
def filtered_mass(mass: pl.DataFrame, cycles: pl.DataFrame, can: dict, engine: EngineGeometry,
                  params: FilteredMassParams) -> dict:
    """Per cycle: ``outlier``, ``mass_kg`` (after replacement and the IIR filter), ``quality_used``, ``ve_raw``."""
    table = mass.join(cycles.select("cylinder", "cycle", "p_int_bar", "speed_rpm", "spike_count"),
                      on=["cylinder", "cycle"]).sort(
        ["cylinder", "cycle"])
    T_tc = signal_at(can, INTAKE_TEMP_TC_DEGC, table["t_s"].to_numpy())
    T_int = np.full(table.height, np.nan) if T_tc is None else T_tc + 273.15
    p_int = table["p_int_bar"].to_numpy() * 1e5
    rho = p_int / (gas.R_AIR_J_PER_KG_K * T_int)
    m_raw = table["mass_raw_kg"].to_numpy()
    ve = m_raw / (rho * engine.swept_volume_m3)
    cols = {k: np.empty(table.height) for k in ("m", "q", "f", "u")}
    outlier_all = np.zeros(table.height, dtype=bool)
    size = params.median_cycles | 1
    for cyl in np.unique(table["cylinder"].to_numpy()):
        rows = np.flatnonzero(table["cylinder"].to_numpy() == cyl)
        mr = m_raw[rows]
        valid = table["resonance_valid"].to_numpy()[rows] & np.isfinite(mr)
        filled = mr[np.clip(_forward_fill_index(valid), 0, None)] if valid.any() else mr
        ref = median_filter(np.nan_to_num(filled), size=size, mode="nearest")
        jump = np.abs(mr / np.where(ref > 0, ref, np.nan) - 1.0) > params.max_change
        implausible = np.isfinite(ve[rows]) & ((ve[rows] < params.ve_range[0]) | (ve[rows] > params.ve_range[1]))
        spiked = table["spike_count"].to_numpy()[rows] > 0
        outlier = ~valid | np.nan_to_num(jump, nan=True).astype(bool) | implausible | spiked
        m, q, f = reject_and_filter(mr, table["quality"].to_numpy()[rows], outlier, p_int[rows])
        cols["m"][rows], cols["q"][rows], cols["f"][rows] = m, q, f
        # standard uncertainty after the filter: the slice scatter of the cycle whose mass is used,
        # times the noise gain of a first-order filter with constant a, sqrt((1 - a) / (1 + a))
        u_raw = table["mass_raw_u_kg"].to_numpy()[rows]
        src = np.clip(_forward_fill_index(~outlier), 0, None)
        a = np.clip(q, 0.0, 1.0)
        cols["u"][rows] = u_raw[src] * np.sqrt((1.0 - a) / (1.0 + a))
        outlier_all[rows] = outlier
    out = table.select("cylinder", "cycle").with_columns(
        pl.Series("outlier", outlier_all), pl.Series("mass_used_kg", cols["m"]),
        pl.Series("quality_used", cols["q"]), pl.Series("mass_kg", cols["f"]), pl.Series("mass_u_kg", cols["u"]),
        pl.Series("ve_raw", ve))
    return {"mass": out}
