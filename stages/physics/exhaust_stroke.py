"""The cylinder's gas after EVO: the first law for what stays in the cylinder, and the temperature of what leaves.

The first paper's eq. 3 carries the polytrope fitted on the closed expansion (100-150 deg aTDC) into the exhaust
stroke. That exponent holds the expansion's late combustion and its heat loss; after EVO there is no combustion
and the valve flow stirs the charge, so at load the polytrope cools the gas too little (on an independent simulation,
40 K high at the cylinder outlet while the temperature at EVO was within 4 K). Here the gas left in the cylinder
after EVO expands with the measured pressure, each bin by the first law of an open system that loses mass at its
own temperature (Heywood, *Internal Combustion Engine Fundamentals*, 2nd ed., section 6.5):

    d ln T = (R / c_p(T, lambda)) d ln p - h A (T - T_wall) R dt / (p V c_p),

with c_p after Lapuerta (``gas.py``) and h from Hohenberg's correlation for direct-injection diesels,
h = 130 V^-0.06 (p / bar)^0.8 T^-0.4 (S_p + 1.4)^0.8 W/(m^2 K) (V in m^3, S_p the mean piston speed in m/s;
Hohenberg, SAE 790825, 1979). The temperature of the gas that leaves, weighted by how much leaves
(m = p V / (R T) falling from bin to bin), is what carries enthalpy into the exhaust: ``outflow_mean_K``.

Hohenberg's correlation was fitted with the valves closed; after EVO the flow through the valve stirs the charge.
Woschni's correlation says by how much: its characteristic gas velocity is C1 S_p with C1 = 2.28 from IVC to EVO
and 6.18 in the gas exchange (Woschni, SAE 670931, 1967; Heywood eq. 12.19). Carried into Hohenberg's velocity
term, S_p + 1.4 becomes 6.18 / 2.28 S_p + 1.4 after EVO (:func:`gas_exchange_factor`, 1.9-2.1 x h at 4-14 m/s).
What level of heat transfer the engine has (its swirl, its deposits, the correlation's own error on it) is read
from the trace: the closed expansion before EVO, where the mass is known and nothing burns any more, loses heat
to the wall at a rate the first law shows; its ratio to Hohenberg's (:func:`expansion_heat_loss_terms`), pooled
over the cylinder's recent cycles, scales the exhaust stroke's h. What the trace cannot show is how much more
the valve flow stirs than Woschni's ratio says: that stays an assumption, with its uncertainty.

SI units: Pa, m^3, m^2, K, s.
"""

from __future__ import annotations

import numpy as np

from . import gas
from .robust import centred_pairs

HOHENBERG = 130.0  # W/(m^2 K) with V in m^3, p in bar, T in K, S_p in m/s
WOSCHNI_GAS_EXCHANGE_RATIO = 6.18 / 2.28  # Woschni's C1, gas exchange over compression and expansion


def hohenberg_h_W_per_m2_K(p_Pa, T_K, V_m3, mean_piston_speed_m_s):
    """Hohenberg's in-cylinder heat-transfer coefficient, W/(m^2 K)."""
    return (HOHENBERG * np.asarray(V_m3, dtype=float) ** -0.06 * (np.asarray(p_Pa, dtype=float) * 1e-5) ** 0.8
            * np.maximum(np.asarray(T_K, dtype=float), 200.0) ** -0.4 * (np.asarray(mean_piston_speed_m_s, dtype=float) + 1.4) ** 0.8)


def wall_area_m2(V_m3, bore_m: float):
    """The chamber's wetted area at the volume V: head and piston crown (pi B^2 / 4 each) and the liner the gas
    sees (4 V / B over the whole height: clearance included), m^2."""
    return 0.5 * np.pi * bore_m**2 + 4.0 * np.asarray(V_m3, dtype=float) / bore_m


