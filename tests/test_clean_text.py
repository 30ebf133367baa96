"""Clean text everywhere: every JSON output parses with a strict parser (no NaN, no Infinity), and no page shows a
Python repr (``{'``, ``None``, ``nan``, ``True`` / ``False``) or a raw nanosecond time.

One batch, kept small: the bundled samples, an all-motored recording (every cycle a misfire: no resonance mass, no
estimate) and a few files of the bad-input corpus (tests/test_bad_input.py's builders: empty, cut, CRC flipped,
NaN and infinite samples, a payload that is not protobuf, a DBC that does not parse, metadata missing a key).
"""

import html
import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from resotherm.reports.html_report import render_index, recording_problems
from resotherm.reports.strict_json import clean, dumps, loads_strict
from resotherm.cli import app
from test_bad_input import ENGINE, SAMPLE, factory, record_boundaries

ROOT = Path(__file__).resolve().parents[1]
REPR = [(re.compile(r"\{'|\['|\{&#x27;|\[&#x27;|\{&#39;"), "a dict or list repr"),
        (re.compile(r"\bNone\b"), "None"), (re.compile(r"\b(?:nan|inf|Infinity)\b|\bNaN\b(?! or infinite)"), "nan / inf"),  # the words, not a value
        (re.compile(r"\b(?:True|False)\b"), "True / False"),
        (re.compile(r"(?<![\d.])1[5-9]\d{17}(?!\d)"), "a raw nanosecond time")]


