"""Ingest: streaming MCAP into cycle arrays and decoded CAN tables, against independent readers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cantools
import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader

import mcap_factory as mf
from resotherm.ingest import contract
from resotherm.ingest.can import decode_message, unit_suffix
from resotherm.ingest.errors import IngestError, MissingChannel, NotAnMcapFile, SchemaMismatch
from resotherm.ingest.recording import Recording
from resotherm.ingest.resample import sample_at
from resotherm.recordings import SAMPLES_DIR
from resotherm.recordings.simulator.writer import SimulationOptions, simulate

STEADY = SAMPLES_DIR / "steady-2pt.mcap"


def plain_pressure(path):
    """(cylinder, counter) -> samples, read with python-mcap's own reader and the contract classes."""
    cls = contract.contract_message_classes()[contract.PRESSURE_SCHEMA]
    out = {}
    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[contract.PRESSURE_TOPIC]):
            p = cls.FromString(m.data)
            out[(p.cylinder, p.cycle)] = (m.log_time, p.duration_s, np.frombuffer(p.samples, "<f4"))
    return out


def test_pressure_comes_back_bit_exact_with_its_block_fields():
    rec = Recording(STEADY, batch_cycles=7)  # a batch size that divides nothing
    reference = plain_pressure(STEADY)
    seen = 0
    for batch in rec.stream():
        assert batch.samples.dtype == np.float32 and batch.samples.shape == (len(batch), 7200)
        assert batch.start_angle_deg == -360.0 and batch.resolution_deg == 0.1
        for i in range(len(batch)):
            log_time, duration, samples = reference[(batch.cylinder, int(batch.cycle[i]))]
            assert batch.log_time_ns[i] == log_time and batch.duration_s[i] == duration
            np.testing.assert_array_equal(batch.samples[i], samples)  # bit-exact
            seen += 1
    assert seen == len(reference) == rec.message_counts[contract.PRESSURE_TOPIC]
    assert not rec.problems


def test_speed_per_block_follows_the_contract_formula():
    blocks = Recording(STEADY).read()
    for batch in blocks.values():
        expected = 60.0 * (7200 * 0.1 / 360.0) / batch.duration_s
        np.testing.assert_allclose(batch.speed_rpm, expected, rtol=1e-15)
        # the sample's two points, 1000 and 2800 rpm (with the ramp between them)
        assert batch.speed_rpm.min() == pytest.approx(1000.0, abs=10.0)
        assert batch.speed_rpm.max() == pytest.approx(2800.0, abs=10.0)


@pytest.fixture(scope="module")
def steady_rec():
    rec = Recording(STEADY)
    for _ in rec.stream():
        pass
    return rec


def test_vectorised_can_decode_equals_cantools_on_every_frame(steady_rec):
    db = contract.dbc_database()
    tables = steady_rec.can_tables()
    frames = steady_rec.can
    for message in db.messages:
        rows = np.flatnonzero(frames.frame_id == message.frame_id)
        table = tables[message.name]
        assert table.height == rows.size > 0
        for k, i in enumerate(rows):
            ref = db.decode_message(message.frame_id, bytes(frames.data[i, : frames.length[i]]), decode_choices=False,
                                    scaling=True)
            for sig in message.signals:
                col = f"{sig.name}_{unit_suffix(sig.unit)}" if unit_suffix(sig.unit) else sig.name
                assert table[col][k] == pytest.approx(ref[sig.name], abs=1e-9)


def test_can_tables_carry_the_dbc_units_in_their_names(steady_rec):
    tables = steady_rec.can_tables()
    assert {"t_s", "EngineSpeed_rpm", "InjQtyMain_mg_per_stroke", "SOIMain_deg_aTDC", "AccelPedal_pct"} <= set(
        tables["ECU_Engine"].columns)
    assert "MassAirFlow_kg_per_h" in tables["ECU_AirPath"].columns
    assert "Lambda" in tables["TC_Lambda"].columns and "TurbineInletTemp_degC" in tables["TC_ExhaustTemps"].columns
    t = tables["ECU_Engine"]["t_s"].to_numpy()
    assert t.min() >= 0.0 and np.all(np.diff(t) > 0)


def test_big_endian_and_signed_signals_decode_like_cantools():
    dbc = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 291 Motorola: 8 A
 SG_ Wide : 7|16@0- (0.5,-3) [-1000|1000] "kPa" A
 SG_ Odd : 20|11@0+ (1,0) [0|2047] "" A
 SG_ Tail : 60|5@0- (2,1) [-40|40] "" A
