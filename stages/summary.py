"""``summary.json``: the run's figures for one recording (keys of the output interface).

The error-table keys (model and look-up table against the thermocouple) need the exhaust
thermal model, which is not built yet: they are present with value null.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from .registry import NoParams, stage

THERMAL_KEYS = ("mean_abs_err_model_pct", "max_abs_err_model_pct", "mean_abs_err_lut_pct", "max_abs_err_lut_pct",
                "mae_model_K", "iae_K_s", "ise_K2_s", "correlation")


def _share(values: pl.Series) -> float | None:
    return float(values.mean()) if values.len() else None


@stage("summary", kind="table", params=NoParams, inputs=("cycles", "metadata", "info"), outputs=("summary",), version="1")
def summary(cycles: pl.DataFrame, metadata: dict, info: dict, params: NoParams) -> dict:
    """Cycles seen, the valid and outlier shares, CAN gaps, calibration state; thermal keys null."""
    quality = info.get("quality", {}) or {}
    can = quality.get("can", {}) or {}
    has_can = bool((info.get("message_counts") or {}).get("/can/frames"))
    not_done = [] if has_can else ["pegging to intake pressure (polytropic instead)", "lambda (default used)",
                                   "mass_sensor_kg", "mass_speed_density_kg", "volumetric-efficiency outlier test"]
    out = {
        "recording": info.get("recording"),
        "test_type": (metadata.get("test") or {}).get("test_type"),
        "cycles": int(cycles.height),
        "valid_share": _share(cycles["resonance_valid"]) if "resonance_valid" in cycles.columns else None,
        "outlier_share": _share(cycles["outlier"]) if "outlier" in cycles.columns else None,
        "can_gaps": can.get("can_gaps"),
        **{k: None for k in THERMAL_KEYS},
        "calibrated": bool(cycles["calibrated"].any()) if "calibrated" in cycles.columns and cycles.height else False,
        "k_b": float(cycles["k_b"][0]) if "k_b" in cycles.columns and cycles.height else None,
        "pegging": sorted(set(cycles["pegging"].to_list())) if "pegging" in cycles.columns else [],
        "problems": len(info.get("problems", [])),
        "can": has_can,
        "not_computed_without_can": not_done,
        "mass_kg_median": float(np.nanmedian(cycles["mass_kg"].to_numpy())) if cycles.height else None,
    }
    return {"summary": out}
