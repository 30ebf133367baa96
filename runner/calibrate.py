"""``resotherm calibrate``: identify the engine's constants from reference recordings.

The resonance calibration (the first paper's reference [28]; the method notes (``docs/method.md``)):
on steady windows of recordings with the EGR valve closed, the mass entering the engine is a
valid reference (``resotherm.stages.sensor_mass``: ``mass_ref_kg``), and the effective Bessel constant
k_b = factor * 1.8412 is chosen so that the median resonance mass over those windows equals it.
The reference is the best one present: the laboratory air-flow and fuel-mass meters (contract
1.1, 0x304; classes 1 % and 0.5 %) wherever any window has them, else the hot film + lambda
(5 %); never the two mixed. The mass scales with gamma(T) k_b^2, T itself with 1 / (gamma k_b^2),
so the factor is solved (brentq) rather than taken as a square root. Its relative standard
uncertainty ``k_b_factor_u`` combines the scatter of the factor over the windows (its standard
error: the windows are the independent repeats, the cycles of one window are not) with the
reference's class (common to every window: it does not average out), divided by the mass's
sensitivity to the factor (about 2: m ~ k_b^2). The calibration file carries the stage parameters
it sets (``trapped_mass: {k_b_factor, k_b_factor_u}``, the reference for ``summary``), its units,
the reference used and its stated accuracy, the recordings used and the fit statistics;
``resotherm run --calibration`` applies it.

The exhaust's thermal constants (first paper, section 4, "Model calibration") follow once the
resonance is calibrated: the pipeline runs again with the new k_b, and on every recording with a
turbine-inlet thermocouple ``resotherm.stages.physics.thermal.identify`` fits k_w1 k_corr(n, N), k_w2, k_wg,
k_amb and, through the probe's physics (``stages/physics/probe.py``, its prior from the recordings' probe sheet,
contract 1.2), the probe's lag (the steady nominal windows start the map, the whole series of every recording,
steps test included, fix all at once); the file's ``thermal.probe`` lists every probe parameter with its prior and
standard deviation. With ``probe_model: first_order`` the thermocouple is eq. 13 and its tau is fitted instead. The look-up table Delta T(n, N) of eq. 15
is fitted on the same nominal windows. Both go into the same file.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import polars as pl
import yaml
from scipy.optimize import brentq

from resotherm.stages.physics import gas
from resotherm.stages.physics.resonance import BESSEL_10, MODE_ROOTS

from .batch import run_batch
from .execute import RunOptions, file_hash
from .pipeline import Pipeline

CALIBRATION_VERSION = 2  # 2: the thermal constants identified with the probe's physics (probe_model, probe, probe_cov)
MASS_STAGE = "trapped_mass"
VE_STAGE = "speed_density"
THERMAL_STAGE = "thermal_model"
LUT_STAGE = "lut_baseline"
SENSOR_STAGE = "sensor_mass"
SUMMARY_STAGE = "summary"
REFERENCES = {
    "lab": "metered air + fuel per cylinder and cycle from the laboratory air-flow and fuel-mass meters (0x304 TC_AirFuel, "
           "RefStatus valid), steady windows, EGR closed, with the residual gas the trace gives (the meters are blind to it)",
    "hot_film": "m_air (1 + F_st / lambda) from the hot-film meter and lambda, steady windows, EGR closed, with the "
                "residual gas the trace gives (the meters are blind to it)",
}


class CalibrationError(Exception):
    pass


def as_current(calib: dict) -> tuple[dict, list[str]]:
    """A calibration as this version applies it, and what that assumed. A thermal calibration without
    ``probe_model`` (version 1) was identified with the paper's eq. 13 for the thermocouple: its constants hold only
    with it, so it is applied with ``probe_model: first_order`` (calibrate again for the probe's physics)."""
    thermal = (calib.get("stage_params") or {}).get(THERMAL_STAGE)
    if not isinstance(thermal, dict) or not thermal.get("calibrated") or "probe_model" in thermal:
        return calib, []
    params = {**calib["stage_params"], THERMAL_STAGE: {**thermal, "probe_model": "first_order"}}
    return {**calib, "stage_params": params}, [
        "the calibration's thermal constants were identified with eq. 13 (calibration version 1): applied with "
        "probe_model first_order, so t_turbine_model_K is what the thermocouple reads, installation error included "
        "(resotherm calibrate again for the gas)"]


def _rescaled_mass(m1, T1, lam, factor: float, iterations: int = 6):
    """The resonance mass at k_b * factor from the one at k_b: m ~ gamma(T) k_b^2, T ~ 1 / (gamma k_b^2)."""
    g1 = gas.gamma_from_lambda(T1, lam)
    T = T1 / factor**2
    for _ in range(iterations):
        T = T1 * g1 / (gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lam) * factor**2)
    return m1 * factor**2 * gas.gamma_from_lambda(np.clip(T, 250.0, 4000.0), lam) / g1


