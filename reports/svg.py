"""Inline SVG charts for the self-contained reports: lines, points, bands, histograms, heat maps.

No script and no external file: a chart is a string of SVG that any browser draws offline. Long
series are reduced to at most ``MAX_POINTS`` per line by keeping each bucket's minimum and maximum,
so a spike stays visible. Every text is escaped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from html import escape
from typing import Callable

import numpy as np

MAX_POINTS = 1500
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf", "#7f7f7f")


@dataclass
class Series:
    x: np.ndarray
    y: np.ndarray
    label: str
    kind: str = "line"  # line | points | band (y is (low, high))
    color: str | None = None
    y2: np.ndarray | None = None  # the band's upper edge


@dataclass
class Chart:
    title: str
    x_label: str
    y_label: str
    series: list[Series] = field(default_factory=list)
    width: int = 720
    height: int = 300
    diagonal: bool = False  # a y = x line (parity plots)
    x_format: Callable[[float], str] | None = None  # the x ticks' text (default: numbers to the ticks' step)


def reduce(x: np.ndarray, y: np.ndarray, limit: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ``limit`` points: per bucket the samples at its minimum and maximum, in order."""
    ok = np.isfinite(x) & np.isfinite(y)
    idx = _reduce_index(y[ok], y[ok], limit)
    return x[ok][idx], y[ok][idx]


