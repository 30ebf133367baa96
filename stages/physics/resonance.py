"""Closed forms of the first paper's in-cylinder temperature chain (SI units).

Draper's equation for the acoustic modes of a cylindrical chamber, its inversion to the
trapped mass (eq. 1), the gas law (eq. 2) and the polytropic expansion (eq. 3) of
"In-cylinder pressure based model for exhaust temperature estimation in internal
combustion engines" (``../shared/papers/exhaust-temperature-from-pressure-resonance.txt``).
"""

from __future__ import annotations

import numpy as np
from scipy.special import jnp_zeros

# Bessel constants k_b of the transverse modes (m, n) of a cylinder: zeros of J_m'.
# (1,0): first circumferential mode, the one a diesel combustion excites most.
BESSEL_10 = float(jnp_zeros(1, 1)[0])  # 1.8412
BESSEL_20 = float(jnp_zeros(2, 1)[0])  # 3.0542
BESSEL_01 = float(jnp_zeros(0, 1)[0])  # 3.8317 (first radial mode)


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
