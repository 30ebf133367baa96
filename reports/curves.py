"""The in-cylinder temperature curves drawn for a kept block (Rerun and the report alike)."""

from __future__ import annotations

import numpy as np

from stages.physics.gas import R_MIXTURE_PAPER_J_PER_KG_K
from stages.physics.resonance import gas_law_temperature_K, polytropic_temperature_K

CLOSED_DEG = (-150.0, 150.0)  # valves closed: eq. 2 holds with the trapped mass
FIT_SHOWN_DEG = (100.0, 300.0)  # the eq. 3 polytrope, over its fit window and the exhaust window


def block_temperatures(theta_deg, p_pegged_bar, mass_kg, k1, k2, volume_m3):
    """Per block row: T = pV/(mR) over the closed part (eq. 2, R of the paper) and the eq. 3 fit k1 p^((k2-1)/k2)
    over 100-300 deg. Returns (theta_closed, T_gas (rows, n), theta_fit, T_fit (rows, m)), K."""
    p = np.atleast_2d(np.asarray(p_pegged_bar, dtype=float)) * 1e5
    closed = (theta_deg >= CLOSED_DEG[0]) & (theta_deg <= CLOSED_DEG[1])
    late = (theta_deg >= FIT_SHOWN_DEG[0]) & (theta_deg <= FIT_SHOWN_DEG[1])
    col = lambda v: np.asarray(v, dtype=float).reshape(-1, 1)  # noqa: E731
    with np.errstate(invalid="ignore", divide="ignore"):
        T_gas = gas_law_temperature_K(p[:, closed], volume_m3(theta_deg[closed])[None, :], col(mass_kg), R_MIXTURE_PAPER_J_PER_KG_K)
        T_fit = polytropic_temperature_K(np.clip(p[:, late], 1.0, None), col(k1), col(k2))
    return theta_deg[closed], T_gas, theta_deg[late], T_fit
