"""The first paper's exhaust thermal model (eq. 4-13), sign of eq. 4 corrected.

SI units: temperatures in K, mass flow in kg/s, c_p in J/(kg K), time in s.
Constants: with h A = k m_dot^0.8 (eq. 5), ``k_w1`` and ``k_w2`` are in W/K/(kg/s)^0.8
(so that k m_dot^-0.2 / c_p is dimensionless); ``k_wg`` is in 1/s/(kg/s)^0.8 and
``k_amb`` in 1/s (eq. 8 and 10).
"""

from __future__ import annotations

import numpy as np

from .recurrence import linear_recurrence


def heat_exchanger_outlet_K(T_in_K, T_wall_K, k_W_per_K, mdot_kg_s, cp_J_per_kg_K):
    """Gas outlet temperature of a duct with wall temperature T_w, K (eq. 4, 9, 11).

    T_o = T_w + (T_i - T_w) exp(-k m_dot^-0.2 / c_p): the outlet lies between wall and
    inlet temperature (``../shared/method-notes.md``: the printed "+" sign is wrong).
    """
    mdot = np.maximum(np.asarray(mdot_kg_s, dtype=float), 1e-6)
    ntu = np.asarray(k_W_per_K) * mdot**-0.2 / np.asarray(cp_J_per_kg_K)
    return np.asarray(T_wall_K) + (np.asarray(T_in_K) - np.asarray(T_wall_K)) * np.exp(-ntu)


def wall_node_K(T_gas_K, T_amb_K, mdot_kg_s, k_wg, k_amb_per_s, dt_s: float, T_wall0_K):
    """Manifold wall temperature T_w2 on a uniform time grid, K (eq. 10).

    dT_w2/dt = m_dot^0.8 k_wg (T_gas - T_w2) + k_amb (T_amb - T_w2), integrated exactly
    for inputs held over each step of ``dt_s`` (stable for any step). Returns T_w2 at the
    end of each step; ``T_wall0_K`` is the state before the first.
    """
    a = np.maximum(np.asarray(mdot_kg_s, dtype=float), 0.0) ** 0.8 * k_wg
    rate = a + k_amb_per_s
    steady = (a * T_gas_K + k_amb_per_s * np.asarray(T_amb_K)) / rate
    decay = np.exp(-rate * dt_s)
    return linear_recurrence(decay, (1.0 - decay) * steady, x0=T_wall0_K)


def first_order_sensor_K(T_K, tau_s: float, dt_s: float, T0_K, gain: float = 1.0):
    """A first-order sensor K / (1 + tau s) sampled every ``dt_s`` (eq. 13), exact for held inputs."""
    a = np.exp(-dt_s / tau_s)
    T = np.asarray(T_K, dtype=float)
    return linear_recurrence(np.full(T.shape, a), (1.0 - a) * gain * T, x0=T0_K)
