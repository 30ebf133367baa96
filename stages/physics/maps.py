"""Maps over engine speed and load: the k_w1 k_corr(n, N) table (first paper, eq. 12, Fig. 6), the
look-up table Delta T(n, N) (eq. 15, Fig. 8) and its adaptation with a forgetting factor (second paper).

A map is a regular grid of nodes with bilinear interpolation, clamped at its edges (an engine
that leaves the calibrated range gets the edge value, not an extrapolation). The bilinear
weights are explicit because fitting a map and adapting one both need them; evaluation uses
the same weights, so the three can never disagree (``scipy.interpolate.RegularGridInterpolator``
gives the same values and checks it in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def bilinear_weights(x_nodes, y_nodes, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Flat node indices (n, 4) and weights (n, 4) of the points (x, y) on the grid, clamped at the edges."""
    xn, yn = np.asarray(x_nodes, dtype=float), np.asarray(y_nodes, dtype=float)
    x = np.clip(np.asarray(x, dtype=float), xn[0], xn[-1])
    y = np.clip(np.asarray(y, dtype=float), yn[0], yn[-1])
    i = np.clip(np.searchsorted(xn, x, side="right") - 1, 0, xn.size - 2) if xn.size > 1 else np.zeros(x.shape, int)
    j = np.clip(np.searchsorted(yn, y, side="right") - 1, 0, yn.size - 2) if yn.size > 1 else np.zeros(y.shape, int)
    fx = (x - xn[i]) / (xn[i + 1] - xn[i]) if xn.size > 1 else np.zeros(x.shape)
    fy = (y - yn[j]) / (yn[j + 1] - yn[j]) if yn.size > 1 else np.zeros(y.shape)
    i1 = np.minimum(i + 1, xn.size - 1)
    j1 = np.minimum(j + 1, yn.size - 1)
    ny = yn.size
    idx = np.stack([i * ny + j, i * ny + j1, i1 * ny + j, i1 * ny + j1], axis=-1)
    w = np.stack([(1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy], axis=-1)
    return idx, w


def nearest_node(x_nodes, y_nodes, x, y) -> np.ndarray:
    """Flat index of the node nearest to each point (x, y), in units of the node spacing."""
    xn, yn = np.asarray(x_nodes, dtype=float), np.asarray(y_nodes, dtype=float)
    i = np.abs((np.asarray(x, dtype=float)[..., None] - xn)).argmin(axis=-1)
    j = np.abs((np.asarray(y, dtype=float)[..., None] - yn)).argmin(axis=-1)
    return i * yn.size + j


@dataclass(frozen=True)
class Map2D:
    """Values on the nodes ``x_nodes`` x ``y_nodes`` (shape (len(x), len(y))), bilinear in between."""

    x_nodes: tuple[float, ...]
    y_nodes: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]

    def __post_init__(self):
        """A map that cannot be interpolated is refused here, with what is wrong (a ValueError: a stage's failure)."""
        for name, nodes in (("x_nodes", self.x_nodes), ("y_nodes", self.y_nodes)):
            n = np.asarray(nodes, dtype=float)
            if n.ndim != 1 or n.size < 2 or not np.isfinite(n).all() or not (np.diff(n) > 0).all():
                raise ValueError(f"map {name} {list(nodes)}: need at least 2 finite, strictly increasing nodes")
        shape = (len(self.x_nodes), len(self.y_nodes))
        if len(self.values) != shape[0] or any(len(row) != shape[1] for row in self.values):
            raise ValueError(f"map values are {[len(r) for r in self.values]} per row, the nodes ask for {shape}")
        if not np.isfinite(np.asarray(self.values, dtype=float)).all():
            raise ValueError("map values must be finite")

    def __call__(self, x, y) -> np.ndarray:
        idx, w = bilinear_weights(self.x_nodes, self.y_nodes, x, y)
        return (np.asarray(self.values, dtype=float).ravel()[idx] * w).sum(axis=-1)

    @classmethod
    def constant(cls, x_nodes, y_nodes, value: float) -> "Map2D":
        return cls(tuple(x_nodes), tuple(y_nodes), tuple(tuple(value for _ in y_nodes) for _ in x_nodes))


