"""Benchmark: what the outputs for engineers cost on a 5,000-cycle recording (the one of ``bench/cycles.py``).

Runs ``resotherm run --export mdf4`` (default ``--rrd summary``) in a fresh process and prints the size of
``traces.rrd``, ``report.html``, ``blocks.parquet`` and ``results.mf4``, the time of the stages that write
them against the whole run, and the run's peak RSS.

    .venv/bin/python bench/reports.py [--recording FILE]
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", type=Path, default=None)
    args = parser.parse_args()
    path = args.recording
    if path is None:
        from resotherm.recordings import bench_recording

        path = bench_recording(OUT)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([*RESOTHERM, "run", str(path), "--out", tmp, "--no-cache", "--quiet", "--export", "mdf4"], check=True)
        wall = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        folder = next(p for p in Path(tmp).iterdir() if p.is_dir() and not p.name.startswith("."))
        manifest = json.loads((folder / "manifest.json").read_text())
        summary = json.loads((folder / "summary.json").read_text())
        print(f"recording: {path} ({summary['cycles']} cycles, i.e. cylinder blocks)")
        for name in ("traces.rrd", "report.html", "blocks.parquet", "results.mf4", "cycles.parquet", "temperatures.parquet"):
            print(f"  {name:22s} {(folder / name).stat().st_size / 1e6:8.2f} MB")
        stages = manifest["stages"]
        for name in ("trace_blocks", "traces", "mdf4_export"):
            print(f"  stage {name:16s} {stages[name]['wall_s']:6.2f} s")
        print(f"whole run {wall:.1f} s, peak RSS {rss:.0f} MB")


if __name__ == "__main__":
    main()
