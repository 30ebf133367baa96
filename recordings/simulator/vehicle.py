"""WLTP-like engine operating profile of a simulated 1.5 l 4-cylinder turbo-diesel.

The WLTC class 3b vehicle-speed trace (1 Hz, 0..1800 s) is turned into an engine
operating point time series (engine speed, brake torque) for a passenger car with a
manual six-speed gearbox, so that a test-cell simulation can be driven with a
realistic, transient load profile.

Model summary (all SI units unless the name says otherwise)
------------------------------------------------------------
* Vehicle speed: shape-preserving cubic (PCHIP) interpolation of the 1 Hz trace, so the
  curve never overshoots the data (no negative speeds, no invented peaks); the
  acceleration is the analytic derivative of that curve.  Longer runs repeat the
  cycle back to back (the trace starts and ends at standstill), shorter runs truncate.
* Wheel force: F = m k_rot a + (f0 + f1 v + f2 v^2), the constant part f0 faded in
  over the first ~0.1 m/s so that a vehicle at standstill needs no force.
* Gear: economy shift rule with hysteresis (up above ``upshift_rpm`` provided the next
  gear lands above ``downshift_rpm`` with a margin and keeps a torque reserve; down
  below ``downshift_rpm`` or when the demand nears full load), evaluated as a state
  machine on a 0.1 s decision grid over one cycle and held in between.  Below
  ``clutch_speed_kmh`` the clutch is open or slipping and the gear is reported as 0.
* Engine speed: wheel speed times the overall ratio, clamped to [idle, max]; idle in
  gear 0.  The result is passed through a vectorised slew-rate limiter
  (:func:`slew_rate_limited`, 3000 rpm/s) so that gear shifts and clutch events make
  the engine speed ramp (the clutch is slipping meanwhile) instead of jump.
* Brake torque: traction torque F r / (i_g i_fd eta) + accessory torque, capped by the
  full-load curve (:func:`full_load_torque_Nm`); in overrun the engine absorbs
  F r eta / (i_g i_fd) + accessory, but never more than its motoring friction
  (:func:`motoring_friction_torque_Nm`) -- the service brake does the rest.  In gear 0
  the engine carries the accessory load plus, while the vehicle pulls away through the
  slipping clutch, the first-gear traction torque.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

# --- cycle data --------------------------------------------------------------------------
WLTC_PACKAGE = "resotherm.recordings.simulator"
WLTC_FILE_NAME = "wltc_class3b_speed.csv"
WLTC_DURATION_S = 1800.0  # the trace runs t = 0..1800 s and starts and ends at standstill

# --- engine ------------------------------------------------------------------------------
DISPLACEMENT_M3 = 1.4986e-3  # 4 x 374.65 cc
STROKES_PER_CYCLE = 4
PA_PER_BAR = 1.0e5

# Full-load brake torque of a 1.5 l common-rail turbo-diesel (85 kW class): ~110 Nm at
# idle (turbocharger not yet boosting), a 250 Nm plateau from 1750 to 2750 rpm, then
# falling to 160 Nm at 4500 rpm (about 82 kW from 3500 to 4000 rpm).  The curve through
# these points is a PCHIP spline: C1-smooth, monotone between the points and exactly
# flat on the plateau.  Outside the table it is held at the end values.
FULL_LOAD_SPEED_RPM = (850.0, 1250.0, 1500.0, 1750.0, 2750.0, 3500.0, 4000.0, 4500.0)
FULL_LOAD_TORQUE_NM = (110.0, 170.0, 215.0, 250.0, 250.0, 225.0, 195.0, 160.0)

# Motoring (fuel cut-off) friction torque: T_fric = -(offset + slope * n).
FRICTION_TORQUE_OFFSET_NM = 10.0
FRICTION_TORQUE_SLOPE_NM_PER_RPM = 0.006

# Largest engine speed gradient (clutch slipping during shifts and engagements).
MAX_ENGINE_SPEED_RATE_RPM_PER_S = 3000.0

# --- shift rule ----------------------------------------------------------------------------
SHIFT_DECISION_INTERVAL_S = 0.1  # state machine grid; the gear is held in between
MIN_GEAR_DWELL_S = 1.5  # no voluntary shift within this time after the previous one
UPSHIFT_LANDING_MARGIN = 1.08  # next gear must land above this x downshift_rpm
UPSHIFT_TORQUE_RESERVE = 0.70  # ... and need less than this fraction of full load
DOWNSHIFT_TORQUE_FRACTION = 0.85  # kick down when demand exceeds this fraction
DOWNSHIFT_MAX_SPEED_FRACTION = 0.90  # ... unless the lower gear would exceed this x max_rpm

# --- units and numerics ----------------------------------------------------------------------
M_S_PER_KMH = 1.0 / 3.6
RPM_PER_RAD_S = 60.0 / (2.0 * np.pi)
STANDSTILL_FADE_SPEED_M_S = 0.1  # f0 is faded in as tanh(v / this)
GRID_TOLERANCE = 1e-9  # relative tolerance when counting samples / snapping to grids


@dataclass(frozen=True)
class Vehicle:
    """Passenger car with a 1.5 l diesel and a manual six-speed gearbox (WLTP test mass).

    Attributes
    ----------
    mass_kg : float
        Test mass, kg.
    f0_N, f1_N_per_m_s, f2_N_per_m2_s2 : float
        Road-load coefficients of F_road = f0 + f1 v + f2 v^2 with v in m/s, N.
    wheel_radius_m : float
        Dynamic rolling radius, m.
    final_drive : float
        Final-drive ratio, -.
    gear_ratios : tuple of float
        Gearbox ratios of gears 1..6, -.
    driveline_efficiency : float
        Gearbox and final-drive efficiency, -.
    rotating_mass_factor : float
        Equivalent-inertia factor of wheels and driveline (applied to the mass), -.
    idle_rpm, max_rpm : float
        Engine idle and maximum speed, rpm.
    upshift_rpm, downshift_rpm : float
        Economy shift thresholds of the hysteresis shift rule, rpm.
    clutch_speed_kmh : float
        Below this vehicle speed the clutch is open or slipping (engine near idle), km/h.
    accessory_torque_Nm : float
        Torque drawn by the engine accessories (alternator, pumps), N m.
    """

    mass_kg: float = 1470.0
    f0_N: float = 130.0
    f1_N_per_m_s: float = 0.8
    f2_N_per_m2_s2: float = 0.42
    wheel_radius_m: float = 0.315
    final_drive: float = 3.65
    gear_ratios: tuple[float, ...] = (3.73, 2.05, 1.32, 0.97, 0.76, 0.62)
    driveline_efficiency: float = 0.92
    rotating_mass_factor: float = 1.05
    idle_rpm: float = 850.0
    max_rpm: float = 4500.0
    upshift_rpm: float = 2000.0
    downshift_rpm: float = 1250.0
    clutch_speed_kmh: float = 8.0
    accessory_torque_Nm: float = 6.0


DEFAULT_VEHICLE = Vehicle()

_FULL_LOAD_CURVE = PchipInterpolator(np.array(FULL_LOAD_SPEED_RPM), np.array(FULL_LOAD_TORQUE_NM),
                                     extrapolate=False)


def wltc_speed_kmh() -> tuple[np.ndarray, np.ndarray]:
    """The WLTC class 3b vehicle-speed trace shipped with the package.

    Returns
    -------
    t_s : numpy.ndarray
        Time, s (1 Hz, 0..1800).
    v_kmh : numpy.ndarray
        Vehicle speed, km/h.
    """
    resource = importlib.resources.files(WLTC_PACKAGE) / WLTC_FILE_NAME
    with resource.open("r") as handle:
        table = np.loadtxt(handle, delimiter=",", skiprows=1)
    return table[:, 0].copy(), table[:, 1].copy()


def wltc_kinematics(t_cycle_s) -> tuple[np.ndarray, np.ndarray]:
    """Smooth WLTC vehicle speed and acceleration at times within one cycle.

    Parameters
    ----------
    t_cycle_s : array_like
        Time since the start of the cycle, s, within [0, 1800].

    Returns
    -------
    speed_m_s : numpy.ndarray
        Vehicle speed of the PCHIP interpolant (no overshoot, never negative), m/s.
    acceleration_m_s2 : numpy.ndarray
        Its analytic time derivative, m/s^2.
    """
    t_s, v_kmh = wltc_speed_kmh()
    curve = PchipInterpolator(t_s, v_kmh * M_S_PER_KMH)
    t = np.asarray(t_cycle_s, dtype=float)
    return np.maximum(curve(t), 0.0), curve.derivative()(t)


def bmep_from_torque_bar(torque_Nm, displacement_m3: float = DISPLACEMENT_M3):
    """Brake mean effective pressure of a four-stroke engine, bar.

    Parameters
    ----------
    torque_Nm : array_like
        Brake torque, N m.
    displacement_m3 : float
        Total displaced volume, m^3.

    Returns
    -------
    numpy.ndarray or float
        BMEP = 2 pi n_R T / V_d with n_R = 2 crank revolutions per cycle, i.e.
        4 pi T / V_d, in bar.
    """
    revolutions_per_cycle = STROKES_PER_CYCLE / 2
    return 2.0 * np.pi * revolutions_per_cycle * np.asarray(torque_Nm, dtype=float) / displacement_m3 / PA_PER_BAR


def full_load_torque_Nm(engine_speed_rpm):
    """Full-load brake torque of the 1.5 l diesel, N m (see ``FULL_LOAD_*`` for the table).

    Parameters
    ----------
    engine_speed_rpm : array_like
        Engine speed, rpm; held at the end values outside 850..4500 rpm.

    Returns
    -------
    numpy.ndarray
        Maximum brake torque, N m.
    """
    n = np.clip(np.asarray(engine_speed_rpm, dtype=float), FULL_LOAD_SPEED_RPM[0], FULL_LOAD_SPEED_RPM[-1])
    return _FULL_LOAD_CURVE(n)


def motoring_friction_torque_Nm(engine_speed_rpm):
    """Brake torque of the motored engine at fuel cut-off (negative), N m.

    Parameters
    ----------
    engine_speed_rpm : array_like
        Engine speed, rpm.

    Returns
    -------
    numpy.ndarray
        -(10 + 0.006 n) N m: the lower bound of the brake torque.
    """
    n = np.asarray(engine_speed_rpm, dtype=float)
    return -(FRICTION_TORQUE_OFFSET_NM + FRICTION_TORQUE_SLOPE_NM_PER_RPM * n)


def road_load_force_N(speed_m_s, vehicle: Vehicle = DEFAULT_VEHICLE):
    """Coast-down road load f0 + f1 v + f2 v^2, N (f0 faded in from standstill).

    Parameters
    ----------
    speed_m_s : array_like
        Vehicle speed, m/s (non-negative).
    vehicle : Vehicle
        Road-load coefficients.

    Returns
    -------
    numpy.ndarray
        Resistance force, N; zero at standstill, f0 weighted by tanh(v / 0.1 m/s).
    """
    v = np.asarray(speed_m_s, dtype=float)
    rolling = vehicle.f0_N * np.tanh(v / STANDSTILL_FADE_SPEED_M_S)
    return rolling + vehicle.f1_N_per_m_s * v + vehicle.f2_N_per_m2_s2 * v**2


def wheel_force_N(speed_m_s, acceleration_m_s2, vehicle: Vehicle = DEFAULT_VEHICLE):
    """Tractive force at the wheels needed to follow the trace, N (negative = braking).

    Parameters
    ----------
    speed_m_s : array_like
        Vehicle speed, m/s.
    acceleration_m_s2 : array_like
        Vehicle acceleration, m/s^2.
    vehicle : Vehicle
        Mass, inertia factor and road load.

    Returns
    -------
    numpy.ndarray
        m k_rot a + F_road(v), N.
    """
    inertia = vehicle.mass_kg * vehicle.rotating_mass_factor * np.asarray(acceleration_m_s2, dtype=float)
    return inertia + road_load_force_N(speed_m_s, vehicle)


def overall_ratios(vehicle: Vehicle = DEFAULT_VEHICLE) -> np.ndarray:
    """Gearbox times final-drive ratio, indexed by gear (index 0 = neutral = 0), -."""
    return np.concatenate(([0.0], np.asarray(vehicle.gear_ratios, dtype=float) * vehicle.final_drive))


def wheel_engine_speed_rpm(speed_m_s, overall_ratio, vehicle: Vehicle = DEFAULT_VEHICLE):
    """Engine speed locked to the wheels, v i_g i_fd / r in rpm (unclamped).

    Parameters
    ----------
    speed_m_s : array_like
        Vehicle speed, m/s.
    overall_ratio : array_like
        Gearbox times final-drive ratio, -.
    vehicle : Vehicle
        Wheel radius.

    Returns
    -------
    numpy.ndarray
        Engine speed, rpm.
    """
    return np.asarray(speed_m_s, dtype=float) * np.asarray(overall_ratio) / vehicle.wheel_radius_m * RPM_PER_RAD_S


def shift_schedule(t_s: np.ndarray, speed_m_s: np.ndarray, acceleration_m_s2: np.ndarray,
                   vehicle: Vehicle = DEFAULT_VEHICLE) -> np.ndarray:
    """Gear chosen by the economy shift rule with hysteresis, on a decision grid.

    Everything the rule needs (engine speed, torque demand and full-load torque in every
    gear) is computed vectorised; only the state update is a Python loop over the
    decision points (about 18 000 per cycle on the 0.1 s grid).

    Rules, in order: gear 0 below ``clutch_speed_kmh``; first gear when moving off;
    otherwise at most one shift per ``MIN_GEAR_DWELL_S``: up when the engine exceeds
    ``upshift_rpm``, the next gear lands above ``UPSHIFT_LANDING_MARGIN * downshift_rpm``
    and needs less than ``UPSHIFT_TORQUE_RESERVE`` of its full load; down when the engine
    falls below ``downshift_rpm`` or the demand exceeds ``DOWNSHIFT_TORQUE_FRACTION`` of
    full load, provided the lower gear stays below ``DOWNSHIFT_MAX_SPEED_FRACTION * max_rpm``.

    Parameters
    ----------
    t_s : numpy.ndarray
        Decision times, s (increasing).
    speed_m_s, acceleration_m_s2 : numpy.ndarray
        Vehicle speed, m/s, and acceleration, m/s^2, at those times.
    vehicle : Vehicle
        Driveline and shift thresholds.

    Returns
    -------
    numpy.ndarray of int
        Gear at each decision time (0 = neutral / clutch open, 1..len(gear_ratios)).
    """
    ratios = overall_ratios(vehicle)[1:]
    n_rpm = wheel_engine_speed_rpm(speed_m_s[:, None], ratios[None, :], vehicle)
    force_N = wheel_force_N(speed_m_s, acceleration_m_s2, vehicle)[:, None]
    demand_Nm = force_N * vehicle.wheel_radius_m / (ratios[None, :] * vehicle.driveline_efficiency) \
        + vehicle.accessory_torque_Nm
    torque_share = demand_Nm / full_load_torque_Nm(np.clip(n_rpm, vehicle.idle_rpm, vehicle.max_rpm))

    moving = (speed_m_s >= vehicle.clutch_speed_kmh * M_S_PER_KMH).tolist()
    n_list, share_list, times = n_rpm.tolist(), torque_share.tolist(), t_s.tolist()
    top = len(ratios)
    up_landing_rpm = UPSHIFT_LANDING_MARGIN * vehicle.downshift_rpm
    down_limit_rpm = DOWNSHIFT_MAX_SPEED_FRACTION * vehicle.max_rpm

    gears = [0] * len(times)
    gear, last_shift_s = 0, -np.inf
    for k, t in enumerate(times):
        if not moving[k]:
            gear = 0
        elif gear == 0:
            gear, last_shift_s = 1, t
        elif t - last_shift_s >= MIN_GEAR_DWELL_S:
            n, share, i = n_list[k], share_list[k], gear - 1
            if (gear < top and n[i] > vehicle.upshift_rpm and n[i + 1] > up_landing_rpm
                    and share[i + 1] < UPSHIFT_TORQUE_RESERVE):
                gear, last_shift_s = gear + 1, t
            elif (gear > 1 and (n[i] < vehicle.downshift_rpm or share[i] > DOWNSHIFT_TORQUE_FRACTION)
                  and n[i - 1] < down_limit_rpm):
                gear, last_shift_s = gear - 1, t
        gears[k] = gear
    return np.asarray(gears, dtype=int)


def slew_rate_limited(signal, dt_s: float, max_rate_per_s: float) -> np.ndarray:
    """Slew-rate limit a uniformly sampled signal without a Python loop.

    A rise limiter y_k = min(x_k, y_{k-1} + s) unrolls to y_k = min_{j<=k}(x_j + (k-j) s)
    = k s + cummin(x_j - j s), i.e. one ``np.minimum.accumulate``; the fall limiter is the
    mirror image with ``np.maximum.accumulate``.  Applying the fall limiter to the
    rise-limited signal keeps the rise bound (its output only exceeds its input where it
    falls at exactly s per step), so the result satisfies |y_k - y_{k-1}| <= s with
    s = max_rate_per_s * dt_s, and equals the input wherever the input is slow enough.
    The output starts at the first input value.

    Parameters
    ----------
    signal : array_like
        Uniformly sampled signal (any unit U).
    dt_s : float
        Sample interval, s.
    max_rate_per_s : float
        Largest magnitude of the slope, U/s.

    Returns
    -------
    numpy.ndarray
        Rate-limited signal, U.
    """
    x = np.asarray(signal, dtype=float)
    ramp = max_rate_per_s * dt_s * np.arange(x.size)
    rise_limited = ramp + np.minimum.accumulate(x - ramp)
    return np.maximum.accumulate(rise_limited + ramp) - ramp


def _sample_count(duration_s: float, dt_s: float) -> int:
    """Number of samples t = 0, dt, 2 dt, ... strictly below ``duration_s``."""
    if not (duration_s > 0.0 and dt_s > 0.0):
        raise ValueError(f"duration_s and dt_s must be positive, got {duration_s!r}, {dt_s!r}")
    ratio = duration_s / dt_s
    return int(np.ceil(ratio - GRID_TOLERANCE * max(ratio, 1.0)))


def _cycle_phase(n_samples: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Time within the cycle, s, and cycle number of each sample.

    When the cycle is a whole number of samples the phase is built from the integer
    sample index, so every repetition sees bit-identical inputs.
    """
    k = np.arange(n_samples)
    per_cycle = WLTC_DURATION_S / dt_s
    if abs(per_cycle - round(per_cycle)) <= GRID_TOLERANCE * per_cycle:
        samples_per_cycle = int(round(per_cycle))
        return (k % samples_per_cycle) * dt_s, k // samples_per_cycle
    t_s = k * dt_s
    cycle = np.floor(t_s / WLTC_DURATION_S + GRID_TOLERANCE).astype(int)
    return np.clip(t_s - cycle * WLTC_DURATION_S, 0.0, WLTC_DURATION_S), cycle


