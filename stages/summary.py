"""``summary.json``: the run's figures for one recording (keys of the output interface).

The error-table keys come from the ``points`` stage: the percentages from the steady windows
(null without any), the K, K s and K^2 s criteria from the whole time series against the
turbine-inlet thermocouple (null without one).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from typing import Literal, Optional

from pydantic import Field

from resotherm.reports.strict_json import clean

from .registry import Params, stage


class SummaryParams(Params):
    calibration_reference: Optional[Literal["lab", "hot_film"]] = Field(
        None, description="the mass reference the k_b calibration used (set by resotherm calibrate; null: none recorded)")


def _share(values: pl.Series) -> float | None:
    return float(values.mean()) if values.len() else None


def _median(values: pl.Series) -> float | None:
    """The median of the finite values (None without any: an all-motored recording)."""
    x = values.cast(pl.Float64).to_numpy()
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


STEADY_KEYS = ("mean_abs_err_model_pct", "max_abs_err_model_pct", "mean_abs_err_lut_pct", "max_abs_err_lut_pct")


def thermal_keys(errors: dict) -> dict:
    """The interface's error keys: the steady ones as ``points`` computed them, the series' criteria of the model."""
    model = errors.get("model") or {}
    return {**{k: errors.get(k) for k in STEADY_KEYS}, "mae_model_K": model.get("mae_K"), "iae_K_s": model.get("iae_K_s"),
            "ise_K2_s": model.get("ise_K2_s"), "correlation": model.get("correlation")}


def _counts(cycles: pl.DataFrame, column: str) -> dict[str, int]:
    """Cycles per value of a string column, nulls left out (empty without the column)."""
    if column not in cycles.columns or cycles.height == 0:
        return {}
    counts = cycles[column].drop_nulls().value_counts(sort=True)
    return {str(k): int(v) for k, v in zip(counts[column].to_list(), counts["count"].to_list())}


def mode_family(cycles: pl.DataFrame) -> dict | None:
    """The chamber's mode family as the cycles read it (``resotherm.stages.trapped_mass``): the median k_eff of its
    (1,0) member and the (2,0)/(1,0) ratio, the share of cycles with a family decided and of cycles read with one of
    its members, and the median crank-angle window used (deg aTDC). None for a table without the family's columns."""
    if "family_k_eff" not in cycles.columns or cycles.height == 0:
        return None
    return {"k_eff_1_0": _median(cycles["family_k_eff"]), "ratio_2_0": _median(cycles["family_ratio"]),
            "decided_share": _share(cycles["family_k_eff"].is_not_nan() & cycles["family_k_eff"].is_not_null()),
            "confirm_share": _share(cycles["mode"].is_not_null()),
            "window_deg": [_median(cycles["window_lo_deg"]), _median(cycles["window_hi_deg"])]}


def assumptions(cycles: pl.DataFrame, temperatures: pl.DataFrame) -> list[dict]:
    """What the run assumed, filled in or did not test, each counted: ``what``, the ``value`` used (where one was),
    ``cycles`` (of ``of_cycles``) or ``seconds`` of the time series, and ``why``. Empty when nothing was."""
    out, n = [], cycles.height
    def count(mask) -> int:
        return int(mask.fill_null(False).sum())
    if "lambda_assumed" in cycles.columns and (k := count(cycles["lambda_assumed"])):
        value = _median(cycles.filter(pl.col("lambda_assumed"))["lambda"]) if "lambda" in cycles.columns else None
        out.append({"what": "lambda", "value": value, "cycles": k, "of_cycles": n,
                    "why": "no lambda recorded at these cycles (c_p, gamma and the burned fraction at the assumed value)"})
    if {"ve_raw", "mass_raw_kg"} <= set(cycles.columns):
        k = count(cycles["mass_raw_kg"].is_finite() & ~cycles["ve_raw"].is_finite().fill_null(False))
        if k:
            out.append({"what": "volumetric_efficiency_test", "value": None, "cycles": k, "of_cycles": n,
                        "why": "not applied: no intake pressure or temperature on CAN at these cycles"})
    if {"k2", "mass_kg"} <= set(cycles.columns):
        k = count(cycles["mass_kg"].is_finite() & ~cycles["k2"].is_finite().fill_null(False))
        if k:
            out.append({"what": "eq3_exponent", "value": None, "cycles": k, "of_cycles": n,
                        "why": "eq. 3's fit gave no admissible k2 (outside temperatures.k2_range, or too few points): "
                               "t_exh_cyl_eq3_K null, the residual gas at the outlet temperature"})
    if "mass_ref_source" in cycles.columns:
        for source, why in (("hot_film", "mass reference from the hot film and lambda (5 % class), not the laboratory "
                                         "meters: 0x304 not valid at these cycles"),
                            (None, "no mass reference at these cycles (neither laboratory meters nor hot film)")):
            k = count(cycles["mass_ref_source"] == source) if source else count(cycles["mass_ref_source"].is_null())
            if k:
                out.append({"what": "mass_reference", "value": source, "cycles": k, "of_cycles": n, "why": why})
    if "egr_fraction" in cycles.columns and (k := count(~cycles["egr_fraction"].is_finite().fill_null(False))):
        out.append({"what": "egr_fraction", "value": None, "cycles": k, "of_cycles": n,
                    "why": "unknown (null): it needs the laboratory-metered air and a calibrated k_b"})
    if {"heat_transfer_cycles", "mass_kg"} <= set(cycles.columns) and (
            k := count(cycles["mass_kg"].is_finite() & (cycles["heat_transfer_scale"] == 1.0))):
        out.append({"what": "exhaust_heat_transfer_scale", "value": 1.0, "cycles": k, "of_cycles": n,
                    "why": "Hohenberg's own level after EVO: the closed expansion had not yet been read on enough of the "
                           "cylinder's cycles, or its pooled scale fell outside temperatures.heat_transfer_scale_range"})
    if "inputs_assumed" in temperatures.columns and temperatures.height > 1:
        t = temperatures["t_s"].to_numpy()
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        for text, k in _counts(temperatures, "inputs_assumed").items():
            for item in text.split(","):
                name, _, value = item.partition("=")
                out.append({"what": name, "value": float(value), "seconds": round(k * dt, 3),
                            "why": "not recorded: the thermal model ran with the default"})
    return out


