"""Benchmark: a full test hour on one machine (issues "Scale" and 22): floors, whole run, memory, growth.

Generates (once, into ``bench/out/hour/``) a WLTP-like recording with the simulator (4 cylinders): by default one
hour (two WLTCs back to back), with ``--small`` a short variant (75 s of WLTP, about 3,800 blocks), with
``--base-s S`` any length; and (``--growth 4``, the default) one ``--growth`` times as long. Then prints, each
measured in a fresh process:

(a) the python-mcap raw read floor (every message read, best of two) and (z) the zstd-decompression floor
(every chunk decompressed, nothing else, best of two), both as bench/ingest.py measures them;
(b) the whole ``resotherm run --no-cache`` with every output (``--rrd full`` unless ``--rrd`` says otherwise,
``--export mdf4``), the fastest of ``--repeat`` (2) runs and the most memory any of them took: wall time, the
ratios run / (a) and run / (z), its stage timings (batch.json), and once with ``--cycle-workers 0`` (all in one
process) for comparison;
(d) peak memory: proportional set size (PSS, ``/proc/<pid>/smaps_rollup``, sampled every 0.2 s) of the main
process and of the whole process tree (its worker processes too; PSS counts a shared page once over the
processes sharing it), and the main process's peak RSS;
(g) the growth for the recording ``--growth`` times as long: peak main and tree PSS of both, and the growth in %
above the import baseline (the PSS of a process that only imports what ``resotherm run`` imports; for the tree,
that process with its idle worker processes, started as a run starts them) and of the totals;
(e) the speed against real time (test duration / run time);
(c') the CPU seconds of the run's main process and of its descendants (workers, fork server), and what they bound:
no run on this machine's cores is faster than their sum spread evenly over the cores (printed as a ratio to both
floors, as the run is).

Goals (``judge``, lower is better): run / python-mcap floor <= 1.0, run / decompression floor <= 2.0, main PSS
<= 600 MiB, tree PSS <= 1024 MiB (the largest of both lengths), growth above the baseline <= 5 % (main and tree).
The figures are kept in ``bench/results/hour.json`` (``hour-rrd-summary.json`` and so on for another ``--rrd``,
or ``--name``); the exit status is 1 when a goal is missed.

    .venv/bin/python bench/hour.py [--small | --base-s S] [--growth 4] [--rrd full|summary|none] [--name NAME]
                                   [--repeat 2]

A full hour with its 4 x (four hours) takes well over an hour to simulate and run on 2 cores: ``--growth 1``
skips the longer recording.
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
import runpy  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

# bench/bench_results.py and bench/ingest.py's two floors by path (this folder is kept off the import path)
judge = runpy.run_path(str(HERE / "bench_results.py"))["judge"]

OUT = HERE / "out" / "hour"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
SAMPLE_S = 0.2
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
CPUS = os.cpu_count() or 1
# what `resotherm run` does and imports before it reads a recording; the tree's baseline also prestarts its workers
IMPORTS = ("from resotherm.runner.allocators import configure; configure(); "  # as the console script starts
           "import resotherm.runner.execute, resotherm.cli")
BASELINE = {"main": f"{IMPORTS}; import time; time.sleep(3)",
            "tree": f"{IMPORTS}; import os, time; from resotherm.runner.parallel import CyclePool, prestart; "
                    "prestart(os.cpu_count() or 1); pool = CyclePool(os.cpu_count() or 1); pool.start(); time.sleep(8); "
                    "pool.close()"}
GOALS = {"run_over_floor": 1.0, "run_over_decompress": 2.0, "main_pss_MiB": 600.0, "tree_pss_MiB": 1024.0,
         "growth_pct": 5.0}


def _tree(pid: int) -> list[int]:
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return [pid]
    return [pid, *(q for c in children for q in _tree(int(c)))]


def _rollup(pid: int) -> dict[str, float]:
    """``Pss``, ``Pss_Anon`` and ``Rss`` of one process in MiB (nothing when it is gone); the rest of the PSS is mapped
    files (the run's memory-mapped spills among them: page cache the kernel may drop)."""
    out = {}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in ("Pss", "Pss_Anon", "Rss"):
                out[key] = int(rest.split()[0]) / 1024
    except (OSError, ValueError, IndexError):
        return {}
    return out


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of one process so far (its own, not its children's), None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    except (OSError, ValueError, IndexError):
        return None


def watch(cmd: list[str], **kw) -> dict:
    """Run ``cmd`` in a fresh process, sampling its memory every SAMPLE_S: wall time, peak main PSS and RSS, peak
    tree PSS (the sum over the process and its descendants at one sample), the kernel's peak RSS; and the CPU
    seconds of the main process and of the whole tree (user + system, each process's last sample: up to SAMPLE_S
    short of its total each, so a lower bound)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, **kw)
    main_pss = main_rss = tree_pss = main_anon = tree_anon = 0.0
    samples, workers = 0, 0
    cpu: dict[int, float] = {}
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        pids = _tree(proc.pid)
        for p in pids:
            c = _cpu_s(p)
            if c is not None:
                cpu[p] = max(cpu.get(p, 0.0), c)
        rolls = [_rollup(p) for p in pids]
        if rolls and rolls[0]:
            main_pss, main_rss = max(main_pss, rolls[0]["Pss"]), max(main_rss, rolls[0]["Rss"])
            tree_pss = max(tree_pss, sum(r.get("Pss", 0.0) for r in rolls))
            main_anon = max(main_anon, rolls[0].get("Pss_Anon", 0.0))
            tree_anon = max(tree_anon, sum(r.get("Pss_Anon", 0.0) for r in rolls))
            workers = max(workers, len(pids) - 1)
            samples += 1
        time.sleep(SAMPLE_S)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd[:3])} ... failed with exit status {proc.returncode}")
    # wait4's usage would add the children the main process reaped (the fork server, the resource tracker: or not, as
    # the run ends) to its own: every process's CPU is its last sample instead, a lower bound
    main_cpu = cpu.pop(proc.pid, 0.0)
    return {"seconds": seconds, "main_pss_MiB": main_pss, "main_rss_MiB": main_rss, "tree_pss_MiB": tree_pss,
            "main_pss_anon_MiB": main_anon, "tree_pss_anon_MiB": tree_anon, "ru_maxrss_MiB": usage.ru_maxrss / 1024,
            "samples": samples, "processes": 1 + workers, "main_cpu_s": main_cpu,
            "tree_cpu_s": main_cpu + sum(cpu.values()), "descendants_cpu_s": sorted((round(c, 2) for c in cpu.values()),
                                                                                   reverse=True)}


def child(kind: str, path: str) -> None:
    """One floor in this (fresh) process, as bench/ingest.py measures it."""
    floors = runpy.run_path(str(HERE / "ingest.py"))
    result = floors[kind](path)
    result["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def floor(kind: str, path: Path, repeat: int = 2) -> dict:
    """The best of ``repeat`` fresh processes: the floor is what the file costs at least."""
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, __file__, "--child", kind, str(path)], capture_output=True, text=True,
                             check=True).stdout
        runs.append({**json.loads(out.strip().splitlines()[-1]), "process_seconds": time.perf_counter() - t0})
    best = min(runs, key=lambda r: r["seconds"])
    return {**best, "all_seconds": [round(r["seconds"], 3) for r in runs]}


def recording(duration: float) -> Path:
    name = {75.0: "wltp-5000.mcap", 3600.0: "wltp-hour.mcap"}.get(duration, f"wltp-{duration:g}s.mcap")
    path = OUT / name
    if not path.exists():
        t0 = time.perf_counter()
        subprocess.run(["nice", "-n", "10", *RESOTHERM, "simulate", "--test", "wltp", "--duration-s", f"{duration:g}",
                        "--seed", "60", "--jobs", "2", "--out", str(path), "--quiet"], check=True)
        print(f"simulated {path.name} in {time.perf_counter() - t0:.0f} s")
    return path


def run(path: Path, rrd: str, workers: str = "auto") -> dict:
    """The whole ``resotherm run --no-cache`` (every output), watched; with its batch.json's stage timings."""
    with tempfile.TemporaryDirectory(dir=OUT) as tmp:
        extra = [] if workers == "auto" else ["--cycle-workers", workers]
        out = watch([*RESOTHERM, "run", str(path), "--out", tmp, "--no-cache", "--quiet", "--rrd", rrd,
                     "--export", "mdf4", *extra])
        summary = json.loads(next(Path(tmp).glob("*/summary.json")).read_text())
        batch = json.loads((Path(tmp) / "batch.json").read_text())["recordings"][0]
        outputs = {p.name: p.stat().st_size for p in next(Path(tmp).glob("*/summary.json")).parent.iterdir()}
    out.update(cycles=summary["cycles"], run_seconds=batch["seconds"], outputs_MB=round(sum(outputs.values()) / 1e6, 1),
               timings_s={k: round(v, 3) for k, v in sorted(batch["timings_s"].items(), key=lambda kv: -kv[1])})
    return out


def best_run(path: Path, rrd: str, repeat: int) -> dict:
    """The fastest of ``repeat`` runs, as the floors are the fastest of theirs (this machine's times vary by a
    fifth from one run to the next); its memory is the most any of them took (``*_MiB``)."""
    runs = [run(path, rrd) for _ in range(max(1, repeat))]
    best = dict(min(runs, key=lambda r: r["seconds"]))
    best.update({k: max(r[k] for r in runs) for k in best if k.endswith("_MiB")})
    best["all_seconds"] = [round(r["seconds"], 3) for r in runs]
    return best


def measure(path: Path, duration: float, rrd: str, compare: bool, repeat: int = 2) -> dict:
    a, z = floor("floor", path), floor("decompress", path)
    b = best_run(path, rrd, repeat)
    res = {"recording": path.name, "recording_MB": round(path.stat().st_size / 1e6, 1), "test_s": duration,
           "messages": a["messages"], "chunks": z["chunks"], "uncompressed_MB": round(z["uncompressed_bytes"] / 1e6, 1),
           "floor_s": round(a["seconds"], 3), "floor_all_s": a["all_seconds"],
           "floor_process_s": round(a["process_seconds"], 3),
           "decompress_s": round(z["seconds"], 3), "decompress_all_s": z["all_seconds"],
           "run": _round(b), "run_over_floor": round(b["seconds"] / a["seconds"], 3),
           "run_over_decompress": round(b["seconds"] / z["seconds"], 3),
           # no run on CPUS cores is faster than its CPU seconds spread evenly over them
           "cpu_bound_s": round(b["tree_cpu_s"] / CPUS, 3), "cpu_bound_over_floor": round(b["tree_cpu_s"] / CPUS / a["seconds"], 3),
           "cpu_bound_over_decompress": round(b["tree_cpu_s"] / CPUS / z["seconds"], 3),
           "real_time_factor": round(duration / b["seconds"], 2)}
    if compare:
        res["run_cycle_workers_0"] = _round(run(path, rrd, "0"))
    return res


def _round(d: dict) -> dict:
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in d.items()}


def _say(tag: str, r: dict) -> None:
    b = r["run"]
    print(f"recording {r['recording']}: {r['recording_MB']:.0f} MB, {r['messages']} messages, {r['chunks']} chunks "
          f"({r['uncompressed_MB']:.0f} MB uncompressed), {b['cycles']} cycles (cylinder blocks), {r['test_s']:g} s of test")
    print(f"{tag}(a) python-mcap read floor (every message, best of 2 fresh processes): {r['floor_s']:.2f} s "
          f"({r['floor_process_s']:.2f} s with the process's start)")
    print(f"{tag}(z) decompression floor (every chunk, best of 2): {r['decompress_s']:.2f} s")
    mode = (f"{b['processes'] - 1} descendant processes (workers, fork server, resource tracker)"
            if b["processes"] > 1
            else "no worker processes")
    print(f"{tag}(b) resotherm run --no-cache, every output: {b['seconds']:.1f} s ({mode}; {b['run_seconds']:.1f} s in the "
          f"run itself, {b['outputs_MB']:.0f} MB written)" + (
              f"; with --cycle-workers 0: {r['run_cycle_workers_0']['seconds']:.1f} s" if "run_cycle_workers_0" in r else ""))
    print(f"{tag}    stages: " + ", ".join(f"{k} {v:.2f}" for k, v in list(b["timings_s"].items())[:8])
          + f" s (stage sum {sum(b['timings_s'].values()):.1f} s)")
    print(f"{tag}(c) run / python-mcap floor = {r['run_over_floor']:.2f} (goal <= {GOALS['run_over_floor']}); "
          f"run / decompression floor = {r['run_over_decompress']:.2f} (goal <= {GOALS['run_over_decompress']})")
    descendants = " + ".join(f"{c:.1f}" for c in b["descendants_cpu_s"]) or "0"
    print(f"{tag}(c') CPU: main {b['main_cpu_s']:.1f} s, its descendants {descendants} s, tree {b['tree_cpu_s']:.1f} s: on {CPUS} cores no faster than {r['cpu_bound_s']:.1f} s, "
          f"{r['cpu_bound_over_floor']:.2f} x the python-mcap floor, {r['cpu_bound_over_decompress']:.2f} x the "
          f"decompression floor" + (f"; with --cycle-workers 0: {r['run_cycle_workers_0']['tree_cpu_s']:.1f} s of CPU"
                                    if "run_cycle_workers_0" in r else ""))
    print(f"{tag}(d) peak PSS: main {b['main_pss_MiB']:.0f} MiB (goal <= {GOALS['main_pss_MiB']:.0f}), process tree "
          f"{b['tree_pss_MiB']:.0f} MiB (goal <= {GOALS['tree_pss_MiB']:.0f}); peak main RSS {b['main_rss_MiB']:.0f} MiB "
          f"(kernel's ru_maxrss {b['ru_maxrss_MiB']:.0f} MiB; {b['samples']} samples); anonymous PSS: main "
          f"{b['main_pss_anon_MiB']:.0f} MiB, tree {b['tree_pss_anon_MiB']:.0f} MiB" + (
              f"; with --cycle-workers 0: main PSS {r['run_cycle_workers_0']['main_pss_MiB']:.0f} MiB"
              if "run_cycle_workers_0" in r else ""))
    print(f"{tag}(e) {r['real_time_factor']:.1f} x real time")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--small", action="store_true", help="a short variant (75 s of WLTP, about 3,800 blocks) for regressions")
    parser.add_argument("--base-s", type=float, default=None, help="the base recording's length of test, s (default 3600)")
    parser.add_argument("--growth", type=int, default=4, help="also a recording this many times as long (1: none)")
    parser.add_argument("--rrd", default="full", choices=("full", "summary", "none"), help="traces.rrd of the run")
    parser.add_argument("--name", default=None, help="the kept result's name (default: hour, or hour-rrd-RRD)")
    parser.add_argument("--repeat", type=int, default=2, help="runs of each recording: the fastest is kept, the "
                        "most memory any took")
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    OUT.mkdir(parents=True, exist_ok=True)
    base_s = args.base_s or (75.0 if args.small else 3600.0)
    lengths = [base_s] + ([base_s * args.growth] if args.growth > 1 else [])
    paths = [recording(d) for d in lengths]
    baseline = {k: _round(watch([sys.executable, "-c", code])) for k, code in BASELINE.items()}
    base_main, base_tree = baseline["main"]["main_pss_MiB"], baseline["tree"]["tree_pss_MiB"]
    results = [measure(p, d, args.rrd, compare=i == 0, repeat=args.repeat) for i, (p, d) in enumerate(zip(paths, lengths))]
    for i, r in enumerate(results):
        _say("" if i == 0 else f"[{args.growth} x] ", r)
    print(f"baseline (only the imports of resotherm run): main PSS {base_main:.0f} MiB; with its "
          f"{baseline['tree']['processes'] - 1} descendant processes (its idle workers, the fork server, resource tracker), "
          f"tree PSS {base_tree:.0f} MiB")
    figures = {"rrd": args.rrd, "export": ["mdf4"], "sample_s": SAMPLE_S, "goals": GOALS, "baseline": baseline,
               "recordings": results}
    main_pss = max(r["run"]["main_pss_MiB"] for r in results)
    tree_pss = max(r["run"]["tree_pss_MiB"] for r in results)
    growth_main = growth_tree = None
    if len(results) == 2:
        (m1, t1), (m4, t4) = ((r["run"]["main_pss_MiB"], r["run"]["tree_pss_MiB"]) for r in results)
        growth_main, growth_tree = 100 * (m4 - m1) / (m1 - base_main), 100 * (t4 - t1) / (t1 - base_tree)
        figures["growth"] = {"factor": args.growth,
                             "main_pss_above_baseline_pct": round(growth_main, 2),
                             "tree_pss_above_baseline_pct": round(growth_tree, 2),
                             "main_pss_total_pct": round(100 * (m4 - m1) / m1, 2),
                             "tree_pss_total_pct": round(100 * (t4 - t1) / t1, 2)}
        a1, a4 = (r["run"]["main_pss_anon_MiB"] for r in results)
        figures["growth"]["main_pss_anon_MiB"] = [round(a1, 1), round(a4, 1)]
        g = figures["growth"]
        print(f"(g) {args.growth} x longer: main PSS {m1:.0f} -> {m4:.0f} MiB, growth {g['main_pss_above_baseline_pct']:+.1f} % "
              f"above the baseline ({g['main_pss_total_pct']:+.1f} % of the total); tree PSS {t1:.0f} -> {t4:.0f} MiB, "
              f"growth {g['tree_pss_above_baseline_pct']:+.1f} % above the baseline ({g['tree_pss_total_pct']:+.1f} % of "
              f"the total) (goal <= {GOALS['growth_pct']:g} % above the baseline); main anonymous PSS {a1:.0f} -> {a4:.0f} MiB")
    r = results[0]
    checks = [("run / python-mcap floor", r["run_over_floor"], GOALS["run_over_floor"]),
              ("run / decompression floor", r["run_over_decompress"], GOALS["run_over_decompress"]),
              ("main PSS MiB", main_pss, GOALS["main_pss_MiB"]),
              ("tree PSS MiB", tree_pss, GOALS["tree_pss_MiB"])]
    if len(results) == 2:
        checks += [("main PSS growth above baseline %", growth_main, GOALS["growth_pct"]),
                   ("tree PSS growth above baseline %", growth_tree, GOALS["growth_pct"])]
    judge(args.name or ("hour" if args.rrd == "full" else f"hour-rrd-{args.rrd}"), figures, checks)


if __name__ == "__main__":
    main()
