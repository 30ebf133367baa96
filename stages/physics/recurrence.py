"""First-order linear recurrences x[k] = alpha[k] x[k-1] + beta[k], vectorised.

The IIR mass filter (eq. 18), first-order sensor lags (eq. 13) and an exponential
integrator of the manifold wall node (eq. 10) are all of this form with coefficients
that change from step to step, which ``scipy.signal.lfilter`` cannot take. The scan
runs in blocks: inside a block x[k] = P[k] (x0 + cumsum(beta / P)), with P the running
product of alpha, and a block ends before P can underflow.

A long sequence can be solved in pieces: pass the :class:`Carry` a call returns to the call
for the next piece. The block structure and every sum then continue where they stopped
(NumPy's cumulative sums are sequential), so the pieces equal one call on the whole
sequence bit for bit, wherever the sequence is cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MAX_LOG_DECAY = 100.0  # P >= exp(-100) inside a block: beta / P finite, error ~1e-14 of |x| (30: 4e-15, 3.3x the blocks)
_LOOKAHEAD = 4096  # steps per block at most
_FIRST_WINDOW = 64  # steps searched first for the end of a block
_TINY = 1e-300  # alpha == 0 (a reset) becomes a one-step block


@dataclass
class Carry:
    """Where a piece of a recurrence stopped: the last value, and the open block's base and sums."""

    x: np.ndarray  # x[k] of the last step
    base: np.ndarray  # x before the open block's first step
    log_p: np.ndarray  # sum of log alpha over the open block
    acc: np.ndarray  # sum of beta / P over the open block
    steps: int = 0  # steps in the open block (0: none open)


def linear_recurrence(alpha, beta, x0=0.0, axis: int = -1, carry: Carry | None = None, return_carry: bool = False):
    """Solve x[k] = alpha[k] * x[k-1] + beta[k] for k = 0..n-1 with x[-1] = ``x0``.

    ``alpha`` must lie in [0, 1]; both arrays broadcast and the recurrence runs along
    ``axis``. Returns x with the broadcast shape; with ``return_carry`` also the :class:`Carry`
    that continues it (then ``carry`` replaces ``x0`` in the next call).
    """
    alpha, beta = np.broadcast_arrays(np.asarray(alpha, dtype=float), np.asarray(beta, dtype=float))
    alpha = np.moveaxis(alpha, axis, -1)
    beta = np.moveaxis(beta, axis, -1)
    n = alpha.shape[-1]
    lead = alpha.shape[:-1]
    out = np.empty(alpha.shape, dtype=float)
    if carry is None:
        start_x = np.broadcast_to(np.asarray(x0, dtype=float), lead).copy()
        c = Carry(start_x, start_x.copy(), np.zeros(lead), np.zeros(lead))
    else:
        c = Carry(carry.x.copy(), carry.base.copy(), carry.log_p.copy(), carry.acc.copy(), carry.steps)
    log_alpha = np.log(np.maximum(np.clip(alpha, 0.0, 1.0), _TINY))
    # a block of one step is solved directly where it is known to be whole (the legacy rule of the
    # one-call form); a piece of a longer sequence cannot know, so it keeps the block formula
    direct_single = not return_carry
    start = 0
    reset = (-log_alpha).reshape(-1, n).max(axis=0) > _MAX_LOG_DECAY if n else np.zeros(0, dtype=bool)
    while start < n:
        if c.steps >= _LOOKAHEAD:
            c.steps, c.base = 0, c.x.copy()
        if not c.steps and reset[start]:  # resets (alpha ~ 0) from here on: each step is a block of its own
            stop = start + int(np.argmin(reset[start:])) if not reset[start:].all() else n
            x = _single_steps(alpha[..., start:stop], beta[..., start:stop], c.x)
            out[..., start:stop] = x
            last = x[..., -1].copy()
            c = Carry(last, last.copy(), np.zeros(lead), np.zeros(lead))
            start = stop
            continue
        # the longest stretch (of the next _LOOKAHEAD - c.steps steps at most) whose cumulative decay stays bounded:
        # searched over a window that grows fourfold until the bound closes it, since a cumulative sum's first values
        # do not depend on how many follow (a block of a few steps no longer sums thousands)
        span = min(n - start, _LOOKAHEAD - c.steps)
        trial = min(span, _FIRST_WINDOW)
        while True:
            window = log_alpha[..., start : start + trial]
            log_p = np.cumsum(_continue(c.log_p, window, c.steps), axis=-1)[..., 1 if c.steps else 0 :]
            worst = (-log_p).reshape(-1, log_p.shape[-1]).max(axis=0)
            length = int(np.searchsorted(worst, _MAX_LOG_DECAY, side="right"))
            if length < trial or trial == span:
                break
            trial = min(span, 4 * trial)
        if length == 0 and c.steps:  # the open block is full: the next step starts a new one
            c.steps, c.base = 0, c.x.copy()
            continue
        if length == 0 or (length == 1 and direct_single and (start + 1 == n or window.shape[-1] > 1)):
            x = alpha[..., start] * c.x + beta[..., start]  # one step on its own (alpha ~ 0: a reset)
            out[..., start] = x
            c = Carry(x, x.copy(), np.zeros(lead), np.zeros(lead))
            start += 1
            continue
        stop = start + length
        log_p = log_p[..., :length]
        acc = np.cumsum(_continue(c.acc, beta[..., start:stop] * np.exp(-log_p), c.steps), axis=-1)[..., 1 if c.steps else 0 :]
        block = np.exp(log_p) * (c.base[..., None] + acc)
        out[..., start:stop] = block
        c.x, c.log_p, c.acc, c.steps = block[..., -1].copy(), log_p[..., -1].copy(), acc[..., -1].copy(), c.steps + length
        if length < window.shape[-1]:  # closed by the decay bound
            c.steps, c.base = 0, c.x.copy()
        start = stop
    out = np.moveaxis(out, -1, axis)
    return (out, c) if return_carry else out


def _single_steps(alpha: np.ndarray, beta: np.ndarray, x_before: np.ndarray, sweeps: int = 8) -> np.ndarray:
    """x[k] = alpha[k] x[k-1] + beta[k] step by step from ``x_before``, as the loop above would take them one at a time,
    the same numbers: a guess (beta) is swept through the steps at once until a sweep changes no bit; it then solves
    every step exactly as computed one by one (a few sweeps where alpha ~ 0 makes each step forget the last); else
    the steps are taken one by one."""
    y = np.ascontiguousarray(beta, dtype=float)
    for _ in range(sweeps):
        new = alpha * np.concatenate([x_before[..., None], y[..., :-1]], axis=-1) + beta
        if np.array_equal(new.view(np.uint64), y.view(np.uint64)):
            return new
        y = new
    x = np.empty(beta.shape, dtype=float)
    last = x_before
    for k in range(beta.shape[-1]):
        last = alpha[..., k] * last + beta[..., k]
        x[..., k] = last
    return x


def _continue(last: np.ndarray, values: np.ndarray, open_steps: int) -> np.ndarray:
    """``values`` with the open block's running sum in front, so that a cumulative sum continues it."""
    return np.concatenate([last[..., None], values], axis=-1) if open_steps else values