def reference_cycles(out_root: Path, stems: list[str]) -> tuple[pl.DataFrame, list[dict]]:
    """Valid cycles inside the steady windows of EGR-closed recordings, with their references: ``mass_ref_kg``
    (and its source and class) and the hot film's ``mass_sensor_kg`` (for the VE table)."""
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
        if "mass_ref_kg" not in cycles.columns:  # a pipeline whose sensor stage gives the hot film only
            cycles = cycles.with_columns(pl.col("mass_sensor_kg").alias("mass_ref_kg"),
                                         pl.when(pl.col("mass_sensor_kg").is_not_null()).then(pl.lit("hot_film"))
                                         .alias("mass_ref_source"),
                                         pl.lit(None, dtype=pl.Float64).alias("mass_ref_u_rel"))
        cycles = cycles.filter(pl.col("resonance_valid") & pl.col("mass_raw_kg").is_finite()
                               & (pl.col("mass_ref_kg").is_not_null() | pl.col("mass_sensor_kg").is_not_null()))
        rows.append(cycles.select("cylinder", "cycle", "point_id", "mass_raw_kg", "t_res_K", "lambda", "mass_sensor_kg",
                                  "mass_ref_kg", "mass_ref_source", "mass_ref_u_rel", "k_b", "speed_rpm", "p_int_bar",
                                  "rho_int_kg_m3", *(c for c in ("mass_residual_kg", "mass_kg", "mode") if c in cycles.columns))
                    .with_columns(pl.lit(stem).alias("recording")))
        used.append({"recording": stem, "used": True, "engine_id": test.get("engine_id"), "windows": windows.height,
                     "cycles": cycles.height})
    if not rows or sum(r.height for r in rows) == 0:
        raise CalibrationError("no valid cycle in a steady window of an EGR-closed recording: nothing to calibrate on")
    return pl.concat(rows), used


def choose_reference(ref: pl.DataFrame) -> tuple[str, pl.DataFrame]:
    """The best reference present and its cycles: the lab meters' wherever any window has them, else the hot
    film's (the two are never mixed: one reference, one stated accuracy)."""
    for source in REFERENCES:
        chosen = ref.filter(pl.col("mass_ref_source") == source)
        if chosen.height:
            return source, chosen
    raise CalibrationError("no cycle with a mass reference (laboratory meters or hot film + lambda) in a steady "
                           "window of an EGR-closed recording: nothing to calibrate on")


def residual_share(ref: pl.DataFrame) -> np.ndarray:
    """Per cycle, the residual gas's share of the trapped mass (0 where the pipeline gives none)."""
    if "mass_residual_kg" not in ref.columns or "mass_kg" not in ref.columns:
        return np.zeros(ref.height)
    share = (ref["mass_residual_kg"] / ref["mass_kg"]).cast(pl.Float64).to_numpy()
    return np.where(np.isfinite(share) & (share >= 0.0) & (share < 0.5), share, 0.0)


