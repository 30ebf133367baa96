"""What engineers open: traces.rrd read back with Rerun's own reader, report.html drawn in headless Chromium,
the batch index, and hostile strings escaped."""

import json
import os
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from resotherm.reports.html_report import render_index, render_report
from resotherm.cli import app
from resotherm.stages.cycle_table import CONTRACT_COLUMNS

SAMPLE = "recordings/samples/steady-2pt.mcap"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("reports")
    r = CliRunner().invoke(app, ["run", "--out", str(out / "res"), "--no-cache", "--quiet"])
    assert r.exit_code == 0, r.output
    return out / "res"


def rrd_rows(path: Path) -> tuple[Counter, dict, list]:
    import rerun.chunk as rc

    reader = rc.RrdReader(str(path))
    rows, first = Counter(), {}
    for chunk in reader.stream():
        if chunk.is_static:  # the series' styles
            continue
        rows[chunk.entity_path] += chunk.num_rows
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names and chunk.entity_path not in first:
            times = batch.column("time").cast("int64").to_pylist() if "time" in batch.schema.names else None  # ns
            first[chunk.entity_path] = (times, [v[0] for v in batch.column("Scalars:scalars").to_pylist()])
    return rows, first, reader.blueprints()


def test_rrd_holds_the_per_cycle_and_engine_traces(results):
    rows, first, blueprints = rrd_rows(results / "steady-2pt" / "traces.rrd")
    cycles = pl.read_parquet(results / "steady-2pt" / "cycles.parquet")
    for c in range(1, 5):
        mine = cycles.filter(pl.col("cylinder") == c)
        assert rows[f"/cylinders/{c}/mass/filtered"] == mine["mass_kg"].is_finite().sum()
        # an outlier is drawn at its raw mass: one whose line was read (a cycle no family member fits has none)
        assert rows[f"/cylinders/{c}/mass/outliers"] == (mine["outlier"] & mine["mass_raw_kg"].is_finite()).sum()
        assert rows[f"/cylinders/{c}/pressure/raw"] >= 1 and rows[f"/cylinders/{c}/spectrogram"] >= 1
    temps = pl.read_parquet(results / "steady-2pt" / "temperatures.parquet")
    assert rows["/engine/t_turbine/measured"] == temps["t_turbine_measured_K"].is_finite().sum()
    assert rows["/engine/windows"] == 2 * 2  # two windows, start and end
    # a value: cylinder 1's filtered mass, in time order, equals cycles.parquet's
    times, values = first["/cylinders/1/mass/filtered"]
    mine = cycles.filter((pl.col("cylinder") == 1) & pl.col("mass_kg").is_finite()).sort("t_s")
    got = np.array(values)[np.argsort(times, kind="stable")]
    np.testing.assert_allclose(got, mine["mass_kg"].to_numpy()[: got.size], rtol=1e-12)
    assert len(blueprints) == 1  # the default layout travels with the data


