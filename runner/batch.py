"""A batch: every recording of a run, through the chosen executor, and the batch summary.

Executors give identical results: ``local`` (in this process, one recording after the
other), ``process`` (a process pool over recordings, ``--jobs N``) and ``dask`` (a
distributed cluster: ``--scheduler-file`` connects to a running ``dask scheduler`` /
``dask worker`` deployment, otherwise a ``LocalCluster`` of ``--jobs`` workers).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import time
from dataclasses import asdict, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable

import polars as pl

from resotherm.reports import strict_json
from resotherm.reports.atomic import write_atomic

from . import catalog
from .execute import RecordingResult, RunOptions, run_recording
from .outputs import safe_stem
from .parallel import close_idle, numpy_friendly_allocator
from .pipeline import Pipeline

EXECUTORS = ("local", "process", "dask")


def find_recordings(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Every ``.mcap`` given, folders searched recursively; sorted, without duplicates."""
    found: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if p.is_dir():
            for f in sorted(p.rglob("*.mcap")):
                if f.is_file() and not any(part.startswith(".") for part in f.relative_to(p).parts):
                    found[f.resolve()] = None
        else:
            found[p.resolve() if p.exists() else p] = None
    return list(found)


def _task(pipeline: Pipeline, path: Path, out_root: Path, opt: RunOptions) -> RecordingResult:
    opt = RunOptions(**{**asdict(opt), "progress": None})
    return run_recording(pipeline, path, out_root, opt)


def run_batch(pipeline: Pipeline, recordings: list[Path], out_root: Path, opt: RunOptions, executor: str = "local",
              jobs: int = 1, scheduler_file: str | None = None,
              on_result: Callable[[RecordingResult], None] | None = None) -> dict:
    """Process ``recordings`` into ``out_root``; writes ``out_root/batch.json`` and returns it."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}: local, process or dask")
    stems: dict[str, Path] = {}
    for r in recordings:
        stem = safe_stem(r)
        if stem in stems and stems[stem] != r:
            raise ValueError(f"{r} and {stems[stem]} would both write {out_root / stem}: rename one of them")
        stems[stem] = r
    out_root.mkdir(parents=True, exist_ok=True)
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    results: list[RecordingResult] = []

    catalog_errors: list[str] = []

    def done(res: RecordingResult) -> None:
        results.append(res)
        try:  # the catalogue is written here, in the batch's own process, one file per recording
            catalog.update(out_root, res.stem, res.status, res.reason)
        except (OSError, ValueError, pl.exceptions.PolarsError) as exc:
            catalog_errors.append(f"{res.stem}: catalogue not updated: {exc}")
        if on_result:
            on_result(res)

    if executor == "local" or len(recordings) <= 1 and executor != "dask":
        try:  # one recording after the other: each but the last leaves its cycle workers to the next
            for i, r in enumerate(recordings):
                done(run_recording(pipeline, r, out_root, replace(opt, keep_workers=i < len(recordings) - 1)))
        finally:
            close_idle()
    elif executor == "process":
        # spawn, not fork: a fork of a process whose polars / BLAS thread pools already run can deadlock
        with cf.ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_task, pipeline, r, out_root, opt) for r in largest_first(recordings)]
            for f in cf.as_completed(futures):
                done(f.result())
    else:
        _run_dask(pipeline, recordings, out_root, opt, jobs, scheduler_file, done)
    order = {str(r): i for i, r in enumerate(recordings)}
    results.sort(key=lambda r: order.get(r.recording, 0))
    summary = {
        "started_at": started.isoformat(timespec="seconds"),
        "seconds": round(time.perf_counter() - t0, 3),
        "pipeline": str(pipeline.path), "pipeline_hash": pipeline.text_hash,
        "executor": executor, "jobs": jobs,
        "counts": {s: sum(1 for r in results if r.status == s) for s in ("ok", "cached", "failed")},
        "recordings": [asdict(r) for r in results],
    }
    try:
        _, health = write_trends(out_root)
    except Exception as exc:  # noqa: BLE001  the pages must not cost the night its batch.json
        health = [{"message": f"trends.html not written: {type(exc).__name__}: {exc}"}]
    summary["warnings"] = catalog_errors + [w["message"] for w in health]
    write_atomic(out_root / "batch.json", strict_json.dumps(summary, indent=2) + "\n")
    try:
        write_atomic(out_root / "index.html", _index(summary, out_root))
    except Exception as exc:  # noqa: BLE001  batch.json is written: say what is missing
        summary["warnings"].append(f"index.html not written: {type(exc).__name__}: {exc}")
        write_atomic(out_root / "batch.json", strict_json.dumps(summary, indent=2) + "\n")
    return summary


def write_plotly_js(out_root: Path) -> None:
    """``RESULTS/plotly.min.js``, once per results folder: every report refers to it as ``../plotly.min.js``."""
    from resotherm.reports.figures import write_plotly_js as write

    write(out_root)


def write_trends(out_root: Path, rec: pl.DataFrame | None = None, unreadable: list[str] | None = None
                 ) -> tuple[Path, list[dict]]:
    """``RESULTS/trends.html`` from the whole catalogue (``rec`` if already read, with the files it could not read),
    its health warnings on top; returns the page and the warnings."""
    from resotherm.reports.trends import render_trends

    if rec is None:
        unreadable = []
        rec = catalog.read_catalog(out_root, problems=unreadable)
    health = [{"message": m} for m in unreadable or []] + catalog.health(rec)
    write_plotly_js(out_root)
    path = out_root / "trends.html"
    write_atomic(path, render_trends(rec, catalog.count_points(out_root), health))
    return path, health


def _index(summary: dict, out_root: Path) -> str:
    """``index.html``: the batch's recordings with their problems and key figures (from each summary.json and
    recording.json that exists), a link to each report that exists and to trends.html."""
    from resotherm.reports.html_report import render_index

    write_plotly_js(out_root)  # before the index links the reports that need it
    summaries, recordings, reports = {}, {}, set()
    for r in summary["recordings"]:
        folder = out_root / r["stem"]
        for name, into in (("summary.json", summaries), ("recording.json", recordings)):
            try:
                into[r["stem"]] = json.loads((folder / name).read_text())
            except (OSError, ValueError):
                pass  # failed before any result: the index says so
        if (folder / "report.html").is_file():
            reports.add(r["stem"])
    return render_index(summary, summaries, recordings, reports, trends=(out_root / "trends.html").is_file())


def largest_first(recordings: list[Path]) -> list[Path]:
    """The longest jobs first, so that the last to finish is a short one (the workers end together)."""
    def size(p: Path) -> int:
        try:
            return p.stat().st_size
        except OSError:
            return 0
    return sorted(recordings, key=size, reverse=True)


def _dask_task(pipeline: Pipeline, path: Path, out_root: Path, opt: RunOptions) -> RecordingResult:
    numpy_friendly_allocator()  # dask's nanny started this worker with MALLOC_TRIM_THRESHOLD_=65536
    return _task(pipeline, path, out_root, opt)


def _run_dask(pipeline, recordings, out_root, opt, jobs, scheduler_file, done) -> None:
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler_file:
        client = Client(scheduler_file=scheduler_file, timeout="30s")
    else:
        cluster = LocalCluster(n_workers=max(1, jobs), threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = [client.submit(_dask_task, pipeline, r, out_root, opt, pure=False) for r in largest_first(recordings)]
        for f in as_completed(futures):
            done(f.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
