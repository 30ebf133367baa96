"""``resotherm calibrate``: identify the engine's constants from reference recordings.

The resonance calibration (the first paper's reference [28]; ``../shared/method-notes.md``):
on steady windows of recordings with the EGR valve closed, the sensors' mass m_air (1 + F_st /
lambda) is a valid reference, and the effective Bessel constant k_b = factor * 1.8412 is chosen
so that the median resonance mass over those windows equals it. The mass scales with
gamma(T) k_b^2, T itself with 1 / (gamma k_b^2), so the factor is solved (brentq) rather than
taken as a square root. The calibration file carries the stage parameters it sets, its units,
the recordings used and the fit statistics; ``resotherm run --calibration`` applies it.

The exhaust's thermal constants (first paper, section 4, "Model calibration") follow once the
resonance is calibrated: the pipeline runs again with the new k_b, and on every recording with a
turbine-inlet thermocouple ``stages.physics.thermal.identify`` fits k_w1 k_corr(n, N), k_w2, k_wg,
k_amb and the thermocouple's tau (the steady nominal windows start the map, the whole series of
every recording, steps test included, fix all at once). The look-up table Delta T(n, N) of eq. 15
is fitted on the same nominal windows. Both go into the same file.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import polars as pl
import yaml
from scipy.optimize import brentq

from stages.physics import gas
from stages.physics.resonance import BESSEL_10

from .batch import run_batch
from .execute import RunOptions, file_hash
from .pipeline import Pipeline

CALIBRATION_VERSION = 1
MASS_STAGE = "trapped_mass"
VE_STAGE = "speed_density"
THERMAL_STAGE = "thermal_model"
LUT_STAGE = "lut_baseline"


class CalibrationError(Exception):
    pass


def _rescaled_mass(m1, T1, lam, factor: float, iterations: int = 6):
    """The resonance mass at k_b * factor from the one at k_b: m ~ gamma(T) k_b^2, T ~ 1 / (gamma k_b^2)."""
    g1 = gas.gamma_from_lambda(T1, lam)
    T = T1 / factor**2
    for _ in range(iterations):
        T = T1 * g1 / (gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lam) * factor**2)
    return m1 * factor**2 * gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lam) / g1


def reference_cycles(out_root: Path, stems: list[str]) -> tuple[pl.DataFrame, list[dict]]:
    """Valid cycles inside the steady windows of EGR-closed recordings, with their sensor mass."""
    rows, used = [], []
    for stem in stems:
        folder = out_root / stem
        info = json.loads((folder / "recording.json").read_text())
        test = info["metadata"].get("test", {})
        windows = pl.read_parquet(folder / "windows.parquet")
        if test.get("egr_mode") != "closed" or windows.height == 0:
            used.append({"recording": stem, "used": False,
                         "why": "EGR not closed" if test.get("egr_mode") != "closed" else "no steady window"})
            continue
        cycles = pl.read_parquet(folder / "cycles.parquet")
        cycles = cycles.join_where(windows.select("point_id", "t_start_s", "t_end_s"),
                                   pl.col("t_s") >= pl.col("t_start_s"), pl.col("t_s") <= pl.col("t_end_s"))
        cycles = cycles.filter(pl.col("resonance_valid") & pl.col("mass_sensor_kg").is_not_null()
                               & pl.col("mass_raw_kg").is_finite())
        rows.append(cycles.select("cylinder", "cycle", "point_id", "mass_raw_kg", "t_res_K", "lambda", "mass_sensor_kg",
                                  "k_b", "speed_rpm", "p_int_bar", "rho_int_kg_m3").with_columns(pl.lit(stem).alias("recording")))
        used.append({"recording": stem, "used": True, "engine_id": test.get("engine_id"), "windows": windows.height,
                     "cycles": cycles.height})
    if not rows or sum(r.height for r in rows) == 0:
        raise CalibrationError("no valid cycle in a steady window of an EGR-closed recording: nothing to calibrate on")
    return pl.concat(rows), used


def solve_factor(ref: pl.DataFrame) -> dict:
    m1, T1, lam = (ref[c].to_numpy() for c in ("mass_raw_kg", "t_res_K", "lambda"))
    m_ref = ref["mass_sensor_kg"].to_numpy()
    base = float(ref["k_b"][0]) / BESSEL_10

    def solve(sel) -> float:
        """The factor whose rescaled resonance mass has the reference's median over the cycles ``sel``."""
        return brentq(lambda f: float(np.median(m_ref[sel] / _rescaled_mass(m1[sel], T1[sel], lam[sel], f))) - 1.0,
                      0.5, 2.0, xtol=1e-9)

    factor = solve(np.ones(m1.size, dtype=bool))
    ratio = m_ref / _rescaled_mass(m1, T1, lam, factor)
    # the same solve per steady window: how much the windows disagree on the factor
    point = (ref["recording"] + "/" + ref["point_id"]).to_numpy()
    windows = [point == p for p in np.unique(point)]
    point_ratios = [float(np.median(ratio[s])) for s in windows]
    point_factors = [solve(s) for s in windows]
    return {
        "k_b_factor": float(factor * base),
        "k_b_effective": float(factor * base * BESSEL_10),
        "cycles": int(ref.height),
        "windows": len(point_factors),
        "residual_mad": float(1.4826 * np.median(np.abs(ratio - 1.0))),
        "window_ratio_std": float(np.std(point_ratios, ddof=1)) if len(point_ratios) > 1 else None,
        "factor_window_std": float(np.std(point_factors, ddof=1)) if len(point_factors) > 1 else None,
    }


