"""Cycle metrics from the raw (unpegged) block: IMEP, peak pressure and its angle, and the
two references a consumer can peg with (first paper, section 2; standard indicating practice).

Runs in the single pass over the recording, one pressure batch at a time, vectorised over
the cycles of the batch. Nothing here needs the absolute pressure: IMEP is a closed
integral (an offset integrates to zero), and the offset itself is decided later by the
``pegging`` stage from the two references computed here.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from .physics.geometry import EngineGeometry
from .registry import Params, stage


class CycleMetricsParams(Params):
    smoothing_deg: float = Field(1.0, ge=0.0, le=10.0, description="moving-average width for pmax, crank deg")
    pmax_window_deg: tuple[float, float] = Field((-60.0, 90.0), description="where pmax is searched, deg aTDC")
    spike_threshold_bar: float = Field(5.0, gt=0.0, description="|second difference| above which a sample is a spike")
    bdc_deg: float = Field(-180.0, ge=-360.0, le=360.0, description="intake BDC relative to firing TDC, deg")
    bdc_window_deg: float = Field(10.0, gt=0.0, le=60.0, description="width of the BDC average, deg")
    polytropic_exponent: float = Field(1.36, gt=1.0, lt=1.7, description="compression polytrope for pegging without CAN")
    polytropic_window_deg: tuple[float, float] = Field((-100.0, -60.0), description="compression window, deg")

    @field_validator("polytropic_window_deg")
    @classmethod
    def _ordered(cls, v):
        if not -360.0 <= v[0] < v[1] <= 0.0:
            raise ValueError("must be two angles with -360 <= start < end <= 0 (compression)")
        return v


def imep(p: np.ndarray, V_m3: np.ndarray, swept_m3: float) -> np.ndarray:
    """Indicated mean effective pressure of each row, in the unit of ``p``: the closed integral of p dV over the
    720 deg block (trapezoid), divided by the swept volume. An offset of p integrates to zero."""
    # trapezoid weights of the closed loop: sample i carries (V[i+1] - V[i-1]) / 2, cyclically
    w = 0.5 * (np.roll(V_m3, -1) - np.roll(V_m3, 1))
    # einsum in float64, not a BLAS product: identical whatever the thread count, no float64 copy of p
    return np.einsum("ij,j->i", p, w, dtype=np.float64, optimize=False) / swept_m3


def polytropic_offset_bar(p_raw_bar: np.ndarray, V_m3: np.ndarray, exponent: float) -> np.ndarray:
    """Offset d with p_raw - d = C V^-n on a compression window, bar per row: the intercept of
    the least-squares line of p_raw against V^-n (polytropic pegging)."""
    return _intercept(p_raw_bar, V_m3 ** (-exponent))


def _intercept(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Intercept of the least-squares line y = a + b x of every row of y against one x."""
    xm = x.mean()
    xc = x - xm
    b = ((y - y.mean(axis=1, keepdims=True)) * xc).sum(axis=1) / (xc * xc).sum()  # no BLAS: thread-count independent
    return y.mean(axis=1) - b * xm


@stage("cycle_metrics", kind="cycle", params=CycleMetricsParams, inputs=("batch", "engine"),
       outputs=("cycles",), version="3")
