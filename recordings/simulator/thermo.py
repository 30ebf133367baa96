"""The simulator's own gas properties: NASA-7 polynomials of N2, O2, Ar, CO2 and H2O, mixed by a lean combustion.

Written here, not imported from the estimator (``resotherm.stages.physics.gas``, Lapuerta's fits): the judge and
the judged do not share a formula. Species heat capacities are the NASA-7 polynomials of GRI-Mech 3.0
(Smith, Golden, Frenklach et al., http://combustion.berkeley.edu/gri-mech/, thermo30.dat; the same form
as NASA TM-4513, McBride, Gordon and Reno 1993): c_p / R = a1 + a2 T + a3 T^2 + a4 T^3 + a5 T^4, one
set below 1000 K and one above. No dissociation (equilibrium-free): a lean diesel burns its fuel
CH_1.8 (Heywood, Internal Combustion Engine Fundamentals, table D.4) completely to CO2 and H2O, the
rest of the air passing through. Dry air is 20.95 % O2 and 0.93 % Ar by volume, the rest counted as N2.

A mixture is described, as in the cycle model, by its burned fraction Y_b: the mass share of
stoichiometric combustion products, the rest being air. Transport properties of the exhaust
(air-like): Sutherland's laws for viscosity and conductivity (White, Viscous Fluid Flow, 3rd ed.,
table 1-2 and 1-3). SI units: K, J/(kg K), Pa s, W/(m K).
"""

from __future__ import annotations

import numpy as np

R_UNIVERSAL_J_PER_MOL_K = 8.314462618
M_KG_PER_MOL = {"N2": 28.0134e-3, "O2": 31.9988e-3, "AR": 39.948e-3, "CO2": 44.0095e-3, "H2O": 18.01528e-3}
M_C, M_H = 12.0107e-3, 1.00794e-3
FUEL_H_PER_C = 1.8  # CH_1.8, a typical diesel
O2_IN_AIR = 0.2095  # mole fractions of dry air (CO2 and the other traces counted as N2)
AR_IN_AIR = 0.0093
STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8

# NASA-7 coefficients a1..a5 (c_p / R), GRI-Mech 3.0: (below 1000 K, above 1000 K)
_NASA7 = {
    "N2": ((3.298677, 1.4082404e-3, -3.963222e-6, 5.641515e-9, -2.444854e-12),
           (2.92664, 1.4879768e-3, -5.68476e-7, 1.0097038e-10, -6.753351e-15)),
    "O2": ((3.78245636, -2.99673416e-3, 9.84730201e-6, -9.68129509e-9, 3.24372837e-12),
           (3.28253784, 1.48308754e-3, -7.57966669e-7, 2.09470555e-10, -2.16717794e-14)),
    "CO2": ((2.35677352, 8.98459677e-3, -7.12356269e-6, 2.45919022e-9, -1.43699548e-13),
            (3.85746029, 4.41437026e-3, -2.21481404e-6, 5.23490188e-10, -4.72084164e-14)),
    "AR": ((2.5, 0.0, 0.0, 0.0, 0.0), (2.5, 0.0, 0.0, 0.0, 0.0)),
    "H2O": ((4.19864056, -2.03643410e-3, 6.52040211e-6, -5.48797062e-9, 1.77197817e-12),
            (3.03399249, 2.17691804e-3, -1.64072518e-7, -9.70419870e-11, 1.68200992e-14)),
}
T_SWITCH_K = 1000.0


def _air_and_products():
    """Mass fractions of air and of stoichiometric products of CH_1.8, and the stoichiometric air/fuel ratio."""
    x_air = {"N2": 1.0 - O2_IN_AIR - AR_IN_AIR, "O2": O2_IN_AIR, "AR": AR_IN_AIR}
    m_air_per_mol = sum(x * M_KG_PER_MOL[k] for k, x in x_air.items())
    o2_per_c = 1.0 + FUEL_H_PER_C / 4.0  # CH_y + (1 + y/4) O2 -> CO2 + y/2 H2O
    air_mol = o2_per_c / O2_IN_AIR
    m_fuel = M_C + FUEL_H_PER_C * M_H
    af = air_mol * m_air_per_mol / m_fuel
    prod_mol = {"CO2": 1.0, "H2O": FUEL_H_PER_C / 2.0, "N2": air_mol * (1.0 - O2_IN_AIR - AR_IN_AIR), "AR": air_mol * AR_IN_AIR}
    m_prod = sum(n * M_KG_PER_MOL[k] for k, n in prod_mol.items())
    y_air = {k: x * M_KG_PER_MOL[k] / m_air_per_mol for k, x in x_air.items()}
    y_prod = {k: n * M_KG_PER_MOL[k] / m_prod for k, n in prod_mol.items()}
    return y_air, y_prod, af


