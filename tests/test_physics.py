"""Closed forms of the shared physics (stages/physics) against their analytic values."""

import warnings

import numpy as np
import pytest

from resotherm.stages.physics import gas, geometry
from resotherm.stages.physics import recurrence
from resotherm.stages.physics.recurrence import linear_recurrence
from resotherm.stages.physics.robust import nanmedian_rows
from resotherm.stages.physics.resonance import (
    BESSEL_01,
    BESSEL_10,
    BESSEL_20,
    draper_frequency_Hz,
    gas_law_temperature_K,
    polytropic_temperature_K,
    trapped_mass_draper_kg,
)

BORE, STROKE, CONROD, CR = 0.0735, 0.0883, 0.1405, 17.0


def test_volume_at_tdc_is_clearance_and_at_bdc_is_total():
    vd = geometry.swept_volume_m3(BORE, STROKE)
    vc = geometry.clearance_volume_m3(BORE, STROKE, CR)
    assert vd == pytest.approx(374.65e-6, rel=1e-3)  # the paper's unit displacement, 374.65 cc
    v = geometry.cylinder_volume_m3(np.array([0.0, 180.0, -180.0, 720.0]), BORE, STROKE, CONROD, CR)
    np.testing.assert_allclose(v, [vc, vc + vd, vc + vd, vc], rtol=1e-12)
    assert (vc + vd) / vc == pytest.approx(CR, rel=1e-12)


def test_volume_derivative_matches_central_difference():
    theta = np.linspace(-359.0, 359.0, 1001)
    h = 1e-4
    fd = (geometry.cylinder_volume_m3(theta + h, BORE, STROKE, CONROD, CR)
          - geometry.cylinder_volume_m3(theta - h, BORE, STROKE, CONROD, CR)) / (2 * h)
    dv = geometry.cylinder_volume_derivative_m3_per_deg(theta, BORE, STROKE, CONROD)
    np.testing.assert_allclose(dv, fd, atol=1e-12 * 1e-3, rtol=1e-6)


@pytest.mark.parametrize(
    "cp, T, expected",
    [  # check values of the method notes (docs/method.md), printed to 0.1 J/(kg K)
        (lambda T: gas.cv_air_J_per_kg_K(T) + gas.R_AIR_J_PER_KG_K, 300.0, 1001.7),
        (lambda T: gas.cv_air_J_per_kg_K(T) + gas.R_AIR_J_PER_KG_K, 1000.0, 1139.6),
        (lambda T: gas.cv_products_J_per_kg_K(T) + gas.R_PRODUCTS_J_PER_KG_K, 300.0, 1045.8),
        (lambda T: gas.cv_products_J_per_kg_K(T) + gas.R_PRODUCTS_J_PER_KG_K, 1000.0, 1253.5),
    ],
)
def test_lapuerta_heat_capacities_match_the_check_values(cp, T, expected):
    assert cp(T) == pytest.approx(expected, abs=0.06)  # the notes round to 0.1


def test_mixture_goes_from_air_to_products_with_lambda():
    T = 900.0
    air = gas.cv_air_J_per_kg_K(T) + gas.R_AIR_J_PER_KG_K
    products = gas.cv_products_J_per_kg_K(T) + gas.R_PRODUCTS_J_PER_KG_K
    assert gas.cp_J_per_kg_K(T, np.inf) == pytest.approx(air)
    assert gas.cp_J_per_kg_K(T, 1.0) == pytest.approx(products)
    cp2 = gas.cp_J_per_kg_K(T, 2.0)
    assert air < cp2 < products
    # Y_b = (1 + AF_st) / (1 + lambda AF_st) at lambda = 2
    y = (1 + 1 / 0.069) / (1 + 2 / 0.069)
    assert cp2 == pytest.approx(y * products + (1 - y) * air, rel=1e-12)
    assert gas.gamma_from_lambda(300.0, np.inf) == pytest.approx(1.4, abs=0.002)


def test_bessel_constants_are_the_derivative_zeros():
    assert BESSEL_10 == pytest.approx(1.8412, abs=1e-4)
    assert BESSEL_20 == pytest.approx(3.0542, abs=1e-4)
    assert BESSEL_01 == pytest.approx(3.8317, abs=1e-4)
    from scipy.special import jnp_zeros

    from resotherm.stages.physics.resonance import BESSEL_30

    # the literals are scipy's zeros of J_m' to the last bit
    assert [BESSEL_10, BESSEL_20, BESSEL_01, BESSEL_30] == [float(jnp_zeros(m, 1)[0]) for m in (1, 2, 0, 3)]


