"""Regenerate the bundled samples and their calibration in one go.

    .venv/bin/python recordings/samples/regenerate.py                      # samples + calibration
    .venv/bin/python recordings/samples/regenerate.py --calibration-only   # the calibration only
    .venv/bin/python recordings/samples/regenerate.py --keep-campaign DIR  # keep the campaign recordings in DIR

Everything it runs is in ``samples.json`` beside this file: each sample's ``resotherm simulate``
arguments, the calibration campaign's (``calibration.campaign``, simulated in a temporary folder:
too large to bundle) and the ``resotherm calibrate`` command that makes ``calibration.file`` from
them. Run it after any change to the simulator or to the stages the calibration goes through; the
samples come out byte for byte the same for an unchanged simulator, the calibration the same up to
its id, timestamp and paths (tests/test_samples.py checks both).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPEC = json.loads((HERE / "samples.json").read_text())


def _resotherm(args: list[str]) -> None:
    """``resotherm ARGS`` with this interpreter; a failure ends the regeneration with its output."""
    res = subprocess.run([sys.executable, "-m", "resotherm.cli", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"error: resotherm {' '.join(args)} failed ({res.returncode}):\n{res.stdout}{res.stderr}")
    for line in (res.stdout + res.stderr).splitlines():
        if line.strip() and not line.endswith(("reading", "per-cycle chain")) and ": stage " not in line:
            print(f"  {line}", flush=True)


def simulate_all(entries: list[dict], folder: Path, jobs: int = 2) -> list[Path]:
    """Simulate each ``{file, args}`` entry into ``folder`` (``jobs`` at once); returns the recordings."""
    folder.mkdir(parents=True, exist_ok=True)
    outs = [folder / e["file"] for e in entries]
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        list(pool.map(lambda e, o: _resotherm(["simulate", *e["args"], "--out", str(o), "--quiet"]), entries, outs))
    return outs


def make_calibration(out: Path, campaign_dir: Path, jobs: int = 2, cache: Path | None = None) -> Path:
    """Simulate the calibration campaign into ``campaign_dir`` and write the calibration to ``out``."""
    cal = SPEC["calibration"]
    recs = simulate_all(cal["campaign"], campaign_dir, jobs)
    args = [a.replace("CAMPAIGN", str(campaign_dir)) for a in cal["calibrate"]]
    args[args.index("--out") + 1] = str(out)
    with tempfile.TemporaryDirectory() as tmp:  # a cache of its own: a calibration from the code as it is
        _resotherm([*args, "--cache", str(cache or tmp)])
    assert all(r.exists() for r in recs)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration-only", action="store_true", help="only re-make the calibration")
    ap.add_argument("--keep-campaign", type=Path, help="simulate the campaign into this folder and keep it")
    ap.add_argument("--jobs", type=int, default=2, help="simulations at once (default 2)")
    opt = ap.parse_args(argv)
    t0 = time.perf_counter()
    if not opt.calibration_only:
        print(f"simulating the samples into {HERE} ...", flush=True)
        simulate_all(SPEC["samples"], HERE, opt.jobs)
    out = HERE / SPEC["calibration"]["file"]
    print(f"simulating the calibration campaign and calibrating -> {out} ...", flush=True)
    if opt.keep_campaign:
        make_calibration(out, opt.keep_campaign.resolve(), opt.jobs)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            make_calibration(out, Path(tmp), opt.jobs)
    print(f"done in {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
