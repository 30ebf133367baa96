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

SI units: Pa, m^3, m^2, K, s.
"""

from __future__ import annotations

import numpy as np

from . import gas

HOHENBERG = 130.0  # W/(m^2 K) with V in m^3, p in bar, T in K, S_p in m/s


def hohenberg_h_W_per_m2_K(p_Pa, T_K, V_m3, mean_piston_speed_m_s):
    """Hohenberg's in-cylinder heat-transfer coefficient, W/(m^2 K)."""
    return (HOHENBERG * np.asarray(V_m3, dtype=float) ** -0.06 * (np.asarray(p_Pa, dtype=float) * 1e-5) ** 0.8
            * np.maximum(np.asarray(T_K, dtype=float), 200.0) ** -0.4 * (np.asarray(mean_piston_speed_m_s, dtype=float) + 1.4) ** 0.8)


def wall_area_m2(V_m3, bore_m: float):
    """The chamber's wetted area at the volume V: head and piston crown (pi B^2 / 4 each) and the liner the gas
    sees (4 V / B over the whole height: clearance included), m^2."""
    return 0.5 * np.pi * bore_m**2 + 4.0 * np.asarray(V_m3, dtype=float) / bore_m


def exhaust_stroke_K(p_Pa, V_m3, T_evo_K, lambda_, speed_rpm, bin_deg: float, bore_m: float, stroke_m: float,
                     T_wall_K: float, R_J_per_kg_K: float, h_scale: float = 1.0):
    """The temperature of the gas in the cylinder over the bins after EVO, K (cycles along the first axis).

    ``p_Pa``, ``V_m3``: (cycles, bins) from EVO on, ``bin_deg`` apart; ``T_evo_K``, ``lambda_``, ``speed_rpm``: per
    cycle. Integrated bin to bin with Heun's method (the heat loss at both ends of the step); a bin without a
    pressure (NaN) stops the cycle's integration there (NaN after it). ``h_scale`` multiplies Hohenberg's h."""
    p = np.asarray(p_Pa, dtype=float)
    V = np.broadcast_to(np.asarray(V_m3, dtype=float), p.shape)
    lam = np.asarray(lambda_, dtype=float)
    n = np.asarray(speed_rpm, dtype=float)
    S_p = 2.0 * stroke_m * n / 60.0
    dt = bin_deg / (6.0 * np.maximum(n, 1.0))  # s per bin
    T = np.full(p.shape, np.nan)
    if p.shape[1] == 0:
        return T
    T[:, 0] = T_evo_K

    def rate(Tk, pk, Vk):
        """d ln T per bin from the wall, without the pressure's part."""
        cp = gas.cp_J_per_kg_K(Tk, lam)
        h = h_scale * hohenberg_h_W_per_m2_K(pk, Tk, Vk, S_p)
        return h * wall_area_m2(Vk, bore_m) * (Tk - T_wall_K) * R_J_per_kg_K * dt / (pk * Vk * cp)

    for k in range(1, p.shape[1]):
        T0, p0, p1 = T[:, k - 1], p[:, k - 1], p[:, k]
        dlnp = np.log(p1 / p0)
        with np.errstate(invalid="ignore"):
            guess = T0 * np.exp(R_J_per_kg_K / gas.cp_J_per_kg_K(T0, lam) * dlnp - rate(T0, p0, V[:, k - 1]))
            guess = np.maximum(guess, 250.0)
            step = (0.5 * (R_J_per_kg_K / gas.cp_J_per_kg_K(T0, lam) + R_J_per_kg_K / gas.cp_J_per_kg_K(guess, lam)) * dlnp
                    - 0.5 * (rate(T0, p0, V[:, k - 1]) + rate(guess, p1, V[:, k])))
            T[:, k] = np.maximum(T0 * np.exp(step), 250.0)
    return T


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
