"""Raw pressure of each block over the expansion and exhaust windows, in 1 deg bins.

What the temperature stage needs after pegging and after the mass is filtered: eq. 2 and
the polytropic fit of eq. 3 over the 50 deg before EVO (100-150 deg aTDC on the cell's engine), and eq. 3
over 250-300 deg (first paper, section 2 step 2); the exhaust stroke from EVO in 2 deg bins (the first law after
EVO, ``physics/exhaust_stroke.py``); and the pressure at the previous EVC for the residual gas. Bin means, not
samples: the resonance averages out and the table stays small (about 400 floats per cycle).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from .physics.geometry import EngineGeometry
from .registry import Params, stage


class ExpansionParams(Params):
    fit_window_deg: tuple[float, float] | None = Field(None, description="polytropic fit window (eq. 3), deg aTDC "
                                                       "(default: the fit_span_deg before the metadata's EVO)")
    fit_span_deg: float = Field(50.0, gt=5.0, le=180.0, description="width of the default fit window, deg")
    evc_default_deg: float = Field(365.0, ge=340.0, le=420.0, description="EVC when the metadata gives none, deg")
    exhaust_window_deg: tuple[float, float] = Field((250.0, 300.0), description="cylinder-outlet window, deg aTDC")
    bin_deg: float = Field(1.0, gt=0.0, le=10.0)
    exhaust_stroke_bin_deg: float = Field(2.0, gt=0.0, le=10.0, description="bins of the exhaust stroke from EVO (the "
                                          "first law after EVO and the outflow's mean temperature), deg")
    exhaust_stroke_end_deg: float = Field(358.0, gt=200.0, le=359.9, description="... up to the gas-exchange TDC, deg aTDC")

    @field_validator("fit_window_deg", "exhaust_window_deg")
    @classmethod
    def _ordered(cls, v):
        if v is not None and not v[0] < v[1]:
            raise ValueError("must be (start, end) with start < end")
        return v


def bin_means(p: np.ndarray, theta: np.ndarray, window: tuple[float, float], bin_deg: float):
    """Means of each row over consecutive bins of ``bin_deg`` in ``window``, and the bin centres (deg)."""
    edges = np.arange(window[0], window[1] + 1e-9, bin_deg)
    idx = np.searchsorted(theta, edges)
    lo = int(idx[0])
    idx = idx - lo
    part = p[:, lo : lo + int(idx[-1])].astype(np.float64)  # only the window, in float64
    c = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(part, axis=1)], axis=1)
    counts = np.diff(idx)
    means = (c[:, idx[1:]] - c[:, idx[:-1]]) / np.where(counts > 0, counts, 1)
    means[:, counts == 0] = np.nan
    return means, 0.5 * (edges[1:] + edges[:-1])


def fit_window_deg(engine: EngineGeometry, params: ExpansionParams) -> tuple[float, float]:
    """The polytropic fit window: the user's, else the ``fit_span_deg`` before EVO (valves closed, combustion over)."""
    if params.fit_window_deg is not None:
        return params.fit_window_deg
    return (engine.evo_deg - params.fit_span_deg, engine.evo_deg)


@stage("expansion", kind="cycle", params=ExpansionParams, inputs=("batch", "engine"), outputs=("bins",), version="3")
def expansion(batch, engine: EngineGeometry, params: ExpansionParams) -> dict[str, np.ndarray]:
    """Per block: raw pressure bin means (bar) and volumes (m^3) over the fit and exhaust windows, and the raw
    pressure (bar) and volume (m^3) at the previous exhaust stroke's EVC (the block starts at the gas-exchange TDC
    before its firing TDC): what the residual gas is read from."""
    theta = batch.theta_deg
    p = batch.samples
    fit, th_fit = bin_means(p, theta, fit_window_deg(engine, params), params.bin_deg)
    evc = (engine.evc_deg if engine.evc_deg is not None else params.evc_default_deg) - 720.0
    at_evc = np.abs(theta - evc) <= max(2.0, batch.resolution_deg)
    exh, th_exh = bin_means(p, theta, params.exhaust_window_deg, params.bin_deg)
    post, th_post = bin_means(p, theta, (engine.evo_deg, params.exhaust_stroke_end_deg), params.exhaust_stroke_bin_deg)
    n = len(batch)
    return {
        "cylinder": np.full(n, batch.cylinder, dtype=np.int64),
        "log_time_ns": batch.log_time_ns,
        "p_fit_raw_bar": fit,
        "v_fit_m3": np.broadcast_to(engine.volume_m3(th_fit), fit.shape).copy(),
        "p_exh_raw_bar": exh,
        "p_post_raw_bar": post,
        "v_post_m3": np.broadcast_to(engine.volume_m3(th_post), post.shape).copy(),
        "p_evc_raw_bar": p[:, at_evc].mean(axis=1, dtype=np.float64) if at_evc.any() else np.full(n, np.nan),
        "v_evc_m3": np.full(n, float(engine.volume_m3(evc))),
    }
