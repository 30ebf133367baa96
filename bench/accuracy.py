"""Benchmark: the per-cycle chain against the simulator's truth on an engine it was never tuned on.

Simulates (once, into ``bench/out/accuracy/``) for one engine: a 12-point steady campaign with EGR
closed (the calibration reference), another with EGR nominal and another seed, a 2-minute WLTP
excerpt and a free test with injected spikes and misfires. Then ``resotherm calibrate`` on the
first, ``resotherm run --calibration`` on all, and prints per recording: valid and outlier shares,
the raw-mass spread, the filtered-mass error against the truth, the comparators' errors, the
cylinder-outlet temperature error, the quality index's ROC AUC against the simulator's
poorly-excited flag (among the cycles that burned fuel), and the share of injected spikes and
misfires flagged with the false positives among clean fired cycles; and the turbine-inlet model's
errors against the thermocouple (steady mean and max relative error, transient MAE).

Writes ``bench/results/accuracy.json`` (command, commit, machine, figures) and exits 1 when the
turbine-inlet model misses one of the first paper's anchors: 2.08 % mean and 7.4 % max steady
relative error (on ``steady``), 9.62 K MAE (on the WLTP excerpt).

    .venv/bin/python bench/accuracy.py [--engine NAME]
"""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ingest.py is named like the package it measures: keep this folder off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import argparse  # noqa: E402
import runpy  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
import yaml  # noqa: E402
from scipy.stats import mannwhitneyu  # noqa: E402


# bench/bench_results.py by path (this folder is kept off the import path)
judge = runpy.run_path(str(Path(__file__).resolve().with_name("bench_results.py")))["judge"]