def test_kept_blocks_in_chunks_are_the_join_of_the_whole(tmp_path):
    """write_rrd takes the kept blocks a chunk at a time (--rrd full keeps every cycle's trace): the chunks, put
    together, are the join of the whole tables: a block without its cycle dropped, one without resonance's slices
    with nulls, in the blocks' order, across chunk boundaries."""
    from resotherm.reports.rerun_traces import _kept_blocks

    n = 23
    rng = np.random.default_rng(5)
    blocks = pl.DataFrame({"cylinder": np.arange(n) % 3 + 1, "log_time_ns": np.arange(n) * 1000,
                           "samples_bar": rng.normal(size=(n, 4)).astype(np.float32), "spec_bins": np.zeros(n, np.int64)})
    cycles = pl.DataFrame({"cylinder": np.arange(n) % 3 + 1, "log_time_ns": np.arange(n) * 1000, "cycle": np.arange(n) // 3,
                           "t_s": np.arange(n) * 1e-6, "offset_bar": rng.normal(size=n), "mass_kg": rng.normal(size=n),
                           "k1": rng.normal(size=n), "k2": rng.normal(size=n), "R_J_per_kg_K": np.full(n, 287.0),
                           "quality": rng.random(n)}).filter(pl.col("log_time_ns") != 4000).reverse()
    resonance = pl.DataFrame({"cylinder": np.arange(n) % 3 + 1, "log_time_ns": np.arange(n) * 1000,
                              "f_slices_Hz": rng.normal(size=(n, 2)), "theta_slices_deg": rng.normal(size=(n, 2)),
                              "line_Hz": rng.normal(size=n)}).filter(pl.col("log_time_ns") != 9000)
    key = ["cylinder", "log_time_ns"]
    whole = (blocks.join(cycles.select(*key, "cycle", "t_s", "offset_bar", "mass_kg", "k1", "k2", "R_J_per_kg_K"), on=key,
                         how="inner", maintain_order="left")
             .join(resonance.select(*key, "f_slices_Hz", "theta_slices_deg"), on=key, how="left", maintain_order="left"))
    spilled = pl.concat([blocks.slice(i, 4) for i in range(0, n, 4)], rechunk=False)  # a spill: one chunk a batch
    assert spilled.n_chunks() > 1
    has_cycle = np.isin(blocks["log_time_ns"].to_numpy(), cycles["log_time_ns"].to_numpy())
    for rows in (1, 5, 22, 1000):
        parts = list(_kept_blocks(spilled, cycles, resonance, rows))
        # one chunk per `rows` blocks, but none for a chunk whose blocks all lack their cycle
        assert len(parts) == sum(has_cycle[i:i + rows].any() for i in range(0, n, rows))
        assert max(p.height for p in parts) <= rows
        got = pl.concat(parts)
        assert got.columns == whole.columns and got.equals(whole), rows
    assert got.filter(pl.col("log_time_ns") == 9000)["f_slices_Hz"].null_count() == 1
    # without resonance's table: the same blocks and cycles, no slice columns
    alone = pl.concat(list(_kept_blocks(spilled, cycles, resonance.clear(), 5)))
    assert alone.equals(whole.drop("f_slices_Hz", "theta_slices_deg"))
    with pytest.raises(pl.exceptions.ComputeError):  # a cycle key twice: refused, not paired with the wrong row
        next(_kept_blocks(spilled, pl.concat([cycles, cycles.head(1)]), resonance, 5))