def assumption_text(a: dict, long: bool = False) -> str:
    """One entry of ``assumptions`` as a clause: "lambda 1.6 on 343 cycles" (``long``: "... of 343 cycles: why")."""
    v = a.get("value")
    what = f"no {a['what']}" if v is None else f"{a['what']} {v:g}" if isinstance(v, float) else f"{a['what']} {v}"
    if "cycles" in a:
        where = f"{a['cycles']:,} of {a.get('of_cycles', 0):,} cycles" if long else f"{a['cycles']:,} cycles"
    else:
        where = f"{a.get('seconds', 0):.0f} s"
    return f"{what} on {where}" + (f": {a.get('why', '')}" if long else "")


@stage("summary", kind="table", params=SummaryParams, inputs=("cycles", "metadata", "info", "points", "errors", "thermocouple",
                                                         "temperatures", "probe"), outputs=("summary",), version="7")
def summary(cycles: pl.DataFrame, metadata: dict, info: dict, points: pl.DataFrame, errors: dict, thermocouple: dict,
            temperatures: pl.DataFrame, probe: dict, params: SummaryParams) -> dict:
    """Cycles seen, the valid and outlier shares, CAN gaps, calibration state, the error table's totals,
    the transient criteria, the thermocouple's diagnosis, and the probe installation the gas was read through
    (``probe``: from the probe sheet, the calibration, or assumed)."""
    quality = info.get("quality", {}) or {}
    can = quality.get("can", {}) or {}
    has_can = bool((info.get("message_counts") or {}).get("/can/frames"))
    not_done = [] if has_can else ["pegging to intake pressure (polytropic instead)", "lambda (default used)",
                                   "mass_sensor_kg", "mass_speed_density_kg", "volumetric-efficiency outlier test",
                                   "coolant and ambient temperatures (defaults used by the thermal model)",
                                   "the turbine-inlet thermocouple comparison", "the look-up table (needs the intake thermocouple)"]
    out = {
        "recording": info.get("recording"),
        "test_type": (metadata.get("test") or {}).get("test_type"),
        "cycles": int(cycles.height),
        "valid_share": _share(cycles["resonance_valid"]) if "resonance_valid" in cycles.columns else None,
        "outlier_share": _share(cycles["outlier"]) if "outlier" in cycles.columns else None,
        # the share of cycles whose own mass was used: neither the resonance's verdict nor the outlier tests rejected it
        "used_share": _share(cycles["invalid_reason"].is_null()) if "invalid_reason" in cycles.columns else None,
        "mode_family": mode_family(cycles),
        "assumptions": assumptions(cycles, temperatures),
        "invalid_reasons": _counts(cycles, "invalid_reason"),  # why the outliers were (null: valid)
        "modes": _counts(cycles, "mode"),  # which chamber mode the tracked lines were read as
        "can_gaps": can.get("can_gaps"),
        **thermal_keys(errors),
        "calibrated": bool(cycles["calibrated"].any()) if "calibrated" in cycles.columns and cycles.height else False,
        "k_b": float(cycles["k_b"][0]) if "k_b" in cycles.columns and cycles.height else None,
        "calibration_reference": params.calibration_reference,  # "hot_film": the 5 % reference, not the lab meters
        "pegging": sorted(set(cycles["pegging"].to_list())) if "pegging" in cycles.columns else [],
        "problems": len(info.get("problems", [])),
        "can": has_can,
        "not_computed_without_can": not_done,
        "mass_kg_median": _median(cycles["mass_kg"]) if "mass_kg" in cycles.columns else None,
        # the exhaust stroke's scale on Hohenberg's h, read from the closed expansion (temperatures stage)
        "exhaust_heat_transfer_scale_median": _median(cycles["heat_transfer_scale"])
        if "heat_transfer_scale" in cycles.columns else None,
        "thermal_calibrated": bool(temperatures["thermal_calibrated"].any())
        if "thermal_calibrated" in temperatures.columns and temperatures.height else False,
        "points": points.height,
        "error_table": errors.get("table3"),
        "clusters": errors.get("clusters"),
        "points_mae_model_K": errors.get("points_mae_model_K"),
        "points_max_abs_err_model_K": errors.get("points_max_abs_err_model_K"),
        "points_mae_lut_K": errors.get("points_mae_lut_K"),
        "mean_rel_err_model_series_pct": errors.get("relative_mean_abs_err_model_pct"),
        "criteria": {k: errors.get(k) for k in ("model", "lut", "lut_adapted", "ekf")},
        "thermocouple": thermocouple,
        "probe": probe,
    }
    return {"summary": clean(out)}  # strict JSON: NaN and infinities as null (an all-motored recording has no mass)
