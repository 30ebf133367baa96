"""``RESULTS/trends.html``: the catalogue across nights, per cell, with the health warnings on top; interactive Plotly
figures drawn by the folder's ``plotly.min.js`` (beside the page, no network)."""

from __future__ import annotations

from datetime import date, timedelta
from html import escape

import numpy as np
import polars as pl

from . import figures as fg
from .html_report import CSS, _num, _text, plural

TRENDS = (("mae_model_K", "MAE of the estimate against the thermocouple (K)"),
          ("mean_abs_err_model_pct", "mean |error| at the steady points (%)"),
          ("thermocouple_residual_mean_K", "mean thermocouple residual to the model (K)"),
          ("valid_share", "valid-cycle share"), ("outlier_share", "outlier share"), ("can_gaps", "CAN gaps"))


def _night_values(g: pl.DataFrame, col: str) -> tuple[np.ndarray, np.ndarray]:
    per = g.filter(pl.col("night").is_not_null()).group_by("night").agg(pl.col(col).cast(pl.Float64).mean()).sort("night")
    days = per["night"].cast(pl.Int64).to_numpy().astype(float)  # days since 1970
    return days, per[col].fill_null(np.nan).to_numpy()


def _date(days: float) -> str:
    return (date(1970, 1, 1) + timedelta(days=round(days))).isoformat()


def render_trends(rec: pl.DataFrame, points: int, warnings: list[dict]) -> str:
    """The page: ``rec`` the catalogue's recordings, ``points`` how many steady points it holds, ``warnings`` from health."""
    warn = "".join(f'<li class="bad">{escape(w["message"])}</li>' for w in warnings) or '<li class="ok">no warning</li>'
    charts = []
    cells = sorted({c for c in rec["cell_id"].to_list() if c is not None}) if rec.height else []
    ok = rec.filter(pl.col("status") != "failed") if rec.height else rec
    for i, (col, title) in enumerate(TRENDS):
        chart = fg.figure(title, "night", col, height=320)
        for j, cell in enumerate(cells):
            x, y = _night_values(ok.filter(pl.col("cell_id") == cell), col)
            chart.add_trace({"type": "scatter", "x": [_date(d) for d in x], "y": fg._arr(y), "name": f"cell {cell}",
                             "mode": "lines+markers",
                             "line": {"color": fg.PALETTE[j % len(fg.PALETTE)], "dash": fg.DASHES[j % len(fg.DASHES)]}})
        if not cells:
            chart = fg.empty(title, why="no recording in the catalogue")
        chart.update_xaxes(type="date", tickformat="%Y-%m-%d")
        chart.update_layout(showlegend=True)
        charts.append(fg.to_div(chart, f"trend-{i}"))
    cols = ["night", "recording", "cell_id", "status", "valid_share", "outlier_share", "mean_abs_err_model_pct", "mae_model_K",
            "thermocouple_status", "calibration_id"]
    rows = "".join("<tr>" + "".join(f'<td class="l">{_text(r.get(c))}</td>' if not isinstance(r.get(c), float)
                                    else f"<td>{_num(r.get(c), '.3f')}</td>" for c in cols) + "</tr>"
                   for r in rec.sort("started_at", descending=True, nulls_last=True).head(500).iter_rows(named=True)) if rec.height else ""
    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>resotherm trends</title>"
            f"<style>{CSS}</style>{fg.script_tag(fg.PLOTLY_JS)}</head><body><h1>resotherm: trends across nights</h1>"
            f"<h2>Health</h2><ul id=\"warnings\">{warn}</ul>"
            f"<p>{plural(rec.height, 'recording')}, {plural(points, 'steady point')}, {plural(len(cells), 'cell')}</p>"
            '<p><a id="index-link" href="index.html">The latest batch</a></p>'
            f'<div class="figs">{"".join(charts)}</div>'
            f'<h2>Recordings (newest first)</h2><table id="catalog">{head}{rows}</table></body></html>')