def test_rrd_modes_none_and_full(tmp_path, monkeypatch):
    import resotherm.reports.rerun_traces as rerun_traces

    monkeypatch.setattr(rerun_traces, "BLOCK_ROWS", 7)  # several chunks, a short last one: every block still sent once
    runner = CliRunner()
    r = runner.invoke(app, ["run", SAMPLE, "--out", str(tmp_path / "none"), "--no-cache", "--quiet", "--rrd", "none"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "none" / "steady-2pt" / "traces.rrd").exists()
    assert (tmp_path / "none" / "steady-2pt" / "report.html").exists()
    r = runner.invoke(app, ["run", SAMPLE, "--out", str(tmp_path / "full"), "--no-cache", "--quiet", "--rrd", "full"])
    assert r.exit_code == 0, r.output
    rows, _, _ = rrd_rows(tmp_path / "full" / "steady-2pt" / "traces.rrd")
    cycles = pl.read_parquet(tmp_path / "full" / "steady-2pt" / "cycles.parquet")
    assert rows["/cylinders/1/pressure/raw"] == cycles.filter(pl.col("cylinder") == 1).height  # every block
    # a strip's points: the block's crank angles and its raw pressure (drawn as -p), in float32
    import rerun.chunk as rc

    blocks = pl.read_parquet(tmp_path / "full" / "steady-2pt" / "blocks.parquet").filter(pl.col("cylinder") == 1)
    mine = cycles.filter(pl.col("cylinder") == 1).select("log_time_ns", "cycle")
    by_cycle = dict(zip(mine["cycle"], blocks.join(mine, on="log_time_ns")["samples_bar"].to_numpy()))
    spectra = dict(zip(mine["cycle"], blocks.join(mine, on="log_time_ns")["spectrogram"].to_numpy()))
    checked = tensors = 0
    for chunk in rc.RrdReader(str(tmp_path / "full" / "steady-2pt" / "traces.rrd")).stream():
        if chunk.entity_path == "/cylinders/1/spectrogram" and not chunk.is_static:  # frequency x slice, highest on top
            batch = chunk.to_record_batch()
            for cycle, (tensor,) in zip(batch.column("engine_cycle").to_pylist(), batch.column("Tensor:data").to_pylist()):
                bins = int(blocks["spec_bins"][0])
                assert tensor["shape"] == [bins, spectra[cycle].size // bins] and tensor["names"][1] == "slice"
                want = np.asarray(spectra[cycle], dtype=np.float32).reshape(bins, -1)[::-1]
                np.testing.assert_array_equal(np.array(tensor["buffer"], dtype=np.float32), want.reshape(-1))
                tensors += 1
        if chunk.entity_path != "/cylinders/1/pressure/raw" or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for cycle, strips in zip(batch.column("engine_cycle").to_pylist(), batch.column("LineStrips2D:strips").to_pylist()):
            xy = np.array(strips[0], dtype=np.float32)
            p = by_cycle[cycle]
            assert xy.shape == (p.size, 2)
            np.testing.assert_array_equal(xy[:, 1], (-p.astype(np.float64)).astype(np.float32))
            theta = blocks["theta0_deg"][0] + blocks["resolution_deg"][0] * np.arange(p.size)
            np.testing.assert_array_equal(xy[:, 0], theta.astype(np.float32))
            checked += 1
    assert checked == tensors == len(by_cycle)
    r = runner.invoke(app, ["run", SAMPLE, "--out", str(tmp_path / "bad"), "--no-cache", "--quiet", "--rrd", "some"])
    assert r.exit_code == 2 and "--rrd" in r.output


REQUIRE_BROWSER = os.environ.get("RESOTHERM_REQUIRE_BROWSER") == "1"  # set by .ci/run where apt can install chromium


@pytest.mark.skipif(CHROMIUM is None and not REQUIRE_BROWSER,
                    reason="Debian's chromium is not installed here (.ci/run installs it where apt can)")
def test_report_renders_in_headless_chromium(results, tmp_path):
    """Every page loads with no console error and nothing fetched from the network; every Plotly figure renders, full
    width, with its traces; a zoom (a mouse drag) on the turbine-inlet figure changes its axis range; the index's links
    resolve and the reports refer to the folder's one plotly.min.js."""
    assert CHROMIUM is not None, "RESOTHERM_REQUIRE_BROWSER=1 but Debian's chromium is not installed"
    from playwright.sync_api import sync_playwright

    page_file = results / "steady-2pt" / "report.html"
    points = pl.read_parquet(results / "steady-2pt" / "points.parquet")
    assert (results / "plotly.min.js").is_file() and not list(results.glob("*/plotly.min.js"))  # once per folder
    assert 'src="../plotly.min.js"' in page_file.read_text()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 1300, "height": 900})
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"failed: {r.url}"))
            page.on("request", lambda r: errors.append(f"network: {r.url}") if not r.url.startswith("file:") else None)

            def figures_render(ids: set[str]) -> None:
                page.wait_for_function("() => window.Plotly && [...document.querySelectorAll('.js-plotly-plot')]"
                                       ".every(g => g._fullLayout)")
                drawn = page.evaluate("() => Object.fromEntries([...document.querySelectorAll('.js-plotly-plot')].map(g => "
                                      "[g.id, [g._fullData.length, g.querySelectorAll('.main-svg').length, "
                                      "g.getBoundingClientRect().width, g.getBoundingClientRect().height]]))")
                assert ids <= set(drawn), (ids, drawn)
                for fig, (traces, svgs, width, height) in drawn.items():
                    assert traces >= 1 and svgs >= 1, (fig, drawn[fig])
                    assert width > 1000 and height > 250, (fig, drawn[fig])  # full width of a 1300 px page

            page.goto(page_file.as_uri())
            figures_render({"fig-pressure", "fig-tcyl", "fig-spectrogram", "fig-mass", "fig-quality", "fig-parity",
                            "fig-histogram", "fig-turbine"})
            assert errors == []
            assert page.evaluate("() => document.getElementById('fig-spectrogram')._fullData[0].showscale") is True
            # a zoom: drag across the turbine-inlet figure's plot area
            before = page.evaluate("() => document.getElementById('fig-turbine')._fullLayout.xaxis.range.slice()")
            drag = page.locator("#fig-turbine .nsewdrag").first
            drag.scroll_into_view_if_needed()
            box = drag.bounding_box()  # in the viewport, now that the figure is in it
            y = box["y"] + box["height"] / 2
            page.mouse.move(box["x"] + box["width"] * 0.3, y)
            page.mouse.down()
            page.mouse.move(box["x"] + box["width"] * 0.5, y + 5, steps=8)
            page.mouse.move(box["x"] + box["width"] * 0.6, y + 10, steps=8)
            page.mouse.up()
            page.wait_for_timeout(300)
            after = page.evaluate("() => document.getElementById('fig-turbine')._fullLayout.xaxis.range.slice()")
            assert after != before and after[1] - after[0] < 0.6 * (before[1] - before[0]), (before, after)
            t3 = page.locator("#table3 tr").nth(1).locator("td").all_inner_texts()
            assert float(t3[-1]) == pytest.approx(points["err_model_pct"].abs().mean(), abs=0.005)  # Table 3's 'all'
            page.locator("#points").evaluate("e => e.closest('details').open = true")
            cells = page.locator("#points tr").nth(1).locator("td").all_inner_texts()
            assert cells[0] == points["point_id"][0]
            assert float(cells[5]) == pytest.approx(points["measured_K"][0], abs=0.005)
            page.screenshot(path=str(tmp_path / "report.png"), full_page=True)  # kept out of git: the test's temp folder
            page.goto((results / "wltp-tipout" / "report.html").as_uri())
            figures_render({"fig-turbine", "fig-mass", "fig-spectrogram"})
            index = results / "index.html"
            page.goto(index.as_uri())
            assert page.locator("#recordings a").count() == 2
            hrefs = page.eval_on_selector_all("a[href]", "els => els.map(a => a.getAttribute('href'))")
            assert "trends.html" in hrefs
            for href in hrefs:  # every link resolves to a file of the results folder
                assert (results / href).is_file(), href
            page.screenshot(path=str(tmp_path / "index.png"), full_page=True)
            page.goto((results / "trends.html").as_uri())
            figures_render({f"trend-{i}" for i in range(6)})
            for href in page.eval_on_selector_all("a[href]", "els => els.map(a => a.getAttribute('href'))"):
                assert (results / href).is_file(), href
            assert errors == []
            for shot in ("report.png", "index.png"):
                assert (tmp_path / shot).stat().st_size > 10_000  # a drawn page, not a blank one
        finally:
            browser.close()