def smoothness_operator(nx: int, ny: int) -> np.ndarray:
    """Second differences along both grid axes (rows: one per interior node and direction)."""
    rows = []
    for i in range(nx):
        for j in range(ny):
            for di, dj in ((1, 0), (0, 1)):
                if 0 < i < nx - 1 if di else 0 < j < ny - 1:
                    r = np.zeros(nx * ny)
                    r[(i - di) * ny + j - dj] += 1.0
                    r[i * ny + j] -= 2.0
                    r[(i + di) * ny + j + dj] += 1.0
                    rows.append(r)
    return np.array(rows).reshape(-1, nx * ny)


def fit_map(x_nodes, y_nodes, x, y, z, smoothing: float = 0.1, weights=None) -> Map2D:
    """The map whose bilinear interpolation fits z(x, y) by least squares, with second-difference smoothing.

    ``smoothing`` weighs the curvature penalty against the data (per node, relative to one
    data point); nodes without data nearby take the shape of their neighbours."""
    nx, ny = len(x_nodes), len(y_nodes)
    ok = np.isfinite(z) & np.isfinite(x) & np.isfinite(y)
    idx, w = bilinear_weights(x_nodes, y_nodes, np.asarray(x)[ok], np.asarray(y)[ok])
    sw = np.ones(ok.sum()) if weights is None else np.asarray(weights, dtype=float)[ok]
    A = np.zeros((ok.sum(), nx * ny))
    np.add.at(A, (np.repeat(np.arange(ok.sum()), 4), idx.ravel()), (w * sw[:, None]).ravel())
    D = smoothness_operator(nx, ny) * np.sqrt(smoothing) * max(1.0, np.sqrt(ok.sum() / (nx * ny)))
    # a weak pull of every node towards the data's mean keeps nodes far from all data defined
    anchor = np.eye(nx * ny) * 1e-3
    rhs = np.concatenate([np.asarray(z)[ok] * sw, np.zeros(D.shape[0]), np.full(nx * ny, 1e-3 * np.mean(np.asarray(z)[ok]))])
    values, *_ = np.linalg.lstsq(np.vstack([A, D, anchor]), rhs, rcond=None)
    return Map2D(tuple(map(float, x_nodes)), tuple(map(float, y_nodes)),
                 tuple(tuple(float(v) for v in row) for row in values.reshape(nx, ny)))


def adapt_lut(node: np.ndarray, error: np.ndarray, sigma: float) -> np.ndarray:
    """Adapted corrections after each event (second paper): delta(i,j) <- sigma delta(i,j) + (1 - sigma) delta.

    ``node``: the LUT element of each event's operating point; ``error``: the measured correction
    delta at that event. Every element starts at 0 and only its own events move it. Returns the
    correction of the event's own element just after the update, per event (events in time order).
    Vectorised: one exponential smoother per element, run as one linear recurrence over the events
    sorted by element."""
    from .recurrence import linear_recurrence

    node = np.asarray(node)
    order = np.lexsort((np.arange(node.size), node))  # by element, then time
    first = np.ones(node.size, dtype=bool)
    first[1:] = node[order][1:] != node[order][:-1]
    alpha = np.where(first, 0.0, sigma)
    smoothed = linear_recurrence(alpha, (1.0 - sigma) * np.asarray(error, dtype=float)[order])
    out = np.empty(node.size)
    out[order] = smoothed
    return out


def correction_at(event_t_s, event_node, event_correction, t_s, node) -> np.ndarray:
    """The adapted correction in force at each time ``t_s`` for the element ``node`` in use then:
    the value after that element's last event strictly before ``t_s`` (0 before its first).

    Vectorised with one combined sort key (element, time): times are seconds of one recording,
    so element * span + time stays exact in float64."""
    event_t_s, event_node = np.asarray(event_t_s, dtype=float), np.asarray(event_node)
    node, t_s = np.asarray(node), np.asarray(t_s, dtype=float)
    if event_t_s.size == 0:
        return np.zeros(t_s.shape)
    base = min(event_t_s.min(), t_s.min(initial=np.inf))
    span = max(event_t_s.max(), t_s.max(initial=-np.inf)) - base + 1.0
    keys = event_node * span + (event_t_s - base)
    order = np.argsort(keys, kind="stable")
    pos = np.searchsorted(keys[order], node * span + (t_s - base), side="left") - 1
    hit = (pos >= 0) & (event_node[order][np.clip(pos, 0, None)] == node)
    return np.where(hit, np.asarray(event_correction, dtype=float)[order][np.clip(pos, 0, None)], 0.0)
