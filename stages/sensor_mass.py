"""The paper's cross-check of the trapped mass from sensors: m = m_air (1 + F_st / lambda).

m_air per cylinder and cycle from the hot-film meter (whole engine, kg/h): MAF / 3600 * 120 /
(n * cylinders). Blind to EGR and residual gas by construction: it measures fresh air only
(first paper, section 4; ``../shared/method-notes.md``). Null where the recording has no CAN.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from pydantic import Field

from .physics import gas
from .physics.geometry import EngineGeometry
from .registry import Params, stage
from .tables import MASS_AIR_FLOW_KG_H, lambda_at, signal_at


class SensorMassParams(Params):
    F_stoich: float = Field(gas.F_STOICH, gt=0.0, lt=0.2, description="stoichiometric fuel/air mass ratio")


def air_per_cycle_kg(maf_kg_per_h, speed_rpm, cylinders: int):
    """Fresh air per cylinder and cycle, kg, from the engine's air mass flow (4-stroke: n/120 cycles per s)."""
    return np.asarray(maf_kg_per_h) / 3600.0 * 120.0 / (np.asarray(speed_rpm) * cylinders)


@stage("sensor_mass", kind="rows", params=SensorMassParams, inputs=("cycles", "can", "engine"), outputs=("mass",),
       version="1")
def sensor_mass(cycles: pl.DataFrame, can: dict, engine: EngineGeometry, params: SensorMassParams) -> dict:
    """Per cycle: ``mass_sensor_kg`` = m_air (1 + F_st / lambda), with MAF and lambda at the block's mid time
    (lambda only while the sensor reports valid); null without CAN or a valid lambda."""
    t = ((cycles["mid_time_ns"] - cycles["log_time_ns"]).to_numpy() * 1e-9 + cycles["t_s"].to_numpy())
    mass = np.full(cycles.height, np.nan)
    maf = signal_at(can, MASS_AIR_FLOW_KG_H, t)
    if maf is not None:
        lam = lambda_at(can, t)  # NaN where not valid: so is the mass
        m_air = air_per_cycle_kg(maf, cycles["speed_rpm"].to_numpy(), engine.cylinders)
        mass = m_air * (1.0 + params.F_stoich / np.maximum(lam, 0.5))
    out = cycles.select("cylinder", "cycle").with_columns(pl.Series("mass_sensor_kg", mass).fill_nan(None))
    return {"mass": out}
