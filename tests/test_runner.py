"""The DAG runner: validation with lines, caching counted in stage executions, isolation, atomicity."""

from __future__ import annotations

import json
import shutil
import textwrap
import threading
import time
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

import toy_stages  # noqa: F401  (registers the toy stages)
from resotherm.recordings import SAMPLES_DIR
from resotherm.cli import app
from resotherm.runner.batch import find_recordings, run_batch
from resotherm.runner.execute import RunOptions, run_recording
from resotherm.runner.outputs import lock, safe_stem
from resotherm.runner.pipeline import PipelineError, load

ROOT = Path(__file__).resolve().parents[1]
STEADY = SAMPLES_DIR / "steady-2pt.mcap"
WLTP = SAMPLES_DIR / "wltp-tipout.mcap"

TOY = """\
version: 1
stages:
  count:
    function: toy_count
    inputs: {batch: recording.pressure}
    params: {threshold_bar: 20.0}
  sum:
    function: toy_sum
    inputs: {counts: count.counts}
    params: {scale: 2.0}
  double:
    function: toy_double
    inputs: {total: sum.total}
  windows:
    function: toy_windows
    inputs: {automation: recording.automation, info: recording.info}
outputs:
  doubled.parquet: double.doubled
  windows.csv: windows.windows
  spare.json: sum.spare
"""


def write(tmp_path, text, name="pipe.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture()
def toy(tmp_path):
    return load(write(tmp_path, TOY))


def opts(tmp_path, **kw) -> RunOptions:
    return RunOptions(cache_root=str(tmp_path / "cache"), **kw)


def test_a_rerun_on_unchanged_inputs_executes_no_stage(toy, tmp_path):
    first = run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    assert first.status == "ok" and sorted(first.executed) == ["count", "double", "sum", "windows"]
    again = run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    assert again.status == "cached" and again.executed == []
    # without the previous outputs the cache still answers: zero executions, every stage from the cache,
    # and the outputs it gives back are the ones computed the first time
    computed = pl.read_parquet(tmp_path / "out" / "steady-2pt" / "doubled.parquet")
    shutil.rmtree(tmp_path / "out")
    third = run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    assert third.status == "ok" and third.executed == [] and sorted(third.from_cache) == ["count", "double", "sum", "windows"]
    assert pl.read_parquet(tmp_path / "out" / "steady-2pt" / "doubled.parquet").equals(computed)
    assert computed.height == 4 and (computed["total"] > 0).all()


def test_one_parameter_change_reruns_exactly_the_dependent_stages(toy, tmp_path):
    run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    changed = run_recording(toy.with_overrides({"sum": {"scale": 3.0}}), STEADY, tmp_path / "out", opts(tmp_path))
    assert sorted(changed.executed) == ["double", "sum"]  # not count (upstream), not windows (independent)
    upstream = run_recording(toy.with_overrides({"count": {"threshold_bar": 5.0}}), STEADY, tmp_path / "out", opts(tmp_path))
    assert sorted(upstream.executed) == ["count", "double", "sum"]
    doubled = pl.read_parquet(tmp_path / "out" / "steady-2pt" / "doubled.parquet")
    assert (doubled["doubled"] == doubled["total"] * 2).all()


def test_force_reruns_every_stage(toy, tmp_path):
    run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    forced = run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path, force=True))
    assert forced.status == "ok" and sorted(forced.executed) == ["count", "double", "sum", "windows"]


def test_the_manifest_records_provenance(toy, tmp_path):
    res = run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path, tool_version="9.9"))
    m = json.loads((tmp_path / "out" / "steady-2pt" / "manifest.json").read_text())
    assert m["status"] == "ok" and m["tool_version"] == "9.9" and m["calibrated"] is False
    assert m["pipeline_hash"] == toy.text_hash and len(m["input"]["sha256"]) == 64
    assert m["stages"]["sum"]["params"] == {"scale": 2.0} and len(m["stages"]["sum"]["cache_key"]) == 64
    assert set(m["files"]) == {"doubled.parquet", "windows.csv", "spare.json", "report.html"}  # every run writes its report
    assert all(m["stages"][n]["wall_s"] >= 0 for n in m["stages"]) and res.timings_s
    assert json.loads((tmp_path / "out" / "steady-2pt" / "spare.json").read_text()) == {"rows": 530}
    assert pl.read_csv(tmp_path / "out" / "steady-2pt" / "windows.csv").height == 2


