"""Benchmark: a full test hour on one machine (issue "Scale"): read floor, whole run, memory, real-time factor.

Generates (once, into ``bench/out/hour/``) a one-hour WLTP-like recording with the simulator (two WLTCs
back to back; 4 cylinders), or with ``--small`` a short variant (75 s of WLTP, about 3,800 blocks), then in one go
prints: (a) the raw MCAP read floor (python-mcap, every message), (b) the whole ``resotherm run`` with
``--rrd summary`` in a fresh process (no cache), (c) the ratio b / a, (d) the run's peak RSS, (e) its
speed against real time (test duration / processing time). Goals: ratio <= 1.5, peak RSS < 1 GiB,
>= 60 x real time on a 2-core machine.

    .venv/bin/python bench/hour.py [--small]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

OUT = HERE / "out" / "hour"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]


def _tree(pid: int) -> list[int]:
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return [pid]
    return [pid, *(q for c in children for q in _tree(int(c)))]


def _tree_MB(pids: list[int]) -> float:
    """The process tree's memory: each process's private resident pages (statm resident - shared), plus the largest
    shared part once (the libraries every process maps). statm is a counter read; a PSS sample would walk page
    tables and slow the run it measures."""
    private, shared = 0, 0
    for pid in pids:
        try:
            resident, share = (int(v) for v in Path(f"/proc/{pid}/statm").read_text().split()[1:3])
        except (OSError, ValueError):
            continue
        private += resident - share
        shared = max(shared, share)
    return (private + shared) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--small", action="store_true", help="a short variant (75 s of WLTP, about 3,800 blocks) for regressions")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    duration = 75.0 if args.small else 3600.0
    path = OUT / ("wltp-5000.mcap" if args.small else "wltp-hour.mcap")
    if not path.exists():
        t0 = time.perf_counter()
        subprocess.run([*RESOTHERM, "simulate", "--test", "wltp", "--duration-s", f"{duration:g}", "--seed", "60", "--jobs", "2",
                        "--out", str(path), "--quiet"], check=True)
        print(f"simulated {path.name} in {time.perf_counter() - t0:.0f} s")
    from mcap.reader import make_reader

    floors = []
    for _ in range(2):  # the best of two: the floor is what the file costs at least
        t0 = time.perf_counter()
        with open(path, "rb") as f:
            n = sum(1 for _ in make_reader(f).iter_messages())
        floors.append(time.perf_counter() - t0)
    floor = min(floors)
    runs, pss = {}, {}
    for workers in ("auto", "0"):  # worker processes for the per-block stages (the default), and all in one process
        with tempfile.TemporaryDirectory() as tmp:
            extra = [] if workers == "auto" else ["--cycle-workers", workers]
            t0 = time.perf_counter()
            run = subprocess.Popen([*RESOTHERM, "run", str(path), "--out", tmp, "--no-cache", "--quiet", "--rrd", "summary",
                                    *extra])
            tree_pss = 0.0
            while run.poll() is None:  # the workers' memory too
                tree_pss = max(tree_pss, _tree_MB(_tree(run.pid)))
                time.sleep(0.25)
            runs[workers] = time.perf_counter() - t0
            if run.returncode:
                raise SystemExit(f"resotherm run failed with exit status {run.returncode}")
            pss[workers] = tree_pss
            summary = json.loads(next(Path(tmp).glob("*/summary.json")).read_text())
        if workers == "auto":
            rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # the first child: the default run
    run = runs["auto"]
    print(f"recording {path.name}: {path.stat().st_size / 1e9:.2f} GB, {n} messages, {summary['cycles']} cycles (cylinder blocks), "
          f"{duration:g} s of test")
    print(f"(a) read floor (python-mcap, every message, best of {len(floors)}): {floor:.1f} s")
    mode = (f"per-block stages in {os.cpu_count()} worker processes" if path.stat().st_size >= 64 << 20
            else "under 64 MB: no worker processes")
    print(f"(b) resotherm run --rrd summary: {run:.1f} s ({mode}; with --cycle-workers 0: {runs['0']:.1f} s, "
          f"{runs['0'] / run:.2f} x)")
    print(f"(c) ratio b / a = {run / floor:.2f} (goal <= 1.5)")
    print(f"(d) peak RSS of the run: {rss:.0f} MB (goal < 1024); with its worker processes, the process tree's peak "
          f"{pss['auto']:.0f} MB (in one process: {pss['0']:.0f} MB)")
    print(f"(e) {duration / run:.1f} x real time (goal >= 60)")


if __name__ == "__main__":
    main()
