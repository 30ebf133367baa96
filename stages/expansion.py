"""Raw pressure of each block over the expansion and exhaust windows, in 1 deg bins.

What the temperature stage needs after pegging and after the mass is filtered: eq. 2 and
the polytropic fit of eq. 3 over 100-150 deg aTDC, and eq. 3 over 250-300 deg (first paper,
section 2 step 2). Bin means, not samples: the resonance averages out and the table stays
small (100 floats per cycle).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from .physics.geometry import EngineGeometry
from .registry import Params, stage


class ExpansionParams(Params):
    fit_window_deg: tuple[float, float] = Field((100.0, 150.0), description="polytropic fit window (eq. 3), deg aTDC")
    exhaust_window_deg: tuple[float, float] = Field((250.0, 300.0), description="cylinder-outlet window, deg aTDC")
    bin_deg: float = Field(1.0, gt=0.0, le=10.0)

    @field_validator("fit_window_deg", "exhaust_window_deg")
    @classmethod
    def _ordered(cls, v):
        if not v[0] < v[1]:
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


@stage("expansion", kind="cycle", params=ExpansionParams, inputs=("batch", "engine"), outputs=("bins",), version="1")
def expansion(batch, engine: EngineGeometry, params: ExpansionParams) -> dict[str, np.ndarray]:
    """Per block: raw pressure bin means (bar) and volumes (m^3) over the fit and exhaust windows."""
    theta = batch.theta_deg
    p = batch.samples
    fit, th_fit = bin_means(p, theta, params.fit_window_deg, params.bin_deg)
    exh, th_exh = bin_means(p, theta, params.exhaust_window_deg, params.bin_deg)
    n = len(batch)
    return {
        "cylinder": np.full(n, batch.cylinder, dtype=np.int64),
        "log_time_ns": batch.log_time_ns,
        "p_fit_raw_bar": fit,
        "v_fit_m3": np.broadcast_to(engine.volume_m3(th_fit), fit.shape).copy(),
        "p_exh_raw_bar": exh,
    }
