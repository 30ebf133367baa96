"""Test programmes of the cell: what the automation asks of the engine over time.

A programme is a set of 100 Hz setpoint series (speed, BMEP and, for steady variations,
one setting forced away from the ECU's nominal map) plus the ``/automation/point``
messages that mark the steady measurement windows.

- ``steady``: the first paper's campaign: 39 map points at nominal settings over speed x
  BMEP, then 303 variations of SOI, EGR, intake and rail pressure around the 12 clusters
  of its Table 2; each point ramps, settles, then is held for a window between ``start``
  and ``end`` messages;
- ``steps``: load and speed steps held for a while each (the thermal time constants);
- ``wltp``: engine speed and torque of the WLTC class 3b through a vehicle model (the cell's passenger car; another
  engine drives a vehicle matched to it: the same BMEP and mean piston speed trace, its mass, drag and gearing
  scaled with the engine);
- ``free``: one constant point.

The speeds are the cell engine's (1.5 l, 88.3 mm stroke) times ``speed_scale``, the ratio of strokes: every
engine runs the campaign at the cell's mean piston speeds (a truck's 160 mm stroke at 0.55 of the cell's rpm,
1000-3000 rpm becoming 550-1660), rounded to 10 rpm; loads are BMEP, the same for every size (fuel and air
follow the displacement). The ECU's maps are read at the cell-equivalent speed n / speed_scale.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from . import vehicle

DT_S = 0.01
RAMP_S = 3.0

# Table 2 of the first paper: cluster -> (speed rpm, BMEP bar, ranges of SOI (deg, as
# printed: degrees before TDC), EGR (%), p_int (bar), p_rail (bar)); None where the paper
# varied nothing.
TABLE2 = {
    1: (1800, 9.13, (-5.01, 10.00), None, (1.04, 1.17), None),
    2: (1600, 15.23, (-5.01, 10.00), (0.00, 16.84), (1.16, 1.91), (744.25, 1042.84)),
    3: (2400, 9.23, (-5.01, 10.00), (0.00, 42.85), (1.14, 2.03), (947.20, 1247.35)),
    4: (2400, 15.60, (-2.50, 10.00), (0.00, 17.53), (1.37, 2.40), (1095.29, 1394.77)),
    5: (1600, 4.89, (-5.01, 10.00), (1.54, 45.87), (1.02, 1.11), (398.41, 646.83)),
    6: (1600, 13.18, (-5.01, 10.00), (1.06, 22.96), (1.15, 1.90), (695.65, 994.72)),
    7: (2000, 9.44, (-2.50, 10.00), (1.83, 32.57), (1.09, 1.67), (698.79, 998.78)),
    8: (2800, 9.68, (-2.50, 10.00), (0.00, 16.89), (1.24, 2.11), (1097.50, 1397.42)),
    9: (2400, 5.12, (-2.50, 10.00), (1.39, 47.59), (1.05, 1.70), (647.82, 947.17)),
    10: (2400, 13.36, (-2.50, 7.49), (0.00, 25.40), (1.46, 2.45), (1046.60, 1345.62)),
    11: (2000, 15.69, (-2.50, 7.49), (0.00, 19.92), (1.48, 2.10), (893.12, 1192.90)),
    12: (2800, 13.99, (0.00, 10.00), (0.00, 18.72), (1.75, 2.42), None),
}
KINDS = ("SOI", "EGR", "p_int", "p_rail")
N_MAP_POINTS = 39
N_VARIATIONS = 303


def nominal_settings(speed_rpm, bmep_bar, egr_mode: str = "nominal") -> dict[str, np.ndarray]:
    """The ECU's nominal maps: SOI (deg aTDC), EGR mass fraction, boost (bar), rail (bar)."""
    n = np.asarray(speed_rpm, dtype=float)
    b = np.clip(np.asarray(bmep_bar, dtype=float), 0.0, None)
    soi = np.clip(-1.0 - 3.0 * (n - 1000.0) / 2000.0 - 0.15 * (b - 8.0), -10.0, 2.0)
    egr = np.clip(0.42 * (1.0 - b / 12.0) * (1.0 - np.clip(n - 2500.0, 0.0, None) / 1500.0), 0.0, 0.42)
    if egr_mode == "closed":
        egr = np.zeros_like(egr)
    p_int = np.clip(1.0 + 0.0035 * b**2 * (0.8 + 0.2 * n / 2000.0), 1.0, 2.5)
    p_rail = np.clip(250.0 + 45.0 * b + 0.2 * (n - 1000.0), 250.0, 1800.0)
    return {"soi_deg": soi, "egr_fraction": egr, "p_int_bar": p_int, "p_rail_bar": p_rail}


