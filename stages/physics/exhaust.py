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
    inlet temperature (the method notes (``docs/method.md``): the printed "+" sign is wrong).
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


def first_order_sensor_K(T_K, tau_s, dt_s: float, T0_K, gain: float = 1.0):
    """A first-order sensor K / (1 + tau s) sampled every ``dt_s`` (eq. 13), exact for held inputs.

    ``tau_s`` may vary from step to step (a thermocouple is faster in a faster flow)."""
    T = np.asarray(T_K, dtype=float)
    a = np.broadcast_to(np.exp(-dt_s / np.asarray(tau_s, dtype=float)), T.shape)
    return linear_recurrence(a, (1.0 - a) * gain * T, x0=T0_K)


def thermocouple_tau_s(tau_ref_s: float, mdot_kg_s, flow_exponent: float, mdot_ref_kg_s: float = 0.05):
    """A thermocouple's time constant at the mass flow m_dot: tau_ref (m_dot / m_dot_ref)^-exponent, s.

    Its heat transfer coefficient grows with the flow (Nu ~ Re^0.5-0.6 for a wire in cross flow),
    so it is faster at high load; exponent 0 is the first paper's time-invariant eq. 13."""
    if flow_exponent == 0.0:
        return tau_ref_s
    return tau_ref_s * (np.maximum(np.asarray(mdot_kg_s, dtype=float), 2e-3) / mdot_ref_kg_s) ** -flow_exponent


def wall_steady_state_K(T_gas_K, T_amb_K, mdot_kg_s, k_wg, k_amb_per_s):
    """The steady state of eq. 10: the wall where gas heating and ambient loss balance, K."""
    a = np.maximum(np.asarray(mdot_kg_s, dtype=float), 0.0) ** 0.8 * k_wg
    return (a * np.asarray(T_gas_K) + k_amb_per_s * np.asarray(T_amb_K)) / (a + k_amb_per_s)


def turbine_inlet_K(T_exp_K, mdot_kg_s, lambda_, T_cool_K, T_amb_K, k_w1_eff, k_w2, k_wg, k_amb_per_s, dt_s: float,
                    T_wall0_K=None):
    """The two-node chain from the cylinder outlet to the turbine inlet (eq. 9, 10, 11), K.

    ``k_w1_eff`` is k_w1 k_corr(n, N) of eq. 12 at every step (W/K/(kg/s)^0.8). c_p(T, lambda)
    after Lapuerta at each node's inlet temperature. ``T_wall0_K``: the manifold wall before the
    first step (None: the steady state of the first step). Returns (T_st, T_w2, T_ti).
    """
    from . import gas

    T_st = heat_exchanger_outlet_K(T_exp_K, T_cool_K, k_w1_eff, mdot_kg_s, gas.cp_J_per_kg_K(T_exp_K, lambda_))  # eq. 9
    if T_wall0_K is None:
        T_wall0_K = float(np.ravel(wall_steady_state_K(T_st, T_amb_K, mdot_kg_s, k_wg, k_amb_per_s))[0]) if T_st.size else 0.0
    T_w2 = wall_node_K(T_st, T_amb_K, mdot_kg_s, k_wg, k_amb_per_s, dt_s, T_wall0_K)  # eq. 10
    T_ti = heat_exchanger_outlet_K(T_st, T_w2, k_w2, mdot_kg_s, gas.cp_J_per_kg_K(T_st, lambda_))  # eq. 11
    return T_st, T_w2, T_ti


def wall_matching_outlet_K(T_ti_K, T_st_K, k_w2, mdot_kg_s, cp_J_per_kg_K, T_amb_K):
    """The wall temperature for which eq. 11 gives ``T_ti_K`` from ``T_st_K``, kept between ambient and T_st.

    Starts the wall node from a thermocouple reading: after a cold start it gives ambient, on a
    warm engine the wall the gas has already heated."""
    e = np.exp(-k_w2 * max(float(mdot_kg_s), 1e-6) ** -0.2 / cp_J_per_kg_K)
    T_w = (T_ti_K - T_st_K * e) / max(1.0 - e, 1e-9)
    return float(np.clip(T_w, min(T_amb_K, T_st_K), max(T_amb_K, T_st_K)))


