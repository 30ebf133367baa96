"""The ``resotherm`` command line (interface: ``docs/contracts/output-format.md``).

Exit status: 0 success, 1 when a recording failed, 2 for a usage or definition error.
Errors are one line on stderr, ``error: <file>: <channel or stage>: <what is wrong>``;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import atexit
import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from resotherm.reports import strict_json

from . import __version__
from .progress import progress

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Exhaust (turbine-inlet) temperature from in-cylinder pressure resonance.")
_state = {"debug": False}


def fail(file: str, where: str, what: str, code: int = 2) -> None:
    """Print one ``error: <file>: <channel or stage>: <what>`` line and exit with ``code``.

    The contract's three fields stay (scripts split on them): with no file to name, the first is ``resotherm``;
    with no channel or stage (the file as a whole), the second is ``file``."""
    typer.echo(f"error: {'resotherm' if file == '-' else file}: {'file' if where == '-' else where}: {what}", err=True)
    raise typer.Exit(code)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"resotherm {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks instead of one-line errors.")] = False,
) -> None:
    _state["debug"] = debug


@app.command(name="simulate")
def simulate(
    test: Annotated[str, typer.Option(help="Test programme: steady, steps, wltp or free.")],
    out: Annotated[Path, typer.Option(help="MCAP file to write; the truth files are written beside it.")],
    seed: Annotated[int, typer.Option(help="Randomness of this recording (noise, excitation, faults).")] = 0,
    engine: Annotated[str, typer.Option(help="Engine name: derives all hidden engine constants.")] = "cell-A",
    egr_mode: Annotated[str, typer.Option(help="closed or nominal (the 'test' metadata).")] = "nominal",
    duration_s: Annotated[Optional[float], typer.Option(help="Length of the test, s (wltp: 1800 per WLTC, repeated).")] = None,
    start_s: Annotated[float, typer.Option(help="Skip this much of the programme before recording starts, s (the engine runs).")] = 0.0,
    points: Annotated[Optional[int], typer.Option(help="steady: this many points spread over the 342-point campaign.")] = None,
    window_s: Annotated[Optional[float], typer.Option(help="steady: measurement window per point, s (20); steps: hold per step (120).")] = None,
    settle_s: Annotated[Optional[float], typer.Option(help="steady: settling time before each window, s (45).")] = None,
    compression: Annotated[str, typer.Option(help="Chunk compression: zstd, lz4 or none.")] = "zstd",
    fault: Annotated[Optional[list[str]], typer.Option(help="Inject a fault, NAME or NAME=VALUE (repeatable): truncate, "
                                                             "clock-step, can-gap, unknown-can-id, spikes, misfire, "
                                                             "thermocouple-drift, lambda-fault.")] = None,
    speed_rpm: Annotated[Optional[float], typer.Option(help="free: engine speed, rpm (default 2000 at the cell engine's "
                                                              "mean piston speed: 2000 x 88.3 mm / stroke).")] = None,
    bmep_bar: Annotated[float, typer.Option(help="free: load, BMEP in bar.")] = 8.0,
    started_at: Annotated[str, typer.Option(help="Start time written to the metadata (ISO 8601).")] = "2026-03-02T20:00:00Z",
    no_can: Annotated[bool, typer.Option("--no-can", help="Write a pressure-only recording (no CAN channel).")] = False,
    lab_meters: Annotated[Optional[bool], typer.Option("--lab-meters/--no-lab-meters", help="The cell's laboratory air and "
                                                        "fuel meters (CAN 0x304); default: on for steady and steps.")] = None,
    bore_mm: Annotated[float, typer.Option(help="Engine: bore, mm (the 'engine' metadata).")] = 73.5,
    stroke_mm: Annotated[float, typer.Option(help="Engine: stroke, mm; programme speeds scale with 88.3 / stroke.")] = 88.3,
    conrod_mm: Annotated[Optional[float], typer.Option(help="Engine: connecting-rod length, mm (default: the cell's "
                                                             "140.5 / 88.3 of the stroke).")] = None,
    cylinders: Annotated[int, typer.Option(help="Engine: number of cylinders, 1-6 (standard firing order).")] = 4,
    compression_ratio: Annotated[float, typer.Option(help="Engine: compression ratio.")] = 17.0,
    resolution_deg: Annotated[float, typer.Option(help="Pressure sampling, crank deg, 0.1-0.5 (720 / res samples per block).")] = 0.1,
    evo_deg: Annotated[float, typer.Option(help="Engine: exhaust valve opening, deg after firing TDC.")] = 150.0,
    ivc_deg: Annotated[float, typer.Option(help="Engine: intake valve closing, deg after firing TDC (negative: before).")] = -150.0,
    evc_deg: Annotated[float, typer.Option(help="Engine: exhaust valve closing, deg after firing TDC (near the gas-exchange TDC at 360).")] = 365.0,
    ivo_deg: Annotated[float, typer.Option(help="Engine: intake valve opening, deg after firing TDC (near the gas-exchange TDC at 360).")] = 355.0,
    acoustics: Annotated[str, typer.Option(help="Chamber acoustics: classic, or realistic (a structural line stronger than "
                                                "the (1,0), a compression-stroke line, dropouts, a 12-16-bit ADC: as "
                                                "measured traces are).")] = "classic",
    jobs: Annotated[int, typer.Option(help="Worker processes for the cycle physics (the file is identical for any value).")] = 1,
    quiet: Annotated[bool, typer.Option(help="No progress output.")] = False,
) -> None:
    """Write a simulated test-cell recording that follows the recording contract, and its truth."""
    from resotherm.recordings.simulator.writer import SimulationOptions, truth_paths
    from resotherm.recordings.simulator.writer import simulate as run_simulation

    try:
        with progress(f"simulate {out.name}", quiet) as update:
            record = run_simulation(SimulationOptions(
                test=test, out=out, seed=seed, engine=engine, egr_mode=egr_mode, duration_s=duration_s, start_s=start_s, points=points,
                window_s=window_s, settle_s=settle_s, compression=compression, faults=tuple(fault or ()),
                speed_rpm=speed_rpm, bmep_bar=bmep_bar, started_at=started_at, can=not no_can, lab_meters=lab_meters, jobs=max(1, jobs),
                cylinders=cylinders, bore_mm=bore_mm, stroke_mm=stroke_mm, conrod_mm=conrod_mm,
                compression_ratio=compression_ratio, resolution_deg=resolution_deg, evo_deg=evo_deg, ivc_deg=ivc_deg,
                evc_deg=evc_deg, ivo_deg=ivo_deg, acoustics=acoustics, progress=update))
    except (ValueError, OSError) as exc:
        if _state["debug"]:
            raise
        fail(str(out), "simulate", str(exc))
    if not quiet:
        paths = truth_paths(out)
        counts = record["counts"]
        typer.echo(f"{out}: {record['duration_s']:.1f} s, {counts['pressure']} pressure blocks, {counts['can']} CAN frames, "
                   f"{counts['automation']} automation messages, {record['file_bytes'] / 1e6:.1f} MB"
                   + (f", faults: {', '.join(record['faults'])}" if record["faults"] else ""))
        typer.echo(f"truth: {paths['truth']}, {paths['series']}, {paths['sim']}")


@app.command()
def inspect(
    recording: Annotated[Path, typer.Argument(help="The MCAP recording to describe.")],
    json_output: Annotated[bool, typer.Option("--json", help="Print the description as JSON.")] = False,
    dbc: Annotated[Optional[Path], typer.Option(help="DBC to decode CAN with when the file has none attached.")] = None,
) -> None:
    """What a recording holds: channels, counts, time span, metadata, attachments and every problem found.

    Exit status 0 when the file was read (problems are listed, not fatal), 1 when it cannot be read at all.
    """
    from resotherm.ingest.errors import IngestError
    from resotherm.ingest.inspect import format_report, inspect_recording

    try:
        info = inspect_recording(recording, dbc=dbc)
    except IngestError as exc:
        if _state["debug"]:
            raise
        fail(exc.file, exc.channel, exc.what, code=1)
    typer.echo(strict_json.dumps(info, indent=2) if json_output else format_report(info))


DEFAULT_PIPELINE = Path("pipeline.yaml")


def _pipeline_path(pipeline: Optional[Path]) -> Path:
    """The pipeline given, else ./pipeline.yaml, else the one shipped in the package (the repository's)."""
    if pipeline is not None:
        return pipeline
    if DEFAULT_PIPELINE.is_file():
        return DEFAULT_PIPELINE
    return Path(__file__).with_name("pipeline.yaml")


def _load_pipeline(path: Path, sets: list[str], base=None):
    """The pipeline file (or ``base``, already loaded and calibrated) with ``--set`` applied; errors end the command."""
    from resotherm.runner.pipeline import PipelineError, load, parse_set

    try:
        pipe = load(path) if base is None else base
        if sets:
            pipe = pipe.with_overrides(parse_set(sets))
    except PipelineError as exc:
        for issue in exc.issues:  # a pipeline file's issue has its line and column; a --set one has none
            at = f"{issue.file}:{issue.line}:{issue.column}" if issue.line else issue.file
            typer.echo(f"error: {at}: {issue.message}", err=True)
        raise typer.Exit(2)
    except ValueError as exc:
        fail(str(path), "--set", str(exc))
    return pipe


RRD_FILE, RRD_BLOCKS = "traces.rrd", "trace_blocks"


def _rrd_mode(pipe, mode: str):
    """``--rrd``: none drops traces.rrd (and the stages only it needs), full keeps every block."""
    if mode not in ("none", "summary", "full"):
        fail("-", "--rrd", f"unknown mode '{mode}' (known: none, summary, full)")
    if mode == "none":
        return pipe.without_outputs({RRD_FILE})
    if mode == "full" and RRD_BLOCKS in pipe.stages:
        return pipe.with_overrides({RRD_BLOCKS: {"every_cycles": 1}})
    return pipe


EXPORTS = {"mdf4": "results.mf4"}


def _export_library(fmt: str) -> tuple[str, str]:
    """The optional library format ``fmt`` needs and what to install for it (its writer says so; imported late)."""
    from resotherm.reports import mdf4

    return {"mdf4": (mdf4.LIBRARY, mdf4.NOT_INSTALLED)}[fmt]


def _check_exports(formats: list[str]) -> None:
    """``--export``: a known format whose library is installed (a usage error otherwise, before any work starts)."""
    import importlib.util

    unknown = sorted(set(formats) - set(EXPORTS))
    if unknown:
        fail("-", "--export", f"unknown format {', '.join(repr(u) for u in unknown)} (known: {', '.join(EXPORTS)})")
    for fmt in sorted(set(formats)):
        library, missing = _export_library(fmt)
        if importlib.util.find_spec(library) is None:
            fail("-", "--export", f"{fmt} needs {missing}")


def _exports(pipe, formats: list[str]):
    """The export files are written only when asked for."""
    return pipe.without_outputs({f for k, f in EXPORTS.items() if k not in formats})


@app.command()
def validate(
    pipeline: Annotated[Optional[Path], typer.Option(help="The pipeline file (default: ./pipeline.yaml).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override stage.param=value (repeatable).")] = None,
) -> None:
    """Check the pipeline without running it: every error with file:line:column; exit 2 if any."""
    from resotherm.runner.pipeline import describe

    pipe = _load_pipeline(_pipeline_path(pipeline), set_ or [])
    for w in pipe.warnings:
        typer.echo(f"warning: {w.file}:{w.line}:{w.column}: {w.message}", err=True)
    typer.echo(describe(pipe))


def engine_id_of(path: Path) -> str | None:
    """The recording's ``engine_id`` (its ``test`` metadata record), from the file's summary section, else from its
    first records; None when it has none or cannot be read (the run then reports what is wrong with the file)."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            try:
                from mcap.reader import SeekingReader

                reader = SeekingReader(f)
                if reader.get_summary() is not None:
                    for record in reader.iter_metadata():
                        if record.name == "test":
                            return record.metadata.get("engine_id") or None
                    return None
            except Exception:  # no or damaged summary: the records from the start
                pass
            f.seek(0)
            for i, record in enumerate(StreamReader(f, emit_chunks=True).records):
                if isinstance(record, Metadata) and record.name == "test":
                    return record.metadata.get("engine_id") or None
                if i > 10_000:  # the metadata comes first; a file without it is not read through here
                    return None
    except Exception:
        return None
    return None


def check_calibration_engine(calibration: Path, calib: dict, paths: list[Path]) -> None:
    """Refuse (exit 2) a calibration made for another engine than a recording's."""
    engines = [str(e) for e in calib.get("engine_ids") or []]
    if not engines:
        return  # a calibration that names no engine cannot be checked
    for path in paths:
        engine = engine_id_of(path)
        if engine is not None and engine not in engines:
            fail(str(calibration), "--calibration", f"made for engine_ids {', '.join(engines)}, but {path} has engine_id "
                                                    f"{engine} (--calibration-any-engine applies it anyway)")


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _problems(res) -> list[dict]:
    """The problems ``recording.json`` lists for a recording that was processed (none for a failed one)."""
    if res.status == "failed" or not res.out_dir:
        return []
    try:
        problems = json.loads((Path(res.out_dir) / "recording.json").read_text()).get("problems") or []
    except (OSError, ValueError):
        return []
    return [{**p, "channel": None if p.get("channel") in (None, "-") else p["channel"]} for p in problems if isinstance(p, dict)]


def _used_note(summary: dict) -> str:
    """The share of cycles whose own mass was used, and what was assumed, counted (summary.json's ``used_share``
    and ``assumptions``): the line leads with them."""
    used, n = summary.get("used_share"), summary.get("cycles")
    note = "" if used is None else f"; {100.0 * used:.1f} % of {n:,} cycles used"
    from resotherm.stages.summary import assumption_text

    items = [assumption_text(a) for a in summary.get("assumptions") or []]
    return note + (f"; assumed or untested: {', '.join(items)} (summary.json: assumptions)" if items else "")


def _calibration_note(res, calib: dict | None) -> str:
    """What the recording's figures are worth, after its console line: nothing when calibrated, else which part
    is not (from its summary.json; from the calibration given when the summary cannot be read), and whether the
    probe installation had to be assumed."""
    if res.status == "failed":
        return ""
    try:
        s = json.loads((Path(res.out_dir) / "summary.json").read_text())
        resonance, thermal = bool(s.get("calibrated")), bool(s.get("thermal_calibrated"))
        probe = s.get("probe") or {}
        unknown = "; probe installation unknown (no probe sheet): the gas band is wider" if (
            probe.get("model") == "physical" and not probe.get("stated")) else ""
        used = _used_note(s)
    except (OSError, ValueError):
        unknown = used = ""
        params = (calib or {}).get("stage_params") or {}
        resonance = calib is not None and "trapped_mass" in params
        thermal = bool((params.get("thermal_model") or {}).get("calibrated"))
    if resonance and thermal:
        return used + unknown
    if not resonance and not thermal:
        return used + ("; UNCALIBRATED: k_b 1.8412 and the thermal defaults, errors far above the method's "
                       "(resotherm calibrate, then --calibration)") + unknown
    return used + ("; thermal model UNCALIBRATED (thermocouple not judged)" if resonance else
                   "; resonance UNCALIBRATED (k_b 1.8412)") + unknown


@app.command()
def run(
    recordings: Annotated[Optional[list[Path]], typer.Argument(help="Recordings or folders (searched recursively); "
                                                                   "none: the bundled samples.")] = None,
    pipeline: Annotated[Optional[Path], typer.Option(help="The pipeline file (default: ./pipeline.yaml).")] = None,
    out: Annotated[Path, typer.Option(help="Results folder: one subfolder per recording.")] = Path("results"),
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override stage.param=value (repeatable).")] = None,
    jobs: Annotated[int, typer.Option(help="Workers for the process and dask executors.")] = 1,
    executor: Annotated[Optional[str], typer.Option(help="local, process or dask (default: local, process when --jobs > 1).")] = None,
    scheduler_file: Annotated[Optional[Path], typer.Option(help="Dask scheduler file of a running cluster.")] = None,
    calibration: Annotated[Optional[Path], typer.Option(help="Calibration file (YAML) from resotherm calibrate; refused "
                                                             "for a recording of another engine_id than its engine_ids.")] = None,
    calibration_any_engine: Annotated[bool, typer.Option("--calibration-any-engine", help="Apply --calibration to "
                                                         "recordings of any engine_id (another engine's k_b and "
                                                         "thermal constants: only when that is meant).")] = False,
    uncalibrated: Annotated[bool, typer.Option("--uncalibrated", help="Run without a calibration (k_b 1.8412 and the "
                                               "thermal defaults), also on the bundled samples, which otherwise run "
                                               "with their calibration.")] = False,
    cache: Annotated[Optional[Path], typer.Option(help="Stage cache folder (default: $RESOTHERM_CACHE or ~/.cache/resotherm).")] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Do not read or write the stage cache.")] = False,
    force: Annotated[bool, typer.Option(help="Ignore the cache and every previous result: recompute all.")] = False,
    wait: Annotated[bool, typer.Option(help="Wait for another run writing the same output folder instead of failing.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress and no per-recording lines.")] = False,
    explain: Annotated[bool, typer.Option("--explain", help="Print, per recording and stage, why it ran (no cache "
                                                            "entry, or which part of its key changed: a module, a "
                                                            "library version, the parameters, an input, the "
                                                            "contract) or came from the cache.")] = False,
    rrd: Annotated[str, typer.Option(help="traces.rrd: none, summary (one kept block in 250 per cylinder) or full "
                                          "(every block).")] = "summary",
    export: Annotated[Optional[list[str]], typer.Option(help="Also write: mdf4 (results.mf4, repeatable for more formats).")] = None,
    batch_cycles: Annotated[int, typer.Option(min=1, help="Cycles per chunk of the per-cycle chain: bounds its memory; "
                                                          "the results do not depend on it.")] = 4096,
    cycle_workers: Annotated[Optional[int], typer.Option(min=0, help="Worker processes for the per-block stages of a "
                                                                     "long recording (default: one per core with the "
                                                                     "local executor, 0 with process or dask, which "
                                                                     "spread recordings instead).")] = None,
) -> None:
    """Run the pipeline on recordings; one line per recording (ok / cached / failed and why), RESULTS/batch.json.

    Exit status: 0 when every recording was processed, 1 when at least one failed, 2 for a usage
    or pipeline error.
    """
    import yaml

    from resotherm.recordings import SAMPLES_CALIBRATION, SAMPLES_DIR
    from resotherm.runner.batch import EXECUTORS, find_recordings, run_batch
    from resotherm.runner.cache import default_root
    from resotherm.runner.execute import RunOptions, has_result_of

    from . import __version__ as tool_version

    from resotherm.runner.parallel import sweep_segments

    sweep_segments()  # shared memory a killed run left in /dev/shm (its owner pid is dead)
    executor = executor or ("process" if jobs > 1 else "local")
    for given in recordings or []:  # a mistyped path is the user's error, not a failed recording
        if not given.exists():
            fail(str(given), "-", "no such file or folder")
    paths = find_recordings(recordings) if recordings else find_recordings([SAMPLES_DIR])
    if uncalibrated and calibration is not None:
        fail(str(calibration), "--calibration", "--uncalibrated runs without a calibration: give one or the other")
    if not recordings and calibration is None and not uncalibrated and SAMPLES_CALIBRATION.is_file():
        calibration = SAMPLES_CALIBRATION  # the samples run with the calibration of their engine (cell-A)
    cycle_workers = (os.cpu_count() or 1 if executor == "local" else 0) if cycle_workers is None else cycle_workers
    try:  # recordings smaller than this are read without cycle workers (tests set it to force them)
        parallel_min_bytes = int(os.environ.get("RESOTHERM_PARALLEL_MIN_BYTES", RunOptions.parallel_min_bytes))
    except ValueError:
        fail("-", "RESOTHERM_PARALLEL_MIN_BYTES", f"not a number of bytes: {os.environ['RESOTHERM_PARALLEL_MIN_BYTES']!r}")
    if executor not in EXECUTORS:
        fail("-", "--executor", f"unknown executor {executor!r}: local, process or dask")
    _check_exports(export or [])
    if executor == "local" and any(_size(p) >= parallel_min_bytes and (force or not has_result_of(p, out))
                                   for p in paths):
        from resotherm.runner.parallel import prestart

        prestart(cycle_workers)  # the workers import while the pipeline loads
    pipe = _load_pipeline(_pipeline_path(pipeline), [] if calibration is not None else set_ or [])
    if scheduler_file is not None and executor != "dask":
        fail(str(scheduler_file), "--scheduler-file", "only with --executor dask")
    calib = None
    if calibration is not None:
        try:
            calib = yaml.safe_load(calibration.read_text())
        except (OSError, yaml.YAMLError) as exc:
            fail(str(calibration), "--calibration", f"cannot read the calibration: {exc}")
        if not isinstance(calib, dict) or not isinstance(calib.get("stage_params"), dict):
            fail(str(calibration), "--calibration", "not a resotherm calibration (a YAML mapping with stage_params)")
        from resotherm.runner.calibrate import as_current
        from resotherm.runner.pipeline import PipelineError

        calib, notes = as_current(calib)
        for note in notes:
            typer.echo(f"note: {calibration}: {note}", err=True)
        try:
            pipe = pipe.with_overrides(calib["stage_params"])
        except PipelineError as exc:
            fail(str(calibration), "--calibration", "; ".join(i.message for i in exc.issues))
        if set_:  # --set wins over the calibration
            pipe = _load_pipeline(_pipeline_path(pipeline), set_, base=pipe)
        if not calibration_any_engine:
            check_calibration_engine(calibration, calib, paths)
    pipe = _rrd_mode(pipe, rrd)
    pipe = _exports(pipe, export or [])
    if not paths:
        fail(", ".join(str(r) for r in recordings or [SAMPLES_DIR]), "-", "no .mcap recording found")
    opt = RunOptions(cache_root=None if no_cache else str(cache or default_root()), force=force, wait=wait,
                     calibration=calib, tool_version=tool_version, batch_cycles=batch_cycles,
                     cycle_workers=cycle_workers, parallel_min_bytes=parallel_min_bytes)
    from .progress import RunProgress

    bar = RunProgress(len(paths), quiet)
    if executor == "local":
        opt.progress = bar.step  # the process and dask executors report per recording only

    def report(res) -> None:
        bar.done(res.recording)
        if not quiet:
            typer.echo(res.line() + _calibration_note(res, calib))
        if explain:
            for line in res.explain:
                typer.echo(f"explain {res.recording}: {line}")
        if res.status == "failed":
            typer.echo(f"error: {res.recording}: {res.reason}", err=True)
        for problem in _problems(res):  # what a recovered recording lost: one warning line each, even with --quiet
            typer.echo(f"warning: {res.recording}: {problem.get('channel') or 'file'}: {problem.get('detail', '')}", err=True)

    try:
        summary = run_batch(pipe, paths, out, opt, executor=executor, jobs=jobs,
                            scheduler_file=str(scheduler_file) if scheduler_file else None, on_result=report)
    except (ValueError, OSError) as exc:
        if _state["debug"]:
            raise
        fail(str(out), "run", str(exc))
    finally:
        bar.close()
        if executor == "local":
            from resotherm.runner.parallel import discard_prestarted

            discard_prestarted()  # workers no recording took (all cached, or too small after all)
    if not quiet:
        c = summary["counts"]
        typer.echo(f"{len(paths)} recording{'' if len(paths) == 1 else 's'}: {c['ok']} ok, {c['cached']} cached, {c['failed']} failed "
                   f"({summary['seconds']:.1f} s) -> {out / 'batch.json'}"
                   + ("" if calib is not None else "; uncalibrated (no --calibration)")
                   + (f"; calibration {calibration} (the samples' own; --uncalibrated runs without it)"
                      if not recordings and calib is not None and calibration == SAMPLES_CALIBRATION else ""))
    for w in summary.get("warnings", []):
        typer.echo(f"warning: {w}", err=True)
    raise typer.Exit(1 if summary["counts"]["failed"] else 0)


@app.command()
def catalog(
    results: Annotated[Path, typer.Argument(help="A results folder of resotherm run (with its catalog/).")],
    since: Annotated[Optional[str], typer.Option(help="Only nights on or after this date (YYYY-MM-DD).")] = None,
    cell: Annotated[Optional[str], typer.Option(help="Only this test cell.")] = None,
    json_output: Annotated[bool, typer.Option("--json", help="The rows as JSON instead of a table.")] = False,
    limit: Annotated[int, typer.Option(help="At most this many recordings, newest first.")] = 50,
) -> None:
    """Recent recordings and their key figures across nights, the health warnings, and RESULTS/trends.html."""
    import datetime as dt

    import polars as pl

    from resotherm.runner import catalog as cat
    from resotherm.runner.batch import write_trends

    if not (results / "catalog" / "recordings").is_dir():
        fail(str(results), "catalog", "no catalogue here (RESULTS/catalog/recordings/): run resotherm run --out RESULTS first")
    unreadable: list[str] = []
    rec = cat.read_catalog(results, problems=unreadable)
    trends, warnings = write_trends(results, rec, unreadable)  # the health of the whole catalogue, as on the page
    if since:
        try:
            day = dt.date.fromisoformat(since)
        except ValueError:
            fail(since, "--since", "not a date like 2026-03-02")
        rec = rec.filter(pl.col("night") >= day)
    if cell:
        rec = rec.filter(pl.col("cell_id") == cell)
    rec = rec.sort("started_at", descending=True, nulls_last=True).head(limit)
    cols = ["night", "recording", "cell_id", "status", "cycles", "valid_share", "outlier_share", "mean_abs_err_model_pct",
            "mae_model_K", "thermocouple_status", "calibration_id"]
    if json_output:
        typer.echo(strict_json.dumps({"recordings": rec.select(cols).to_dicts(), "warnings": warnings}, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{results}: {rec.height} recordings (newest first)")
    labels = ["night", "recording", "cell", "status", "cycles", "valid", "outliers", "err %", "MAE K", "thermocouple", "calibration"]
    for c, label in zip(cols, labels):
        table.add_column(label, justify="right" if rec.schema[c].is_numeric() else "left", no_wrap=c in ("night", "status"))
    for r in rec.select(cols).iter_rows():
        table.add_row(*("-" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v) for v in r))
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    for w in warnings:
        console.print(f"[bold red]warning:[/] {w['message']}")
    console.print(f"trend page: {trends}")


@app.command()
def calibrate(
    recordings: Annotated[list[Path], typer.Argument(help="Reference recordings or folders: steady EGR closed (resonance, "
                                                           "map points), steps test (thermal dynamics).")],
    out: Annotated[Path, typer.Option(help="The calibration file to write (YAML).")],
    pipeline: Annotated[Optional[Path], typer.Option(help="The pipeline file (default: ./pipeline.yaml).")] = None,
    cache: Annotated[Optional[Path], typer.Option(help="Stage cache folder.")] = None,
) -> None:
    """Identify the engine's constants: the resonance calibration (effective k_b and its uncertainty) on steady
    EGR-closed windows against the best mass reference present (the laboratory air and fuel meters of 0x304, else
    MAF + lambda), then the exhaust thermal model (k_w1 k_corr map, k_w2, k_wg, k_amb, thermocouple tau)
    and the look-up table against the turbine-inlet thermocouple.

    Writes the stage parameters it sets, with units, the recordings used and the fit statistics.
    """
    from resotherm.runner.batch import find_recordings
    from resotherm.runner.cache import default_root
    from resotherm.runner.calibrate import CalibrationError
    from resotherm.runner.calibrate import calibrate as run_calibration

    from . import __version__ as tool_version

    pipe = _exports(_rrd_mode(_load_pipeline(_pipeline_path(pipeline), []), "none"), [])  # tables only
    paths = find_recordings(recordings)
    if not paths:
        fail(", ".join(map(str, recordings)), "-", "no .mcap recording found")
    try:
        doc = run_calibration(pipe, paths, out, str(cache or default_root()), tool_version)
    except CalibrationError as exc:
        fail(", ".join(map(str, recordings)), "calibrate", str(exc), code=1)
    fit = doc["resonance"]["fit"]
    res = doc["resonance"]
    typer.echo(f"{out}: k_b = {res['k_b_effective']['value']:.4f} "
               f"(factor {res['k_b_factor']['value']:.4f} on 1.8412, u {100 * res['k_b_factor_u']['value']:.2f} %) "
               f"from {fit['cycles']} cycles in {fit['windows']} windows against the "
               f"{'laboratory meters' if res['reference_source'] == 'lab' else 'hot film + lambda'}; "
               f"residual MAD {100 * fit['residual_mad']:.1f} %")
    thermal = doc.get("thermal", {})
    if thermal.get("identified"):
        tf = thermal["fit"]
        probe = thermal.get("probe")
        sheath = (f", sheath {1e3 * probe['parameters']['sheath_m']['value']:.1f} mm assumed (not on the sheet)"
                  if probe and "sheath_m" in probe["assumed"] else "")
        lag = (f"probe capacity {probe['parameters']['capacity_factor']['value']:.2f}{sheath} ({probe['installation']})" if probe
               else f"tau {thermal['tau_s']['value']:.2f} s")
        level = thermal["k_w1_k_corr"].get("level") or {}
        ports = (f" (the head's ports {level['prior']['value']:.0f}, step 1 {level['step1_eq14']:.0f})"
                 if level.get("prior") else "")
        level_text = (f"k_w1 k_corr {level['at_steady_windows']:.1f} at the steady windows{ports}, "
                      if level.get("at_steady_windows") is not None else "")
        typer.echo(f"{out}: exhaust {level_text}k_w2 {thermal['k_w2']['value']:.1f} W/K/(kg/s)^0.8, k_wg {thermal['k_wg']['value']:.4g}, "
                   f"k_amb {thermal['k_amb_per_s']['value']:.3g} 1/s, {lag}; "
                   f"thermocouple residual {tf['residual_rms_K']:.2f} K rms over {len(tf['recordings'])} recordings "
                   f"({tf['seconds']:.1f} s)" + (f"; LUT from {thermal['lut']['windows']} windows" if "lut" in thermal else ""))
        for w in (probe or {}).get("warnings", []):
            typer.echo(f"{out}: warning: probe {w}", err=True)
    else:
        typer.echo(f"{out}: exhaust thermal model not identified: {thermal.get('why', 'no thermocouple')}")


def run_cli() -> None:  # pragma: no cover - console entry point
    """The console script: a bug shows as one ``error:`` line (the traceback with --debug)."""
    from resotherm.runner.allocators import configure

    configure()  # before polars and pyarrow load
    atexit.register(_exit_without_teardown)  # the first registered runs last
    try:
        app(standalone_mode=True)
        _EXIT_STATUS[0] = 0  # (standalone, click always leaves by SystemExit)
    except SystemExit as exc:
        _EXIT_STATUS[0] = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
        raise
    except Exception as exc:
        if "--debug" in sys.argv:
            atexit.unregister(_exit_without_teardown)  # the interpreter prints the traceback and exits as it would
            raise
        typer.echo(f"error: resotherm: internal: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", err=True)
        _EXIT_STATUS[0] = 2
        raise SystemExit(2) from None
    except BaseException:  # Ctrl-C: the interpreter's own exit (status 130 by SIGINT)
        atexit.unregister(_exit_without_teardown)
        raise


_EXIT_STATUS = [1]  # what the console script exits with (set from its SystemExit)


def _exit_without_teardown() -> None:
    """The console script's last step, after every other exit function (they were registered later, so they
    ran first; the interpreter joined the non-daemon threads before any): flush stdout and stderr and leave with
    the exit status, skipping the interpreter's teardown. That teardown frees every module's objects one by one,
    0.7-1.1 s of CPU after a run of a 150 s WLTP (strace: from the last exit function to ``exit_group``), for
    nothing: every output is written, flushed and renamed into place before ``run`` returns."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: what was lost is lost either way
            pass
    os._exit(_EXIT_STATUS[0])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