def fit_volumetric_efficiency(ref: pl.DataFrame, swept_m3: float) -> dict:
    """Least squares of VE = m_air / (rho_int V_d) on the terms of ``stages.speed_density`` over the
    steady windows (one median per window: the windows weigh alike), EGR closed so m_air is the charge."""
    from stages.speed_density import TERMS, ve_terms

    per = (ref.filter(pl.col("rho_int_kg_m3").is_not_null())
           .with_columns((pl.col("mass_sensor_kg") / (1.0 + gas.F_STOICH / pl.col("lambda"))
                          / (pl.col("rho_int_kg_m3") * swept_m3)).alias("ve"))
           .group_by("recording", "point_id").agg(pl.col("ve").median(), pl.col("speed_rpm").median(),
                                                  pl.col("p_int_bar").median()))
    if per.height < len(TERMS):
        return {"identified": False, "why": f"{per.height} steady windows with intake density, {len(TERMS)} needed"}
    X = ve_terms(per["speed_rpm"].to_numpy(), per["p_int_bar"].to_numpy())
    y = per["ve"].to_numpy()
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - (X * coef).sum(axis=1)
    return {"identified": True, "terms": list(TERMS), "coefficients": [float(c) for c in coef],
            "windows": int(per.height), "rms_residual": float(np.sqrt(np.mean(resid**2))),
            "ve_range": [float(y.min()), float(y.max())]}


def _thermal_inputs(out_root: Path, stems: list[str]):
    """Per recording with a thermocouple: its series (physics form), its nominal steady windows, the table."""
    from stages.thermal_model import series_arrays

    found = []
    for stem in stems:
        folder = out_root / stem
        if not (folder / "temperatures.parquet").exists():
            continue
        table = pl.read_parquet(folder / "temperatures.parquet")
        if table.height == 0 or table["t_turbine_measured_K"].null_count() == table.height:
            continue
        windows = pl.read_parquet(folder / "windows.parquet")
        nominal = windows.filter(pl.col("kind") == "nominal") if windows.height else windows
        found.append((stem, table, series_arrays(table), [(float(a), float(b)) for a, b in
                                                           zip(nominal["t_start_s"], nominal["t_end_s"])] if nominal.height else []))
    return found


