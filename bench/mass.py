"""Benchmark: the trapped mass against the simulator's truth (issue 18's "must show"), with the result kept.

One engine used nowhere else (``--engine``, default ``held-mass-31``, the cell's default geometry) is simulated
once into ``bench/out/mass/ENGINE/``:

- ``ref``: a 12-point steady campaign, EGR closed, with the laboratory meters (the lab calibration reference);
- ``ref_hf``: the same without the meters, another seed (the hot-film calibration reference);
- ``steady``: a 12-point steady campaign, EGR nominal (it sweeps the EGR), another seed, with the meters;
- ``wltp_cold`` / ``wltp_warm``: 150 s WLTP excerpts with the meters, from the cold start and from 1100 s;
- ``idle`` / ``full_load``: free tests at 800 rpm 1 bar and at 2000 rpm 20 bar BMEP (full load 21 bar);
- ``faulty``: a free test with injected spikes and 3 % misfires.

``resotherm calibrate`` on ``ref`` (lab) and on ``ref_hf`` (hot film), ``resotherm run --calibration`` with each
on the evaluation recordings. It reports, against the truth (``X.truth.parquet`` joined on cylinder and cycle;
steady recordings: only the cycles inside the measurement windows):

1. lab meters: the calibrated median |mass error| of ``mass_kg`` on the steady and the WLTP recordings, overall and
   per cylinder (thresholds 2 % steady, 3 % WLTP), over the valid cycles (resonance valid, not an outlier, fired);
2. hot film only: the same table (no threshold), and on ``--hot-film-seeds`` engines (``held-hf-1`` ...; two
   cylinders at 0.2 deg to keep them short) a 6-point EGR-closed hot-film campaign each, whether the calibration's stated 95 % interval of the k_b factor,
   ``k_b_factor`` (1 +- 1.96 ``k_b_factor_u``), holds the true one (threshold: 19 of 20). The true factor is the one
   a perfect reference would give: the calibration's own solve (``resotherm.runner.calibrate.solve_factor``) on the same
   cycles of the same uncalibrated run, with the truth's trapped mass (air, EGR, fuel and residual: no residual
   added) as the reference;
3. the residual gas ``mass_residual_kg`` against the truth's, median ratio per recording at idle and at full load
   (within +-20 %);
4. the in-cylinder EGR fraction ``egr_fraction`` against the truth's on the EGR-nominal steady campaign, mean
   absolute error (<= 2 points);
5. the per-cycle 95 % mass bands (mass_kg +- 1.96 mass_u_kg): share of valid cycles holding the truth (90-98 %);
6. the WLTP's validity: share of the fired cycles (truth: fuel > 0, no misfire) rated resonance-valid and not an
   outlier (>= 73 %), by IMEP bin; false positives, cycles the truth calls clean (fired, well excited, no spike)
   rated invalid or outlier (<= 2 %); on ``faulty``, misfires and spikes inside the resonance's window flagged as
   outliers (>= 95 %).

Writes ``bench/results/mass.json`` (command, commit, machine, figures) and exits 1 when a threshold is missed.
Recordings are reused when they exist (delete ``bench/out/mass`` after a simulator change); ``--reuse`` (development)
keeps the calibrations and results too. Run times: the main engine's recordings about 10 min, its calibrations
and runs about 10 min, each hot-film seed about 1.5 min (2 shared cores).

    .venv/bin/python bench/mass.py [--engine NAME] [--hot-film-seeds 20] [--reuse]
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import json  # noqa: E402
import runpy  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
import yaml  # noqa: E402

from resotherm.runner.calibrate import solve_factor  # noqa: E402
from resotherm.stages.physics.resonance import BESSEL_10  # noqa: E402

# bench/bench_results.py by path (this folder is kept off the import path)
judge = runpy.run_path(str(Path(__file__).resolve().with_name("bench_results.py")))["judge"]

OUT = Path(__file__).resolve().parent / "out" / "mass"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
STEADY = ["--test", "steady", "--points", "12", "--window-s", "3", "--settle-s", "2"]
RECORDINGS = {
    "ref": [*STEADY, "--egr-mode", "closed", "--seed", "3101", "--lab-meters"],
    "ref_hf": [*STEADY, "--egr-mode", "closed", "--seed", "3102", "--no-lab-meters"],
    "steady": [*STEADY, "--egr-mode", "nominal", "--seed", "3103", "--lab-meters"],
    "wltp_cold": ["--test", "wltp", "--start-s", "0", "--duration-s", "150", "--seed", "3104", "--lab-meters"],
    "wltp_warm": ["--test", "wltp", "--start-s", "1100", "--duration-s", "150", "--seed", "3105", "--lab-meters"],
    "idle": ["--test", "free", "--speed-rpm", "800", "--bmep-bar", "1", "--duration-s", "10", "--seed", "3106", "--lab-meters"],
    "full_load": ["--test", "free", "--speed-rpm", "2000", "--bmep-bar", "20", "--duration-s", "10", "--seed", "3107",
                  "--lab-meters"],
    "faulty": ["--test", "free", "--duration-s", "20", "--seed", "3108", "--fault", "spikes", "--fault", "misfire=0.03",
               "--lab-meters"],
}
EVAL = ["steady", "wltp_cold", "wltp_warm", "idle", "full_load", "faulty"]
# two cylinders at 0.2 deg keep 20 engines within half an hour on two cores
HOT_FILM_CAMPAIGN = ["--test", "steady", "--points", "6", "--window-s", "3", "--settle-s", "2", "--egr-mode", "closed",
                     "--no-lab-meters", "--cylinders", "2", "--resolution-deg", "0.2"]
IMEP_BINS = [("<=1", -np.inf, 1.0), ("1-3", 1.0, 3.0), ("3-6", 3.0, 6.0), (">6", 6.0, np.inf)]
THRESHOLDS = {"lab_steady_median_abs_err": 0.02, "lab_wltp_median_abs_err": 0.03, "hot_film_covered_of_20": 19,
              "residual_ratio_dev": 0.20, "egr_mae": 0.02, "band_coverage": (0.90, 0.98), "wltp_valid_share": 0.73,
              "false_positive_share": 0.02, "injected_flagged_share": 0.95}
TRUTH = ["cylinder", "cycle", "mass_true_kg", "mass_residual_kg", "egr_fraction", "mass_fuel_kg", "misfire", "spikes",
         "poorly_excited", "imep_bar", "speed_rpm"]


def resotherm(*args: str) -> None:
    subprocess.run([*RESOTHERM, *args], check=True)


def simulate(d: Path, stem: str, engine: str, options: list[str]) -> None:
    if not (d / f"{stem}.mcap").exists():
        resotherm("simulate", "--engine", engine, "--out", str(d / f"{stem}.mcap"), "--quiet", "--jobs", "2", *options)


def joined(d: Path, result: str, stem: str) -> pl.DataFrame:
    """The run's cycles with the truth (suffix ``_true``); steady recordings: the measurement windows' cycles only."""
    c = pl.read_parquet(d / result / stem / "cycles.parquet")
    t = (pl.read_parquet(d / f"{stem}.truth.parquet").select(TRUTH)
         .rename({"mass_residual_kg": "residual_true_kg", "egr_fraction": "egr_true", "speed_rpm": "speed_true_rpm"}))
    j = c.join(t, on=["cylinder", "cycle"], how="inner")
    windows = pl.read_parquet(d / result / stem / "windows.parquet")
    if windows.height:
        j = j.join_where(windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"),
                         pl.col("t_s") <= pl.col("t_end_s"))
    fired = (pl.col("mass_fuel_kg") > 0) & ~pl.col("misfire")
    return j.with_columns(fired.alias("fired"),
                          (fired & pl.col("resonance_valid") & ~pl.col("outlier") & pl.col("mass_kg").is_finite())
                          .alias("valid"))


def mass_errors(frames: list[pl.DataFrame]) -> dict:
    """Median |mass_kg / truth - 1| over the valid cycles, overall and per cylinder, and the median signed error."""
    v = pl.concat([f.filter(pl.col("valid")) for f in frames], how="diagonal_relaxed").with_columns((pl.col("mass_kg") / pl.col("mass_true_kg") - 1.0).alias("e"))
    per = v.group_by("cylinder").agg(pl.col("e").abs().median().alias("abs"), pl.col("e").median().alias("signed"),
                                     pl.len().alias("n")).sort("cylinder")
    return {"cycles": v.height, "median_abs_err": v["e"].abs().median(), "median_err": v["e"].median(),
            "per_cylinder_median_abs_err": dict(zip(map(str, per["cylinder"]), per["abs"])),
            "per_cylinder_median_err": dict(zip(map(str, per["cylinder"]), per["signed"])),
            "per_cylinder_cycles": dict(zip(map(str, per["cylinder"]), per["n"]))}


def band_coverage(frames: list[pl.DataFrame]) -> dict:
    v = pl.concat([f.filter(pl.col("valid") & pl.col("mass_u_kg").is_finite()) for f in frames], how="diagonal_relaxed")
    inside = ((v["mass_kg"] - v["mass_true_kg"]).abs() <= 1.96 * v["mass_u_kg"])
    return {"cycles": v.height, "share": float(inside.mean()) if v.height else None,
            "median_u_rel": float((v["mass_u_kg"] / v["mass_kg"]).median()) if v.height else None}


def residual_ratio(j: pl.DataFrame) -> dict:
    v = j.filter(pl.col("valid") & pl.col("mass_residual_kg").is_finite() & (pl.col("residual_true_kg") > 0))
    r = v["mass_residual_kg"] / v["residual_true_kg"]
    return {"cycles": v.height, "median_ratio": r.median(), "ratio_p10": r.quantile(0.1), "ratio_p90": r.quantile(0.9),
            "residual_true_share": float((v["residual_true_kg"] / v["mass_true_kg"]).median()) if v.height else None}


def egr_error(j: pl.DataFrame) -> dict:
    v = j.filter(pl.col("valid") & pl.col("egr_fraction").is_not_null() & pl.col("egr_fraction").is_not_nan())
    e = v["egr_fraction"] - v["egr_true"]
    return {"cycles": v.height, "mae": e.abs().mean(), "mean_err": e.mean(),
            "egr_true_range": [v["egr_true"].min(), v["egr_true"].max()]}


def validity(frames: list[pl.DataFrame]) -> dict:
    j = pl.concat(frames, how="diagonal_relaxed")
    fired = j.filter(pl.col("fired"))
    ok = fired["resonance_valid"] & ~fired["outlier"]
    bins = {}
    for label, lo, hi in IMEP_BINS:
        sel = (fired["imep_bar"] > lo) & (fired["imep_bar"] <= hi)
        bins[label] = {"cycles": int(sel.sum()), "valid_share": float(ok.filter(sel).mean()) if sel.sum() else None}
    clean = j.filter(pl.col("fired") & ~pl.col("poorly_excited") & (pl.col("spikes") == 0))
    fp = ~clean["resonance_valid"] | clean["outlier"]
    return {"fired": fired.height, "valid_share": float(ok.mean()) if fired.height else None, "by_imep_bar": bins,
            "poorly_excited_share_of_fired": float(fired["poorly_excited"].mean()) if fired.height else None,
            "clean": clean.height, "false_positive_share": float(fp.mean()) if clean.height else None,
            "false_positive_outlier_share": float(clean["outlier"].mean()) if clean.height else None}


def injected(j: pl.DataFrame) -> dict:
    """Injected faults flagged as outliers: misfires, and spikes inside the resonance's analysis window (since issue
    31 a spike elsewhere in the block leaves the cycle's resonance alone, and the cycle is rightly not an outlier)."""
    in_window = pl.col("spikes_in_window") > 0 if "spikes_in_window" in j.columns else pl.col("spikes") > 0
    inj = in_window | pl.col("misfire")
    flagged = j.filter(inj)
    clean = j.filter(~inj & ~pl.col("poorly_excited") & (pl.col("mass_fuel_kg") > 0))
    return {"injected": flagged.height, "flagged_share": float(flagged["outlier"].mean()) if flagged.height else None,
            "clean": clean.height, "clean_outlier_share": float(clean["outlier"].mean()) if clean.height else None}


