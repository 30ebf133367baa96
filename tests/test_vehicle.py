"""Properties of the WLTC-driven engine operating profile (resotherm.recordings.simulator.vehicle)."""

from __future__ import annotations

import numpy as np
import pytest

from resotherm.recordings.simulator.vehicle import (
    MAX_ENGINE_SPEED_RATE_RPM_PER_S,
    WLTC_DURATION_S,
    Vehicle,
    bmep_from_torque_bar,
    engine_operation,
    full_load_torque_Nm,
    motoring_friction_torque_Nm,
    slew_rate_limited,
    wltc_kinematics,
    wltc_speed_kmh,
)

DT_S = 0.01
ONE_HOUR_S = 3600.0
SAMPLES_PER_CYCLE = int(round(WLTC_DURATION_S / DT_S))
VEHICLE = Vehicle()
RAD_S_PER_RPM = 2.0 * np.pi / 60.0


@pytest.fixture(scope="module")
def one_hour() -> dict[str, np.ndarray]:
    """Two WLTCs back to back at 100 Hz (computed once, ~0.3 s)."""
    return engine_operation(ONE_HOUR_S, DT_S)


@pytest.fixture(scope="module")
def one_cycle(one_hour) -> dict[str, np.ndarray]:
    return {key: value[:SAMPLES_PER_CYCLE] for key, value in one_hour.items()}


def _far_from_gear_changes(gear: np.ndarray, t_s: np.ndarray, margin_s: float) -> np.ndarray:
    """True for samples more than ``margin_s`` away from any change of ``gear``."""
    change_times_s = t_s[np.flatnonzero(np.diff(gear)) + 1]
    if change_times_s.size == 0:
        return np.ones(t_s.shape, dtype=bool)
    idx = np.searchsorted(change_times_s, t_s)
    before = np.abs(t_s - change_times_s[np.clip(idx - 1, 0, None)])
    after = np.abs(change_times_s[np.clip(idx, None, change_times_s.size - 1)] - t_s)
    return np.minimum(before, after) > margin_s


def test_wltc_csv_has_1801_rows_and_speed_checksum():
    t_s, v_kmh = wltc_speed_kmh()
    assert t_s.shape == v_kmh.shape == (1801,)
    np.testing.assert_array_equal(t_s, np.arange(1801.0))
    # The published checksum has one decimal; 0.05 km/h only absorbs float summation error.
    assert abs(v_kmh.sum() - 83758.6) < 0.05


def test_interpolated_speed_hits_the_trace_and_never_overshoots():
    t_s, v_kmh = wltc_speed_kmh()
    v_m_s, _ = wltc_kinematics(t_s)
    np.testing.assert_allclose(v_m_s * 3.6, v_kmh, atol=1e-9)  # interpolant passes through the data
    fine_t_s = np.linspace(0.0, WLTC_DURATION_S, 180_001)
    fine_v_kmh = wltc_kinematics(fine_t_s)[0] * 3.6
    second = np.minimum(np.floor(fine_t_s).astype(int), 1799)
    low = np.minimum(v_kmh[second], v_kmh[second + 1])
    high = np.maximum(v_kmh[second], v_kmh[second + 1])
    # PCHIP is monotone between the knots: no value outside the bracketing pair (1e-9 = rounding).
    assert np.all(fine_v_kmh >= low - 1e-9) and np.all(fine_v_kmh <= high + 1e-9)


def test_time_grid_is_uniform_and_stops_before_duration():
    short = engine_operation(12.345, DT_S)
    assert short["t_s"].size == 1235  # t = 0 .. 12.34 < 12.345
    np.testing.assert_allclose(np.diff(short["t_s"]), DT_S, rtol=1e-12)
    assert all(value.shape == short["t_s"].shape for value in short.values())


def test_short_run_is_a_truncated_cycle(one_cycle):
    short = engine_operation(100.0, DT_S)
    for key, value in short.items():
        np.testing.assert_array_equal(value, one_cycle[key][: value.size], err_msg=key)


def test_one_hour_second_cycle_repeats_the_first(one_hour):
    assert one_hour["t_s"].size == 2 * SAMPLES_PER_CYCLE
    first = {key: value[:SAMPLES_PER_CYCLE] for key, value in one_hour.items()}
    second = {key: value[SAMPLES_PER_CYCLE:] for key, value in one_hour.items()}
    # 1e-9 (absolute, in each quantity's unit): only floating-point rounding is allowed.
    np.testing.assert_allclose(second["t_s"] - WLTC_DURATION_S, first["t_s"], rtol=0.0, atol=1e-9)
    for key in ("vehicle_speed_kmh", "gear", "engine_speed_rpm", "brake_torque_Nm"):
        np.testing.assert_allclose(second[key], first[key], rtol=0.0, atol=1e-9, err_msg=key)


def test_engine_speed_in_gear_matches_wheel_speed_times_ratio(one_cycle):
    gear, t_s = one_cycle["gear"], one_cycle["t_s"]
    v_m_s = one_cycle["vehicle_speed_kmh"] / 3.6
    ratio = np.where(gear > 0, np.asarray((0.0,) + VEHICLE.gear_ratios)[gear], np.nan) * VEHICLE.final_drive
    expected_rpm = v_m_s * ratio / (2.0 * np.pi * VEHICLE.wheel_radius_m) * 60.0
    # Away from the clamps (50 rpm) and from gear changes (1 s > the 0.35 s longest
    # slew-limited ramp), the engine is locked to the wheels.
    selected = ((gear > 0) & (expected_rpm > VEHICLE.idle_rpm + 50.0) & (expected_rpm < VEHICLE.max_rpm - 50.0)
                & _far_from_gear_changes(gear, t_s, 1.0))
    assert selected.sum() > 0.5 * np.count_nonzero(gear > 0)  # the check covers most driving
    relative_error = np.abs(one_cycle["engine_speed_rpm"][selected] / expected_rpm[selected] - 1.0)
    assert relative_error.max() < 0.005  # 0.5 % as specified; the model is exact, so this is generous


