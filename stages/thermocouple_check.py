"""Turbine-inlet thermocouple diagnostics (beyond the papers): drift and failure from the model's residual.

The residual r = measured - model seen through the sensor (eq. 13) holds the model's error, which
follows the operating point, and any error of the sensor. A drifting thermocouple adds a ramp
from some instant on: the residual, averaged over ``smooth_s``, is fitted by least squares with
r = b + s max(0, t - t0) for every candidate onset t0 (all at once, one matrix), and the best t0
is kept when the ramp it explains reaches ``min_drift_K`` by the end and removes at least
``min_explained`` of the residual's variance. A failed thermocouple reads outside
``plausible_K`` or stays flat for ``flat_s`` while the model moves.

Against an uncalibrated thermal model (``thermal_calibrated`` false) the residual is mostly the model's
own error (hundreds of K, varying with the operating point), so the sensor is not judged: ``status``
is ``not judged`` (with ``reason``) instead of ``ok``. A reading implausible or flat (``failed``)
does not rest on the model's level, and a drift (a ramp from some instant on, where the model's
error follows the operating point) is still reported: on a constant point the uncalibrated
model's error is constant too, and the ramp stands out; the residual's statistics are given, for
information.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics.thermal import time_step_s
from .registry import Params, stage


class ThermocoupleParams(Params):
    smooth_s: float = Field(30.0, gt=0.0)
    candidate_step_s: float = Field(2.0, gt=0.0)
    min_drift_K: float = Field(8.0, gt=0.0)
    min_explained: float = Field(0.5, gt=0.0, lt=1.0)
    plausible_K: tuple[float, float] = (250.0, 1500.0)
    flat_s: float = Field(60.0, gt=0.0)
    flat_std_K: float = Field(0.05, gt=0.0)


def hinge_fit(t_s: np.ndarray, r: np.ndarray, candidates: np.ndarray, nuisance: np.ndarray | None = None) -> dict:
    """Least squares of r = b [+ c nuisance] + s max(0, t - t0) over every candidate t0 at once.

    The constant and the nuisance are partialled out of r and of every hinge (Frisch-Waugh), so
    each candidate costs one dot product. Returns the best t0, its slope s, the share of the
    residual's variance (after the nuisance) that the hinge explains and the drift at the end."""
    X = np.ones((t_s.size, 1)) if nuisance is None else np.column_stack([np.ones(t_s.size), nuisance - nuisance.mean()])
    P = np.linalg.pinv(X)  # (k, n)
    h = np.maximum(t_s[None, :] - candidates[:, None], 0.0)  # (candidates, samples)
    h -= (h @ P.T) @ X.T
    r = r - X @ (P @ r)
    shh = (h * h).sum(axis=1)
    shr = h @ r
    sse0 = float((r**2).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        gain = np.where(shh > 1e-12 * shh.max(initial=0.0), shr**2 / shh, 0.0)
    k = int(np.argmax(gain))
    slope = float(shr[k] / shh[k]) if shh[k] > 0 else 0.0
    return {"onset_s": float(candidates[k]), "slope_K_per_s": slope,
            "explained": float(gain[k] / sse0) if sse0 > 0 else 0.0, "drift_at_end_K": slope * float(t_s[-1] - candidates[k])}


@stage("thermocouple_check", kind="table", params=ThermocoupleParams, inputs=("temperatures",), outputs=("thermocouple",),
       version="2", imports=("scipy.ndimage",))
def thermocouple_check(temperatures: pl.DataFrame, params: ThermocoupleParams) -> dict:
    """``thermocouple``: ``status`` (ok, drift, failed, absent, not judged), the onset and rate of a drift, the residual's statistics."""
    from scipy.ndimage import uniform_filter1d  # here, warmed during the pass: loading the stages imports no scipy

    t = temperatures
    if t.height == 0 or "t_turbine_measured_K" not in t.columns or t["t_turbine_measured_K"].null_count() == t.height:
        return {"thermocouple": {"status": "absent"}}
    ts = t["t_s"].to_numpy()
    meas = t["t_turbine_measured_K"].to_numpy().astype(float)
    model = t["t_turbine_sensor_model_K"].to_numpy().astype(float)
    calibrated = bool(t["thermal_calibrated"].any()) if "thermal_calibrated" in t.columns else False
    # against an uncalibrated model the residual holds the model's own error, which varies with the operating point:
    # reliable on a constant point, not on a campaign; the diagnosis says which it had
    out: dict = {"status": "ok", "model_calibrated": calibrated}
    bad = ~np.isfinite(meas) | (meas < params.plausible_K[0]) | (meas > params.plausible_K[1])
    dt = time_step_s(ts)
    w = max(1, int(round(params.flat_s / dt)))
    if ts.size > w:
        m_std = np.sqrt(np.clip(uniform_filter1d(meas**2, w) - uniform_filter1d(meas, w) ** 2, 0.0, None))
        o_std = np.sqrt(np.clip(uniform_filter1d(model**2, w) - uniform_filter1d(model, w) ** 2, 0.0, None))
        bad |= (m_std < params.flat_std_K) & (o_std > 20 * params.flat_std_K)
    if bad.any():
        out.update(status="failed", failed_from_s=float(ts[np.argmax(bad)]), failed_share=float(bad.mean()))
    r = meas - model
    ok = np.isfinite(r)
    out.update(residual_mean_K=float(np.mean(r[ok])) if ok.any() else None,
               residual_std_K=float(np.std(r[ok])) if ok.any() else None)
    if ok.sum() * dt < 4 * params.smooth_s:
        return {"thermocouple": _judged(out)}
    # one sample per second is plenty for a drift of minutes; at most 4000 samples and 1000 candidate onsets
    step = max(1, int(round(1.0 / dt)), ts.size // 4000)
    width = max(1, int(round(params.smooth_s / dt)))
    rs = uniform_filter1d(np.interp(ts, ts[ok], r[ok]), width)[::step]
    ms = uniform_filter1d(np.interp(ts, ts[np.isfinite(model)], model[np.isfinite(model)]), width)[::step]
    tt = ts[::step]
    span = tt[-1] - tt[0] - 2 * params.smooth_s
    candidates = np.arange(tt[0] + params.smooth_s, tt[-1] - params.smooth_s, max(params.candidate_step_s, span / 1000.0))
    if candidates.size == 0:
        return {"thermocouple": _judged(out)}
    fit = hinge_fit(tt, rs, candidates, ms)
    out["hinge"] = fit
    if out["status"] == "ok" and abs(fit["drift_at_end_K"]) >= params.min_drift_K and fit["explained"] >= params.min_explained:
        out.update(status="drift", onset_s=fit["onset_s"], rate_K_per_s=fit["slope_K_per_s"], drift_at_end_K=fit["drift_at_end_K"])
    return {"thermocouple": _judged(out)}


def _judged(out: dict) -> dict:
    """An ``ok`` against an uncalibrated thermal model becomes ``not judged``: the residual's level is the model's."""
    if out["status"] == "ok" and not out["model_calibrated"]:
        out.update(status="not judged", reason="the thermal model is uncalibrated: the residual is the model's error, "
                                               "not the sensor's (resotherm calibrate with a steps test)")
    return out