BO_ 292 Intel: 6 A
 SG_ S12 : 3|12@1- (0.25,10) [-500|500] "" A
 SG_ U20 : 20|20@1+ (0.001,0) [0|1000] "" A
"""
    db = cantools.database.load_string(dbc, database_format="dbc")
    rng = np.random.default_rng(4)
    for message in db.messages:
        payload = rng.integers(0, 256, (500, message.length), dtype=np.uint8)
        ours = decode_message(payload, message)
        for i in range(payload.shape[0]):
            ref = db.decode_message(message.frame_id, bytes(payload[i]), decode_choices=False)
            for sig in message.signals:
                assert ours[sig.name][i] == pytest.approx(ref[sig.name], abs=1e-9), (message.name, sig.name)


def test_automation_windows_pair_start_and_end(steady_rec):
    windows = steady_rec.automation_windows()
    assert windows.height == 2
    assert (windows["t_end_s"] > windows["t_start_s"]).all()
    assert windows["point_id"].to_list() == ["M01", "C12-p_int-6"]
    assert windows.filter(pl.col("point_id") == "C12-p_int-6")["p_int_bar"][0] == pytest.approx(2.42)


def test_can_signals_resample_onto_block_mid_times(steady_rec):
    table = steady_rec.can_tables()["ECU_Engine"]
    t, n = table["t_s"].to_numpy(), table["EngineSpeed_rpm"].to_numpy()
    at = np.array([t[0] - 1.0, t[3], 0.5 * (t[3] + t[4]), t[-1] + 1.0])
    np.testing.assert_array_equal(sample_at(t, n, at), [n[0], n[3], n[3], n[-1]])
    np.testing.assert_allclose(sample_at(t, n, at[2:3], "linear"), [0.5 * (n[3] + n[4])])


# ---------------------------------------------------------------- faults, each counted exactly
def read_simulated(tmp_path_factory, name, **options):
    out = tmp_path_factory.mktemp("ingest") / f"{name}.mcap"
    record = simulate(SimulationOptions(test="free", out=out, **options))
    rec = Recording(out)
    blocks = sum(len(b) for b in rec.stream())
    return rec, record, blocks


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    return read_simulated(tmp_path_factory, "faulty", duration_s=16.0, seed=9, faults=("unknown-can-id", "clock-step"))


@pytest.fixture(scope="module")
def gaps(tmp_path_factory):
    # 16 s: every gap (10-90 % of the recording, up to 1.5 s) ends before the recording does.
    # Alone: a gap across a clock step is ambiguous by time (the step eats the gap).
    return read_simulated(tmp_path_factory, "gaps", duration_s=16.0, seed=9, faults=("can-gap",))


def test_dropped_can_frames_are_counted_exactly_per_id(gaps):
    rec, record, _ = gaps
    assert rec.quality["can"]["missing_frames"] == record["can_gap"]["dropped_frames"]
    assert rec.quality["can"]["can_gaps"] == sum(record["can_gap"]["dropped_frames"].values()) > 0


def test_unknown_ids_are_counted_per_id(faulty):
    rec, record, _ = faulty
    assert rec.quality["can"]["unknown_ids"] == record["unknown_can_id"]["frames"]


def test_the_clock_step_is_found_at_its_time(faulty):
    rec, record, blocks = faulty
    steps = rec.quality["clock_steps"]
    assert len(steps) == 1
    expected = (record["clock_step"]["log_time_ns"] - rec.first_log_time_ns) * 1e-9
    assert steps[0] == pytest.approx(expected, abs=0.07)  # within one block (60 ms at 2000 rpm)
    assert blocks == record["counts"]["pressure"]  # nothing lost to the step


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("trunc") / "small.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=3.0, seed=2, chunk_size=256 * 1024))
    return out


def complete_pressure_before(path, cut: int) -> int:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    pressure = next(c for c, ch in summary.channels.items() if ch.topic == contract.PRESSURE_TOPIC)
    total = 0
    with open(path, "rb") as f:
        for c in summary.chunk_indexes:
            if c.chunk_start_offset + c.chunk_length <= cut and pressure in c.message_index_offsets:
                f.seek(c.message_index_offsets[pressure] + 1 + 8 + 2)
                total += int.from_bytes(f.read(4), "little") // 16
    return total


def test_truncation_at_random_offsets_recovers_every_complete_chunk(small, tmp_path):
    data = small.read_bytes()
    rng = np.random.default_rng(50)
    for cut in rng.integers(9, len(data), 50):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        rec = Recording(path)
        expected = complete_pressure_before(small, int(cut))
        try:
            recovered = sum(len(b) for b in rec.stream())
        except MissingChannel as err:  # cut inside the first chunk, before the channel is defined
            assert expected == 0 and "cut" in str(err)
            continue
        assert recovered == expected
        assert rec.scan.truncated
        assert any(p.kind == "truncated" for p in rec.problems)


def test_the_simulators_truncation_record_matches_what_is_recovered(tmp_path):
    out = tmp_path / "t.mcap"
    record = simulate(SimulationOptions(test="free", out=out, duration_s=4.0, faults=("truncate",)))
    assert sum(len(b) for b in Recording(out).stream()) == record["truncate"]["complete_pressure_messages"]


# ---------------------------------------------------------------- writers' options and odd files
def blocks_and_frames(n=6, n_samples=720):
    rng = np.random.default_rng(0)
    pressure = [(mf.T0_NS + i * 60_000_000, mf.pressure_payload(1 + i % 2, 100 + i // 2, rng.normal(size=n_samples),
                                                               resolution_deg=720.0 / n_samples)) for i in range(n)]
    can = [(mf.T0_NS + i * 10_000_000, mf.can_payload(0, 0x100, bytes([i % 256, 0, 0, 0, 0, 0, 0, (i % 16) << 4])))
           for i in range(40)]
    return pressure, can


@pytest.mark.parametrize("options", [
    dict(compression="zstd"), dict(compression="lz4"), dict(compression="none"),
    dict(summary=False, indexes=False), dict(crcs=False), dict(chunked=False),
])
def test_every_writer_option_of_the_contract_is_read(tmp_path, options):
    pressure, can = blocks_and_frames()
    path = mf.write(tmp_path / "w.mcap", pressure, can, **options)
    rec = Recording(path)
    blocks = rec.read()
    assert sorted(blocks) == [1, 2]
    assert sum(len(b) for b in blocks.values()) == 6
    assert blocks[1].samples.shape == (3, 720) and blocks[1].resolution_deg == 1.0  # not the default layout
    assert len(rec.can) == 40
    assert rec.quality["can"]["alive_counter_gaps"]["0x100"] == 0
    assert not [p for p in rec.problems if p.kind not in ("can-gap",)]


def test_messages_out_of_time_order_are_read_and_reported(tmp_path):
    pressure, can = blocks_and_frames()
    pressure[2], pressure[4] = pressure[4], pressure[2]  # cylinder 1 blocks swapped in the file
    rec = Recording(mf.write(tmp_path / "o.mcap", pressure, can))
    blocks = rec.read()
    assert sum(len(b) for b in blocks.values()) == 6
    assert rec.quality["pressure"][1]["time_backwards"] == 1
    assert any(p.kind == "time-backwards" for p in rec.problems)


def test_a_crc_mismatch_skips_that_chunk_and_keeps_the_rest(tmp_path):
    pressure, can = blocks_and_frames(n=40)
    path = mf.write(tmp_path / "c.mcap", pressure, compression="none", chunk_size=8 * 1024)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    victim = chunks[1]
    data[victim.chunk_start_offset + victim.chunk_length - 100] ^= 0xFF  # inside a sample of chunk 2
    path.write_bytes(bytes(data))
    rec = Recording(path)
    n = sum(len(b) for b in rec.stream())
    assert rec.scan.chunks_skipped == 1
    assert 0 < n < 40
    assert any(p.kind == "crc" for p in rec.problems)


def test_a_foreign_pressure_schema_is_a_clear_error_naming_channel_and_schema(tmp_path):
    pressure, _ = blocks_and_frames()
    path = mf.write(tmp_path / "s.mcap", pressure, pressure_schema=("acme.Pressure", "protobuf", None))
    with pytest.raises(SchemaMismatch) as err:
        Recording(path).read()
    assert "/indicating/pressure" in str(err.value) and "acme.Pressure" in str(err.value)
    path = mf.write(tmp_path / "e.mcap", pressure, pressure_schema=(contract.PRESSURE_SCHEMA, "ros2msg", b"float32 x"),
                    pressure_encoding="cdr")
    with pytest.raises(SchemaMismatch, match="message encoding 'cdr'"):
        Recording(path).read()


def test_a_file_without_pressure_channel_is_refused(tmp_path):
    path = tmp_path / "np.mcap"
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(MissingChannel, match="/indicating/pressure"):
        Recording(path).read()


def test_a_pressure_only_recording_reads_without_can(tmp_path):
    out = tmp_path / "p.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=1.0, can=False))
    rec = Recording(out)
    assert sum(len(b) for b in rec.read().values()) > 0
    assert len(rec.can) == 0
    assert rec.can_tables()["ECU_Engine"].height == 0
    assert contract.CAN_TOPIC not in rec.topics


@pytest.mark.parametrize("content, message", [(b"", "empty"), (b"PK\x03\x04 not mcap at all", "bad magic")])
def test_not_an_mcap_file_is_one_clear_error(tmp_path, content, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(NotAnMcapFile, match=message) as err:
        Recording(path).read()
    assert isinstance(err.value, IngestError) and str(path) in str(err.value)


def test_inspect_reports_in_json_and_exits_1_on_a_bad_file(tmp_path):
    from typer.testing import CliRunner

    from resotherm.cli import app

    result = CliRunner().invoke(app, ["inspect", str(STEADY), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["complete"] and info["problems"] == []
    assert {c["topic"] for c in info["channels"]} == {contract.PRESSURE_TOPIC, contract.CAN_TOPIC, contract.AUTOMATION_TOPIC}
    assert info["metadata"]["engine"]["bore_mm"] == "73.5"
    assert info["attachments"][0]["name"] == "testcell.dbc"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    result = CliRunner().invoke(app, ["inspect", str(bad)])
    assert result.exit_code == 1
    assert result.stderr.strip() == f"error: {bad}: file: not an MCAP file (bad magic)"


def test_can_signals_come_back_within_the_dbc_resolution(tmp_path):
    """Known physical values, encoded by the simulator's packer, decode back to within half a step."""
    from resotherm.recordings.simulator.can import encode

    db = contract.dbc_database()
    rng = np.random.default_rng(8)
    frames, truth = [], {}
    n = 200
    for message in db.messages:
        values = {s.name: rng.uniform(s.minimum, s.maximum, n) for s in message.signals}
        if "AliveCounter" in values:
            values["AliveCounter"] = np.arange(n) % 16
        payload = encode(message.frame_id, values, n)
        truth[message.name] = values
        frames += [(mf.T0_NS + (k * 8 + i) * 1_000_000, mf.can_payload(0 if message.frame_id < 0x300 else 1,
                                                                      message.frame_id, payload[k].tobytes()))
                   for k in range(n) for i in [message.frame_id % 8]]
    frames.sort()
    pressure, _ = blocks_and_frames(n=2)
    rec = Recording(mf.write(tmp_path / "can.mcap", pressure, frames))
    rec.read()
    tables = rec.can_tables()
    for message in db.messages:
        table = tables[message.name]
        assert table.height == n
        for sig in message.signals:
            col = f"{sig.name}_{unit_suffix(sig.unit)}" if unit_suffix(sig.unit) else sig.name
            err = np.abs(table[col].to_numpy() - truth[message.name][sig.name])
            assert err.max() <= 0.5 * sig.scale + 1e-9, (message.name, sig.name)


