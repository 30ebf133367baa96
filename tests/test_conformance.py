"""A simulated recording follows the recording contract (``docs/contracts/recording-format.md``).

The reading side uses only what any consumer of the contract has: ``mcap`` (reader and
stream reader), ``google.protobuf`` with the FileDescriptorSet found in the file's own schema
record, ``cantools`` with the DBC found in the file's own attachment, and ``jsonschema``.
Nothing from ``ingest`` or ``recordings`` is used to read; the contract's constants are
written out here again, from the contract page, so that a drift on either side shows.
``resotherm.recordings.simulator.writer`` is imported only to create the files.
"""

from __future__ import annotations

import json
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import numpy as np
import pytest

from plain_mcap import (
    ALIVE_COUNTER_IDS,
    AUTOMATION_TOPIC,
    CAN_PERIOD_S,
    CAN_TOPIC,
    OPTIONAL_CAN_PERIOD_S,
    MCAP_MAGIC,
    PRESSURE_TOPIC,
    attached_dbc,
    message_class,
    message_classes,
    read_recording,
    schema_of,
)
from resotherm.recordings.simulator.writer import SimulationOptions, simulate

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "recording-format"

# ---- the contract, as its page states it
TEST_KEYS = {"test_id", "test_type", "egr_mode", "cell_id", "engine_id", "started_at"}
ENGINE_KEYS = {"cylinders", "bore_mm", "stroke_mm", "conrod_mm", "compression_ratio", "firing_order", "evo_deg", "ivc_deg"}
SETTINGS_KEYS = {"soi_deg", "egr_pct", "p_int_bar", "p_rail_bar"}
POINT_KINDS = {"nominal", "SOI", "EGR", "p_int", "p_rail"}
SAMPLES_PER_BLOCK = 7200
STEADY_CELL_PERIOD_S = {**CAN_PERIOD_S, **OPTIONAL_CAN_PERIOD_S}  # a steady cell has the laboratory meters (0x304)


# ---------------------------------------------------------------- reading (mcap, protobuf, cantools only)
def decoded_pressure(rec: SimpleNamespace) -> list:
    cls = message_class(rec, PRESSURE_TOPIC)
    return [cls.FromString(m.data) for m in rec.messages[PRESSURE_TOPIC]]


def decoded_frames(rec: SimpleNamespace) -> list:
    cls = message_class(rec, CAN_TOPIC)
    return [cls.FromString(m.data) for m in rec.messages[CAN_TOPIC]]