def full_load_bmep_bar(speed_rpm):
    """BMEP at full load of the 1.5 l engine (from the vehicle model's torque curve), at the cell's speed."""
    return vehicle.bmep_from_torque_bar(vehicle.full_load_torque_Nm(speed_rpm))


def scaled_speed_rpm(speed_rpm, speed_scale: float):
    """A cell-engine speed at another engine's same mean piston speed, rounded to 10 rpm (exact for scale 1)."""
    if speed_scale == 1.0:
        return speed_rpm
    return np.round(np.asarray(speed_rpm, dtype=float) * speed_scale / 10.0) * 10.0


@dataclass(frozen=True)
class SteadyPoint:
    point_id: str
    kind: str
    cluster: int | None
    speed_rpm: float
    bmep_bar: float
    setting: str | None = None  # which setting the point forces ("soi_deg", ...)
    value: float | None = None  # in the setting's unit (EGR as a fraction)


def map_points() -> list[SteadyPoint]:
    """39 nominal map points from 1000 to 3000 rpm and 2.5 to 21 bar BMEP (under full load)."""
    speeds = np.linspace(1000.0, 3000.0, 9)
    loads = np.array([2.5, 5.0, 8.0, 11.0, 14.0, 17.5, 21.0])
    grid = [(n, b) for n in speeds for b in loads if b <= full_load_bmep_bar(n) + 0.5]
    keep = np.round(np.linspace(0, len(grid) - 1, N_MAP_POINTS)).astype(int)
    return [SteadyPoint(f"M{i + 1:02d}", "nominal", None, float(grid[j][0]), float(min(grid[j][1], full_load_bmep_bar(grid[j][0]))))
            for i, j in enumerate(keep)]


def variation_points(egr_mode: str = "nominal") -> list[SteadyPoint]:
    """303 variations around the 12 clusters of Table 2, each kind swept over its range."""
    slots = [(c, kind) for c, row in TABLE2.items() for kind, rng in zip(KINDS, row[2:]) if rng is not None]
    counts = np.full(len(slots), N_VARIATIONS // len(slots))
    counts[: N_VARIATIONS - counts.sum()] += 1
    points = []
    for (cluster, kind), count in zip(slots, counts):
        speed, bmep = TABLE2[cluster][:2]
        low, high = TABLE2[cluster][2 + KINDS.index(kind)]
        for i, v in enumerate(np.linspace(low, high, count)):
            if kind == "EGR" and egr_mode == "closed":
                continue  # the valve is closed: no EGR sweep in this campaign
            setting, value = {
                "SOI": ("soi_deg", -float(v)),  # Table 2 prints degrees before TDC
                "EGR": ("egr_fraction", float(v) / 100.0),
                "p_int": ("p_int_bar", float(v)),
                "p_rail": ("p_rail_bar", float(v)),
            }[kind]
            points.append(SteadyPoint(f"C{cluster:02d}-{kind}-{i + 1}", kind, cluster, float(speed), float(bmep), setting, value))
    return points


def campaign(egr_mode: str = "nominal", points: int | None = None) -> list[SteadyPoint]:
    """The steady campaign; ``points`` picks that many spread evenly over it."""
    full = map_points() + variation_points(egr_mode)
    if points is None or points >= len(full):
        return full
    if points < 1:
        raise ValueError("--points must be at least 1")
    return [full[i] for i in np.round(np.linspace(0, len(full) - 1, points)).astype(int)]


@dataclass
class Programme:
    """Setpoints on a 100 Hz grid; NaN in a setting means 'the ECU's nominal map'."""

    t_s: np.ndarray
    speed_rpm: np.ndarray
    bmep_bar: np.ndarray
    settings: dict[str, np.ndarray]
    events: list[tuple[float, dict]] = field(default_factory=list)
    cold_start: bool = False

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] + DT_S) if self.t_s.size else 0.0


