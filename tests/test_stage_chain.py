"""The rest of the per-cycle chain: eq. 16-19, eq. 2-3 fits, the sensor comparator, the calibration."""

import numpy as np
import polars as pl
import pytest
import yaml
from typer.testing import CliRunner

from resotherm.recordings.simulator.writer import SimulationOptions, simulate
from resotherm.cli import app
from resotherm.runner.calibrate import _rescaled_mass
from resotherm.stages.filtered_mass import reject_and_filter
from resotherm.stages.physics.resonance import BESSEL_10, polytropic_temperature_K
from resotherm.stages.sensor_mass import air_per_cycle_kg
from resotherm.stages.temperatures import polytropic_fit


def test_outliers_take_the_previous_valid_mass_scaled_by_intake_pressure_and_its_quality():
    m_raw = np.array([1.0, 1.1, 9.9, 9.9, 1.2])
    q = np.array([0.2, 0.3, 0.9, 0.8, 0.1])
    outlier = np.array([False, False, True, True, False])
    p_int = np.array([1.0, 1.0, 1.1, 1.2, 1.2])
    m, q_used, filt, _ = reject_and_filter(m_raw, q, outlier, p_int, np.zeros(5), {})
    np.testing.assert_allclose(m, [1.0, 1.1, 1.1 * 1.1, 1.1 * 1.2, 1.2])  # eq. 16 from the last valid cycle
    np.testing.assert_allclose(q_used, [0.2, 0.3, 0.3, 0.3, 0.1])  # eq. 17
    expected = [1.0]
    for k in range(1, 5):  # eq. 18 with a = I_q (eq. 19)
        expected.append(q_used[k] * expected[-1] + (1 - q_used[k]) * m[k])
    np.testing.assert_allclose(filt, expected, rtol=1e-12)


def test_the_filter_follows_a_clean_cycle_and_holds_through_noise():
    m, _, f, _ = reject_and_filter(np.array([1.0, 2.0, 2.0]), np.array([0.0, 0.0, 1.0]), np.zeros(3, bool), np.ones(3),
                                  np.zeros(3), {})
    np.testing.assert_allclose(f, [1.0, 2.0, 2.0])  # quality 0: the new value; 1: the filter ignores it


def test_the_polytropic_fit_recovers_k1_and_k2_of_an_exact_polytrope():
    p = np.linspace(3e5, 8e5, 50)[None, :]
    T = polytropic_temperature_K(p, 34.6, 1.347)
    k1, k2 = polytropic_fit(p, T)
    assert k1[0] == pytest.approx(34.6, rel=1e-9) and k2[0] == pytest.approx(1.347, rel=1e-9)


def test_the_sensor_mass_is_air_per_cycle_and_cylinder():
    # 100 kg/h at 2000 rpm on 4 cylinders: 100/3600 kg/s over 2000/120 cycles/s and 4 cylinders
    assert air_per_cycle_kg(100.0, 2000.0, 4) == pytest.approx(100 / 3600 / (2000 / 120) / 4)


def test_the_rescaled_mass_matches_recomputing_draper():
    from resotherm.stages.trapped_mass import draper_temperature_K

    f, lam = np.array([6000.0, 7000.0]), 1.6
    T1 = draper_temperature_K(f, 0.0735, BESSEL_10, 286.0, lam, iterations=20)
    Tc = draper_temperature_K(f, 0.0735, 1.2 * BESSEL_10, 286.0, lam, iterations=20)
    m1 = 1.0 / T1  # m = pV/(RT) for fixed p V R
    np.testing.assert_allclose(_rescaled_mass(m1, T1, lam, 1.2, iterations=20), 1.0 / Tc, rtol=1e-6)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """One engine (never used elsewhere), a reference campaign with EGR closed and a held-out one
    with EGR nominal and another seed."""
    d = tmp_path_factory.mktemp("chain")
    # a cell without the laboratory meters (0x304): the calibration's reference is the hot film + lambda
    opts = dict(test="steady", points=6, window_s=2.5, settle_s=1.5, engine="held-out-engine-5", lab_meters=False)
    simulate(SimulationOptions(out=d / "ref.mcap", egr_mode="closed", seed=11, **opts))
    simulate(SimulationOptions(out=d / "eval.mcap", egr_mode="nominal", seed=12, **opts))
    runner = CliRunner()
    res = runner.invoke(app, ["calibrate", str(d / "ref.mcap"), "--out", str(d / "cal.yaml"), "--cache", str(d / "cache")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", str(d / "eval.mcap"), str(d / "ref.mcap"), "--out", str(d / "res"), "--calibration", str(d / "cal.yaml"),
                              "--cache", str(d / "cache"), "--quiet"])
    assert res.exit_code == 0, res.output
    return d


