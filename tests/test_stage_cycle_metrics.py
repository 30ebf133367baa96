"""Cycle metrics and pegging: closed forms, then the simulator's truth."""

import numpy as np
import polars as pl
import pytest

from resotherm.ingest.recording import PressureBatch, Recording
import resotherm.stages.cycle_metrics as cycle_metrics_module
from resotherm.recordings import SAMPLES_DIR
from resotherm.stages.cycle_metrics import CycleMetricsParams, cycle_metrics, imep, polytropic_offset_bar, spike_count
from resotherm.stages.pegging import PeggingParams, pegging
from resotherm.stages.physics.geometry import EngineGeometry

ENGINE = EngineGeometry.from_metadata({"cylinders": "4", "bore_mm": "73.5", "stroke_mm": "88.3", "conrod_mm": "140.5",
                                       "compression_ratio": "17", "firing_order": "1-3-4-2", "evo_deg": "150",
                                       "ivc_deg": "-150"})
THETA = -360.0 + 0.1 * np.arange(7200)
V = ENGINE.volume_m3(THETA)


def test_imep_of_a_constant_pressure_is_zero_and_of_a_rectangle_is_its_height():
    assert imep(np.full((1, THETA.size), 3e5), V, ENGINE.swept_volume_m3)[0] == pytest.approx(0.0, abs=1e-6)
    # an ideal loop: 10 bar while the piston goes down on expansion (0..180), 1 bar elsewhere
    p = np.where((THETA >= 0) & (THETA < 180), 10e5, 1e5)[None, :]
    assert imep(p, V, ENGINE.swept_volume_m3)[0] == pytest.approx(9e5, rel=2e-3)  # the steps fall between samples


def test_polytropic_offset_is_recovered_from_an_exact_polytrope():
    sel = (THETA >= -100) & (THETA <= -60)
    p = 2.0 * (V[sel] / V[sel][0]) ** -1.36 + np.array([[0.7], [-0.3]])
    np.testing.assert_allclose(polytropic_offset_bar(p, V[sel], 1.36), [0.7, -0.3], atol=1e-10)


def _spikes_by_definition(p: np.ndarray, threshold_bar: float) -> np.ndarray:
    """spike_count's definition over every sample (its docstring), not only where the threshold is crossed."""
    d2 = p[:, 2:] + p[:, :-2] - 2.0 * p[:, 1:-1]
    big = np.abs(d2) > threshold_bar
    total = np.zeros_like(d2)
    total[:, 1:-1] = d2[:, :-2] + d2[:, 1:-1] + d2[:, 2:]
    alone = big & (np.abs(total) < 0.5 * np.abs(d2))
    alone[:, [0, -1]] = big[:, [0, -1]]
    return np.count_nonzero(alone, axis=1)


@pytest.mark.parametrize("rows_at_a_time", [3, 32])
def test_spike_count_is_its_definition_on_random_blocks(monkeypatch, rows_at_a_time):
    """Random walks with spikes, NaN samples and rows as short as three samples, in single and double precision,
    taken a few rows at a time (a batch's rows fall into several groups, the last one short) or all at once."""
    monkeypatch.setattr(cycle_metrics_module, "SPIKE_ROWS", rows_at_a_time)
    rng = np.random.default_rng(7)
    for trial in range(200):
        n, m = int(rng.integers(1, 20)), int(rng.integers(3, 300))
        p = np.cumsum(rng.normal(0.0, 0.3, (n, m)), axis=1).astype(np.float32 if trial % 2 else np.float64)
        where = rng.integers(0, n * m, int(rng.integers(0, 20)))
        p.flat[where] += rng.normal(0.0, 20.0, where.size)
        if trial % 5 == 0:
            p.flat[rng.integers(0, n * m, 3)] = np.nan
        for threshold in (0.5, 2.0, 10.0):
            np.testing.assert_array_equal(spike_count(p, threshold), _spikes_by_definition(p, threshold))


def test_parameters_are_validated():
    with pytest.raises(ValueError):
        CycleMetricsParams(polytropic_window_deg=(-60.0, -100.0))
    with pytest.raises(ValueError):
        CycleMetricsParams(smoothing_deg=-1.0)
    with pytest.raises(ValueError):
        CycleMetricsParams(nonsense=1)


@pytest.fixture(scope="module")
def sample_tables():
    rec = Recording(SAMPLES_DIR / "steady-2pt.mcap", batch_cycles=50)
    parts = [pl.DataFrame(cycle_metrics(b, ENGINE, CycleMetricsParams())) for b in rec.stream()]
    cycles = pl.concat(parts)
    truth = pl.read_parquet(SAMPLES_DIR / "steady-2pt.truth.parquet")
    return rec, cycles, truth


def test_imep_and_pegging_match_the_simulators_truth(sample_tables):
    rec, cycles, truth = sample_tables
    table = pegging(cycles, rec.can_tables(), {"first_log_time_ns": rec.first_log_time_ns}, PeggingParams())["cycles"]
    assert set(table["pegging"].to_list()) == {"intake"}
    j = table.join(truth.select("cylinder", "cycle", "t_s", pl.col("imep_bar").alias("imep_true"),
                                pl.col("offset_bar").alias("offset_true")), on=["cylinder", "cycle"])
    assert j.height == truth.height  # every cycle, numbered from 0 per cylinder like the truth
    np.testing.assert_allclose(j["t_s"], j["t_s_right"], atol=1e-9)
    # IMEP carries the transducer's gain error (+-1 %) and noise: 0.2 bar on up to 17 bar
    assert (j["imep_bar"] - j["imep_true"]).abs().max() < 0.25
    # intake pegging: within 0.03 bar of the true charge-amplifier offset (manifold vs cylinder at BDC)
    assert (j["offset_bar"] - j["offset_true"]).abs().median() < 0.03
    poly = pegging(cycles, {}, {"first_log_time_ns": rec.first_log_time_ns}, PeggingParams())["cycles"]
    assert set(poly["pegging"].to_list()) == {"polytropic"}
    jp = poly.join(truth.select("cylinder", "cycle", pl.col("offset_bar").alias("offset_true")), on=["cylinder", "cycle"])
    assert (jp["offset_bar"] - jp["offset_true"]).abs().median() < 0.15  # polytrope and heat loss: less exact


def test_intake_pegging_without_can_is_an_error(sample_tables):
    rec, cycles, _ = sample_tables
    with pytest.raises(ValueError, match="needs CAN intake pressure"):
        pegging(cycles, {}, {"first_log_time_ns": 0}, PeggingParams(reference="intake"))


def test_pmax_is_taken_on_the_smoothed_trace():
    p = np.zeros((1, THETA.size))
    p[0, 3600:3700] = 50.0  # a plateau
    p[0, 3650] = 80.0  # a one-sample spike the 1 deg average must flatten
    batch = PressureBatch(1, -360.0, 0.1, np.array([5]), np.array([0]), np.array([0.06]), np.array([False]),
                          p.astype(np.float32))
    out = cycle_metrics(batch, ENGINE, CycleMetricsParams())
    assert out["pmax_raw_bar"][0] < 55.0
    assert 0.0 <= out["pmax_angle_deg"][0] <= 10.0
    assert out["speed_rpm"][0] == pytest.approx(2000.0)