def solve_factor(ref: pl.DataFrame, u_reference: float | None = None) -> dict:
    """The k_b factor whose median resonance mass over ``ref`` equals its ``mass_ref_kg``, the same per window,
    and the factor's relative standard uncertainty from both (``u_reference``: the reference's relative
    standard uncertainty, common to all windows; None: its median ``mass_ref_u_rel``)."""
    m1, T1, lam = (ref[c].to_numpy() for c in ("mass_raw_kg", "t_res_K", "lambda"))
    # what the meters do not see and the resonance weighs: the residual gas from the trace (resotherm.stages.residual_gas).
    # Its share of the trapped mass does not depend on k_b (both go as 1 / T), so the reference of the whole
    # charge is the metered air and fuel over (1 - share).
    share = residual_share(ref)
    m_ref = ref["mass_ref_kg"].to_numpy() / (1.0 - share)
    # the factor the run used: a cycle read as another mode than (1,0) has that mode's root in its k_b
    roots = (ref["mode"].replace_strict(MODE_ROOTS, default=BESSEL_10, return_dtype=pl.Float64)
             .fill_null(BESSEL_10).to_numpy() if "mode" in ref.columns else np.full(ref.height, BESSEL_10))
    base = float(np.median(ref["k_b"].to_numpy() / roots))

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
    residual_mad = float(1.4826 * np.median(np.abs(ratio - 1.0)))
    # d ln m / d ln factor at the solution: 2 from k_b^2, a little more as gamma(T) rises when T falls
    step = 1e-3
    exponent = float(np.log(np.median(_rescaled_mass(m1, T1, lam, factor * (1.0 + step))
                                      / _rescaled_mass(m1, T1, lam, factor))) / np.log1p(step))
    W = len(point_factors)
    # the windows are the repeats: their factors' standard error (one window: its cycles' spread, undivided)
    u_scatter = (float(np.std(point_factors, ddof=1) / np.sqrt(W) / factor) if W > 1 else residual_mad / exponent)
    u_ref_mass = float(np.nanmedian(ref["mass_ref_u_rel"].cast(pl.Float64).to_numpy())) if u_reference is None else u_reference
    u_ref_mass = u_ref_mass if np.isfinite(u_ref_mass) else 0.0
    u_ref = u_ref_mass / exponent  # m ~ factor^exponent: a reference error u_m is a factor error u_m / exponent
    return {
        "k_b_factor": float(factor * base),
        "k_b_effective": float(factor * base * BESSEL_10),
        "k_b_factor_u": float(np.hypot(u_scatter, u_ref)),
        # how far one operating point's factor strays from the common one (the windows' spread, relative): what a
        # single cycle's mass carries beyond the factor's own uncertainty
        "k_b_point_u": float(np.std(point_factors, ddof=1) / factor) if W > 1 else 0.0,
        "u_scatter": u_scatter,
        "u_reference": u_ref,
        "u_reference_mass": u_ref_mass,
        "mass_exponent": exponent,
        "cycles": int(ref.height),
        "residual_share_median": float(np.median(share)) if share.size else None,
        "windows": W,
        "residual_mad": residual_mad,
        "window_ratio_std": float(np.std(point_ratios, ddof=1)) if len(point_ratios) > 1 else None,
        "factor_window_std": float(np.std(point_factors, ddof=1)) if len(point_factors) > 1 else None,
    }


