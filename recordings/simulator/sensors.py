"""The cell's slow signals as the sensors see them, on the 100 Hz grid, and per CAN id.

Signals that do not depend on the cycle-resolved exhaust are computed for the whole
recording at once (hot-film MAF with bias, noise and lag; lambda with its lag and
warm-up status; pressures; temperatures); the exhaust thermocouples and the dyno torque
come from the streamed exhaust model (``exhaust.py``). The laboratory air-flow and fuel-mass
meters of 0x304 (contract 1.1), in cells that have them, are :func:`lab_meter_signals`.
"""

from __future__ import annotations

import hashlib

import numpy as np

from . import thermo as gas
from .cycle import trapped_charge
from .engine import Engine
from .plant import PlantState, first_order
from .programme import DT_S

KELVIN = 273.15
LAMBDA_MAX = 16.0  # the wide-band sensor saturates in overrun
LAMBDA_WARMUP_S = 45.0  # after a cold start; a warm engine's sensor is valid from the first frame
# Laboratory meters of 0x304 (contract 1.1): accuracy classes (bounds, relative to reading), the fuel meter's averaging,
# and when they report 'not settled' (RefStatus 1): while either true flow, averaged over LAB_AVERAGING_S, moved by
# more than LAB_SETTLED_REL from the average of the second before, and LAB_HOLD_S after (a fuel balance needs its
# averaging window of steady flow).
LAB_AIR_CLASS = 0.01
LAB_FUEL_CLASS = 0.005
LAB_AVERAGING_S = 1.0
LAB_SETTLED_REL = 0.005
LAB_HOLD_S = 1.0
LAB_AIR_LAG_S = 0.2  # the intake volume between the meter at the air inlet and the cylinders
LAB_METER_TESTS = ("steady", "steps")  # the cells that run them have the meters; wltp and free by default do not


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


def lab_meters_default(test: str) -> bool:
    """Whether a recording of ``test`` carries 0x304 when not told: the steady and steps cells have the meters."""
    return test in LAB_METER_TESTS


def lab_meter_biases(engine_name: str) -> tuple[float, float]:
    """Relative errors (air, fuel) of the laboratory meters of engine ``engine_name``'s cell: hidden, drawn from
    the name alone (sha256, not Python's salted hash), inside the accuracy classes with room for the noise."""
    seed = int.from_bytes(hashlib.sha256(f"resotherm-lab-meters:{engine_name}".encode()).digest()[:16], "little")
    rng = np.random.default_rng(seed)
    return float(rng.uniform(-0.9, 0.9) * LAB_AIR_CLASS), float(rng.uniform(-0.9, 0.9) * LAB_FUEL_CLASS)


def _trailing_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Mean over the last ``n`` samples (fewer at the start)."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, x.size + 1)
    lo = np.maximum(i - n, 0)
    return (c[i] - c[lo]) / (i - lo)


def _moved(x: np.ndarray, n: int) -> np.ndarray:
    """Relative change of ``x`` over the last ``n`` samples (the first ``n``: unknown, counted as moved)."""
    before = np.concatenate([np.full(min(n, x.size), np.nan), x[:-n]]) if n < x.size else np.full(x.size, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(x - before) / np.maximum(np.maximum(np.abs(x), np.abs(before)), 1e-9)
    return ~(rel <= LAB_SETTLED_REL)


def lab_meter_signals(engine: Engine, plant: PlantState, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """0x304 TC_AirFuel on the plant grid (DBC units): the air entering the engine (what the hot film should read:
    fresh air only, no EGR, no residual) through a laboratory meter at the air inlet, the fuel actually injected
    (the ECU demand with the injectors' own errors, which the ECU does not know) through a fuel-mass meter that
    averages over about a second, each with the cell's hidden bias and some noise; RefStatus 1 while the flows
    have not settled, 0 otherwise."""
    g, h = engine.geometry, engine.hidden
    n = plant.speed_rpm
    N = n.size
    per_s = g.cylinders * n / 120.0 * 3600.0  # per cylinder and cycle -> engine kg/h
    ch = trapped_charge(engine, n, plant.p_int_Pa, plant.T_int_K, plant.p_exh_Pa, plant.egr_fraction)
    air_true = ch.air_kg * per_s
    fuel_true = plant.fuel_demand_kg * float(np.mean(1.0 + np.asarray(h.injector_bias))) * per_s
    air_bias, fuel_bias = lab_meter_biases(engine.name)
    window = max(1, int(round(LAB_AVERAGING_S / DT_S)))
    air = first_order(air_true, LAB_AIR_LAG_S) * (1.0 + air_bias) * (1.0 + 0.0015 * rng.standard_normal(N))
    fuel = _trailing_mean(fuel_true, window) * (1.0 + fuel_bias) * (1.0 + 0.001 * rng.standard_normal(N))
    # settled: the flows' means over the last second within LAB_SETTLED_REL of the second before (means, not
    # samples: the speed's own jitter moves a 100 Hz sample by more than that at idle)
    moved = _moved(_trailing_mean(air_true, window), window) | _moved(_trailing_mean(fuel_true, window), window)
    hold = int(round(LAB_HOLD_S / DT_S))
    c = np.concatenate([[0], np.cumsum(moved, dtype=np.int64)])
    i = np.arange(1, N + 1)
    unsettled = c[i] - c[np.maximum(i - hold - 1, 0)] > 0  # moved now or within the hold
    return {"AirMassFlowRef": air, "FuelMassFlow": fuel, "RefStatus": unsettled.astype(float),
            "air_ref_true_kg_h": air_true, "fuel_ref_true_kg_h": fuel_true}
