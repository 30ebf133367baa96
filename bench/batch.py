"""Benchmark: a batch of 8 recordings through the real pipeline, 1 process vs 2 vs Dask with 1 and 2 workers.

Prints each executor's wall time and speed-up over one process, Dask with 2 workers against Dask with
one (goal >= 1.8 x; the cluster's start in both), the same against a cluster already running (connected
through its scheduler file, as a ``dask scheduler`` + ``dask worker`` deployment is), and
the time of a cached rerun of the same batch (goal < 2 s). The recordings (8 x 120 s,
1200-2800 rpm) are simulated once into ``bench/out/batch/``. Run by hand:

    .venv/bin/python bench/batch.py
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from resotherm.recordings.simulator.writer import SimulationOptions, simulate
from resotherm.runner.batch import run_batch
from resotherm.runner.execute import RunOptions, run_recording
from resotherm.runner.pipeline import load

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "out" / "batch"


def recordings(n: int, duration_s: float) -> list[Path]:
    OUT.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        path = OUT / f"rec{i}.mcap"
        if not path.exists():
            simulate(SimulationOptions(test="free", out=path, duration_s=duration_s, seed=100 + i,
                                       speed_rpm=1200.0 + 200.0 * i, bmep_bar=4.0 + i, jobs=2))
        paths.append(path)
    return paths


def _spin(n: int) -> float:
    """Pure-Python work of a fixed size: the machine's parallel ceiling, measured in the same run."""
    x = 0.0
    for i in range(n):
        x += (i % 7) * 0.5
    return x


def ceiling(n: int = 20_000_000) -> float:
    import concurrent.futures as cf
    import multiprocessing

    start = time.perf_counter()
    _spin(n), _spin(n)
    serial = time.perf_counter() - start
    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(time.sleep, [1.0, 1.0]))  # both workers started and idle before timing
        start = time.perf_counter()
        list(pool.map(_spin, [n, n]))
        parallel = time.perf_counter() - start
    return serial / parallel


def _one(path: Path) -> float:
    """One recording through the pipeline in this process (no cache), seconds."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        run_recording(load(ROOT / "pipeline.yaml"), path, Path(tmp), RunOptions(cache_root=None))
        return time.perf_counter() - start


def workload_ceiling(path: Path) -> float:
    """The same recording twice: one after the other against two processes at once (both started and warm): the
    ceiling of this machine for this work, memory bandwidth and caches included, which pure Python does not load."""
    import concurrent.futures as cf
    import multiprocessing

    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(_one, [path, path]))  # warm: imports, page cache
        serial = sum(pool.submit(_one, path).result() for _ in range(2))
        start = time.perf_counter()
        list(pool.map(_one, [path, path]))
        return serial / (time.perf_counter() - start)


def timed(pipeline, paths, out: Path, executor: str, jobs: int, scheduler_file: str | None = None) -> tuple[float, dict]:
    start = time.perf_counter()
    summary = run_batch(pipeline, paths, out, RunOptions(cache_root=None), executor=executor, jobs=jobs,
                        scheduler_file=scheduler_file)
    return time.perf_counter() - start, summary


def _warm() -> None:
    import scipy.signal  # noqa: F401  what a worker's first task spends its imports on

    import resotherm.stages.registry  # noqa: F401


def running_cluster(pipeline, paths, out: Path, workers: int, tmp: Path) -> float:
    """The batch against a cluster that is already up, as a ``dask scheduler`` + ``dask worker`` deployment is:
    connected through its scheduler file, its workers warm; the cluster's start is not in the time."""
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        scheduler_file = str(tmp / f"scheduler-{workers}.json")
        client.write_scheduler_file(scheduler_file)
        client.run(_warm)
        seconds, summary = timed(pipeline, paths, out, "dask", workers, scheduler_file)
    assert summary["counts"]["ok"] == len(paths), summary["counts"]
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=8)
    parser.add_argument("--duration-s", type=float, default=120.0)
    args = parser.parse_args()
    paths = recordings(args.recordings, args.duration_s)
    size = sum(p.stat().st_size for p in paths) / 1e6
    pipeline = load(ROOT / "pipeline.yaml")
    print(f"machine: {os.cpu_count()} cores; {len(paths)} recordings, {size:.0f} MB")
    print(f"baseline: two pure-Python loops in 2 processes run {ceiling():.2f} x faster than one after the other "
          "(the ceiling of this machine)")
    print(f"baseline: the same recording twice in 2 processes runs {workload_ceiling(paths[-1]):.2f} x faster than one "
          "after the other (this workload's ceiling: memory bandwidth and caches are shared)")
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for label, executor, jobs in (("1 process", "local", 1), ("2 processes", "process", 2),
                                      ("dask, 1 worker", "dask", 1), ("dask, 2 workers", "dask", 2)):
            out = Path(tmp) / label.replace(" ", "_").replace(",", "")
            seconds, summary = timed(pipeline, paths, out, executor, jobs)
            assert summary["counts"]["ok"] == len(paths), summary["counts"]
            results[label] = seconds
            print(f"{label:>16}: {seconds:6.2f} s  ({results['1 process'] / seconds:.2f} x one process)")
        out = Path(tmp) / "1_process"
        seconds, summary = timed(pipeline, paths, out, "local", 1)
        assert summary["counts"]["cached"] == len(paths), summary["counts"]
        print(f"cached rerun of the batch: {seconds:.3f} s (goal < 2 s)")
        dask = results["dask, 1 worker"] / results["dask, 2 workers"]
        print(f"dask, 2 workers against 1 worker (the cluster's start in both): {dask:.2f} x (goal >= 1.8 x)")
        print(f"process pool, 2 against 1 process: {results['1 process'] / results['2 processes']:.2f} x")
        running = {n: running_cluster(pipeline, paths, Path(tmp) / f"running_{n}", n, Path(tmp)) for n in (1, 2)}
        print(f"dask against a running cluster (scheduler file, warm workers): 1 worker {running[1]:.2f} s, "
              f"2 workers {running[2]:.2f} s: {running[1] / running[2]:.2f} x")
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