def _grid(duration_s: float) -> np.ndarray:
    return np.arange(int(round(duration_s / DT_S))) * DT_S


def _empty_settings(n: int) -> dict[str, np.ndarray]:
    return {k: np.full(n, np.nan) for k in ("soi_deg", "egr_fraction", "p_int_bar", "p_rail_bar")}


def _ramped(levels: np.ndarray, starts: np.ndarray, t: np.ndarray, ramp_s: float) -> np.ndarray:
    """Piecewise-constant levels switched at ``starts`` with smoothstep ramps of ``ramp_s``."""
    out = np.full(t.shape, levels[0], dtype=float)
    for i in range(1, len(levels)):
        z = np.clip((t - starts[i]) / ramp_s, 0.0, 1.0)
        out += (levels[i] - levels[i - 1]) * z * z * (3 - 2 * z)
    return out


def steady(egr_mode: str, points: int | None, window_s: float, settle_s: float, speed_scale: float = 1.0) -> Programme:
    plan = campaign(egr_mode, points)
    if speed_scale != 1.0:
        plan = [dataclasses.replace(p, speed_rpm=float(scaled_speed_rpm(p.speed_rpm, speed_scale))) for p in plan]
    per_point = RAMP_S + settle_s + window_s
    t = _grid(per_point * len(plan))
    starts = np.arange(len(plan)) * per_point
    speed = _ramped(np.array([p.speed_rpm for p in plan]), starts, t, RAMP_S)
    bmep = _ramped(np.array([p.bmep_bar for p in plan]), starts, t, RAMP_S)
    settings = _empty_settings(t.size)
    nominal = nominal_settings(speed / speed_scale, bmep, egr_mode)
    events = []
    for p, t0 in zip(plan, starts):
        sel = (t >= t0) & (t < t0 + per_point)
        if p.setting is not None:
            # ramp the forced setting from its nominal value, then hold it
            z = np.clip((t[sel] - t0) / RAMP_S, 0.0, 1.0)
            base = nominal[p.setting][sel]
            settings[p.setting][sel] = base + (p.value - base) * z * z * (3 - 2 * z)
        actual = {k: float(nominal[k][sel][-1]) for k in nominal}
        if p.setting is not None:
            actual[p.setting] = p.value
        message = {
            "point_id": p.point_id,
            "kind": p.kind,
            "cluster": p.cluster,
            "speed_rpm": p.speed_rpm,
            "bmep_bar": round(p.bmep_bar, 3),
            "settings": {
                "soi_deg": round(actual["soi_deg"], 3),
                "egr_pct": round(100.0 * actual["egr_fraction"], 3),
                "p_int_bar": round(actual["p_int_bar"], 4),
                "p_rail_bar": round(actual["p_rail_bar"], 2),
            },
        }
        w0 = t0 + RAMP_S + settle_s
        events.append((w0, {"event": "start", **message}))
        events.append((w0 + window_s - DT_S, {"event": "end", **message}))
    return Programme(t, speed, bmep, settings, events)


# Load and speed steps (rpm, BMEP bar): over the map, sharp, each held for a while.
STEP_LEVELS = [
    (1500, 4.0), (1500, 14.0), (2000, 14.0), (2000, 6.0), (2500, 6.0), (2500, 17.0),
    (3000, 17.0), (3000, 8.0), (1250, 8.0), (1250, 12.0), (1750, 2.5), (1750, 19.0),
    (2250, 19.0), (2250, 3.0), (2750, 11.0), (1000, 5.0), (2000, 10.0), (3000, 3.0),
]


