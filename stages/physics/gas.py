"""Gas properties of air / diesel combustion products after Lapuerta et al.

Units: temperature in K, heat capacities and gas constants in J/(kg K).
The correlations are those of the method notes (``docs/method.md``) (Lapuerta, Armas and
Hernandez, Applied Thermal Engineering 19, 1999), which the first paper uses for its
Figure 3.
"""

from __future__ import annotations

import numpy as np

ZERO_CELSIUS_K = 273.15
R_AIR_J_PER_KG_K = 287.0
R_PRODUCTS_J_PER_KG_K = 285.4
R_MIXTURE_PAPER_J_PER_KG_K = 286.0  # the first paper's "R ~ 286 J/kgK" (eq. 2)
F_STOICH = 0.069  # stoichiometric fuel/air mass ratio of diesel (first paper)
AF_STOICH = 1.0 / F_STOICH


def cv_air_J_per_kg_K(T_K):
    """c_v of air, J/(kg K): -10.4199 T^0.5 + 2522.88 - 67227.1 T^-0.5 + 917124.4 T^-1 - 4174853.6 T^-1.5."""
    T = np.asarray(T_K, dtype=float)
    s = np.sqrt(T)
    return -10.4199 * s + 2522.88 - 67227.1 / s + 917124.4 / T - 4174853.6 / (T * s)


def cv_products_J_per_kg_K(T_K):
    """c_v of stoichiometric diesel combustion products, J/(kg K): 641.154 + 0.43045 T - 1.125e-4 T^2 + 8.979e-9 T^3."""
    T = np.asarray(T_K, dtype=float)
    return 641.154 + T * (0.43045 + T * (-1.125e-4 + T * 8.979e-9))


def burned_fraction_from_lambda(lambda_):
    """Mass fraction of stoichiometric products in lean exhaust: Y_b = (1 + AF_st) / (1 + lambda AF_st).

    Clipped to [0, 1]: ``lambda`` = inf gives pure air, ``lambda`` <= 1 pure products.
    """
    lam = np.asarray(lambda_, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = (1.0 + AF_STOICH) / (1.0 + lam * AF_STOICH)
    return np.clip(np.nan_to_num(y, nan=0.0), 0.0, 1.0)


def gas_constant_J_per_kg_K(burned_fraction):
    """R of the air/products mixture, J/(kg K): 285.4 Y_b + 287.0 (1 - Y_b)."""
    y = np.asarray(burned_fraction, dtype=float)
    return R_PRODUCTS_J_PER_KG_K * y + R_AIR_J_PER_KG_K * (1.0 - y)


def cv_mixture_J_per_kg_K(T_K, burned_fraction):
    """c_v of the mixture by mass fractions, J/(kg K)."""
    y = np.asarray(burned_fraction, dtype=float)
    return y * cv_products_J_per_kg_K(T_K) + (1.0 - y) * cv_air_J_per_kg_K(T_K)


def cp_mixture_J_per_kg_K(T_K, burned_fraction):
    """c_p of the mixture, J/(kg K): each component's c_v + its R, mixed by mass fractions."""
    y = np.asarray(burned_fraction, dtype=float)
    cp_air = cv_air_J_per_kg_K(T_K) + R_AIR_J_PER_KG_K
    cp_products = cv_products_J_per_kg_K(T_K) + R_PRODUCTS_J_PER_KG_K
    return y * cp_products + (1.0 - y) * cp_air


def cp_J_per_kg_K(T_K, lambda_):
    """c_p(T, lambda) of lean diesel exhaust, J/(kg K) (the paper's Figure 3)."""
    return cp_mixture_J_per_kg_K(T_K, burned_fraction_from_lambda(lambda_))


def gamma_mixture(T_K, burned_fraction):
    """Ratio of specific heats c_p / c_v of the mixture (dimensionless)."""
    cv = cv_mixture_J_per_kg_K(T_K, burned_fraction)
    return (cv + gas_constant_J_per_kg_K(burned_fraction)) / cv


def gamma_from_lambda(T_K, lambda_):
    """gamma(T, lambda) of lean diesel exhaust gas."""
    return gamma_mixture(T_K, burned_fraction_from_lambda(lambda_))