def identify_thermal(pipeline: Pipeline, found: list) -> tuple[dict, dict]:
    """The thermal constants and the LUT from the recordings ``found``: (stage_params, the file's section)."""
    import time

    from stages.lut_baseline import LutParams, lut_load
    from stages.physics.maps import fit_map
    from stages.physics.thermal import BOUNDS, SCALARS, identify, window_means
    from stages.thermal_model import constants

    tparams = pipeline.stages[THERMAL_STAGE].params
    t0 = time.perf_counter()
    ident = identify([f[2] for f in found], [f[3] for f in found], tparams.speed_nodes_rpm, tparams.load_nodes_bar,
                     constants(tparams))
    seconds = time.perf_counter() - t0
    c = ident.constants
    stage_params = {THERMAL_STAGE: {
        "speed_nodes_rpm": list(tparams.speed_nodes_rpm), "load_nodes_bar": list(tparams.load_nodes_bar),
        "k_w1_map_W_per_K": [[round(v, 4) for v in row] for row in c.k_w1_map.values],
        "k_w2_W_per_K": round(c.k_w2, 5), "k_wg": round(c.k_wg, 7), "k_amb_per_s": float(f"{c.k_amb_per_s:.6g}"),
        "sensor_tau_s": round(c.tau_s, 4), "sensor_flow_exponent": round(c.tau_flow_exponent, 4), "calibrated": True}}
    units = {"k_w2": "W/K/(kg/s)^0.8", "k_wg": "1/s/(kg/s)^0.8", "k_amb_per_s": "1/s", "tau_s": "s (at 0.05 kg/s)",
             "tau_flow_exponent": "-"}
    section = {
        "model": "first paper eq. 9-13, sign of eq. 4 corrected; k_corr load axis = IMEP (bar)",
        "k_w1_k_corr": {"unit": "W/K/(kg/s)^0.8", "speed_nodes_rpm": list(tparams.speed_nodes_rpm),
                        "load_nodes_bar": list(tparams.load_nodes_bar), "values": stage_params[THERMAL_STAGE]["k_w1_map_W_per_K"],
                        "note": "only the product k_w1 k_corr(n, N) is identifiable; k_w1 alone is a normalisation"},
        **{k: {"value": getattr(c, k), "unit": units[k], "relative_std": ident.std[k],
               "max_abs_correlation": ident.correlation[k], "bounds": list(BOUNDS[k])} for k in SCALARS},
        "fit": {"residual_rms_K": ident.residual_rms_K, "samples": ident.samples, "steady_windows_step1": ident.step1_points,
                "evaluations": ident.cost_evaluations, "status": ident.status, "seconds": round(seconds, 2),
                "recordings": [f[0] for f in found]},
    }
    lparams = pipeline.stages[LUT_STAGE].params if LUT_STAGE in pipeline.stages else LutParams()
    rows = []
    for _stem, table, s, windows in found:
        if not windows or table["t_int_K"].null_count() == table.height:
            continue
        lut_s = {"t_s": s["t_s"], "dT": table["t_turbine_measured_K"].to_numpy() - table["t_int_K"].to_numpy(),
                 "n": s["speed_rpm"], "load": lut_load(table)}
        rows.append(window_means(lut_s, windows, ("dT", "n", "load")))
    if rows and LUT_STAGE in pipeline.stages:
        m = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
        table_map = fit_map(lparams.speed_nodes_rpm, lparams.load_nodes_bar, m["n"], m["load"], m["dT"], smoothing=1.0)
        fitted = table_map(m["n"], m["load"])
        stage_params[LUT_STAGE] = {"speed_nodes_rpm": list(lparams.speed_nodes_rpm), "load_nodes_bar": list(lparams.load_nodes_bar),
                                   "delta_T_K": [[round(v, 3) for v in row] for row in table_map.values],
                                   "sensor_tau_s": round(c.tau_s, 4), "sensor_flow_exponent": round(c.tau_flow_exponent, 4)}
        ok = np.isfinite(m["dT"])
        section["lut"] = {"model": "eq. 15: T_ti = T_int + Delta T(n, BMEP), nominal steady windows", "unit": "K",
                          "windows": int(ok.sum()), "values": stage_params[LUT_STAGE]["delta_T_K"],
                          "residual_rms_K": float(np.sqrt(np.nanmean((fitted - m["dT"]) ** 2)))}
    return stage_params, section