def steps(hold_s: float, duration_s: float | None, speed_scale: float = 1.0) -> Programme:
    """The step levels in turn (repeated if ``duration_s`` asks for more), each held ``hold_s``."""
    t = _grid(hold_s * len(STEP_LEVELS) if duration_s is None else duration_s)
    count = max(1, int(np.ceil(t.size * DT_S / hold_s)))
    levels = np.array([STEP_LEVELS[i % len(STEP_LEVELS)] for i in range(count)], dtype=float)
    starts = np.arange(count) * hold_s
    speed = _ramped(scaled_speed_rpm(levels[:, 0], speed_scale), starts, t, 1.0)  # the dyno takes about a second
    bmep = _ramped(levels[:, 1], starts, t, 0.3)  # the load steps sharply
    return Programme(t, speed, bmep, _empty_settings(t.size))


def wltp(duration_s: float | None, speed_scale: float = 1.0) -> Programme:
    """The WLTC through the cell's passenger car; with ``speed_scale`` (another stroke) the vehicle matched to the
    engine: the car's BMEP at the car's mean piston speed (the trace not rounded: it is continuous)."""
    op = vehicle.engine_operation(vehicle.WLTC_DURATION_S if duration_s is None else duration_s, DT_S)
    bmep = vehicle.bmep_from_torque_bar(op["brake_torque_Nm"])
    speed = op["engine_speed_rpm"] if speed_scale == 1.0 else op["engine_speed_rpm"] * speed_scale
    return Programme(op["t_s"], speed, bmep, _empty_settings(op["t_s"].size), cold_start=True)


def free(duration_s: float | None, speed_rpm: float, bmep_bar: float) -> Programme:
    t = _grid(60.0 if duration_s is None else duration_s)
    return Programme(t, np.full(t.size, speed_rpm), np.full(t.size, bmep_bar), _empty_settings(t.size))


FREE_SPEED_RPM = 2000.0  # the cell engine's; other engines' at the same mean piston speed


def build(test: str, *, egr_mode: str = "nominal", duration_s: float | None = None, points: int | None = None,
          window_s: float | None = None, settle_s: float | None = None, speed_rpm: float | None = None,
          bmep_bar: float = 8.0, speed_scale: float = 1.0) -> Programme:
    """The programme of ``test`` (steady, steps, wltp, free), its speeds scaled by ``speed_scale``.

    ``speed_rpm`` (free) is taken as given; None is the cell's 2000 rpm at this engine's mean piston speed.
    """
    if test == "steady":
        prog = steady(egr_mode, points, 20.0 if window_s is None else window_s, 45.0 if settle_s is None else settle_s,
                      speed_scale)
        if duration_s is not None:
            prog = truncate(prog, duration_s)
        return prog
    if test == "steps":
        return steps(120.0 if window_s is None else window_s, duration_s, speed_scale)
    if test == "wltp":
        return wltp(duration_s, speed_scale)
    if test == "free":
        speed = float(scaled_speed_rpm(FREE_SPEED_RPM, speed_scale)) if speed_rpm is None else speed_rpm
        return free(duration_s, speed, bmep_bar)
    raise ValueError(f"unknown test {test!r}: expected steady, steps, wltp or free")


def truncate(prog: Programme, duration_s: float) -> Programme:
    """The first ``duration_s`` of a programme; a window cut by the end is dropped whole."""
    keep = prog.t_s < duration_s
    ended = {m["point_id"] for t, m in prog.events if m["event"] == "end" and t < duration_s}
    return Programme(prog.t_s[keep], prog.speed_rpm[keep], prog.bmep_bar[keep],
                     {k: v[keep] for k, v in prog.settings.items()},
                     [(t, m) for t, m in prog.events if t < duration_s and m["point_id"] in ended], prog.cold_start)
