"""The exhaust probe between the gas and what it reads: the film, radiation, conduction along the sheath, the lag.

The first paper's eq. 13 sees the turbine-inlet thermocouple as a first-order lag of the gas with a constant
time constant; calibrated against that reading, a model reports what the probe reads, installation error
included. This module puts the probe's own physics between the gas and the reading, so that the thermal model
can be identified against the thermocouple and still report the gas. SI units throughout: K, m, kg/s,
W/(m^2 K), W/(m K), J/(m^3 K), s.

A sheathed (mineral-insulated) thermocouple of diameter d stands a length L (its immersion) into a duct of bore
D, across the flow:

- **the film**: h = Nu k_g / d with Hilpert's cross-flow correlation Nu = C Re_d^m Pr^(1/3) (C and m by Reynolds
  range, Incropera and DeWitt, *Fundamentals of Heat and Mass Transfer*, table 7.2), Re_d = G d / mu at the
  duct's mean mass flux G = m_dot / (pi D^2 / 4); times ``h_scale``, which the calibration identifies (the
  pulsating, turbulent exhaust and the velocity at the tip against the mean raise it over a steady uniform
  flow's); gas viscosity and conductivity as power laws of T fitted to air tables (:func:`viscosity_Pa_s`);
- **conduction along the sheath** to its root: a pin fin of length L with an active tip (length corrected by
  d / 4), so that the tip, without radiation, sits at T_g - (T_g - T_root) / cosh(m L_c), m = sqrt(4 h / (k_s d));
- **the root**: the mounting boss stands out of the pipe wall into the cell and runs below the wall,
  T_root = T_wall - b (T_wall - T_amb), b identified (its prior from the boss's length, :func:`prior`);
- **radiation** between the sheath (emissivity eps, identified) and the pipe wall that surrounds it:
  h (T_seen - T) = eps sigma (T^4 - T_wall^4) at steady state (the wall is large against the sheath);
- **the lag**: the tip's heat capacity per area, f_j rho c d / 4 (``capacity_factor`` f_j: an exposed junction
  is lighter than a solid sheath, an insulated one heavier), over h + 4 eps sigma T^3. The time constant
  follows the flow: h grows as Re^0.47-0.62, so an idle's lag is several times a full load's.

What the probe sheet (recording contract 1.2, metadata ``probes``) states sets the priors tightly (its
tolerances); what it does not (and the emissivity, which it never states) gets a literature prior, and the
calibration identifies every parameter within its prior (:func:`prior`, ``docs/probe.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from .recurrence import linear_recurrence

STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8
PRANDTL = 0.7  # exhaust gas, 500-1200 K

# Hilpert's correlation, Incropera and DeWitt table 7.2: (Re_d upper bound, C, m)
HILPERT = ((4.0, 0.989, 0.330), (40.0, 0.911, 0.385), (4.0e3, 0.683, 0.466), (4.0e4, 0.193, 0.618), (np.inf, 0.027, 0.805))

# Air at 1 atm (Incropera and DeWitt, table A.4) fitted as power laws over 300-1200 K: mu 184.6e-7 Pa s at 300 K and
# 424.4e-7 at 1000 K; k 26.3e-3 W/(m K) at 300 K and 66.7e-3 at 1000 K. Exhaust gas differs from air by a few %.
MU_300_PA_S, MU_EXPONENT = 1.846e-5, np.log(424.4 / 184.6) / np.log(1000.0 / 300.0)
K_300_W_PER_M_K, K_EXPONENT = 0.0263, np.log(66.7 / 26.3) / np.log(1000.0 / 300.0)

# The sheath's effective axial conductivity and the tip's volumetric heat capacity at 600-900 K: a mineral-insulated
# cable is about 55 % sheath and 45 % compacted MgO by section (MgO powder: 2-4 W/(m K), 3.1e6 J/(m^3 K)).
# Sheath metals at 600 degC: Inconel 600 21 W/(m K), AISI 316 21, AISI 310 19 (8.4-8.0e3 kg/m^3, 0.53-0.57 kJ/(kg K)).
SHEATH_K_W_PER_M_K = {"inconel600": 13.0, "ss316": 13.0, "ss310": 12.0}
SHEATH_K_UNKNOWN_W_PER_M_K = 13.0
SHEATH_RHO_C_J_PER_M3_K = 3.9e6  # 0.55 x 8430 x 530 + 0.45 x 3000 x 1050
# Oxidised sheaths at 600-900 K (Incropera table A.12; Touloukian): Inconel 0.65-0.9, stainless 0.55-0.85
EMISSIVITY = {"inconel600": (0.77, 0.08), "ss316": (0.70, 0.09), "ss310": (0.72, 0.09)}  # (mean, standard deviation)
EMISSIVITY_UNKNOWN = (0.72, 0.12)
# The tip's heat capacity against a solid sheath's by junction (a prior, from the manufacturers' response times:
# an exposed junction answers 2-3 x faster than a grounded one, an insulated one 1.3-2 x slower)
CAPACITY = {"exposed": (0.45, 0.35), "grounded": (1.0, 0.2), "insulated": (1.6, 0.3)}  # (median, log standard deviation)
CAPACITY_UNKNOWN = (1.0, 0.55)
# Without a stated bore: the duct sized for 60 m/s at 2 bar and 900 K for the engine's air at rated power
# (3,800 rpm, 2.3 kg/m^3 boosted air, 90 % volumetric efficiency), log standard deviation 0.35
ASSUMED_PIPE = {"velocity_m_s": 60.0, "pressure_Pa": 2.0e5, "temperature_K": 900.0, "speed_rpm": 3800.0,
                "air_density_kg_m3": 2.3, "volumetric_efficiency": 0.9, "log_sd": 0.35}
# The film over Hilpert's steady, uniform flow: free-stream turbulence raises a cylinder's Nusselt by 10-40 %
# (Zukauskas 1972); (median, log standard deviation)
H_SCALE = (1.15, 0.25)
UNKNOWN_SHEATH_M = 3.0e-3  # the usual exhaust probe
UNKNOWN_IMMERSION_M = 0.020
UNKNOWN_BOSS_M = 0.030
BOSS_FIN_PER_M = 25.0  # sqrt(4 h / (k D)) of a 19 mm steel boss, h 50 W/(m^2 K) (convection and radiation), k 16 W/(m K)


@dataclass(frozen=True)
class Probe:
    """One installation's parameters (SI). The first eight have priors (:data:`IDENTIFIED`); the sheath's
    conductivity has none (it and the immersion enter the fin only as m L: ``immersion_m`` is an effective
    immersion)."""

    sheath_m: float = UNKNOWN_SHEATH_M
    immersion_m: float = UNKNOWN_IMMERSION_M
    pipe_id_m: float = 0.05
    emissivity: float = EMISSIVITY_UNKNOWN[0]
    h_scale: float = 1.15
    capacity_factor: float = 1.0
    root_link: float = 0.2  # b: the root sits b (T_wall - T_amb) below the wall
    wall_loss_scale: float = 1.0  # the duct's outer loss at the probe against a bare steel pipe's (lagging, shields, a housing)
    wall_mass_scale: float = 1.0  # the duct wall's heat capacity at the probe against :data:`WALL`'s 6 mm steel pipe's
    sheath_k_W_per_m_K: float = SHEATH_K_UNKNOWN_W_PER_M_K


# the parameters with a prior, in fit coordinates (the calibration identifies those it frees, the rest stay at their
# prior: ``thermal.identify``'s ``probe_free``); their covariance is carried in this order
IDENTIFIED = ("sheath_m", "immersion_m", "pipe_id_m", "emissivity", "h_scale", "capacity_factor", "root_link", "wall_loss_scale",
              "wall_mass_scale")
LINEAR = ("emissivity", "root_link")  # fitted as they are; the others as logarithms
BOUNDS = {"sheath_m": (0.5e-3, 12e-3), "immersion_m": (2e-3, 0.1), "pipe_id_m": (0.015, 0.3), "emissivity": (0.2, 0.98),
          "h_scale": (0.5, 4.0), "capacity_factor": (0.15, 4.0), "root_link": (0.0, 0.9), "wall_loss_scale": (0.05, 10.0),
          "wall_mass_scale": (0.1, 20.0)}


@dataclass(frozen=True)
class Prior:
    """The probe's prior: centres (a :class:`Probe`) and standard deviations (log for the logarithmic parameters),
    with the sheet it came from and what was assumed for what the sheet does not say."""

    centre: Probe
    sd: dict[str, float]
    stated: tuple[str, ...]  # the sheet's keys that set it
    assumed: tuple[str, ...]  # the parameters taken from the literature or the engine instead

    @property
    def sheet(self) -> bool:
        return bool(self.stated)


def viscosity_Pa_s(T_K):
    """Dynamic viscosity of exhaust gas (air's), Pa s: 18.46e-6 (T / 300 K)^0.69."""
    return MU_300_PA_S * (np.asarray(T_K, dtype=float) / 300.0) ** MU_EXPONENT


def conductivity_W_per_m_K(T_K):
    """Thermal conductivity of exhaust gas (air's), W/(m K): 26.3e-3 (T / 300 K)^0.77."""
    return K_300_W_PER_M_K * (np.asarray(T_K, dtype=float) / 300.0) ** K_EXPONENT


def film_h_W_per_m2_K(mdot_kg_s, T_gas_K, p: Probe):
    """The sheath's convective coefficient in the duct's cross flow (Hilpert, times ``h_scale``), W/(m^2 K).

    Properties at the gas temperature (the film's lies within a few % of it for a probe near the gas)."""
    T = np.maximum(np.asarray(T_gas_K, dtype=float), 250.0)
    G = np.maximum(np.asarray(mdot_kg_s, dtype=float), 1e-5) / (0.25 * np.pi * p.pipe_id_m**2)
    Re = G * p.sheath_m / viscosity_Pa_s(T)
    C, m = np.full(Re.shape, HILPERT[-1][1]), np.full(Re.shape, HILPERT[-1][2])
    for upper, c_i, m_i in reversed(HILPERT[:-1]):
        below = Re < upper
        C, m = np.where(below, c_i, C), np.where(below, m_i, m)
    Nu = C * Re**m * PRANDTL ** (1.0 / 3.0)
    return p.h_scale * Nu * conductivity_W_per_m_K(T) / p.sheath_m


# The duct's wall at the probe: gas-side Dittus-Boelter (heating the wall, n = 0.3) times 2 for the pulsating exhaust
# (Caton and Heywood 1981: 1.5-3 x the steady coefficient), the cell side natural convection 8 W/(m^2 K) and
# radiation of oxidised steel (emissivity 0.8), a 6 mm steel wall (7850 kg/m^3, 500 J/(kg K))
WALL = {"pulsation": 1.5, "outer_h_W_per_m2_K": 8.0, "emissivity": 0.8, "capacity_J_per_m2_K": 7850.0 * 500.0 * 0.006}
# No sheet states the wall the probe stands in: a 3 mm fabricated runner, a 6-8 mm cast manifold, or the flange of a
# turbine housing, whose iron warms over many minutes after a cold start: its heat capacity against the 6 mm pipe's,
# log standard deviation 0.7 (a factor of 2 either side at one sd). It sets how fast the wall, and the sheath's
# radiation and root with it, follow a warm-up; at a steady point it does not matter.
WALL_MASS_LOG_SD = 0.7


def duct_h_W_per_m2_K(mdot_kg_s, T_gas_K, p: Probe):
    """The gas-side coefficient of the duct at the probe, W/(m^2 K): Dittus-Boelter times :data:`WALL`'s pulsation."""
    T = np.maximum(np.asarray(T_gas_K, dtype=float), 250.0)
    Re = 4.0 * np.maximum(np.asarray(mdot_kg_s, dtype=float), 1e-5) / (np.pi * p.pipe_id_m * viscosity_Pa_s(T))
    Nu = np.maximum(0.023 * Re**0.8 * PRANDTL**0.3, 3.66)
    return WALL["pulsation"] * Nu * conductivity_W_per_m_K(T) / p.pipe_id_m


def duct_wall_K(T_gas_K, T_amb_K, mdot_kg_s, dt_s: float, p: Probe, T0_K=None):
    """The duct's wall at the probe over a uniform grid, K: heated by the gas, losing to the cell by convection and
    radiation (times ``wall_loss_scale``), with the heat capacity of :data:`WALL`'s steel (times ``wall_mass_scale``);
    exact for coefficients
    held over a step, the radiation linearised at the steady wall of each step. ``T0_K``: the wall
    before the first step (None: the first step's steady wall)."""
    T_g = np.asarray(T_gas_K, dtype=float)
    T_a = np.broadcast_to(np.asarray(T_amb_K, dtype=float), T_g.shape)
    h_i = duct_h_W_per_m2_K(mdot_kg_s, T_g, p)
    es = WALL["emissivity"] * STEFAN_BOLTZMANN_W_PER_M2_K4
    s = p.wall_loss_scale
    T_w = 0.5 * (T_g + T_a)
    for _ in range(6):  # the steady wall by Newton's method: h_i (T_g - T) = s (h_c (T - T_a) + eps sigma (T^4 - T_a^4))
        f = h_i * (T_g - T_w) - s * (WALL["outer_h_W_per_m2_K"] * (T_w - T_a) + es * (T_w**4 - T_a**4))
        T_w = T_w + f / (h_i + s * (WALL["outer_h_W_per_m2_K"] + 4.0 * es * T_w**3))
    h_o = s * (WALL["outer_h_W_per_m2_K"] + es * (T_w**2 + T_a**2) * (T_w + T_a))
    if T_g.size == 0:
        return T_w
    a = np.exp(-dt_s * (h_i + h_o) / (WALL["capacity_J_per_m2_K"] * p.wall_mass_scale))
    x0 = float(T_w[0]) if T0_K is None else float(T0_K)
    return linear_recurrence(a, (1.0 - a) * T_w, x0=x0)


def root_K(T_wall_K, T_amb_K, p: Probe):
    """The sheath's root at the boss, K: T_wall - b (T_wall - T_amb)."""
    T_wall_K = np.asarray(T_wall_K, dtype=float)
    return T_wall_K - p.root_link * (T_wall_K - np.asarray(T_amb_K, dtype=float))


def steady_reading_K(T_gas_K, T_wall_K, T_amb_K, mdot_kg_s, p: Probe, iterations: int = 4):
    """What the tip reads at steady state, K, and its coefficients: (T_tip, h, h_rad).

    The fin (conduction to the root) gives what the tip would see without radiation, T_seen; the tip's balance
    h (T_seen - T) = eps sigma (T^4 - T_wall^4) is solved by Newton's method from T_seen (4 steps: below 1e-6 K)."""
    T_g, T_w = np.asarray(T_gas_K, dtype=float), np.asarray(T_wall_K, dtype=float)
    h = film_h_W_per_m2_K(mdot_kg_s, T_g, p)
    m = np.sqrt(4.0 * h / (p.sheath_k_W_per_m_K * p.sheath_m))
    L_c = p.immersion_m + p.sheath_m / 4.0
    seen = T_g - (T_g - root_K(T_w, T_amb_K, p)) / np.cosh(np.minimum(m * L_c, 50.0))
    es = p.emissivity * STEFAN_BOLTZMANN_W_PER_M2_K4
    T = seen.copy()
    for _ in range(iterations):
        f = h * (seen - T) - es * (T**4 - T_w**4)
        T = T + f / (h + 4.0 * es * T**3)
    return T, h, 4.0 * es * T**3


def time_constant_s(h_W_per_m2_K, h_rad_W_per_m2_K, p: Probe):
    """The tip's time constant f_j rho c d / (4 (h + h_rad)), s."""
    return p.capacity_factor * SHEATH_RHO_C_J_PER_M3_K * p.sheath_m / (4.0 * (h_W_per_m2_K + h_rad_W_per_m2_K))


def reading_K(T_gas_K, T_amb_K, mdot_kg_s, dt_s: float, p: Probe, T0_K=None, T_wall_K=None, T_wall0_K=None) -> dict[str, np.ndarray]:
    """The probe's reading over a uniform grid: the steady reading (:func:`steady_reading_K`) through the tip's
    first-order lag, its time constant at each step's flow (exact for inputs held over a step).

    The wall it radiates to and whose boss holds its root is the duct's at the probe, :func:`duct_wall_K`
    (from ``T_wall0_K``; None: its first steady value), unless ``T_wall_K`` gives it. Returns ``t_probe_K`` (the
    reading), ``steady_K`` (its steady value), ``tau_s`` and ``t_wall_K``; ``T0_K`` the reading before the first
    step (None: the first step's steady reading)."""
    T_w = duct_wall_K(T_gas_K, T_amb_K, mdot_kg_s, dt_s, p, T_wall0_K) if T_wall_K is None else np.asarray(T_wall_K, dtype=float)
    steady, h, h_rad = steady_reading_K(T_gas_K, T_w, T_amb_K, mdot_kg_s, p)
    tau = time_constant_s(h, h_rad, p)
    if steady.size == 0:
        return {"t_probe_K": steady, "steady_K": steady, "tau_s": tau, "t_wall_K": T_w}
    a = np.exp(-dt_s / tau)
    x0 = float(steady[0]) if T0_K is None else float(T0_K)
    return {"t_probe_K": linear_recurrence(a, (1.0 - a) * steady, x0=x0), "steady_K": steady, "tau_s": tau, "t_wall_K": T_w}


def gas_for_reading_K(T_read_K, T_wall_K, T_amb_K, mdot_kg_s, p: Probe, iterations: int = 3):
    """The gas temperature whose steady reading is ``T_read_K``, K (the sensitivity of the reading to the gas is
    close to 1: a secant on :func:`steady_reading_K` converges in three steps)."""
    T_read = np.asarray(T_read_K, dtype=float)
    T = T_read.copy()
    for _ in range(iterations):
        r0 = steady_reading_K(T, T_wall_K, T_amb_K, mdot_kg_s, p)[0]
        r1 = steady_reading_K(T + 1.0, T_wall_K, T_amb_K, mdot_kg_s, p)[0]
        T = T + (T_read - r0) / np.clip(r1 - r0, 0.2, 1.5)
    return T


def to_vector(p: Probe) -> np.ndarray:
    """The identified parameters in fit coordinates (logarithms, except :data:`LINEAR`)."""
    return np.array([getattr(p, k) if k in LINEAR else np.log(getattr(p, k)) for k in IDENTIFIED])


def from_vector(x, base: Probe) -> Probe:
    return replace(base, **{k: float(v if k in LINEAR else np.exp(v)) for k, v in zip(IDENTIFIED, x)})


def fit_bounds() -> tuple[np.ndarray, np.ndarray]:
    f = lambda k, v: v if k in LINEAR else np.log(v)  # noqa: E731
    return (np.array([f(k, BOUNDS[k][0]) for k in IDENTIFIED]), np.array([f(k, BOUNDS[k][1]) for k in IDENTIFIED]))


def assumed_pipe_id_m(displacement_m3: float) -> float:
    """The duct's bore where the sheet does not state it: sized for :data:`ASSUMED_PIPE`'s velocity at the engine's
    rated air flow (a rule of exhaust design, not a measurement), m."""
    a = ASSUMED_PIPE
    mdot = displacement_m3 * a["air_density_kg_m3"] * a["volumetric_efficiency"] * a["speed_rpm"] / 120.0
    rho = a["pressure_Pa"] / (287.0 * a["temperature_K"])
    return float(np.sqrt(4.0 * mdot / (rho * a["velocity_m_s"] * np.pi)))


def _number(sheet: dict, key: str) -> float | None:
    v = sheet.get(key)
    return None if v is None else float(v)


def prior(sheet: dict | None, displacement_m3: float) -> Prior:
    """The probe's prior from the turbine-inlet keys of a probe sheet (contract 1.2; parsed values, SI where the
    key says mm: see ``resotherm.ingest.contract.probe_sheet``), None when the recording has none.

    Stated: the sheath within 3 % (log sd), the immersion within 2 mm or 10 % (installation), the bore within 3 %;
    the immersion's sd also carries the sheath conductivity's 25 % (m L ~ k^-1/2). Not stated: the sheath 3 mm
    (log sd 0.45), the immersion 20 mm (0.5), the bore from the engine (:func:`assumed_pipe_id_m`, 0.35), the boss
    30 mm. Never stated: the emissivity (by sheath material, :data:`EMISSIVITY`), the film's scale (:data:`H_SCALE`),
    the capacity by junction (:data:`CAPACITY`), the duct's outer loss scale (1, log sd 0.7) and wall mass
    (1, :data:`WALL_MASS_LOG_SD`), the root link from
    the boss as a fin, b = 1 - 1 / cosh(25 /m L_boss) with sd 0.5 b + 0.05 (+ 0.1 without a stated boss)."""
    s = {} if sheet is None else {k.removeprefix("turbine_inlet_"): v for k, v in sheet.items() if k.startswith("turbine_inlet_")}
    stated, assumed = [], []

    def pick(key, value, sd, fallback, fallback_sd, name):
        if value is not None:
            stated.append(key)
            return value, sd
        assumed.append(name)
        return fallback, fallback_sd

    d, d_sd = pick("sheath_mm", _number(s, "sheath_mm"), 0.03, UNKNOWN_SHEATH_M * 1e3, 0.45, "sheath_m")
    L_mm = _number(s, "immersion_mm")
    L, L_sd = pick("immersion_mm", L_mm, np.hypot(max(2.0 / L_mm, 0.10), 0.125) if L_mm else 0.0, UNKNOWN_IMMERSION_M * 1e3,
                   0.5, "immersion_m")
    D, D_sd = pick("pipe_id_mm", _number(s, "pipe_id_mm"), 0.03, assumed_pipe_id_m(displacement_m3) * 1e3,
                   ASSUMED_PIPE["log_sd"], "pipe_id_m")
    boss_mm, _ = pick("boss_length_mm", _number(s, "boss_length_mm"), 0.0, UNKNOWN_BOSS_M * 1e3, 0.0, "root_link")
    material = s.get("sheath_material")
    if material is not None:
        stated.append("sheath_material")
    eps, eps_sd = EMISSIVITY.get(material, EMISSIVITY_UNKNOWN)
    junction = s.get("junction")
    if junction is not None:
        stated.append("junction")
    cap, cap_sd = CAPACITY.get(junction, CAPACITY_UNKNOWN)
    b = float(1.0 - 1.0 / np.cosh(BOSS_FIN_PER_M * boss_mm * 1e-3))
    b_sd = 0.5 * b + 0.05 + (0.1 if "root_link" in assumed else 0.0)
    centre = Probe(sheath_m=d * 1e-3, immersion_m=L * 1e-3, pipe_id_m=D * 1e-3, emissivity=eps, h_scale=H_SCALE[0],
                   capacity_factor=cap, root_link=b, sheath_k_W_per_m_K=SHEATH_K_W_PER_M_K.get(material, SHEATH_K_UNKNOWN_W_PER_M_K))
    sd = {"sheath_m": d_sd, "immersion_m": L_sd, "pipe_id_m": D_sd, "emissivity": eps_sd, "h_scale": H_SCALE[1],
          "capacity_factor": cap_sd, "root_link": b_sd, "wall_loss_scale": 0.7, "wall_mass_scale": WALL_MASS_LOG_SD}
    assumed += [k for k in ("emissivity", "h_scale", "capacity_factor", "wall_loss_scale", "wall_mass_scale") if k not in assumed]
    return Prior(centre, sd, tuple(stated), tuple(assumed))


def error_u_K(T_gas_K, T_amb_K, mdot_kg_s, dt_s: float, p: Probe, cov: np.ndarray, T_wall0_K=None) -> np.ndarray:
    """Standard uncertainty of the probe's steady error (reading less gas), K, from the covariance ``cov`` of its
    identified parameters in fit coordinates (:data:`IDENTIFIED`), over a uniform grid of step ``dt_s``.

    The error is recomputed through the whole installation at one standard deviation either side of ``p`` along
    each principal axis of ``cov`` (its eigenvectors: correlated parameters move together), the duct's wall
    included (:func:`duct_wall_K` from ``T_wall0_K``: the bore and the outer loss move the wall the sheath radiates
    to); each axis counts with the larger of its two excursions, and the axes add in quadrature. A first-order
    propagation at ``p`` would miss that the error grows faster than linearly with the sheath's diameter and
    the wall's deficit (conduction through cosh(m L), radiation through T^4) and would give the wall no weight.
    A covariance with a non-finite entry (a fit whose covariance could not be formed) gives NaN: unknown, not a
    number made from the rest."""
    T_g = np.asarray(T_gas_K, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if T_g.size == 0 or not np.all(np.isfinite(cov)):
        return np.full(T_g.shape, np.nan)

    def error(q: Probe) -> np.ndarray:
        wall = duct_wall_K(T_g, T_amb_K, mdot_kg_s, dt_s, q, T_wall0_K)
        return steady_reading_K(T_g, wall, T_amb_K, mdot_kg_s, q)[0] - T_g

    x0 = to_vector(p)
    lo, hi = fit_bounds()
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    e0 = error(p)
    var = np.zeros(T_g.shape)
    for l_i, v_i in zip(lam, vec.T):
        if l_i <= 1e-12:
            continue
        axis = np.sqrt(l_i) * v_i
        worst = np.zeros(T_g.shape)
        for sign in (1.0, -1.0):
            q = from_vector(np.clip(x0 + sign * axis, lo, hi), p)
            worst = np.fmax(worst, (error(q) - e0) ** 2)
        var += worst
    return np.sqrt(var)


def lag_sheath_exponent(T_gas_K, mdot_kg_s, p: Probe) -> float:
    """d ln tau / d ln d of the tip's time constant (:func:`time_constant_s`), the median over the given conditions:
    the capacity grows as d and the film as d^(m - 1) (Hilpert's m at each Reynolds number), radiation not at all,
    so 1 + (1 - m) h / (h + h_rad), 1.3-1.5 in an exhaust. By central differences of 2 % on the model itself;
    NaN without one finite condition (a positive flow and a temperature)."""
    T_g = np.ravel(np.asarray(T_gas_K, dtype=float))
    mdot = np.ravel(np.asarray(mdot_kg_s, dtype=float))
    ok = np.isfinite(T_g) & np.isfinite(mdot) & (mdot > 0)
    if not ok.any():
        return float("nan")
    T_g, mdot = T_g[ok], mdot[ok]

    def log_tau(d: float) -> np.ndarray:
        q = replace(p, sheath_m=d)
        _, h, h_rad = steady_reading_K(T_g, T_g, T_g, mdot, q)  # wall and root at the gas: the lag alone
        return np.log(time_constant_s(h, h_rad, q))

    step = 0.02
    return float(np.median((log_tau(p.sheath_m * np.exp(step)) - log_tau(p.sheath_m * np.exp(-step))) / (2.0 * step)))


@dataclass(frozen=True)
class LagSplit:
    """An unstated sheath read from the identified lag (:func:`sheath_from_lag`)."""

    sheath_m: float
    capacity_factor: float
    exponent: float  # d ln tau / d ln d
    log_sd: float  # the sheath's posterior standard deviation (log) along the lag's ridge


def sheath_from_lag(pr: Prior, capacity_fit: float, exponent: float) -> LagSplit:
    """Where the sheet does not state the sheath, the lag the thermocouple shows, identified as a capacity factor
    ``capacity_fit`` with the sheath at its assumed diameter, split between the tip's capacity and the sheath.

    tau ~ f_j d^n (n = ``exponent``, :func:`lag_sheath_exponent`): the lag fixes ln f_j + n ln d and nothing else
    (the steady error that could tell them apart is what the thermal model's k_corr map absorbs). Along that ridge
    the maximum a posteriori point of the two priors (the junction's, :data:`CAPACITY`, and the unstated sheath's,
    log sd 0.45) moves ln d by E n s_d^2 / (s_f^2 + n^2 s_d^2) and ln f_j by the rest of the excess
    E = ln(f_fit / f_prior); the sheath's posterior log sd is (1 / s_d^2 + n^2 / s_f^2)^-1/2. A stated sheath is
    returned as it is.

    The calibration reports this split (it says which sheath the lag points at) but does not apply it: applied on a
    development engine (a 5.9 mm exposed probe its sheet leaves out, read as 5.0 mm), against the same calibration
    with the sheath freed in the joint fit (2.8 mm), the modelled probe error came 8 K nearer the truth and the steady
    gas from 5.9 % to 3.8 %, but the thermal constants identified with it read the cold WLTP 9 K lower and the WLTP
    gas went from 33 to 36 K off."""
    c = pr.centre
    s_d, s_f = pr.sd["sheath_m"], pr.sd["capacity_factor"]
    if "sheath_m" not in pr.assumed:
        return LagSplit(c.sheath_m, capacity_fit, exponent, s_d)
    excess = float(np.log(capacity_fit / c.capacity_factor))
    move = excess * exponent * s_d**2 / (s_f**2 + exponent**2 * s_d**2)
    lo, hi = BOUNDS["sheath_m"]
    d = float(np.clip(c.sheath_m * np.exp(move), lo, hi))
    log_sd = float((1.0 / s_d**2 + exponent**2 / s_f**2) ** -0.5)
    f = float(capacity_fit * (c.sheath_m / d) ** exponent)
    return LagSplit(d, f, exponent, log_sd)


def completed_covariance(cov, pr: Prior) -> np.ndarray:
    """``cov`` over the first parameters of :data:`IDENTIFIED` (a calibration file written before the later ones
    existed), completed to all of them with the prior's variances for the rest (independent)."""
    cov = np.asarray(cov, dtype=float)
    full = prior_covariance(pr)
    n = min(cov.shape[0], full.shape[0]) if cov.ndim == 2 else 0
    full[:n, :n] = cov[:n, :n]
    return full


def prior_covariance(pr: Prior) -> np.ndarray:
    """The prior's covariance in fit coordinates (independent parameters)."""
    return np.diag([pr.sd[k] ** 2 for k in IDENTIFIED])


def as_dict(p: Probe) -> dict[str, float]:
    return {f.name: float(getattr(p, f.name)) for f in fields(p)}