def calibrate(pipeline: Pipeline, recordings: list[Path], out: Path, cache_root: str | None, tool_version: str) -> dict:
    """Run the uncalibrated pipeline on ``recordings``, solve the calibration, write ``out`` (YAML)."""
    from stages.physics.geometry import EngineGeometry

    reset = {st: {"k_b_factor": 1.0} if st == MASS_STAGE else {"ve_coefficients": ()}
             for st in (MASS_STAGE, VE_STAGE) if st in pipeline.stages}
    uncal = pipeline.with_overrides(reset)
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_batch(uncal, recordings, Path(tmp), RunOptions(cache_root=cache_root, tool_version=tool_version))
        failed = [r for r in summary["recordings"] if r["status"] == "failed"]
        if failed:
            raise CalibrationError("; ".join(f"{r['recording']}: {r['reason']}" for r in failed))
        stems = [r["stem"] for r in summary["recordings"]]
        ref, used = reference_cycles(Path(tmp), stems)
        first = next(s for s, u in zip(stems, used) if u.get("used"))
        meta = json.loads((Path(tmp) / first / "recording.json").read_text())["metadata"]
        try:
            swept = EngineGeometry.from_metadata(meta.get("engine", {})).swept_volume_m3
        except ValueError as exc:
            raise CalibrationError(f"{first}: {exc}") from None
        fit = solve_factor(ref)
        ve = fit_volumetric_efficiency(ref, swept)
        stage_params = {MASS_STAGE: {"k_b_factor": round(fit["k_b_factor"], 6)}}
        if ve["identified"] and VE_STAGE in pipeline.stages:
            stage_params[VE_STAGE] = {"ve_coefficients": [round(c, 8) for c in ve["coefficients"]]}
        thermal_section = {"identified": False, "why": "the pipeline has no thermal_model stage"}
        if THERMAL_STAGE in pipeline.stages:
            # the thermal constants see the calibrated mass: run again with the resonance calibration applied
            second = Path(tmp) / "calibrated"
            summary = run_batch(pipeline.with_overrides(stage_params), recordings, second,
                                RunOptions(cache_root=cache_root, tool_version=tool_version))
            found = _thermal_inputs(second, [r["stem"] for r in summary["recordings"] if r["status"] != "failed"])
            if found:
                try:
                    thermal_params, thermal_section = identify_thermal(pipeline, found)
                except ValueError as exc:
                    raise CalibrationError(f"thermal identification: {exc}") from None
                stage_params.update(thermal_params)
                thermal_section = {"identified": True, **thermal_section}
            else:
                thermal_section = {"identified": False, "why": "no recording with a turbine-inlet thermocouple"}
    engines = sorted({u["engine_id"] for u in used if u.get("used") and u.get("engine_id")})
    doc = {
        "calibration_version": CALIBRATION_VERSION,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "tool_version": tool_version,
        "engine_ids": engines,
        "stage_params": stage_params,
        "resonance": {
            "k_b_factor": {"value": fit["k_b_factor"], "unit": "-", "meaning": "k_b = factor * 1.8412 (the (1,0) root)"},
            "k_b_effective": {"value": fit["k_b_effective"], "unit": "-"},
            "reference": "m_air (1 + F_st / lambda) from the hot-film meter and lambda, steady windows, EGR closed",
            "fit": {k: fit[k] for k in ("cycles", "windows", "residual_mad", "window_ratio_std", "factor_window_std")},
        },
        "volumetric_efficiency": {**ve, "unit": "-", "speed_unit": "krpm", "pressure_unit": "bar",
                                  "reference": "m_air / (rho_int V_d), hot-film air mass, EGR closed"},
        "thermal": thermal_section,
        "recordings": [{**u, "sha256": file_hash(p)} for u, p in zip(used, recordings)],
    }
    text = yaml.safe_dump(doc, sort_keys=False)
    doc["id"] = hashlib.sha256(text.encode()).hexdigest()[:16]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name(out.name + ".partial")
    tmp_out.write_text(f"# resotherm calibration {doc['id']}\n" + yaml.safe_dump(doc, sort_keys=False))
    tmp_out.replace(out)
    return doc