def heat_exchanger_constant(T_in_K, T_out_K, T_wall_K, mdot_kg_s, cp_J_per_kg_K):
    """Eq. 4 solved for k: the k m_dot^0.8 (W/K/(kg/s)^0.8) that takes the gas from T_in to T_out.

    The first paper's step 1 on steady points (eq. 14: ambient loss neglected, so T_ti = T_st and
    eq. 9 alone gives k_w1 k_corr). NaN where T_out does not lie between wall and inlet."""
    ratio = (np.asarray(T_out_K) - T_wall_K) / (np.asarray(T_in_K) - T_wall_K)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((ratio > 0) & (ratio < 1), -np.log(ratio) * cp_J_per_kg_K * np.asarray(mdot_kg_s) ** 0.2, np.nan)


# The water-cooled exhaust port of eq. 9, from the engine's geometry: the level towards which the calibration pulls
# the k_w1 k_corr map (its warm data can hardly tell heat lost to the coolant from heat lost to the cell;
# ``thermal.identify``). Port bore 0.35 B (the exhaust valves' throat, two valves merged), length 1.0 B (valve seat to
# the head's exhaust face); Dittus-Boelter (gas cooled, n = 0.3) with the gas's properties at 700 K
# (``probe.viscosity_Pa_s``, ``probe.conductivity_W_per_m_K``), times 2 for the pulsating, developing port flow (Caton
# and Heywood 1981 measured 1.5-3 x the steady coefficient in an exhaust port); log standard deviation 0.25: the
# enhancement 1.5-3 (log sd 0.18, its range as 2 sd) and the length 0.8-1.3 B (0.12).
PORT = {"bore_share": 0.35, "length_share": 1.0, "enhancement": 2.0, "T_K": 700.0, "log_sd": 0.25}


def port_k_w1_W_per_K(bore_m: float, cylinders: int, exhaust_duty: float) -> float:
    """k of eq. 5 and 9 for the cylinder head's exhaust ports alone, W/K/(kg/s)^0.8 (:data:`PORT`).

    Each of the C ports carries its cylinder's gas during the exhaust event only (duty delta, (EVC - EVO) / 720), at
    m_dot / (C delta); Dittus-Boelter's h A = 0.023 Pr^0.3 k_g pi L (4 / (pi mu))^0.8 D^-0.8 m_pulse^0.8 = K_port
    m_pulse^0.8, so the NTU of eq. 9, k m_dot^-0.2 / c_p, is the pulse's when k = K_port (C delta)^0.2."""
    from .probe import PRANDTL, conductivity_W_per_m_K, viscosity_Pa_s

    D, L = PORT["bore_share"] * bore_m, PORT["length_share"] * bore_m
    mu, k_g = float(viscosity_Pa_s(PORT["T_K"])), float(conductivity_W_per_m_K(PORT["T_K"]))
    K = 0.023 * PRANDTL**0.3 * k_g * np.pi * L * (4.0 / (np.pi * mu)) ** 0.8 * D**-0.8 * PORT["enhancement"]
    return float(K * (cylinders * np.clip(exhaust_duty, 0.1, 1.0)) ** 0.2)


def coolant_tie_u_K(outlet_share, T_cool_K, T_cool_calibration_K: float, log_sd: float):
    """The standard uncertainty that the map's level (the split of the steady drop between the coolant and the cell)
    carries into T_st, K, from eq. 9's outlet share e^-NTU = (T_st - T_cool) / (T_exp - T_cool).

    At the calibration's coolant the other constants make up for a level off by a factor e^u; at another coolant the
    part of eq. 9's drop that follows the coolant is off by d(1 - e^-NTU) = NTU e^-NTU u per kelvin of the difference
    (first order): nothing on a warm engine, a few K in a cold start. NaN where the share is unknown."""
    e = np.asarray(outlet_share, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ntu_e = np.where(e > 0.0, -np.log(e) * e, 0.0)  # NTU e^-NTU, 0 as e -> 0
    ntu_e = np.where(np.isfinite(e), ntu_e, np.nan)
    return log_sd * ntu_e * np.abs(np.asarray(T_cool_K, dtype=float) - T_cool_calibration_K)