def engine_operation(duration_s: float, dt_s: float = 0.01,
                     vehicle: Vehicle = DEFAULT_VEHICLE) -> dict[str, np.ndarray]:
    """Engine operating points of the vehicle driving the WLTC class 3b.

    The cycle (1800 s) is repeated back to back for longer runs and truncated for
    shorter ones.  The gear is decided on a 0.1 s grid over one cycle (see
    :func:`shift_schedule`) and held; everything else is vectorised over the samples.
    The engine speed is slew-rate limited to 3000 rpm/s (:func:`slew_rate_limited`),
    applied cycle by cycle (each cycle starts and ends at idle).

    Parameters
    ----------
    duration_s : float
        Length of the run, s; samples are t = 0, dt, 2 dt, ... < duration_s.
    dt_s : float
        Sample interval, s.
    vehicle : Vehicle
        Vehicle, driveline and shift-rule parameters.

    Returns
    -------
    dict of str to numpy.ndarray
        ``t_s`` time, s; ``vehicle_speed_kmh`` vehicle speed, km/h; ``gear`` engaged gear
        (0 = neutral / clutch open or slipping, int); ``engine_speed_rpm`` engine speed,
        rpm, within [idle_rpm, max_rpm]; ``brake_torque_Nm`` brake torque, N m, between
        the motoring friction and the full-load curve.
    """
    n_samples = _sample_count(duration_s, dt_s)
    t_cycle_s, cycle = _cycle_phase(n_samples, dt_s)
    speed_m_s, acceleration_m_s2 = wltc_kinematics(t_cycle_s)

    n_decisions = int(round(WLTC_DURATION_S / SHIFT_DECISION_INTERVAL_S)) + 1
    t_decision_s = np.arange(n_decisions) * SHIFT_DECISION_INTERVAL_S
    decision_gears = shift_schedule(t_decision_s, *wltc_kinematics(t_decision_s), vehicle)
    decision_index = np.floor(t_cycle_s / SHIFT_DECISION_INTERVAL_S + GRID_TOLERANCE).astype(int)
    gear = decision_gears[np.clip(decision_index, 0, n_decisions - 1)]

    in_gear = gear > 0
    ratio = overall_ratios(vehicle)[gear]
    locked_rpm = wheel_engine_speed_rpm(speed_m_s, ratio, vehicle)
    target_rpm = np.where(in_gear, np.clip(locked_rpm, vehicle.idle_rpm, vehicle.max_rpm), vehicle.idle_rpm)
    cycle_starts = np.flatnonzero(np.diff(cycle)) + 1
    engine_speed_rpm = np.concatenate([
        slew_rate_limited(block, dt_s, MAX_ENGINE_SPEED_RATE_RPM_PER_S)
        for block in np.split(target_rpm, cycle_starts)
    ])

    # In gear 0 a vehicle pulling away is driven through the slipping clutch in first gear.
    first_gear_ratio = overall_ratios(vehicle)[1]
    force_N = wheel_force_N(speed_m_s, acceleration_m_s2, vehicle)
    drive_ratio = np.where(in_gear, ratio, first_gear_ratio)
    traction_Nm = force_N * vehicle.wheel_radius_m / (drive_ratio * vehicle.driveline_efficiency)
    overrun_Nm = force_N * vehicle.wheel_radius_m * vehicle.driveline_efficiency / drive_ratio
    demand_Nm = np.where(force_N >= 0.0, traction_Nm, np.where(in_gear, overrun_Nm, 0.0))
    torque_Nm = np.clip(demand_Nm + vehicle.accessory_torque_Nm,
                        motoring_friction_torque_Nm(engine_speed_rpm), full_load_torque_Nm(engine_speed_rpm))

    return {
        "t_s": np.arange(n_samples) * dt_s,
        "vehicle_speed_kmh": speed_m_s / M_S_PER_KMH,
        "gear": gear,
        "engine_speed_rpm": engine_speed_rpm,
        "brake_torque_Nm": torque_Nm,
    }