@pytest.mark.parametrize("text, line, column, words", [
    ("version: 1\nstages:\n  a: [unclosed\n", 4, 1, "YAML"),
    ("version: 1\nstages: {}\nextras: 1\n", 3, 1, "unknown top-level key 'extras'"),
    ("version: 1\nstages:\n  a:\n    function: no_such_stage\n", 4, 15, "unknown function 'no_such_stage'"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n    inputs: {total: nowhere.total}\n", 5, 21,
     "'nowhere.total' is not produced"),
    ("version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.pressure}\n    params:\n"
     "      scale: 1000\n", 7, 14, "less than or equal to 100"),
    ("version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.can}\n    params:\n"
     "      scale: lots\n", 7, 14, "valid number"),
    ("version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.can}\n    params:\n"
     "      colour: red\n", 7, 7, "params.colour: unknown parameter"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n    inputs: {total: s.doubled}\n", 3, 1, "cycle: s -> s"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n    inputs: {total: recording.nothing}\n", 5, 21,
     "unknown recording input 'recording.nothing'"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n  s:\n    function: toy_double\n", 5, 3, "'s' is given twice"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n", 3, 3, "missing input total"),
    ("version: 1\nstages:\n  s: !!python/object:os.system {}\n", 3, 6, "tag"),
    ("version: 1\nbase: &b {function: toy_double}\nstages:\n  s: *b\n", 2, 7, "anchors"),
    ("stages: {}\n", 1, 1, "no 'version'"),
    ("version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.pressure}\n", 5, 22,
     "only cycle stages can take recording.pressure"),
    ("version: 1\nstages:\n  s:\n    function: toy_double\n    inputs: {total: recording.can}\noutputs:\n"
     "  ../escape.parquet: s.doubled\n", 7, 3, "plain file name"),
])
def test_validation_names_the_line_and_column_of_each_mistake(tmp_path, text, line, column, words):
    with pytest.raises(PipelineError) as err:
        load(write(tmp_path, text))
    hits = [i for i in err.value.issues if words in i.message]
    assert hits, [str(i) for i in err.value.issues]
    assert (hits[0].line, hits[0].column) == (line, column), str(hits[0])


def test_validation_reports_every_error_at_once_and_warns_on_unused_outputs(tmp_path):
    text = ("version: 1\nstages:\n  a:\n    function: nope\n  b:\n    function: toy_sum\n    inputs: {counts: recording.can}\n"
            "    params: {scale: -1}\n")
    with pytest.raises(PipelineError) as err:
        load(write(tmp_path, text))
    assert len(err.value.issues) == 2
    ok = load(write(tmp_path, "version: 1\nstages:\n  s:\n    function: toy_sum\n    inputs: {counts: recording.can}\n"))
    assert {w.message for w in ok.warnings} == {"output 's.total' is never used", "output 's.spare' is never used"}