def fit_volumetric_efficiency(ref: pl.DataFrame, swept_m3: float) -> dict:
    """Least squares of VE = m_air / (rho_int V_d) on the terms of ``resotherm.stages.speed_density`` over the
    steady windows (one median per window: the windows weigh alike), EGR closed so m_air is the charge."""
    from resotherm.stages.speed_density import TERMS, ve_terms

    per = (ref.filter(pl.col("rho_int_kg_m3").is_not_null() & pl.col("mass_sensor_kg").is_not_null())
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
    from resotherm.stages.thermal_model import series_arrays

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
        metadata = json.loads((folder / "recording.json").read_text()).get("metadata") or {}
        found.append((stem, table, series_arrays(table), [(float(a), float(b)) for a, b in
                                                           zip(nominal["t_start_s"], nominal["t_end_s"])] if nominal.height else [],
                      metadata))
    return found


def probe_prior(found: list, read_sheet: bool = True):
    """The probe's prior for the thermal identification, from the recordings' probe sheet (contract 1.2), and the
    sheet: one installation, so the recordings must state the same sheet (or all none). ``read_sheet`` false: the
    sheets are not read (the thermal stage's ``read_probe_sheet``)."""
    from resotherm.ingest.contract import probe_sheet
    from resotherm.stages.physics import probe as pb
    from resotherm.stages.physics.geometry import EngineGeometry

    sheets = {f[0]: probe_sheet(f[4])[0] if read_sheet else None for f in found}
    distinct = {json.dumps(v, sort_keys=True) for v in sheets.values()}
    if len(distinct) > 1:
        raise CalibrationError("the recordings state different probe sheets (metadata probes): one thermocouple installation "
                               "per calibration; calibrate each installation on its own recordings ("
                               + "; ".join(f"{k}: {v}" for k, v in sheets.items()) + ")")
    sheet = next(iter(sheets.values()))
    engine = EngineGeometry.from_metadata(found[0][4].get("engine", {}))
    return pb.prior(sheet, engine.swept_volume_m3 * engine.cylinders), sheet


def port_level(metadata: dict) -> dict | None:
    """The level towards which the calibration pulls the k_w1 k_corr map (``thermal_model.port_level``) for the
    recording's engine; None without a readable ``engine`` record."""
    from resotherm.stages.physics.geometry import EngineGeometry
    from resotherm.stages.thermal_model import port_level as of_engine

    try:
        return of_engine(EngineGeometry.from_metadata(metadata.get("engine", {})))
    except ValueError:
        return None


def identify_thermal(pipeline: Pipeline, found: list) -> tuple[dict, dict]:
    """The thermal constants and the LUT from the recordings ``found``: (stage_params, the file's section)."""
    import time

    from resotherm.stages.lut_baseline import LutParams, lut_load
    from resotherm.stages.physics.maps import fit_map
    from resotherm.stages.physics import probe as pb
    from resotherm.stages.physics.thermal import BOUNDS, PROBE_SCALARS, SCALARS, identify, window_means
    from resotherm.stages.thermal_model import constants

    tparams = pipeline.stages[THERMAL_STAGE].params
    physical = tparams.probe_model == "physical"
    prior, sheet = probe_prior(found, tparams.read_probe_sheet) if physical else (None, None)
    initial = constants(tparams) if prior is None else replace(constants(tparams), probe=prior.centre)
    port = port_level(found[0][4]) if tparams.port_level and physical else None
    t0 = time.perf_counter()
    ident = identify([f[2] for f in found], [f[3] for f in found], tparams.speed_nodes_rpm, tparams.load_nodes_bar,
                     initial, probe_prior=prior,
                     k_w1_level=None if port is None else (port["value_W_per_K"], tparams.port_level_log_sd))
    seconds = time.perf_counter() - t0
    c = ident.constants
    stage_params = {THERMAL_STAGE: {
        "speed_nodes_rpm": list(tparams.speed_nodes_rpm), "load_nodes_bar": list(tparams.load_nodes_bar),
        "k_w1_map_W_per_K": [[round(v, 4) for v in row] for row in c.k_w1_map.values],
        "k_w2_W_per_K": round(c.k_w2, 5), "k_wg": round(c.k_wg, 7), "k_amb_per_s": float(f"{c.k_amb_per_s:.6g}"),
        "map_speed_range_rpm": [round(float(v), 1) for v in c.map_speed_range_rpm],
        "map_load_range_bar": [round(float(v), 3) for v in c.map_load_range_bar],
        "model_u_K": round(float(ident.residual_rms_K), 3), "probe_model": tparams.probe_model, "calibrated": True}}
    if port is not None and np.isfinite(ident.coolant_K):
        stage_params[THERMAL_STAGE]["calibration_coolant_K"] = round(ident.coolant_K, 2)
    if physical:
        stage_params[THERMAL_STAGE].update(
            probe={k: float(f"{v:.6g}") for k, v in pb.as_dict(c.probe).items()},
            probe_cov=[[float(f"{v:.6g}") for v in row] for row in ident.probe_cov], probe_sheet=sheet)
    else:
        stage_params[THERMAL_STAGE].update(sensor_tau_s=round(c.tau_s, 4), sensor_flow_exponent=round(c.tau_flow_exponent, 4))
    units = {"k_w2": "W/K/(kg/s)^0.8", "k_wg": "1/s/(kg/s)^0.8", "k_amb_per_s": "1/s", "tau_s": "s (at 0.05 kg/s)",
             "tau_flow_exponent": "-"}
    scalars = PROBE_SCALARS if physical else SCALARS
    section = {
        "model": "first paper eq. 9-12, sign of eq. 4 corrected; k_corr load axis = IMEP (bar); the thermocouple: "
                 + ("the probe's physics (film, radiation, conduction to the boss, a flow-dependent lag)" if physical
                    else "eq. 13"),
        "k_w1_k_corr": {"unit": "W/K/(kg/s)^0.8", "speed_nodes_rpm": list(tparams.speed_nodes_rpm),
                        "load_nodes_bar": list(tparams.load_nodes_bar), "values": stage_params[THERMAL_STAGE]["k_w1_map_W_per_K"],
                        "note": "only the product k_w1 k_corr(n, N) is identifiable; k_w1 alone is a normalisation",
                        "supported_speed_rpm": stage_params[THERMAL_STAGE]["map_speed_range_rpm"],
                        "supported_load_bar": stage_params[THERMAL_STAGE]["map_load_range_bar"],
                        "outside": "held at the edge of the supported range",
                        "level": level_section(ident, port, tparams.port_level_log_sd)},
        **{k: {"value": getattr(c, k), "unit": units[k], "relative_std": ident.std[k],
               "max_abs_correlation": ident.correlation[k], "bounds": list(BOUNDS[k])} for k in scalars},
        **({"probe": probe_section(ident, prior, sheet, [f[2] for f in found if f[2].get("t_measured_K") is not None])}
           if physical else {}),
        "fit": {"residual_rms_K": ident.residual_rms_K, "samples": ident.samples, "steady_windows_step1": ident.step1_points,
                "evaluations": ident.cost_evaluations, "status": ident.status, "seconds": round(seconds, 2),
                "recordings": [f[0] for f in found]},
    }
    lparams = pipeline.stages[LUT_STAGE].params if LUT_STAGE in pipeline.stages else LutParams()
    rows = []
    for _stem, table, s, windows, _meta in found:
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
                                   "delta_T_K": [[round(v, 3) for v in row] for row in table_map.values]}
        ok = np.isfinite(m["dT"])
        section["lut"] = {"model": "eq. 15: T_ti = T_int + Delta T(n, BMEP), nominal steady windows", "unit": "K",
                          "windows": int(ok.sum()), "values": stage_params[LUT_STAGE]["delta_T_K"],
                          "residual_rms_K": float(np.sqrt(np.nanmean((fitted - m["dT"]) ** 2)))}
    return stage_params, section