# ---------------------------------------------------------------- recordings
@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Three-point steady campaign (about 18 s) in each compression, and a pressure-only free test."""
    out = tmp_path_factory.mktemp("conformance")
    paths = {}
    for compression in ("zstd", "lz4", "none"):
        paths[compression] = out / f"steady-{compression}.mcap"
        simulate(SimulationOptions(test="steady", out=paths[compression], points=3, window_s=2.0, settle_s=1.0,
                                   compression=compression))
    paths["pressure-only"] = out / "pressure-only.mcap"
    simulate(SimulationOptions(test="free", out=paths["pressure-only"], duration_s=3.0, can=False))
    return paths


@pytest.fixture(scope="module")
def rec(files) -> SimpleNamespace:
    return read_recording(files["zstd"])


@pytest.fixture(scope="module")
def blocks(rec) -> list:
    return decoded_pressure(rec)


@pytest.fixture(scope="module")
def can_frames(rec) -> SimpleNamespace:
    """Decoded CAN frames of the healthy file: id, bus, data, log time, decoded signals."""
    db = attached_dbc(rec)
    frames = decoded_frames(rec)
    times = np.array([m.log_time for m in rec.messages[CAN_TOPIC]], dtype=np.int64)
    decoded = [db.decode_message(fr.id, fr.data, decode_choices=False) for fr in frames]
    return SimpleNamespace(db=db, frames=frames, times=times, decoded=decoded,
                           ids=np.array([fr.id for fr in frames]))


@pytest.fixture(scope="module")
def automation(rec) -> list[dict]:
    return [json.loads(m.data) for m in rec.messages[AUTOMATION_TOPIC]]


def file_span_s(rec: SimpleNamespace) -> float:
    times = [m.log_time for msgs in rec.messages.values() for m in msgs]
    return (max(times) - min(times)) * 1e-9


# ---------------------------------------------------------------- channels and schemas
@pytest.mark.parametrize("topic,schema_name", [(PRESSURE_TOPIC, "testcell.v1.PressureCycle"),
                                                (CAN_TOPIC, "testcell.v1.CanFrame")])
def test_protobuf_channels_have_protobuf_encoding_and_contract_schema(rec, topic, schema_name):
    channel = rec.channels[topic]
    schema = rec.schemas[channel.schema_id]
    assert channel.message_encoding == "protobuf"
    assert schema.name == schema_name
    assert schema.encoding == "protobuf"
    # the schema data is a FileDescriptorSet that defines the named message
    assert schema_name in message_classes(schema.data)


def test_automation_channel_is_json_with_jsonschema_testpoint_schema(rec):
    channel = rec.channels[AUTOMATION_TOPIC]
    schema = rec.schemas[channel.schema_id]
    assert channel.message_encoding == "json"
    assert schema.name == "testcell.v1.TestPoint"
    assert schema.encoding == "jsonschema"


def test_every_automation_message_validates_against_embedded_schema(rec, automation):
    schema = json.loads(schema_of(rec, AUTOMATION_TOPIC).data)
    validator_cls = jsonschema.validators.validator_for(schema)
    validator_cls.check_schema(schema)
    validator = validator_cls(schema)
    assert automation, "a steady campaign has automation messages"
    for message in automation:
        validator.validate(message)


def test_every_automation_message_validates_against_shared_contract_schema(automation):
    path = SHARED / "testpoint.schema.json"
    if not path.exists():
        pytest.skip(f"{path} not available")
    schema = json.loads(path.read_text())
    validator = jsonschema.validators.validator_for(schema)(schema)
    assert automation
    for message in automation:
        validator.validate(message)


# ---------------------------------------------------------------- metadata
def test_test_metadata_has_exactly_contract_keys_all_strings(rec):
    meta = rec.metadata["test"]
    assert set(meta) == TEST_KEYS
    assert all(isinstance(v, str) for v in meta.values())
    assert meta["test_type"] == "steady"
    assert meta["egr_mode"] in {"closed", "nominal"}
    datetime.fromisoformat(meta["started_at"].replace("Z", "+00:00"))  # ISO 8601


def test_engine_metadata_has_exactly_contract_keys_and_cell_values(rec):
    meta = rec.metadata["engine"]
    assert ENGINE_KEYS <= set(meta) <= ENGINE_KEYS | {"evc_deg", "ivo_deg"}  # the two optional since contract 1.1
    assert all(isinstance(v, str) for v in meta.values())
    assert int(meta["cylinders"]) == 4
    assert float(meta["bore_mm"]) == pytest.approx(73.5)
    assert float(meta["stroke_mm"]) == pytest.approx(88.3)
    assert float(meta["compression_ratio"]) == pytest.approx(17.0)
    assert meta["firing_order"] == "1-3-4-2"
    assert float(meta["ivc_deg"]) < 0.0 < float(meta["evo_deg"])  # IVC before, EVO after firing TDC


def test_probe_sheet_when_written_follows_contract_1_2(rec):
    """The optional ``probes`` record: every key the contract's, every value parseable without a problem."""
    from resotherm.ingest.contract import probe_sheet

    sheet, problems = probe_sheet(rec.metadata)
    assert problems == []
    if sheet is not None:
        assert all(isinstance(v, str) for v in rec.metadata["probes"].values())
        assert set(sheet) <= {f"{loc}{k}" for loc in ("turbine_inlet_", "runner_")
                              for k in ("sheath_mm", "immersion_mm", "junction", "sheath_material", "pipe_id_mm", "boss_length_mm")}


# ---------------------------------------------------------------- DBC attachment
def test_dbc_attached_as_testcell_dbc_with_x_dbc_media_type(rec):
    dbcs = [a for a in rec.attachments if a.name == "testcell.dbc"]
    assert len(dbcs) == 1
    assert dbcs[0].media_type == "application/x-dbc"


def test_attached_dbc_is_plain_ascii_and_defines_contract_ids(rec):
    (att,) = [a for a in rec.attachments if a.name == "testcell.dbc"]
    att.data.decode("ascii")  # raises if not plain ASCII
    db = attached_dbc(rec)
    assert {m.frame_id for m in db.messages} == set(CAN_PERIOD_S) | set(OPTIONAL_CAN_PERIOD_S)


def test_attached_dbc_equals_shared_contract_dbc_byte_for_byte(rec):
    path = SHARED / "testcell.dbc"
    if not path.exists():
        pytest.skip(f"{path} not available")
    (att,) = [a for a in rec.attachments if a.name == "testcell.dbc"]
    assert att.data == path.read_bytes()


# ---------------------------------------------------------------- pressure blocks
def test_pressure_blocks_have_7200_little_endian_float32_samples(blocks):
    assert blocks
    for b in blocks:
        assert len(b.samples) == 4 * SAMPLES_PER_BLOCK
        samples = np.frombuffer(b.samples, dtype="<f4")
        assert np.all(np.isfinite(samples))
        # plausible in-cylinder pressure in bar (unpegged: offset within about +-1 bar, peak well above)
        assert -5.0 < samples.min() and 20.0 < samples.max() < 300.0