OUT = Path(__file__).resolve().parent / "out" / "accuracy"
PAPER = {"steady_mean_pct": 2.08, "steady_max_pct": 7.4, "wltp_mae_K": 9.62}
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
RECORDINGS = {
    "ref": ["--test", "steady", "--egr-mode", "closed", "--points", "12", "--window-s", "3", "--settle-s", "2", "--seed", "21"],
    "steady": ["--test", "steady", "--egr-mode", "nominal", "--points", "12", "--window-s", "3", "--settle-s", "2",
               "--seed", "22"],
    "wltp": ["--test", "wltp", "--start-s", "60", "--duration-s", "120", "--seed", "23", "--jobs", "2"],
    "faulty": ["--test", "free", "--duration-s", "20", "--seed", "24", "--fault", "spikes", "--fault", "misfire=0.03"],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--engine", default="eval-engine-9")
    args = parser.parse_args()
    d = OUT / args.engine
    d.mkdir(parents=True, exist_ok=True)
    for name, options in RECORDINGS.items():
        if not (d / f"{name}.mcap").exists():
            subprocess.run([*RESOTHERM, "simulate", "--engine", args.engine, "--out", str(d / f"{name}.mcap"), "--quiet",
                            *options], check=True)
    subprocess.run([*RESOTHERM, "calibrate", str(d / "ref.mcap"), "--out", str(d / "cal.yaml"), "--cache", str(d / "cache")],
                   check=True)
    subprocess.run([*RESOTHERM, "run", *(str(d / f"{n}.mcap") for n in RECORDINGS), "--out", str(d / "res"),
                    "--calibration", str(d / "cal.yaml"), "--cache", str(d / "cache"), "--force", "--quiet"], check=True)
    cal = yaml.safe_load((d / "cal.yaml").read_text())
    print(f"engine {args.engine}: calibrated k_b {cal['resonance']['k_b_effective']['value']:.4f} from "
          f"{cal['resonance']['fit']['cycles']} cycles in {cal['resonance']['fit']['windows']} EGR-closed windows")
    figures = {"engine": args.engine, "k_b_effective": cal["resonance"]["k_b_effective"]["value"], "recordings": {}, "paper": PAPER}
    for stem in RECORDINGS:
        c = pl.read_parquet(d / "res" / stem / "cycles.parquet")
        t = pl.read_parquet(d / f"{stem}.truth.parquet")
        j = c.join(t.select("cylinder", "cycle", "mass_true_kg", "t_exh_cyl_true_K", "spikes", "misfire", "poorly_excited",
                            "mass_fuel_kg"),
                   on=["cylinder", "cycle"])
        windows = pl.read_parquet(d / "res" / stem / "windows.parquet")
        if windows.height:  # steady campaigns: only the measurement windows count
            j = j.join_where(windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"),
                             pl.col("t_s") <= pl.col("t_end_s"))
        fired = j.filter(~pl.col("misfire") & (pl.col("mass_true_kg") > 0) & pl.col("resonance_valid"))
        raw = (fired["mass_raw_kg"] / fired["mass_true_kg"] - 1.0).to_numpy()
        filt = (j["mass_kg"] / j["mass_true_kg"] - 1.0).drop_nans().drop_nulls()
        maf = (j["mass_sensor_kg"] / j["mass_true_kg"] - 1.0).drop_nulls()
        sd = (j["mass_speed_density_kg"] / j["mass_true_kg"] - 1.0).drop_nulls()
        dT = (j["t_exh_cyl_K"] - j["t_exh_cyl_true_K"]).drop_nans().drop_nulls()
        # the quality index among the cycles that burned (a fuel cut excites nothing: no contest there)
        burned = j.filter((pl.col("mass_fuel_kg") > 0) & ~pl.col("misfire"))
        poor = burned["poorly_excited"].to_numpy()
        q = burned["quality"].to_numpy()
        auc = (1.0 - mannwhitneyu(q[~poor], q[poor]).statistic / (poor.sum() * (~poor).sum())
               if 0 < poor.sum() < poor.size else float("nan"))
        print(f"{stem:>6}: {j.height} cycles, valid {j['resonance_valid'].mean():.3f}, outliers {j['outlier'].mean():.3f}; "
              f"raw mass IQR {np.subtract(*np.percentile(raw, [75, 25])):.4f}; filtered mass median error {filt.median():+.4f} "
              f"(median |e| {filt.abs().median():.4f}); MAF+lambda {maf.median() if maf.len() else float('nan'):+.4f}; "
              f"speed-density {sd.median() if sd.len() else float('nan'):+.4f}; T_exh error median {dT.median():+.1f} K, "
              f"mean |e| {dT.abs().mean():.1f} K; quality AUC {auc:.3f}")
        summary = json.loads((d / "res" / stem / "summary.json").read_text())
        model = (summary.get("criteria") or {}).get("model") or {}
        rec = {"cycles": j.height, "valid_share": float(j["resonance_valid"].mean()), "outlier_share": float(j["outlier"].mean()),
               "filtered_mass_median_err": filt.median(), "filtered_mass_median_abs_err": filt.abs().median(),
               "t_exh_err_median_K": dT.median(), "t_exh_mean_abs_err_K": dT.abs().mean(), "quality_auc": auc,
               "turbine_steady_mean_pct": summary.get("mean_abs_err_model_pct"),
               "turbine_steady_max_pct": summary.get("max_abs_err_model_pct"), "turbine_mae_K": model.get("mae_K")}
        print(f"        turbine inlet vs thermocouple: steady mean {rec['turbine_steady_mean_pct']} %, max "
              f"{rec['turbine_steady_max_pct']} %, MAE {rec['turbine_mae_K']} K")
        injected = (j["spikes"] > 0) | j["misfire"]
        if injected.sum():
            clean = j.filter(~injected & ~pl.col("poorly_excited") & (pl.col("mass_fuel_kg") > 0))
            rec["injected_flagged_share"] = float(j.filter(injected)["outlier"].mean())
            rec["clean_false_positive_share"] = float(clean["outlier"].mean())
            print(f"        injected spikes and misfires flagged: {j.filter(injected)['outlier'].mean():.3f} of "
                  f"{int(injected.sum())}; false positives on clean cycles {clean['outlier'].mean():.3f}")
        figures["recordings"][stem] = rec
    steady, wltp = figures["recordings"]["steady"], figures["recordings"]["wltp"]
    judge("accuracy", figures, [("steady mean", steady["turbine_steady_mean_pct"], PAPER["steady_mean_pct"]),
                                ("steady max", steady["turbine_steady_max_pct"], PAPER["steady_max_pct"]),
                                ("WLTP MAE", wltp["turbine_mae_K"], PAPER["wltp_mae_K"])])


if __name__ == "__main__":
    main()
