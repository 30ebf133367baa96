"""Interactive figures for the reports, through Plotly: zoom, pan and hover, full width, WebGL for long series.

The pages do not carry Plotly's JavaScript: it is written once per results folder (``RESULTS/plotly.min.js``,
:func:`write_plotly_js`) and each page refers to it relatively (:func:`script_tag`), so the pages open offline
and a night's reports do not hold a copy each. Every figure is a ``<div id="fig-...">`` drawn by
``Plotly.newPlot``; its data travel as JSON in which ``<``, ``>`` and ``&`` are escaped (Plotly's own encoder),
so a string from a recording cannot close the script.
"""

from __future__ import annotations

from pathlib import Path

import functools

import numpy as np
import plotly
import plotly.io as pio

from .atomic import write_atomic

PLOTLY_JS = "plotly.min.js"
WEBGL_FROM = 1000  # points per series from which a trace is drawn with WebGL (scattergl)
# distinct colours: per series, or per cylinder as (light, dark) pairs for raw points and filtered lines
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf", "#7f7f7f")
PAIRS = (("#a6cee3", "#1f78b4"), ("#fb9a99", "#e31a1c"), ("#b2df8a", "#33a02c"), ("#fdbf6f", "#ff7f00"),
         ("#cab2d6", "#6a3d9a"), ("#ffff99", "#b15928"))
DASHES = ("solid", "dash", "dot", "dashdot", "longdash", "longdashdot")
CONFIG = {"responsive": True, "displaylogo": False, "scrollZoom": False,
          "toImageButtonOptions": {"format": "png", "scale": 2}}


def plotly_js() -> str:
    """Plotly's JavaScript bundle (the installed package's, no network)."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


@functools.lru_cache(maxsize=1)
def _bundle() -> bytes:
    """What ``plotly.min.js`` holds: a header naming plotly.py's version, then its bundle (4.6 MB, read once a run)."""
    return (f"/* plotly.js bundled with plotly.py {plotly.__version__} */\n" + plotly_js()).encode()


def write_plotly_js(folder: Path) -> Path:
    """``folder/plotly.min.js``, written only when missing or another version (atomically: a reader sees a whole file)."""
    path = Path(folder) / PLOTLY_JS
    bundle = _bundle()
    try:
        if path.stat().st_size == len(bundle):
            with open(path, "rb") as f:
                if f.read(80) == bundle[:80]:
                    return path
    except OSError:
        pass
    return write_atomic(path, bundle)


def script_tag(relative: str = PLOTLY_JS) -> str:
    """The ``<script src>`` of the folder's Plotly (``../plotly.min.js`` from a recording's folder)."""
    return f'<script src="{relative}" charset="utf-8"></script>'


