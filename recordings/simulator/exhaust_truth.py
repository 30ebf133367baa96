"""The simulator's exhaust truth without the pressure traces: its own exhaust code driven by cycle events.

For the identification tests (``tests/test_thermal.py``) and ``bench/tc_installation.py``, which need the hidden
exhaust's response over an hour of warm map points and steps (:func:`exhaust_truth`) or a cold-start WLTP
(:func:`exhaust_truth_wltp`) in seconds rather than the minutes a full recording takes. The events are plausible, not the engine's
(the exhaust does not care where its inputs come from): each carries the mean in-cylinder temperature
over 250-300 deg (what the estimator reads from the trace, ``T_cyl_K``) and the blow-down gas's
mass-averaged temperature (what drives the simulator's exhaust, ``T_exh_K``), a few % hotter at load
as in ``resotherm.recordings.simulator.cycle`` (measured there: 1.005 x at 2 bar IMEP, 1.06 x at 16 bar, 2000 rpm).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from resotherm.recordings.simulator.engine import Engine
from resotherm.recordings.simulator.exhaust import ExhaustState, exhaust_segment
from resotherm.recordings.simulator.plant import simulate_plant
from resotherm.recordings.simulator.programme import DT_S, STEP_LEVELS, map_points, wltp

SEGMENT = 6000  # grid steps per call, as the writer streams it


def _held_mass_weighted(ev_t, ev_c, value, mass, t, cylinders):
    """Each cylinder's latest event value held on the grid, weighted by its latest mass (the estimator's T_exp)."""
    num, den = np.zeros(t.size), np.zeros(t.size)
    for c in range(1, cylinders + 1):
        sel = ev_c == c
        i = np.clip(np.searchsorted(ev_t[sel], t, side="right") - 1, 0, None)
        num += value[sel][i] * mass[sel][i]
        den += mass[sel][i]
    return num / den


def _fmep_bar(speed_rpm):
    """The events' friction mean effective pressure, bar."""
    return 0.8 + 0.4 * speed_rpm / 3000.0


def cycle_events(t, n, b, rng, fired=None, cylinders: int = 4):
    """Plausible cycle events on the grid ``t`` (speed ``n``, BMEP ``b``): one per cylinder and engine cycle.

    Returns the events for ``exhaust_segment`` and each event's 250-300 deg in-cylinder mean ``T_cyl_K``.
    A fired cycle: T_cyl = 560 K + 26 K/bar BMEP + 0.04 K/rpm (n - 1000) + 8 K noise, the blow-down gas a few %
    hotter at load, lambda 4 - 0.13 BMEP (1.2-6), exhausted mass 1.05 g (1 + 0.0035 BMEP^2) (0.9 + 0.05 n / 3000 rpm)
    (below BMEP 0 the mass at 0).
    ``fired`` (bool on the grid; None: every cycle fires): where False the fuel is cut (overrun) and the
    cylinder pumps air: compressed and expanded with some heat from the walls, T_cyl = T_exh =
    410 K + 0.02 K/rpm (n - 1000) (3 K noise), lambda 10 (the exhaust's clip for air), the mass of the
    unloaded engine (BMEP 0), IMEP = BMEP + FMEP (negative)."""
    fmep = _fmep_bar(n)
    phase = np.cumsum(n / 120.0 * DT_S)  # engine cycles
    count = int(phase[-1] - 1)
    ev_t = np.concatenate([np.interp(np.arange(count) + c / cylinders, phase, t) for c in range(cylinders)])
    ev_c = np.concatenate([np.full(count, c + 1) for c in range(cylinders)])
    nb, bb = np.interp(ev_t, t, n), np.interp(ev_t, t, b)
    noise_T = rng.normal(0.0, 1.0, ev_t.size)
    T_cyl = 560.0 + 26.0 * bb + 0.04 * (nb - 1000.0) + 8.0 * noise_T
    imep_b = bb + np.interp(ev_t, t, fmep)
    T_exh = T_cyl * (1.0 + 0.0037 * np.clip(imep_b, 0.0, None) * (nb / 2000.0) ** 0.25)
    mass = (1.05e-3 * (1.0 + 0.0035 * np.clip(bb, 0.0, None) ** 2) * (0.9 + 0.05 * nb / 3000.0)
            * (1.0 + rng.normal(0.0, 0.01, ev_t.size)))
    lam = np.clip(4.0 - 0.13 * bb, 1.2, 6.0)
    if fired is not None:
        # the grid step in which the cycle's event falls decides whether it was fuelled
        cut = ~np.asarray(fired, dtype=bool)[np.clip(np.searchsorted(t, ev_t, side="right") - 1, 0, t.size - 1)]
        T_cyl = np.where(cut, 410.0 + 0.02 * (nb - 1000.0) + 3.0 * noise_T, T_cyl)
        T_exh = np.where(cut, T_cyl, T_exh)
        lam = np.where(cut, 10.0, lam)
    events = {"t_s": ev_t, "cylinder": ev_c, "T_exh_K": T_exh, "mass_kg": mass, "imep_Pa": imep_b * 1e5, "lambda": lam}
    return events, T_cyl


