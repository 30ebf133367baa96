"""Closed forms of the first paper's in-cylinder temperature chain (SI units).

Draper's equation for the acoustic modes of a cylindrical chamber, its inversion to the
trapped mass (eq. 1), the gas law (eq. 2) and the polytropic expansion (eq. 3) of
"In-cylinder pressure based model for exhaust temperature estimation in internal
combustion engines" (the first paper; ``docs/method.md``).
"""

from __future__ import annotations

import numpy as np

# Bessel constants k_b of the transverse modes (m, n) of a cylinder: the first zeros of J_m', as
# scipy.special.jnp_zeros(m, 1) gives them to the last bit (tests/test_physics.py holds them to it). Literals, so
# that the run's own process does not import scipy.special (0.2-0.3 s) before it can start reading.
# (1,0): first circumferential mode, the one a diesel combustion excites most.
BESSEL_10 = 1.8411837813406595
BESSEL_20 = 3.0542369282271404
BESSEL_01 = 3.8317059702075125  # the first radial mode


def draper_frequency_Hz(T_K, gamma, R_J_per_kg_K, bore_m, k_b=BESSEL_10):
    """Resonant frequency of a transverse mode, Hz: f = k_b sqrt(gamma R T) / (pi D) (Draper)."""
    c = np.sqrt(np.asarray(gamma) * np.asarray(R_J_per_kg_K) * np.asarray(T_K))
    return np.asarray(k_b) * c / (np.pi * bore_m)


def trapped_mass_draper_kg(p_Pa, V_m3, f_Hz, gamma, bore_m, k_b=BESSEL_10):
    """Trapped mass from the resonant frequency, kg (eq. 1).

    m = gamma p V k_b^2 / (f_res pi D)^2: Draper's equation with c^2 = gamma p V / m.
    """
    p = np.asarray(p_Pa, dtype=float)
    return np.asarray(gamma) * p * np.asarray(V_m3) * np.asarray(k_b) ** 2 / (np.asarray(f_Hz) * np.pi * bore_m) ** 2


def gas_law_temperature_K(p_Pa, V_m3, mass_kg, R_J_per_kg_K=286.0):
    """In-cylinder temperature from the perfect gas law, K (eq. 2): T = p V / (m R)."""
    return np.asarray(p_Pa) * np.asarray(V_m3) / (np.asarray(mass_kg) * np.asarray(R_J_per_kg_K))


def polytropic_temperature_K(p_Pa, k1, k2):
    """Polytropic expansion temperature, K (eq. 3): T = k1 p^((k2 - 1) / k2), p in Pa."""
    k2 = np.asarray(k2, dtype=float)
    return np.asarray(k1) * np.asarray(p_Pa, dtype=float) ** ((k2 - 1.0) / k2)


BESSEL_30 = 4.201188941210528
# The chamber modes a line may be read as, by name ("m,n"), with their roots.
MODE_ROOTS = {"1,0": BESSEL_10, "2,0": BESSEL_20, "0,1": BESSEL_01, "3,0": BESSEL_30}


def sound_speed_m_s(T_K, gamma, R_J_per_kg_K):
    """Speed of sound of a perfect gas, m/s: c = sqrt(gamma R T)."""
    return np.sqrt(np.asarray(gamma) * np.asarray(R_J_per_kg_K) * np.asarray(T_K))


def admissible_band_Hz(bore_m: float, k_b_range, T_range_K, gamma_range, R_J_per_kg_K: float, root: float = BESSEL_10):
    """Where a chamber mode of root ``root`` can lie, Hz: Draper (f = k_b c / (pi D)) at the lowest effective
    k_b (``k_b_range`` is given for the (1,0) mode and scales with the root: a bowl shifts every mode alike) and the
    coolest admissible gas (with the largest gamma), up to the highest k_b and the hottest gas (smallest gamma)."""
    scale = root / BESSEL_10
    lo = k_b_range[0] * scale * sound_speed_m_s(T_range_K[0], gamma_range[1], R_J_per_kg_K) / (np.pi * bore_m)
    hi = k_b_range[1] * scale * sound_speed_m_s(T_range_K[1], gamma_range[0], R_J_per_kg_K) / (np.pi * bore_m)
    return float(lo), float(hi)