def test_figure_1_numbers_reproduce_through_eq_3():
    # k1 = 34.6, k2 = 1.347, p = 2.24 bar (in Pa): the method notes print 826.6 K, the exact
    # value is 826.71 K (the notes truncate); the paper's 827.25 K lies within the rounding
    # of k2 to three decimals (dT/dk2 = T ln(p) / k2^2 = 5.6e3 K, so +-0.0005 is +-2.8 K).
    T = polytropic_temperature_K(2.24e5, 34.6, 1.347)
    assert T == pytest.approx(34.6 * 224000.0 ** (0.347 / 1.347), rel=1e-14)
    assert T == pytest.approx(826.6, abs=0.15)
    assert T == pytest.approx(827.25, abs=2.8)


def test_draper_inverted_on_a_known_temperature_gives_the_mass():
    rng = np.random.default_rng(3)
    T = rng.uniform(700.0, 1800.0, 50)
    p = rng.uniform(3e5, 80e5, 50)
    V = rng.uniform(3e-5, 3.5e-4, 50)
    R, gamma = 286.0, gas.gamma_from_lambda(T, 1.6)
    m_true = p * V / (R * T)
    f = draper_frequency_Hz(T, gamma, R, BORE)
    # eq. 1 inverts Draper exactly; 0.1 % is the requirement, this is far tighter
    np.testing.assert_allclose(trapped_mass_draper_kg(p, V, f, gamma, BORE), m_true, rtol=1e-12)
    np.testing.assert_allclose(gas_law_temperature_K(p, V, m_true, R), T, rtol=1e-12)


def test_linear_recurrence_equals_the_step_loop():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 1.0, (3, 5000))
    a[:, ::97] = 0.0  # resets
    a[1] = 0.9995  # long memory
    b = rng.normal(size=a.shape)
    x0 = np.array([1.0, -2.0, 3.0])
    ref = np.empty_like(b)
    s = x0.copy()
    for k in range(a.shape[1]):
        s = a[:, k] * s + b[:, k]
        ref[:, k] = s
    np.testing.assert_allclose(linear_recurrence(a, b, x0=x0), ref, rtol=1e-10, atol=1e-10)