def test_decoding_can_does_not_import_asammdf_or_pandas():
    """cantools' python-can imports asammdf (and pandas) for MF4 logs whenever it is installed: seconds of imports
    in every process that decodes CAN. The DBC loads without them, and asammdf still imports afterwards."""
    code = ("import sys\nfrom resotherm.ingest import contract\ndb = contract.dbc_database()\nassert db.get_message_by_frame_id(0x300)\n"
            "assert 'asammdf' not in sys.modules and 'pandas' not in sys.modules, sorted(m for m in sys.modules if m.startswith(('asammdf', 'pandas')))\n"
            "import asammdf\nassert asammdf.MDF\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_a_closed_recording_is_freed_at_once_and_keeps_what_it_found():
    """Recording.close after the tables are taken: its message handlers (closures over the recording, a reference
    cycle) and the raw frames go, so that dropping the last reference frees it without the garbage collector (the
    run calls it after the pass); metadata, counts, problems and quality stay."""
    import gc
    import weakref

    rec = Recording(SAMPLES_DIR / "steady-2pt.mcap")
    for _ in rec.stream():
        pass
    tables = rec.can_tables()
    counts, problems, metadata = dict(rec.message_counts), list(rec.problems), rec.metadata
    rec.close()
    assert dict(rec.message_counts) == counts and rec.problems == problems and rec.metadata == metadata
    assert tables and all(t.height for t in tables.values())
    ref = weakref.ref(rec)
    gc.disable()
    try:
        del rec
        assert ref() is None
    finally:
        gc.enable()
