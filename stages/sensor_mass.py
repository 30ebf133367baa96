"""The trapped mass from sensors: the paper's cross-check and the best reference the cell has.

``mass_sensor_kg``, the paper's cross-check (first paper, section 4; the method notes (``docs/method.md``)):
m = m_air (1 + F_st / lambda), m_air per cylinder and cycle from the hot-film meter (whole engine,
kg/h): MAF / 3600 * 120 / (n * cylinders). Null where the recording has no CAN or no valid lambda.

``mass_ref_kg``, the reference for calibrating k_b: the best one present at the cycle's time.
Where the cell has the laboratory meters (contract 1.1, 0x304 ``TC_AirFuel``) and they report
valid, metered air + metered fuel per cylinder and cycle (``mass_ref_source`` "lab"); else the hot
film + lambda above ("hot_film"); else null. Both see only what enters the engine: neither
residual gas nor EGR, so the reference is the trapped mass less those (EGR closed: less the
residual). ``mass_ref_u_rel`` is its relative standard uncertainty from the stated accuracy
classes, each taken as the bound of a uniform distribution (a meter's maximum permissible error;
GUM 4.3.7: u = a / sqrt(3), more cautious than reading it as a 95 % interval, a / 1.96): lab,
u = sqrt((w_air u_air)^2 + (w_fuel u_fuel)^2) with w the shares of the mass (independent meters);
hot film, its class on the whole mass (the fuel term F_st / lambda shares the hot film's error;
lambda's own is below 1 % of a few % of the mass). A hot film's ageing (up to 20 %) is not in its
class: a reason to prefer the lab meters.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.geometry import EngineGeometry
from .registry import Params, stage
from .tables import AIR_MASS_FLOW_REF_KG_H, FUEL_MASS_FLOW_KG_H, MASS_AIR_FLOW_KG_H, REF_STATUS, lambda_at, signal_at

UNIFORM = np.sqrt(3.0)  # a class bound a over the standard uncertainty a / sqrt(3) of a uniform distribution


class SensorMassParams(Params):
    F_stoich: float = Field(gas.F_STOICH, gt=0.0, lt=0.2, description="stoichiometric fuel/air mass ratio")
    lab_air_class: float = Field(0.01, gt=0.0, lt=0.2, description="laboratory air-flow meter (0x304): accuracy "
                                                                  "class, relative bound of a uniform distribution")
    lab_fuel_class: float = Field(0.005, gt=0.0, lt=0.2, description="fuel-mass meter (0x304): accuracy class, "
                                                                    "relative bound of a uniform distribution")
    hot_film_class: float = Field(0.05, gt=0.0, lt=0.5, description="hot film + lambda: accuracy class per engine, "
                                                                   "relative bound of a uniform distribution")
    lab_max_age_s: float = Field(0.35, gt=0.0, le=5.0, description="a 0x304 frame older than this at a cycle's "
                                                                  "time is not used (its period is 0.1 s)")


def air_per_cycle_kg(maf_kg_per_h, speed_rpm, cylinders: int):
    """Fresh air per cylinder and cycle, kg, from the engine's air mass flow (4-stroke: n/120 cycles per s)."""
    return np.asarray(maf_kg_per_h) / 3600.0 * 120.0 / (np.asarray(speed_rpm) * cylinders)


def lab_mass_at(can: dict | None, t_s: np.ndarray, speed_rpm: np.ndarray, cylinders: int,
                max_age_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Metered (air, fuel) per cylinder and cycle, kg, at ``t_s``: the last 0x304 frame at or before each time,
    NaN where there is none within ``max_age_s``, where RefStatus is not 0 (valid) or the cell has no meters."""
    table = (can or {}).get(AIR_MASS_FLOW_REF_KG_H[0])
    nan = np.full(np.shape(t_s), np.nan)
    if table is None or table.height == 0:
        return nan, nan
    from resotherm.ingest.resample import sample_at

    t_frame = table["t_s"].to_numpy()
    age = t_s - sample_at(t_frame, t_frame, t_s)  # negative before the first frame
    air = signal_at(can, AIR_MASS_FLOW_REF_KG_H, t_s)
    fuel = signal_at(can, FUEL_MASS_FLOW_KG_H, t_s)
    status = signal_at(can, REF_STATUS, t_s)
    if air is None or fuel is None or status is None:
        return nan, nan
    ok = (status == 0) & (age >= 0.0) & (age <= max_age_s) & (air > 0.0) & (fuel >= 0.0)
    return (np.where(ok, air_per_cycle_kg(air, speed_rpm, cylinders), np.nan),
            np.where(ok, air_per_cycle_kg(fuel, speed_rpm, cylinders), np.nan))


@stage("sensor_mass", kind="rows", params=SensorMassParams, inputs=("cycles", "can", "engine"), outputs=("mass",),
       version="2")
def sensor_mass(cycles: pl.DataFrame, can: dict, engine: EngineGeometry, params: SensorMassParams) -> dict:
    """Per cycle: ``mass_sensor_kg`` = m_air (1 + F_st / lambda), with MAF and lambda at the block's mid time
    (lambda only while the sensor reports valid); null without CAN or a valid lambda. ``mass_ref_kg``: metered
    air + fuel where 0x304 is valid at that time, else ``mass_sensor_kg``; ``mass_ref_source`` ("lab",
    "hot_film", null) and ``mass_ref_u_rel`` (relative standard uncertainty of its class)."""
    t = ((cycles["mid_time_ns"] - cycles["log_time_ns"]).to_numpy() * 1e-9 + cycles["t_s"].to_numpy())
    speed = cycles["speed_rpm"].to_numpy()
    mass = np.full(cycles.height, np.nan)
    maf = signal_at(can, MASS_AIR_FLOW_KG_H, t)
    if maf is not None:
        lam = lambda_at(can, t)  # NaN where not valid: so is the mass
        m_air = air_per_cycle_kg(maf, speed, engine.cylinders)
        mass = m_air * (1.0 + params.F_stoich / np.maximum(lam, 0.5))
    air, fuel = lab_mass_at(can, t, speed, engine.cylinders, params.lab_max_age_s)
    lab = np.isfinite(air) & np.isfinite(fuel)
    hot = ~lab & np.isfinite(mass)
    lab_total = np.where(lab, air + fuel, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        u_lab = np.hypot(air / lab_total * params.lab_air_class, fuel / lab_total * params.lab_fuel_class) / UNIFORM
    ref = np.where(lab, lab_total, np.where(hot, mass, np.nan))
    u_ref = np.where(lab, u_lab, np.where(hot, params.hot_film_class / UNIFORM, np.nan))
    source = np.where(lab, "lab", np.where(hot, "hot_film", ""))
    out = cycles.select("cylinder", "cycle").with_columns(
        pl.Series("mass_sensor_kg", mass).fill_nan(None),
        pl.Series("mass_ref_kg", ref).fill_nan(None),
        pl.Series("mass_ref_source", source, dtype=pl.String).replace("", None),
        pl.Series("mass_ref_u_rel", u_ref).fill_nan(None),
    )
    return {"mass": out}