def level_section(ident, port: dict | None, log_sd: float) -> dict:
    """The calibration file's account of the k_w1 k_corr map's level over the steady windows: as fitted, as the
    paper's step 1 gave it, and the prior from the head's ports when there was one."""
    known = lambda v, digits: round(float(v), digits) if np.isfinite(v) else None  # noqa: E731  unknown: null, not NaN
    out = {"unit": "W/K/(kg/s)^0.8", "at_steady_windows": known(ident.level_W_per_K, 3),
           "step1_eq14": known(ident.step1_level_W_per_K, 3), "coolant_K": known(ident.coolant_K, 2)}
    if port is None or ident.level_prior is None:
        why = ("" if port is None else f"; the head's ports ({port['value_W_per_K']:.1f}) not used: fewer than 3 steady windows "
                                       "gave step 1 a value")
        return {**out, "prior": None, "note": "the paper's step 1, then the joint fit" + why}
    return {**out, "prior": {"value": round(port["value_W_per_K"], 3), "log_sd": log_sd,
                             **{k: v for k, v in port.items() if k != "value_W_per_K"}},
            "from_prior_sd": round(float(np.log(ident.level_W_per_K / port["value_W_per_K"]) / log_sd), 2),
            "note": "pulled towards the head's exhaust ports (bore, cylinders, exhaust duty): a warm calibration can hardly "
                    "tell heat lost to the coolant from heat lost to the cell; the level's uncertainty is in the band where "
                    "the coolant departs from coolant_K"}


