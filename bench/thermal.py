"""Benchmark: the exhaust thermal model, its identification and the error tables on an engine never tuned on.

Simulates (once, into ``bench/out/thermal/ENGINE/``) the first paper's calibration set, the 39
nominal map points with EGR closed (held 45 s + 20 s) and the steps test with EGR closed, and the
evaluation set: the 342-point steady campaign with EGR nominal (another seed) and a WLTP. Then
``resotherm calibrate`` on the calibration set, ``resotherm run --calibration`` on the evaluation
set (and the WLTP again with the extended Kalman filter), and prints: the time of the
identification, the identified constants (the simulator's exhaust is not eq. 9-13: there are no
hidden constants to compare them with), Table 3 (model, LUT, adapted LUT by kind), the maxima, and on
the WLTP the MAE, IAE, ISE and correlation of each model against the thermocouple, and of the model's
gas temperature against the simulator's true gas.

Writes ``bench/results/thermal.json`` (command, commit, machine, figures) and exits 1 when the model
misses one of its anchors: the first paper's 2.08 % mean and 7.4 % max steady relative error, 9.62 K MAE
over the WLTP (against the thermocouple, as the paper measured) and 73.13 % of the fired cycles valid; the
cylinder-outlet temperature's MAE against the truth within 10 K; the turbine-inlet 95 % band holding the true
gas for 90-98 % of the WLTP.

    .venv/bin/python bench/thermal.py [--engine NAME] [--points 342] [--settle-s 30] [--window-s 5] [--wltp-s 1800]
        [--cal-settle-s 45] [--cal-window-s 20] [--steps-hold-s 120] [--out-name NAME]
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
import time  # noqa: E402

import polars as pl  # noqa: E402
import yaml  # noqa: E402


# bench/bench_results.py by path (this folder is kept off the import path)
judge = runpy.run_path(str(Path(__file__).resolve().with_name("bench_results.py")))["judge"]

OUT = Path(__file__).resolve().parent / "out" / "thermal"
RESOTHERM = [str(Path(sys.executable).parent / "resotherm")]
MAP_POINTS, RAMP_S = 39, 3.0
PAPER = {"model": 2.08, "model_max": 7.4, "lut": 4.76, "lut_kinds": {"SOI": 4.84, "EGR": 4.91, "p_int": 7.28, "p_rail": 3.17},
         "wltp_mae_K": 9.62}
SIMULATOR = "own exhaust (recordings/simulator/exhaust.py: distributed walls, housing, pulsating Nusselt, radiating thermocouple)"


def recordings(args) -> dict[str, list[str]]:
    cal_s = MAP_POINTS * (RAMP_S + args.cal_settle_s + args.cal_window_s)  # the campaign starts with the map points: keep just them
    return {
        "cal-steady": ["--test", "steady", "--egr-mode", "closed", "--duration-s", f"{cal_s:g}", "--settle-s",
                       f"{args.cal_settle_s:g}", "--window-s", f"{args.cal_window_s:g}", "--seed", "41"],
        "cal-steps": ["--test", "steps", "--egr-mode", "closed", "--window-s", f"{args.steps_hold_s:g}", "--seed", "42"],
        "eval-steady": ["--test", "steady", "--egr-mode", "nominal", "--points", str(args.points), "--settle-s",
                        f"{args.settle_s:g}", "--window-s", f"{args.window_s:g}", "--seed", "43"],
        "eval-wltp": ["--test", "wltp", "--egr-mode", "nominal", "--duration-s", f"{args.wltp_s:g}", "--seed", "44"],
    }


def fmt(x, spec=".2f") -> str:
    return "  -  " if x is None else format(x, spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--engine", default="eval-engine-9")
    parser.add_argument("--points", type=int, default=342)
    parser.add_argument("--settle-s", type=float, default=30.0)
    parser.add_argument("--window-s", type=float, default=5.0)
    parser.add_argument("--wltp-s", type=float, default=1800.0)
    parser.add_argument("--cal-settle-s", type=float, default=45.0)
    parser.add_argument("--cal-window-s", type=float, default=20.0)
    parser.add_argument("--steps-hold-s", type=float, default=120.0)
    parser.add_argument("--out-name", default=None, help="folder under bench/out/thermal (default: the engine's name)")
    args = parser.parse_args()
    d = OUT / (args.out_name or args.engine)
    d.mkdir(parents=True, exist_ok=True)
    recs = recordings(args)
    for name, options in recs.items():
        if not (d / f"{name}.mcap").exists():
            t0 = time.perf_counter()
            subprocess.run([*RESOTHERM, "simulate", "--engine", args.engine, "--out", str(d / f"{name}.mcap"), "--quiet",
                            "--jobs", "2", *options], check=True)
            print(f"simulated {name}: {time.perf_counter() - t0:.0f} s")
    cache = ["--cache", str(d / "cache")]
    t0 = time.perf_counter()
    subprocess.run([*RESOTHERM, "calibrate", str(d / "cal-steady.mcap"), str(d / "cal-steps.mcap"), "--out", str(d / "cal.yaml"),
                    *cache], check=True)
    t_cal = time.perf_counter() - t0
    evals = [n for n in recs if n.startswith("eval")]
    subprocess.run([*RESOTHERM, "run", *(str(d / f"{n}.mcap") for n in evals), "--out", str(d / "res"), "--calibration",
                    str(d / "cal.yaml"), *cache, "--quiet"], check=True)
    subprocess.run([*RESOTHERM, "run", str(d / "eval-wltp.mcap"), "--out", str(d / "res-ekf"), "--calibration", str(d / "cal.yaml"),
                    "--set", "thermal_model.adaptation=ekf", *cache, "--quiet"], check=True)
    cal = yaml.safe_load((d / "cal.yaml").read_text())
    th = cal["thermal"]
    print(f"\nengine {args.engine}; calibrate {t_cal:.0f} s in all, of which the thermal identification "
          f"{th['fit']['seconds']:.1f} s ({th['fit']['evaluations']} model evaluations, {th['fit']['samples']} samples, "
          f"residual {th['fit']['residual_rms_K']:.2f} K rms)")
    report_constants(th)
    t_ident = time_identification_on_campaign(d / "res" / "eval-steady")
    steady = report_steady(d / "res" / "eval-steady")
    wltp = report_wltp(d, args)
    figures = {"engine": args.engine, "simulator": SIMULATOR, "options": vars(args), "calibrate_s": t_cal,
               "identification": {k: th["fit"][k] for k in ("seconds", "evaluations", "samples", "residual_rms_K")},
               "identification_on_campaign_s": t_ident, "constants": {k: th[k]["value"] for k in
                                                                     ("k_w2", "k_wg", "k_amb_per_s", "tau_s", "tau_flow_exponent")},
               "steady": steady, "wltp": wltp, "paper": PAPER}
    judge("thermal", figures, [("steady mean", steady["model_mean_pct"], PAPER["model"]),
                               ("steady max", steady["model_max_pct"], PAPER["model_max"]),
                               ("WLTP MAE", wltp["model_mae_K"], PAPER["wltp_mae_K"]),
                               ("WLTP cylinder-outlet MAE", wltp["cylinder_outlet_mae_K"], 10.0),
                               ("WLTP fired cycles invalid", 1.0 - wltp["fired_valid_share"], 1.0 - 0.7313),
                               # issue 19: the 95 % band holds the true gas 90-98 % of the time, both bounds
                               ("WLTP turbine band coverage below 90 %", 0.90 - wltp["turbine_band_coverage_95"], 0.0),
                               ("WLTP turbine band coverage above 98 %", wltp["turbine_band_coverage_95"] - 0.98, 0.0)])


def report_constants(th: dict) -> None:
    """The identified eq. 9-13 constants (the simulator's exhaust has other physics: nothing hidden to compare them with)."""
    print("\nidentified (eq. 9-13 fitted to the simulator's own exhaust):")
    for key in ("k_w2", "k_wg", "k_amb_per_s", "tau_s", "tau_flow_exponent"):
        v = th[key]["value"]
        print(f"  {key:18s} {v:10.5g}  (std {th[key]['relative_std']:.3g}, max |corr| {th[key]['max_abs_correlation']:.2f})")


def time_identification_on_campaign(folder: Path) -> float:
    """The same identification on the whole 342-point campaign (its nominal windows start the map): its time."""
    from resotherm.stages.physics.thermal import identify
    from resotherm.stages.thermal_model import ThermalModelParams, constants, series_arrays

    table = pl.read_parquet(folder / "temperatures.parquet")
    windows = pl.read_parquet(folder / "windows.parquet").filter(pl.col("kind") == "nominal")
    p = ThermalModelParams()
    t0 = time.perf_counter()
    ident = identify([series_arrays(table)], [list(zip(windows["t_start_s"], windows["t_end_s"]))], p.speed_nodes_rpm,
                     p.load_nodes_bar, constants(p))
    c = ident.constants
    print(f"\nidentification on the {table['t_s'][-1] / 3600:.2f} h campaign itself ({ident.samples} samples): "
          f"{time.perf_counter() - t0:.1f} s, {ident.cost_evaluations} evaluations, residual {ident.residual_rms_K:.2f} K rms; "
          f"k_w2 {c.k_w2:.1f}, k_wg {c.k_wg:.4f}, k_amb {c.k_amb_per_s:.3g}, tau {c.tau_s:.2f} s")
    return time.perf_counter() - t0


def report_steady(folder: Path) -> dict:
    s = json.loads((folder / "summary.json").read_text())
    t3 = s["error_table"]
    print(f"\nsteady campaign, {s['points']} points (held out): mean |relative error| in % of kelvin (paper's in brackets)")
    print("  " + " ".join(f"{c:>9s}" for c in ["", *t3["columns"]]))
    for row, paper in (("model", {"all": PAPER["model"]}), ("lut", {**PAPER["lut_kinds"], "all": PAPER["lut"]}), ("lut_adapted", {})):
        cells = [f"{fmt(t3[row][c]):>5s}" + (f" [{paper[c]:.2f}]" if c in paper else "") for c in t3["columns"]]
        print(f"  {row:>9s} " + " ".join(f"{c:>9s}" for c in cells))
    print("  count     " + " ".join(f"{t3['count'][c]:>9d}" for c in t3["columns"]))
    print(f"  model: max {fmt(s['max_abs_err_model_pct'])} % (paper 7.4), MAE {fmt(s['points_mae_model_K'])} K, max "
          f"{fmt(s['points_max_abs_err_model_K'])} K; LUT: max {fmt(s['max_abs_err_lut_pct'])} % (paper 22.42), "
          f"MAE {fmt(s['points_mae_lut_K'])} K")
    return {"points": s["points"], "model_mean_pct": s["mean_abs_err_model_pct"], "model_max_pct": s["max_abs_err_model_pct"],
            "model_mae_K": s["points_mae_model_K"], "model_max_K": s["points_max_abs_err_model_K"], "lut_mean_pct": s["mean_abs_err_lut_pct"],
            "lut_max_pct": s["max_abs_err_lut_pct"], "error_table": t3}


def report_wltp(d: Path, args) -> dict:
    s = json.loads((d / "res" / "eval-wltp" / "summary.json").read_text())
    ekf = json.loads((d / "res-ekf" / "eval-wltp" / "summary.json").read_text())["criteria"]["ekf"]
    print(f"\nWLTP, {args.wltp_s:g} s (held out), against the thermocouple:")
    print(f"  {'':22s} {'MAE K':>8s} {'max K':>8s} {'IAE K s':>10s} {'ISE K2 s':>11s} {'corr':>7s}")
    for name, c in (("model (eq. 9-13)", s["criteria"]["model"]), ("LUT (eq. 15)", s["criteria"]["lut"]),
                    ("LUT adapted (sigma)", s["criteria"]["lut_adapted"]), ("model + EKF (fed TC)", ekf)):
        if c:
            print(f"  {name:22s} {fmt(c['mae_K']):>8s} {fmt(c['max_abs_err_K']):>8s} {fmt(c['iae_K_s'], '.0f'):>10s} "
                  f"{fmt(c['ise_K2_s'], '.0f'):>11s} {fmt(c['correlation'], '.4f'):>7s}")
    print(f"  model mean relative error {fmt(s['mean_rel_err_model_series_pct'])} % (paper 1.88 %, MAE {PAPER['wltp_mae_K']} K)")
    t = pl.read_parquet(d / "res" / "eval-wltp" / "temperatures.parquet")
    truth = pl.read_parquet(d / "eval-wltp.truth-series.parquet").sort("t_s")
    j = t.join_asof(truth.select("t_s", "t_turbine_true_K", "t_exp_true_K", "mdot_exh_true_kg_s"), on="t_s")
    gas = (j["t_turbine_model_K"] - j["t_turbine_true_K"]).drop_nulls().drop_nans()
    print(f"  model gas temperature vs the simulator's true gas: MAE {gas.abs().mean():.2f} K, bias {gas.mean():+.2f} K; "
          f"T_exp bias {(j['t_exp_K'] - j['t_exp_true_K']).mean():+.1f} K, m_dot bias "
          f"{100 * ((j['mdot_exh_kg_s'] / j['mdot_exh_true_kg_s']).median() - 1):+.1f} %")
    model = s["criteria"]["model"] or {}
    first = j.filter(pl.col("t_s") <= j["t_s"][0] + 300.0)
    first_mae = float((first["t_turbine_sensor_model_K"] - first["t_turbine_measured_K"]).abs().mean())
    band = j.filter(pl.col("t_turbine_model_u_K").is_finite() & pl.col("t_turbine_true_K").is_finite())
    coverage = float(((band["t_turbine_model_K"] - band["t_turbine_true_K"]).abs() <= 1.96 * band["t_turbine_model_u_K"]).mean())
    print(f"  the first 300 s (cold): model MAE {first_mae:.2f} K against the thermocouple")
    print(f"  the whole WLTP: the model's 95 % band holds the true gas {100 * coverage:.1f} % of the time")
    cycles = wltp_cycles(d)
    return {"seconds": args.wltp_s, "first_300_s_model_mae_K": first_mae, "turbine_band_coverage_95": coverage, **cycles, "model_mae_K": model.get("mae_K"), "model_max_K": model.get("max_abs_err_K"),
            "model_correlation": model.get("correlation"), "model_mean_rel_pct": s["mean_rel_err_model_series_pct"],
            "criteria": s["criteria"], "ekf": ekf, "model_gas_vs_true_gas_mae_K": float(gas.abs().mean()),
            "model_gas_vs_true_gas_bias_K": float(gas.mean())}


def wltp_cycles(d: Path) -> dict:
    """The WLTP's cycles against the simulator's truth: the share of fired cycles valid (the paper: 73.13 % of its
    transient test's), by IMEP, and the cylinder-outlet and EVO temperatures of the valid ones."""
    c = pl.read_parquet(d / "res" / "eval-wltp" / "cycles.parquet")
    t = pl.read_parquet(d / "eval-wltp.truth.parquet").select("cylinder", "cycle", "mass_true_kg", "mass_fuel_kg", "misfire",
                                                               "imep_bar", "t_exh_cyl_true_K", "t_evo_true_K")
    j = c.join(t, on=["cylinder", "cycle"], suffix="_true")
    fired = j.filter((pl.col("mass_fuel_kg") > 0) & ~pl.col("misfire")).with_columns(
        (pl.col("resonance_valid") & ~pl.col("outlier")).alias("ok"))
    bins = {"imep <= 1": (-1e9, 1.0), "1-3": (1.0, 3.0), "3-6": (3.0, 6.0), "> 6": (6.0, 1e9)}
    by_load = {k: float(fired.filter((pl.col("imep_bar_true") > lo) & (pl.col("imep_bar_true") <= hi))["ok"].mean() or 0.0)
               for k, (lo, hi) in bins.items()}
    valid = fired.filter(pl.col("ok"))
    d_exh = (valid["t_exh_cyl_K"] - valid["t_exh_cyl_true_K"]).drop_nans().drop_nulls()
    d_evo = (valid["t_cyl_evo_K"] - valid["t_evo_true_K"]).drop_nans().drop_nulls()
    mass = (j["mass_kg"] / j["mass_true_kg"] - 1.0).drop_nans().drop_nulls()
    out = {"fired_cycles": fired.height, "fired_valid_share": float(fired["ok"].mean()), "fired_valid_share_by_imep_bar": by_load,
           "cylinder_outlet_mae_K": float(d_exh.abs().mean()), "cylinder_outlet_bias_K": float(d_exh.median()),
           "t_evo_bias_K": float(d_evo.median()), "filtered_mass_median_err": float(mass.median()),
           "filtered_mass_median_abs_err": float(mass.abs().median())}
    print(f"  fired cycles valid {100 * out['fired_valid_share']:.1f} % (paper 73.13 %), by IMEP "
          + ", ".join(f"{k}: {100 * v:.0f} %" for k, v in by_load.items())
          + f"; cylinder outlet MAE {out['cylinder_outlet_mae_K']:.1f} K, bias {out['cylinder_outlet_bias_K']:+.1f} K; "
          f"T_EVO bias {out['t_evo_bias_K']:+.1f} K; filtered mass median error {100 * out['filtered_mass_median_err']:+.2f} %")
    return out


if __name__ == "__main__":
    main()
