"""The in-cylinder temperature curves drawn for a kept block (Rerun and the report alike)."""

from __future__ import annotations

import numpy as np

from resotherm.stages.physics.geometry import EngineGeometry
from resotherm.stages.physics.resonance import gas_law_temperature_K, polytropic_temperature_K

FIT_SHOWN_DEG = (100.0, 300.0)  # the eq. 3 polytrope, drawn over the default fit and exhaust windows


def block_temperatures(theta_deg, p_pegged_bar, mass_kg, k1, k2, R_J_per_kg_K, engine: EngineGeometry):
    """Per block row: T = pV/(mR) while the valves are closed (IVC to EVO of ``engine``; eq. 2 with the R the
    temperature stage used) and the eq. 3 fit k1 p^((k2-1)/k2) over 100-300 deg. Pressures in bar, mass in kg.
    Returns (theta_closed, T_gas (rows, n), theta_fit, T_fit (rows, m)), K."""
    p = np.atleast_2d(np.asarray(p_pegged_bar, dtype=float)) * 1e5
    closed = (theta_deg >= engine.ivc_deg) & (theta_deg <= engine.evo_deg)
    late = (theta_deg >= FIT_SHOWN_DEG[0]) & (theta_deg <= FIT_SHOWN_DEG[1])
    col = lambda v: np.asarray(v, dtype=float).reshape(-1, 1)  # noqa: E731
    with np.errstate(invalid="ignore", divide="ignore"):
        T_gas = gas_law_temperature_K(p[:, closed], engine.volume_m3(theta_deg[closed])[None, :], col(mass_kg),
                                      col(R_J_per_kg_K))
        T_fit = polytropic_temperature_K(np.clip(p[:, late], 1.0, None), col(k1), col(k2))
    return theta_deg[closed], T_gas, theta_deg[late], T_fit