def _reduce_index(low: np.ndarray, high: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most ``limit`` samples: per bucket where ``low`` is least and where ``high`` is greatest (one
    set of indices for both edges of a band, so that they stay drawn at the same x)."""
    if low.size <= limit:
        return np.arange(low.size)
    edges = np.linspace(0, low.size, limit // 2 + 1).astype(int)
    idx_lo = [a + int(np.argmin(low[a:b])) for a, b in zip(edges[:-1], edges[1:])]
    idx_hi = [a + int(np.argmax(high[a:b])) for a, b in zip(edges[:-1], edges[1:])]
    return np.unique(np.concatenate([idx_lo, idx_hi]))


def _ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        return np.array([lo]) if np.isfinite(lo) else np.array([0.0])
    step = 10 ** np.floor(np.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (m * step) <= n:
            step *= m
            break
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9 * step, step)


def _fmt(v: float, step: float | None = None) -> str:
    """A tick's number with the decimals its step needs (20460 stays 20460, not 2.046e+04)."""
    if step is not None and step > 0 and abs(v) < 1e7 and step >= 1e-6:
        return f"{v:.{max(0, int(-np.floor(np.log10(step))))}f}"
    return f"{v:.4g}"


def render(chart: Chart, element_id: str) -> str:
    """The chart as an ``<svg>`` element with the id ``element_id``."""
    W, H = chart.width, chart.height
    left, right, top, bottom = 64, 200, 28, 44
    pw, ph = W - left - right, H - top - bottom
    xs = [s.x[np.isfinite(s.x)] for s in chart.series]
    ys = [np.concatenate([s.y[np.isfinite(s.y)], s.y2[np.isfinite(s.y2)] if s.y2 is not None else np.zeros(0)]) for s in chart.series]
    xa = np.concatenate(xs) if xs else np.zeros(0)
    ya = np.concatenate(ys) if ys else np.zeros(0)
    parts = [f'<svg id="{escape(element_id)}" class="chart" xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
             f'viewBox="0 0 {W} {H}" role="img" aria-label="{escape(chart.title)}">',
             f'<text x="{left}" y="16" font-size="13" font-weight="bold">{escape(chart.title)}</text>']
    if xa.size == 0 or ya.size == 0:
        parts.append(f'<text x="{left}" y="{top + ph / 2}" font-size="12" fill="#666">no data</text></svg>')
        return "".join(parts)
    x0, x1 = float(xa.min()), float(xa.max())
    y0, y1 = float(ya.min()), float(ya.max())
    if chart.diagonal:
        x0 = y0 = min(x0, y0)
        x1 = y1 = max(x1, y1)
    pad = 0.04 * ((y1 - y0) or max(abs(y1), 1.0))
    y0, y1 = y0 - pad, y1 + pad
    if x1 == x0:
        x0, x1 = x0 - 0.5, x1 + 0.5
    sx = lambda v: left + (np.asarray(v) - x0) / (x1 - x0) * pw  # noqa: E731
    sy = lambda v: top + ph - (np.asarray(v) - y0) / (y1 - y0) * ph  # noqa: E731
    parts.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#bbb"/>')
    xt, yt = _ticks(x0, x1), _ticks(y0, y1)
    x_text = chart.x_format or (lambda t: _fmt(t, float(np.diff(xt)[0]) if xt.size > 1 else None))
    for t in xt:
        parts.append(f'<line x1="{sx(t):.1f}" y1="{top + ph}" x2="{sx(t):.1f}" y2="{top + ph + 4}" stroke="#555"/>'
                     f'<text x="{sx(t):.1f}" y="{top + ph + 16}" font-size="10" text-anchor="middle">{escape(x_text(t))}</text>')
    for t in yt:
        parts.append(f'<line x1="{left - 4}" y1="{sy(t):.1f}" x2="{left + pw}" y2="{sy(t):.1f}" stroke="#e4e4e4"/>'
                     f'<text x="{left - 6}" y="{sy(t) + 3:.1f}" font-size="10" text-anchor="end">'
                     f'{_fmt(t, float(np.diff(yt)[0]) if yt.size > 1 else None)}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{H - 6}" font-size="11" text-anchor="middle">{escape(chart.x_label)}</text>'
                 f'<text x="14" y="{top + ph / 2}" font-size="11" text-anchor="middle" '
                 f'transform="rotate(-90 14 {top + ph / 2})">{escape(chart.y_label)}</text>')
    if chart.diagonal:
        parts.append(f'<line x1="{sx(x0):.1f}" y1="{sy(x0):.1f}" x2="{sx(x1):.1f}" y2="{sy(x1):.1f}" stroke="#999" stroke-dasharray="4 3"/>')
    for i, s in enumerate(chart.series):
        color = s.color or PALETTE[i % len(PALETTE)]
        if s.kind == "band" and s.y2 is not None:
            ok = np.isfinite(s.x) & np.isfinite(s.y) & np.isfinite(s.y2)
            idx = _reduce_index(s.y[ok], s.y2[ok])
            bx, lo, hi = s.x[ok][idx], s.y[ok][idx], s.y2[ok][idx]
            pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(np.concatenate([sx(bx), sx(bx)[::-1]]),
                                                               np.concatenate([sy(lo), sy(hi)[::-1]])))
            parts.append(f'<polygon points="{pts}" fill="{color}" fill-opacity="0.18" stroke="none"/>')
        elif s.kind == "points":
            px, py = reduce(s.x, s.y, 4 * MAX_POINTS)
            parts.append("".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="2" fill="{color}"/>' for a, b in zip(sx(px), sy(py))))
        else:
            px, py = reduce(s.x, s.y)
            pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(sx(px), sy(py)))
            parts.append(f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="1.3"/>')
        if s.label:  # a series without a label shares the legend entry of the one before it
            ly = top + 12 + 16 * sum(1 for q in chart.series[:i] if q.label)
            parts.append(f'<rect x="{left + pw + 10}" y="{ly - 8}" width="12" height="8" fill="{color}"/>'
                         f'<text x="{left + pw + 26}" y="{ly}" font-size="11">{escape(s.label)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def histogram(values: dict[str, np.ndarray], title: str, x_label: str, element_id: str, bins: int = 30) -> str:
    """Overlaid histograms as step lines, one per entry of ``values``."""
    finite = [v[np.isfinite(v)] for v in values.values()]
    allv = np.concatenate(finite) if finite else np.zeros(0)
    if allv.size == 0:
        return render(Chart(title, x_label, "count"), element_id)
    edges = np.histogram_bin_edges(allv, bins=bins)
    chart = Chart(title, x_label, "count")
    for label, f in zip(values, finite):
        counts, _ = np.histogram(f, bins=edges)
        x = np.repeat(edges, 2)[1:-1]
        chart.series.append(Series(x, np.repeat(counts, 2).astype(float), f"{label} (n = {f.size})"))
    return render(chart, element_id)


def heatmap(z: np.ndarray, x: np.ndarray, y: np.ndarray, title: str, x_label: str, y_label: str, element_id: str,
            marks: list[tuple[np.ndarray, np.ndarray, str]] = ()) -> str:
    """``z`` (len(y), len(x)) as coloured cells (log scale), with point marks drawn over it."""
    W, H = 720, 300
    left, right, top, bottom = 64, 200, 28, 44
    pw, ph = W - left - right, H - top - bottom
    parts = [f'<svg id="{escape(element_id)}" class="chart" xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
             f'viewBox="0 0 {W} {H}" role="img" aria-label="{escape(title)}">',
             f'<text x="{left}" y="16" font-size="13" font-weight="bold">{escape(title)}</text>']
    if z.size == 0:
        return "".join(parts) + f'<text x="{left}" y="{top + ph / 2}" font-size="12" fill="#666">no data</text></svg>'
    lz = np.log10(np.maximum(z, 1e-12))
    lo, hi = np.percentile(lz, 5), lz.max()
    level = np.clip((lz - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    cw, ch = pw / z.shape[1], ph / z.shape[0]
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            v = level[i, j]
            r, g, b = int(255 * min(1.0, 1.6 * v)), int(255 * v**2), int(255 * (0.35 + 0.65 * (1 - v)) * (1 - v))
            parts.append(f'<rect x="{left + j * cw:.1f}" y="{top + ph - (i + 1) * ch:.1f}" width="{cw + 0.3:.1f}" '
                         f'height="{ch + 0.3:.1f}" fill="rgb({r},{g},{b})"/>')
    x0, x1, y0, y1 = float(x[0]), float(x[-1]), float(y[0]), float(y[-1])
    sx = lambda v: left + (np.asarray(v) - x0) / ((x1 - x0) or 1.0) * pw  # noqa: E731
    sy = lambda v: top + ph - (np.asarray(v) - y0) / ((y1 - y0) or 1.0) * ph  # noqa: E731
    for t in _ticks(x0, x1):
        parts.append(f'<text x="{sx(t):.1f}" y="{top + ph + 16}" font-size="10" text-anchor="middle">{_fmt(t)}</text>')
    for t in _ticks(y0, y1):
        parts.append(f'<text x="{left - 6}" y="{sy(t) + 3:.1f}" font-size="10" text-anchor="end">{_fmt(t)}</text>')
    for k, (mx, my, label) in enumerate(marks):
        ok = np.isfinite(mx) & np.isfinite(my)
        parts.append("".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3" fill="none" stroke="#00e5ff" stroke-width="1.5"/>'
                             for a, b in zip(sx(mx[ok]), sy(my[ok]))))
        parts.append(f'<circle cx="{left + pw + 16}" cy="{top + 8 + 16 * k}" r="3" fill="none" stroke="#00e5ff"/>'
                     f'<text x="{left + pw + 26}" y="{top + 12 + 16 * k}" font-size="11">{escape(label)}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{H - 6}" font-size="11" text-anchor="middle">{escape(x_label)}</text>'
                 f'<text x="14" y="{top + ph / 2}" font-size="11" text-anchor="middle" '
                 f'transform="rotate(-90 14 {top + ph / 2})">{escape(y_label)}</text></svg>')
    return "".join(parts)