def test_a_recurrence_with_short_memory_keeps_its_precision_over_long_blocks():
    """Quality-index filter constants (0.05-0.5) decay fast: a block spans up to exp(-100) of decay, and the error
    stays near 1e-14 of the signal's scale."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0.05, 0.5, 20000)
    b = rng.normal(size=a.size) * 1e-3
    ref, s = np.empty_like(b), 0.0
    for k in range(a.size):
        s = a[k] * s + b[k]
        ref[k] = s
    assert np.max(np.abs(linear_recurrence(a, b) - ref)) < 2e-14 * np.abs(ref).mean()  # 1.2e-14 (exp(-300): 4.7e-14)


def test_a_recurrence_solved_in_pieces_equals_one_call_bit_for_bit():
    rng = np.random.default_rng(4)
    for trial in range(20):
        n = int(rng.integers(2, 12000))
        a = rng.uniform(0.0, 1.0, (2, n)) if trial % 2 else rng.uniform(0.95, 1.0, (2, n))
        a[:, rng.integers(0, n, 4)] = 0.0  # resets: one-step blocks
        b = rng.normal(size=a.shape)
        whole, _ = linear_recurrence(a, b, x0=[1.0, -1.0], return_carry=True)
        cuts = [0, *sorted(rng.integers(1, n, int(rng.integers(1, 9)))), n]
        pieces, carry = [], None
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            x, carry = linear_recurrence(a[:, lo:hi], b[:, lo:hi], x0=[1.0, -1.0], carry=carry, return_carry=True)
            pieces.append(x)
        assert np.array_equal(np.concatenate(pieces, axis=1), whole)
        np.testing.assert_allclose(whole, linear_recurrence(a, b, x0=[1.0, -1.0]), rtol=1e-9, atol=1e-9)


def test_residual_gas_is_the_previous_cycles_polytrope_at_the_evc_pressure():
    """residual_gas: m = p V / (R T) at EVC with T the previous cycle's eq. 3 polytrope carried down to the EVC
    pressure (same cylinder, across chunks through ``state``); the first cycle uses its own; a cycle whose polytrope
    would come out hotter than its outlet temperature uses that instead."""
    import polars as pl

    from resotherm.stages.residual_gas import ResidualGasParams, residual_gas

    cyl, cyc = np.array([1, 1, 1, 2]), np.array([1, 2, 3, 1])
    t_ns = np.arange(4) * 1_000_000
    k1 = np.array([60.0, 62.0, 64.0, 58.0])
    k2 = np.array([1.30, 1.32, 1.31, 1.29])
    p_evc_bar = np.array([1.2, 1.3, 1.25, 1.1])
    window_p = 3.0e5  # the exhaust window's pressure: its outlet temperature per eq. 3
    t_exh = k1 * window_p ** ((k2 - 1) / k2)
    cycles = pl.DataFrame({"cylinder": cyl, "cycle": cyc, "log_time_ns": t_ns, "offset_bar": np.full(4, 0.1)})
    bins = pl.DataFrame({"cylinder": cyl, "log_time_ns": t_ns, "p_evc_raw_bar": p_evc_bar + 0.1, "v_evc_m3": np.full(4, 5e-5)})
    temps = pl.DataFrame({"cylinder": cyl, "cycle": cyc, "t_exh_cyl_K": t_exh, "t_exh_cyl_u_K": np.full(4, 10.0), "k1": k1, "k2": k2})
    params = ResidualGasParams()
    first = residual_gas(bins[:2], cycles[:2], temps[:2], params, state := {})
    rest = residual_gas(bins[2:], cycles[2:], temps[2:], params, state)
    out = pl.concat([first["residual"], rest["residual"]]).sort(["cylinder", "cycle"])
    src = np.array([0, 0, 1, 3])  # whose polytrope: own for a cylinder's first cycle, else the previous cycle's
    T = k1[src] * (p_evc_bar * 1e5) ** ((k2[src] - 1) / k2[src])
    np.testing.assert_allclose(out["t_residual_K"].to_numpy(), T, rtol=1e-12)
    np.testing.assert_allclose(out["mass_residual_kg"].to_numpy(), p_evc_bar * 1e5 * 5e-5 / (params.R_J_per_kg_K * T), rtol=1e-12)
    assert (out["t_residual_K"].to_numpy() < t_exh[src]).all()  # the EVC pressure lies below the window's


def test_runs_of_resets_are_the_step_loops_numbers_bit_for_bit():
    """A run of resets (alpha ~ 0, the quality index of clean cycles) is swept at once: the same bits as the steps
    taken one by one, also where beta is 0 (the guess beta is then wrong) and where alpha is small but not 0; a
    sequence of such runs between ordinary blocks stays within the loop's precision and splits bit for bit."""
    rng = np.random.default_rng(7)
    a = np.where(rng.random((2, 3000)) < 0.6, 0.0, rng.uniform(0.0, 1.0, (2, 3000)))
    a[:, 100:400] = rng.uniform(0.0, 1e-50, (2, 300))  # tiny, not 0
    b = rng.normal(size=a.shape) * 1e-3
    b[:, ::7] = 0.0
    x_before = np.array([2e-3, -1e-3])
    run = slice(100, 400)
    swept = recurrence._single_steps(a[:, run], b[:, run], x_before)
    one_by_one = recurrence._single_steps(a[:, run], b[:, run], x_before, sweeps=0)
    assert swept.tobytes() == one_by_one.tobytes()
    ref, s = np.empty_like(b), np.array([1.0, -1.0])
    for k in range(a.shape[1]):
        s = a[:, k] * s + b[:, k]
        ref[:, k] = s
    whole, _ = linear_recurrence(a, b, x0=[1.0, -1.0], return_carry=True)
    np.testing.assert_allclose(whole, ref, rtol=1e-12, atol=1e-15)
    first, carry = linear_recurrence(a[:, :1234], b[:, :1234], x0=[1.0, -1.0], return_carry=True)
    rest, _ = linear_recurrence(a[:, 1234:], b[:, 1234:], carry=carry, return_carry=True)
    assert np.concatenate([first, rest], axis=1).tobytes() == whole.tobytes()


@pytest.mark.parametrize("width", [1, 2, 15, 16, 599, 600, 701])
def test_row_median_is_numpys_nanmedian_bit_for_bit(width):
    """NumPy takes a masked array's median below 600 values per row and partitions at and above: both agree with
    nanmedian_rows to the bit (odd and even counts, ties, infinities); a row of NaN only gives NaN, with no warning."""
    rng = np.random.default_rng(width)
    x = rng.lognormal(-7.0, 0.3, (300, width))  # masses in kg
    x[rng.random(x.shape) < 0.3] = np.nan
    x[1] = np.nan
    x[2] = 1e-3
    x[3, : (width + 1) // 2] = np.inf
    x[4, :] = np.round(x[4], 2)  # ties
    x[5, ::2] = -np.inf
    some = ~np.isnan(x).all(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = nanmedian_rows(x)
    want = np.nanmedian(x[some], axis=1)
    assert np.isnan(got[~some]).all() and (~some).sum() >= 1
    assert got[some].tobytes() == want.tobytes()
