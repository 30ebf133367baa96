"""Crash safety at length: SIGKILL ``resotherm run`` at random moments, many times, and check what is left.

The suite kills 10 times (``tests/test_runner_processes.py``); this kills ``--trials`` times (default 50) at
uniformly random moments of a run (a reference run measures its length first), alternating a run into a
fresh cache and one into the cache the previous trials left. After each kill: the output folder holds the
previous complete set or the new complete set (every file the manifest lists is there and reads), nothing
half-written is visible, the catalogue's files all read. At the end a normal run (no ``--wait``) succeeds,
so no stale lock remains, and its tables equal the reference run's, so the cache held no corrupt entry.

    .venv/bin/python bench/kill.py [--trials 50] [--seed 0]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
TABLES = ("cycles.parquet", "temperatures.parquet", "points.parquet")


def state(folder: Path) -> str:
    """absent, complete (every listed file reads), or broken (with what)."""
    if not folder.exists():
        return "absent"
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        for name in manifest["files"]:
            if name.endswith(".parquet"):
                pl.read_parquet(folder / name)
            elif not (folder / name).is_file():
                return f"broken: {name} missing"
    except (OSError, ValueError, pl.exceptions.PolarsError) as exc:
        return f"broken: {exc}"
    return "complete"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rec = tmp / "medium.mcap"
        subprocess.run([*RESOTHERM, "simulate", "--test", "free", "--duration-s", "12", "--seed", "4", "--out", str(rec), "--quiet"],
                       check=True)
        t0 = time.perf_counter()
        subprocess.run([*RESOTHERM, "run", str(rec), "--out", str(tmp / "ref"), "--no-cache", "--quiet"], check=True)
        length = time.perf_counter() - t0
        ref = {t: pl.read_parquet(tmp / "ref" / "medium" / t) for t in TABLES}
        out, cache = tmp / "out", tmp / "cache"
        outcomes: Counter = Counter()
        for trial in range(args.trials):
            if trial % 2 == 0:
                shutil.rmtree(cache, ignore_errors=True)
            proc = subprocess.Popen([*RESOTHERM, "run", str(rec), "--out", str(out), "--cache", str(cache), "--force", "--quiet"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(float(rng.uniform(0.0, 1.1 * length)))
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            s = state(out / "medium")
            visible = {p.name for p in out.iterdir() if not p.name.startswith(".")} if out.exists() else set()
            stray = visible - {"medium", "batch.json", "index.html", "trends.html", "catalog"}
            cat_ok = all(_reads(p) for p in (out / "catalog").rglob("*.parquet")) if (out / "catalog").exists() else True
            outcomes[s if not stray and cat_ok else f"{s}, stray {sorted(stray)}, catalogue ok {cat_ok}"] += 1
        again = subprocess.run([*RESOTHERM, "run", str(rec), "--out", str(out), "--cache", str(cache), "--quiet"], capture_output=True,
                               text=True)
        equal = again.returncode == 0 and all(pl.read_parquet(out / "medium" / t).equals(ref[t]) for t in TABLES)
    print(f"{args.trials} kills at random moments of a {length:.1f} s run: {dict(outcomes)}")
    print(f"final run without --wait: exit {again.returncode} (a stale lock would refuse it); its tables equal the "
          f"reference run's: {equal} (a corrupt cache entry would change them)")


def _reads(path: Path) -> bool:
    try:
        pl.read_parquet(path)
        return True
    except (OSError, pl.exceptions.PolarsError):
        return False


if __name__ == "__main__":
    main()
