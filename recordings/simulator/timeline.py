"""When each cylinder's pressure block starts and ends: crank angle against time.

The crank angle is the integral of the engine speed, theta(t) = 6 * integral n dt (deg);
cylinder c fires at 720 k + offset_c, and its block spans [-360, +360) around that TDC.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .engine import Engine
from .plant import PlantState
from .programme import DT_S


@dataclass
class Blocks:
    """One entry per pressure block, sorted by start time (arrays)."""

    cylinder: np.ndarray  # 1-based
    cycle: np.ndarray  # per cylinder, from 0
    t_start_s: np.ndarray
    duration_s: np.ndarray
    t_tdc_s: np.ndarray
    t_exhaust_s: np.ndarray  # mid exhaust stroke: when the cycle's gas reaches the runner
    grid_index: np.ndarray  # index of the firing TDC on the 100 Hz plant grid

    def __len__(self) -> int:
        return int(self.cylinder.size)

    def take(self, idx) -> "Blocks":
        return Blocks(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def crank_angle_deg(plant: PlantState) -> np.ndarray:
    """Crank angle at the plant's grid times, deg, starting at 0 (trapezoid of 6 n)."""
    w = 6.0 * plant.speed_rpm
    theta = np.zeros(w.size)
    theta[1:] = np.cumsum(0.5 * (w[1:] + w[:-1]) * DT_S)
    return theta


def block_timeline(engine: Engine, plant: PlantState, block_span_deg: float = 720.0,
                   start_offset_deg: float = -360.0) -> Blocks:
    g = engine.geometry
    theta = crank_angle_deg(plant)
    t = plant.t_s
    if theta.size < 2:
        empty = np.zeros(0)
        return Blocks(empty.astype(int), empty.astype(int), empty, empty, empty, empty, empty.astype(int))
    total = theta[-1]
    parts = []
    for cyl, offset in g.tdc_offsets_deg().items():
        first = int(np.ceil((-offset - start_offset_deg) / 720.0))
        tdc = offset + 720.0 * np.arange(first, int((total - offset) // 720.0) + 1)
        tdc = tdc[(tdc + start_offset_deg >= 0.0) & (tdc + start_offset_deg + block_span_deg <= total)]
        if tdc.size == 0:
            continue
        t_start = np.interp(tdc + start_offset_deg, theta, t)
        t_end = np.interp(tdc + start_offset_deg + block_span_deg, theta, t)
        t_tdc = np.interp(tdc, theta, t)
        t_exh = np.interp(tdc + 0.5 * (g.evo_deg + 360.0), theta, t)
        parts.append((np.full(tdc.size, cyl), np.arange(tdc.size), t_start, t_end - t_start, t_tdc, t_exh))
    if not parts:
        empty = np.zeros(0)
        return Blocks(empty.astype(int), empty.astype(int), empty, empty, empty, empty, empty.astype(int))
    cols = [np.concatenate(c) for c in zip(*parts)]
    order = np.argsort(cols[2], kind="stable")
    cols = [c[order] for c in cols]
    grid_index = np.clip(np.round(cols[4] / DT_S).astype(int), 0, t.size - 1)
    return Blocks(cols[0].astype(int), cols[1].astype(int), cols[2], cols[3], cols[4], cols[5], grid_index)