def gas_exchange_factor(mean_piston_speed_m_s, velocity_ratio: float = WOSCHNI_GAS_EXCHANGE_RATIO):
    """Hohenberg's h after EVO over its closed-cycle value at the same state: ((r S_p + 1.4) / (S_p + 1.4))^0.8,
    r Woschni's gas-exchange velocity ratio (module docstring); S_p in m/s."""
    S_p = np.asarray(mean_piston_speed_m_s, dtype=float)
    return ((velocity_ratio * S_p + 1.4) / (S_p + 1.4)) ** 0.8


def expansion_heat_loss_terms(p_Pa, V_m3, mass_kg, lambda_, speed_rpm, bin_deg: float, bore_m: float, stroke_m: float,
                              T_wall_K, R_J_per_kg_K: float):
    """What the closed expansion says of the engine's level of heat transfer against Hohenberg's, per cycle: the
    numerator and denominator of the least-squares scale s (s = num / den; pooled over cycles, sum each).

    ``p_Pa``, ``V_m3``: (cycles, bins) ``bin_deg`` apart with the valves closed and combustion over (eq. 3's fit
    window); ``mass_kg`` (the filtered trapped mass), ``lambda_``, ``speed_rpm``, ``T_wall_K``: per cycle. With T =
    p V / (m R) (eq. 2), the closed system's first law is d ln T = -(R / c_v) d ln V - s W, W Hohenberg's h A (T -
    T_wall) R dt / (p V c_v) for s = 1; summed from the first bin, y_k = ln T_k + sum (R / c_v) d ln V = a - s W_k,
    fitted for a and s by least squares over the bins (every bin counts, not only the end points: the resonance's
    ripple in one bin's mean averages out). num = -sum (W - mean W)(y - mean y), den = sum (W - mean W)^2; a cycle
    with a NaN bin or fewer than 4 bins gives 0, 0. Late combustion in the window would read as less heat lost."""
    p = np.asarray(p_Pa, dtype=float)
    V = np.broadcast_to(np.asarray(V_m3, dtype=float), p.shape)
    n_cyc = p.shape[0]
    if p.ndim != 2 or p.shape[1] < 4:
        return np.zeros(n_cyc), np.zeros(n_cyc)
    m = np.asarray(mass_kg, dtype=float)[:, None]
    n = np.asarray(speed_rpm, dtype=float)
    S_p = (2.0 * stroke_m * n / 60.0)[:, None]
    dt = (bin_deg / (6.0 * np.maximum(n, 1.0)))[:, None]
    T_w = np.broadcast_to(np.asarray(T_wall_K, dtype=float), n.shape)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        T = p * V / (m * R_J_per_kg_K)
        cv = gas.cp_mixture_J_per_kg_K(T, gas.burned_fraction_from_lambda(np.asarray(lambda_, dtype=float))[:, None]) \
            - R_J_per_kg_K
        loss = (hohenberg_h_W_per_m2_K(p, T, V, S_p) * wall_area_m2(V, bore_m) * (T - T_w) * R_J_per_kg_K * dt
                / (p * V * cv))
        step = 0.5 * (loss[:, 1:] + loss[:, :-1])  # trapezoid between bins
        expand = 0.5 * (R_J_per_kg_K / cv[:, 1:] + R_J_per_kg_K / cv[:, :-1]) * np.diff(np.log(V), axis=1)
        zero = np.zeros((n_cyc, 1))
        W = np.concatenate([zero, np.cumsum(step, axis=1)], axis=1)
        y = np.log(T) + np.concatenate([zero, np.cumsum(expand, axis=1)], axis=1)
        k, _, _, dW, dy = centred_pairs(W, y)
        num, den = -(dW * dy).sum(axis=1), (dW * dW).sum(axis=1)
    ok = (k == W.shape[1]) & (den > 0)  # every bin known
    return np.where(ok, num, 0.0), np.where(ok, den, 0.0)