def test_report_and_index_escape_what_comes_from_the_recording(results):
    hostile = '<script>alert("x")</script>'
    outputs = {
        "summary.json": json.loads((results / "steady-2pt" / "summary.json").read_text()) | {"recording": hostile},
        "recording.json": {"metadata": {"test": {"test_id": hostile, "cell_id": '"><img src=x onerror=alert(1)>'},
                                        "engine": {"cylinders": "4"}}, "problems": [{"what": hostile}]},
        "points.parquet": pl.read_parquet(results / "steady-2pt" / "points.parquet").with_columns(
            pl.lit("../../etc/passwd<b>").alias("point_id")),
        "cycles.parquet": pl.read_parquet(results / "steady-2pt" / "cycles.parquet"),
        "temperatures.parquet": pl.read_parquet(results / "steady-2pt" / "temperatures.parquet"),
        "blocks.parquet": pl.read_parquet(results / "steady-2pt" / "blocks.parquet"),
    }
    page = render_report(outputs, {"tool_version": hostile, "params": {"x": hostile}})
    assert hostile not in page and "<img" not in page and "<b>" not in page and "<script>alert" not in page
    assert "&lt;script&gt;" in page and "../../etc/passwd&lt;b&gt;" in page
    index = render_index({"recordings": [{"stem": '"><script>x</script>', "status": "failed", "reason": hostile}]}, {})
    assert "<script" not in index


