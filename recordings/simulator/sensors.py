"""The cell's slow signals as the sensors see them, on the 100 Hz grid, and per CAN id.

Signals that do not depend on the cycle-resolved exhaust are computed for the whole
recording at once (hot-film MAF with bias, noise and lag; lambda with its lag and
warm-up status; pressures; temperatures); the exhaust thermocouples and the dyno torque
come from the streamed exhaust model (``exhaust.py``).
"""

from __future__ import annotations

import numpy as np

from stages.physics import gas

from .cycle import trapped_charge
from .engine import Engine
from .plant import PlantState, first_order
from .programme import DT_S

KELVIN = 273.15
LAMBDA_MAX = 16.0  # the wide-band sensor saturates in overrun
LAMBDA_WARMUP_S = 45.0  # after a cold start; a warm engine's sensor is valid from the first frame


def grid_signals(engine: Engine, plant: PlantState, rng: np.random.Generator, cold_start: bool) -> dict[str, np.ndarray]:
    """Physical values of the cycle-independent CAN signals on the plant grid (DBC units)."""
    g, h = engine.geometry, engine.hidden
    n = plant.speed_rpm
    N = n.size
    ch = trapped_charge(engine, n, plant.p_int_Pa, plant.T_int_K, plant.p_exh_Pa, plant.egr_fraction)
    maf_true_kg_h = ch.air_kg * g.cylinders * n / 120.0 * 3600.0
    maf = first_order(maf_true_kg_h, h.maf_lag_s) * (1.0 + h.maf_gain)
    maf = maf * (1.0 + h.maf_noise * rng.standard_normal(N))
    fuel = plant.fuel_demand_kg
    with np.errstate(divide="ignore"):
        lam_true = np.where(fuel > 0.0, ch.air_kg / (fuel * gas.AF_STOICH), LAMBDA_MAX)
    lam_true = np.clip(lam_true, 0.7, LAMBDA_MAX)
    lam = np.clip(first_order(lam_true, h.lambda_tau_s) * (1.0 + h.lambda_bias) + 0.003 * rng.standard_normal(N), 0.0, LAMBDA_MAX)
    warm = LAMBDA_WARMUP_S if cold_start else 0.0
    status = np.where(plant.t_s < warm, 1, 0)
    lam = np.where(status == 1, 0.0, lam)
    o2 = np.where(status == 1, 0.0, np.clip(20.95 * (1.0 - 1.0 / np.maximum(lam, 0.5)) * 0.96, 0.0, 20.95))
    ecu_intake_T = first_order(plant.T_int_K, h.intake_temp_tau_s)
    return {
        "EngineSpeed": n + rng.normal(0.0, 1.5, N),
        "InjQtyMain": fuel * 1e6,
        "SOIMain": plant.soi_deg,
        "AccelPedal": plant.accel_pedal_pct,
        "MassAirFlow": maf,
        "IntakePressure": plant.p_int_Pa * 1e-3 + h.p_int_bias_kPa + rng.normal(0.0, 0.25, N),
        "IntakeTemp": ecu_intake_T - KELVIN + 1.0,
        "EGRValvePos": plant.egr_valve_pct,
        "RailPressure": plant.p_rail_Pa * 1e-5 + rng.normal(0.0, 3.0, N),
        "BoostSetpoint": plant.p_int_setpoint_Pa * 1e-3,
        "CoolantTemp": plant.T_coolant_K - KELVIN,
        "OilTemp": plant.T_oil_K - KELVIN,
        "ExhaustPressure": plant.p_exh_Pa * 1e-3 + rng.normal(0.0, 0.3, N),
        "AmbientTemp": plant.T_ambient_K - KELVIN,
        "AmbientPressure": plant.p_ambient_Pa * 1e-3,
        "DynoSpeed": n + rng.normal(0.0, 0.8, N),
        "IntakeAirTempTC": first_order(plant.T_int_K, 1.0) - KELVIN + rng.normal(0.0, 0.2, N),
        "Lambda": lam,
        "OxygenConc": o2,
        "SensorStatus": status.astype(float),
        "lambda_true": lam_true,
        "maf_true_kg_h": maf_true_kg_h,
    }


def displacement_torque_Nm(bmep_bar, displacement_m3: float):
    """Brake torque from BMEP of a four-stroke engine: T = BMEP V_d / (4 pi)."""
    return np.asarray(bmep_bar) * 1e5 * displacement_m3 / (4.0 * np.pi)


def grid_index(t_s: np.ndarray, n: int) -> np.ndarray:
    """Index of the last plant-grid sample at or before each time."""
    return np.clip(np.floor(np.asarray(t_s) / DT_S + 1e-9).astype(np.int64), 0, n - 1)
