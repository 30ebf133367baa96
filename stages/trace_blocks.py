"""Selected pressure blocks kept for inspection (Rerun, the report): raw samples and the resonance spectrogram.

The chain reduces every block to a few numbers; an engineer checking a result wants to see some
blocks whole. This stage keeps every ``every_cycles``-th cycle of each cylinder (by the file's
cycle counter; 1 keeps all, for ``--rrd full``): its samples, and the short-time spectrum of the
resonance window (high-passed and notched at the batch's background lines as the resonance stage does, its window
and overrides included, Hann slices), as magnitudes up to
``max_Hz`` (the resonance's candidate band). About 30 kB per kept block at 0.1 deg.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from .physics.geometry import EngineGeometry
from .registry import Params, stage
from .resonance import ResonanceParams, compression_lines, filtered_window, layout, stft_slices


class TraceBlocksParams(Params):
    window_deg: tuple[float, float] | None = Field(None, description="the window shown, deg aTDC (default: the "
                                                   "resonance stage's, from the engine)")
    every_cycles: int = Field(250, ge=1, description="keep one cycle in this many per cylinder")
    max_Hz: float | None = Field(None, gt=0.0, description="top of the kept spectrogram, Hz (default: the top of "
                                 "the resonance's candidate band)")
    spectrogram_bins: int = Field(64, ge=8, le=1024, description="frequency bins from 0 to max_Hz (a grid shared by all blocks)")
    resonance: ResonanceParams = Field(default_factory=ResonanceParams, description="the resonance stage's parameters, "
                                       "set by the pipeline (its window, band and slices: what it analysed)")


@stage("trace_blocks", kind="cycle", params=TraceBlocksParams, inputs=("batch", "engine"), outputs=("blocks",),
       version="4", params_from={"resonance": "resonance"})
def trace_blocks(batch, engine: EngineGeometry, params: TraceBlocksParams) -> dict[str, np.ndarray]:
    """Per kept cycle: ``cylinder``, ``log_time_ns``, ``samples_bar`` (raw), ``theta0_deg``, ``resolution_deg``, and
    the resonance window's spectrogram ``spectrogram`` (frequency x slice, flattened), its ``spec_f_Hz`` axis and
    ``spec_theta_deg`` slice centres (the frequency grid is the same for every block, ``spectrogram_bins`` from 0
    to ``max_Hz``), and ``notched_Hz``, the background lines the resonance notched in the block's batch (NaN-padded
    to ``notch_background_lines``): the spectrogram is notched at them, as the resonance's is."""
    keep = np.flatnonzero(batch.cycle % params.every_cycles == 0)
    n = keep.size
    res = params.resonance if params.window_deg is None else params.resonance.model_copy(update={"window_deg": params.window_deg})
    out = {"cylinder": np.full(n, batch.cylinder, dtype=np.int64), "log_time_ns": batch.log_time_ns[keep],
           "samples_bar": batch.samples[keep].astype(np.float32), "theta0_deg": np.full(n, batch.start_angle_deg),
           "resolution_deg": np.full(n, batch.resolution_deg)}
    theta = batch.theta_deg
    width = res.notch_background_lines
    try:
        band, cand_hi, _, win, ref, slice_n, hop = layout(batch, engine, res)
    except ValueError:
        return {**out, "spectrogram": np.zeros((n, 0), np.float32), "spec_bins": np.zeros(n, np.int64),
                "spec_f_Hz": np.zeros((n, 0)), "spec_theta_deg": np.zeros((n, 0)), "notched_Hz": np.full((n, width), np.nan)}
    # the lines the resonance notched in this batch (found over all its cycles in its own compression window, as the
    # resonance finds them, whatever window is shown here)
    own = layout(batch, engine, params.resonance) if params.window_deg is not None else (band, cand_hi, None, None, ref)
    lines, _ = compression_lines(batch, 1.0 / (batch.duration_s / batch.n_samples), own[4], (own[0][0], own[1]),
                                 0.7 * own[0][0], params.resonance)
    out["notched_Hz"] = np.broadcast_to(np.array(lines + [np.nan] * (width - len(lines))), (n, width)).copy()
    # a batch without a kept cycle still gives its columns their widths (one dummy row, then none)
    rows = keep if n else np.zeros(1, dtype=int)
    fs = 1.0 / (batch.duration_s[rows] / batch.n_samples)
    x = filtered_window(np.nan_to_num(batch.samples[rows][:, win].astype(np.float64)), fs, 0.7 * band[0],
                        res.highpass_order, lines, res.notch_q)
    spec, f_norm, centres = stft_slices(x, slice_n, hop)  # (n, F, S)
    max_Hz = params.max_Hz if params.max_Hz is not None else cand_hi
    # onto one frequency grid for every block (each block's bin spacing follows its own speed): linear interpolation
    bins = params.spectrogram_bins
    f_grid = np.linspace(0.0, max_Hz, bins)
    pos = np.clip(f_grid[None, :] / (fs[:, None] * (f_norm[1] - f_norm[0])), 0.0, f_norm.size - 1.0)  # (n, bins)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, f_norm.size - 1)
    w = (pos - lo)[:, :, None]
    r = np.arange(rows.size)[:, None]
    grid = ((1.0 - w) * spec[r, lo, :] + w * spec[r, hi, :])[:n]  # (n, bins, S)
    return {**out, "spectrogram": grid.reshape(n, bins * centres.size).astype(np.float32), "spec_bins": np.full(n, bins, dtype=np.int64),
            "spec_f_Hz": np.broadcast_to(f_grid, (n, bins)).copy(), "spec_theta_deg": np.broadcast_to(
                theta[np.flatnonzero(win)[0] + centres], (n, centres.size)).copy()}
