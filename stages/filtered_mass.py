"""Outlier rejection (eq. 16-17) and the IIR filter (eq. 18-19) of the resonance mass, per cylinder.

An outlier is a cycle whose resonance was not valid (not excited, too few slices, an impossible
temperature or a mass outside the compression bracket: ``resotherm.stages.trapped_mass``), whose block
holds a spike (``cycle_metrics``' second-difference test), whose raw mass jumps from the recent
ones, or whose volumetric efficiency is implausible (when CAN gives intake pressure and
temperature). The jump test compares the cycle's raw mass per intake pressure with the running
median of the previous ``median_cycles`` valid cycles' (eq. 16 scales the mass with the intake
pressure too): a boost transient moves mass and pressure together and is not a jump, a spike or a
misfire is. The cycle after a misfire (or any cycle that did not fire) is not tested for a jump: the gas the
misfire left behind is cold air, denser than a fired cycle's residual, and the next cycle truly traps a few
percent more. An outlier takes the previous valid mass scaled by the intake-pressure ratio (eq. 16)
and the previous quality index (eq. 17). The filter: m_f[k] = a m_f[k-1] + (1 - a) m[k] with
a = I_q (eq. 18-19), a vectorised first-order recurrence.

Everything here looks back only, as an on-board estimator must: the stage runs on chunks of
cycles with its memory (the recent masses, the last valid cycle, the filter) in ``state``, and
chunks give the same numbers as one call on the whole recording, bit for bit.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from numpy.lib.stride_tricks import sliding_window_view
from pydantic import Field, field_validator

from .physics import gas
from .physics.geometry import EngineGeometry
from .physics.recurrence import linear_recurrence
from .registry import Params, stage
from .tables import INTAKE_TEMP_TC_DEGC, signal_at


class FilteredMassParams(Params):
    jump_sigmas: float = Field(5.0, gt=1.0, le=20.0, description="a jump: this many robust standard deviations of the "
                               "cylinder's own recent cycle-to-cycle scatter (or of the cycle's own uncertainty, if larger)")
    scatter_cycles: int = Field(25, ge=3, le=501, description="previous valid cycles whose relative deviations from "
                                "the running median give the scatter (1.4826 x their median absolute value)")
    median_cycles: int = Field(9, ge=1, le=201, description="previous valid cycles in the running median")
    unfired_imep_fraction: float = Field(0.25, ge=0.0, lt=1.0, description="a cycle whose IMEP is below this fraction "
                                         "of the next one's did not fire: the next one's mass is not tested for a jump "
                                         "(it traps the unfired cycle's cold residual)")
    ve_range: tuple[float, float] = Field((0.5, 1.4), description="plausible volumetric efficiency of the mass "
                                          "(given the k_b the mass check allows)")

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


def running_reference(values: np.ndarray, valid: np.ndarray, history: np.ndarray | None, size: int):
    """Median of the previous ``size`` valid values at each position (an invalid position repeats the last valid
    value into the window), continuing ``history`` (the window so far; None at the start, where the first valid value
    fills it: a window of zeros made the first valid cycles jumps). NaN, and the history still None, while nothing has
    been valid. Returns (reference, the window to continue with)."""
    last = _forward_fill_index(valid)
    if history is None:  # nothing valid yet: the window starts from the first valid value, never from zeros
        if not valid.any():
            return np.full(values.size, np.nan), None
        history = np.full(size, np.nan_to_num(values[int(np.argmax(valid))]))
    filled = np.nan_to_num(np.where(last >= 0, values[np.clip(last, 0, None)], history[-1]))
    series = np.concatenate([history, filled])
    reference = np.median(sliding_window_view(series, size)[:-1], axis=1) if filled.size else np.zeros(0)
    return reference, series[-size:]


def jump_threshold(deviation: np.ndarray, valid: np.ndarray, own_u: np.ndarray, memory: dict,
                   params: FilteredMassParams) -> np.ndarray:
    """The relative deviation from the running median above which a cycle's raw mass is a jump: ``jump_sigmas`` robust
    standard deviations of the cylinder's recent cycle-to-cycle scatter (1.4826 x the median |deviation| of the
    previous ``scatter_cycles`` valid cycles, ``memory`` continuing it across chunks), or of the cycle's own relative
    uncertainty where that is larger. Infinite until a valid cycle has been seen."""
    ok = valid & np.isfinite(deviation)
    typical, memory["scatter"] = running_reference(deviation, ok, memory.get("scatter"), params.scatter_cycles)
    seen = np.maximum.accumulate(ok) | (memory.get("seen", False))
    if ok.any():
        memory["seen"] = True
    sigma = np.maximum(1.4826 * typical, np.nan_to_num(own_u, nan=0.0))
    return np.where(seen & (sigma > 0), params.jump_sigmas * sigma, np.inf)


def after_unfired(imep_bar: np.ndarray | None, memory: dict, params: FilteredMassParams) -> np.ndarray | bool:
    """True for a cycle that follows one of the same cylinder whose IMEP was below ``unfired_imep_fraction`` of its
    own (``memory`` carries the last IMEP across chunks); False without IMEP."""
    if imep_bar is None or imep_bar.size == 0:
        return False
    previous = np.concatenate([[memory.get("last_imep", np.nan)], imep_bar[:-1]])
    memory["last_imep"] = float(imep_bar[-1])
    with np.errstate(invalid="ignore"):
        return (imep_bar > 0.0) & (previous < params.unfired_imep_fraction * imep_bar)


def reject_and_filter(m_raw, quality, outlier, p_int, u_raw, memory: dict, u_common=None):
    """Eq. 16-19 for one cylinder's cycles in order, continuing ``memory`` (updated): mass used, quality used,
    filtered mass and its standard uncertainty."""
    last = _forward_fill_index(~outlier)
    src = np.clip(last, 0, None)
    prev = memory.get("last")  # (m_raw, quality, p_int, u_raw) of the last valid cycle before this chunk
    pick = lambda own, k: (np.where(last >= 0, own[src], np.nan if prev is None else prev[k])  # noqa: E731
                           if own.size else own)
    m_src, q_src, p_src, u_src = pick(m_raw, 0), pick(quality, 1), pick(p_int, 2), pick(u_raw, 3)
    have = (last >= 0) | (prev is not None)
    ratio = np.where(np.isfinite(p_int) & np.isfinite(p_src) & (p_src > 0), p_int / p_src, 1.0)
    m = np.where(have, np.where(outlier, m_src * ratio, m_raw), np.nan)  # eq. 16
    q = np.where(have, q_src, 1.0)  # eq. 17 (and "no information" before the first valid cycle)
    a = np.clip(np.where(np.isfinite(q), q, 1.0), 0.0, 1.0)  # eq. 19: a = I_q
    filt = np.full(m.size, np.nan)
    first = int(np.argmax(have)) if have.any() else m.size
    if first < m.size:
        carry = memory.get("filter")
        filt[first:], memory["filter"] = linear_recurrence(a[first:], (1.0 - a[first:]) * m[first:], x0=m[first],
                                                           carry=carry, return_carry=True)  # eq. 18
    if (last >= 0).any():
        k = int(src[-1])
        memory["last"] = (m_raw[k], quality[k], p_int[k], u_raw[k])
    # standard uncertainty after the filter: the slice scatter of the cycle whose mass is used, times the noise
    # gain of a first-order filter with constant a, sqrt((1 - a) / (1 + a)); the part common to every cycle (the
    # k_b calibration's, ``u_common``) passes the filter whole
    common = np.zeros_like(u_src) if u_common is None else np.minimum(np.nan_to_num(u_common) * _ratio(m, m_raw), u_src)
    u = np.sqrt((u_src**2 - common**2) * (1.0 - a) / (1.0 + a) + common**2)
    return m, q, filt, u


def _ratio(m, m_raw):
    """m / m_raw where both are finite and positive, else 1 (scales a cycle's uncertainty to the mass used)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = m / m_raw
    return np.where(np.isfinite(r) & (r > 0), r, 1.0)


@stage("filtered_mass", kind="rows", params=FilteredMassParams, inputs=("mass", "cycles", "can", "engine"),
       outputs=("mass",), version="7")
def filtered_mass(mass: pl.DataFrame, cycles: pl.DataFrame, can: dict, engine: EngineGeometry,
                  params: FilteredMassParams, state: dict | None = None) -> dict:
    """Per cycle: ``outlier``, ``invalid_reason`` (the resonance's reason, else ``spike``, ``jump`` or
    ``volumetric_efficiency``; null for a valid cycle), ``mass_kg`` (after replacement and the IIR filter),
    ``quality_used``, ``ve_raw``."""
    state = {} if state is None else state  # None: the whole recording in one call
    extra = [c for c in ("imep_bar",) if c in cycles.columns]
    table = mass.join(cycles.select("cylinder", "cycle", "p_int_bar", "speed_rpm", "spike_count", *extra),
                      on=["cylinder", "cycle"], maintain_order="left").sort(["cylinder", "cycle"], maintain_order=True)
    T_tc = signal_at(can, INTAKE_TEMP_TC_DEGC, table["t_s"].to_numpy())
    T_int = np.full(table.height, np.nan) if T_tc is None else T_tc + gas.ZERO_CELSIUS_K
    p_int = table["p_int_bar"].to_numpy() * 1e5
    rho = p_int / (gas.R_AIR_J_PER_KG_K * T_int)
    m_raw = table["mass_raw_kg"].to_numpy()
    ve = m_raw / (rho * engine.swept_volume_m3)
    ve_lo, ve_hi = ((table[c].to_numpy() / (rho * engine.swept_volume_m3) if c in table.columns else ve)
                    for c in ("mass_raw_lo_kg", "mass_raw_hi_kg"))
    cols = {k: np.empty(table.height) for k in ("m", "q", "f", "u")}
    outlier_all = np.zeros(table.height, dtype=bool)
    reasons = np.full(table.height, "", dtype=object)
    own_reason = (table["resonance_reason"].fill_null("not_valid").to_numpy() if "resonance_reason" in table.columns
                  else np.full(table.height, "not_valid", dtype=object))
    cylinders = table["cylinder"].to_numpy()
    # a spike inside the resonance's window spoils the cycle; one elsewhere in the block does not touch it
    spikes = (table["spikes_in_window"] if "spikes_in_window" in table.columns else table["spike_count"]).to_numpy()
    for cyl in np.unique(cylinders):
        rows = np.flatnonzero(cylinders == cyl)
        memory = state.setdefault(int(cyl), {})
        mr = m_raw[rows]
        valid = table["resonance_valid"].to_numpy()[rows] & np.isfinite(mr)
        scale = np.where(np.isfinite(p_int[rows]) & (p_int[rows] > 0), p_int[rows], 1.0)
        ref, memory["window"] = running_reference(mr / scale, valid, memory.get("window"), params.median_cycles)
        ref_m = ref * scale
        with np.errstate(invalid="ignore", divide="ignore"):
            deviation = np.abs(mr / np.where(ref_m > 0, ref_m, np.nan) - 1.0)
            own = table["mass_raw_u_kg"].to_numpy()[rows] / mr
        jump = (deviation > jump_threshold(deviation, valid, own, memory, params)) & ~after_unfired(
            table["imep_bar"].to_numpy()[rows] if "imep_bar" in table.columns else None, memory, params)
        # implausible where no k_b the mass check allows (uncalibrated: all of k_b_range, the raw mass being read with
        # the flat chamber's root; calibrated: the calibration's band) brings the volumetric efficiency into ve_range
        implausible = np.isfinite(ve[rows]) & ((ve_hi[rows] < params.ve_range[0]) | (ve_lo[rows] > params.ve_range[1]))
        spiked = spikes[rows] > 0
        jumped = np.nan_to_num(jump, nan=True).astype(bool)
        outlier = ~valid | jumped | implausible | spiked
        reasons[rows] = np.select([~valid, spiked, jumped, implausible],
                                  [own_reason[rows], "spike", "jump", "volumetric_efficiency"], default="")
        m, q, f, u = reject_and_filter(mr, table["quality"].to_numpy()[rows], outlier, p_int[rows],
                                       table["mass_raw_u_kg"].to_numpy()[rows], memory,
                                       table["mass_k_b_u_kg"].to_numpy()[rows] if "mass_k_b_u_kg" in table.columns else None)
        cols["m"][rows], cols["q"][rows], cols["f"][rows], cols["u"][rows] = m, q, f, u
        outlier_all[rows] = outlier
    out = table.select("cylinder", "cycle").with_columns(
        pl.Series("outlier", outlier_all), pl.Series("mass_used_kg", cols["m"]),
        pl.Series("quality_used", cols["q"]), pl.Series("mass_kg", cols["f"]), pl.Series("mass_u_kg", cols["u"]),
        pl.Series("ve_raw", ve),
        pl.Series("invalid_reason", reasons.astype(str), dtype=pl.String).replace("", None))
    return {"mass": out}
