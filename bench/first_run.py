"""Benchmark: the README's first line on a fresh clone, as a new user runs it (issue 20: under 90 s).

Clones the repository's HEAD into a temporary folder (with ``../shared`` beside it, as CI has it), then
runs the README's first line there with empty caches (pip's and resotherm's, through ``PIP_NO_CACHE_DIR``
and ``XDG_CACHE_HOME``), timing it whole; the run's own batch time is read from its ``batch.json``, and each sample's calibrated error
figures (the ones the README quotes) from its ``summary.json``. Then the same samples again with the installed
tool (``--no-cache``): what every later run pays to start, which is where the dependencies' bytecode shows
(``PYTHONDONTWRITEBYTECODE``, recorded, stops Python writing it on import).
Writes ``bench/results/first_run.json`` and exits 1 over 90 s.

    .venv/bin/python bench/first_run.py
"""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
judge = runpy.run_path(str(Path(__file__).resolve().with_name("bench_results.py")))["judge"]
LIMIT_S = 90.0
# what the README says a new user should see (each sample's summary.json)
SAMPLE_FIGURES = ("calibrated", "mean_abs_err_model_pct", "max_abs_err_model_pct", "mae_model_K")


def main() -> None:
    line = (ROOT / "README.md").read_text().split("```bash\n", 1)[1].splitlines()[0]
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        (base / "shared").symlink_to((ROOT.parent / "shared").resolve())
        subprocess.run(["git", "clone", "-q", str(ROOT), str(base / "clone")], check=True)
        env = {**os.environ, "PIP_NO_CACHE_DIR": "1", "XDG_CACHE_HOME": str(base / "cache")}
        env.pop("VIRTUAL_ENV", None)
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        done = subprocess.run(["bash", "-c", line], cwd=base / "clone", env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            sys.exit(f"the first line failed ({done.returncode}):\n{done.stderr[-2000:]}")
        t1 = time.perf_counter()
        again = subprocess.run([".venv/bin/resotherm", "run", "--out", "results-again", "--no-cache", "--quiet"],
                               cwd=base / "clone", env=env, capture_output=True, text=True)
        again_s = time.perf_counter() - t1
        if again.returncode != 0:
            sys.exit(f"the second run failed ({again.returncode}):\n{again.stderr[-2000:]}")
        results = base / "clone" / "results"
        batch = json.loads((results / "batch.json").read_text())
        samples = {p.parent.name: {k: json.loads(p.read_text()).get(k) for k in SAMPLE_FIGURES}
                   for p in sorted(results.glob("*/summary.json"))}
    figures = {"line": line, "wall_s": wall, "limit_s": LIMIT_S, "batch": {k: batch.get(k) for k in ("seconds", "counts")},
               "samples": samples, "load_average_1min_before": load, "second_run_no_cache_s": again_s,
               "PYTHONDONTWRITEBYTECODE": os.environ.get("PYTHONDONTWRITEBYTECODE")}
    print(f"README's first line on a fresh clone, empty caches: {wall:.1f} s (limit {LIMIT_S:g} s)")
    print(f"the samples again with the installed tool (--no-cache): {again_s:.1f} s")
    for name, s in samples.items():
        print(f"  {name}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in s.items()))
    judge("first_run", figures, [("first line wall s", wall, LIMIT_S)])


if __name__ == "__main__":
    main()
