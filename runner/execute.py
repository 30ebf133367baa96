"""Run the pipeline on one recording: cache keys, the single pass, table stages, outputs.

The cache key of a stage is a hash of its function's name and version, the source of every
project module the function's module reaches by import, the versions of the libraries those
import, the recording contract's files (``resotherm.runner.cache.function_components``), its validated
parameters and its inputs' keys; a recording input's key is the file's content hash, the ingest
version and the same components of the reader (``resotherm.ingest.recording`` and what it imports). A
second run on unchanged inputs does no work; a changed parameter or physics helper reruns the
stages that see it and what depends on them, nothing else. ``explain`` lines (``run --explain``)
say for each stage why it ran or came from the cache.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import hashlib
import json
import multiprocessing
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import polars as pl

from resotherm.ingest import contract
from resotherm.ingest.errors import IngestError
from resotherm.ingest.recording import PressureBatch, Recording
from resotherm.reports import strict_json
from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.registry import FileOutput
from resotherm.stages.tables import take_rows

from .allocators import release
from .cache import Cache, code_key, explain_change, function_components, make_key, reader_components
from .outputs import (
    LockBusy,
    fsync_tree,
    lock,
    new_folder,
    publish,
    safe_stem,
    sweep_partials,
)
from .parallel import STAGE_ERRORS, CyclePool, CycleTask, StageFailure, run_tasks
from .pipeline import Pipeline
from .spill import ArrowFile, Spill, TableParts
from .warm import start as start_imports

INGEST_VERSION = "1"
RECORDING_TABLE_INPUTS = ("can", "automation", "metadata", "info", "engine")


@dataclass
class RunOptions:
    cache_root: str | None = None  # None: no cache
    force: bool = False
    wait: bool = False
    calibration: dict | None = None
    tool_version: str = ""
    # cycles per chunk of the rows stages (results do not depend on it); two chunks are in memory at once (two
    # cylinders): a test hour peaked at 968 MiB with 8,192, 865 MiB with 4,096, in 31.0 s and 31.4 s
    batch_cycles: int = 4096
    cycle_workers: int = 0  # worker processes for the cycle stages (0: in this process)
    parallel_min_bytes: int = 64 << 20  # smaller recordings are not worth starting workers for
    keep_workers: bool = False  # another recording follows: the cycle workers stay for it (run_batch sets it)
    progress: Callable[[str, str], None] | None = field(default=None, repr=False)  # (recording, message)


@dataclass
class RecordingResult:
    recording: str
    stem: str
    status: str  # ok | cached | failed
    reason: str = ""
    out_dir: str = ""
    executed: list[str] = field(default_factory=list)
    from_cache: list[str] = field(default_factory=list)
    seconds: float = 0.0
    timings_s: dict[str, float] = field(default_factory=dict)
    explain: list[str] = field(default_factory=list)  # per stage: why it ran or came from the cache

    def line(self) -> str:
        if self.status == "failed":
            return f"failed {self.recording}: {self.reason}"
        if self.status == "cached":
            return f"cached {self.recording} -> {self.out_dir}"
        return (f"ok {self.recording} -> {self.out_dir} ({len(self.executed)} stages run, "
                f"{len(self.from_cache)} from cache, {self.seconds:.1f} s)")


@functools.cache
def _report_code_hash() -> str:
    """The report writers' source: an edited report renders again even where the results are unchanged."""
    from resotherm import reports

    folder = Path(reports.__file__).parent
    return hashlib.sha256(b"".join(p.read_bytes() for p in sorted(folder.glob("*.py")))).hexdigest()[:16]


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def stage_components(pipeline: Pipeline, recording_key: str) -> dict[str, dict[str, Any]]:
    """What every stage's cache key is made of (topological order): ``stage`` (function and version), ``modules``,
    ``libraries``, ``contract`` (:func:`resotherm.runner.cache.function_components`), ``params`` and ``inputs`` (argument ->
    ``<key of what produces it>:<ref>``)."""
    keys: dict[str, str] = {}
    out: dict[str, dict[str, Any]] = {}
    for name in pipeline.order:
        st = pipeline.stages[name]
        inputs = {arg: (f"{recording_key}:{ref}" if ref.startswith("recording.") else f"{keys[ref.split('.')[0]]}:{ref}")
                  for arg, ref in sorted(st.inputs.items())}
        out[name] = {"stage": f"{st.spec.name}:{st.spec.version}", **function_components(st.spec.function),
                     "params": st.params.model_dump(mode="json"), "inputs": inputs}
        keys[name] = make_key("stage", out[name])
    return out