def k_b_check(d: Path, cal_path: Path, ref_stem: str, uncal: str) -> dict:
    """The calibration's stated 95 % interval of the k_b factor against the true factor (see the module's doc)."""
    res = yaml.safe_load(cal_path.read_text())["resonance"]
    c = pl.read_parquet(d / uncal / ref_stem / "cycles.parquet")
    windows = pl.read_parquet(d / uncal / ref_stem / "windows.parquet")
    t = pl.read_parquet(d / f"{ref_stem}.truth.parquet").select("cylinder", "cycle", "mass_true_kg", "misfire")
    c = (c.join_where(windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"),
                      pl.col("t_s") <= pl.col("t_end_s"))
         .join(t, on=["cylinder", "cycle"], how="inner")
         # the cycles the calibration used: its reference's (the lab meters' or the hot film's), valid, in the windows
         .filter((pl.col("mass_ref_source") == res["reference_source"]) & pl.col("mass_ref_kg").is_not_null()
                 & pl.col("resonance_valid") & pl.col("mass_raw_kg").is_finite() & ~pl.col("misfire")
                 & (pl.col("mass_true_kg") > 0)))
    # k_b: the uncalibrated stage's (1,0) root, so that the solve's factor is the stage parameter k_b_factor
    ref = c.select("cylinder", "cycle", "point_id", "mass_raw_kg", "t_res_K", "lambda", pl.lit(BESSEL_10).alias("k_b"),
                   pl.col("mass_true_kg").alias("mass_ref_kg"), pl.lit(0.0).alias("mass_ref_u_rel"),
                   pl.lit(ref_stem).alias("recording"))
    true = solve_factor(ref, u_reference=0.0)["k_b_factor"]
    value, u = res["k_b_factor"]["value"], res["k_b_factor_u"]["value"]
    return {"reference_source": res["reference_source"], "k_b_factor": value, "k_b_factor_u": u,
            "scatter_u": res["k_b_factor_u"]["scatter"], "reference_u": res["k_b_factor_u"]["reference"],
            "true_k_b_factor": true, "error_rel": value / true - 1.0, "z": (value / true - 1.0) / u if u else None,
            "covered_95": bool(abs(value / true - 1.0) <= 1.96 * u), "cycles": ref.height}