# an identified probe parameter this many prior standard deviations from its prior is said (``warnings``)
PRIOR_WARNING_SD = 2.5


def probe_section(ident, prior, sheet, series: list | None = None) -> dict:
    """The calibration file's account of the probe: each parameter's identified value, its standard deviation
    (relative for the logarithmic ones), its prior, how many prior standard deviations it moved (``from_prior_sd``)
    and whether the thermocouple informed it or the prior holds it; ``warnings`` for an identified one more than
    :data:`PRIOR_WARNING_SD` from its prior (the sheet, or the prior, is then likely wrong); and where the sheet does
    not state the sheath, ``sheath_from_lag``: the sheath the lag points at (``probe.sheath_from_lag`` over the
    calibration's ``series``), reported, not applied."""
    from resotherm.stages.physics import probe as pb

    sd = np.sqrt(np.clip(np.diag(ident.probe_cov), 0.0, None))
    units = {"sheath_m": "m", "immersion_m": "m (effective: with the sheath's conductivity)", "pipe_id_m": "m",
             "emissivity": "-", "h_scale": "- (on Hilpert's cross-flow Nusselt)", "capacity_factor": "- (tip against a solid sheath)",
             "root_link": "- (root = wall - b (wall - ambient))", "wall_loss_scale": "- (the duct's outer loss at the probe)",
             "wall_mass_scale": "- (the duct wall's heat capacity at the probe against a 6 mm steel pipe's)"}
    free = {k.removeprefix("probe.") for k in ident.std if k.startswith("probe.")}
    x, x_prior = pb.to_vector(ident.constants.probe), pb.to_vector(prior.centre)
    off = {k: float((x[i] - x_prior[i]) / prior.sd[k]) for i, k in enumerate(pb.IDENTIFIED) if prior.sd[k] > 0}
    lag = split = None
    if "sheath_m" in prior.assumed and series:
        T = np.concatenate([s["t_measured_K"][::20] for s in series])
        mdot = np.concatenate([s["mdot_exh_kg_s"][::20] for s in series])
        n = pb.lag_sheath_exponent(T, mdot, ident.constants.probe)
        split = pb.sheath_from_lag(prior, ident.constants.probe.capacity_factor, n) if np.isfinite(n) else None
    if split is not None:
        lag = {"sheath_m": split.sheath_m, "log_sd": split.log_sd, "capacity_factor": split.capacity_factor,
               "exponent": split.exponent, "applied": False,
               "meaning": "the sheath the sheet does not state, as the thermocouple's lag points at it: the identified lag "
                          "(tau ~ f_j d^n) split between the junction's capacity and the sheath by their priors; reported, "
                          "not applied (the model keeps the assumed sheath, and its band the prior's spread)"}
    warnings = [f"{k} identified {off[k]:+.1f} prior standard deviations from its prior: the probe sheet's "
                + ("junction or sheath" if k in ("capacity_factor", "sheath_m") else "installation")
                + " may be wrong, or the probe is not the one the sheet describes"
                + (f" (the lag points at a {1e3 * lag['sheath_m']:.1f} mm sheath with the sheet's junction, 95 % "
                   f"{1e3 * lag['sheath_m'] * np.exp(-1.96 * lag['log_sd']):.1f}-"
                   f"{1e3 * lag['sheath_m'] * np.exp(1.96 * lag['log_sd']):.1f} mm)" if lag and k == "capacity_factor" else "")
                for k in sorted(free) if abs(off.get(k, 0.0)) > PRIOR_WARNING_SD]
    return {
        "sheet": sheet, "stated": list(prior.stated), "assumed": list(prior.assumed), "warnings": warnings,
        **({"sheath_from_lag": lag} if lag else {}),
        "installation": "from the probe sheet" if prior.sheet else "probe installation unknown: assumed, with wider priors",
        "parameters": {k: {"value": float(getattr(ident.constants.probe, k)), "unit": units[k],
                           "std": float(sd[i]), "std_kind": "absolute" if k in pb.LINEAR else "relative (log)",
                           "prior": float(getattr(prior.centre, k)), "prior_std": float(prior.sd[k]),
                           "from_prior_sd": off.get(k),
                           "from": "identified on the thermocouple" if k in free else
                                   "held at its prior: the thermocouple cannot tell it from the manifold's heat loss"}
                       for i, k in enumerate(pb.IDENTIFIED)},
        "sheath_k_W_per_m_K": float(ident.constants.probe.sheath_k_W_per_m_K),
        "residual_weight": "the residual's own rms and correlation time (n samples count as n step / (2 T))",
    }