def _drive_exhaust(engine, state, t, n, b, T_cool, T_amb, rng, fired=None) -> dict:
    """The simulator's exhaust over the grid, driven by :func:`cycle_events`, streamed in writer-sized segments."""
    events, T_cyl = cycle_events(t, n, b, rng, fired, state.cylinders)
    fmep = _fmep_bar(n)
    ev_t = events["t_s"]
    parts = []
    for s0 in range(0, t.size, SEGMENT):
        sl = slice(s0, s0 + SEGMENT)
        sel = (ev_t >= t[sl][0]) & (ev_t < t[sl][-1] + DT_S)
        parts.append(exhaust_segment(engine, state, t[sl], n[sl], T_cool[sl], T_amb[sl], fmep[sl],
                                     {key: v[sel] for key, v in events.items()}, rng))
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    out.update(t_s=t, speed_rpm=n, t_cool_K=T_cool, t_amb_K=T_amb,
               t_cyl_K=_held_mass_weighted(ev_t, events["cylinder"], T_cyl, events["mass_kg"], t, state.cylinders))
    return out


def exhaust_truth(engine_name: str, seed: int = 0, hold_map_s: float = 60.0, hold_steps_s: float = 120.0,
                  shuffle: bool = False):
    """(engine, series at 100 Hz, steady windows): the 39 map points then the steps test.

    ``shuffle``: the map points in another order (drawn from ``seed``), so that each meets other walls than in
    the plain order: a recording the identification on the plain one has not seen."""
    engine = Engine(engine_name)
    points = map_points()
    if shuffle:
        points = [points[i] for i in np.random.default_rng(1000 + seed).permutation(len(points))]
    levels = [(p.speed_rpm, p.bmep_bar, hold_map_s) for p in points] + [(n, b, hold_steps_s) for n, b in STEP_LEVELS]
    rng = np.random.default_rng(seed)
    holds = np.array([h for *_, h in levels])
    starts = np.concatenate([[0.0], np.cumsum(holds)[:-1]])
    t = np.arange(int(round(holds.sum() / DT_S))) * DT_S
    k = np.searchsorted(starts, t, side="right") - 1
    n = uniform_filter1d(np.array([lv[0] for lv in levels])[k], 50)  # the dyno takes half a second
    b = uniform_filter1d(np.array([lv[1] for lv in levels])[k], 20)
    T_cool = 363.0 + 1.5 * np.sin(2 * np.pi * t / 95.0)
    out = _drive_exhaust(engine, ExhaustState(4), t, n, b, T_cool, np.full(t.size, 298.0), rng)
    windows = [(s + h - 10.0, s + h) for s, (*_, h) in zip(starts[: len(map_points())], levels)]
    return engine, out, windows


def exhaust_truth_wltp(engine_name: str, seed: int = 0, duration_s: float = 600.0):
    """(engine, series at 100 Hz): the first ``duration_s`` of the WLTC from a cold start.

    Speed and BMEP of ``resotherm.recordings.simulator.programme.wltp``, through the simulator's plant
    (``simulate_plant``: the dyno's speed lag, the fuel cut in overrun, the coolant's warm-up from 3 K below the
    cell after a cold soak); the same events as :func:`exhaust_truth` (:func:`cycle_events`), air where the plant
    cuts the fuel; the exhaust's walls, housing and thermocouple start at the cell's ambient (298 K)."""
    engine = Engine(engine_name)
    prog = wltp(duration_s)
    plant = simulate_plant(engine, prog, "nominal", np.random.default_rng(2000 + seed))
    t = prog.t_s
    out = _drive_exhaust(engine, ExhaustState(engine.geometry.cylinders, warm_start=False), t, plant.speed_rpm,
                         plant.bmep_demand_bar, plant.T_coolant_K, np.full(t.size, 298.0), np.random.default_rng(seed),
                         fired=plant.fuel_demand_kg > 0.0)
    return engine, out


def estimator_series(truth: dict, every: int = 10) -> dict:
    """The truth as the estimator's series on a 10 Hz grid, thermocouple quantised like its CAN signal (0.1 K).

    Its cylinder-outlet temperature is the true 250-300 deg in-cylinder mean (what the estimator estimates),
    not the blow-down temperature that drives the simulator's exhaust."""
    q = slice(None, None, every)
    return {"t_s": truth["t_s"][q], "t_exp_K": truth["t_cyl_K"][q], "mdot_exh_kg_s": truth["mdot_exh_true_kg_s"][q],
            "lambda": truth["lambda_true"][q], "speed_rpm": truth["speed_rpm"][q], "load_bar": truth["bmep_actual_bar"][q],
            "t_cool_K": truth["t_cool_K"][q], "t_amb_K": truth["t_amb_K"][q],
            "t_measured_K": np.round(truth["t_turbine_measured_K"][q], 1)}