def in_windows(d, stem):
    cycles = pl.read_parquet(d / "res" / stem / "cycles.parquet")
    truth = pl.read_parquet(d / f"{stem}.truth.parquet")
    windows = pl.read_parquet(d / "res" / stem / "windows.parquet")
    j = cycles.drop("egr_fraction", strict=False).join(
        truth.select("cylinder", "cycle", "mass_true_kg", "t_exh_cyl_true_K", "egr_fraction"), on=["cylinder", "cycle"])
    return j.join_where(windows.select("point_id", "t_start_s", "t_end_s"), pl.col("t_s") >= pl.col("t_start_s"),
                        pl.col("t_s") <= pl.col("t_end_s"))


def test_calibration_file_carries_units_recordings_and_fit_statistics(campaign):
    doc = yaml.safe_load((campaign / "cal.yaml").read_text())
    assert doc["stage_params"]["trapped_mass"]["k_b_factor"] > 1.0
    assert doc["resonance"]["k_b_factor"]["unit"] == "-"
    assert doc["recordings"][0]["used"] and len(doc["recordings"][0]["sha256"]) == 64
    fit = doc["resonance"]["fit"]
    assert fit["windows"] == 6 and fit["cycles"] > 300 and 0.0 < fit["residual_mad"] < 0.05
    assert doc["resonance"]["reference_source"] == "hot_film" and doc["resonance"]["k_b_factor_u"]["value"] > 0.0


def test_calibrated_mass_on_a_held_out_recording_with_egr(campaign):
    j = in_windows(campaign, "eval")
    manifest = (campaign / "res" / "eval" / "manifest.json").read_text()
    assert '"calibrated": true' in manifest
    # Against the truth itself: calibrated on the hot film, the mass carries the hot film's error, and the
    # calibration says how large it may be (the factor's stated 95 % interval, the mass going as k_b^exponent)
    doc = yaml.safe_load((campaign / "cal.yaml").read_text())
    u = doc["resonance"]["k_b_factor_u"]
    assert abs((j["mass_kg"] / j["mass_true_kg"]).median() - 1.0) <= 1.96 * u["mass_exponent"] * u["value"]
    # the hot-film + lambda comparator cannot see EGR: its error grows with the EGR rate
    per_point = j.group_by("point_id").agg(pl.col("egr_fraction").mean(),
                                           (pl.col("mass_sensor_kg") / pl.col("mass_true_kg") - 1.0).median().alias("e"))
    low, high = per_point.filter(pl.col("egr_fraction") < 0.02), per_point.filter(pl.col("egr_fraction") > 0.1)
    assert low.height and high.height
    assert high["e"].mean() < low["e"].mean() - 0.05
    assert j["resonance_valid"].mean() > 0.7


def test_speed_density_with_the_identified_ve_table_sees_the_egr(campaign):
    doc = yaml.safe_load((campaign / "cal.yaml").read_text())
    ve = doc["volumetric_efficiency"]
    assert ve["identified"] and len(doc["stage_params"]["speed_density"]["ve_coefficients"]) == len(ve["terms"])
    assert ve["rms_residual"] < 0.02  # the VE of 6 windows fitted with 5 terms: nearly exact by construction
    j = in_windows(campaign, "eval").filter(pl.col("mass_speed_density_kg").is_not_null())
    per_point = j.group_by("point_id").agg(pl.col("egr_fraction").mean(),
                                           (pl.col("mass_speed_density_kg") / pl.col("mass_true_kg")).median().alias("r"))
    # the intake density includes the recirculated gas: unlike the hot film, its error does not fall with EGR (it
    # shares the hot film's gain through the VE table, one factor for every point, plus the VE table's own error)
    assert per_point["r"].max() - per_point["r"].min() < 0.08