def test_steady_cruise_brake_power_equals_road_load_power_over_efficiency(one_cycle):
    t_s, gear = one_cycle["t_s"], one_cycle["gear"]
    v_m_s, a_m_s2 = wltc_kinematics(t_s)
    # The 95 km/h cruise of the extra-high phase (1216..1258 s), where |a| < 0.005 m/s^2:
    # the inertia term m k a v is then < 1.7 % of the ~12 kW road-load power.
    selected = ((t_s > 1216.0) & (t_s < 1258.0) & (np.abs(a_m_s2) < 0.005) & (gear > 0)
                & _far_from_gear_changes(gear, t_s, 1.0))
    assert selected.sum() > 100
    v = v_m_s[selected]
    road_load_power_W = (VEHICLE.f0_N + VEHICLE.f1_N_per_m_s * v + VEHICLE.f2_N_per_m2_s2 * v**2) * v
    omega_rad_s = one_cycle["engine_speed_rpm"][selected] * RAD_S_PER_RPM
    # The brake torque includes the accessory load, which does not reach the wheels.
    wheel_side_power_W = (one_cycle["brake_torque_Nm"][selected] - VEHICLE.accessory_torque_Nm) * omega_rad_s
    expected_W = road_load_power_W / VEHICLE.driveline_efficiency
    # 5 %: covers the residual acceleration term (< 1.7 %) with margin.
    np.testing.assert_allclose(wheel_side_power_W, expected_W, rtol=0.05)


def test_gear_changes_rarely_go_back_and_forth_within_two_seconds(one_cycle):
    gear, t_s = one_cycle["gear"], one_cycle["t_s"]
    change = np.flatnonzero(np.diff(gear)) + 1
    before, after, when_s = gear[change - 1], gear[change], t_s[change]
    back_and_forth = (after[1:] == before[:-1]) & (np.diff(when_s) < 2.0)
    assert 60 < change.size < 250  # a manual car in the WLTC shifts ~100-150 times
    # A driver may correct a shift now and then; more than 5 per cycle would be hunting.
    assert np.count_nonzero(back_and_forth) <= 5


def test_engine_speed_and_torque_stay_within_the_engine_envelope(one_hour):
    n_rpm, torque_Nm = one_hour["engine_speed_rpm"], one_hour["brake_torque_Nm"]
    tol = 1e-9  # rounding only
    assert n_rpm.min() >= VEHICLE.idle_rpm - tol and n_rpm.max() <= VEHICLE.max_rpm + tol
    assert np.all(torque_Nm >= motoring_friction_torque_Nm(n_rpm) - tol)
    assert np.all(torque_Nm <= full_load_torque_Nm(n_rpm) + tol)


def test_engine_speed_slope_is_rate_limited(one_hour):
    slope_rpm_per_s = np.abs(np.diff(one_hour["engine_speed_rpm"])) / DT_S
    # 1e-6 rpm/s absorbs rounding of the cumulative ramp (values up to ~5e6 rpm).
    assert slope_rpm_per_s.max() <= MAX_ENGINE_SPEED_RATE_RPM_PER_S + 1e-6


def test_slew_rate_limiter_ramps_steps_and_passes_slow_signals():
    step = np.r_[np.zeros(5), np.full(10, 1.0), np.zeros(10)]
    limited = slew_rate_limited(step, dt_s=1.0, max_rate_per_s=0.25)
    expected = np.r_[np.zeros(5), 0.25, 0.5, 0.75, np.ones(7), 0.75, 0.5, 0.25, np.zeros(7)]
    np.testing.assert_allclose(limited, expected, atol=1e-12)
    slow = np.sin(np.linspace(0.0, 6.0, 200))  # slope <= 0.03 per sample
    np.testing.assert_allclose(slew_rate_limited(slow, 1.0, 0.05), slow, atol=1e-12)


def test_bmep_of_250_Nm_on_1_5_litres_is_21_bar():
    # 4 pi * 250 / 1.4986e-3 m^3 = 20.96e5 Pa; 0.01 bar is the rounding of the hand value.
    assert bmep_from_torque_bar(250.0) == pytest.approx(20.96, abs=0.01)


def test_wltc_figures_make_sense_to_a_calibration_engineer(one_hour, one_cycle):
    bmep_bar = bmep_from_torque_bar(one_cycle["brake_torque_Nm"])
    # Overrun reaches the friction line (~ -2 bar), hard accelerations ~18 bar, not the 21 bar full load.
    assert -2.5 < bmep_bar.min() < -1.5 and 15.0 < bmep_bar.max() < 19.0
    n_rpm = one_hour["engine_speed_rpm"]
    assert 1500.0 < n_rpm.mean() < 1900.0
    cycles_per_hour = np.sum(n_rpm / 120.0) * DT_S  # rpm / 120 = working cycles per second
    assert 45_000 < cycles_per_hour < 60_000
