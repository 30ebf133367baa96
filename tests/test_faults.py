"""Every injected fault is detectable, exactly, from the file against the simulator's own record.

The file is read with plain ``mcap`` / ``google.protobuf`` / ``cantools`` (the schema and the
DBC come from the file itself), as in ``test_conformance.py``; the record is what
``simulate`` returns and writes to ``FILE.sim.json``; the truth is ``FILE.truth*.parquet``.
"""

from __future__ import annotations

import json
from collections import Counter
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import polars as pl
import pytest
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from plain_mcap import (
    ALIVE_COUNTER_IDS,
    CAN_PERIOD_S,
    CAN_TOPIC,
    MCAP_MAGIC,
    PRESSURE_TOPIC,
    attached_dbc,
    message_class,
    read_recording,
)
from resotherm.recordings.simulator.writer import SimulationOptions, simulate, truth_paths

LAMBDA_WARMUP_S = 0.0  # a warm engine's wide-band sensor is valid from the first frame (45 s after a cold start)


# ---------------------------------------------------------------- reading
def pressure_table(rec: SimpleNamespace) -> SimpleNamespace:
    """Per pressure block in file order: cylinder, cycle counter, log time (ns), duration."""
    cls = message_class(rec, PRESSURE_TOPIC)
    blocks = [cls.FromString(m.data) for m in rec.messages[PRESSURE_TOPIC]]
    return SimpleNamespace(cylinder=np.array([b.cylinder for b in blocks]),
                           cycle=np.array([b.cycle for b in blocks], dtype=np.int64),
                           duration_s=np.array([b.duration_s for b in blocks]),
                           log_time=np.array([m.log_time for m in rec.messages[PRESSURE_TOPIC]], dtype=np.int64))


def can_table(rec: SimpleNamespace) -> SimpleNamespace:
    """Per CAN frame in file order: id, log time (ns), and a decoder from the attached DBC."""
    cls = message_class(rec, CAN_TOPIC)
    frames = [cls.FromString(m.data) for m in rec.messages[CAN_TOPIC]]
    db = attached_dbc(rec)
    first = min(m.log_time for msgs in rec.messages.values() for m in msgs)
    return SimpleNamespace(db=db, frames=frames, ids=np.array([fr.id for fr in frames]),
                           log_time=np.array([m.log_time for m in rec.messages[CAN_TOPIC]], dtype=np.int64),
                           first_log_time=first)