_Y_AIR, _Y_PRODUCTS, AF_STOICH = _air_and_products()  # AF_STOICH about 14.4 for CH_1.8


def _lumped(y: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """The mixture's c_p polynomial (J/(kg K)) below and above 1000 K, and its gas constant."""
    lo, hi, R = np.zeros(5), np.zeros(5), 0.0
    for k, w in y.items():
        r = R_UNIVERSAL_J_PER_MOL_K / M_KG_PER_MOL[k]
        lo += w * r * np.array(_NASA7[k][0])
        hi += w * r * np.array(_NASA7[k][1])
        R += w * r
    return lo, hi, R


_AIR_LO, _AIR_HI, R_AIR_J_PER_KG_K = _lumped(_Y_AIR)
_PROD_LO, _PROD_HI, R_PRODUCTS_J_PER_KG_K = _lumped(_Y_PRODUCTS)


def _poly(c: np.ndarray, T):
    return c[0] + T * (c[1] + T * (c[2] + T * (c[3] + T * c[4])))


def _cp(lo, hi, T_K):
    T = np.asarray(T_K, dtype=float)
    return np.where(T < T_SWITCH_K, _poly(lo, T), _poly(hi, T))


def cp_air_J_per_kg_K(T_K):
    return _cp(_AIR_LO, _AIR_HI, T_K)


def cp_products_J_per_kg_K(T_K):
    return _cp(_PROD_LO, _PROD_HI, T_K)


def burned_fraction_from_lambda(lambda_):
    """Mass share of stoichiometric products in the gas of a lean burn at air ratio lambda (1 at and below lambda 1)."""
    lam = np.maximum(np.asarray(lambda_, dtype=float), 1.0)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(lam), (1.0 + AF_STOICH) / (1.0 + lam * AF_STOICH), 0.0)


def gas_constant_J_per_kg_K(burned_fraction):
    y = np.asarray(burned_fraction, dtype=float)
    return R_AIR_J_PER_KG_K + (R_PRODUCTS_J_PER_KG_K - R_AIR_J_PER_KG_K) * y


def cp_mixture_J_per_kg_K(T_K, burned_fraction):
    """c_p of air with a mass share Y_b of products, J/(kg K)."""
    T = np.asarray(T_K, dtype=float)
    y = np.asarray(burned_fraction, dtype=float)
    low = T < T_SWITCH_K
    air = np.where(low, _poly(_AIR_LO, T), _poly(_AIR_HI, T))
    prod = np.where(low, _poly(_PROD_LO, T), _poly(_PROD_HI, T))
    return air + (prod - air) * y


def cv_mixture_J_per_kg_K(T_K, burned_fraction):
    return cp_mixture_J_per_kg_K(T_K, burned_fraction) - gas_constant_J_per_kg_K(burned_fraction)


def gamma_mixture(T_K, burned_fraction):
    cp = cp_mixture_J_per_kg_K(T_K, burned_fraction)
    return cp / (cp - gas_constant_J_per_kg_K(burned_fraction))


def viscosity_Pa_s(T_K):
    """Sutherland's law for air: mu = 1.716e-5 (T/273.15)^1.5 (273.15 + 110.4) / (T + 110.4)."""
    T = np.asarray(T_K, dtype=float)
    return 1.716e-5 * (T / 273.15) ** 1.5 * (273.15 + 110.4) / (T + 110.4)


def conductivity_W_per_m_K(T_K):
    """Sutherland's law for air's conductivity: k = 0.0241 (T/273.15)^1.5 (273.15 + 194) / (T + 194)."""
    T = np.asarray(T_K, dtype=float)
    return 0.0241 * (T / 273.15) ** 1.5 * (273.15 + 194.0) / (T + 194.0)
