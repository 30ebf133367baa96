"""A simulated recording agrees with its own truth files through the gas law and the contract."""

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader

from resotherm.ingest import contract
from resotherm.recordings.simulator.engine import hidden_constants
from resotherm.recordings.simulator.writer import SimulationOptions, simulate, truth_paths
from resotherm.stages.physics import geometry


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "free.mcap"
    record = simulate(SimulationOptions(test="free", out=out, duration_s=6.0, engine="truth-engine", seed=3))
    return out, record


def read_blocks(path):
    Pressure = contract.contract_message_classes()[contract.PRESSURE_SCHEMA]
    rows = []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[contract.PRESSURE_TOPIC]):
            m = Pressure.FromString(message.data)
            rows.append((m.cylinder, m.cycle, np.frombuffer(m.samples, "<f4")))
    return rows


def test_truth_mass_equals_the_gas_law_of_the_recorded_trace(recording):
    out, _ = recording
    truth = pl.read_parquet(truth_paths(out)["truth"]).sort(["cylinder", "cycle"])
    blocks = {(c, k): s for c, k, s in read_blocks(out)}
    h = hidden_constants("truth-engine")
    g_bore, g_stroke, g_conrod, cr, evo = 0.0735, 0.0883, 0.1405, 17.0, 150.0
    theta = -360.0 + 0.1 * np.arange(7200)
    near_evo = np.abs(theta - evo) <= 1.0
    V = geometry.cylinder_volume_m3(theta[near_evo], g_bore, g_stroke, g_conrod, cr)
    ratios = []
    for row in truth.iter_rows(named=True):
        samples = blocks[(row["cylinder"], row["cycle_counter"])]
        # undo the piezo chain: offset (truth) and gain (hidden); the in-block drift is < 0.01 bar
        p_Pa = (samples[near_evo] - row["offset_bar"]) / h.gain[row["cylinder"] - 1] * 1e5
        m = np.mean(p_Pa * V) / (row["r_evo_J_per_kg_K"] * row["t_evo_true_K"])
        ratios.append(m / row["mass_true_kg"])
    ratios = np.array(ratios)
    # the resonance (up to ~0.1 bar on ~5 bar at EVO) and noise scatter single cycles by a few %
    assert np.median(np.abs(ratios - 1.0)) < 0.005
    assert np.quantile(np.abs(ratios - 1.0), 0.95) < 0.03


def test_truth_tables_have_the_promised_columns(recording):
    out, record = recording
    paths = truth_paths(out)
    truth = pl.read_parquet(paths["truth"])
    for col in ("cylinder", "cycle", "t_s", "mass_true_kg", "t_evo_true_K", "t_exh_cyl_true_K"):
        assert col in truth.columns
    series = pl.read_parquet(paths["series"])
    for col in ("t_s", "t_turbine_true_K", "t_turbine_thermocouple_K", "mdot_exh_true_kg_s"):
        assert col in series.columns
    assert truth.height == record["counts"]["pressure"]
    # cycles count per cylinder from 0, t_s from the first message
    for cyl in range(1, 5):
        cycles = truth.filter(pl.col("cylinder") == cyl)["cycle"].to_numpy()
        np.testing.assert_array_equal(np.sort(cycles), np.arange(cycles.size))
    assert truth["t_s"].min() >= 0.0
    assert series["t_s"].min() == pytest.approx(0.0, abs=0.011)
    # mass flow through the exhaust is what four cylinders push out: m n / 120 each
    mid = series.filter((pl.col("t_s") > 2.0) & (pl.col("t_s") < 5.0))
    per_cycle = truth["mass_exhausted_kg"].mean()
    assert mid["mdot_exh_true_kg_s"].mean() == pytest.approx(4 * per_cycle * 2000.0 / 120.0, rel=0.02)
    # the thermocouple lags the gas and, settled at a constant point, reads below it: its sheath conducts to a boss
    # that the cell cools and radiates to a wall cooler than the gas (a few per cent for the cell's 3 mm probe)
    gas, tc = mid["t_turbine_true_K"].mean(), mid["t_turbine_thermocouple_K"].mean()
    assert 0.0 < gas - tc < 0.08 * gas


def test_truth_cycles_count_from_zero_when_recording_starts_late(tmp_path):
    out = tmp_path / "late.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=1.0, start_s=2.0))
    truth = pl.read_parquet(truth_paths(out)["truth"])
    for cyl in range(1, 5):
        cycles = truth.filter(pl.col("cylinder") == cyl)["cycle"].to_numpy()
        np.testing.assert_array_equal(np.sort(cycles), np.arange(cycles.size))
    assert truth["t_s"].min() >= 0.0 and truth["t_true_s"].min() >= 0.0


def test_truth_exhaust_columns_mean_what_the_simulator_says(recording):
    """The exhaust truth of a warm free test: the blow-down gas (t_exp) cools through the runners (t_st) to the turbine
    (t_turbine_true); the manifold's mean wall (t_wall2) and the housing lie between the gas and the cell."""
    out, _ = recording
    series = pl.read_parquet(truth_paths(out)["series"])
    mid = series.filter((pl.col("t_s") > 2.0) & (pl.col("t_s") < 5.0))
    for col in ("t_exp_true_K", "t_st_true_K", "t_wall2_true_K", "t_housing_true_K"):
        assert col in series.columns
    exp, st, ti = (mid[c].mean() for c in ("t_exp_true_K", "t_st_true_K", "t_turbine_true_K"))
    assert exp > st > ti
    assert 320.0 < mid["t_wall2_true_K"].mean() < ti and 320.0 < mid["t_housing_true_K"].mean() < ti
    # blow-down gas: the cycles' mass-averaged temperature, hotter than the 250-300 deg mean the estimator reads
    truth = pl.read_parquet(truth_paths(out)["truth"])
    assert truth["t_exh_massavg_true_K"].mean() > truth["t_exh_cyl_true_K"].mean()
    assert exp == pytest.approx(truth["t_exh_massavg_true_K"].mean(), rel=0.03)


def test_wltp_starts_with_a_cold_exhaust(tmp_path):
    """The WLTP is a cold start: the manifold wall, the housing and the thermocouple begin at the cell's ambient."""
    out = tmp_path / "cold.mcap"
    simulate(SimulationOptions(test="wltp", out=out, duration_s=4.0, engine="truth-engine", seed=3))
    series = pl.read_parquet(truth_paths(out)["series"]).sort("t_s")
    first = series.row(0, named=True)
    for col in ("t_wall2_true_K", "t_housing_true_K", "t_turbine_thermocouple_K"):
        assert 285.0 < first[col] < 310.0, col
    assert series["t_turbine_true_K"].max() > 350.0  # the gas is hot from the first cycles, the walls are not
