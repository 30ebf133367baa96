"""Benchmark: the per-cycle chain on engines it has never seen (issue 17), with the result kept.

For each engine of the table below (names and seeds used nowhere else; bores 70-140 mm, 1-6 cylinders,
0.1-0.5 deg), the simulator writes a short EGR-closed steady campaign (the calibration reference) and a
held-out steady campaign with EGR nominal and another seed. The chain runs on the held-out one with its
defaults (uncalibrated), then ``resotherm calibrate`` runs on the reference and the chain again with the
calibration. Per engine it reports:

- tracked-mode share: fired cycles whose chosen line, read as its mode, is the chamber's (1,0) mode of the
  truth (within 8 % of the simulator's synthesised (1,0) frequency at the centre of the cycle's window, from the
  truth's f10 at 60-130 deg; at 115 deg for a chain that reports no window);
- the uncalibrated median mass ratio (``mass_raw_kg`` over the truth, valid cycles) beside the one the
  engine's hidden bowl gives, (1.8412 / k_eff)^2 (the simulator's hidden k_eff, read here only to report);
- the valid share, the reasons of the invalid cycles;
- impossible results rated valid: valid cycles whose Draper temperature is outside the admissible
  temperatures (given the k_b in use and its uncertainty) or whose mass is outside the compression bracket,
  and, against the truth, valid cycles whose calibrated mass is off by more than a factor 1.5;
- the calibrated median mass error against the truth, per cylinder.

It writes ``bench/results/engines.json`` (with the command, commit and machine) and fails (exit 1) when an
impossible result was rated valid or the calibrated median error exceeds the threshold.

    .venv/bin/python bench/engines.py [--acoustics classic|realistic] [--baseline PATH/TO/resotherm] [--only NAME ...]

``--acoustics realistic`` writes the recordings with the simulator's realistic acoustics (structural and
compression-stroke lines stronger than the chamber's modes, a (1,0) barely above its compression-stroke level,
dropouts, bowl-shifted ratios, 12-16-bit ADCs) over the engines of ``engine_lists.json``'s ``realistic`` list, and
keeps ``bench/results/engines-realistic.json``. ``--baseline COMMIT`` runs another checkout's ``resotherm`` (the chain
before a change, its path in ``RESOTHERM_BASELINE``) on the same recordings and keeps its figures beside this chain's.
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import os  # noqa: E402
import runpy  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

# bench/bench_results.py by path (this folder is kept off the import path)
write_result = runpy.run_path(str(Path(__file__).resolve().with_name("bench_results.py")))["write_result"]

OUT = Path(__file__).resolve().parent / "out" / "engines"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
ENGINE_LISTS = Path(__file__).resolve().with_name("engine_lists.json")  # declared before a bench runs
SEEDS = {"ref": 7101, "held": 7102}
F10_TOLERANCE = 0.08
K_B_RANGE = (1.8412, 2.6)  # pipeline.yaml's resonance.k_b_range


def geometry_options(cyl, bore, stroke, conrod, cr, res, evo, ivc) -> list[str]:
    return ["--cylinders", str(cyl), "--bore-mm", str(bore), "--stroke-mm", str(stroke), "--conrod-mm", str(conrod),
            "--compression-ratio", str(cr), "--resolution-deg", str(res), "--evo-deg", str(evo), "--ivc-deg", str(ivc)]


def run(*args: str, exe: list[str] = RESOTHERM) -> None:
    """``resotherm ARGS`` of this checkout, or of another (``exe``), in that checkout (its own pipeline.yaml)."""
    cwd = None if exe is RESOTHERM else Path(exe[0]).resolve().parents[2]
    subprocess.run([*exe, *args], check=True, cwd=cwd)


def engine_figures(d: Path, result: str) -> dict:
    """The figures of one run of the held-out recording against its truth."""
    c = pl.read_parquet(d / result / "held" / "cycles.parquet")
    truth = pl.read_parquet(d / "held.truth.parquet")
    angles = [(float(c[4:-6]), c) for c in truth.columns if c.startswith("f10_") and c.endswith("deg_Hz")]
    truth = truth.select("cylinder", "cycle", "mass_true_kg", "misfire", "f10_mid_Hz", *(c for _, c in angles))
    j = c.join(truth, on=["cylinder", "cycle"], how="inner")
    fired = j.filter(~pl.col("misfire") & (pl.col("mass_true_kg") > 0))
    ratio = {"1,0": 1.0, "2,0": 3.0542 / 1.8412}
    as10 = fired["line_Hz"].to_numpy() / fired["mode"].replace_strict(ratio, default=np.nan).to_numpy()
    if "family_ratio" in fired.columns:  # a (2,0) reading is the family's measured ratio above its (1,0)
        as10 = np.where(fired["mode"].to_numpy() == "2,0", fired["line_Hz"].to_numpy() / fired["family_ratio"].to_numpy(),
                        as10)
    # the true (1,0) where the chain read it: the simulator's synthesised (1,0) at the centre of the cycle's window
    # (a chain that says no window, and where the truth has no such columns: at 115 deg)
    f10_true = fired["f10_mid_Hz"].to_numpy()
    if angles and "window_lo_deg" in fired.columns:
        centre = 0.5 * (fired["window_lo_deg"].to_numpy() + fired["window_hi_deg"].to_numpy())
        table = fired.select(*(c for _, c in angles)).to_numpy()
        at = np.array([a for a, _ in angles])
        f10_window = np.array([np.interp(x, at, row) for x, row in zip(centre, table)]) if fired.height else f10_true
        f10_true = np.where(np.isfinite(centre), f10_window, f10_true)
    on_mode = np.abs(as10 / f10_true - 1.0) <= F10_TOLERANCE
    tracked = on_mode
    used = fired["invalid_reason"].is_null().to_numpy()
    valid = fired.filter(pl.col("resonance_valid"))
    banded = valid.filter(pl.col("mass_u_kg").is_finite())  # polars orders NaN above all: a NaN band would "hold"
    mass_ratio = (valid["mass_raw_kg"] / valid["mass_true_kg"]).to_numpy()
    # a mass is impossible when no admissible k_b puts it inside the compression bracket: uncalibrated, k_b may
    # lie anywhere from the flat chamber's root to a deep bowl's (the pipeline's k_b_range); calibrated, within 6 %
    # (uncalibrated, the k_b in use is the low end of the range, for whichever mode the line was read as)
    up = np.where(valid["calibrated"].to_numpy(), 1.06**2, (K_B_RANGE[1] / K_B_RANGE[0]) ** 2)
    down = np.where(valid["calibrated"].to_numpy(), 1.06**-2, 1.0)
    m = valid["mass_raw_kg"].to_numpy()
    outside_bracket = ((m * up < valid["mass_bracket_lo_kg"].to_numpy()) | (m * down > valid["mass_bracket_hi_kg"].to_numpy())).sum()
    reasons = j["invalid_reason"].drop_nulls().value_counts(sort=True)
    per_cyl = (valid.group_by("cylinder").agg(((pl.col("mass_raw_kg") / pl.col("mass_true_kg")) - 1.0).median().alias("err"))
               .sort("cylinder"))
    return {
        "cycles": j.height,
        "fired": fired.height,
        "tracked_mode_share": float(tracked.mean()) if tracked.size else None,
        "modes": dict(zip(*[fired["mode"].fill_null("none").value_counts(sort=True)[k].to_list() for k in ("mode", "count")])),
        "valid_share": float(j["resonance_valid"].mean()) if j.height else None,
        "used_share_fired": float(used.mean()) if used.size else None,  # no invalid_reason: the resonance and the outliers'
        "true_mode_share_of_used": float(on_mode[used].mean()) if used.any() else None,
        "median_mass_ratio": float(np.median(mass_ratio)) if mass_ratio.size else None,
        "median_abs_mass_error": float(np.median(np.abs(mass_ratio - 1.0))) if mass_ratio.size else None,
        "per_cylinder_median_error": dict(zip(map(str, per_cyl["cylinder"].to_list()), per_cyl["err"].to_list())),
        "valid_outside_bracket": int(outside_bracket),
        "band_coverage_95": float(((banded["mass_kg"] - banded["mass_true_kg"]).abs() <= 1.96 * banded["mass_u_kg"]).mean())
        if banded.height else None,
        "band_cycles": banded.height,
        "valid_off_truth_1_5x": int(((mass_ratio > 1.5) | (mass_ratio < 1 / 1.5)).sum()),
        "invalid_reasons": dict(zip(reasons["invalid_reason"].to_list(), reasons["count"].to_list())),
    }


def hidden_k_eff(name: str) -> float:
    """The simulator's hidden effective k_b (reported beside the uncalibrated ratio; the estimator never sees it)."""
    from resotherm.recordings.simulator.engine import hidden_constants

    return float(hidden_constants(name).k_eff)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="*", default=None, help="engine names to run (default: all)")
    parser.add_argument("--threshold", type=float, default=0.05, help="calibrated median |mass error| allowed")
    parser.add_argument("--acoustics", choices=("classic", "realistic"), default="classic",
                        help="the simulator's acoustics (and the engine list of that name)")
    parser.add_argument("--list", default=None, help="the engine list of engine_lists.json (default: the acoustics')")
    parser.add_argument("--baseline", default=None, help="a label (the commit) of another checkout whose resotherm, "
                        "named by the environment variable RESOTHERM_BASELINE (kept out of the result: a path of this "
                        "machine), runs on the same recordings")
    parser.add_argument("--dev", action="store_true", help="development: other engine names and seeds (the table's "
                        "stay unseen), results not kept")
    args = parser.parse_args()
    listed = args.list or args.acoustics
    engines = json.loads(ENGINE_LISTS.read_text())[listed]
    print(f"engines ({listed}, {args.acoustics} acoustics, declared in {ENGINE_LISTS.name}): "
          f"{', '.join(e[0] for e in engines)}", flush=True)
    rows = []
    for name, *geo in engines:
        if args.only and name not in args.only:
            continue
        if args.dev:
            name = name.replace("bench-", "dev-")
        d = OUT / name
        d.mkdir(parents=True, exist_ok=True)
        options = geometry_options(*geo)
        seeds = {k: v + (1000 if args.dev else 0) for k, v in SEEDS.items()}
        for stem, egr, seed in (("ref", "closed", seeds["ref"]), ("held", "nominal", seeds["held"])):
            if not (d / f"{stem}.mcap").exists():
                run("simulate", "--test", "steady", "--engine", name, "--egr-mode", egr, "--points", "6", "--window-s", "4",
                    "--settle-s", "3", "--seed", str(seed), "--out", str(d / f"{stem}.mcap"), "--quiet",
                    "--acoustics", args.acoustics, *options)
        chains = {"this": RESOTHERM} | ({"baseline": [os.environ["RESOTHERM_BASELINE"]]} if args.baseline else {})
        figures = {}
        for label, exe in chains.items():
            tag = "" if label == "this" else f"-{label}"
            run("run", str(d / "held.mcap"), "--out", str(d / f"uncal{tag}"), "--cache", str(d / f"cache{tag}"), "--rrd",
                "none", "--quiet", exe=exe)
            run("calibrate", str(d / "ref.mcap"), "--out", str(d / f"cal{tag}.yaml"), "--cache", str(d / f"cache{tag}"),
                exe=exe)
            run("run", str(d / "held.mcap"), "--out", str(d / f"cal{tag}"), "--calibration", str(d / f"cal{tag}.yaml"),
                "--cache", str(d / f"cache{tag}"), "--rrd", "none", "--quiet", exe=exe)
            figures[label] = {"uncalibrated": engine_figures(d, f"uncal{tag}"), "calibrated": engine_figures(d, f"cal{tag}")}
        k_eff = hidden_k_eff(name)
        row = {"engine": name, "cylinders": geo[0], "bore_mm": geo[1], "resolution_deg": geo[5],
               "hidden_bowl_ratio": (1.8412 / k_eff) ** 2 if k_eff else None, **figures["this"]}
        if "baseline" in figures:
            row["baseline"] = figures["baseline"]
        rows.append(row)
        u, c = row["uncalibrated"], row["calibrated"]
        print(f"{name}: {geo[0]} cyl {geo[1]:.0f} mm {geo[5]} deg | tracked {u['tracked_mode_share']:.3f} | "
              f"uncal ratio {u['median_mass_ratio'] or float('nan'):.3f} (bowl {row['hidden_bowl_ratio']:.3f}) | "
              f"valid {u['valid_share']:.3f} | used {u['used_share_fired']:.3f} | true mode {u['true_mode_share_of_used'] or 0:.3f} | "
              f"impossible valid {u['valid_outside_bracket']} + {c['valid_outside_bracket']} | "
              f"calibrated |err| {c['median_abs_mass_error'] or float('nan'):.4f}", flush=True)
        if "baseline" in row:
            b = row["baseline"]["uncalibrated"]
            print(f"  baseline {args.baseline}: used {b['used_share_fired']:.3f} | true mode {b['true_mode_share_of_used'] or 0:.3f} | "
                  f"impossible valid {b['valid_outside_bracket']} | calibrated |err| "
                  f"{row['baseline']['calibrated']['median_abs_mass_error'] or float('nan'):.4f}", flush=True)
    failures = [r["engine"] for r in rows
                if r["uncalibrated"]["valid_outside_bracket"] or r["calibrated"]["valid_outside_bracket"]
                or r["calibrated"]["valid_off_truth_1_5x"]
                or (r["calibrated"]["median_abs_mass_error"] or 1.0) > args.threshold]
    if args.dev:
        print(json.dumps(rows, indent=1))
        return 0
    # a band's 95 % is a statement over engines as well as cycles: the part common to an engine's cycles (its
    # calibration's reference bias, drawn once within its class) makes one engine's coverage 100 % or less than 90 %
    # as that draw falls; pooled over the engines' valid cycles it is the band's coverage
    pooled = [(r["calibrated"]["band_cycles"], r["calibrated"]["band_coverage_95"]) for r in rows
              if r["calibrated"]["band_coverage_95"] is not None]
    n_band = sum(n for n, _ in pooled)
    band = {"pooled_coverage_95": sum(n * c for n, c in pooled) / n_band if n_band else None, "cycles": n_band,
            "per_engine_range": [min(c for _, c in pooled), max(c for _, c in pooled)] if pooled else None}
    print(f"calibrated 95 % mass band, pooled over {n_band} valid cycles of {len(pooled)} engines: "
          f"{100 * (band['pooled_coverage_95'] or float('nan')):.1f} % (per engine {band['per_engine_range']})")
    write_result("engines" if listed == "classic" else f"engines-{listed}", {"acoustics": args.acoustics, "list": listed,
                 "baseline": args.baseline, "threshold_calibrated_median_abs_error": args.threshold, "engines": rows,
                             "calibrated_band": band, "failed": failures})
    if failures:
        print(f"FAILED: {', '.join(failures)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
