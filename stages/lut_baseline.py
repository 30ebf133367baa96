"""The conventional look-up-table model and its adaptation: what engineers use today.

Eq. 15 of the first paper: T_ti = T_int + Delta T(n, N), the table over engine speed and load
(BMEP from the dyno's torque, IMEP where there is none) identified on the nominal map points by
``resotherm calibrate``, T_int the intake-air thermocouple. The second paper's slow adaptation
updates the element of the current operating point with a forgetting factor:
delta(i,j) <- sigma delta(i,j) + (1 - sigma) delta, with delta the thermocouple minus the table
(seen through the same first-order sensor) at events every ``event_s`` seconds. Without a
calibrated table the columns are null.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import polars as pl
from pydantic import Field

from .physics import exhaust as ex
from .physics.maps import Map2D, adapt_lut, correction_at, nearest_node
from .physics.thermal import time_step_s
from .registry import Params, stage
from .thermal_model import ThermalModelParams

SPEED_NODES_RPM = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3500.0)
LOAD_NODES_BAR = (0.0, 4.0, 8.0, 12.0, 16.0, 20.0, 24.0)
COLUMNS = ("t_turbine_lut_K", "t_turbine_lut_sensor_K", "t_turbine_lut_adapted_K", "t_turbine_lut_adapted_sensor_K")


class LutParams(Params):
    speed_nodes_rpm: tuple[float, ...] = Field(SPEED_NODES_RPM, min_length=1)
    load_nodes_bar: tuple[float, ...] = Field(LOAD_NODES_BAR, min_length=1, description="BMEP")
    delta_T_K: tuple[tuple[float, ...], ...] = Field((), description="T_ti - T_int per node, K; empty: no table")
    sigma: float = Field(0.995, ge=0.9, lt=1.0, description="forgetting factor of the adaptation")
    event_s: float = Field(1.0, gt=0.0, description="one adaptation event per this many seconds")
    sensor_tau_s: float = Field(3.1, gt=0.0, description="the thermocouple's lag (eq. 13), to compare like with like: "
                                                          "only where the pipeline has no thermal_model stage")
    sensor_flow_exponent: float = Field(0.0, ge=0.0, le=1.5, description="as in thermal_model (idem)")
    thermal: Optional[ThermalModelParams] = Field(None, description="the thermal_model stage's parameters, set by the "
                                                  "pipeline: the table is seen through the thermocouple lag the model uses")


def lut_load(series: pl.DataFrame) -> np.ndarray:
    """The table's load axis: BMEP from the dyno torque where recorded, else the IMEP."""
    bmep = series["bmep_bar"]
    return (series["imep_bar"] if bmep.null_count() == bmep.len() else bmep).to_numpy().astype(float)


@stage("lut_baseline", kind="table", params=LutParams, inputs=("series",), outputs=("lut",), version="2",
       params_from={"thermal": "thermal_model"})
def lut_baseline(series: pl.DataFrame, params: LutParams) -> dict:
    """``lut``: ``t_s`` and the table's turbine-inlet temperature, raw and adapted, each also seen through the
    thermocouple's lag (``*_sensor_K``); null columns without a table or an intake thermocouple."""
    if series.height == 0 or not params.delta_T_K or "t_int_K" not in series.columns or series["t_int_K"].null_count() == series.height:
        return {"lut": pl.DataFrame({"t_s": series["t_s"] if "t_s" in series.columns else []}).with_columns(
            [pl.lit(None, dtype=pl.Float64).alias(c) for c in COLUMNS])}
    table = Map2D(tuple(params.speed_nodes_rpm), tuple(params.load_nodes_bar), tuple(tuple(r) for r in params.delta_T_K))
    t = series["t_s"].to_numpy()
    n, load = series["speed_rpm"].to_numpy(), lut_load(series)
    base = series["t_int_K"].to_numpy() + table(n, load)  # eq. 15
    dt = time_step_s(t)
    sensor = params.thermal if params.thermal is not None else params
    tau = ex.thermocouple_tau_s(sensor.sensor_tau_s, series["mdot_exh_kg_s"].to_numpy(), sensor.sensor_flow_exponent)
    lag = lambda x: ex.first_order_sensor_K(x, tau, dt, x[0])  # noqa: E731
    base_sensor = lag(base)
    measured = series["t_turbine_measured_K"].to_numpy().astype(float) if series["t_turbine_measured_K"].null_count() < series.height \
        else np.full(t.size, np.nan)
    every = max(1, int(round(params.event_s / dt)))
    ev = np.arange(every - 1, t.size, every)
    ev = ev[np.isfinite(measured[ev])]
    ev_node = nearest_node(params.speed_nodes_rpm, params.load_nodes_bar, n[ev], load[ev])
    ev_delta = adapt_lut(ev_node, measured[ev] - base_sensor[ev], params.sigma)
    node = nearest_node(params.speed_nodes_rpm, params.load_nodes_bar, n, load)
    adapted = base + correction_at(t[ev], ev_node, ev_delta, t, node)
    return {"lut": pl.DataFrame({"t_s": t, "t_turbine_lut_K": base, "t_turbine_lut_sensor_K": base_sensor,
                                 "t_turbine_lut_adapted_K": adapted, "t_turbine_lut_adapted_sensor_K": lag(adapted)})}
