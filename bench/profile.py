"""Benchmark: where the CPU goes (issue 33 item 4), kept as a table of CPU per stage per cylinder-cycle.

Simulates once (into ``bench/out/profile/``) a cold-start WLTP of ``--duration-s`` (default 300 s, the file a cell
writes most; the simulator's default 4-cylinder engine, seed 60 as ``bench/hour.py``), then runs the default chain on
it ``--repeat`` times, each in a fresh process, as a new user would (``resotherm run --no-cache``, ``--rrd summary``),
with every per-block stage in the main process (``--cycle-workers 0``) so that each stage's wall time in the
manifest is its CPU time on an otherwise idle machine. Per stage: seconds and microseconds per cylinder-cycle (the
fastest run's); the rest of the main process (reading, decoding, the runner, the writers) as CPU time less the
stages; and the whole process tree's CPU (user + system, ``getrusage`` of the children) per cylinder-cycle.

Goals (issue 33): the whole tree at most 200 us per cylinder-cycle, the resonance stage at most 60 us. Writes
``bench/results/profile.json`` (``--name``); the exit status is 1 when a goal is missed. A busy machine makes every
figure larger: run it alone.

    .venv/bin/python bench/profile.py [--duration-s 300] [--repeat 2] [--name profile]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]  # bench/ingest.py shadows the package

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import runpy  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

_results = runpy.run_path(str(HERE / "bench_results.py"))
judge = _results["judge"]
OUT = HERE / "out" / "profile"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
GOALS = {"tree_us_per_cylinder_cycle": 200.0, "resonance_us_per_cylinder_cycle": 60.0}


def recording(duration_s: float) -> Path:
    path = OUT / f"wltp-{duration_s:g}s.mcap"
    if not path.exists():
        OUT.mkdir(parents=True, exist_ok=True)
        subprocess.run([*RESOTHERM, "simulate", "--test", "wltp", "--duration-s", f"{duration_s:g}", "--seed", "60",
                        "--jobs", "2", "--out", str(path), "--quiet"], check=True)
    return path


def one_run(path: Path) -> dict:
    """One ``resotherm run`` in a fresh process: its wall and tree CPU seconds, the manifest's stage seconds."""
    with tempfile.TemporaryDirectory(dir=OUT) as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([*RESOTHERM, "run", str(path), "--out", tmp, "--no-cache", "--quiet", "--rrd", "summary",
                        "--cycle-workers", "0"], check=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        folder = next(Path(tmp).glob("*/manifest.json")).parent
        manifest = json.loads((folder / "manifest.json").read_text())
        summary = json.loads((folder / "summary.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    stages = {name: float(s.get("wall_s") or 0.0) for name, s in manifest["stages"].items()}
    return {"wall_s": wall, "tree_cpu_s": cpu, "stages_s": stages, "cylinder_cycles": int(summary["cycles"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--name", default="profile")
    args = ap.parse_args()
    path = recording(args.duration_s)
    runs = [one_run(path) for _ in range(args.repeat)]
    best = min(runs, key=lambda r: r["tree_cpu_s"])
    n = best["cylinder_cycles"]
    per = lambda s: 1e6 * s / n  # noqa: E731
    stages = dict(sorted(best["stages_s"].items(), key=lambda kv: -kv[1]))
    rest = best["tree_cpu_s"] - sum(stages.values())
    table = [{"stage": k, "s": round(v, 3), "us_per_cylinder_cycle": round(per(v), 1),
              "share": round(v / best["tree_cpu_s"], 4)} for k, v in stages.items()]
    table.append({"stage": "(rest: read, decode, runner, writers, start-up)", "s": round(rest, 3),
                  "us_per_cylinder_cycle": round(per(rest), 1), "share": round(rest / best["tree_cpu_s"], 4)})
    figures = {"recording": path.name, "duration_s": args.duration_s, "cylinder_cycles": n,
               "runs": [{k: v for k, v in r.items() if k != "stages_s"} for r in runs],
               "wall_s": round(best["wall_s"], 3), "tree_cpu_s": round(best["tree_cpu_s"], 3),
               "tree_us_per_cylinder_cycle": round(per(best["tree_cpu_s"]), 1),
               "resonance_us_per_cylinder_cycle": round(per(stages.get("resonance", 0.0)), 1),
               "stages": table, "goals": GOALS}
    print(f"{path.name}: {n:,} cylinder-cycles, wall {best['wall_s']:.1f} s, tree CPU {best['tree_cpu_s']:.1f} s "
          f"({figures['tree_us_per_cylinder_cycle']:.0f} us a cylinder-cycle)")
    for row in table:
        print(f"  {row['stage']:48s} {row['s']:8.3f} s {row['us_per_cylinder_cycle']:8.1f} us {100 * row['share']:5.1f} %")
    judge(args.name, figures, [("tree_us_per_cylinder_cycle", figures["tree_us_per_cylinder_cycle"], GOALS["tree_us_per_cylinder_cycle"]),
                               ("resonance_us_per_cylinder_cycle", figures["resonance_us_per_cylinder_cycle"],
                                GOALS["resonance_us_per_cylinder_cycle"])])


if __name__ == "__main__":
    main()
