"""Benchmark: what the turbine-inlet band cannot see, the thermocouple's own installation error against the gas.

The thermal model is identified against the thermocouple (first paper, section 4), so its gas temperature
inherits the thermocouple's error against the gas: conduction along the sheath to a cooler boss and radiation
to the housing. Nothing in contract 1.1 records the installation (immersion, boss, emissivity; the DBC says
"1.5 mm sheathed" and nothing more), so the band carries that error as a prior (``thermocouple_u_rel``).

On engines used nowhere else (``held-tc-1`` .. ``held-tc-N``, each with its own probe installation, hidden): the
model identified on the engine's warm map points and steps, then the first ``--wltp-s`` of a cold-start WLTC
(another seed). Prints per engine the thermocouple's error against the simulator's true gas (noise-free) in the
first minute and after, the model's gas against the true gas, the sensor model against the thermocouple and the
stage's band's coverage of the true gas; pooled, that coverage and, for comparison, the coverage a textbook bound
of the installation error would give: a fin (conduction to a boss at the model's wall temperature,
(T - T_w) / cosh(m L), m = sqrt(rho c / (k tau)) from the identified lag) plus radiation to that wall,
eps sigma (T^4 - T_w^4) / (h + 4 eps sigma T^3), h = rho c d / (4 tau), for immersions L the contract does
not state. The spread of those coverages with L is the point: the band needs a figure the recording lacks.

Writes ``bench/results/tc_installation.json``; no anchor (it measures, it does not judge).

    .venv/bin/python bench/tc_installation.py [--wltp-s 600] [--engines 8]
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]  # bench/ingest.py shadows the package

import argparse  # noqa: E402
import runpy  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from resotherm.recordings.simulator.exhaust_truth import estimator_series, exhaust_truth, exhaust_truth_wltp  # noqa: E402
from resotherm.stages.physics import exhaust as ex  # noqa: E402
from resotherm.stages.physics.thermal import identify, predict, running_rms_K, turbine_inlet_u_K  # noqa: E402
from resotherm.stages.thermal_model import LOAD_NODES_BAR, SPEED_NODES_RPM, ThermalModelParams, constants  # noqa: E402

write_result = runpy.run_path(str(HERE / "bench_results.py"))["write_result"]

STEFAN_BOLTZMANN = 5.670374419e-8  # W/(m^2 K^4)
SHEATH_RHO_C = 3.5e6  # J/(m^3 K): a mineral-insulated Inconel sheath (Inconel 600 3.8e6, MgO 3.1e6)
SHEATH_K = 15.0  # W/(m K)
SHEATH_D_M = 1.5e-3  # the DBC's comment on TurbineInletTemp
EMISSIVITY = 0.9  # an oxidised sheath, the upper end
IMMERSIONS_M = (0.010, 0.015, 0.020, 0.025)


def installation_bound_K(T_gas, T_wall, tau_s, immersion_m: float) -> np.ndarray:
    """Conduction (a fin of length ``immersion_m`` to a boss at ``T_wall``) plus radiation to ``T_wall``, K."""
    m = np.sqrt(SHEATH_RHO_C / (SHEATH_K * tau_s))
    h = SHEATH_RHO_C * SHEATH_D_M / (4.0 * tau_s)
    radiation = EMISSIVITY * STEFAN_BOLTZMANN * (T_gas**4 - T_wall**4) / (h + 4.0 * EMISSIVITY * STEFAN_BOLTZMANN * T_gas**3)
    return (T_gas - T_wall) / np.cosh(m * immersion_m) + radiation


def one_engine(name: str, seed: int, wltp_s: float) -> dict:
    """Identify on the engine's warm map points and steps, predict its cold-start WLTC: the figures above."""
    engine, truth, windows = exhaust_truth(name, seed=seed)
    initial = constants(ThermalModelParams())  # the stage's uncalibrated start
    ident = identify([estimator_series(truth)], [windows], SPEED_NODES_RPM, LOAD_NODES_BAR, initial, stride=10)
    c = ident.constants
    _, tw = exhaust_truth_wltp(name, seed=seed + 100, duration_s=wltp_s)
    s = estimator_series(tw)
    out = predict(s, c)
    every, n = tw["t_s"].size // s["t_s"].size, s["t_s"].size
    gas_T, tc_T = tw["t_turbine_true_K"][::every][:n], tw["t_turbine_thermocouple_K"][::every][:n]
    dt = float(np.median(np.diff(s["t_s"])))
    defaults = ThermalModelParams()
    check = running_rms_K(out["t_sensor_K"] - s["t_measured_K"], dt, defaults.check_window_s)
    model_part = np.fmax(ident.residual_rms_K, check)
    u = turbine_inlet_u_K(0.0, out["t_ti_K"], ident.residual_rms_K, defaults.thermocouple_u_rel, check)
    err = out["t_ti_K"] - gas_T
    minute = int(round(60.0 / dt))
    tau = ex.thermocouple_tau_s(c.tau_s, s["mdot_exh_kg_s"], c.tau_flow_exponent)
    bounds = {}
    for L in IMMERSIONS_M:
        bound = installation_bound_K(out["t_ti_K"], out["t_wall2_K"], tau, L)
        bounds[f"{L * 1e3:g}_mm"] = {name: int((np.abs(err) <= 1.96 * np.sqrt(model_part**2 + part**2)).sum())
                                     for name, part in (("bound_as_u", bound), ("rectangular", bound / np.sqrt(3.0)))}
    h = engine.hidden
    return {"engine": name, "samples": n, "held": int((np.abs(err) <= 1.96 * u).sum()),
            "probe_hidden": {"diameter_mm": h.tc_diameter_mm, "immersion_mm": h.tc_immersion_mm, "emissivity": h.tc_emissivity},
            "identification_rms_K": ident.residual_rms_K,
            "thermocouple_vs_gas_K": {"first_minute": float((tc_T - gas_T)[:minute].mean()), "rest": float((tc_T - gas_T)[minute:].mean())},
            "model_gas_vs_gas_K": {"first_minute": float(err[:minute].mean()), "rest": float(err[minute:].mean()),
                                   "mae": float(np.abs(err).mean())},
            "sensor_model_vs_thermocouple_mae_K": float(np.abs(out["t_sensor_K"] - s["t_measured_K"]).mean()),
            "bounds_held": bounds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wltp-s", type=float, default=600.0)
    ap.add_argument("--engines", type=int, default=8, help="engines held-tc-1 .. held-tc-N")
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = []
    print(f"cold-start WLTC, {args.wltp_s:g} s, each engine identified on its own warm map points and steps; K, first "
          "minute / rest; the probe is the simulator's, hidden from the estimator")
    print(f"{'engine':11s} {'probe d, L, eps':>19s} {'TC vs gas':>15s} {'model gas vs gas':>17s} {'sensor MAE':>10s} {'band holds':>10s}")
    for i in range(1, args.engines + 1):
        r = one_engine(f"held-tc-{i}", seed=i, wltp_s=args.wltp_s)
        rows.append(r)
        p, tc, g = r["probe_hidden"], r["thermocouple_vs_gas_K"], r["model_gas_vs_gas_K"]
        print(f"{r['engine']:11s} {p['diameter_mm']:5.2f} {p['immersion_mm']:5.1f} mm {p['emissivity']:4.2f} "
              f"{tc['first_minute']:+7.1f} {tc['rest']:+6.1f} {g['first_minute']:+8.1f} {g['rest']:+7.1f} "
              f"{r['sensor_model_vs_thermocouple_mae_K']:10.2f} {100 * r['held'] / r['samples']:9.1f}%")
    total = sum(r["samples"] for r in rows)
    coverage = sum(r["held"] for r in rows) / total
    per_engine = [r["held"] / r["samples"] for r in rows]
    print(f"\nthe stage's 95 % band (thermocouple prior {ThermalModelParams().thermocouple_u_rel:g} of degC) holds the true "
          f"gas {100 * coverage:.1f} % of the time pooled, {100 * min(per_engine):.1f}-{100 * max(per_engine):.1f} % per engine "
          "(goal 90-98 %)")
    print(f"with a textbook installation bound in place of the prior ({SHEATH_D_M * 1e3:g} mm sheath, emissivity {EMISSIVITY:g}, "
          "boss and wall at the model's wall), pooled, by the immersion the contract does not state:")
    pooled = {}
    for key in rows[0]["bounds_held"]:
        pooled[key] = {name: sum(r["bounds_held"][key][name] for r in rows) / total for name in ("bound_as_u", "rectangular")}
        print(f"  {key.replace('_', ' '):>6s}: {100 * pooled[key]['bound_as_u']:.1f} % (bound as u), "
              f"{100 * pooled[key]['rectangular']:.1f} % (rectangular)")
    print(f"\ntime {time.perf_counter() - t0:.0f} s")
    path = write_result("tc_installation", {
        "wltp_s": args.wltp_s, "engines": rows, "band_coverage_95_pooled": coverage, "band_coverage_95_per_engine": per_engine,
        "thermocouple_u_rel": ThermalModelParams().thermocouple_u_rel, "installation_bound_coverage_pooled": pooled,
        "sheath_d_mm": SHEATH_D_M * 1e3, "emissivity": EMISSIVITY, "seconds": time.perf_counter() - t0})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