def test_a_report_failure_keeps_the_results(tmp_path, monkeypatch):
    """A bug in the report writer costs the report, not the night's tables; the manifest says why."""
    import resotherm.reports.html_report

    def broken(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(resotherm.reports.html_report, "render_report", broken)
    r = CliRunner().invoke(app, ["run", SAMPLE, "--out", str(tmp_path), "--no-cache", "--quiet"])
    assert r.exit_code == 0, r.output
    manifest = json.loads((tmp_path / "steady-2pt" / "manifest.json").read_text())
    assert manifest["report_error"] == "RuntimeError: boom"
    assert (tmp_path / "steady-2pt" / "cycles.parquet").exists() and not (tmp_path / "steady-2pt" / "report.html").exists()


def test_mdf4_export_reads_back_with_asammdf(tmp_path):
    from asammdf import MDF

    r = CliRunner().invoke(app, ["run", SAMPLE, "--out", str(tmp_path), "--no-cache", "--quiet", "--rrd", "none", "--export", "mdf4"])
    assert r.exit_code == 0, r.output
    folder = tmp_path / "steady-2pt"
    mdf = MDF(str(folder / "results.mf4"))
    cycles = pl.read_parquet(folder / "cycles.parquet").filter(pl.col("cylinder") == 2).sort("t_s")
    mass = mdf.get("mass_kg_cyl2")
    assert mass.unit == "kg"
    np.testing.assert_array_equal(mass.samples, cycles["mass_kg"].fill_null(np.nan).to_numpy())
    np.testing.assert_array_equal(mass.timestamps, cycles["t_s"].to_numpy())
    temps = pl.read_parquet(folder / "temperatures.parquet")
    model = mdf.get("t_turbine_model_K")
    assert model.unit == "K"
    np.testing.assert_array_equal(model.samples, temps["t_turbine_model_K"].to_numpy())
    assert {f"imep_bar_cyl{c}" for c in range(1, 5)} <= set(mdf.channels_db)
    # every numeric interface column of cycles.parquet (the contract 1.1 ones too), no string column
    numeric = [c for c, t in cycles.schema.items() if c in CONTRACT_COLUMNS and (t.is_numeric() or t == pl.Boolean)]
    assert {f"{c}_cyl2" for c in numeric} - {"cylinder_cyl2", "t_s_cyl2"} <= set(mdf.channels_db)
    assert {"mass_bracket_lo_kg_cyl2", "mass_ref_kg_cyl2", "egr_fraction_cyl2"} <= set(mdf.channels_db)
    assert not {"mode_cyl2", "invalid_reason_cyl2"} & set(mdf.channels_db)
    mdf.close()
    r = CliRunner().invoke(app, ["run", SAMPLE, "--out", str(tmp_path / "x"), "--no-cache", "--quiet", "--export", "csv3"])
    assert r.exit_code == 2 and "--export" in r.output


def test_the_figures_dicts_are_what_plotly_py_would_write():
    """The report's figures are plain dicts (reports/figures.py), not plotly.py's validated objects: the same
    figure built both ways gives the same data and layout (plotly.py's template "none" is plotly.js's default),
    typed arrays included, and the named colour scale the same stops."""
    import plotly.graph_objects as go

    from resotherm.reports import figures as fg

    rng = np.random.default_rng(3)
    x, y = rng.normal(size=1500), rng.normal(size=1500)
    ours = fg.figure("title", "x (s)", "y (K)", height=400, hovermode="x unified")
    ours.add_trace(fg.scatter(x[:20], y[:20], "points", "markers", "#123456", size=4, symbol="diamond"))
    ours.add_trace(fg.scatter(x, y, "line", color="#654321", dash="dash", showlegend=False))
    ours.update_xaxes(range=[0.0, 1.0])
    ours.update_yaxes(range=[0.0, 1.0], scaleanchor="x", scaleratio=1)
    ours.update_layout(legend={"y": -0.3}, showlegend=True)
    theirs = go.Figure([go.Scatter(x=fg._arr(x[:20]), y=fg._arr(y[:20]), name="points", mode="markers",
                                   marker={"color": "#123456", "size": 4, "opacity": 1.0, "symbol": "diamond"}),
                        go.Scattergl(x=fg._arr(x), y=fg._arr(y), name="line", mode="lines", showlegend=False,
                                     line={"color": "#654321", "dash": "dash", "width": 1.6})])
    theirs.update_layout(template="none", **{k: v for k, v in ours.layout.items() if k not in ("xaxis", "yaxis", "legend")},
                         legend={"orientation": "h", "y": -0.3})
    theirs.update_xaxes(**ours.layout["xaxis"])
    theirs.update_yaxes(**ours.layout["yaxis"])
    want = theirs.to_dict()
    want["layout"].pop("template")
    got = ours.to_dict()
    assert got["data"] == want["data"]
    assert got["layout"] == want["layout"]
    assert fg.colorscale("Viridis") == [list(s) for s in go.Heatmap(colorscale="Viridis").colorscale]