def test_pressure_blocks_span_minus_360_at_0p1_deg_unpegged(blocks):
    assert all(b.start_angle_deg == -360.0 for b in blocks)
    assert all(b.resolution_deg == pytest.approx(0.1, abs=1e-12) for b in blocks)
    assert not any(b.pegged for b in blocks)
    assert {b.cylinder for b in blocks} == {1, 2, 3, 4}


def test_pressure_block_duration_gives_plausible_speed_by_contract_formula(blocks):
    durations = np.array([b.duration_s for b in blocks])
    assert np.all(durations > 0.0)
    n_samples = np.array([len(b.samples) // 4 for b in blocks])
    resolution = np.array([b.resolution_deg for b in blocks])
    rpm = 60.0 * (n_samples * resolution / 360.0) / durations
    assert np.all((rpm > 500.0) & (rpm < 5000.0))


def test_log_time_equals_publish_time_on_every_channel(rec):
    assert set(rec.messages) == {PRESSURE_TOPIC, CAN_TOPIC, AUTOMATION_TOPIC}
    for topic, msgs in rec.messages.items():
        assert all(m.log_time == m.publish_time for m in msgs), topic


def test_pressure_cycle_counters_increase_by_one_per_cylinder(blocks):
    for c in (1, 2, 3, 4):
        cycles = np.array([b.cycle for b in blocks if b.cylinder == c], dtype=np.int64)
        assert cycles.size > 10
        assert np.all(np.diff(cycles) == 1), c


def test_pressure_log_times_increase_per_cylinder(rec, blocks):
    times = np.array([m.log_time for m in rec.messages[PRESSURE_TOPIC]], dtype=np.int64)
    cylinders = np.array([b.cylinder for b in blocks])
    durations = np.array([b.duration_s for b in blocks])
    for c in (1, 2, 3, 4):
        t = times[cylinders == c]
        assert np.all(np.diff(t) > 0), c
        # consecutive blocks of one cylinder follow each other: spacing = one block duration
        # (720 deg); 1 % allows the speed change within a block on the ramps
        np.testing.assert_allclose(np.diff(t) * 1e-9, durations[cylinders == c][:-1], rtol=0.01)


# ---------------------------------------------------------------- CAN
def test_every_can_frame_decodes_with_its_dbc_length(can_frames):
    db = can_frames.db
    assert len(can_frames.frames) > 1000
    for fr, values in zip(can_frames.frames, can_frames.decoded):
        message = db.get_message_by_frame_id(fr.id)
        assert len(fr.data) == message.length
        assert not fr.extended
        assert set(values) == {s.name for s in message.signals}


def test_decoded_can_signals_lie_within_dbc_ranges(can_frames):
    db = can_frames.db
    for fr, values in zip(can_frames.frames, can_frames.decoded):
        for sig in db.get_message_by_frame_id(fr.id).signals:
            # half a raw step: min/max in the DBC are rounded to the signal's resolution
            assert sig.minimum - sig.scale / 2 <= values[sig.name] <= sig.maximum + sig.scale / 2, (hex(fr.id), sig.name)


def test_can_bus_0_for_ecu_ids_and_1_for_daq_ids(can_frames):
    for fr in can_frames.frames:
        assert fr.bus == (1 if 0x300 <= fr.id < 0x400 else 0), hex(fr.id)
    assert {fr.bus for fr in can_frames.frames} == {0, 1}


@pytest.mark.parametrize("frame_id", ALIVE_COUNTER_IDS, ids=hex)
def test_alive_counter_increases_by_one_mod_16_without_gap(can_frames, frame_id):
    counters = np.array([v["AliveCounter"] for fid, v in zip(can_frames.ids, can_frames.decoded) if fid == frame_id],
                        dtype=int)
    assert counters.size > 100
    assert np.all((counters[1:] - counters[:-1]) % 16 == 1)


@pytest.mark.parametrize("frame_id", sorted(STEADY_CELL_PERIOD_S), ids=hex)
def test_can_id_median_period_within_5_percent_of_contract(can_frames, frame_id):
    t = can_frames.times[can_frames.ids == frame_id]
    assert t.size > 2, "every DBC id is present"
    period = np.median(np.diff(t)) * 1e-9
    # +-5 %: a transmitter's period tolerance; the simulator's jitter is far below it
    assert period == pytest.approx(STEADY_CELL_PERIOD_S[frame_id], rel=0.05)


@pytest.mark.parametrize("frame_id", sorted(STEADY_CELL_PERIOD_S), ids=hex)
def test_can_id_frame_count_within_5_percent_of_duration_over_period(rec, can_frames, frame_id):
    count = int(np.count_nonzero(can_frames.ids == frame_id))
    expected = file_span_s(rec) / STEADY_CELL_PERIOD_S[frame_id]
    # +-5 %: the frame phase and the recording's edges change the count by one frame at most
    # (0.5 % of the slowest id over 18 s), a lost or doubled stream would be far off
    assert count == pytest.approx(expected, rel=0.05)


def test_can_frames_carry_only_dbc_ids_in_a_healthy_file(can_frames):
    assert set(can_frames.ids.tolist()) == set(STEADY_CELL_PERIOD_S)


# ---------------------------------------------------------------- automation
def test_automation_windows_pair_one_start_then_one_end_per_point(rec, automation):
    times = [m.log_time for m in rec.messages[AUTOMATION_TOPIC]]
    by_point: dict[str, list[tuple[str, int]]] = defaultdict(list)
    for message, t in zip(automation, times):
        by_point[message["point_id"]].append((message["event"], t))
    assert len(by_point) == 3  # points=3
    for point_id, events in by_point.items():
        assert [e for e, _ in events] == ["start", "end"], point_id
        assert events[1][1] > events[0][1], point_id
        # the window lasts window_s = 2 s (end on the last 10 ms grid sample of the window)
        assert (events[1][1] - events[0][1]) * 1e-9 == pytest.approx(2.0, abs=0.011)


def test_automation_window_settings_have_contract_keys(automation):
    for message in automation:
        assert message["kind"] in POINT_KINDS
        assert set(message["settings"]) == SETTINGS_KEYS
        assert all(isinstance(v, (int, float)) for v in message["settings"].values())
        assert {"cluster", "speed_rpm", "bmep_bar"} <= set(message)
    starts = {m["point_id"]: m for m in automation if m["event"] == "start"}
    ends = {m["point_id"]: m for m in automation if m["event"] == "end"}
    for point_id in starts:  # a window's two messages describe the same point
        assert {k: v for k, v in starts[point_id].items() if k != "event"} == \
               {k: v for k, v in ends[point_id].items() if k != "event"}


# ---------------------------------------------------------------- file structure
@pytest.mark.parametrize("topic", [PRESSURE_TOPIC, CAN_TOPIC, AUTOMATION_TOPIC])
def test_messages_within_channel_in_log_time_order(rec, topic):
    t = np.array([m.log_time for m in rec.messages[topic]], dtype=np.int64)
    assert t.size > 1
    assert np.all(np.diff(t) >= 0)


def test_file_has_summary_with_chunk_indexes_and_footer(files, rec):
    summary = rec.summary
    assert summary is not None
    assert len(summary.chunk_indexes) > 1
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert files["zstd"].read_bytes()[-8:] == MCAP_MAGIC
    # the summary's channels are the file's channels
    assert {ch.topic for ch in summary.channels.values()} == set(rec.channels)


@pytest.mark.parametrize("compression,chunk_compression", [("lz4", "lz4"), ("none", "")])
def test_other_compressions_read_back_identical_to_zstd(files, rec, compression, chunk_compression):
    other = read_recording(files[compression])
    assert {c.compression for c in other.summary.chunk_indexes} == {chunk_compression}
    assert set(other.messages) == set(rec.messages)
    for topic, msgs in rec.messages.items():
        mine = [(m.log_time, m.data) for m in msgs]
        theirs = [(m.log_time, m.data) for m in other.messages[topic]]
        assert theirs == mine, topic
    assert other.metadata == rec.metadata
    assert [a.data for a in other.attachments] == [a.data for a in rec.attachments]


# ---------------------------------------------------------------- pressure-only recording
def test_pressure_only_file_has_no_can_channel_and_no_dbc_attachment(files):
    po = read_recording(files["pressure-only"])
    assert CAN_TOPIC not in po.channels
    assert CAN_TOPIC not in po.messages
    assert not [a for a in po.attachments if a.name.endswith(".dbc") or a.media_type == "application/x-dbc"]
    assert {s.name for s in po.schemas.values()} == {"testcell.v1.PressureCycle"}


def test_pressure_only_file_still_has_pressure_blocks(files):
    po = read_recording(files["pressure-only"])
    blocks = decoded_pressure(po)
    # 3 s at 2000 rpm: 50 cycles per cylinder, less the blocks cut at the edges
    assert len(blocks) > 150
    assert {b.cylinder for b in blocks} == {1, 2, 3, 4}
    assert all(len(b.samples) == 4 * SAMPLES_PER_BLOCK for b in blocks)
    assert {"test", "engine"} <= set(po.metadata) <= {"test", "engine", "probes"}  # probes: optional since 1.2
