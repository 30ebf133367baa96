"""Benchmark: a batch of 8 recordings through the real pipeline, 1 process vs 2 vs Dask with 1 and 2 workers.

Prints each executor's wall time and speed-up over one process, Dask with 2 workers against Dask with
one (the cluster's start in both) as a share of this workload's own ceiling measured in the same run (the same
recording twice in two warm processes against one after the other; goal >= 90 %, issue 22), the same against a
cluster already running (connected through its scheduler file, as a ``dask scheduler`` + ``dask worker``
deployment is), and the time of a cached rerun of the same batch (goal < 2 s), in this process and as
``resotherm run`` in a fresh one (its start and imports in the time). The recordings (8 x 120 s, 1200-2800 rpm)
are simulated once into ``bench/out/batch/``. Kept in ``bench/results/batch.json``; the exit status is 1 when a
goal is missed. Run by hand:

    .venv/bin/python bench/batch.py
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


import argparse
import os
import runpy
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from resotherm.recordings.simulator.writer import SimulationOptions, simulate
from resotherm.runner.batch import run_batch
from resotherm.runner.execute import RunOptions, run_recording
from resotherm.runner.pipeline import load

ROOT = Path(__file__).resolve().parents[1]
judge = runpy.run_path(str(Path(__file__).resolve().parent / "bench_results.py"))["judge"]
GOALS = {"cached_rerun_s": 2.0, "dask_share_of_ceiling": 0.90}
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
    machine, workload = ceiling(), workload_ceiling(paths[-1])
    print(f"baseline: two pure-Python loops in 2 processes run {machine:.2f} x faster than one after the other "
          "(the ceiling of this machine)")
    print(f"baseline: the same recording twice in 2 processes runs {workload:.2f} x faster than one "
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
        cached, summary = timed(pipeline, paths, out, "local", 1)
        assert summary["counts"]["cached"] == len(paths), summary["counts"]
        print(f"cached rerun of the batch: {cached:.3f} s (goal < {GOALS['cached_rerun_s']:g} s)")
        cli = cli_cached_rerun(paths, out)
        print(f"cached rerun of the batch as resotherm run in a fresh process (its start and imports in it): {cli:.3f} s")
        dask = results["dask, 1 worker"] / results["dask, 2 workers"]
        print(f"dask, 2 workers against 1 worker (the cluster's start in both): {dask:.2f} x, {dask / workload:.0%} of "
              "this workload's ceiling")
        print(f"process pool, 2 against 1 process: {results['1 process'] / results['2 processes']:.2f} x")
        running = {n: running_cluster(pipeline, paths, Path(tmp) / f"running_{n}", n, Path(tmp)) for n in (1, 2)}
        warm = running[1] / running[2]  # warm workers, as the ceiling's two processes are
        print(f"dask against a running cluster (scheduler file, warm workers): 1 worker {running[1]:.2f} s, "
              f"2 workers {running[2]:.2f} s: {warm:.2f} x, {warm / workload:.0%} of this workload's ceiling (goal >= "
              f"{GOALS['dask_share_of_ceiling']:.0%})")
        shutil.rmtree(tmp, ignore_errors=True)
    figures = {"recordings": len(paths), "duration_s": args.duration_s, "recordings_MB": round(size, 1), "goals": GOALS,
               "machine_ceiling": round(machine, 3), "workload_ceiling": round(workload, 3),
               "seconds": {k: round(v, 3) for k, v in results.items()},
               "dask_2_over_1_cluster_start": round(dask, 3), "dask_share_of_ceiling_cluster_start": round(dask / workload, 3),
               "dask_2_over_1": round(warm, 3), "dask_share_of_ceiling": round(warm / workload, 3),
               "process_2_over_1": round(results["1 process"] / results["2 processes"], 3),
               "running_cluster_s": {str(n): round(v, 3) for n, v in running.items()},
               "cached_rerun_s": round(cached, 3), "cached_rerun_cli_s": round(cli, 3)}
    # judge's checks are "lower is better": the share of the ceiling enters as its shortfall below 1
    judge("batch", figures, [("cached rerun s", cached, GOALS["cached_rerun_s"]),
                             ("dask (running cluster) share of the workload ceiling, shortfall", 1.0 - warm / workload,
                              round(1.0 - GOALS["dask_share_of_ceiling"], 6))])


def cli_cached_rerun(paths: list[Path], out: Path) -> float:
    """``resotherm run`` over the batch into ``out`` in a fresh process, seconds, once its own first run there (the
    command line's options, not this process's) has made every result current."""
    cmd = [str(Path(sys.executable).parent / "resotherm"), "run", *map(str, paths), "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


if __name__ == "__main__":
    main()