def cycle_metrics(batch, engine: EngineGeometry, params: CycleMetricsParams) -> dict[str, np.ndarray]:
    """Per block: time stamps, speed, IMEP, raw pmax and its angle, raw pressure at intake BDC,
    the polytropic-compression offset estimate and the raw pressure in the middle of that window (all
    pressures in bar)."""
    theta = batch.theta_deg
    p = batch.samples  # float32 bar; windows are taken before any float64 copy
    V = engine.volume_m3(theta)
    span = batch.n_samples * batch.resolution_deg
    full_cycle = abs(span - 720.0) < 2 * batch.resolution_deg
    finite = np.isfinite(p).all(axis=1)
    imep_bar = imep(p, V, engine.swept_volume_m3) if full_cycle else np.full(len(batch), np.nan)

    width = max(1, int(round(params.smoothing_deg / batch.resolution_deg)))
    pw = (theta >= params.pmax_window_deg[0]) & (theta <= params.pmax_window_deg[1])
    if not pw.any():
        pw = np.ones(theta.size, dtype=bool)
    near = p[:, pw].astype(np.float64)
    smooth = near if width == 1 else _moving_average(near, width)
    k = np.argmax(smooth, axis=1)
    theta_pw = theta[pw]
    rows = np.arange(len(batch))

    bdc = np.abs(theta - params.bdc_deg) <= 0.5 * params.bdc_window_deg
    lo, hi = params.polytropic_window_deg
    comp = (theta >= lo) & (theta <= hi)
    mid = np.abs(theta - 0.5 * (lo + hi)) <= max(2.0, batch.resolution_deg)
    t_bdc = batch.log_time_ns + np.round(batch.duration_s * 1e9 * (params.bdc_deg - batch.start_angle_deg) / span)
    out = {
        "cylinder": np.full(len(batch), batch.cylinder, dtype=np.int64),
        "cycle_counter": batch.cycle,
        "log_time_ns": batch.log_time_ns,
        "mid_time_ns": batch.mid_time_ns,
        "bdc_time_ns": t_bdc.astype(np.int64),
        "duration_s": batch.duration_s,
        "speed_rpm": batch.speed_rpm,
        "imep_bar": np.where(finite, imep_bar, np.nan),
        "pmax_raw_bar": np.where(finite, smooth[rows, k], np.nan),
        "pmax_angle_deg": np.where(finite, theta_pw[k], np.nan),
        "p_bdc_raw_bar": p[:, bdc].mean(axis=1, dtype=np.float64) if bdc.any() else np.full(len(batch), np.nan),
        "offset_polytropic_bar": (polytropic_offset_bar(p[:, comp].astype(np.float64), V[comp], params.polytropic_exponent)
                                  if comp.sum() >= 3 else np.full(len(batch), np.nan)),
        # the compression-stroke bracket of the trapped mass (resotherm.stages.trapped_mass) reads p at the window's middle
        "p_comp_raw_bar": (p[:, mid].mean(axis=1, dtype=np.float64) if mid.any() else np.full(len(batch), np.nan)),
        "comp_angle_deg": np.full(len(batch), 0.5 * (lo + hi)),
        "finite": finite,
        "spike_count": spike_count(p, params.spike_threshold_bar),
    }
    return out


SPIKE_ROWS = 32  # rows of a block at a time: their second differences stay in the cache (7,200 float32 samples: 0.9 MB)


def spike_count(p: np.ndarray, threshold_bar: float) -> np.ndarray:
    """Samples per row that stand alone: a one-sample spike of height h gives the second differences
    (h, -2 h, h) around it, so |d2[k]| = 2 h while the three add up to nothing; a ring or a steep combustion
    is smooth from sample to sample, its three second differences alike (a ring well below a third of the
    sampling rate: at 1000 rpm and 0.1 deg a 10 kHz, 4 bar ring has |d2| of 4.4 bar and a sum of 8.8 bar).
    A spike is |d2[k]| above the threshold with |d2[k-1] + d2[k] + d2[k+1]| below half of it. NaN samples
    count as no spike.

    ``SPIKE_ROWS`` rows at a time into two reused buffers: the same operations on the same numbers as over the
    whole batch at once, a quarter of the time (6.5 against 1.7 ms for 256 blocks of 7,200 samples)."""
    n, m = p.shape
    counts = np.zeros(n, dtype=np.int64)
    if m < 3:
        return counts
    d2 = np.empty((min(n, SPIKE_ROWS), m - 2), dtype=np.result_type(p.dtype, np.float32))
    work = np.empty_like(d2)
    for r0 in range(0, n, SPIKE_ROWS):
        q = p[r0 : r0 + SPIKE_ROWS]
        d, a = d2[: q.shape[0]], work[: q.shape[0]]
        np.add(q[:, 2:], q[:, :-2], out=d)
        np.multiply(q[:, 1:-1], 2.0, out=a)
        d -= a
        big = np.flatnonzero(np.abs(d, out=a) > threshold_bar)  # few: the neighbours' sum is taken at these only
        if big.size:
            counts[r0 : r0 + q.shape[0]] = _alone(d, big, q.shape[0])
    return counts


def _alone(d2: np.ndarray, big: np.ndarray, rows: int) -> np.ndarray:
    """Per row of ``d2`` (second differences), how many of the flat indices ``big`` stand alone (spike_count)."""
    width = d2.shape[1]
    row, k = np.divmod(big, width)
    inner = (k > 0) & (k < width - 1)  # at the block's ends a neighbour is missing: the threshold alone decides
    d = d2.reshape(-1)  # contiguous: a view
    at = big[inner]
    spike = np.ones(big.size, dtype=bool)
    spike[inner] = np.abs(d[at - 1] + d[at] + d[at + 1]) < 0.5 * np.abs(d[at])
    return np.bincount(row[spike], minlength=rows)


def _moving_average(p: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average along each row over ``width`` samples (edges repeat the end samples)."""
    from scipy.ndimage import uniform_filter1d  # here: the run's own process loads this module before it reads

    return uniform_filter1d(p, width, axis=1, mode="nearest")
