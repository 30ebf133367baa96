"""The engine's air path and auxiliaries on the 100 Hz grid: from setpoints to actual states.

Speed follows the dyno controller, boost follows its setpoint through the turbocharger
lag, EGR and rail pressure through their actuators; fuel follows the torque demand
through the ECU's torque model; coolant and oil warm up from a cold start when the
programme asks for one. All states are arrays on ``Programme.t_s``; SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from .cycle import LHV_J_PER_KG
from .engine import Engine
from .programme import DT_S, Programme, nominal_settings

AMBIENT_K = 298.15
AMBIENT_PA = 98.5e3
COOLANT_WARM_K = 361.0
FUEL_CUT_KG = 0.5e-6  # smaller shots than 0.5 mg are not injected


def first_order(u: np.ndarray, tau_s, dt_s: float = DT_S, y0: float | None = None) -> np.ndarray:
    """First-order lag y' = (u - y) / tau, exact for inputs held over each step.

    ``tau_s`` may be a scalar (scipy.signal.lfilter) or an array (time-varying lag).
    """
    u = np.asarray(u, dtype=float)
    if u.size == 0:
        return u.copy()
    y0 = float(u[0]) if y0 is None else y0
    if np.ndim(tau_s) == 0:
        a = np.exp(-dt_s / float(tau_s))
        y, _ = lfilter([1.0 - a], [1.0, -a], u, zi=[a * y0])
        return y
    a = np.broadcast_to(np.exp(-dt_s / np.asarray(tau_s, dtype=float)), u.shape)
    return varying_recurrence(a, (1.0 - a) * u, y0)


def varying_recurrence(alpha: np.ndarray, beta: np.ndarray, x0: float) -> np.ndarray:
    """x[k] = alpha[k] x[k-1] + beta[k] with x[-1] = x0, one step after the other (a plain loop over floats:
    the simulator's own, about 0.1 s per million steps; ``scipy.signal.lfilter`` needs constant coefficients)."""
    out = np.empty(len(alpha))
    x = float(x0)
    for k, (a, b) in enumerate(zip(np.asarray(alpha, dtype=float).tolist(), np.asarray(beta, dtype=float).tolist())):
        x = a * x + b
        out[k] = x
    return out


def friction_mep_bar(speed_rpm, speed_scale: float = 1.0):
    """Friction mean effective pressure, bar (a Chen-Flynn-like fit for a small diesel).

    Friction follows the mean piston speed: ``speed_scale`` (the engine's speed per cell-engine rpm at
    equal piston speed) reads the fit at the cell-equivalent speed.
    """
    n = np.asarray(speed_rpm, dtype=float) / speed_scale / 1000.0
    return 0.75 + 0.12 * n + 0.05 * n**2


@dataclass
class PlantState:
    """Actual states on the 100 Hz grid (arrays of the programme's length)."""

    t_s: np.ndarray
    speed_rpm: np.ndarray
    bmep_demand_bar: np.ndarray
    fuel_demand_kg: np.ndarray  # per cylinder and cycle, the ECU's demand
    soi_deg: np.ndarray
    egr_fraction: np.ndarray
    egr_valve_pct: np.ndarray
    p_int_setpoint_Pa: np.ndarray
    p_int_Pa: np.ndarray
    T_int_K: np.ndarray
    p_rail_Pa: np.ndarray
    p_exh_Pa: np.ndarray
    T_coolant_K: np.ndarray
    T_oil_K: np.ndarray
    T_ambient_K: np.ndarray
    p_ambient_Pa: np.ndarray
    accel_pedal_pct: np.ndarray


def simulate_plant(engine: Engine, prog: Programme, egr_mode: str, rng: np.random.Generator) -> PlantState:
    g, h = engine.geometry, engine.hidden
    s = g.speed_scale
    t = prog.t_s
    n = np.clip(first_order(prog.speed_rpm, 0.15) + rng.normal(0.0, 1.0, t.size), 600.0 * s, 5000.0 * s)
    n_cell = n / s  # the cell engine's speed at this mean piston speed: where the maps are read
    bmep = prog.bmep_bar
    nominal = nominal_settings(n_cell, bmep, egr_mode)
    setting = {k: np.where(np.isnan(prog.settings[k]), nominal[k], prog.settings[k]) for k in nominal}

    # fuel from the ECU's torque model: IMEP demand over an indicated efficiency; fuel cut in overrun
    imep_demand = bmep + friction_mep_bar(n, s)
    fuel = np.where(bmep > -0.3, np.clip(imep_demand, 0.8, None) * 1e5 * g.swept_volume_m3 / (h.indicated_efficiency * LHV_J_PER_KG), 0.0)
    fuel = first_order(fuel, 0.03)
    fuel = np.where(fuel < FUEL_CUT_KG, 0.0, fuel)  # the lag's tail below the smallest shot is a cut

    p_int_set = setting["p_int_bar"] * 1e5
    turbo_tau = 0.5 + 0.9 * (1500.0 / np.maximum(n_cell, 800.0)) ** 1.5
    p_int = np.maximum(first_order(p_int_set, turbo_tau), AMBIENT_PA * 0.97)
    egr = np.clip(first_order(setting["egr_fraction"], 0.25), 0.0, 0.6)
    valve = np.clip(100.0 * np.sqrt(egr / 0.5), 0.0, 100.0)
    p_rail = first_order(setting["p_rail_bar"] * 1e5, 0.08)
    soi = setting["soi_deg"]

    T_amb = AMBIENT_K + 0.8 * np.sin(2 * np.pi * t / 7200.0 + rng.uniform(0, 2 * np.pi))
    # intercooled charge: some compression heat left, plus cooled EGR at about 390 K
    T_charge = T_amb + 8.0 + 22.0 * (p_int / 1e5 - 1.0)
    T_int = first_order((1.0 - egr) * T_charge + egr * 390.0, 2.0)

    # exhaust (turbine-inlet) pressure: above boost, rising with flow
    p_exh = np.maximum(AMBIENT_PA + 3e3, p_int * (0.95 + 0.012 * np.clip(bmep, 0.0, None)) + 2e3 * (n_cell / 2000.0) ** 2)
    p_exh = first_order(p_exh, 0.2)

    # coolant and oil: warm-up after a cold start (thermostat holds COOLANT_WARM_K)
    if prog.cold_start:
        heat = np.clip(fuel / (30e-6 * g.unit_size), 0.1, 1.5) * (n_cell / 2000.0)
        rate = 1.0 / 420.0 * heat
        T0 = AMBIENT_K - 3.0
        T_cool = COOLANT_WARM_K - (COOLANT_WARM_K - T0) * np.exp(-np.cumsum(rate) * DT_S)
    else:
        T_cool = np.full(t.size, COOLANT_WARM_K)
    T_cool = T_cool + 1.5 * np.sin(2 * np.pi * t / 95.0)  # thermostat cycling
    T_oil = first_order(T_cool + 8.0 + 6.0 * np.clip(bmep, 0.0, None) / 20.0, 240.0, y0=float(T_cool[0]))
    pedal = np.clip(100.0 * bmep / 21.0, 0.0, 100.0)
    return PlantState(t, n, bmep, fuel, soi, egr, valve, p_int_set, p_int, T_int, p_rail, p_exh, T_cool, T_oil,
                      T_amb, np.full(t.size, AMBIENT_PA + rng.normal(0.0, 20.0)), pedal)