def exhaust_stroke_K(p_Pa, V_m3, T_evo_K, lambda_, speed_rpm, bin_deg: float, bore_m: float, stroke_m: float,
                     T_wall_K, R_J_per_kg_K: float, h_scale: float = 1.0):
    """The temperature of the gas in the cylinder over the bins after EVO, K (cycles along the first axis), and the
    wall's accumulated part of ln T, the sensitivity of ln T to a relative change of h (<= 0).

    ``p_Pa``, ``V_m3``: (cycles, bins) from EVO on, ``bin_deg`` apart; ``T_evo_K``, ``lambda_``, ``speed_rpm`` and
    ``T_wall_K`` (a scalar or one per cycle): per cycle. Heun's method from bin to bin, its end-point evaluation
    reused as the next step's start (the difference is second order in the step); everything that does not depend
    on T (Hohenberg's p, V and piston-speed terms, the area, the step's duration) is computed once for all bins. A
    bin without a pressure (NaN) stops the cycle's integration there (NaN after it). ``h_scale`` (a scalar or one
    per cycle) multiplies Hohenberg's h."""
    p = np.asarray(p_Pa, dtype=float)
    V = np.broadcast_to(np.asarray(V_m3, dtype=float), p.shape)
    T = np.full(p.shape, np.nan)
    wall_part = np.full(p.shape, np.nan)
    if p.shape[1] == 0:
        return T, wall_part
    y = gas.burned_fraction_from_lambda(np.asarray(lambda_, dtype=float))
    n = np.asarray(speed_rpm, dtype=float)
    S_p = 2.0 * stroke_m * n / 60.0
    dt = bin_deg / (6.0 * np.maximum(n, 1.0))  # s per bin
    T_w = np.broadcast_to(np.asarray(T_wall_K, dtype=float), n.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        # d ln T per bin from the wall = G T^-0.4 (T - T_w) / c_p, G without T
        G = (np.broadcast_to(np.asarray(h_scale, dtype=float), n.shape)[:, None] * HOHENBERG * V**-0.06 * (p * 1e-5) ** 0.8 * ((S_p + 1.4) ** 0.8)[:, None] * wall_area_m2(V, bore_m)
             * R_J_per_kg_K * dt[:, None] / (p * V))
        dlnp = np.diff(np.log(p), axis=1)

    def wall(Tk, k, cp):
        return G[:, k] * np.maximum(Tk, 200.0) ** -0.4 * (Tk - T_w) / cp

    T[:, 0], wall_part[:, 0] = T_evo_K, 0.0
    T0 = T[:, 0]
    cp0 = gas.cp_mixture_J_per_kg_K(T0, y)
    w0 = wall(T0, 0, cp0)
    with np.errstate(invalid="ignore"):
        for k in range(1, p.shape[1]):
            guess = np.maximum(T0 * np.exp(R_J_per_kg_K / cp0 * dlnp[:, k - 1] - w0), 250.0)
            cp1 = gas.cp_mixture_J_per_kg_K(guess, y)
            w1 = wall(guess, k, cp1)
            loss = 0.5 * (w0 + w1)
            T0 = np.maximum(T0 * np.exp(0.5 * R_J_per_kg_K * (1.0 / cp0 + 1.0 / cp1) * dlnp[:, k - 1] - loss), 250.0)
            T[:, k], wall_part[:, k] = T0, wall_part[:, k - 1] - loss
            cp0, w0 = cp1, w1
    return T, wall_part


def outflow_mean_K(p_Pa, V_m3, T_K, R_J_per_kg_K: float):
    """The mass-averaged temperature of the gas that leaves the cylinder over the bins, K: sum of T dm over sum of
    dm, dm the fall of m = p V / (R T) from one bin to the next (a rise, gas pushed back by the port's pulsation,
    counts nothing). NaN for a cycle without outflow."""
    m = np.asarray(p_Pa, dtype=float) * np.asarray(V_m3, dtype=float) / (R_J_per_kg_K * np.asarray(T_K, dtype=float))
    dm = np.clip(-np.diff(m, axis=-1), 0.0, None)
    T_mid = 0.5 * (T_K[..., 1:] + T_K[..., :-1])
    ok = np.isfinite(dm) & np.isfinite(T_mid)
    num = np.where(ok, dm * T_mid, 0.0).sum(axis=-1)
    den = np.where(ok, dm, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0.0, num / den, np.nan)