def stage_keys(pipeline: Pipeline, recording_key: str) -> dict[str, str]:
    """Cache key of every stage (topological order)."""
    return {name: make_key("stage", parts) for name, parts in stage_components(pipeline, recording_key).items()}


def stage_code(st) -> str:
    """A stage's code as its key sees it: its version and everything its module reaches (a short hash)."""
    return code_key({"stage": f"{st.spec.name}:{st.spec.version}", **function_components(st.spec.function)})


@dataclass
class _Run:
    """One recording's run, built once: what every step reads and writes, in the order the data flows (the file,
    its stem and folder, the options and the result; then the cache, the keys, the values, the spill and the
    cycle workers as the run gets to them)."""

    pipeline: Pipeline
    path: Path
    out_root: Path
    stem: str
    opt: RunOptions
    result: RecordingResult
    cache: Cache | None = None
    keys: "_Keys | None" = None
    values: dict[str, Any] = field(default_factory=dict)  # "stage.output" or "recording.x" -> value
    spill_dir: Path | None = None
    pool: CyclePool | None = None

    @property
    def final(self) -> Path:
        """The recording's results folder."""
        return self.out_root / self.stem

    def say(self, message: str) -> None:
        if self.opt.progress:
            self.opt.progress(str(self.path), message)


def _output_frame(value: Any) -> pl.DataFrame:
    """A table as the output interface gives it: an unknown float is null, never NaN (the stages compute with NaN)."""
    if isinstance(value, pl.DataFrame):
        return value.with_columns(pl.col(pl.Float32, pl.Float64).fill_nan(None))
    raise TypeError(f"{type(value).__name__} is not a table")


def run_recording(pipeline: Pipeline, path: str | os.PathLike, out_root: str | os.PathLike, opt: RunOptions) -> RecordingResult:
    """Process one recording into ``out_root/<stem>/``; never raises for a bad recording."""
    path, out_root = Path(path), Path(out_root)
    stem = safe_stem(path)
    run = _Run(pipeline, path, out_root, stem, opt, RecordingResult(str(path), stem, "failed", out_dir=str(out_root / stem)))
    start = time.perf_counter()
    try:
        with lock(out_root, stem, wait=opt.wait):
            sweep_partials(out_root, stem)
            _run_locked(run)
    except LockBusy as exc:
        run.result.status, run.result.reason = "failed", str(exc)
    run.result.seconds = time.perf_counter() - start
    return run.result


def _result_of(path: Path, folder: Path) -> dict | None:
    """The manifest of a good result of this very file (same size and modification time) in its ``folder``."""
    try:
        stat = Path(path).stat()
    except OSError:
        return None
    return _good_result(_previous_manifest(folder), stat)


def _good_result(previous: dict | None, stat: os.stat_result) -> dict | None:
    """``previous`` (a manifest) when it is a good result of the file of ``stat`` (same size and modification time)."""
    same = (previous and previous.get("status") == "ok" and previous.get("input", {}).get("size") == stat.st_size
            and previous.get("input", {}).get("mtime_ns") == stat.st_mtime_ns)
    return previous if same else None


def has_result_of(path: Path, out_root: Path) -> bool:
    """Whether ``out_root`` holds a good result of this very file: a rerun most likely served from there (the
    pipeline and the code are checked by the run itself)."""
    return _result_of(path, Path(out_root) / safe_stem(path)) is not None


