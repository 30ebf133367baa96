"""Exhaust thermal truth: runner, manifold wall and thermocouples, streamed on the 100 Hz grid.

The structure is the first paper's model (eq. 9-11, sign corrected, via
``stages.physics.exhaust``) driven by this engine's hidden constants and a hidden
speed/load correction k_corr(n, BMEP) (eq. 12); the thermocouples are first-order
sensors (eq. 13) with noise; the turbine-inlet one also has a flow-dependent time constant and a
wall (radiation and conduction) error, as real thermocouples do. State is carried from one segment to the next.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from stages.physics import exhaust as ex
from stages.physics import gas

from .engine import Engine
from .programme import DT_S


def k_corr(engine: Engine, speed_rpm, bmep_bar):
    """The hidden speed/load correction of k_w1 (eq. 12): lower cooling efficiency at high load.

    Speed enters as the cell-equivalent speed (same mean piston speed)."""
    h = engine.hidden
    a = np.asarray(speed_rpm) / engine.geometry.speed_scale / 2000.0 - 1.0
    b = np.clip(np.asarray(bmep_bar), -2.0, None) / 10.0 - 1.0
    return np.clip(1.0 + h.k_corr_speed * a + h.k_corr_load * b + h.k_corr_cross * a * b, 0.3, 2.0)


@dataclass
class ExhaustState:
    """What the exhaust carries from one segment to the next.

    ``warm_start``: the engine ran before the recording began, so the walls and sensors start
    at the steady state of the first cycles; otherwise (a cold start) they start at ambient.
    """

    cylinders: int
    warm_start: bool = True
    T_wall2_K: float | None = None
    T_tc_K: float | None = None
    T_runner_tc_K: np.ndarray | None = None
    hold_T_K: np.ndarray = field(default=None)  # latest cycle-outlet temperature per cylinder
    hold_mass_kg: np.ndarray = field(default=None)  # latest exhausted mass per cylinder
    hold_imep_Pa: np.ndarray = field(default=None)
    hold_lambda: np.ndarray = field(default=None)

    def __post_init__(self):
        c = self.cylinders
        self.hold_T_K = np.full(c, np.nan) if self.hold_T_K is None else self.hold_T_K
        self.hold_mass_kg = np.full(c, np.nan) if self.hold_mass_kg is None else self.hold_mass_kg
        self.hold_imep_Pa = np.full(c, np.nan) if self.hold_imep_Pa is None else self.hold_imep_Pa
        self.hold_lambda = np.full(c, np.nan) if self.hold_lambda is None else self.hold_lambda


def _hold(event_t, event_cyl, event_val, grid_t, cylinders, initial):
    """Zero-order hold per cylinder of event values onto the grid: (len(grid), cylinders)."""
    out = np.empty((grid_t.size, cylinders))
    for c in range(cylinders):
        sel = event_cyl == c + 1
        t_c, v_c = event_t[sel], event_val[sel]
        idx = np.searchsorted(t_c, grid_t, side="right") - 1
        out[:, c] = np.where(idx >= 0, v_c[np.clip(idx, 0, None)] if v_c.size else initial[c], initial[c])
    return out


def exhaust_segment(engine: Engine, state: ExhaustState, grid_t, speed_rpm, T_cool_K, T_amb_K, fmep_bar,
                    events: dict[str, np.ndarray], rng: np.random.Generator, tc_drift_K=None) -> dict[str, np.ndarray]:
    """Advance the exhaust over one segment of the 100 Hz grid.

    ``events`` holds the cycles whose gas reached the runner (sorted by ``t_s``):
    ``t_s``, ``cylinder``, ``T_exh_K``, ``mass_kg``, ``imep_Pa``, ``lambda``.
    """
    h = engine.hidden
    C = state.cylinders
    # the exhaust of a larger engine is larger: at the same flow per unit of displacement it cools the gas as
    # much (h A ~ m_dot^0.8 D^0.2 at a pipe area in proportion), its wall heats as fast and its thermocouple
    # sees the same velocity
    size = engine.geometry.size
    k_w1, k_w2, k_wg = h.k_w1 * size**0.2, h.k_w2 * size**0.2, h.k_wg * size**-0.8
    order = np.argsort(events["t_s"], kind="stable")
    ev = {k: v[order] for k, v in events.items()}
    if state.warm_start and np.all(np.isnan(state.hold_T_K)) and ev["t_s"].size:
        # before the recording the engine ran at its first point: back-fill each cylinder's history
        for key, hold in (("T_exh_K", state.hold_T_K), ("mass_kg", state.hold_mass_kg),
                          ("imep_Pa", state.hold_imep_Pa), ("lambda", state.hold_lambda)):
            for c in range(C):
                mine = ev[key][ev["cylinder"] == c + 1]
                hold[c] = mine[0] if mine.size else ev[key][0]
    args = (ev["t_s"], ev["cylinder"])
    T_c = _hold(*args, ev["T_exh_K"], grid_t, C, state.hold_T_K)
    m_c = _hold(*args, ev["mass_kg"], grid_t, C, state.hold_mass_kg)
    imep_c = _hold(*args, ev["imep_Pa"], grid_t, C, state.hold_imep_Pa)
    lam_c = _hold(*args, ev["lambda"], grid_t, C, state.hold_lambda)
    if grid_t.size:
        state.hold_T_K, state.hold_mass_kg = T_c[-1].copy(), m_c[-1].copy()
        state.hold_imep_Pa, state.hold_lambda = imep_c[-1].copy(), lam_c[-1].copy()
    # before the first cycle of a cylinder has exhausted, assume it is like the others
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows where no cylinder has exhausted yet
        m_c = np.where(np.isnan(m_c), np.nanmean(m_c, axis=1, keepdims=True), m_c)
        T_c = np.where(np.isnan(T_c), np.nanmean(T_c, axis=1, keepdims=True), T_c)
        lam = np.nanmean(np.where(np.isfinite(lam_c), lam_c, np.nan), axis=1)
        imep = np.nanmean(imep_c, axis=1)
    m_c = np.nan_to_num(m_c, nan=0.0)
    T_c = np.where(np.isnan(T_c), T_amb_K[:, None], T_c)
    mdot = m_c.sum(axis=1) * speed_rpm / 120.0
    T_exp = np.where(m_c.sum(axis=1) > 0, (m_c * T_c).sum(axis=1) / np.maximum(m_c.sum(axis=1), 1e-12), T_c.mean(axis=1))
    lam = np.clip(np.nan_to_num(lam, nan=10.0), 1.0, 10.0)
    bmep = np.nan_to_num(imep * 1e-5, nan=0.0) - fmep_bar

    cp_exp = gas.cp_J_per_kg_K(T_exp, lam)
    T_st = ex.heat_exchanger_outlet_K(T_exp, T_cool_K, k_w1 * k_corr(engine, speed_rpm, bmep), mdot, cp_exp)
    if state.T_wall2_K is None and mdot.size:
        # warm: the wall's steady state at the first instant; cold: ambient
        a0 = max(mdot[0], 1e-6) ** 0.8 * k_wg
        warm = float((a0 * T_st[0] + h.k_amb * T_amb_K[0]) / (a0 + h.k_amb))
        state.T_wall2_K = warm if state.warm_start else float(T_amb_K[0])
    T_w2 = ex.wall_node_K(T_st, T_amb_K, mdot, k_wg, h.k_amb, DT_S, state.T_wall2_K)
    T_ti = ex.heat_exchanger_outlet_K(T_st, T_w2, k_w2, mdot, gas.cp_J_per_kg_K(T_st, lam))
    if state.T_tc_K is None:
        state.T_tc_K = float(T_ti[0]) if (T_ti.size and state.warm_start) else float(T_amb_K[0]) if T_amb_K.size else 300.0
    # the thermocouple: faster in a faster flow, and low by what it loses to the wall (real sensors; eq. 13 has neither)
    seen = T_ti - h.tc_wall_error * (T_ti - T_w2)
    T_tc = ex.first_order_sensor_K(seen, ex.thermocouple_tau_s(h.tc_tau_s, mdot / size, h.tc_flow_exponent), DT_S, state.T_tc_K)
    # runner thermocouples: each cylinder's gas after part of the cooled runner
    mdot_c = m_c * speed_rpm[:, None] / 120.0 * C
    T_run = ex.heat_exchanger_outlet_K(T_c, T_cool_K[:, None], 0.5 * k_w1, mdot_c, gas.cp_J_per_kg_K(T_c, lam[:, None]))
    if state.T_runner_tc_K is None and T_run.size:
        state.T_runner_tc_K = T_run[0].copy() if state.warm_start else np.full(C, float(T_amb_K[0]))
    T_run_tc = np.stack([ex.first_order_sensor_K(T_run[:, c], h.tc_runner_tau_s, DT_S, state.T_runner_tc_K[c]) for c in range(C)], axis=1)
    if grid_t.size:
        state.T_wall2_K, state.T_tc_K = float(T_w2[-1]), float(T_tc[-1])
        state.T_runner_tc_K = T_run_tc[-1].copy()
    measured = T_tc + rng.normal(0.0, h.tc_noise_K, T_tc.size)
    if tc_drift_K is not None:
        measured = measured + tc_drift_K
    return {
        "t_turbine_true_K": T_ti, "t_turbine_thermocouple_K": T_tc, "t_turbine_measured_K": measured,
        "mdot_exh_true_kg_s": mdot, "t_exp_true_K": T_exp, "t_wall2_true_K": T_w2, "t_st_true_K": T_st,
        "t_runner_measured_K": T_run_tc + rng.normal(0.0, h.tc_noise_K, T_run_tc.shape), "bmep_actual_bar": bmep,
        "lambda_true": lam,
    }