def test_the_outlier_stage_flags_spikes_and_misfires_and_spares_clean_cycles(tmp_path):
    out = tmp_path / "faulty.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=8.0, seed=24, faults=("spikes=0.5", "misfire=0.04")))
    res = CliRunner().invoke(app, ["run", str(out), "--out", str(tmp_path / "r"), "--no-cache", "--quiet"])
    assert res.exit_code == 0, res.output
    cycles = pl.read_parquet(tmp_path / "r" / "faulty" / "cycles.parquet")
    truth = pl.read_parquet(tmp_path / "faulty.truth.parquet")
    j = cycles.join(truth.select("cylinder", "cycle", "spikes", "misfire", "poorly_excited"), on=["cylinder", "cycle"])
    # a spike spoils the resonance only inside its analysis window (issue 31): the cycles whose window holds one
    # are outliers, and a spike elsewhere in the block leaves the cycle alone
    in_window = j["spikes_in_window"] > 0
    injected = in_window | j["misfire"]
    assert in_window.sum() > 5 and (j["spikes"] > 0).sum() > 3 * in_window.sum()  # most spikes fall outside the window
    assert (j.filter(in_window)["spikes"] > 0).all()  # the window's count finds only injected spikes
    assert j.filter(injected)["outlier"].mean() >= 0.95  # the 95 %
    clean = j.filter(~injected & ~pl.col("poorly_excited"))
    assert clean["outlier"].mean() <= 0.02  # and at most 2 % false positives, among them the cycles spiked elsewhere
    # the cycle after a misfire traps the misfire's cold residual: truly more mass (median +3 % on this engine),
    # which the raw mass follows; it is not a jump (before the rule, 6 of these 7 false positives were such cycles)
    truth_mass = truth.sort("cylinder", "cycle").with_columns(
        pl.col("misfire").shift(1).over("cylinder").fill_null(False).alias("after_misfire"),
        (pl.col("mass_true_kg") / pl.col("mass_true_kg").median().over("cylinder")).alias("rel"))
    after = clean.join(truth_mass.select("cylinder", "cycle", "after_misfire", "rel"), on=["cylinder", "cycle"]).filter(
        pl.col("after_misfire"))
    assert after.height >= 5 and after["rel"].median() > 1.02
    assert (after["invalid_reason"].fill_null("") != "jump").all()


def test_a_one_sample_spike_is_counted_and_the_resonance_is_not():
    from resotherm.stages.cycle_metrics import spike_count

    theta = -360.0 + 0.1 * np.arange(7200)
    t = np.arange(7200) * 0.06 / 7200
    p = 5.0 + np.where(theta > 0, 2.0 * np.sin(2 * np.pi * 10000.0 * t), 0.0)  # a hard 2 bar ring at 10 kHz
    assert spike_count(p[None, :], 5.0)[0] == 0
    p[4000] += 3.0
    assert spike_count(p[None, :], 5.0)[0] >= 1


def test_the_filters_noise_gain_is_the_one_its_uncertainty_assumes():
    rng = np.random.default_rng(2)
    a = 0.6
    m_raw = 1.0 + 0.01 * rng.standard_normal(200_000)
    _, _, filt, _ = reject_and_filter(m_raw, np.full(m_raw.size, a), np.zeros(m_raw.size, bool), np.ones(m_raw.size),
                                     np.zeros(m_raw.size), {})
    # a first-order filter with constant a leaves sqrt((1 - a) / (1 + a)) of white noise
    assert filt[1000:].std() / 0.01 == pytest.approx(np.sqrt((1 - a) / (1 + a)), rel=0.02)  # 2 %: 200k samples