def hot_film_seeds(n: int, reuse: bool) -> dict:
    rows = []
    for i in range(1, n + 1):
        name = f"held-hf-{i}"
        d = OUT / name
        d.mkdir(parents=True, exist_ok=True)
        if reuse and (d / "check.json").exists():
            rows.append(json.loads((d / "check.json").read_text()))
            print(f"  {name}: reused {d / 'check.json'}")
            continue
        t0 = time.perf_counter()
        simulate(d, "ref", name, [*HOT_FILM_CAMPAIGN, "--seed", str(3200 + i)])
        resotherm("calibrate", str(d / "ref.mcap"), "--out", str(d / "cal.yaml"), "--cache", str(d / "cache"))
        resotherm("run", str(d / "ref.mcap"), "--out", str(d / "uncal"), "--cache", str(d / "cache"), "--rrd", "none",
                  "--quiet")
        row = {"engine": name, **k_b_check(d, d / "cal.yaml", "ref", "uncal"), "seconds": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        (d / "check.json").write_text(json.dumps(row))
        print(f"  {name}: k_b factor {row['k_b_factor']:.4f} +- {1.96 * row['k_b_factor_u']:.2%} (95 %), true "
              f"{row['true_k_b_factor']:.4f}, error {row['error_rel']:+.2%} (z {row['z']:+.2f}): "
              f"{'covered' if row['covered_95'] else 'NOT covered'} [{row['seconds']:.0f} s]", flush=True)
    covered = sum(r["covered_95"] for r in rows)
    return {"seeds": n, "covered": covered, "covered_per_20": 20.0 * covered / n if n else None, "engines": rows}


def fmt(x, spec=".2%"):
    return "   n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--engine", default="held-mass-31")
    parser.add_argument("--hot-film-seeds", type=int, default=20, help="engines for the k_b interval's coverage (0: skip)")
    parser.add_argument("--reuse", action="store_true", help="development: keep the calibrations and results "
                        "already in the folders (the main engine's, each seed's check.json; recordings are always reused)")
    args = parser.parse_args()
    started = time.perf_counter()
    d = OUT / args.engine
    d.mkdir(parents=True, exist_ok=True)
    for stem, options in RECORDINGS.items():
        simulate(d, stem, args.engine, options)
    t_sim = time.perf_counter() - started
    for tag, ref in (("lab", "ref"), ("hf", "ref_hf")):
        if args.reuse and (d / f"cal_{tag}.yaml").exists() and (d / f"res_{tag}" / "steady" / "cycles.parquet").exists():
            continue
        resotherm("calibrate", str(d / f"{ref}.mcap"), "--out", str(d / f"cal_{tag}.yaml"), "--cache", str(d / "cache"))
        resotherm("run", *(str(d / f"{s}.mcap") for s in (EVAL if tag == "lab" else EVAL[:3])), "--out",
                  str(d / f"res_{tag}"), "--calibration", str(d / f"cal_{tag}.yaml"), "--no-cache", "--quiet", "--rrd", "none")
    if not (args.reuse and (d / "uncal" / "ref_hf" / "cycles.parquet").exists()):
        resotherm("run", str(d / "ref.mcap"), str(d / "ref_hf.mcap"), "--out", str(d / "uncal"), "--cache", str(d / "cache"),
                  "--rrd", "none", "--quiet")
    lab = {s: joined(d, "res_lab", s) for s in EVAL}
    hf = {s: joined(d, "res_hf", s) for s in EVAL[:3]}
    wltp = ["wltp_cold", "wltp_warm"]
    figures = {"engine": args.engine, "thresholds": THRESHOLDS, "recordings": {s: RECORDINGS[s] for s in RECORDINGS}}
    figures["mass_error"] = {
        ref: {"steady": mass_errors([fr["steady"]]), "wltp": mass_errors([fr[s] for s in wltp]),
              "wltp_cold": mass_errors([fr["wltp_cold"]]), "wltp_warm": mass_errors([fr["wltp_warm"]])}
        for ref, fr in (("lab", lab), ("hot_film", hf))}
    figures["k_b_interval_main_engine"] = {"lab": k_b_check(d, d / "cal_lab.yaml", "ref", "uncal"),
                                           "hot_film": k_b_check(d, d / "cal_hf.yaml", "ref_hf", "uncal")}
    figures["residual"] = {"idle": residual_ratio(lab["idle"]), "full_load": residual_ratio(lab["full_load"]),
                           "wltp_idle": residual_ratio(pl.concat([lab[s] for s in wltp], how="diagonal_relaxed")
                                                       .filter((pl.col("speed_true_rpm") < 950) & (pl.col("imep_bar") < 2.5))),
                           "steady": residual_ratio(lab["steady"])}
    figures["egr"] = {"steady": egr_error(lab["steady"]), "wltp": egr_error(pl.concat([lab[s] for s in wltp], how="diagonal_relaxed"))}
    figures["band_coverage"] = {"lab_steady": band_coverage([lab["steady"]]), "lab_wltp": band_coverage([lab[s] for s in wltp]),
                                "lab_all": band_coverage([lab["steady"], *(lab[s] for s in wltp)]),
                                "hot_film_steady": band_coverage([hf["steady"]]),
                                "hot_film_wltp": band_coverage([hf[s] for s in wltp])}
    figures["validity"] = {"wltp": validity([lab[s] for s in wltp]), "wltp_cold": validity([lab["wltp_cold"]]),
                           "wltp_warm": validity([lab["wltp_warm"]]), "faulty": injected(lab["faulty"])}
    t_main = time.perf_counter() - started
    print(f"engine {args.engine}: simulated in {t_sim:.0f} s, the whole bench without the hot-film seeds {t_main:.0f} s")
    if args.hot_film_seeds:
        print(f"hot-film seeds ({args.hot_film_seeds} engines, EGR-closed 6-point campaigns):", flush=True)
        figures["hot_film_seeds"] = hot_film_seeds(args.hot_film_seeds, args.reuse)
    figures["seconds"] = {"simulation_main": round(t_sim, 1), "main": round(t_main, 1),
                          "hot_film_seeds": round(time.perf_counter() - started - t_main, 1)}

    # the tables
    me = figures["mass_error"]
    cyls = sorted(me["lab"]["steady"]["per_cylinder_median_abs_err"])
    print("\ncalibrated median |mass error| (signed median), valid cycles; steady: measurement windows only")
    print(f"{'reference':<10} {'recording':<10} {'cycles':>6} {'all':>16} " + " ".join(f"{'cyl ' + c:>16}" for c in cyls))
    for ref in ("lab", "hot_film"):
        for rec in ("steady", "wltp", "wltp_cold", "wltp_warm"):
            e = me[ref][rec]
            cells = [f"{fmt(e['median_abs_err'])} ({fmt(e['median_err'], '+.2%')})"]
            cells += [f"{fmt(e['per_cylinder_median_abs_err'].get(c))} ({fmt(e['per_cylinder_median_err'].get(c), '+.2%')})"
                      for c in cyls]
            print(f"{ref:<10} {rec:<10} {e['cycles']:>6} " + " ".join(f"{x:>16}" for x in cells))
    print("\nk_b factor, stated 95 % interval against the true factor (main engine)")
    for ref, k in figures["k_b_interval_main_engine"].items():
        print(f"  {ref:<9}: {k['k_b_factor']:.4f} +- {1.96 * k['k_b_factor_u']:.2%}, true {k['true_k_b_factor']:.4f}, "
              f"error {k['error_rel']:+.2%}: {'covered' if k['covered_95'] else 'NOT covered'}")
    if "hot_film_seeds" in figures:
        h = figures["hot_film_seeds"]
        print(f"  hot film on {h['seeds']} engine seeds: covered {h['covered']} of {h['seeds']}")
    print("\nresidual gas, median ratio to the truth (p10-p90), valid cycles")
    for k, r in figures["residual"].items():
        print(f"  {k:<10}: {fmt(r['median_ratio'], '.3f')} ({fmt(r['ratio_p10'], '.3f')}-{fmt(r['ratio_p90'], '.3f')}) "
              f"over {r['cycles']} cycles; true residual share {fmt(r['residual_true_share'], '.1%')}")
    print("\nEGR fraction per cycle against the truth (lab meters, calibrated)")
    for k, r in figures["egr"].items():
        print(f"  {k:<10}: MAE {fmt(r['mae'], '.4f')}, mean error {fmt(r['mean_err'], '+.4f')} over {r['cycles']} cycles, "
              f"true EGR {fmt(r['egr_true_range'][0], '.3f')}-{fmt(r['egr_true_range'][1], '.3f')}")
    print("\nper-cycle 95 % mass bands holding the truth (valid cycles)")
    for k, r in figures["band_coverage"].items():
        print(f"  {k:<16}: {fmt(r['share'], '.1%')} of {r['cycles']} (median u {fmt(r['median_u_rel'], '.2%')})")
    print("\nWLTP validity (lab-calibrated): fired cycles resonance-valid and not outliers")
    for k in ("wltp", "wltp_cold", "wltp_warm"):
        v = figures["validity"][k]
        bins = ", ".join(f"IMEP {b}: {fmt(x['valid_share'], '.1%')} of {x['cycles']}" for b, x in v["by_imep_bar"].items())
        print(f"  {k:<10}: {fmt(v['valid_share'], '.1%')} of {v['fired']} fired ({bins}); false positives "
              f"{fmt(v['false_positive_share'], '.2%')} of {v['clean']} clean (outliers alone "
              f"{fmt(v['false_positive_outlier_share'], '.2%')}); poorly excited {fmt(v['poorly_excited_share_of_fired'], '.1%')}")
    f = figures["validity"]["faulty"]
    print(f"  faulty    : injected spikes and misfires flagged {fmt(f['flagged_share'], '.1%')} of {f['injected']}; "
          f"outliers among clean {fmt(f['clean_outlier_share'], '.2%')} of {f['clean']}")
    print(f"\ntimes: simulation {t_sim:.0f} s, bench without seeds {t_main:.0f} s, hot-film seeds "
          f"{figures['seconds']['hot_film_seeds']:.0f} s\n")

    # (label, value, ">=" or "<=", limit)
    lo, hi = THRESHOLDS["band_coverage"]
    wanted = [(f"lab steady median |err| {'all' if c is None else 'cyl ' + c}",
               me["lab"]["steady"]["median_abs_err"] if c is None else me["lab"]["steady"]["per_cylinder_median_abs_err"].get(c),
               "<=", THRESHOLDS["lab_steady_median_abs_err"]) for c in [None, *cyls]]
    wanted += [(f"lab WLTP median |err| {'all' if c is None else 'cyl ' + c}",
                me["lab"]["wltp"]["median_abs_err"] if c is None else me["lab"]["wltp"]["per_cylinder_median_abs_err"].get(c),
                "<=", THRESHOLDS["lab_wltp_median_abs_err"]) for c in [None, *cyls]]
    if "hot_film_seeds" in figures:
        h = figures["hot_film_seeds"]
        wanted.append(("hot-film k_b 95 % interval: share of seeds covered", h["covered"] / h["seeds"], ">=",
                       THRESHOLDS["hot_film_covered_of_20"] / 20))
    for k in ("idle", "full_load"):
        r = figures["residual"][k]["median_ratio"]
        wanted.append((f"residual {k}: |median ratio - 1|", None if r is None else abs(r - 1.0), "<=",
                       THRESHOLDS["residual_ratio_dev"]))
    wanted.append(("EGR fraction MAE, steady EGR nominal", figures["egr"]["steady"]["mae"], "<=", THRESHOLDS["egr_mae"]))
    cov = figures["band_coverage"]["lab_all"]["share"]
    wanted += [("95 % mass band coverage (lab, steady + WLTP)", cov, ">=", lo),
               ("95 % mass band coverage (lab, steady + WLTP)", cov, "<=", hi)]
    wanted.append(("WLTP fired cycles valid", figures["validity"]["wltp"]["valid_share"], ">=",
                   THRESHOLDS["wltp_valid_share"]))
    wanted.append(("WLTP false positives among clean cycles", figures["validity"]["wltp"]["false_positive_share"], "<=",
                   THRESHOLDS["false_positive_share"]))
    wanted.append(("injected spikes and misfires flagged", figures["validity"]["faulty"]["flagged_share"], ">=",
                   THRESHOLDS["injected_flagged_share"]))
    figures["checks"] = [{"label": a, "value": b, "op": op, "limit": c,
                          "held": b is not None and (b <= c if op == "<=" else b >= c)} for a, b, op, c in wanted]
    print("thresholds:")
    for ch in figures["checks"]:
        print(f"  {'ok  ' if ch['held'] else 'MISS'} {ch['label']}: {fmt(ch['value'], '.4f')} ({ch['op']} {ch['limit']:.4f})")
    # judge's checks are "lower is better": a lower bound as its negative
    judge("mass", figures, [(f"{a} {op} {c}", None if b is None else (b if op == "<=" else -b), c if op == "<=" else -c)
                            for a, b, op, c in wanted])

if __name__ == "__main__":
    main()