def _finite(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(np.asarray(arrays[0]).shape, dtype=bool)
    for a in arrays:
        ok &= np.isfinite(np.asarray(a, dtype=float))
    return ok


def _arr(a, digits: int = 6) -> np.ndarray:
    """An array rounded to ``digits`` significant digits, non-finite values as NaN (a gap in the figure).

    A numpy array, not a list: Plotly checks a list element by element in Python (about a second for a 150 s
    WLTP's report) and writes a numpy array as a typed array (base64), which plotly.js reads as it is. Single
    precision: its 7 significant digits hold the 6 kept (the page half the size of doubles)."""
    a = np.asarray(a, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mag = np.where(np.isfinite(a) & (a != 0), np.floor(np.log10(np.abs(np.where(a == 0, 1, a)))), 0)
        scale = 10.0 ** (digits - 1 - mag)
        r = np.round(a * scale) / scale
    return np.where(np.isfinite(r), r, np.nan).astype(np.float32)


class Figure:
    """A figure as the plain ``data`` (a list of trace dicts) and ``layout`` that plotly.js draws, built without
    plotly.py's figure objects: their validation of every property cost 0.3-0.5 s of CPU per report of a 5-minute
    WLTP (and the import of a validator module per property), for dicts that are ours and fixed. The methods are
    the few of ``plotly.graph_objects.Figure`` the pages use, with nested dicts instead of Plotly's magic
    underscores; the page's test draws every figure in Chromium."""

    def __init__(self, data=(), layout: dict | None = None):
        self.data: list[dict] = list(data)
        self.layout: dict = dict(layout or {})

    def add_trace(self, trace: dict) -> "Figure":
        self.data.append(trace)
        return self

    def update_layout(self, **layout) -> "Figure":
        _merge(self.layout, layout)
        return self

    def update_xaxes(self, **axis) -> "Figure":
        _merge(self.layout.setdefault("xaxis", {}), axis)
        return self

    def update_yaxes(self, **axis) -> "Figure":
        _merge(self.layout.setdefault("yaxis", {}), axis)
        return self

    def add_annotation(self, **annotation) -> "Figure":
        self.layout.setdefault("annotations", []).append(annotation)
        return self

    def to_dict(self) -> dict:
        """``{"data", "layout"}`` with every numpy array of the traces as a typed array (what plotly.py's
        ``to_dict`` writes: base64 of the values, which plotly.js reads as they are)."""
        return {"data": [_typed(trace) for trace in self.data], "layout": self.layout}


def _merge(into: dict, update: dict) -> None:
    """``update`` into ``into``, nested dicts merged key by key (as plotly.py's ``update``)."""
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _typed(value):
    """A trace with its numpy arrays as plotly.js typed arrays (``{"dtype", "bdata", "shape"}``), by plotly.py's own
    conversion (the one its ``to_dict`` applies, in place; here on a copy of the dicts, the figure left as it is)."""
    from _plotly_utils.utils import to_typed_array_spec

    if isinstance(value, dict):
        return {k: _typed(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_typed(v) for v in value]
    return to_typed_array_spec(value) if isinstance(value, np.ndarray) else value


def colorscale(name: str) -> list[list]:
    """One of Plotly's sequential colour scales by name, as the evenly spaced stops plotly.py would write for it."""
    from plotly.colors import sequential

    colours = getattr(sequential, name)
    return [[i / (len(colours) - 1), c] for i, c in enumerate(colours)]


def scatter(x, y, name: str, mode: str = "lines", color: str | None = None, dash: str = "solid", size: float = 5,
            opacity: float = 1.0, symbol: str | None = None, **kw) -> dict:
    """A line or point series, WebGL (``scattergl``) from :data:`WEBGL_FROM` points."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    trace = {"type": "scattergl" if x.size >= WEBGL_FROM else "scatter", "x": _arr(x), "y": _arr(y), "name": name,
             "mode": mode}
    if "lines" in mode:
        trace["line"] = {"color": color, "dash": dash, "width": 1.6}
    if "markers" in mode:
        trace["marker"] = {"color": color, "size": size, "opacity": opacity, **({"symbol": symbol} if symbol else {})}
    return {**trace, **kw}


def figure(title: str, x_title: str, y_title: str, traces=(), height: int = 360, **layout) -> Figure:
    axis = {"showgrid": True, "gridcolor": "#e6e6e6", "zeroline": False, "linecolor": "#888", "showline": True,
            "ticks": "outside", "exponentformat": "power"}
    return Figure(traces, {"title": {"text": title, "x": 0.01, "font": {"size": 14}}, "height": height,
                           "margin": {"l": 64, "r": 24, "t": 44, "b": 48}, "hovermode": "closest",
                           "legend": {"orientation": "h", "y": -0.2}, "font": {"family": "system-ui, sans-serif", "size": 12},
                           "plot_bgcolor": "white", "paper_bgcolor": "white",
                           "xaxis": {"title": {"text": x_title}, **axis}, "yaxis": {"title": {"text": y_title}, **axis},
                           **layout})


def empty(title: str, x_title: str = "", y_title: str = "", why: str = "no data") -> Figure:
    fig = figure(title, x_title, y_title)
    fig.add_annotation(text=why, showarrow=False, xref="paper", yref="paper", x=0.5, y=0.5, font={"size": 14, "color": "#777"})
    fig.update_xaxes(visible=False)
    fig.update_yaxes(visible=False)
    return fig


def padded_range(*arrays, pad: float = 0.05) -> list[float] | None:
    """An axis range holding every finite value with a margin (no point clipped at the edge)."""
    values = np.concatenate([np.asarray(a, dtype=float).ravel() for a in arrays]) if arrays else np.zeros(0)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    lo, hi = float(values.min()), float(values.max())
    span = hi - lo or max(abs(hi), 1.0) * 0.1
    return [lo - pad * span, hi + pad * span]


def to_div(fig: Figure, div_id: str, height: int | None = None) -> str:
    """The figure as a full-width ``<div>`` and its ``Plotly.newPlot`` call (no bundle: :func:`script_tag`)."""
    h = height or int(fig.layout.get("height") or 360)
    return pio.to_html(fig.to_dict(), include_plotlyjs=False, full_html=False, div_id=div_id, default_width="100%",
                       default_height=f"{h}px", config=CONFIG, validate=False)