def reference_accuracy(pipeline: Pipeline, source: str, u_rel: float) -> dict:
    """The stated accuracy of the reference ``source``: its classes (``sensor_mass``'s parameters) and the
    relative standard uncertainty of the mass they give (median over the cycles used)."""
    from resotherm.stages.sensor_mass import SensorMassParams

    p = pipeline.stages[SENSOR_STAGE].params if SENSOR_STAGE in pipeline.stages else SensorMassParams()
    classes = ({"air": p.lab_air_class, "fuel": p.lab_fuel_class} if source == "lab" else {"hot_film": p.hot_film_class})
    return {"classes": classes, "unit": "relative to reading",
            "distribution": "uniform within the class bound: u = bound / sqrt(3)",
            "u_rel": u_rel, "u_rel_meaning": "relative standard uncertainty of the reference mass (lab: air and fuel "
                                             "weighted by their shares of the mass)"}


def calibrate(pipeline: Pipeline, recordings: list[Path], out: Path, cache_root: str | None, tool_version: str) -> dict:
    """Run the uncalibrated pipeline on ``recordings``, solve the calibration, write ``out`` (YAML)."""
    from resotherm.stages.physics.geometry import EngineGeometry

    reset = {st: {"k_b_factor": 1.0} if st == MASS_STAGE else {"ve_coefficients": ()}
             for st in (MASS_STAGE, VE_STAGE) if st in pipeline.stages}
    if MASS_STAGE in reset and "k_b_factor_u" in type(pipeline.stages[MASS_STAGE].params).model_fields:
        reset[MASS_STAGE]["k_b_factor_u"] = 0.0
        reset[MASS_STAGE]["k_b_point_u"] = 0.0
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
        source, chosen = choose_reference(ref)
        fit = solve_factor(chosen)
        ve = fit_volumetric_efficiency(ref, swept)
        stage_params = {MASS_STAGE: {"k_b_factor": round(fit["k_b_factor"], 6), "k_b_factor_u": round(fit["k_b_factor_u"], 6),
                                     "k_b_point_u": round(fit["k_b_point_u"], 6)}}
        if SUMMARY_STAGE in pipeline.stages and "calibration_reference" in type(pipeline.stages[SUMMARY_STAGE].params).model_fields:
            stage_params[SUMMARY_STAGE] = {"calibration_reference": source}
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
            "k_b_factor_u": {"value": fit["k_b_factor_u"], "unit": "-",
                             "meaning": "relative standard uncertainty of k_b_factor: the windows' standard error and "
                                        "the reference's class, combined in quadrature",
                             "scatter": fit["u_scatter"], "reference": fit["u_reference"],
                             "mass_exponent": fit["mass_exponent"]},
            "k_b_point_u": {"value": fit["k_b_point_u"], "unit": "-",
                            "meaning": "relative standard deviation of the factor between operating points (the "
                                       "steady windows): part of every cycle's mass uncertainty"},
            "reference": REFERENCES[source],
            "reference_source": source,
            "reference_accuracy": reference_accuracy(pipeline, source, fit["u_reference_mass"]),
            "fit": {k: fit[k] for k in ("cycles", "windows", "residual_mad", "window_ratio_std", "factor_window_std",
                                        "residual_share_median")},
            "not_used": {s: int((ref["mass_ref_source"] == s).sum()) for s in REFERENCES if s != source
                         and (ref["mass_ref_source"] == s).any()},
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
