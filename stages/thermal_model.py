"""Turbine-inlet temperature from the cylinder-outlet temperature: the first paper's thermal model.

Eq. 9 (the water-cooled runners, k_w1 k_corr(n, N) of eq. 12), eq. 10 (the manifold wall node,
an ODE integrated exactly for inputs held over each grid step), eq. 11 (the manifold gas) and the
thermocouple seen through its probe's physics (``physics/probe.py``: film, radiation, conduction to the boss,
a lag that follows the flow; ``probe_model: first_order`` is the paper's eq. 13), with c_p(T, lambda) after
Lapuerta. ``t_turbine_model_K`` is the gas; ``t_turbine_sensor_model_K`` that gas as the probe reads it. The probe's
installation comes from the recording's probe sheet (contract 1.2, metadata ``probes``) or, without one, from
stated assumptions with wider priors ("probe installation unknown"), and its parameters from the calibration
when it saw the same sheet. The k_corr
map's load axis is the IMEP from the pressure trace, so the model needs pressure, speed and lambda
only, as in the paper. Without a calibration the constants are estimates from pipe-flow heat
transfer (Dittus-Boelter for a 35 mm x 250 mm runner per cylinder and a 45 mm x 300 mm collector,
a 3 kg steel manifold with 10 W/(m^2 K) to the cell) and the paper's tau = 3.1 s, and the outputs
say "uncalibrated". ``adaptation: ekf`` adds an extended Kalman filter that follows a slowly
varying factor on k_w1 k_corr against the thermocouple (second paper).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np
import polars as pl
from pydantic import Field

from resotherm.ingest.contract import probe_sheet

from .physics import exhaust as ex
from .physics import probe as pb
from .physics import thermal
from .physics.geometry import EngineGeometry
from .physics.maps import Map2D
from .registry import Params, stage

SPEED_NODES_RPM = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0)
LOAD_NODES_BAR = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0)


class ThermalModelParams(Params):
    speed_nodes_rpm: tuple[float, ...] = Field(SPEED_NODES_RPM, min_length=1, description="k_corr map, speed axis")
    load_nodes_bar: tuple[float, ...] = Field(LOAD_NODES_BAR, min_length=1, description="k_corr map, IMEP axis")
    k_w1_map_W_per_K: tuple[tuple[float, ...], ...] = Field((), description="k_w1 k_corr per node, W/K/(kg/s)^0.8; "
                                                                           "empty: k_w1_W_per_K everywhere")
    k_w1_W_per_K: float = Field(74.0, gt=0.0, description="eq. 9, W/K/(kg/s)^0.8")
    k_w2_W_per_K: float = Field(55.0, gt=0.0, description="eq. 11, W/K/(kg/s)^0.8")
    k_wg: float = Field(0.037, gt=0.0, description="eq. 10, 1/s/(kg/s)^0.8")
    k_amb_per_s: float = Field(6.7e-4, ge=0.0, description="eq. 10, 1/s")
    sensor_tau_s: float = Field(3.1, gt=0.0, description="eq. 13")
    sensor_gain: float = Field(1.0, gt=0.0, description="eq. 13, K")
    sensor_flow_exponent: float = Field(0.0, ge=0.0, le=1.5, description="tau = sensor_tau_s (m_dot / 0.05 kg/s)^-exponent; "
                                                                          "0: the paper's time-invariant eq. 13")
    cold_soak_K: float = Field(15.0, ge=0.0, description="coolant within this of ambient at the start: a cold start, the "
                                                         "walls and the thermocouple start at ambient")
    map_speed_range_rpm: tuple[float, float] | None = Field(None, description="the k_corr map holds its edge outside "
                                                                              "this speed range (set by calibrate)")
    map_load_range_bar: tuple[float, float] | None = Field(None, description="... and this IMEP range, bar")
    model_u_K: float = Field(0.0, ge=0.0, description="standard uncertainty of the model itself, K: the identification's "
                                                      "residual rms against the thermocouple (set by calibrate)")
    thermocouple_u_rel: float = Field(0.03, ge=0.0, le=0.5, description="the thermocouple's own standard uncertainty "
                                      "against the gas (conduction and radiation), relative to the temperature in degC; "
                                      "an assumption: neither paper nor the contract states an installation's error")
    check_window_s: float = Field(60.0, gt=0.0, description="window of the running rms of the sensor model against "
                                                            "this recording's thermocouple, s; the band's model part is "
                                                            "the larger of model_u_K and this rms")
    probe_model: Literal["physical", "first_order"] = Field("physical", description="the thermocouple between the gas and "
                                                            "its reading: the probe's physics, or the paper's eq. 13")
    probe: dict[str, float] = Field({}, description="the probe's parameters (physics/probe.py Probe, SI), set by calibrate; "
                                                     "empty: the prior of the recording's probe sheet")
    probe_cov: tuple[tuple[float, ...], ...] = Field((), description="their covariance in fit coordinates (probe.IDENTIFIED), "
                                                                     "set by calibrate; empty: the prior's")
    probe_sheet: dict[str, float | str] | None = Field(None, description="the probe sheet the calibration saw: a recording "
                                                                         "with another is read with its own sheet's prior")
    read_probe_sheet: bool = Field(True, description="false: the recording's probe sheet is not read (a sheet not to be "
                                   "trusted): the installation is assumed, with the wider priors")
    wire_u_rel: float = Field(0.0043, ge=0.0, le=0.1, description="with the probe's physics, the wire's own error (tolerance "
                              "and ageing) relative to degC: IEC 60584-1 class 2, 0.75 %, as a uniform bound (/ sqrt 3)")
    port_level: bool = Field(True, description="with the probe's physics, resotherm calibrate pulls the k_w1 k_corr map's "
                             "level towards the head's exhaust ports (physics/exhaust.py PORT, from the bore, cylinders and "
                             "valve events); false: the paper's step 1 alone (eq. 14: the whole steady drop to the coolant)")
    port_level_log_sd: float = Field(ex.PORT["log_sd"], gt=0.0, description="that prior's log standard deviation, also "
                                     "carried into the band where the coolant departs from the calibration's")
    calibration_coolant_K: float | None = Field(None, description="the calibration's steady windows' mean coolant, K "
                                                "(set by calibrate with the ports' prior)")
    calibrated: bool = Field(False, description="set by resotherm calibrate")
    adaptation: Literal["none", "ekf"] = "none"
    ekf_event_s: float = Field(1.0, gt=0.0)
    ekf_q_log_per_s: float = Field(1e-5, gt=0.0, description="random walk of ln(factor on k_w1 k_corr), 1/s")
    ekf_r_K2: float = Field(1.0, gt=0.0, description="thermocouple noise variance, K^2")


def constants(params: ThermalModelParams) -> thermal.ThermalConstants:
    """The parameter set as the physics' constants (a flat map when none was calibrated)."""
    nodes = (tuple(params.speed_nodes_rpm), tuple(params.load_nodes_bar))
    if params.k_w1_map_W_per_K:
        try:
            k_map = Map2D(*nodes, tuple(tuple(r) for r in params.k_w1_map_W_per_K))
        except ValueError as exc:
            raise ValueError(f"k_w1_map_W_per_K on speed_nodes_rpm x load_nodes_bar: {exc}") from None
    else:
        k_map = Map2D.constant(*nodes, params.k_w1_W_per_K)
    return thermal.ThermalConstants(k_map, params.k_w2_W_per_K, params.k_wg, params.k_amb_per_s, params.sensor_tau_s,
                                    params.sensor_gain, params.sensor_flow_exponent, params.cold_soak_K, params.map_speed_range_rpm, params.map_load_range_bar)