def _previous_manifest(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _run_locked(run: _Run) -> None:
    pipeline, path, opt, result, final = run.pipeline, run.path, run.opt, run.result, run.final
    try:
        stat = path.stat()
    except OSError as exc:
        _fail(run, f"-: cannot read the recording: {exc.strerror or exc}")
        return
    manifest = _previous_manifest(final)  # read once: the whole result's reuse, then the stages' explanations
    previous = _good_result(manifest, stat)
    fingerprint = {"pipeline_hash": pipeline.text_hash, "params": pipeline.params_json(),
                   "calibration": opt.calibration, "tool_version": opt.tool_version,
                   # a stage's code is part of its results: an edited stage invalidates the outputs too
                   "code": {n: stage_code(s) for n, s in pipeline.stages.items()},
                   "reader_code": code_key(reader_components()),
                   "report_code": _report_code_hash()}
    if (not opt.force and previous is not None
            and all(previous.get(k) == v for k, v in fingerprint.items())
            and all((final / f).is_file() for f in previous.get("files", []))
            and not (final / "error.txt").exists()):
        result.status = "cached"
        result.explain = ["all stages: the previous result of this very file stands (same code, libraries, "
                          "parameters, calibration and contract)"]
        return
    result.explain = _explain_previous(previous, fingerprint, opt)
    run.pool = _cycle_pool(pipeline, path, opt, previous)  # its workers start (import the stages) while the file is hashed
    try:
        _run_fresh(run, fingerprint, stat, (manifest or {}).get("key_components"))
    finally:
        if run.pool is not None:
            run.pool.close()


def _explain_previous(previous: dict | None, fingerprint: dict, opt: RunOptions) -> list[str]:
    """Why the previous result of the recording (if any) is not reused as a whole."""
    if opt.force:
        return ["all stages: --force: recomputed, neither the cache nor the previous result read"]
    if previous is None:
        return ["recording: no previous good result of this very file (same size and modification time) here"]
    why = []
    for k, v in fingerprint.items():
        old = previous.get(k)
        if old == v:
            continue
        if k == "code" and isinstance(old, dict):
            why += [f"code of stage {n}" for n in v if old.get(n) != v[n]]
        else:
            why.append(k.replace("_", " "))
    return [f"recording: previous result not reused: {', '.join(why)} changed" if why
            else "recording: previous result not reused: an output file is missing, or it has an error.txt"]


def _explain_stage(name: str, keys: "_Keys", hit: bool, opt: RunOptions, cache: Cache | None) -> str:
    """One stage's line of ``run --explain``."""
    if opt.force:
        return "ran: --force"
    if cache is None:
        return "ran: no cache (--no-cache)"
    if hit:
        return "from the cache"
    prev = ((keys.previous or {}).get("stages") or {}).get(name)
    if not isinstance(prev, dict):
        return "ran: no cache entry (no previous key of this stage here to compare with)"
    if make_key("stage", prev) == keys[name]:
        return "ran: no cache entry (its key is unchanged: the entry was removed, or never stored)"
    now = keys.components[name]
    why = [explain_change({k: v for k, v in prev.items() if k != "inputs"},
                          {k: v for k, v in now.items() if k != "inputs"})]
    why = [w for w in why if w != "unchanged components"]
    old_in, new_in = prev.get("inputs") or {}, now["inputs"]
    recording_said = False
    for arg in sorted(set(old_in) | set(new_in)):
        if old_in.get(arg) == new_in.get(arg):
            continue
        ref = str(new_in.get(arg, old_in.get(arg))).split(":", 1)[-1]
        if ref.startswith("recording."):
            if not recording_said:
                recording_said = True
                rec = explain_change((keys.previous or {}).get("recording"), keys.recording_components)
                why.append(f"recording input changed ({rec.replace('sha256 changed', 'file content changed')})")
        else:
            why.append(f"input {ref} changed (its stage's key changed)")
    return "ran: key changed: " + ("; ".join(why) or "unknown component")


def _cycle_pool(pipeline, path: Path, opt: RunOptions, previous: dict | None) -> CyclePool | None:
    """Worker processes for the cycle stages (see :func:`_workers`), or None; none either when the pass will come
    from the cache (a rerun after a change downstream of it)."""
    tasks = _cycle_tasks(pipeline, [n for n, st in pipeline.stages.items() if st.spec.kind == "cycle"])
    if not tasks or not _workers(opt, path, tasks) or _pass_cached(pipeline, previous, opt):
        return None
    return CyclePool.get(opt.cycle_workers)


def _pass_cached(pipeline, previous: dict | None, opt: RunOptions) -> bool:
    """Whether every cycle stage will be served by the cache, known before the file is hashed: the previous good
    result of this very file (``previous``) ran each with the same function, code and parameters, and the cache
    still holds the entry its manifest names. A wrong guess costs speed only (the pass then runs in this process)."""
    if opt.force or opt.cache_root is None or previous is None:
        return False
    cache, ran = Cache(opt.cache_root), previous.get("stages") or {}
    for name, st in pipeline.stages.items():
        old = ran.get(name) or {}
        if st.spec.kind == "cycle" and not (
                (old.get("function"), old.get("version"), old.get("code"), old.get("params"))
                == (st.spec.name, st.spec.version, stage_code(st), st.params.model_dump(mode="json"))
                and isinstance(old.get("cache_key"), str) and cache.has(old["cache_key"])):
            return False
    return True


def _cycle_tasks(pipeline, names: list[str]) -> list[CycleTask]:
    return [CycleTask(n, pipeline.stages[n].spec.function, pipeline.stages[n].params, dict(pipeline.stages[n].inputs))
            for n in names]


class _Keys:
    """The recording's sha256, its key and the stages' cache keys. Without a cache nothing needs them before the
    recording has been read: then the hash runs in a thread beside the reading pass instead of before it (the file
    is read twice either way)."""

    def __init__(self, pipeline: Pipeline, path: Path, stem: str, background: bool):
        self._pipeline, self._stem = pipeline, stem
        self._hashing = None
        self._digest = self._stages = self._components = None
        self.previous: dict | None = None  # the key components of the previous result in the folder, if any
        if background:
            self._hashing = cf.ThreadPoolExecutor(1, thread_name_prefix="hash")
            self._future = self._hashing.submit(file_hash, path)
        else:
            self._digest = file_hash(path)

    @property
    def digest(self) -> str:
        if self._digest is None:
            self._digest = self._future.result()
            self._hashing.shutdown()
        return self._digest

    @property
    def recording_components(self) -> dict[str, Any]:
        # the stem is part of info; the reader's code and the contract are part of every value read
        return {"sha256": self.digest, "ingest_version": INGEST_VERSION, "stem": self._stem, **reader_components()}

    @property
    def recording(self) -> str:
        return make_key("recording", self.recording_components)

    @property
    def components(self) -> dict[str, dict[str, Any]]:
        if self._components is None:
            self._components = stage_components(self._pipeline, self.recording)
        return self._components

    def __getitem__(self, stage: str) -> str:
        if self._stages is None:
            self._stages = {n: make_key("stage", c) for n, c in self.components.items()}
        return self._stages[stage]


def _run_fresh(run: _Run, fingerprint: dict, stat: os.stat_result, previous_keys: dict | None) -> None:
    """The run itself; ``previous_keys`` are the key components of the previous result in the folder, any file's (what
    ``--explain`` compares the stages' keys with)."""
    pipeline, path, stem, opt, result = run.pipeline, run.path, run.stem, run.opt, run.result
    run.cache = Cache(opt.cache_root) if opt.cache_root else None
    run.keys = keys = _Keys(pipeline, path, stem, background=run.cache is None)
    keys.previous = previous_keys
    values = run.values
    run.spill_dir = new_folder(run.out_root, stem)  # swept with the other partial folders if the run is killed
    try:
        _execute(run)
        release()  # what the table stages freed (the CAN tables' working copies) before the writers' own memory
        tmp = new_folder(run.out_root, stem)
        files = []
        for file_name, ref in pipeline.outputs.items():
            try:
                _write_output(tmp / file_name, _with_calibration_engines(file_name, values[ref], opt))
            except STAGE_ERRORS as exc:  # a file built as it is written (traces.rrd) fails as its stage
                raise StageFailure(ref.split(".")[0], f"{file_name}: {exc}") from exc
            files.append(file_name)
        manifest = {
            "status": "ok", "recording": str(path), "stem": stem, **fingerprint,
            "input": {"sha256": keys.digest, "size": stat.st_size, "mtime_ns": stat.st_mtime_ns},
            "stages": {n: {"function": s.spec.name, "version": s.spec.version, "code": stage_code(s),
                           "params": s.params.model_dump(mode="json"), "cache_key": keys[n],
                           "executed": n in result.executed, "wall_s": result.timings_s.get(n, 0.0)}
                       for n, s in pipeline.stages.items()},
            "files": files,
            "calibrated": opt.calibration is not None,
            "calibration_engine_ids": calibration_engine_ids(opt),
            # what the cache keys were made of: the next run's --explain names what changed
            "key_components": {"recording": keys.recording_components, "stages": keys.components},
        }
        release()
        manifest["report_error"] = _write_report(tmp, {f: values[ref] for f, ref in pipeline.outputs.items()}, manifest)
        if manifest["report_error"] is None:
            files.append(REPORT_FILE)
        (tmp / "manifest.json").write_text(strict_json.dumps(manifest, indent=2) + "\n")
        fsync_tree(tmp)
        publish(tmp, run.final)
        result.status = "ok"
    except (IngestError, StageFailure) as exc:
        _fail(run, str(exc).split(": ", 1)[1] if isinstance(exc, IngestError) else str(exc))
    except Exception as exc:  # a bug in a stage or the runner: this recording fails, the batch goes on
        _fail(run, f"-: internal error {type(exc).__name__}: {exc}", traceback.format_exc())
    finally:
        values.clear()  # the memory-mapped spills are released before their folder goes
        import shutil

        shutil.rmtree(run.spill_dir, ignore_errors=True)


REPORT_FILE = "report.html"
REPORT_IMPORTS = ("resotherm.reports.html_report",)  # what _write_report imports (warmed during the pass)
SUMMARY_FILE = "summary.json"


def calibration_engine_ids(opt: RunOptions) -> list[str] | None:
    """The engines the calibration applied was made for (its ``engine_ids``); None without a calibration."""
    if opt.calibration is None:
        return None
    return [str(e) for e in opt.calibration.get("engine_ids") or []]


def _with_calibration_engines(file_name: str, value: Any, opt: RunOptions) -> Any:
    """summary.json with ``calibration_engine_ids`` added (the summary stage does not see the calibration file)."""
    if file_name == SUMMARY_FILE and isinstance(value, dict):
        return {**value, "calibration_engine_ids": calibration_engine_ids(opt)}
    return value


def _write_report(folder: Path, outputs: dict[str, Any], manifest: dict) -> str | None:
    """``report.html`` beside the outputs; a failure to render costs the report, not the results (returned, and in
    the manifest)."""
    from resotherm.reports.html_report import SLICED_OUTPUTS, render_report

    outputs = {f: (v if f in SLICED_OUTPUTS else _table(v)) for f, v in outputs.items()}
    try:
        (folder / REPORT_FILE).write_text(render_report(outputs, manifest), encoding="utf-8")
    except Exception as exc:  # a report bug must not lose a night's results
        return f"{type(exc).__name__}: {exc}"
    return None


def _fail(run: _Run, reason: str, details: str = "") -> None:
    """Keep the previous good set (if any) and put error.txt beside it, atomically."""
    import shutil

    result, final = run.result, run.final
    result.status, result.reason = "failed", reason
    tmp = new_folder(run.out_root, run.stem)
    if final.is_dir():
        for item in final.iterdir():
            if item.name != "error.txt" and item.is_file():
                shutil.copy2(item, tmp / item.name)
    (tmp / "error.txt").write_text(f"error: {result.recording}: {reason}\n" + (f"\n{details}" if details else ""))
    fsync_tree(tmp)
    publish(tmp, final)


def _table(value: Any) -> Any:
    """A stage's value as its consumers take it: a spilled table memory-mapped, anything else as it is."""
    return value.frame() if isinstance(value, ArrowFile) else value


def _write_output(path: Path, value: Any) -> None:
    if isinstance(value, ArrowFile) and path.suffix == ".parquet":
        value.write_parquet(path)
        return
    value = _table(value)
    if isinstance(value, FileOutput):
        value.write(path)
        return
    if isinstance(value, bytes):
        path.write_bytes(value)
        return
    if isinstance(value, str):
        path.write_text(value, encoding="utf-8")
        return
    if path.suffix == ".json":
        path.write_text(strict_json.dumps(value, indent=2) + "\n")
        return
    table = _output_frame(value)
    if path.suffix == ".parquet":
        table.write_parquet(path)
    else:
        table.write_csv(path)


def _execute(run: _Run) -> None:
    pipeline, keys, cache, opt, values, result = run.pipeline, run.keys, run.cache, run.opt, run.values, run.result
    # what must run: stages whose entry is missing (or all with --force)
    cached: dict[str, dict] = {}
    missing: list[str] = []
    for name in pipeline.order:
        entry = None if (opt.force or cache is None) else cache.get(keys[name])
        if entry is None:
            missing.append(name)
        else:
            cached[name] = entry
    for name, entry in cached.items():
        for out, value in entry.items():
            values[f"{name}.{out}"] = value
    result.from_cache = [n for n in pipeline.order if n in cached]
    result.explain += [f"{name}: {_explain_stage(name, keys, name in cached, opt, cache)}" for name in pipeline.order]
    needs_recording = [n for n in missing if any(r.startswith("recording.") for r in pipeline.stages[n].inputs.values())]
    if needs_recording:
        _read_recording(run, missing)
    # a value no later stage reads and no output file needs is dropped as soon as its last reader has run:
    # the intermediate tables of a long recording need not all be alive at once
    keep = set(pipeline.outputs.values())
    table_stages = [n for n in missing if pipeline.stages[n].spec.kind == "table"]
    last_use = {ref: i for i, n in enumerate(table_stages) for ref in pipeline.stages[n].inputs.values()}
    rows_stages = [n for n in missing if pipeline.stages[n].spec.kind == "rows"]
    if rows_stages:
        run.say("per-cycle chain")
        _run_rows(run, rows_stages, needed=keep | set(last_use))
    for ref in [r for r in values if r not in keep and r not in last_use]:
        del values[ref]  # cycle and rows outputs and cached values nobody still to run reads
    for i, name in enumerate(table_stages):
        st = pipeline.stages[name]
        run.say(f"stage {name}")
        t0 = time.perf_counter()
        # a spilled table is given as itself to an input the stage reads by slices (read, not mapped)
        args = {arg: values[ref] if arg in st.spec.sliced else _table(values[ref]) for arg, ref in st.inputs.items()}
        out = _call(name, st, args)
        del args
        _store(run, name, out, time.perf_counter() - t0)
        for ref in [r for r in values if r not in keep and last_use.get(r, -1) <= i]:
            del values[ref]


def _call(name: str, st, args: dict, **extra):
    try:
        return st.spec.function(**args, params=st.params, **extra)
    except STAGE_ERRORS as exc:
        raise StageFailure(name, str(exc)) from exc


def _store(run: _Run, name: str, out: dict, seconds: float) -> None:
    st, cache, values, result = run.pipeline.stages[name], run.cache, run.values, run.result
    if set(out) != set(st.spec.outputs):
        raise StageFailure(name, f"returned {sorted(out)}, its declaration says {sorted(st.spec.outputs)}")
    for o, v in out.items():
        values[f"{name}.{o}"] = v
    if cache is not None:
        try:
            cache.put(run.keys[name], out)
        except STAGE_ERRORS as exc:  # an output built as it is stored (traces.rrd) fails as its stage
            raise StageFailure(name, str(exc)) from exc
    result.executed.append(name)
    result.timings_s[name] = result.timings_s.get(name, 0.0) + seconds


def _read_recording(run: _Run, missing: list[str]) -> None:
    """The single pass: every missing cycle stage sees every pressure batch, and its columns go to a spill on disk
    as they come; then the recording tables."""
    pipeline, keys, cache, opt, values, pool = run.pipeline, run.keys, run.cache, run.opt, run.values, run.pool
    cycle_stages = [n for n in missing if pipeline.stages[n].spec.kind == "cycle"]
    rec_entry = None if (opt.force or cache is None or cycle_stages) else cache.get(make_key("inputs", keys.recording))
    if rec_entry is not None:
        values.update({f"recording.{k}": v for k, v in rec_entry.items()})
        values["recording.engine"] = EngineGeometry.from_metadata(values["recording.metadata"].get("engine", {}))
        return
    run.say("reading")
    rec = Recording(run.path)
    spills = {n: Spill(run.spill_dir / n) for n in cycle_stages}
    t_stage = {n: 0.0 for n in cycle_stages}
    tasks = _cycle_tasks(pipeline, cycle_stages)
    # the writers' imports while the workers compute (with no workers the pass has no time to spare)
    warm = start_imports([*REPORT_IMPORTS, *(m for s in pipeline.stages.values() for m in s.spec.imports)]) \
        if pool is not None and tasks else None
    batches = _batches(rec, values)
    batches_read = 0
    try:
        results = pool.map(tasks, batches, values) if pool is not None and tasks else (
            run_tasks(tasks, b, values) for b in batches)
        for outputs, seconds in results:
            batches_read += 1
            for name in cycle_stages:
                spills[name].append(outputs[name])
                t_stage[name] += seconds[name]
    finally:
        if pool is not None:
            pool.close(keep=opt.keep_workers)  # the workers' memory is not needed beyond the pass, but by a next recording
        if warm is not None:
            warm.join()
    if not batches_read and cycle_stages:
        count = rec.message_counts.get(contract.PRESSURE_TOPIC, 0)
        why = "; ".join(p.detail for p in rec.problems if p.channel == contract.PRESSURE_TOPIC)
        raise IngestError(rec.name, contract.PRESSURE_TOPIC, f"no usable pressure block in {count} messages"
                                                             + (f" ({why})" if why else ""))
    engine = values.get("recording.engine")
    if engine is None:
        engine = _engine(rec)
    info = {"recording": run.stem, "first_log_time_ns": rec.first_log_time_ns, "last_log_time_ns": rec.last_log_time_ns,
            "sha256": keys.recording, "problems": [p.as_dict() for p in rec.problems], "quality": rec.quality,
            "message_counts": dict(rec.message_counts)}
    tables = {"can": rec.can_tables(), "automation": rec.automation_windows(), "metadata": rec.metadata, "info": info}
    values.update({f"recording.{k}": v for k, v in tables.items()})
    values["recording.engine"] = engine
    rec.close()  # the raw CAN frames and the channels' times, now decoded: freed here, not when the collector runs
    del rec, batches, results
    release()
    if cache is not None:
        cache.put(make_key("inputs", keys.recording), tables)
    for name in cycle_stages:
        st = pipeline.stages[name]
        (output,) = st.spec.outputs
        _store(run, name, {output: spills.pop(name).close()}, t_stage[name])


def _run_rows(run: _Run, rows_stages: list[str], needed: set[str]) -> None:
    """The rows stages, chunk by chunk over each cylinder's cycles in time order, with each stateful stage's
    memory carried from chunk to chunk of the cylinder (a stage's ``state`` holds one cylinder's memory). Outputs
    a table stage or an output file reads are gathered in memory, in (cylinder, time) order; for the cache each
    chunk goes to a Parquet part on disk; the rest lives for one chunk."""
    pipeline, keys, cache, opt, values, result = run.pipeline, run.keys, run.cache, run.opt, run.values, run.result
    per_cycle = [ref for n in rows_stages for ref in pipeline.stages[n].inputs.values()
                 if not ref.startswith("recording.") and pipeline.stages[ref.split(".")[0]].spec.kind == "cycle"]
    cached_rows = [ref for n in rows_stages for ref in pipeline.stages[n].inputs.values()
                   if not ref.startswith("recording.") and ref.split(".")[0] not in rows_stages
                   and pipeline.stages[ref.split(".")[0]].spec.kind == "rows"]
    heights = {ref: values[ref].height for ref in per_cycle + cached_rows}  # a spilled table's from its footer
    if len(set(heights.values())) > 1:
        raise StageFailure(rows_stages[0], "the per-cycle tables it reads have different row counts: "
                           + ", ".join(f"{r} {h}" for r, h in heights.items()))
    if per_cycle:
        first = values[per_cycle[0]]
        cylinder, start, order = (), (), np.zeros(0, dtype=np.int64)
        if first.height:
            if not {"cylinder", "log_time_ns"} <= set(first.columns):
                raise StageFailure(rows_stages[0], f"{per_cycle[0]} has no cylinder and log_time_ns columns to order by")
            by = first.select("cylinder", "log_time_ns")  # of a spill, the two columns read
            cylinder, start = by["cylinder"].to_numpy(), by["log_time_ns"].to_numpy()
            order = np.lexsort((start, cylinder))
            del by
        del first
        same = (np.diff(np.asarray(cylinder)[order]) == 0) & (np.diff(np.asarray(start)[order]) == 0)
        if same.any():  # the per-cycle tables are joined on (cylinder, start time): it must name one block
            k = order[int(np.argmax(same))]
            raise StageFailure(rows_stages[0], f"{int(same.sum())} pressure blocks start at the same time as another "
                                               f"block of their cylinder (first: cylinder {cylinder[k]}, log time "
                                               f"{start[k]} ns), too far apart in the file to be dropped as repeats")
    else:
        order = np.arange(next(iter(heights.values()), 0))
    outputs = [f"{n}.{o}" for n in rows_stages for o in pipeline.stages[n].spec.outputs]
    gathered = {ref: [] for ref in outputs if ref in needed}  # in memory: what later stages and files read
    parts = {ref: TableParts(run.spill_dir / ref) for ref in outputs if cache is not None}  # to disk: the cache
    step = max(1, int(opt.batch_cycles))
    # each cylinder's cycles, chunk by chunk: (position in order, rows, part number); cylinders are independent
    # (a stateful stage's memory is its cylinder's), so they run two at a time: the stages spend most of a chunk
    # in NumPy and polars with the GIL released
    cut = np.flatnonzero(np.diff(np.asarray(cylinder)[order]) != 0) + 1 if per_cycle and order.size else []
    bounds = np.concatenate([[0], cut, [order.size]]).astype(int)
    numbered, number = [], 0
    for a, hi in zip(bounds[:-1], bounds[1:]):
        numbered.append([])
        for lo in range(a, max(hi, a + 1), step):  # an empty recording: one empty chunk
            numbered[-1].append((lo, order[lo : min(lo + step, hi)], number))
            number += 1
    for ref in set(per_cycle):
        if isinstance(values[ref], ArrowFile):
            values[ref].open()  # before the threads share it

    def run_cylinder(chunks) -> tuple[list[dict], dict[str, float]]:
        states = {name: {} for name in rows_stages if pipeline.stages[name].spec.stateful}
        seconds = dict.fromkeys(rows_stages, 0.0)
        kept = []
        for lo, rows, number in chunks:
            chunk = {ref: (values[ref].take(rows) if isinstance(values[ref], ArrowFile) else take_rows(values[ref], rows))
                     for ref in set(per_cycle)}
            chunk.update({ref: values[ref].slice(lo, rows.size) for ref in set(cached_rows)})
            for name in rows_stages:
                st = pipeline.stages[name]
                args = {arg: chunk.get(ref, values.get(ref)) for arg, ref in st.inputs.items()}
                t0 = time.perf_counter()
                out = _call(name, st, args, **({"state": states[name]} if name in states else {}))
                seconds[name] += time.perf_counter() - t0
                if set(out) != set(st.spec.outputs):
                    raise StageFailure(name, f"returned {sorted(out)}, its declaration says {sorted(st.spec.outputs)}")
                for o, v in out.items():
                    if v.height != rows.size:
                        raise StageFailure(name, f"returned {v.height} rows for a chunk of {rows.size} cycles")
                    ref = f"{name}.{o}"
                    chunk[ref] = v
                    if ref in parts:
                        parts[ref].put(number, v)
            kept.append({ref: chunk[ref] for ref in gathered})
        return kept, seconds

    seconds = dict.fromkeys(rows_stages, 0.0)
    with cf.ThreadPoolExecutor(min(2, len(numbered)) or 1, thread_name_prefix="rows") as pool:
        for kept, took in pool.map(run_cylinder, numbered):  # in cylinder order; the first failure raises
            for chunk in kept:
                for ref, v in chunk.items():
                    gathered[ref].append(v)
            for name, t in took.items():
                seconds[name] += t
    release()  # the chunks' memory, freed, back to the system before the table stages and the writers
    for name in rows_stages:
        st = pipeline.stages[name]
        values.update({f"{name}.{o}": pl.concat(gathered.pop(f"{name}.{o}"), rechunk=True) for o in st.spec.outputs
                       if f"{name}.{o}" in gathered})
        if cache is not None:
            cache.put(keys[name], {o: parts[f"{name}.{o}"] for o in st.spec.outputs})
        result.executed.append(name)
        result.timings_s[name] = seconds[name]


def _batches(rec: Recording, values: dict) -> Iterator[PressureBatch]:
    """The recording's pressure batches; the engine geometry is known from the first."""
    for batch in rec.stream():
        if "recording.engine" not in values:
            values["recording.engine"] = _engine(rec)
        yield batch


def _workers(opt: RunOptions, path: Path, tasks: list[CycleTask]) -> bool:
    """Whether the cycle stages go to worker processes: asked for, a recording long enough, and stages that read
    nothing but the batch and the engine (what a worker is given)."""
    return (opt.cycle_workers > 0 and path.stat().st_size >= opt.parallel_min_bytes
            and not multiprocessing.current_process().daemon  # a dask or pool worker may not start processes
            and all(ref in ("recording.pressure", "recording.engine") for t in tasks for ref in t.inputs.values()))


def _engine(rec: Recording) -> EngineGeometry:
    meta = rec.metadata.get("engine")
    if meta is None:
        raise IngestError(rec.name, "metadata engine", "the recording has no 'engine' metadata record "
                                                       "(before its first pressure block)")
    try:
        return EngineGeometry.from_metadata(meta)
    except ValueError as exc:
        raise IngestError(rec.name, "metadata engine", str(exc)) from None
