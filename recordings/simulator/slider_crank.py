"""The simulator's own slider-crank kinematics (SI units, angles in degrees from firing TDC).

Written here, not imported from the estimator (``resotherm.stages.physics.geometry``): the judge and the
judged do not share code, and a test compares the two.

References: Heywood, Internal Combustion Engine Fundamentals, eq. 2.4-2.6.
"""

from __future__ import annotations

import numpy as np


def swept_volume_m3(bore_m: float, stroke_m: float) -> float:
    """Displacement of one cylinder, m^3: V_d = pi/4 D^2 S."""
    return float(np.pi * bore_m * bore_m * stroke_m / 4.0)


def clearance_volume_m3(bore_m: float, stroke_m: float, compression_ratio: float) -> float:
    """Clearance volume, m^3: V_c = V_d / (r_c - 1)."""
    return swept_volume_m3(bore_m, stroke_m) / (compression_ratio - 1.0)


def piston_distance_m(theta_deg, stroke_m: float, conrod_m: float):
    """Piston distance below its TDC position, m: s = l + a - a cos(theta) - sqrt(l^2 - a^2 sin^2(theta)), a = S/2."""
    a = 0.5 * stroke_m
    rad = np.radians(np.asarray(theta_deg, dtype=float))
    return (conrod_m + a) - a * np.cos(rad) - np.sqrt(conrod_m * conrod_m - (a * np.sin(rad)) ** 2)


def cylinder_volume_m3(theta_deg, bore_m: float, stroke_m: float, conrod_m: float, compression_ratio: float):
    """V(theta) = V_c + (pi/4) D^2 s(theta), m^3."""
    piston_area = np.pi * bore_m * bore_m / 4.0
    return clearance_volume_m3(bore_m, stroke_m, compression_ratio) + piston_area * piston_distance_m(theta_deg, stroke_m, conrod_m)


def cylinder_volume_derivative_m3_per_deg(theta_deg, bore_m: float, stroke_m: float, conrod_m: float):
    """dV/dtheta, m^3 per crank degree: (pi/4) D^2 a sin(theta) (1 + a cos(theta) / sqrt(l^2 - a^2 sin^2(theta))) pi/180."""
    a = 0.5 * stroke_m
    rad = np.radians(np.asarray(theta_deg, dtype=float))
    sin = np.sin(rad)
    ds_drad = a * sin + a * a * sin * np.cos(rad) / np.sqrt(conrod_m * conrod_m - (a * sin) ** 2)
    return np.pi * bore_m * bore_m / 4.0 * ds_drad * np.pi / 180.0


def chamber_wall_area_m2(theta_deg, bore_m: float, stroke_m: float, conrod_m: float, compression_ratio: float,
                         head_piston_factor: float = 1.0):
    """Gas-side wall area, m^2: head and piston crown (``head_piston_factor`` times two bore areas, above 1
    for a bowl) plus the liner above the piston, the clearance counted as an equivalent liner height."""
    piston_area = np.pi * bore_m * bore_m / 4.0
    clearance_height = clearance_volume_m3(bore_m, stroke_m, compression_ratio) / piston_area
    liner = np.pi * bore_m * (piston_distance_m(theta_deg, stroke_m, conrod_m) + clearance_height)
    return 2.0 * head_piston_factor * piston_area + liner