def test_a_row_reduction_gives_nan_for_empty_rows_without_touching_the_warning_filters():
    """The rows stages run two cylinders at a time in threads: their NaN reductions must not need
    ``warnings.catch_warnings`` (not thread-safe), and must equal NumPy's where a row holds a number."""
    import warnings

    from resotherm.stages.tables import by_row

    x = np.array([[1.0, np.nan, 3.0, 10.0], [np.nan] * 4, [2.0, 2.0, np.nan, np.inf]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        median, mean = by_row(np.nanmedian, x), by_row(np.nanmean, x)
        assert np.isnan(by_row(np.nanmean, np.zeros((3, 0)))).all()
    np.testing.assert_array_equal(median[[0, 2]], np.nanmedian(x[[0, 2]], axis=1))
    np.testing.assert_array_equal(mean[[0, 2]], np.nanmean(x[[0, 2]], axis=1))
    assert np.isnan(median[1]) and np.isnan(mean[1])


def test_the_running_median_starts_from_the_first_valid_mass_not_from_zeros():
    from resotherm.stages.filtered_mass import running_reference

    m = np.array([np.nan, 5.0, np.nan, 1.00, 1.02, 0.98, 1.01, 0.99, 1.03])
    valid = np.array([False, False, False, True, True, True, True, True, True])
    ref, history = running_reference(m, valid, None, 9)
    np.testing.assert_allclose(ref[:3], np.full(3, 1.0))  # before it, the first valid mass too (those cycles are invalid)
    np.testing.assert_allclose(ref[3:], np.full(6, 1.0))  # the window holds the first valid mass, so no jump at once
    assert np.abs(m[3:] / ref[3:] - 1.0).max() < 0.031
    # in chunks, a chunk with nothing valid leaves the window unset: the same numbers from the first valid cycle on
    head, h1 = running_reference(m[:3], valid[:3], None, 9)
    assert h1 is None and np.isnan(head).all()
    tail, h2 = running_reference(m[3:], valid[3:], h1, 9)
    np.testing.assert_array_equal(tail, ref[3:])
    np.testing.assert_array_equal(h2, history)


def test_the_volumetric_efficiency_test_allows_for_the_k_b_the_mass_check_allows():
    """Uncalibrated, the raw mass is read with the flat chamber's root, 0.50-1.0 of the truth as the chamber's k_b lies
    anywhere in k_b_range: a raw volumetric efficiency of 0.45 is then a bowl, not an implausible cycle (on a declared
    engine 40 % of the cycles were rejected so). Calibrated (the band 2 % wide), the same 0.45 is implausible."""
    from test_any_engine import geometry

    from resotherm.stages.filtered_mass import FilteredMassParams, filtered_mass
    from resotherm.stages.physics import gas
    from resotherm.stages.tables import INTAKE_TEMP_TC_DEGC

    engine = geometry(100.0)
    n = 40
    rho = 1.5e5 / (gas.R_AIR_J_PER_KG_K * 320.0)
    m = np.full(n, 0.45 * rho * engine.swept_volume_m3)  # raw ve 0.45
    table, signal = INTAKE_TEMP_TC_DEGC
    can = {table: pl.DataFrame({"t_s": [0.0, 100.0], signal: [320.0 - gas.ZERO_CELSIUS_K] * 2})}
    cycles = pl.DataFrame({"cylinder": [1] * n, "cycle": np.arange(n), "p_int_bar": [1.5] * n, "speed_rpm": [1500.0] * n,
                           "spike_count": [0] * n})
    reasons = {}
    for label, (lo, hi) in {"uncalibrated": (1.0, (2.6 / BESSEL_10) ** 2), "calibrated": (0.98**2, 1.02**2)}.items():
        mass = pl.DataFrame({"cylinder": [1] * n, "cycle": np.arange(n), "t_s": np.arange(n) * 0.08, "mass_raw_kg": m,
                             "mass_raw_lo_kg": m * lo, "mass_raw_hi_kg": m * hi, "resonance_valid": [True] * n,
                             "resonance_reason": [None] * n, "quality": [0.2] * n, "mass_raw_u_kg": m * 0.01,
                             "spikes_in_window": [0] * n}, schema_overrides={"resonance_reason": pl.String})
        out = filtered_mass(mass, cycles, can, engine, FilteredMassParams())["mass"]
        reasons[label] = set(out["invalid_reason"].to_list())
    assert reasons["uncalibrated"] == {None}
    assert reasons["calibrated"] == {"volumetric_efficiency"}