def port_level(engine: EngineGeometry) -> dict:
    """The k_w1 k_corr map's level for ``engine``'s exhaust ports (``exhaust.port_k_w1_W_per_K``), W/K/(kg/s)^0.8, and
    what it came from: the bore, the cylinders and the exhaust duty (EVC - EVO) / 720 (EVC the expansion stage's
    default where the metadata gives none)."""
    from .expansion import ExpansionParams

    evc = engine.evc_deg if engine.evc_deg is not None else ExpansionParams().evc_default_deg
    duty = (evc - engine.evo_deg) / 720.0
    return {"value_W_per_K": ex.port_k_w1_W_per_K(engine.bore_m, engine.cylinders, duty), "bore_m": engine.bore_m,
            "cylinders": engine.cylinders, "exhaust_duty": round(duty, 4), "evc_stated": engine.evc_deg is not None}


def probe_setup(params: ThermalModelParams, metadata: dict, engine: EngineGeometry | None) -> tuple[pb.Probe | None, np.ndarray | None, dict]:
    """The probe this recording is read with, its parameters' covariance, and what the run says of it (``probe``
    output, ``summary.json``): from the calibration when it saw this recording's probe sheet, else from the sheet's
    prior (or, without a sheet, the assumptions' wider one). (None, None, ...) with ``probe_model: first_order``."""
    if params.probe_model == "first_order":
        return None, None, {"model": "first_order", "installation": "the first paper's eq. 13: a first-order lag, no "
                                                                     "installation error modelled"}
    sheet, problems = probe_sheet(metadata) if params.read_probe_sheet else (None, [])
    displacement = engine.swept_volume_m3 * engine.cylinders if engine is not None else 1.5e-3
    prior = pb.prior(sheet, displacement)
    calibrated = bool(params.probe) and (params.probe_sheet or None) == (sheet or None)
    if calibrated:
        probe, cov = pb.Probe(**params.probe), pb.completed_covariance(params.probe_cov, prior)
        source = "calibrated on recordings with this probe sheet"
    else:
        probe, cov = prior.centre, pb.prior_covariance(prior)
        source = ("prior of the probe sheet" if prior.sheet else "probe installation unknown: assumed (wider priors)"
                  + ("" if params.read_probe_sheet else "; the probe sheet is not read (read_probe_sheet false)"))
        if params.probe:
            source += "; the calibration saw another probe sheet and is not applied to the probe"
    info = {"model": "physical", "sheet": sheet, "sheet_problems": problems, "stated": list(prior.stated),
            "assumed": list(prior.assumed), "installation": source, "calibrated": calibrated,
            "parameters": pb.as_dict(probe)}
    return probe, cov, info