def reprs(text: str) -> list[str]:
    """The Python reprs in a page's visible text and attributes (tags, styles and scripts aside)."""
    body = re.sub(r"<style.*?</style>|<script.*?</script>", " ", text, flags=re.S)
    visible = html.unescape(re.sub(r"<[^>]+>", " ", body))
    found = []
    for pattern, what in REPR:
        for where in (body, visible):
            m = pattern.search(where)
            if m:
                found.append(f"{what}: ...{where[max(0, m.start() - 60): m.end() + 40]}...")
                break
    return found


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    inc = d / "incoming"
    inc.mkdir()
    runner = CliRunner()
    r = runner.invoke(app, ["simulate", "--test", "free", "--fault", "misfire=1", "--duration-s", "1.5",
                            "--out", str(inc / "motored.mcap"), "--quiet"])
    assert r.exit_code == 0, r.output
    for extra in inc.glob("motored.truth*"):
        extra.unlink()
    small = factory(d / "small.mcap").read_bytes()
    big = SAMPLE.read_bytes()
    chunks = [o for o in record_boundaries(big) if big[o] == 0x06]
    crc_at = chunks[len(chunks) // 2] + 9 + 24
    cases = {
        "empty": b"",
        "cut": big[: len(big) * 2 // 3],
        "cut-record": small[: record_boundaries(small)[-2]],
        "crc-flipped": big[:crc_at] + bytes([big[crc_at] ^ 0xFF]) + big[crc_at + 1:],
        "non-finite-samples": factory(d / "g.mcap", samples=lambda i: np.where(np.arange(7200) % 997 == 0,
                                                                        np.nan if i % 2 else np.inf, 1.0 + np.zeros(7200))
                               ).read_bytes(),
        "payload-not-protobuf": factory(d / "b.mcap", payload=b"\xff\xff\xff\x0fnot protobuf").read_bytes(),
        "dbc-not-parsing": factory(d / "h.mcap", dbc=b"BO_ this is ( not a DBC", can=True).read_bytes(),
        "metadata-missing-key": factory(d / "e.mcap", engine={k: v for k, v in ENGINE.items() if k != "bore_mm"}).read_bytes(),
    }
    for name, blob in cases.items():
        (inc / f"{name}.mcap").write_bytes(blob)
    out = d / "R"
    r = runner.invoke(app, ["run", str(ROOT / "recordings" / "samples"), str(inc), "--out", str(out), "--no-cache",
                            "--rrd", "none"])
    assert r.exit_code == 1, r.output  # the bad files fail alone
    return out, r


def test_every_json_output_is_strict_json(batch):
    out, _ = batch
    files = sorted(p for p in out.rglob("*.json") if ".locks" not in p.parts)
    names = {p.name for p in files}
    assert {"batch.json", "summary.json", "manifest.json", "recording.json"} <= names, names
    for path in files:
        loads_strict(path.read_text())  # raises on NaN / Infinity
    motored = json.loads((out / "motored" / "summary.json").read_text())
    assert motored["mass_kg_median"] is None and motored["cycles"] > 0  # no cycle has a mass: null, not NaN


def test_no_page_shows_a_python_repr(batch):
    out, _ = batch
    pages = sorted(out.rglob("*.html"))
    assert {"index.html", "trends.html", "report.html"} <= {p.name for p in pages}
    assert len([p for p in pages if p.name == "report.html"]) >= 3  # two samples and the motored one at least
    bad = {str(p.relative_to(out)): reprs(p.read_text()) for p in pages}
    assert not any(bad.values()), {k: v for k, v in bad.items() if v}


def test_console_lines_hold_no_python_repr(batch):
    """The tool's own lines (Python warnings that numpy raises inside a stage are another matter: pytest captures them
    here, and the command line is to keep them off the console)."""
    _, r = batch
    lines = (r.stdout + r.stderr).splitlines()
    warned = {i for i, line in enumerate(lines) if re.search(r"\.py:\d+: \w*Warning: ", line)}
    for i, line in enumerate(lines):
        if i in warned or i - 1 in warned:  # a warning and the source line Python prints under it
            continue
        assert not reprs(line), line


def test_a_recording_with_a_thermocouple_is_not_reported_without_one(batch):
    out, _ = batch
    summary = json.loads((out / "motored" / "summary.json").read_text())
    assert summary["thermocouple"]["status"] != "absent"
    page = (out / "motored" / "report.html").read_text()
    assert "No turbine-inlet thermocouple" not in page
    assert "thermocouple is recorded" in page


def test_the_index_links_trends_and_reports_and_lists_problems(batch):
    out, _ = batch
    page = (out / "index.html").read_text()
    assert 'href="trends.html"' in page
    batch_json = json.loads((out / "batch.json").read_text())
    n = len(batch_json["recordings"])
    assert f"{n} recordings" in page and "{" not in re.sub(r"<style.*?</style>", "", page, flags=re.S)
    for rec in batch_json["recordings"]:
        stem = rec["stem"]
        link = f'href="{stem}/report.html"'
        assert (link in page) == (out / stem / "report.html").is_file(), stem
    rows = {m.group(1): m.group(2) for m in re.finditer(r'<tr><td class="l">(?:<a [^>]*>)?([^<]+)(?:</a>)?</td>(.*?)</tr>', page)}
    assert "failed" in rows["empty"]
    assert "truncated" in rows["cut"], rows["cut"]
    assert "uncalibrated" in rows["steady-2pt"]
    assert "CRC" in rows["crc-flipped"], rows["crc-flipped"]
    trends = (out / "trends.html").read_text()
    assert 'href="index.html"' in trends


def test_strict_helper_turns_non_finite_into_null():
    value = {"a": float("nan"), "b": [np.float64("inf"), np.int64(3), np.bool_(True)], "c": (1.5, -float("inf")),
             "d": np.array([1.0, np.nan]), 4: Path("/x")}
    text = dumps(value)
    assert loads_strict(text) == {"a": None, "b": [None, 3, True], "c": [1.5, None], "d": [1.0, None], "4": "/x"}
    assert clean(float("nan")) is None
    with pytest.raises(ValueError):
        loads_strict('{"a": NaN}')


def test_index_problems_and_counts_read_as_words():
    batch = {"started_at": "2026-03-02T20:00:00+00:00", "counts": {"ok": 1, "cached": 0, "failed": 1},
             "recordings": [{"stem": "a", "status": "ok"}, {"stem": "b", "status": "failed", "reason": "pressure: no data"}]}
    summaries = {"a": {"cycles": 10, "calibrated": False, "thermal_calibrated": False, "can_gaps": 3,
                       "thermocouple": {"status": "drift"}}}
    recordings = {"a": {"problems": [{"kind": "truncated", "detail": "the file ends without a footer"}]}}
    page = render_index(batch, summaries, recordings, {"a"})
    assert "2 recordings" in page and "1 ok, 0 cached, 1 failed" in page and "{'" not in page
    assert [t for _, t in recording_problems(batch["recordings"][0], summaries["a"], recordings["a"])] == [
        "CAN gaps: 3 frames", "truncated", "thermocouple drift", "uncalibrated"]
    assert "failed: pressure: no data" in page
    one = render_index({"recordings": [{"stem": "a", "status": "ok"}]}, {})
    assert "1 recording," in one
