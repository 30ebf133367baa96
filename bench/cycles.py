"""Benchmark: the whole per-cycle chain on one core against the ingest floor of the same file.

Prints, in one run: (a) the plain python-mcap read of every message (the floor of issue 3),
(b) ``resotherm run`` of ``pipeline.yaml`` on the file (one process, no cache), (c) cycles per
second and the ratio b / a (goal: the chain adds at most 30 % to ingest, b / a <= 1.3).

    .venv/bin/python bench/cycles.py [--recording FILE]
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "out"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", type=Path, default=None)
    args = parser.parse_args()
    from mcap.reader import make_reader

    from resotherm.runner.execute import RunOptions, run_recording
    from resotherm.runner.pipeline import load

    path = args.recording
    if path is None:
        from resotherm.recordings import bench_recording

        path = bench_recording(OUT)
    start = time.perf_counter()
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    floor = time.perf_counter() - start
    pipeline = load(ROOT / "pipeline.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        res = run_recording(pipeline, path, Path(tmp), RunOptions(cache_root=None))
        chain = time.perf_counter() - start
        assert res.status == "ok", res.reason
        import polars as pl

        cycles = pl.read_parquet(Path(tmp) / res.stem / "cycles.parquet").height
    print(f"recording: {path} ({path.stat().st_size / 1e6:.0f} MB, {n} messages)")
    print(f"(a) floor, plain mcap reader: {floor:.2f} s")
    print(f"(b) resotherm run, {len(pipeline.stages)} stages: {chain:.2f} s; per stage: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in sorted(res.timings_s.items(), key=lambda kv: -kv[1])))
    print(f"(c) {cycles} cycles (cylinder blocks): {cycles / chain:.0f} per second; ratio b / a = {chain / floor:.2f} "
          "(goal <= 1.3)")


if __name__ == "__main__":
    main()