def series_arrays(series: pl.DataFrame, load: str = "imep_bar") -> dict[str, np.ndarray]:
    """The exhaust_flow table as the physics' series (``load_bar`` from the column ``load``)."""
    s = {k: series[k].to_numpy().astype(float) for k in ("t_s", "t_exp_K", "mdot_exh_kg_s", "lambda", "speed_rpm",
                                                          "t_cool_K", "t_amb_K")}
    s["load_bar"] = series[load].to_numpy().astype(float)
    measured = series["t_turbine_measured_K"]
    s["t_measured_K"] = None if measured.null_count() == measured.len() else measured.to_numpy().astype(float)
    return s


@stage("thermal_model", kind="table", params=ThermalModelParams, inputs=("series", "metadata", "engine"), outputs=("model", "probe"),
       version="5", imports=("scipy.ndimage",))  # thermal.running_rms_K's
def thermal_model(series: pl.DataFrame, metadata: dict, engine: EngineGeometry | None, params: ThermalModelParams) -> dict:
    """``model``: ``t_s``, the gas ``t_turbine_model_K`` (eq. 11), ``t_turbine_sensor_model_K`` (that gas as its probe
    reads it: ``probe.reading_K``, or eq. 13), ``t_st_K``, ``t_wall2_K``, ``k_w1_eff``, the standard uncertainty
    ``t_turbine_model_u_K`` of the gas (:func:`thermal.turbine_inlet_u_K`: the cylinder-outlet temperature's carried
    through the chain, the model's own against the thermocouple, the probe model's steady error from its parameters'
    covariance and the wire's tolerance, in quadrature), with the probe's physics ``t_turbine_probe_error_K`` (its
    steady reading less the gas), ``probe_tau_s`` and ``t_probe_wall_K``; and with ``adaptation: ekf`` the adapted
    ``t_turbine_model_ekf_K`` and ``k_w1_factor`` (the EKF is fed by the thermocouple: its error against it is a
    filter's, not a prediction's). ``probe``: the installation used and where it came from (:func:`probe_setup`)."""
    probe, cov, info = probe_setup(params, metadata or {}, engine)
    if series.height == 0 or "t_exp_K" not in series.columns:
        return {"model": pl.DataFrame(schema={"t_s": pl.Float64, "t_turbine_model_K": pl.Float64,
                                              "t_turbine_sensor_model_K": pl.Float64}), "probe": info}
    c = replace(constants(params), probe=probe)
    s = series_arrays(series)
    out = thermal.predict(s, c)
    # sensitivity of T_ti to T_exp at fixed wall: the product of the two nodes' exp(-NTU)
    with np.errstate(invalid="ignore", divide="ignore"):
        first = np.clip((out["t_st_K"] - s["t_cool_K"]) / (s["t_exp_K"] - s["t_cool_K"]), 0.0, 1.0)
        second = np.clip((out["t_ti_K"] - out["t_wall2_K"]) / (out["t_st_K"] - out["t_wall2_K"]), 0.0, 1.0)
    sens = first * second
    coolant_u = None if params.calibration_coolant_K is None else second * ex.coolant_tie_u_K(
        first, s["t_cool_K"], params.calibration_coolant_K, params.port_level_log_sd)
    check = None if s["t_measured_K"] is None else thermal.running_rms_K(
        out["t_sensor_K"] - s["t_measured_K"], thermal.time_step_s(s["t_s"]), params.check_window_s)
    probe_u = None if probe is None else pb.error_u_K(out["t_ti_K"], s["t_amb_K"], s["mdot_exh_kg_s"], thermal.time_step_s(s["t_s"]),
                                                      probe, cov, out.get("probe_wall_start_K"))
    u = thermal.turbine_inlet_u_K(series["t_exp_u_K"].to_numpy() * sens, out["t_ti_K"], params.model_u_K,
                                  params.thermocouple_u_rel if probe is None else params.wire_u_rel, check, probe_u, coolant_u)
    model = pl.DataFrame({"t_s": s["t_s"], "t_turbine_model_K": out["t_ti_K"], "t_turbine_sensor_model_K": out["t_sensor_K"],
                          "t_st_K": out["t_st_K"], "t_wall2_K": out["t_wall2_K"], "k_w1_eff": out["k_w1_eff"],
                          "t_turbine_model_u_K": u,
                          "thermal_calibrated": np.full(series.height, params.calibrated)})
    if probe is not None:
        model = model.with_columns(pl.Series("t_turbine_probe_error_K", out["probe_error_K"]),
                                   pl.Series("probe_tau_s", out["probe_tau_s"]), pl.Series("t_probe_wall_K", out["t_probe_wall_K"]),
                                   pl.Series("t_turbine_probe_u_K", probe_u))
    if params.adaptation == "ekf" and s["t_measured_K"] is not None:
        ekf = thermal.ekf_k_w1_scale(s, c, params.ekf_event_s, params.ekf_q_log_per_s, params.ekf_r_K2)
        idx = np.clip(np.searchsorted(ekf["t_s"], s["t_s"], side="left"), 0, max(ekf["t_s"].size - 1, 0))
        if ekf["t_s"].size:
            adapted = ekf["t_ti_K"][idx]
            if probe is None:
                seen = ex.first_order_sensor_K(adapted, ex.thermocouple_tau_s(c.tau_s, s["mdot_exh_kg_s"], c.tau_flow_exponent),
                                               thermal.time_step_s(s["t_s"]), adapted[0], c.gain)
            else:
                seen = pb.reading_K(adapted, s["t_amb_K"], s["mdot_exh_kg_s"], thermal.time_step_s(s["t_s"]), probe,
                                    T_wall_K=out["t_probe_wall_K"])["t_probe_K"]
            model = model.with_columns(
                pl.Series("t_turbine_model_ekf_K", adapted), pl.Series("k_w1_factor", np.exp(ekf["theta"][idx])),
                pl.Series("t_turbine_sensor_model_ekf_K", seen))
    return {"model": model, "probe": info}
