"""``report.html``: one page per recording; its figures are interactive Plotly figures (``reports/figures.py``) drawn
by the results folder's ``plotly.min.js``, referenced relatively (no network).

What an engineer expects from the first paper: a pressure trace with T_cyl and the eq. 3 fit
(its Fig. 1), the resonance window's spectrogram with the detected line, the mass per cycle raw
and filtered with the quality index, measured against estimated steady temperatures (parity) with
the error table laid out as Table 3, the error histograms of model and look-up table, the
turbine-inlet temperature over time with the model's band, the data quality, and the provenance.
Everything taken from the recording or the results is HTML-escaped. ``render_index`` makes the
batch's ``index.html``.
"""

from __future__ import annotations

import datetime
from html import escape
from typing import Any

import numpy as np
import polars as pl

from . import figures as fg
from . import strict_json
from .curves import block_temperatures

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:22px}h2{font-size:17px;border-bottom:1px solid #ddd;padding-bottom:3px;margin-top:28px}
table{border-collapse:collapse;font-size:13px;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f1f1f1}td.l,th.l{text-align:left}.grid{display:flex;flex-wrap:wrap;gap:12px}.figs{display:grid;grid-template-columns:minmax(0,1fr);gap:14px;width:100%}.note{color:#555;font-size:12px}
.banner{background:#fff4e0;border:1px solid #8a5a00;padding:8px 12px;color:#8a5a00;font-weight:bold}.bad{color:#b00020;font-weight:bold}.warn{color:#8a5a00}.ok{color:#1b7f3b;font-weight:bold}code{font-size:12px}
"""


def _text(v: Any) -> str:
    """A value as a reader wants it: "-" for nothing, "yes" / "no", numbers plainly, lists joined, mappings as
    "key value" pairs; never a Python repr (escaped)."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, ".6g")
    if isinstance(v, (datetime.datetime, datetime.date)):
        return escape(v.isoformat())
    if isinstance(v, dict):
        return ", ".join(f"{escape(str(k))} {_text(x)}" for k, x in v.items()) or "-"
    if isinstance(v, (list, tuple, set)):
        return ", ".join(_text(x) for x in v) or "-"
    return escape(str(v))


def plural(n: int, word: str, many: str | None = None) -> str:
    """ "1 recording", "2 recordings"."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def problem_text(p: Any) -> str:
    """One ingest problem as a line: "[kind] channel: detail" (other keys as "key value")."""
    if not isinstance(p, dict):
        return _text(p)
    rest = {k: v for k, v in p.items() if k not in ("kind", "channel", "detail")}
    head = (f"[{escape(str(p['kind']))}] " if p.get("kind") else "") + (f"{escape(str(p['channel']))}: " if p.get("channel") else "")
    return head + (escape(str(p["detail"])) if p.get("detail") is not None else "") + (f" ({_text(rest)})" if rest else "")


def _num(v: Any, spec: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, (int, float)) else escape(str(v))


def _col(t: pl.DataFrame, name: str) -> np.ndarray:
    if name not in t.columns or t.height == 0:
        return np.full(t.height, np.nan)
    return t[name].cast(pl.Float64).fill_null(np.nan).to_numpy()


def _kv_table(rows: list[tuple[str, Any]]) -> str:
    body = "".join(f'<tr><th class="l">{escape(k)}</th><td class="l">{v if isinstance(v, _Raw) else _text(v)}</td></tr>'
                   for k, v in rows)
    return f"<table>{body}</table>"


class _Raw(str):
    """Markup already escaped."""


def figure_pressure(blocks: pl.DataFrame, cycles: pl.DataFrame, engine=None) -> list[str]:
    """Fig. 1 of the paper: a kept block's pegged pressure, its T_cyl = p V / (m R) and the eq. 3 fit."""
    if blocks.height == 0 or cycles.height == 0:
        return [fg.to_div(fg.empty("Pressure trace", why="no kept block"), "fig-pressure")]
    key = ["cylinder", "log_time_ns"]
    per_cycle = cycles.select(*key, "cycle", "offset_bar", "mass_kg", "k1", "k2", "t_s", "R_J_per_kg_K").filter(
        pl.col("mass_kg").is_finite())
    # the earliest kept block with a mass, found on the keys: of the blocks (every cycle's with --rrd full) only
    # the key columns and the one drawn are read
    first = blocks.select(key).with_row_index("block").join(per_cycle.select(*key, "t_s"), on=key, how="inner")
    if first.height == 0:
        return [fg.to_div(fg.empty("Pressure trace", why="no kept block with a mass"), "fig-pressure")]
    block = int(first.sort("t_s", "block")["block"][0])
    row = blocks.slice(block, 1).join(per_cycle, on=key, how="inner").row(0, named=True)
    p = np.asarray(row["samples_bar"], dtype=float) - row["offset_bar"]
    theta = row["theta0_deg"] + row["resolution_deg"] * np.arange(p.size)
    title = f"cylinder {row['cylinder']}, cycle {row['cycle']} at {row['t_s']:.2f} s"
    out = [fg.to_div(fg.figure(f"Pegged pressure: {title}", "crank angle (deg aTDC)", "p (bar)",
                               [fg.scatter(theta, p, "pegged pressure", color=fg.PALETTE[0])]), "fig-pressure")]
    T = fg.figure(f"In-cylinder temperature: {title}", "crank angle (deg aTDC)", "T (K)")
    k1, k2 = row["k1"], row["k2"]
    if engine is not None:
        th_c, T_gas, th_f, T_fit = block_temperatures(theta, p, row["mass_kg"], k1 or np.nan, k2 or np.nan,
                                                      row["R_J_per_kg_K"], engine)
        T.add_trace(fg.scatter(th_c, T_gas[0], "eq. 2: pV/(mR)", color=fg.PALETTE[1]))
        if k1 and k2 and np.isfinite(k1) and np.isfinite(k2):
            T.add_trace(fg.scatter(th_f, T_fit[0], f"eq. 3 fit: k1 {k1:.1f}, k2 {k2:.3f}", color=fg.PALETTE[2], dash="dash"))
    out.append(fg.to_div(T, "fig-tcyl"))
    return out


def figure_spectrogram(blocks: pl.DataFrame, cycles: pl.DataFrame) -> str:
    """The resonance window's |STFT| (dB, with its colour scale) and the tracked line."""
    if blocks.height == 0 or "spectrogram" not in blocks.columns or int(blocks.slice(0, 1)["spec_bins"][0]) == 0:
        return fg.to_div(fg.empty("Spectrogram", why="no kept block"), "fig-spectrogram")
    row = blocks.slice(0, 1).join(cycles.select("cylinder", "log_time_ns", "line_Hz", "cycle"), on=["cylinder", "log_time_ns"],
                                  how="left").row(0, named=True)  # the first kept block, read alone
    bins = int(row["spec_bins"])
    z = np.asarray(row["spectrogram"], dtype=float).reshape(bins, -1)
    f = np.asarray(row["spec_f_Hz"], dtype=float) / 1e3
    th = np.asarray(row["spec_theta_deg"], dtype=float)
    db = 20 * np.log10(np.maximum(z, 1e-12) / max(float(np.nanmax(z)), 1e-12))
    lo = float(np.percentile(db, 5)) if db.size else -60.0
    fig = fg.figure(f"Resonance window, cylinder {row['cylinder']} cycle {row['cycle']}: |STFT|",
                    "crank angle (deg aTDC)", "frequency (kHz)", height=400)
    fig.add_trace({"type": "heatmap", "x": fg._arr(th), "y": fg._arr(f), "z": fg._arr(db, 4), "zmin": lo, "zmax": 0.0,
                   "colorscale": fg.colorscale("Viridis"), "colorbar": {"title": {"text": "dB re max"}}, "name": "|STFT|",
                   "hovertemplate": "%{x:.1f} deg, %{y:.2f} kHz: %{z:.1f} dB<extra></extra>"})
    for notched in [float(v) for v in (row.get("notched_Hz") or []) if v is not None and np.isfinite(v)]:
        fig.add_trace(fg.scatter(th, np.full(th.size, notched / 1e3), f"notched background line {notched / 1e3:.2f} kHz",
                                 color="#bbbbbb", dash="dot"))
    line = row.get("line_Hz")
    if line and np.isfinite(line):
        fig.add_trace(fg.scatter(th, np.full(th.size, line / 1e3), f"tracked line {line / 1e3:.2f} kHz", color="#ff2d55",
                                 dash="dash"))
    fig.update_layout(legend={"orientation": "h", "y": -0.22}, showlegend=True)
    return fg.to_div(fig, "fig-spectrogram")


def figure_mass(cycles: pl.DataFrame) -> list[str]:
    """Per cylinder: raw mass as light points, filtered as a dark line; the quality index; in-cylinder EGR."""
    m = fg.figure("Trapped mass per cycle: raw (light points) and filtered (dark lines)", "cycle", "mass (mg)", height=400)
    q = fg.figure("Quality index per cycle (0 clean .. 1 noise)", "cycle", "quality")
    cylinders = sorted(set(cycles["cylinder"].to_list())) if cycles.height else []
    for i, c in enumerate(cylinders):
        t = cycles.filter(pl.col("cylinder") == c).sort("cycle")
        light, dark = fg.PAIRS[i % len(fg.PAIRS)]
        x = _col(t, "cycle")
        m.add_trace(fg.scatter(x, _col(t, "mass_raw_kg") * 1e6, f"cyl {c} raw", "markers", light, size=4))
        m.add_trace(fg.scatter(x, _col(t, "mass_kg") * 1e6, f"cyl {c} filtered", "lines", dark, dash=fg.DASHES[i % 6]))
        q.add_trace(fg.scatter(x, _col(t, "quality"), f"cyl {c}", "markers", fg.PALETTE[i % len(fg.PALETTE)], size=4))
    figures = [fg.to_div(m, "fig-mass"), fg.to_div(q, "fig-quality")]
    if "egr_fraction" in cycles.columns and np.isfinite(_col(cycles, "egr_fraction")).any():
        e = fg.figure("In-cylinder EGR per cycle (resonance mass less metered air, fuel and residual gas)", "cycle", "EGR (%)")
        for i, c in enumerate(cylinders):
            t = cycles.filter(pl.col("cylinder") == c).sort("cycle")
            e.add_trace(fg.scatter(_col(t, "cycle"), _col(t, "egr_fraction") * 100.0, f"cyl {c}", "markers",
                                   fg.PALETTE[i % len(fg.PALETTE)], size=4))
        figures.append(fg.to_div(e, "fig-egr"))
    return figures


def figure_parity(points: pl.DataFrame) -> str:
    """Estimated against measured at the steady points, with y = x; the axes hold every point with a margin."""
    meas, model, lut = _col(points, "measured_K"), _col(points, "model_K"), _col(points, "lut_K")
    rng = fg.padded_range(meas, model, lut if np.isfinite(lut).any() else meas)
    fig = fg.figure("Steady points: estimated against measured", "measured (K)", "estimated (K)", height=420)
    if rng:
        fig.add_trace(fg.scatter(rng, rng, "y = x", "lines", "#888", dash="dot"))
        fig.update_xaxes(range=rng)
        fig.update_yaxes(range=rng, scaleanchor="x", scaleratio=1)
    fig.add_trace(fg.scatter(meas, model, "pressure-based model", "markers", fg.PALETTE[0], size=8))
    if np.isfinite(lut).any():
        fig.add_trace(fg.scatter(meas, lut, "look-up table", "markers", fg.PALETTE[3], size=8, symbol="diamond"))
    return fg.to_div(fig, "fig-parity")


def figure_histograms(points: pl.DataFrame) -> str:
    fig = fg.figure("Relative errors at the steady points", "error (% of measured K)", "points", barmode="overlay")
    values = {"model": _col(points, "err_model_pct")}
    if np.isfinite(_col(points, "err_lut_pct")).any():
        values["look-up table"] = _col(points, "err_lut_pct")
    for i, (name, v) in enumerate(values.items()):
        fig.add_trace({"type": "histogram", "x": fg._arr(v[np.isfinite(v)]), "name": name, "opacity": 0.6,
                       "marker": {"color": fg.PALETTE[(0, 3)[i % 2]]}})
    return fg.to_div(fig, "fig-histogram")


def figure_turbine(t: pl.DataFrame) -> str:
    """The turbine-inlet temperatures over time: the model's band, the model (gas and as the thermocouple sees it),
    the look-up table and the thermocouple, each its own colour and dash; zoom and hover."""
    fig = fg.figure("Turbine-inlet temperature", "time (s)", "T (K)", height=460, hovermode="x unified")
    if t.height:
        x = _col(t, "t_s")
        model, u = _col(t, "t_turbine_model_K"), _col(t, "t_turbine_model_u_K")
        sensor = _col(t, "t_turbine_sensor_model_K")
        if np.isfinite(u).any():
            fig.add_trace(fg.scatter(x, sensor - 2 * u, "model - 2 u", "lines", "rgba(31,119,180,0)", showlegend=False,
                                     hoverinfo="skip"))
            fig.add_trace(fg.scatter(x, sensor + 2 * u, "model +- 2 u (seen by sensor)", "lines", "rgba(31,119,180,0)",
                                     fill="tonexty", fillcolor="rgba(31,119,180,0.18)", hoverinfo="skip"))
        fig.add_trace(fg.scatter(x, model, "model (gas)", color="#9467bd", dash="dash"))
        fig.add_trace(fg.scatter(x, sensor, "model seen by thermocouple", color="#1f77b4"))
        if np.isfinite(_col(t, "t_turbine_lut_sensor_K")).any():
            fig.add_trace(fg.scatter(x, _col(t, "t_turbine_lut_sensor_K"), "look-up table", color="#ff7f0e", dash="dashdot"))
        fig.add_trace(fg.scatter(x, _col(t, "t_turbine_measured_K"), "thermocouple", color="#d62728", dash="dot"))
    else:
        return fg.to_div(fg.empty("Turbine-inlet temperature", why="no time series"), "fig-turbine")
    return fg.to_div(fig, "fig-turbine")


def table3(summary: dict) -> str:
    t3 = summary.get("error_table")
    if not t3:
        return '<p class="note">No steady window in this recording: no error table.</p>'
    kinds = t3["columns"]  # the points stage's kinds and "all", as summary.json carries them
    head = "".join(f"<th>{escape(k)}</th>" for k in kinds)
    rows = ""
    for name, label in (("model", "pressure-based model"), ("lut", "look-up table"), ("lut_adapted", "look-up table, adapted")):
        rows += f'<tr><th class="l">{label}</th>' + "".join(f"<td>{_num(t3[name].get(k))}</td>" for k in kinds) + "</tr>"
    rows += '<tr><th class="l">points</th>' + "".join(f"<td>{_num(t3['count'].get(k), 'd')}</td>" for k in kinds) + "</tr>"
    return (f'<table id="table3"><tr><th class="l">mean |relative error| (%)</th>{head}</tr>{rows}</table>'
            f'<p class="note">Maximum |error|: model {_num(summary.get("max_abs_err_model_pct"))} %, look-up table '
            f'{_num(summary.get("max_abs_err_lut_pct"))} %; MAE over the points: model {_num(summary.get("points_mae_model_K"))} K, '
            f'look-up table {_num(summary.get("points_mae_lut_K"))} K.</p>')


def points_table(points: pl.DataFrame) -> str:
    if points.height == 0:
        return ""
    from resotherm.stages.points import CONTRACT_COLUMNS as cols  # here: the stage registry is heavy to import

    head = "".join(f"<th>{escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f'<td class="l">{escape(str(r[c]))}</td>' if c in ("point_id", "kind") else f"<td>{_num(r[c])}</td>"
                                    for c in cols) + "</tr>" for r in points.iter_rows(named=True))
    return f'<details><summary>All {points.height} points</summary><table id="points">{head}{body}</table></details>'


def criteria_table(summary: dict) -> str:
    """The transient criteria against the turbine-inlet thermocouple; without any, why (no thermocouple, or no estimate)."""
    crit = summary.get("criteria") or {}
    rows = ""
    for name, label in (("model", "model"), ("lut", "look-up table"), ("lut_adapted", "look-up table, adapted"), ("ekf", "model + EKF")):
        c = crit.get(name)
        if c and c.get("mae_K") is not None:
            rows += (f'<tr><th class="l">{label}</th><td>{_num(c["mae_K"])}</td><td>{_num(c["max_abs_err_K"])}</td>'
                     f'<td>{_num(c["iae_K_s"], ".0f")}</td><td>{_num(c["ise_K2_s"], ".0f")}</td><td>{_num(c["correlation"], ".4f")}</td></tr>')
    if not rows:
        if (summary.get("thermocouple") or {}).get("status", "absent") != "absent":
            return ('<p class="note">The turbine-inlet thermocouple is recorded, but the model gave no estimate to compare '
                    'with it (no cycle with a resonance mass): no transient criteria.</p>')
        return '<p class="note">No turbine-inlet thermocouple in this recording: no transient criteria.</p>'
    return ('<table id="criteria"><tr><th class="l">against the thermocouple</th><th>MAE (K)</th><th>max (K)</th><th>IAE (K s)</th>'
            f"<th>ISE (K² s)</th><th>correlation</th></tr>{rows}</table>")


def _counts_text(counts: dict | None) -> str:
    """``{"jump": 3, "spike": 1}`` as "jump 3, spike 1" (or "-")."""
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in (counts or {}).items()) or "-"


def assumptions_text(items: list[dict] | None) -> str:
    """summary.json's ``assumptions``, one clause each: what, the value used, on how many cycles or seconds, why."""
    from resotherm.stages.summary import assumption_text

    return "; ".join(assumption_text(a, long=True) for a in items or []) or "nothing"


def quality_section(summary: dict, recording: dict) -> str:
    tc = summary.get("thermocouple") or {}
    status = tc.get("status", "absent")
    cls = {"ok": "ok", "not judged": "warn"}.get(status, "bad")
    tc_text = f'<span class="{cls}">{escape(status)}</span>'
    if status == "not judged":
        tc_text += escape(f" ({tc.get('reason') or 'the thermal model is uncalibrated'})")
    if status == "drift":
        tc_text += escape(f" from {tc.get('onset_s', 0):.0f} s at {tc.get('rate_K_per_s', 0):.3f} K/s")
    problems = recording.get("problems") or []
    family = summary.get("mode_family") or {}
    window = family.get("window_deg") or [None, None]
    family_text = (f"(1,0) k_eff {_num(family.get('k_eff_1_0'), '.3f')}, (2,0)/(1,0) {_num(family.get('ratio_2_0'), '.3f')}, "
                   f"read with it {_num(family.get('confirm_share'), '.3f')} of cycles, window "
                   f"{_num(window[0], '.0f')}-{_num(window[1], '.0f')} deg") if family else "-"
    rows = [("cycles used (own mass)", _num(summary.get("used_share"), ".3f")),
            ("cycles", summary.get("cycles")),
            ("assumed or untested", assumptions_text(summary.get("assumptions"))),
            ("valid share (the resonance's verdict)", _num(summary.get("valid_share"), ".3f")),
            ("mode family", family_text),
            ("outlier share", _num(summary.get("outlier_share"), ".3f")),
            ("why cycles were outliers", _counts_text(summary.get("invalid_reasons"))),
            ("chamber mode read", _counts_text(summary.get("modes"))), ("CAN gaps", summary.get("can_gaps")),
            ("problems found by ingest", len(problems)), ("turbine-inlet thermocouple", _Raw(tc_text)),
            ("pegging", ", ".join(summary.get("pegging") or [])),
            ("not computed without CAN", ", ".join(summary.get("not_computed_without_can") or []) or "-")]
    plist = "".join(f"<li>{problem_text(p)}</li>" for p in problems[:200])
    more = f"<li>... and {len(problems) - 200} more</li>" if len(problems) > 200 else ""
    return _kv_table(rows) + (f"<details><summary>Problems</summary><ul>{plist}{more}</ul></details>" if problems else "")


def provenance_section(manifest: dict) -> str:
    cal = manifest.get("calibration") or {}
    rows = [("tool version", manifest.get("tool_version")), ("pipeline hash", manifest.get("pipeline_hash")),
            ("recording", manifest.get("recording")), ("recording sha256", (manifest.get("input") or {}).get("sha256")),
            ("calibration", _Raw(f"{_text(cal.get('id'))} ({_text(cal.get('created_at'))}, engines {_text(cal.get('engine_ids'))})")
             if cal else "none: uncalibrated defaults")]
    params = escape(strict_json.dumps(manifest.get("params", {}), indent=1))
    return _kv_table(rows) + f"<details><summary>Stage parameters</summary><pre>{params}</pre></details>"


def _engine(recording: dict):
    """The recording's engine geometry (None if its metadata does not describe one)."""
    from resotherm.stages.physics.geometry import EngineGeometry

    try:
        return EngineGeometry.from_metadata((recording.get("metadata") or {}).get("engine") or {})
    except ValueError:
        return None


def uncalibrated_banner(summary: dict) -> str:
    """The notice above the figures when the resonance or the thermal model ran uncalibrated ("" when both are calibrated)."""
    missing = [part for part, key in (("the resonance (k_b 1.8412)", "calibrated"), ("the thermal model", "thermal_calibrated"))
               if not summary.get(key)]
    if not missing:
        return ""
    return ('<p id="uncalibrated" class="banner">UNCALIBRATED: ' + escape(" and ".join(missing))
            + " ran with default constants, so the errors below are not the method's: calibrate the engine "
              "(resotherm calibrate, then resotherm run --calibration).</p>")


# the output files the page reads only by height, columns, select and slice (``resotherm.stages.registry.SlicedTable``):
# the runner gives a spilled one as it is, read where a figure needs it, not mapped whole (blocks.parquet: with
# --rrd full every cycle's trace)
SLICED_OUTPUTS = frozenset({"blocks.parquet"})


def render_report(outputs: dict[str, Any], manifest: dict, plotly_src: str = "../" + fg.PLOTLY_JS) -> str:
    """The page for one recording from its output files' values (by file name) and its manifest; its figures are
    drawn by the results folder's Plotly (``plotly_src``, relative to the page: ``RESULTS/<stem>/report.html``)."""
    empty = pl.DataFrame()
    cycles = outputs.get("cycles.parquet", empty)
    temps = outputs.get("temperatures.parquet", empty)
    points = outputs.get("points.parquet", empty)
    blocks = outputs.get("blocks.parquet", empty)
    summary = outputs.get("summary.json", {}) or {}
    recording = outputs.get("recording.json", {}) or {}
    meta = recording.get("metadata") or {}
    engine = _engine(recording)
    test = meta.get("test") or {}
    name = summary.get("recording") or manifest.get("stem") or "recording"
    calibrated = "calibrated" if summary.get("calibrated") else "uncalibrated resonance"
    calibrated += {"lab": " (k_b against the laboratory air and fuel meters)",  # which reference the calibration used
                   "hot_film": " (k_b against the hot film + lambda only: a 5 % reference)"}.get(
        summary.get("calibration_reference"), "")
    thermal = "calibrated" if summary.get("thermal_calibrated") else "uncalibrated thermal model"
    head = _kv_table([("test", _Raw(f"{_text(test.get('test_id'))} ({_text(test.get('test_type'))}, "
                                    f"EGR {_text(test.get('egr_mode'))})")),
                      ("cell / engine", _Raw(f"{_text(test.get('cell_id'))} / {_text(test.get('engine_id'))}")),
                      ("started at", test.get("started_at")), ("state", f"{calibrated}; {thermal}"),
                      ("turbine-inlet probe", (summary.get("probe") or {}).get("installation")),
                      ("mean |error| model / LUT (steady, %)", f"{_num(summary.get('mean_abs_err_model_pct'))} / "
                                                               f"{_num(summary.get('mean_abs_err_lut_pct'))}"),
                      ("MAE of the probe model against the thermocouple (K)", _num(summary.get("mae_model_K")))])
    body = [f"<h1>resotherm report: {escape(str(name))}</h1>", uncalibrated_banner(summary), head,
            "<h2>Pressure, in-cylinder temperature and the eq. 3 fit</h2>",
            '<div class="figs">' + "".join(figure_pressure(blocks, cycles, engine)) + "</div>",
            "<h2>Resonance</h2>", '<div class="figs">' + figure_spectrogram(blocks, cycles) + "</div>",
            "<h2>Trapped mass and quality</h2>", '<div class="figs">' + "".join(figure_mass(cycles)) + "</div>",
            "<h2>Steady points: Table 3</h2>", table3(summary),
            ('<div class="figs">' + figure_parity(points) + figure_histograms(points) + "</div>" if points.height else ""),
            points_table(points),
            "<h2>Turbine-inlet temperature over time</h2>", figure_turbine(temps), criteria_table(summary),
            "<h2>Data quality</h2>", quality_section(summary, recording),
            "<h2>Provenance</h2>", provenance_section(manifest)]
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>resotherm: {escape(str(name))}</title><style>{CSS}</style>{fg.script_tag(plotly_src)}</head><body>" + "".join(body) + "</body></html>")


def _calibration_state(s: dict) -> str:
    if not s:
        return "-"
    return {(True, True): "calibrated", (True, False): "resonance only", (False, True): "thermal only",
            (False, False): "uncalibrated"}[(bool(s.get("calibrated")), bool(s.get("thermal_calibrated")))]


PROBLEM_WORDS = {"truncated": "truncated", "corrupt": "corrupt records", "crc": "CRC errors", "can-gap": "CAN gaps",
                 "cycle-gap": "missing cycles", "clock-step": "clock steps", "time-backwards": "time backwards",
                 "schema": "unreadable channel", "unknown-id": "unknown CAN ids", "alive-counter": "alive-counter breaks"}


def recording_problems(batch_row: dict, summary: dict | None, recording: dict | None) -> list[tuple[str, str]]:
    """What is wrong with one recording of a batch, as (css class, text) pairs: the failure and its reason, the ingest
    problems by kind (truncated, CAN gaps, ...), and the calibration state; empty when nothing is."""
    out: list[tuple[str, str]] = []
    if batch_row.get("status") == "failed":
        out.append(("bad", f"failed: {batch_row.get('reason') or 'see error.txt'}"))
    kinds: dict[str, int] = {}
    for p in (recording or {}).get("problems") or []:
        kind = str(p.get("kind", "problem")) if isinstance(p, dict) else "problem"
        kinds[kind] = kinds.get(kind, 0) + 1
    s = summary or {}
    gaps = s.get("can_gaps")
    if isinstance(gaps, (int, float)) and gaps > 0 and "can-gap" not in kinds:
        out.append(("bad", f"CAN gaps: {gaps:g} frames"))
    for kind, n in sorted(kinds.items(), key=lambda kv: (kv[0] != "truncated", kv[0])):
        word = PROBLEM_WORDS.get(kind, kind.replace("-", " "))
        if kind == "can-gap" and isinstance(gaps, (int, float)):
            word += f" ({gaps:g} frames)"
        out.append(("bad", word if n == 1 else f"{word} ({n})"))
    tc = (s.get("thermocouple") or {}).get("status")
    if tc in ("drift", "failed"):
        out.append(("bad", f"thermocouple {tc}"))
    if s:
        state = _calibration_state(s)
        if state != "calibrated":
            out.append(("warn", state))
    return out


def render_index(batch: dict, summaries: dict[str, dict], recordings: dict[str, dict] | None = None,
                 reports: set[str] | None = None, trends: bool = True) -> str:
    """``RESULTS/index.html``: every recording of the batch with its status, its problems (failed, truncated, CAN gaps,
    uncalibrated, ...), key figures and a link to its report (``reports``: the stems that have one; None: every stem
    with a summary), and a link to ``trends.html``."""
    recordings = recordings or {}
    rows = ""
    for r in batch.get("recordings", []):
        stem = str(r.get("stem", ""))
        s = summaries.get(stem) or {}
        status = str(r.get("status", ""))
        has_report = stem in reports if reports is not None else bool(s)
        link = f'<a href="{escape(stem, quote=True)}/report.html">{escape(stem)}</a>' if has_report else escape(stem)
        problems = recording_problems(r, s, recordings.get(stem))
        ptext = "; ".join(f'<span class="{c}">{escape(t)}</span>' for c, t in problems) or '<span class="ok">none</span>'
        cls = "bad" if status == "failed" else "ok"
        rows += (f'<tr><td class="l">{link}</td><td class="l {cls}">{escape(status)}</td><td class="l problems">{ptext}</td>'
                 f"<td>{_num(s.get('cycles'), 'd') if s.get('cycles') is not None else '-'}</td>"
                 f"<td>{_num(s.get('valid_share'), '.3f')}</td><td>{_num(s.get('mean_abs_err_model_pct'))}</td>"
                 f"<td>{_num(s.get('mean_abs_err_lut_pct'))}</td><td>{_num(s.get('mae_model_K'))}</td>"
                 f"<td class=\"l\">{_text((s.get('thermocouple') or {}).get('status'))}</td>"
                 f"<td class=\"l\">{_calibration_state(s)}</td></tr>")
    head = ("<tr><th class=\"l\">recording</th><th class=\"l\">status</th><th class=\"l\">problems</th><th>cycles</th>"
            "<th>valid share</th><th>model |err| %</th><th>LUT |err| %</th><th>MAE K</th><th class=\"l\">thermocouple</th>"
            "<th class=\"l\">calibration</th></tr>")
    counts = batch.get("counts") or {}
    count_text = ", ".join(f"{_text(n)} {escape(str(k))}" for k, n in counts.items()) or "-"
    n = len(batch.get("recordings", []))
    nav = '<p><a id="trends-link" href="trends.html">Trends across nights</a></p>' if trends else ""
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>resotherm results</title>"
            f"<style>{CSS}</style></head><body><h1>resotherm results</h1>{nav}"
            f"<p>{plural(n, 'recording')}, batch started {_text(batch.get('started_at'))}: {count_text}</p>"
            f"<table id=\"recordings\">{head}{rows}</table></body></html>")
