"""First-order linear recurrences x[k] = alpha[k] x[k-1] + beta[k], vectorised.

The IIR mass filter (eq. 18), first-order sensor lags (eq. 13) and an exponential
integrator of the manifold wall node (eq. 10) are all of this form with coefficients
that change from step to step, which ``scipy.signal.lfilter`` cannot take. The scan
runs in blocks: inside a block x[k] = P[k] (x0 + cumsum(beta / P)), with P the running
product of alpha, and a block ends before P can underflow.
"""

from __future__ import annotations

import numpy as np

_MAX_LOG_DECAY = 30.0  # keep P >= exp(-30) inside a block: beta / P stays finite
_LOOKAHEAD = 4096  # steps examined per block
_TINY = 1e-300  # alpha == 0 (a reset) becomes a one-step block


def linear_recurrence(alpha, beta, x0=0.0, axis: int = -1):
    """Solve x[k] = alpha[k] * x[k-1] + beta[k] for k = 0..n-1 with x[-1] = ``x0``.

    ``alpha`` must lie in [0, 1]; both arrays broadcast and the recurrence runs along
    ``axis``. Returns x with the broadcast shape.
    """
    alpha, beta = np.broadcast_arrays(np.asarray(alpha, dtype=float), np.asarray(beta, dtype=float))
    alpha = np.moveaxis(alpha, axis, -1)
    beta = np.moveaxis(beta, axis, -1)
    n = alpha.shape[-1]
    out = np.empty(alpha.shape, dtype=float)
    state = np.broadcast_to(np.asarray(x0, dtype=float), alpha.shape[:-1]).copy()
    if n == 0:
        return np.moveaxis(out, -1, axis)
    log_alpha = np.log(np.maximum(np.clip(alpha, 0.0, 1.0), _TINY))
    start = 0
    while start < n:
        window = log_alpha[..., start : start + _LOOKAHEAD]
        decay = -np.cumsum(window, axis=-1)
        worst = decay.reshape(-1, decay.shape[-1]).max(axis=0)
        # Longest block whose cumulative decay stays bounded (at least one step).
        length = max(1, int(np.searchsorted(worst, _MAX_LOG_DECAY, side="right")))
        stop = start + length
        if length == 1:
            block = (alpha[..., start] * state + beta[..., start])[..., None]
        else:
            log_p = -decay[..., :length]
            acc = np.cumsum(beta[..., start:stop] * np.exp(-log_p), axis=-1)
            block = np.exp(log_p) * (state[..., None] + acc)
        out[..., start:stop] = block
        state = block[..., -1]
        start = stop
    return np.moveaxis(out, -1, axis)