def test_the_real_pipeline_validates_and_the_cli_exits_2_on_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["validate", "--pipeline", str(ROOT / "pipeline.yaml")])
    assert result.exit_code == 0, result.output
    assert "cycle_metrics [cycle]" in result.stdout
    bad = write(tmp_path, "version: 1\nstages:\n  a:\n    function: nope\n")
    result = runner.invoke(app, ["validate", "--pipeline", str(bad)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {bad}:4:15: stage a: unknown function 'nope'")
    result = runner.invoke(app, ["validate", "--pipeline", str(ROOT / "pipeline.yaml"), "--set", "pegging.reference=sideways"])
    assert result.exit_code == 2 and "pegging.reference" in result.stderr


def test_the_real_pipeline_on_the_samples(tmp_path):
    res = CliRunner().invoke(app, ["run", "--pipeline", str(ROOT / "pipeline.yaml"), "--out", str(tmp_path / "r"),
                                   "--cache", str(tmp_path / "c"), "--quiet", "--uncalibrated"])
    assert res.exit_code == 0, res.output
    for stem in ("steady-2pt", "wltp-tipout"):
        table = pl.read_parquet(tmp_path / "r" / stem / "cycles.parquet")
        truth = pl.read_parquet(SAMPLES_DIR / f"{stem}.truth.parquet")
        assert table.height == truth.height
        assert set(table["pegging"]) == {"intake"}
        from resotherm.stages.cycle_table import CONTRACT_COLUMNS

        assert table.columns[: len(CONTRACT_COLUMNS)] == CONTRACT_COLUMNS  # the output interface, in order
        assert not table["calibrated"].any()
        assert (tmp_path / "r" / stem / "windows.parquet").is_file() and (tmp_path / "r" / stem / "recording.json").is_file()
        summary = json.loads((tmp_path / "r" / stem / "summary.json").read_text())
        keys = {"recording", "test_type", "cycles", "valid_share", "outlier_share", "can_gaps", "mean_abs_err_model_pct",
                "max_abs_err_model_pct", "mean_abs_err_lut_pct", "max_abs_err_lut_pct", "mae_model_K", "iae_K_s",
                "ise_K2_s", "correlation"}
        assert keys <= set(summary)  # the output interface's keys, at least
        assert summary["recording"] == stem and summary["cycles"] == truth.height
        assert 0.0 < summary["valid_share"] <= 1.0 and summary["can_gaps"] == 0 and summary["calibrated"] is False
    batch = json.loads((tmp_path / "r" / "batch.json").read_text())
    assert batch["counts"] == {"ok": 2, "cached": 0, "failed": 0}
    # the real pipeline reruns nothing on unchanged inputs; with the outputs gone, the cache answers
    again = CliRunner().invoke(app, ["run", "--pipeline", str(ROOT / "pipeline.yaml"), "--out", str(tmp_path / "r"),
                                     "--cache", str(tmp_path / "c"), "--quiet", "--uncalibrated"])
    assert again.exit_code == 0
    assert json.loads((tmp_path / "r" / "batch.json").read_text())["counts"] == {"ok": 0, "cached": 2, "failed": 0}
    shutil.rmtree(tmp_path / "r")
    CliRunner().invoke(app, ["run", "--pipeline", str(ROOT / "pipeline.yaml"), "--out", str(tmp_path / "r"),
                             "--cache", str(tmp_path / "c"), "--quiet", "--uncalibrated"])
    runs = json.loads((tmp_path / "r" / "batch.json").read_text())["recordings"]
    assert [r["executed"] for r in runs] == [[], []]
    every_stage = sorted(load(ROOT / "pipeline.yaml").without_outputs({"results.mf4"}).stages)  # no --export: no mdf4 stage
    assert [sorted(r["from_cache"]) for r in runs] == [every_stage] * 2


def test_a_bad_recording_fails_alone_with_error_txt_and_exit_1(tmp_path):
    incoming = tmp_path / "incoming"
    incoming.mkdir()
    shutil.copy(STEADY, incoming / "good.mcap")
    (incoming / "sub").mkdir()
    (incoming / "sub" / "broken.mcap").write_bytes(b"\x89MCAP0\r\n\x01garbage")
    res = CliRunner().invoke(app, ["run", str(incoming), "--pipeline", str(ROOT / "pipeline.yaml"), "--out",
                                   str(tmp_path / "r"), "--cache", str(tmp_path / "c")])
    assert res.exit_code == 1
    lines = res.stdout.splitlines()
    assert any(line.startswith("ok ") and "good.mcap" in line for line in lines)
    assert any(line.startswith("failed ") and "broken.mcap" in line for line in lines)
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "broken.mcap" in errors[0]
    assert (tmp_path / "r" / "broken" / "error.txt").is_file()
    assert not list((tmp_path / "r" / "broken").glob("*.parquet"))
    assert (tmp_path / "r" / "good" / "cycles.parquet").is_file()
    batch = json.loads((tmp_path / "r" / "batch.json").read_text())
    assert batch["counts"] == {"ok": 1, "cached": 0, "failed": 1}


def test_a_failure_keeps_the_previous_good_outputs(toy, tmp_path):
    rec = tmp_path / "rec.mcap"
    shutil.copy(STEADY, rec)
    run_recording(toy, rec, tmp_path / "out", opts(tmp_path))
    good = (tmp_path / "out" / "rec" / "doubled.parquet").read_bytes()
    rec.write_bytes(b"not a recording")
    res = run_recording(toy, rec, tmp_path / "out", opts(tmp_path))
    assert res.status == "failed"
    assert (tmp_path / "out" / "rec" / "doubled.parquet").read_bytes() == good
    assert "not an MCAP file" in (tmp_path / "out" / "rec" / "error.txt").read_text()


def test_nightly_runs_process_new_or_changed_recordings_only(toy, tmp_path):
    incoming = tmp_path / "incoming"
    incoming.mkdir()
    shutil.copy(STEADY, incoming / "a.mcap")
    first = run_batch(toy, find_recordings([incoming]), tmp_path / "r", opts(tmp_path))
    assert first["counts"] == {"ok": 1, "cached": 0, "failed": 0}
    shutil.copy(WLTP, incoming / "b.mcap")
    second = run_batch(toy, find_recordings([incoming]), tmp_path / "r", opts(tmp_path))
    assert [r["status"] for r in second["recordings"]] == ["cached", "ok"]


def test_a_second_run_on_the_same_output_waits_or_refuses(toy, tmp_path):
    out = tmp_path / "out"
    with lock(out, safe_stem(STEADY), wait=False):
        busy = run_recording(toy, STEADY, out, opts(tmp_path))
    assert busy.status == "failed" and "is being written by pid" in busy.reason and "--wait" in busy.reason
    results = {}
    holder = threading.Event()

    def hold():
        with lock(out, safe_stem(STEADY), wait=False):
            holder.set()
            time.sleep(0.5)

    t = threading.Thread(target=hold)
    t.start()
    holder.wait()
    results["waited"] = run_recording(toy, STEADY, out, opts(tmp_path, wait=True))
    t.join()
    assert results["waited"].status == "ok"


def test_output_stems_are_sanitised():
    assert safe_stem("/x/../evil<script>.mcap") == "evil_script"
    assert safe_stem("..mcap") == "recording"
    assert safe_stem("a b/c.d.mcap") == "c.d"


def test_a_changed_stage_version_invalidates_up_to_date_outputs(toy, tmp_path):
    import dataclasses

    run_recording(toy, STEADY, tmp_path / "out", opts(tmp_path))
    st = toy.stages["double"]
    bumped = dataclasses.replace(st, spec=dataclasses.replace(st.spec, version="2"))
    changed = dataclasses.replace(toy, stages={**toy.stages, "double": bumped})
    res = run_recording(changed, STEADY, tmp_path / "out", opts(tmp_path))
    assert res.status == "ok" and res.executed == ["double"]  # not "cached": the code changed


def test_a_path_that_does_not_exist_is_a_usage_error_and_writes_nothing(tmp_path):
    from typer.testing import CliRunner

    from resotherm.cli import app

    res = CliRunner().invoke(app, ["run", str(tmp_path / "nonexistent.mcap"), "--out", str(tmp_path / "R"), "--quiet"])
    assert res.exit_code == 2
    assert "nonexistent.mcap: file: no such file or folder" in res.output
    assert not (tmp_path / "R").exists()  # no folder, no error.txt, no catalogue row


def test_trace_blocks_sees_the_resonance_parameters_the_pipeline_runs_with():
    """``params_from``: the spectrogram kept for inspection is what resonance analysed, --set included (no copy)."""
    root = Path(__file__).resolve().parents[1]
    pipeline = load(root / "pipeline.yaml")
    assert pipeline.stages["trace_blocks"].params.resonance == pipeline.stages["resonance"].params
    changed = pipeline.with_overrides({"resonance": {"window_deg": [95.0, 130.0], "slice_periods": 5.0}})
    seen = changed.stages["trace_blocks"].params.resonance
    assert seen.window_deg == (95.0, 130.0) and seen.slice_periods == 5.0
    assert changed.params_json()["trace_blocks"] != pipeline.params_json()["trace_blocks"]  # so its cache key changes


def test_write_atomic_keeps_the_old_file_when_the_writer_fails(tmp_path):
    from resotherm.reports.atomic import write_atomic

    target = tmp_path / "index.html"
    write_atomic(target, "old")

    def broken(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError):
        write_atomic(target, broken)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["index.html"]
    write_atomic(target, b"new")
    assert target.read_text() == "new"


def test_late_imports_are_made_in_a_thread_and_a_failing_one_is_left_to_fail_where_it_is_used(tmp_path, monkeypatch):
    """runner.warm imports the writers' libraries while the workers compute: installed modules not imported yet, in
    a thread the run joins; a module that raises is not kept half-imported (its real import raises again, with its
    own error), one that is not installed is skipped, and nothing left to import starts no thread."""
    import sys

    from resotherm.runner import warm

    (tmp_path / "warm_probe_ok.py").write_text("import threading\nTHREAD = threading.current_thread().name\n")
    (tmp_path / "warm_probe_bad.py").write_text("raise RuntimeError('broken library')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("warm_probe_ok", "warm_probe_bad"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    thread = warm.start(["warm_probe_bad", "warm_probe_ok", "warm_probe_not_installed", "warm_probe_ok"])
    assert thread is not None
    thread.join(timeout=30)
    assert not thread.is_alive()
    assert sys.modules["warm_probe_ok"].THREAD == "resotherm-warm-imports"
    assert "warm_probe_bad" not in sys.modules
    with pytest.raises(RuntimeError, match="broken library"):
        __import__("warm_probe_bad")
    assert warm.start(["warm_probe_ok", "warm_probe_not_installed"]) is None
    assert "resotherm.reports.rerun_traces" in set(m for s in load(ROOT / "pipeline.yaml").stages.values() for m in s.spec.imports)


def test_a_sliced_input_must_be_an_input():
    """``stage(sliced=...)`` names inputs the stage reads by slices: a name that is not an input is refused."""
    from resotherm.stages.registry import NoParams, stage

    with pytest.raises(ValueError, match=r"sliced inputs \['blocks'\] are not among its inputs"):
        stage("bogus_sliced", kind="table", params=NoParams, inputs=("cycles",), outputs=("x",), sliced=("blocks",))
