"""Slider-crank kinematics of a reciprocating engine (SI units, angles in degrees)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def swept_volume_m3(bore_m: float, stroke_m: float) -> float:
    """Displacement of one cylinder, m^3: pi/4 * D^2 * S."""
    return np.pi / 4.0 * bore_m**2 * stroke_m


def clearance_volume_m3(bore_m: float, stroke_m: float, compression_ratio: float) -> float:
    """Clearance volume, m^3: V_d / (CR - 1), so that (V_c + V_d) / V_c = CR."""
    return swept_volume_m3(bore_m, stroke_m) / (compression_ratio - 1.0)


def piston_distance_m(theta_deg, stroke_m: float, conrod_m: float):
    """Distance of the piston below its top dead centre position, m.

    ``theta_deg`` is the crank angle from firing TDC (0 = TDC, +-180 = BDC).
    x = l + a - (a cos(theta) + sqrt(l^2 - a^2 sin^2(theta))), a = S/2 (Heywood eq. 2.5).
    """
    a = 0.5 * stroke_m
    theta = np.deg2rad(np.asarray(theta_deg, dtype=float))
    return conrod_m + a - (a * np.cos(theta) + np.sqrt(conrod_m**2 - (a * np.sin(theta)) ** 2))


def cylinder_volume_m3(theta_deg, bore_m: float, stroke_m: float, conrod_m: float, compression_ratio: float):
    """In-cylinder volume V(theta), m^3 (Heywood eq. 2.4): V_c + pi/4 D^2 x(theta)."""
    vc = clearance_volume_m3(bore_m, stroke_m, compression_ratio)
    return vc + np.pi / 4.0 * bore_m**2 * piston_distance_m(theta_deg, stroke_m, conrod_m)


def cylinder_volume_derivative_m3_per_deg(theta_deg, bore_m: float, stroke_m: float, conrod_m: float):
    """dV/dtheta, m^3 per crank degree (analytic derivative of :func:`cylinder_volume_m3`)."""
    a = 0.5 * stroke_m
    theta = np.deg2rad(np.asarray(theta_deg, dtype=float))
    s = np.sin(theta)
    dx_drad = a * s * (1.0 + a * np.cos(theta) / np.sqrt(conrod_m**2 - (a * s) ** 2))
    return np.pi / 4.0 * bore_m**2 * dx_drad * (np.pi / 180.0)


def chamber_wall_area_m2(theta_deg, bore_m: float, stroke_m: float, conrod_m: float, compression_ratio: float,
                         head_piston_factor: float = 1.0):
    """Gas-side wall area, m^2: head + piston crown (``head_piston_factor`` times two bore
    areas, >1 for a bowl) plus the liner exposed above the piston."""
    vc = clearance_volume_m3(bore_m, stroke_m, compression_ratio)
    area_bore = np.pi / 4.0 * bore_m**2
    liner_clearance = vc / area_bore  # equivalent clearance height
    x = piston_distance_m(theta_deg, stroke_m, conrod_m)
    return 2.0 * head_piston_factor * area_bore + np.pi * bore_m * (x + liner_clearance)


@dataclass(frozen=True)
class EngineGeometry:
    """The ``engine`` metadata record of a recording, in SI units."""

    cylinders: int
    bore_m: float
    stroke_m: float
    conrod_m: float
    compression_ratio: float
    firing_order: tuple[int, ...]
    evo_deg: float
    ivc_deg: float
    evc_deg: float | None = None  # optional since contract 1.1: after the gas-exchange TDC (360), e.g. 370
    ivo_deg: float | None = None  # e.g. 350

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> "EngineGeometry":
        """Parse the contract's ``engine`` record (all values are strings); ``ValueError`` names the key."""
        def number(key: str) -> float:
            try:
                value = float(meta[key])
            except KeyError:
                raise ValueError(f"the 'engine' metadata has no {key!r}") from None
            except ValueError:
                raise ValueError(f"the 'engine' metadata {key!r} = {meta[key]!r} is not a number") from None
            if not np.isfinite(value):
                raise ValueError(f"the 'engine' metadata {key!r} is not finite")
            return value

        try:
            order = tuple(int(c) for c in meta.get("firing_order", "").split("-"))
        except ValueError:
            given = meta.get("firing_order")
            raise ValueError("the 'engine' metadata has no 'firing_order'" if given in (None, "") else
                             f"the 'engine' metadata 'firing_order' '{given}' is not like 1-3-4-2") from None
        optional = {key: number(key) if meta.get(key, "").strip() else None for key in ("evc_deg", "ivo_deg")}
        geo = cls(int(number("cylinders")), number("bore_mm") * 1e-3, number("stroke_mm") * 1e-3,
                  number("conrod_mm") * 1e-3, number("compression_ratio"), order, number("evo_deg"), number("ivc_deg"),
                  **optional)
        if not (geo.bore_m > 0 and geo.stroke_m > 0 and geo.conrod_m > geo.stroke_m / 2 and geo.compression_ratio > 1):
            raise ValueError("the 'engine' metadata describes no possible slider-crank (bore, stroke, conrod, CR)")
        return geo

    @property
    def swept_volume_m3(self) -> float:
        return swept_volume_m3(self.bore_m, self.stroke_m)

    def volume_m3(self, theta_deg):
        return cylinder_volume_m3(theta_deg, self.bore_m, self.stroke_m, self.conrod_m, self.compression_ratio)
