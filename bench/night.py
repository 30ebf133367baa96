"""Benchmark: a night of several recordings through ``resotherm run`` in one call, the default options (issue 22).

A test cell writes many short recordings; each one's fixed costs (spawning and importing the cycle workers, the
tail) weigh on a night more than its length does. This copies one recording ``--count`` times (the same file,
so that every run does the same work) and times, in fresh processes each:

(a) ``resotherm run --no-cache`` over one copy, and (b) over all ``--count`` copies in one call, with the default
traces and no export; wall time and the machine's busy CPU time (``/proc/stat``: the run, its workers and its fork
server; the machine should be otherwise idle);
(c) per recording of the night against the single run: wall and CPU, and what the night saves against
``--count`` single runs.

The recording is ``bench/out/hour/wltp-150s.mcap`` (``bench/hour.py --base-s 150`` makes it) unless ``--recording``
names another; it must be above ``RunOptions.parallel_min_bytes`` (64 MiB) for the cycle workers to start. Kept in
``bench/results/night.json`` (or ``--name``); nothing is judged (there is no goal for this figure in the issue beyond the
ratios of ``bench/hour.py``).

    .venv/bin/python bench/night.py [--count 4] [--repeat 2] [--recording PATH] [--name NAME]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

import argparse  # noqa: E402
import os  # noqa: E402
import runpy  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

write_result = runpy.run_path(str(HERE / "bench_results.py"))["write_result"]
RESOTHERM = str(Path(sys.executable).parent / "resotherm")


def machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy (``/proc/stat``: user, nice, system, irq, softirq): what a run
    and every process it started used, the fork server's workers among them (not children the run waits for,
    so ``os.times`` misses them). The machine should be otherwise idle."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in fields[:7])
    return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")


def timed_run(paths: list[Path], out: Path) -> dict:
    """One ``resotherm run --no-cache`` over ``paths`` in a fresh process: wall seconds and the machine's busy CPU
    seconds, counted until 1.5 s after the run (its fork server ends when it does)."""
    shutil.rmtree(out, ignore_errors=True)
    busy = machine_busy_s()
    start = time.perf_counter()
    done = subprocess.run([RESOTHERM, "run", "--no-cache", "--quiet", "--out", str(out), *map(str, paths)],
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    time.sleep(1.5)
    cpu = machine_busy_s() - busy
    if done.returncode != 0:
        raise SystemExit(f"resotherm run failed ({done.returncode}): {done.stderr.strip()}")
    return {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=4, help="recordings in the night")
    parser.add_argument("--repeat", type=int, default=2, help="runs of each, alternated; the best is kept")
    parser.add_argument("--recording", type=Path, default=HERE / "out" / "hour" / "wltp-150s.mcap")
    parser.add_argument("--name", default="night", help="the kept result's name (bench/results/NAME.json)")
    args = parser.parse_args()
    if not args.recording.is_file():
        raise SystemExit(f"{args.recording}: not found (bench/hour.py --base-s 150 --growth 1 makes it)")
    with tempfile.TemporaryDirectory() as tmp:
        copies = []
        for i in range(args.count):
            copies.append(Path(tmp) / f"night-{i}.mcap")
            shutil.copyfile(args.recording, copies[-1])
        single, night = [], []
        for _ in range(args.repeat):  # alternated: the machine's drift falls on both
            single.append(timed_run(copies[:1], Path(tmp) / "single"))
            night.append(timed_run(copies, Path(tmp) / "night"))
    one = min(single, key=lambda r: r["wall_s"])
    all_ = min(night, key=lambda r: r["wall_s"])
    n = args.count
    figures = {
        "recording": str(args.recording.relative_to(HERE.parent) if args.recording.is_relative_to(HERE.parent)
                         else args.recording),
        "recording_MB": round(args.recording.stat().st_size / 1e6, 1), "count": n,
        "single": one, "night": all_, "single_all": single, "night_all": night,
        "night_per_recording_wall_s": round(all_["wall_s"] / n, 3),
        "night_per_recording_cpu_s": round(all_["cpu_s"] / n, 3),
        "night_over_single_runs_wall": round(all_["wall_s"] / (n * one["wall_s"]), 3),
        "night_over_single_runs_cpu": round(all_["cpu_s"] / (n * one["cpu_s"]), 3),
    }
    print(f"one recording ({figures['recording_MB']} MB): {one['wall_s']:.1f} s wall, {one['cpu_s']:.1f} s CPU")
    print(f"{n} in one call: {all_['wall_s']:.1f} s wall, {all_['cpu_s']:.1f} s CPU; per recording "
          f"{figures['night_per_recording_wall_s']:.1f} s wall, {figures['night_per_recording_cpu_s']:.1f} s CPU; "
          f"against {n} single runs {figures['night_over_single_runs_wall']:.2f} x wall, "
          f"{figures['night_over_single_runs_cpu']:.2f} x CPU")
    print(f"wrote {write_result(args.name, figures)}")


if __name__ == "__main__":
    main()