def signal(can: SimpleNamespace, frame_id: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame time s since the file's first message, decoded physical value) of one signal."""
    sel = np.flatnonzero(can.ids == frame_id)
    values = np.array([can.db.decode_message(frame_id, can.frames[i].data, decode_choices=False)[name] for i in sel],
                      dtype=float)
    return (can.log_time[sel] - can.first_log_time) * 1e-9, values


def true_time_s(rec: SimpleNamespace, log_time_ns: np.ndarray) -> np.ndarray:
    """Seconds since the test's start (``started_at`` of the ``test`` metadata: the simulator's t = 0)."""
    started = datetime.fromisoformat(rec.metadata["test"]["started_at"].replace("Z", "+00:00"))
    return (np.asarray(log_time_ns, dtype=np.int64) - int(started.timestamp()) * 1_000_000_000) * 1e-9


# ---------------------------------------------------------------- recordings
def _simulate(out: Path, name: str, **kw) -> SimpleNamespace:
    path = out / f"{name}.mcap"
    record = simulate(SimulationOptions(out=path, **kw))
    return SimpleNamespace(path=path, record=record, paths=truth_paths(path))


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def healthy(out):
    return _simulate(out, "healthy", test="free", duration_s=8.0)


@pytest.fixture(scope="module")
def can_gap(out):
    # 16 s: a gap (starting within 10-90 % of the recording, up to 1.5 s long) ends before the
    # recording does, so every lost frame lies between two received ones
    sim = _simulate(out, "can-gap", test="free", duration_s=16.0, faults=("can-gap",))
    sim.rec = read_recording(sim.path)
    sim.can = can_table(sim.rec)
    return sim


@pytest.fixture(scope="module")
def unknown_id(out):
    sim = _simulate(out, "unknown-id", test="free", duration_s=8.0, faults=("unknown-can-id",))
    sim.rec = read_recording(sim.path)
    sim.can = can_table(sim.rec)
    return sim


@pytest.fixture(scope="module")
def clock_step(out):
    sim = _simulate(out, "clock-step", test="free", duration_s=8.0, faults=("clock-step",))
    sim.rec = read_recording(sim.path)
    sim.pressure = pressure_table(sim.rec)
    sim.can = can_table(sim.rec)
    return sim


@pytest.fixture(scope="module")
def truncated(out):
    return _simulate(out, "truncate", test="free", duration_s=8.0, faults=("truncate",))


@pytest.fixture(scope="module")
def motored(out):
    return _simulate(out, "misfire", test="free", duration_s=8.0, faults=("misfire=1.0",))


@pytest.fixture(scope="module")
def spiky(out):
    return _simulate(out, "spikes", test="free", duration_s=8.0, faults=("spikes",))


@pytest.fixture(scope="module")
def sensor_faults(out):
    """60 s with a fast thermocouple drift (0.5 K/s: 15-20 K by the end) and a lambda-sensor fault.

    The two faults touch different CAN signals (0x300 TurbineInletTemp, 0x303 Lambda/SensorStatus).
    """
    sim = _simulate(out, "sensor-faults", test="free", duration_s=60.0,
                    faults=("thermocouple-drift=0.5", "lambda-fault"))
    sim.rec = read_recording(sim.path)
    sim.can = can_table(sim.rec)
    return sim


def truth(sim) -> pl.DataFrame:
    return pl.read_parquet(sim.paths["truth"])


# ---------------------------------------------------------------- the record itself
def test_sim_json_holds_the_returned_record(can_gap):
    on_disk = json.loads(can_gap.paths["sim"].read_text())
    assert on_disk == json.loads(json.dumps(can_gap.record))
    assert on_disk["faults"] == ["can-gap"]


# ---------------------------------------------------------------- can-gap
def _missing_by_time(t_ns: np.ndarray, period: float) -> int:
    """Frames missing between received frames: round(dt / period) - 1 per interval."""
    return int(np.sum(np.rint(np.diff(t_ns) * 1e-9 / period).astype(int) - 1))


@pytest.mark.parametrize("frame_id", sorted(CAN_PERIOD_S), ids=hex)
def test_can_gap_missing_frames_from_time_gaps_equal_recorded_drops(can_gap, frame_id):
    t = can_gap.can.log_time[can_gap.can.ids == frame_id]
    assert _missing_by_time(t, CAN_PERIOD_S[frame_id]) == can_gap.record["can_gap"]["dropped_frames"][f"0x{frame_id:X}"]


@pytest.mark.parametrize("frame_id", sorted(CAN_PERIOD_S), ids=hex)
def test_can_gap_expected_minus_received_count_equals_recorded_drops(can_gap, frame_id):
    period = CAN_PERIOD_S[frame_id]
    t = true_time_s(can_gap.rec, can_gap.can.log_time[can_gap.can.ids == frame_id])
    duration = can_gap.record["duration_s"]
    # nothing lost at the edges: the first frame within one period (+20 % jitter) of t = 0,
    # the last within one period of the end; so the expected count follows from the span
    assert t[0] < 1.2 * period and t[-1] > duration - 1.2 * period
    expected = 1 + int(round((t[-1] - t[0]) / period))
    assert expected - t.size == can_gap.record["can_gap"]["dropped_frames"][f"0x{frame_id:X}"]
    assert t.size == can_gap.record["can_frames"][f"0x{frame_id:X}"]


@pytest.mark.parametrize("frame_id", ALIVE_COUNTER_IDS, ids=hex)
def test_can_gap_alive_counter_jumps_agree_with_time_gaps(can_gap, frame_id):
    t, counter = signal(can_gap.can, frame_id, "AliveCounter")
    counter = counter.astype(int)
    by_counter = (counter[1:] - counter[:-1] - 1) % 16
    by_time = np.rint(np.diff(t) / CAN_PERIOD_S[frame_id]).astype(int) - 1
    # the 4-bit counter aliases gaps of 16 frames or more: it agrees modulo 16, interval by interval
    assert np.array_equal(by_counter, by_time % 16)
    assert by_counter.sum() > 0  # the fault did drop frames of this id
    # the bus gaps are 25-150 frames long at 10 ms: the counter alone undercounts them
    if CAN_PERIOD_S[frame_id] == 0.010:
        assert by_counter.sum() < can_gap.record["can_gap"]["dropped_frames"][f"0x{frame_id:X}"]


def test_can_gap_gaps_lie_on_the_recorded_bus(can_gap):
    for t0, t1, ids in can_gap.record["can_gap"]["gaps"]:
        ids = {int(i, 16) for i in ids}
        assert len({fid >= 0x300 for fid in ids}) == 1  # one bus
        for fid in CAN_PERIOD_S:
            t = true_time_s(can_gap.rec, can_gap.can.log_time[can_gap.can.ids == fid])
            inside = np.count_nonzero((t >= t0) & (t < t1))
            if fid in ids:
                assert inside == 0, hex(fid)
            else:
                assert inside > 0 or (t1 - t0) < CAN_PERIOD_S[fid] * 1.2, hex(fid)


# ---------------------------------------------------------------- unknown-can-id
def test_unknown_can_id_frames_per_id_equal_record(unknown_id):
    dbc_ids = {m.frame_id for m in unknown_id.can.db.messages}
    foreign = Counter(f"0x{fid:X}" for fid in unknown_id.can.ids.tolist() if fid not in dbc_ids)
    assert dict(foreign) == unknown_id.record["unknown_can_id"]["frames"]
    assert sum(foreign.values()) > 0


def test_unknown_can_id_leaves_dbc_frames_complete(unknown_id):
    counts = Counter(f"0x{fid:X}" for fid in unknown_id.can.ids.tolist() if fid in CAN_PERIOD_S)
    assert dict(counts) == unknown_id.record["can_frames"]


# ---------------------------------------------------------------- clock-step
def _backward_jumps(p: SimpleNamespace, cylinder: int, by_cycle: bool = False):
    """Blocks of one cylinder (file order, or by cycle counter), their log-time steps, the negative ones."""
    sel = np.flatnonzero(p.cylinder == cylinder)
    if by_cycle:
        sel = sel[np.argsort(p.cycle[sel], kind="stable")]
    dt = np.diff(p.log_time[sel])
    neg = np.flatnonzero(dt < 0)
    return sel, dt, neg


@pytest.mark.parametrize("cylinder", [1, 2, 3, 4])
def test_clock_step_pressure_log_time_goes_back_once_by_the_step_in_file_order(clock_step, cylinder):
    p, step = clock_step.pressure, clock_step.record["clock_step"]
    sel, dt, neg = _backward_jumps(p, cylinder)
    assert neg.size == 1, f"log time goes backwards {neg.size} times: {dt[neg] * 1e-9}"
    spacing = np.median(dt[dt > 0]) * 1e-9  # one block period of this cylinder (60 ms at 2000 rpm)
    # the jump is the step plus the block spacing; 0.1 s: far below the step (2.5 s), above any
    # cycle-to-cycle variation of the spacing at constant speed
    assert dt[neg[0]] * 1e-9 == pytest.approx(step["step_s"] + spacing, abs=0.1)
    # the first block after the step is logged within one block period of the recorded step time
    assert abs(p.log_time[sel[neg[0] + 1]] - step["log_time_ns"]) * 1e-9 <= spacing


@pytest.mark.parametrize("cylinder", [1, 2, 3, 4])
def test_clock_step_file_keeps_acquisition_order_cycle_counter_steps_by_one(clock_step, cylinder):
    """A logger whose clock steps still writes blocks in the order it acquired them."""
    p = clock_step.pressure
    cycles = p.cycle[p.cylinder == cylinder]
    assert np.all(np.diff(cycles) == 1), sorted(set(np.diff(cycles).tolist()))


@pytest.mark.parametrize("cylinder", [1, 2, 3, 4])
def test_clock_step_in_cycle_order_log_time_goes_back_once_by_the_step(clock_step, cylinder):
    p, step = clock_step.pressure, clock_step.record["clock_step"]
    sel, dt, neg = _backward_jumps(p, cylinder, by_cycle=True)
    assert neg.size == 1
    spacing = np.median(dt[dt > 0]) * 1e-9
    # exact up to the ns rounding of log times and the spacing's cycle-to-cycle variation (< 1 ms)
    assert dt[neg[0]] * 1e-9 == pytest.approx(step["step_s"] + spacing, abs=1e-3)
    assert abs(p.log_time[sel[neg[0] + 1]] - step["log_time_ns"]) * 1e-9 <= spacing


@pytest.mark.parametrize("frame_id", ALIVE_COUNTER_IDS, ids=hex)
def test_clock_step_loses_no_can_frame_alive_counter_in_file_order(clock_step, frame_id):
    """No frame is lost with a clock step: in file (reception) order the counter steps by 1."""
    _, counter = signal(clock_step.can, frame_id, "AliveCounter")
    counter = counter.astype(int)
    assert np.all((counter[1:] - counter[:-1]) % 16 == 1)


# ---------------------------------------------------------------- truncate
def test_truncate_file_size_equals_recorded_offset(truncated):
    assert truncated.path.stat().st_size == truncated.record["truncate"]["offset_bytes"]
    assert truncated.record["truncate"]["offset_bytes"] < truncated.record["truncate"]["file_bytes_before"]


def test_truncate_file_has_no_footer(truncated):
    data = truncated.path.read_bytes()
    assert data[:8] == MCAP_MAGIC
    assert data[-8:] != MCAP_MAGIC


def test_truncate_plain_reader_fails_or_stops_early(truncated):
    total = truncated.record["counts"]["pressure"] + truncated.record["counts"]["can"]
    n = 0
    failed = False
    with open(truncated.path, "rb") as f:
        try:
            for _ in make_reader(f).iter_messages():
                n += 1
        except McapError:  # with no footer, the seeking reader reads garbage where the footer should be
            failed = True
    assert failed or n < total


def test_truncate_stream_reader_recovers_complete_pressure_messages(truncated):
    """mcap 1.6's StreamReader yields a chunk's messages only once the whole chunk is read;
    the cut chunk ends the stream with EndOfFile (its data, then its padding, come up short)."""
    channels: dict[int, str] = {}
    pressure = 0
    with open(truncated.path, "rb") as f:
        with pytest.raises(EndOfFile):
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels[record.channel_id] == PRESSURE_TOPIC:
                    pressure += 1
    expected = truncated.record["truncate"]["complete_pressure_messages"]
    assert expected > 0
    assert pressure >= expected
    # and no more: what lies in the cut chunk cannot be decompressed
    assert pressure == expected


# ---------------------------------------------------------------- misfire
def test_misfire_full_share_flags_every_cycle_in_truth(motored):
    t = truth(motored)
    assert t.height > 400  # 8 s at 2000 rpm: ~530 blocks
    assert t["misfire"].all()
    assert motored.record["misfire"]["cycles"] == t.height


def test_misfire_full_share_imep_below_half_bar(motored):
    imep = truth(motored)["imep_bar"].to_numpy()
    # motored: only the pumping and heat-loss loop, a fraction of a bar either side of zero
    assert np.all(imep < 0.5)


def test_healthy_free_test_at_8_bar_imep_between_7_and_12(healthy):
    t = truth(healthy)
    imep = t["imep_bar"].to_numpy()
    # IMEP = BMEP (8 bar) + friction (about 1-2 bar); 7..12 leaves room for the cycle scatter
    assert np.all((imep > 7.0) & (imep < 12.0))
    assert not t["misfire"].any()


# ---------------------------------------------------------------- spikes
def test_spikes_truth_total_equals_record(spiky):
    t = truth(spiky)
    assert int(t["spikes"].sum()) == spiky.record["spikes"]["spike_samples"]
    assert int((t["spikes"] > 0).sum()) == spiky.record["spikes"]["cycles_with_spikes"]
    assert spiky.record["spikes"]["spike_samples"] > 0


def test_spikes_fault_share_of_cycles_exceeds_ten_times_healthy(spiky, healthy, sensor_faults):
    faulty = truth(spiky)
    # the healthy share from 68 s of recordings without the spikes fault (the sensor faults
    # only touch CAN signals): about 0.2 % of cycles; the fault's default gives about 5 %
    reference = pl.concat([truth(healthy).select("spikes"), truth(sensor_faults).select("spikes")])
    share_fault = float((faulty["spikes"] > 0).mean())
    share_healthy = float((reference["spikes"] > 0).mean())
    assert share_fault > 10.0 * share_healthy
    assert share_healthy > 0.0  # the healthy rate is not zero (0.002 per cycle)


# ---------------------------------------------------------------- thermocouple-drift
@pytest.fixture(scope="module")
def tc_error(sensor_faults) -> tuple[np.ndarray, np.ndarray]:
    """TurbineInletTemp (CAN) minus the truth's undrifted thermocouple, at the frame times."""
    t, measured = signal(sensor_faults.can, 0x300, "TurbineInletTemp")
    series = pl.read_parquet(sensor_faults.paths["series"])
    tc = np.interp(t, series["t_s"].to_numpy(), series["t_turbine_thermocouple_K"].to_numpy()) - 273.15
    return t, measured - tc


def test_thermocouple_drift_absent_before_onset(sensor_faults, tc_error):
    t, err = tc_error
    onset = sensor_faults.record["thermocouple_drift"]["onset_s"]
    before = err[t < onset]
    assert before.size > 100
    # 3 K: the thermocouple's noise (a few tenths of a K), the 0.1 K resolution and the
    # interpolation of the 10 Hz truth (the sensor's time constant is about 3 s)
    assert np.all(np.abs(before) < 3.0)


def test_thermocouple_drift_exceeds_10_K_at_the_end(sensor_faults, tc_error):
    t, err = tc_error
    onset = sensor_faults.record["thermocouple_drift"]["onset_s"]
    rate = sensor_faults.record["thermocouple_drift"]["rate_K_per_s"]
    assert rate * (t[-1] - onset) > 15.0  # the recording is long enough for the drift to show
    assert np.all(err[t > t[-1] - 2.0] > 10.0)


def test_thermocouple_drift_follows_recorded_onset_and_rate(sensor_faults, tc_error):
    t, err = tc_error
    d = sensor_faults.record["thermocouple_drift"]
    drift = np.clip((t - d["onset_s"]) * d["rate_K_per_s"], 0.0, d["max_K"])
    # same 3 K as before the onset; a wrong onset or rate by 10 % would show at the end
    assert np.all(np.abs(err - drift) < 3.0)


# ---------------------------------------------------------------- lambda-fault
def test_lambda_fault_status_2_exactly_within_recorded_window(sensor_faults):
    t, status = signal(sensor_faults.can, 0x303, "SensorStatus")
    fault = sensor_faults.record["lambda_fault"]
    inside = (t >= fault["start_s"]) & (t < fault["end_s"])
    is_fault = status == 2
    assert inside.sum() > 100
    # the status is sampled on the 10 ms plant grid (the last grid sample at or before the
    # frame): allow one frame (10 ms) at each edge, and none anywhere else
    wrong = np.flatnonzero(is_fault != inside)
    near_start = np.abs(t[wrong] - fault["start_s"]) < 0.011
    near_end = np.abs(t[wrong] - fault["end_s"]) < 0.011
    assert np.all(near_start | near_end), t[wrong]
    assert np.count_nonzero(near_start) <= 1 and np.count_nonzero(near_end) <= 1


def test_lambda_fault_status_valid_elsewhere_after_warm_up(sensor_faults):
    t, status = signal(sensor_faults.can, 0x303, "SensorStatus")
    fault = sensor_faults.record["lambda_fault"]
    outside = (t < fault["start_s"] - 0.011) | (t >= fault["end_s"] + 0.011)
    after_warm_up = t >= LAMBDA_WARMUP_S + 0.011
    assert np.count_nonzero(outside & after_warm_up) > 100
    assert np.all(status[outside & after_warm_up] == 0)
    assert np.all(status[outside & ~after_warm_up] != 2)


def test_lambda_fault_value_stuck_within_window(sensor_faults):
    t, lam = signal(sensor_faults.can, 0x303, "Lambda")
    fault = sensor_faults.record["lambda_fault"]
    inside = (t >= fault["start_s"] + 0.011) & (t < fault["end_s"] - 0.011)
    # 0.001: the signal's resolution
    assert np.all(np.abs(lam[inside] - fault["stuck_value"]) <= 0.0005 + 1e-9)


# ---------------------------------------------------------------- determinism
@pytest.fixture(scope="module")
def six_seconds(out) -> dict[str, bytes]:
    runs = {"a": dict(), "b": dict(), "jobs2": dict(jobs=2), "seed1": dict(seed=1)}
    data = {}
    for name, extra in runs.items():
        (out / name).mkdir()
        sim = _simulate(out / name, "six", test="free", duration_s=6.0, **extra)  # same file name, own folder
        data[name] = sim.path.read_bytes()
    return data


def test_same_options_give_byte_identical_mcap(six_seconds):
    assert len(six_seconds["a"]) > 1_000_000
    assert six_seconds["a"] == six_seconds["b"]


def test_two_jobs_give_the_same_bytes_as_one(six_seconds):
    assert six_seconds["jobs2"] == six_seconds["a"]


def test_different_seed_gives_different_bytes(six_seconds):
    assert six_seconds["seed1"] != six_seconds["a"]


# ---------------------------------------------------------------- options
def test_unknown_fault_name_raises_value_error_naming_it(out):
    with pytest.raises(ValueError, match="no-such-fault"):
        simulate(SimulationOptions(test="free", out=out / "never.mcap", duration_s=2.0, faults=("no-such-fault",)))
    assert not (out / "never.mcap").exists()
