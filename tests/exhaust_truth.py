"""The simulator's exhaust truth without the pressure traces: its own exhaust code driven by cycle events.

For identification tests that need the hidden constants' exhaust response over an hour of map points
and steps in seconds rather than the minutes a full recording takes. The events are plausible, not
the engine's (the exhaust does not care where its inputs come from).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from recordings.simulator.engine import Engine
from recordings.simulator.exhaust import ExhaustState, exhaust_segment
from recordings.simulator.programme import DT_S, STEP_LEVELS, map_points

SEGMENT = 6000  # grid steps per call, as the writer streams it


def exhaust_truth(engine_name: str, seed: int = 0, hold_map_s: float = 60.0, hold_steps_s: float = 120.0):
    """(engine, series at 100 Hz, steady windows): the 39 map points then the steps test."""
    engine = Engine(engine_name)
    levels = [(p.speed_rpm, p.bmep_bar, hold_map_s) for p in map_points()] + [(n, b, hold_steps_s) for n, b in STEP_LEVELS]
    rng = np.random.default_rng(seed)
    holds = np.array([h for *_, h in levels])
    starts = np.concatenate([[0.0], np.cumsum(holds)[:-1]])
    t = np.arange(int(round(holds.sum() / DT_S))) * DT_S
    k = np.searchsorted(starts, t, side="right") - 1
    n = uniform_filter1d(np.array([lv[0] for lv in levels])[k], 50)  # the dyno takes half a second
    b = uniform_filter1d(np.array([lv[1] for lv in levels])[k], 20)
    T_cool = 363.0 + 1.5 * np.sin(2 * np.pi * t / 95.0)
    T_amb = np.full(t.size, 298.0)
    fmep = 0.8 + 0.4 * n / 3000.0
    phase = np.cumsum(n / 120.0 * DT_S)  # engine cycles
    ev_t = np.concatenate([np.interp(np.arange(int(phase[-1] - 1)) + c / 4.0, phase, t) for c in range(4)])
    ev_c = np.concatenate([np.full(int(phase[-1] - 1), c + 1) for c in range(4)])
    nb, bb = np.interp(ev_t, t, n), np.interp(ev_t, t, b)
    events = {"t_s": ev_t, "cylinder": ev_c,
              "T_exh_K": 560.0 + 26.0 * bb + 0.04 * (nb - 1000.0) + rng.normal(0.0, 8.0, ev_t.size),
              "mass_kg": 1.05e-3 * (1.0 + 0.0035 * bb**2) * (0.9 + 0.05 * nb / 3000.0) * (1.0 + rng.normal(0.0, 0.01, ev_t.size)),
              "imep_Pa": (bb + np.interp(ev_t, t, fmep)) * 1e5, "lambda": np.clip(4.0 - 0.13 * bb, 1.2, 6.0)}
    state = ExhaustState(4)
    parts = []
    for s0 in range(0, t.size, SEGMENT):
        sl = slice(s0, s0 + SEGMENT)
        sel = (ev_t >= t[sl][0]) & (ev_t < t[sl][-1] + DT_S)
        parts.append(exhaust_segment(engine, state, t[sl], n[sl], T_cool[sl], T_amb[sl], fmep[sl],
                                     {key: v[sel] for key, v in events.items()}, rng))
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    out.update(t_s=t, speed_rpm=n, t_cool_K=T_cool, t_amb_K=T_amb)
    windows = [(s + h - 10.0, s + h) for s, (*_, h) in zip(starts[: len(map_points())], levels)]
    return engine, out, windows


def estimator_series(truth: dict, every: int = 10) -> dict:
    """The truth as the estimator's series on a 10 Hz grid, thermocouple quantised like its CAN signal (0.1 K)."""
    q = slice(None, None, every)
    return {"t_s": truth["t_s"][q], "t_exp_K": truth["t_exp_true_K"][q], "mdot_exh_kg_s": truth["mdot_exh_true_kg_s"][q],
            "lambda": truth["lambda_true"][q], "speed_rpm": truth["speed_rpm"][q], "load_bar": truth["bmep_actual_bar"][q],
            "t_cool_K": truth["t_cool_K"][q], "t_amb_K": truth["t_amb_K"][q],
            "t_measured_K": np.round(truth["t_turbine_measured_K"][q], 1)}
