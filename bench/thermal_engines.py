"""Benchmark: the gas estimate against the true gas on engines never used in development (issue 32).

For every engine of a declared list (``bench/engine_lists.json``, default ``thermal-holdout``; an entry is a name, the
cell's geometry, or a name with its geometry, as the engines bench's), simulated once into
``bench/out/thermal/ENGINE/`` with ``bench/thermal.py``'s recordings (EGR-closed map points and steps to calibrate
on; a held-out steady campaign with EGR nominal and a cold-start WLTP to judge on), three chains are calibrated and
run on the same recordings:

- ``current``: this checkout's chain, reading the recordings' probe sheet (contract 1.2) where they carry one;
- ``no_sheet``: the same chain told not to read the sheet (``thermal_model.read_probe_sheet: false``): the
  installation assumed, the band wider;
- ``before`` (with ``--baseline COMMIT``): the chain before this change, the executable in ``RESOTHERM_BASELINE``
  run in its own checkout (its ``pipeline.yaml``).

Per engine and chain: the gas estimate against the simulator's **true gas** over the WLTP (MAE, bias, the first
300 s) and at the steady points (mean relative error); the thermocouple model against the **thermocouple**
(WLTP MAE); the cylinder-outlet temperature against its truth (MAE, and by IMEP); the 95 % band's coverage of the
true gas; and the probe parameters the calibration identified beside the simulator's hidden installation. To say
where a gas error comes from: the thermocouple model's bias against the thermocouple, the modelled probe error's
bias against the true one (the tip less the gas), and the modelled probe wall's bias against the simulator's.
Goals (issue 32): WLTP gas MAE <= 9.62 K on every engine and <= 7 K median; steady mean <= 1.0 %; thermocouple
model <= 7 K; cylinder outlet <= 10 K; coverage 90-98 % pooled, >= 85 % per engine. An engine that misses stays in
the table with its miss.

Writes ``bench/results/thermal-<list>.json``.

    .venv/bin/python bench/thermal_engines.py [--list thermal-holdout] [--baseline COMMIT] [--jobs 2]
        [--points 12] [--wltp-s 1800] [--engines N]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]  # bench/ingest.py shadows the package

import argparse  # noqa: E402
import concurrent.futures as cf  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import runpy  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
import yaml  # noqa: E402

write_result = runpy.run_path(str(HERE / "bench_results.py"))["write_result"]
thermal = runpy.run_path(str(HERE / "thermal.py"))
engines_bench = runpy.run_path(str(HERE / "engines.py"))
OUT = HERE / "out" / "thermal"
ROOT = HERE.parent
RESOTHERM = str(Path(sys.executable).parent / "resotherm")
GOALS = {"wltp_gas_mae_K": 9.62, "wltp_gas_mae_median_K": 7.0, "steady_gas_mean_pct": 1.0, "wltp_sensor_mae_K": 7.0,
         "cylinder_outlet_mae_K": 10.0, "coverage_pooled": (0.90, 0.98), "coverage_engine_min": 0.85}
IMEP_BINS = {"< 3": (-1e9, 3.0), "3-6": (3.0, 6.0), "6-10": (6.0, 10.0), "> 10": (10.0, 1e9)}


def geometry_options(geo: list | None) -> list[str]:
    """``resotherm simulate``'s geometry options for a list entry's (cylinders, bore, stroke, conrod (mm), compression
    ratio, resolution, EVO, IVC (deg)), as the engines bench gives them; none for a bare name (the cell's geometry)."""
    return [] if geo is None else engines_bench["geometry_options"](*geo)


def simulate(d: Path, engine: str, geo: list | None, args) -> None:
    for name, options in thermal["recordings"](args).items():
        if not (d / f"{name}.mcap").exists():
            subprocess.run([RESOTHERM, "simulate", "--engine", engine, "--out", str(d / f"{name}.mcap"), "--quiet",
                            "--jobs", "1", *geometry_options(geo), *options], check=True)


def chain(d: Path, label: str, exe: str, cwd: Path, pipeline: Path | None) -> float:
    """Calibrate and run one chain on the engine's recordings into ``d/label``; its seconds."""
    out = d / label
    out.mkdir(exist_ok=True)
    pipe = [] if pipeline is None else ["--pipeline", str(pipeline)]
    t0 = time.perf_counter()
    if not (out / "cal.yaml").exists():
        subprocess.run([exe, "calibrate", str(d / "cal-steady.mcap"), str(d / "cal-steps.mcap"), "--out", str(out / "cal.yaml"),
                        "--cache", str(out / "cache"), *pipe], check=True, cwd=cwd, stdout=subprocess.DEVNULL)
    if not (out / "res" / "eval-wltp" / "summary.json").exists():
        subprocess.run([exe, "run", str(d / "eval-steady.mcap"), str(d / "eval-wltp.mcap"), "--out", str(out / "res"),
                        "--calibration", str(out / "cal.yaml"), "--cache", str(out / "cache"), "--quiet", *pipe],
                       check=True, cwd=cwd, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _mean(x) -> float | None:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def evaluate(d: Path, label: str) -> dict:
    """One chain's figures against the truth (see the module's docstring)."""
    res = d / label / "res"
    t = pl.read_parquet(res / "eval-wltp" / "temperatures.parquet")
    truth = pl.read_parquet(d / "eval-wltp.truth-series.parquet").sort("t_s")
    walls = [c for c in ("t_probe_wall_true_K",) if c in truth.columns]  # in the truth since issue 32's second list
    j = t.join_asof(truth.select("t_s", "t_turbine_true_K", "t_turbine_thermocouple_K", *walls), on="t_s")
    gas = (j["t_turbine_model_K"] - j["t_turbine_true_K"]).to_numpy()
    # where the gas error comes from: the probe's steady-and-lag error as modelled against the true one (the
    # thermocouple's tip less the gas), and the wall the probe radiates to against the simulator's
    probe_error = ((j["t_turbine_sensor_model_K"] - j["t_turbine_model_K"])
                   - (j["t_turbine_thermocouple_K"] - j["t_turbine_true_K"])).to_numpy()
    wall_error = ((j["t_probe_wall_K"] - j["t_probe_wall_true_K"]).to_numpy()
                  if walls and "t_probe_wall_K" in j.columns else np.full(j.height, np.nan))
    first = (j["t_s"] <= j["t_s"][0] + 300.0).to_numpy()
    sensor = (j["t_turbine_sensor_model_K"] - j["t_turbine_measured_K"]).to_numpy()
    u = j["t_turbine_model_u_K"].to_numpy() if "t_turbine_model_u_K" in j.columns else np.full(j.height, np.nan)
    ok = np.isfinite(gas) & np.isfinite(u)
    held = int((np.abs(gas[ok]) <= 1.96 * u[ok]).sum())
    # steady: the held-out campaign's windows, the gas against the true gas
    ts = pl.read_parquet(res / "eval-steady" / "temperatures.parquet")
    tr = pl.read_parquet(d / "eval-steady.truth-series.parquet").sort("t_s")
    js = ts.join_asof(tr.select("t_s", "t_turbine_true_K"), on="t_s")
    windows = pl.read_parquet(res / "eval-steady" / "windows.parquet")
    rel = []
    for a, b in zip(windows["t_start_s"], windows["t_end_s"]):
        w = js.filter((pl.col("t_s") >= a) & (pl.col("t_s") <= b))
        m, g = _mean(w["t_turbine_model_K"]), _mean(w["t_turbine_true_K"])
        if m is not None and g is not None:
            rel.append(100.0 * abs(m - g) / g)
    # the cylinder outlet of the WLTP's valid fired cycles, by IMEP
    c = pl.read_parquet(res / "eval-wltp" / "cycles.parquet")
    ct = pl.read_parquet(d / "eval-wltp.truth.parquet").select("cylinder", "cycle", "mass_fuel_kg", "misfire", "imep_bar",
                                                               "t_exh_cyl_true_K")
    cj = c.join(ct, on=["cylinder", "cycle"], suffix="_true").filter(
        (pl.col("mass_fuel_kg") > 0) & ~pl.col("misfire") & pl.col("resonance_valid") & ~pl.col("outlier"))
    d_exh = (cj["t_exh_cyl_K"] - cj["t_exh_cyl_true_K"]).to_numpy()
    imep = cj["imep_bar_true"].to_numpy()
    by_imep = {k: _mean(np.abs(d_exh[(imep > lo) & (imep <= hi)])) for k, (lo, hi) in IMEP_BINS.items()}
    out = {"wltp_gas_mae_K": _mean(np.abs(gas)), "wltp_gas_bias_K": _mean(gas),
           "wltp_gas_first_300_s_mae_K": _mean(np.abs(gas[first])), "wltp_sensor_mae_K": _mean(np.abs(sensor)),
           "wltp_sensor_bias_K": _mean(sensor), "wltp_probe_error_bias_K": _mean(probe_error),
           "wltp_probe_wall_bias_K": _mean(wall_error),
           "steady_gas_mean_pct": float(np.mean(rel)) if rel else None, "steady_gas_max_pct": float(np.max(rel)) if rel else None,
           "steady_points": len(rel), "cylinder_outlet_mae_K": _mean(np.abs(d_exh)), "cylinder_outlet_bias_K": _mean(d_exh),
           "cylinder_outlet_mae_by_imep_K": by_imep, "band_samples": int(ok.sum()), "band_held": held,
           "band_coverage_95": held / ok.sum() if ok.sum() else None}
    cal = yaml.safe_load((d / label / "cal.yaml").read_text())
    probe = (cal.get("thermal") or {}).get("probe")
    if probe:
        out["probe"] = {"installation": probe["installation"],
                        "identified": {k: v["value"] for k, v in probe["parameters"].items()},
                        "std": {k: v["std"] for k, v in probe["parameters"].items()}}
    s = json.loads((res / "eval-wltp" / "summary.json").read_text())
    out["probe_run"] = (s.get("probe") or {}).get("installation")
    return out


def hidden_probe(engine: str, geo: list | None = None) -> dict:
    """The simulator's installation (the judge may read it; the estimator never does)."""
    from resotherm.recordings.simulator.engine import Engine, Geometry
    from resotherm.recordings.simulator.exhaust import layout

    e = Engine(engine) if geo is None else Engine(engine, Geometry.build(
        cylinders=geo[0], bore_mm=geo[1], stroke_mm=geo[2], conrod_mm=geo[3], compression_ratio=geo[4], evo_deg=geo[6],
        ivc_deg=geo[7]))
    p = e.hidden.probe
    return {"sheath_m": p.diameter_mm * 1e-3, "immersion_m": p.immersion_mm * 1e-3, "pipe_id_m": float(layout(e).D_m),
            "emissivity": p.emissivity, "capacity_factor": p.capacity_factor, "sheath_k_W_per_m_K": p.sheath_W_per_m_K,
            "boss_length_m": p.boss_length_mm * 1e-3, "ageing_rel": p.ageing_rel, "sheet": p.sheet is not None}


def one_engine(entry: str | list, args) -> dict:
    """One list entry (a name, or [name, cylinders, bore, stroke, conrod, compression ratio, resolution, EVO, IVC])."""
    engine, geo = (entry, None) if isinstance(entry, str) else (entry[0], list(entry[1:]))
    d = OUT / engine
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    simulate(d, engine, geo, args)
    row = {"engine": engine, "simulate_s": time.perf_counter() - t0, "hidden_probe": hidden_probe(engine, geo), "chains": {}}
    if geo is not None:
        row.update(cylinders=geo[0], bore_mm=geo[1], resolution_deg=geo[5])
    from resotherm.recordings.simulator.engine import hidden_constants
    row["hidden_heat_transfer"] = {"woschni_scale": hidden_constants(engine).woschni_scale,
                                   "gas_exchange_heat_scale": hidden_constants(engine).gas_exchange_heat_scale}
    no_sheet = d / "pipeline-no-sheet.yaml"
    text = (ROOT / "pipeline.yaml").read_text()
    no_sheet.write_text(text.replace("      probe_model: physical", "      probe_model: physical\n      read_probe_sheet: false"))
    chains = [("current", RESOTHERM, ROOT, None), ("no_sheet", RESOTHERM, ROOT, no_sheet)]
    if args.baseline:
        exe = os.environ["RESOTHERM_BASELINE"]
        chains.append(("before", exe, Path(exe).resolve().parent.parent.parent, None))
    for label, exe, cwd, pipe in chains:
        seconds = chain(d, label, exe, cwd, pipe)
        row["chains"][label] = {**evaluate(d, label), "seconds": seconds}
    return row


def pooled(rows: list[dict], label: str) -> dict:
    got = [r["chains"][label] for r in rows if label in r["chains"]]
    n = sum(g["band_samples"] for g in got)
    mae = [g["wltp_gas_mae_K"] for g in got if g["wltp_gas_mae_K"] is not None]
    return {"engines": len(got), "wltp_gas_mae_median_K": statistics.median(mae) if mae else None,
            "wltp_gas_mae_max_K": max(mae) if mae else None,
            "coverage_pooled": sum(g["band_held"] for g in got) / n if n else None,
            "coverage_min": min((g["band_coverage_95"] for g in got if g["band_coverage_95"] is not None), default=None)}


def misses(rows: list[dict], label: str) -> list[str]:
    out = []
    for r in rows:
        g = r["chains"].get(label)
        if g is None:
            continue
        for key in ("wltp_gas_mae_K", "steady_gas_mean_pct", "wltp_sensor_mae_K", "cylinder_outlet_mae_K"):
            if g[key] is None or g[key] > GOALS[key]:
                out.append(f"{r['engine']}: {key} {g[key] if g[key] is None else round(g[key], 2)} > {GOALS[key]}")
        if g["band_coverage_95"] is None or g["band_coverage_95"] < GOALS["coverage_engine_min"]:
            out.append(f"{r['engine']}: band coverage {g['band_coverage_95']} < {GOALS['coverage_engine_min']}")
    p = pooled(rows, label)
    if p["wltp_gas_mae_median_K"] is None or p["wltp_gas_mae_median_K"] > GOALS["wltp_gas_mae_median_K"]:
        out.append(f"median WLTP gas MAE {p['wltp_gas_mae_median_K']} > {GOALS['wltp_gas_mae_median_K']}")
    lo, hi = GOALS["coverage_pooled"]
    if p["coverage_pooled"] is None or not lo <= p["coverage_pooled"] <= hi:
        out.append(f"pooled coverage {p['coverage_pooled']} outside {lo}-{hi}")
    return out


def fmt(x, spec=".1f") -> str:
    return "-" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", default="thermal-holdout")
    ap.add_argument("--baseline", default=None, help="commit of the chain before this change (its executable: RESOTHERM_BASELINE)")
    ap.add_argument("--jobs", type=int, default=2, help="engines at once")
    ap.add_argument("--engines", type=int, default=None, help="only the first N of the list")
    ap.add_argument("--names", default=None, help="development only: these engines (comma-separated) instead of a list, "
                                                  "written to thermal-dev.json")
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--settle-s", type=float, default=25.0)
    ap.add_argument("--window-s", type=float, default=5.0)
    ap.add_argument("--wltp-s", type=float, default=1800.0)
    ap.add_argument("--cal-settle-s", type=float, default=25.0)
    ap.add_argument("--cal-window-s", type=float, default=10.0)
    ap.add_argument("--steps-hold-s", type=float, default=60.0)
    args = ap.parse_args()
    engines = (args.names.split(",") if args.names else json.loads((HERE / "engine_lists.json").read_text())[args.list])[: args.engines]
    if args.names:
        args.list = "dev"
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one_engine, engines, [args] * len(engines)))
    labels = [lab for lab in ("current", "no_sheet", "before") if any(lab in r["chains"] for r in rows)]
    for label in labels:
        print(f"\n{label}: gas vs TRUE gas (WLTP MAE, bias, first 300 s; steady mean %), thermocouple model vs THERMOCOUPLE "
              "(WLTP MAE), cylinder outlet vs truth (MAE), band coverage of the true gas")
        for r in rows:
            g = r["chains"][label]
            print(f"  {r['engine']:18s} gas {fmt(g['wltp_gas_mae_K']):>5s} K {fmt(g['wltp_gas_bias_K'], '+.1f'):>6s} "
                  f"{fmt(g['wltp_gas_first_300_s_mae_K']):>5s}  steady {fmt(g['steady_gas_mean_pct'], '.2f'):>5s} %  "
                  f"TC model {fmt(g['wltp_sensor_mae_K']):>5s} K  outlet {fmt(g['cylinder_outlet_mae_K']):>5s} K  "
                  f"band {fmt(100 * g['band_coverage_95'] if g['band_coverage_95'] is not None else None):>5s} %")
        p = pooled(rows, label)
        print(f"  median gas MAE {fmt(p['wltp_gas_mae_median_K'])} K, max {fmt(p['wltp_gas_mae_max_K'])} K; pooled coverage "
              f"{fmt(100 * p['coverage_pooled'] if p['coverage_pooled'] is not None else None)} %")
        for m in misses(rows, label):
            print(f"  MISS {m}")
    path = write_result(f"thermal-{args.list}", {
        "list": args.list, "engines": engines, "options": vars(args), "goals": GOALS, "rows": rows,
        "pooled": {lab: pooled(rows, lab) for lab in labels}, "misses": {lab: misses(rows, lab) for lab in labels},
        "seconds": time.perf_counter() - t0})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
