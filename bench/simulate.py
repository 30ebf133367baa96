"""Benchmark: simulate one hour of WLTP-like test (4 cylinders, about 50,000 engine cycles).

Prints the wall time, the speed against real time, the file size and the message counts,
and (``--compare-jobs``) the same for a shorter run with 1 and 2 worker processes, so the
parallel speed-up is measured in the same run. Run by hand, not in CI:

    .venv/bin/python bench/simulate.py                 # the hour, --jobs 2
    .venv/bin/python bench/simulate.py --duration-s 300 --compare-jobs
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

from resotherm.recordings.simulator.writer import SimulationOptions, simulate


def run(duration_s: float, jobs: int, out: Path) -> dict:
    start = time.perf_counter()
    record = simulate(SimulationOptions(test="wltp", out=out, duration_s=duration_s, seed=11, jobs=jobs))
    record["wall_s"] = time.perf_counter() - start
    return record


def report(label: str, duration_s: float, r: dict) -> None:
    c = r["counts"]
    print(f"{label}: {duration_s:.0f} s of test in {r['wall_s']:.1f} s wall ({duration_s / r['wall_s']:.1f} x real time); "
          f"{c['pressure']} pressure blocks ({c['pressure'] / 4:.0f} engine cycles), {c['can']} CAN frames; "
          f"file {r['file_bytes'] / 1e9:.2f} GB ({r['file_bytes'] / max(c['pressure'], 1) / 1e3:.1f} kB per block)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration-s", type=float, default=3600.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--compare-jobs", action="store_true", help="also time 1 vs 2 workers on the same duration")
    parser.add_argument("--keep", type=Path, default=None, help="keep the recording at this path")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "hour.mcap"
        if args.compare_jobs:
            one = run(args.duration_s, 1, Path(tmp) / "one.mcap")
            report("jobs 1", args.duration_s, one)
        r = run(args.duration_s, args.jobs, out)
        report(f"jobs {args.jobs}", args.duration_s, r)
        if args.compare_jobs:
            print(f"speed-up jobs {args.jobs} / jobs 1: {one['wall_s'] / r['wall_s']:.2f} x")
        print(f"goal: one hour under 300 s -> {'met' if args.duration_s < 3600 or r['wall_s'] < 300 else 'NOT met'}")
        print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
              f"workers: {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
