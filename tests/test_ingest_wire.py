"""The column decoders of the protobuf wire format (``ingest/wire.py``) against the protobuf library, the
numpy record walk against the one-by-one walk, and a recording read through the chunk path against the
same recording read one message at a time.

Every message a decoder calls regular must be one the library parses, to the same values;
what it calls irregular goes to the library anyway, so only its share matters (canonical
encodings: none).
"""

from __future__ import annotations

import struct

import mcap_factory as mf
import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from resotherm.ingest import contract, scan, wire
from resotherm.ingest.recording import CAN_FIELDS, PRESSURE_FIELDS, Recording
from resotherm.recordings import SAMPLES_DIR
from resotherm.recordings.simulator.writer import SimulationOptions, simulate

_T = descriptor_pb2.FieldDescriptorProto
# every type the decoder reads, one field each (numbers 1-11); a class built from a FileDescriptorSet like a file's
ALL_TYPES = {"u32": _T.TYPE_UINT32, "u64": _T.TYPE_UINT64, "i32": _T.TYPE_INT32, "i64": _T.TYPE_INT64,
             "s32": _T.TYPE_SINT32, "s64": _T.TYPE_SINT64, "flag": _T.TYPE_BOOL, "f32": _T.TYPE_FIXED32,
             "f64": _T.TYPE_FIXED64, "real": _T.TYPE_DOUBLE, "single": _T.TYPE_FLOAT, "blob": _T.TYPE_BYTES}
WIRE_TYPE = {_T.TYPE_FIXED64: 1, _T.TYPE_DOUBLE: 1, _T.TYPE_BYTES: 2, _T.TYPE_FIXED32: 5, _T.TYPE_FLOAT: 5}


def _all_types_class():
    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add(name="t.proto", package="t", syntax="proto3")
    m = f.message_type.add(name="All")
    for number, (name, typ) in enumerate(ALL_TYPES.items(), start=1):
        m.field.add(name=name, number=number, type=typ, label=_T.LABEL_OPTIONAL)
    return contract.message_classes_from_fds(fds.SerializeToString())["t.All"]


ALL = _all_types_class()
ALL_FIELDS = wire.flat_fields(ALL, ALL_TYPES)
CAN = contract.contract_message_classes()[contract.CAN_SCHEMA]


def _varint(v: int, pad: int = 0) -> bytes:
    out = bytearray()
    while True:
        byte, v = v & 0x7F, v >> 7
        if v or pad:
            out.append(byte | 0x80)
            if not v:
                pad -= 1
                if not pad:
                    out.append(0)
                    break
        else:
            out.append(byte)
            break
    return bytes(out)


@st.composite
def encoded_field(draw, numbers=range(1, 16)):
    """One field as some encoder might write it: any number, any wire type, overlong varints, big values."""
    number = draw(st.sampled_from(list(numbers)))
    wire_type = draw(st.sampled_from([0, 0, 1, 2, 2, 5, 3, 6]))
    tag = _varint(number << 3 | wire_type, pad=draw(st.sampled_from([0, 0, 0, 1])))
    if wire_type == 0:
        value = draw(st.one_of(st.integers(0, 300), st.integers(0, 2**64 - 1)))
        return tag + _varint(value, pad=draw(st.sampled_from([0, 0, 1, 3])))
    if wire_type == 1:
        return tag + draw(st.binary(min_size=8, max_size=8))
    if wire_type == 5:
        return tag + draw(st.binary(min_size=4, max_size=4))
    if wire_type == 2:
        body = draw(st.binary(max_size=12))
        return tag + _varint(len(body)) + body
    return tag + draw(st.binary(max_size=3))  # a group or no wire type: the library decides


@st.composite
def encoded_message(draw, numbers=range(1, 16)):
    body = b"".join(draw(st.lists(encoded_field(numbers), max_size=8)))
    if body and draw(st.integers(0, 9)) == 0:
        body = body[: draw(st.integers(0, len(body) - 1))]  # cut short
    return body


def _check_against_library(cls, fields, messages: list[bytes], decode=wire.decode_flat) -> int:
    """Decode ``messages`` packed in one buffer; every regular one equals the library's parse. Returns how many
    were regular."""
    buf = np.frombuffer(b"\xaa" + b"".join(messages) + b"\xff\xff", dtype=np.uint8)  # bytes around: no reading past
    lengths = np.array([len(m) for m in messages], dtype=np.int64)
    starts = 1 + np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    columns, regular = decode(buf, starts, starts + lengths, fields)
    for i, data in enumerate(messages):
        try:
            msg = cls.FromString(data)
        except DecodeError:
            assert not regular[i], f"regular, but the library refuses {data.hex()}"
            continue
        if not regular[i]:
            continue
        for f in fields.values():
            expected = getattr(msg, f.name)
            got = columns[f.name]
            if f.kind == "bytes":
                offset, length = got
                assert bytes(buf[offset[i]:offset[i] + length[i]]) == expected, (f.name, data.hex())
            elif f.kind in ("float", "double"):
                assert np.array_equal(got[i], expected, equal_nan=True), (f.name, data.hex())
            elif f.kind == "bool":
                assert bool(got[i]) == expected, (f.name, data.hex())
            else:  # integers: the uint64 bit pattern of the library's value
                assert int(got[i]) == expected % 2**64, (f.name, data.hex())
    return int(regular.sum())


@settings(max_examples=200, deadline=None)
@given(st.lists(encoded_message(range(1, 16)), min_size=1, max_size=20))
def test_fuzzed_encodings_of_every_type_decode_as_the_library_parses_them(messages):
    _check_against_library(ALL, ALL_FIELDS, messages)


@settings(max_examples=200, deadline=None)
@given(st.lists(encoded_message(range(1, 7)), min_size=1, max_size=20))
def test_fuzzed_can_frames_decode_as_the_library_parses_them(messages):
    _check_against_library(CAN, wire.flat_fields(CAN, CAN_FIELDS), messages)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.booleans(),
                          st.binary(max_size=8)), min_size=1, max_size=50))
def test_what_the_library_writes_is_decoded_without_it(frames):
    messages = [CAN(bus=b, id=i, extended=e, data=d).SerializeToString() for b, i, e, d in frames]
    assert _check_against_library(CAN, wire.flat_fields(CAN, CAN_FIELDS), messages) == len(messages)


def test_negative_and_extreme_values_of_every_type_decode_or_go_to_the_library():
    """The edges: a negative int32 is a 10-byte varint (to the library); -1 as sint32 is a one-byte zigzag."""
    extremes = [dict(i32=-1), dict(i64=-(2**63)), dict(s32=-1), dict(s32=-(2**31)), dict(s64=-(2**63)),
                dict(u64=2**64 - 1), dict(u32=2**32 - 1), dict(f64=2**64 - 1), dict(real=float("nan")),
                dict(single=float("-inf")), dict(flag=True), dict(blob=bytes(300))]
    messages = [ALL(**kw).SerializeToString() for kw in extremes]
    # to the library: i32=-1, i64=-2^63, s64=-2^63 (zigzag 2^64-1) and u64=2^64-1, the four 10-byte varints
    assert _check_against_library(ALL, ALL_FIELDS, messages) == len(messages) - 4


def test_a_repeated_or_string_field_is_left_to_the_library():
    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add(name="r.proto", package="r", syntax="proto3")
    m = f.message_type.add(name="R")
    m.field.add(name="xs", number=1, type=_T.TYPE_UINT32, label=_T.LABEL_REPEATED)
    m.field.add(name="s", number=2, type=_T.TYPE_STRING, label=_T.LABEL_OPTIONAL)
    cls = contract.message_classes_from_fds(fds.SerializeToString())["r.R"]
    assert wire.flat_fields(cls, ["xs"]) is None and wire.flat_fields(cls, ["s"]) is None


@pytest.fixture
def odd_can_recording(tmp_path):
    """CAN frames as other encoders write them: fields reversed, an unknown field, an overlong varint, a default
    left out, a 10-byte varint (to the library), one cut short (unparsable), one too long (bad frame)."""
    rng = np.random.default_rng(3)
    pressure = [(mf.T0_NS + i * 60_000_000, mf.pressure_payload(1, i, rng.normal(size=64) + 1.0,
                                                               resolution_deg=720.0 / 64)) for i in range(4)]

    def field(number, wire_type, payload):
        return _varint(number << 3 | wire_type) + payload

    odd = [
        field(4, 2, b"\x08" + bytes(range(8))) + field(3, 0, b"\x01") + field(2, 0, _varint(0x100)) + field(1, 0, b"\x01"),
        field(9, 5, b"abcd") + field(2, 0, _varint(0x101, pad=3)) + field(4, 2, b"\x02\x11\x22"),
        field(2, 0, _varint(0x102)),
        field(1, 0, _varint(2**64 - 1)) + field(2, 0, _varint(0x103)),
        field(2, 0, _varint(0x104)) + field(4, 2, b"\x05\x01"),
        field(2, 0, _varint(0x105)) + field(4, 2, b"\x09" + bytes(9)),
        mf.can_payload(1, 0x106, b"\x01\x02"),
    ]
    can = [(mf.T0_NS + 1000 + i * 10_000_000, odd[i % len(odd)]) for i in range(70)]
    return mf.write(tmp_path / "odd.mcap", pressure, can, chunk_size=512)


def _read(path, bulk: bool, monkeypatch):
    with monkeypatch.context() as m:
        if not bulk:
            m.setattr(wire, "flat_fields", lambda *a: None)
        rec = Recording(path)
        for _ in rec.stream():
            pass
    return rec


def test_a_chunk_of_odd_can_frames_reads_as_one_frame_at_a_time(odd_can_recording, monkeypatch):
    one, bulk = _read(odd_can_recording, False, monkeypatch), _read(odd_can_recording, True, monkeypatch)
    for name in ("log_time_ns", "bus", "frame_id", "extended", "length", "data"):
        a, b = getattr(one.can, name), getattr(bulk.can, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert [p.as_dict() for p in one.problems] == [p.as_dict() for p in bulk.problems]
    assert dict(one.message_counts) == dict(bulk.message_counts)
    kinds = {p.kind: p.count for p in bulk.problems}
    assert kinds.get("unparsable") == 10 and kinds.get("bad-frame") == 20  # 70 frames: 10 of each odd kind
    assert len(bulk.can) == 40 and 0x100 in bulk.can.frame_id and 0x105 not in bulk.can.frame_id
    assert bytes(bulk.can.data[0]) == bytes(range(8)) and bulk.can.bus[0] == 1 and bulk.can.extended[0]


def test_fixed_width_fields_are_little_endian():
    msg = ALL(f32=0x01020304, f64=0x0102030405060708, real=-2.5, single=0.75).SerializeToString()
    assert struct.pack("<I", 0x01020304) in msg
    assert _check_against_library(ALL, ALL_FIELDS, [msg]) == 1


# ------------------------------------------------------------------ the canonical layout, one step per field
PRESSURE = contract.contract_message_classes()[contract.PRESSURE_SCHEMA]


@st.composite
def canonical_message(draw, numbers=range(1, 13)):
    """Fields in number order, each at most once (what protobuf writes), now and then one out of place."""
    fields = sorted(draw(st.lists(encoded_field(numbers), max_size=8)), key=lambda b: b[0])
    body = b"".join(fields)
    if body and draw(st.integers(0, 9)) == 0:
        body = body[: draw(st.integers(0, len(body) - 1))]
    return body


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(canonical_message(range(1, 13)), encoded_message(range(1, 13))), min_size=1, max_size=20))
def test_fuzzed_encodings_decode_canonically_as_the_library_parses_them(messages):
    _check_against_library(ALL, ALL_FIELDS, messages, wire.decode_canonical)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(canonical_message(range(1, 7)), encoded_message(range(1, 7))), min_size=1, max_size=20))
def test_fuzzed_can_frames_decode_canonically_as_the_library_parses_them(messages):
    _check_against_library(CAN, wire.flat_fields(CAN, CAN_FIELDS), messages, wire.decode_canonical)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.booleans(),
                          st.binary(max_size=8)), min_size=1, max_size=50))
def test_what_the_library_writes_is_canonical(frames):
    messages = [CAN(bus=b, id=i, extended=e, data=d).SerializeToString() for b, i, e, d in frames]
    assert _check_against_library(CAN, wire.flat_fields(CAN, CAN_FIELDS), messages, wire.decode_canonical) == len(messages)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1), st.floats(), st.floats(), st.floats(),
                          st.binary(max_size=40), st.booleans()), min_size=1, max_size=20))
def test_pressure_blocks_the_library_writes_are_canonical_but_ten_byte_varints(blocks):
    messages = [PRESSURE(cylinder=c, cycle=n, start_angle_deg=a, resolution_deg=r, duration_s=d, samples=x,
                         pegged=p).SerializeToString() for c, n, a, r, d, x, p in blocks]
    long = sum(n >= 2**63 for _, n, *_ in blocks)  # a cycle beyond 2^63 is a 10-byte varint: to the library
    fields = wire.flat_fields(PRESSURE, PRESSURE_FIELDS)
    assert _check_against_library(PRESSURE, fields, messages, wire.decode_canonical) == len(messages) - long


def test_canonical_decoding_refuses_tags_of_two_bytes():
    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add(name="w.proto", package="w", syntax="proto3")
    m = f.message_type.add(name="W")
    m.field.add(name="far", number=16, type=_T.TYPE_UINT32, label=_T.LABEL_OPTIONAL)
    cls = contract.message_classes_from_fds(fds.SerializeToString())["w.W"]
    fields = wire.flat_fields(cls, ["far"])
    assert wire.decode_canonical(np.zeros(4, np.uint8), np.zeros(1, np.int64), np.ones(1, np.int64), fields) is None


# ------------------------------------------------------------------ a chunk's records found with numpy
def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _message(channel: int, payload: bytes, t: int = mf.T0_NS) -> bytes:
    return _record(0x05, struct.pack("<HIQQ", channel, 7, t, t) + payload)


def _walked(data: bytes):
    try:
        return [(op, a, b) for op, a, b in scan._records(data, 0, len(data))]
    except EOFError:
        return None


LOOKALIKE = b"\x05" + bytes(12) + b"\x05\x03" + bytes(7) + b"\x04\x10" + bytes(10)  # record heads inside a payload


@pytest.mark.parametrize("records", [
    [_message(1, b"abc"), _message(2, LOOKALIKE), _message(1, b"")],
    [_record(0x03, b"schema"), _record(0x04, b"channel"), _message(1, LOOKALIKE * 3), _message(1, b"\x05")],
    [_message(1, bytes(40)), _record(0x0E, b"unknown"), _message(1, b"x")],  # an unknown opcode: walked one by one
    [_message(1, b"x")[:-1]],  # cut short
    [_record(0x05, b"short")],  # a message record shorter than its head
    [_message(1, LOOKALIKE + b"\x05\x1c" + bytes(7))],
])
def test_records_found_with_numpy_are_those_walked_one_by_one(records):
    data = b"".join(records)
    found = wire.chunk_records(data)
    walked = _walked(data)
    if found is None:
        return  # the one-by-one walk decides
    assert walked is not None
    assert [(int(o), int(a), int(b)) for o, a, b in zip(*found)] == walked


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0x03, 0x04, 0x05, 0x05, 0x05, 0x0E]),
                          st.lists(st.sampled_from([b"\x05", b"\x03", b"\x00" * 7, b"\x04\x10", b"ab", b"\x00"]),
                                   max_size=12).map(b"".join)), min_size=1, max_size=30),
       st.integers(0, 3))
def test_fuzzed_chunks_find_the_records_the_walk_finds(records, cut):
    data = b"".join(_record(op, (struct.pack("<HIQQ", 1, 0, 0, 0) if op == 0x05 else b"") + body) for op, body in records)
    data = data[: len(data) - cut]
    found = wire.chunk_records(data)
    if found is not None:
        assert [(int(o), int(a), int(b)) for o, a, b in zip(*found)] == _walked(data)
    elif all(op != 0x0E for op, _ in records) and not cut:
        assert False, "a chunk of schemas, channels and messages only is found"


# ------------------------------------------------------------------ whole recordings, both ways
def _read_both(path, monkeypatch):
    """The recording read one message at a time (no chunk path) and through the chunk path with every chunk walked
    with numpy; then the same with the chunk path as it chooses (:data:`resotherm.ingest.scan.NUMPY_WALK_RECORD_BYTES`)."""
    out = []
    for mode in ("one by one", "numpy walk", "default"):
        with monkeypatch.context() as m:
            if mode == "one by one":
                m.setattr(wire, "flat_fields", lambda *a: None)
                m.setattr(scan, "chunk_records", lambda data: None)
            elif mode == "numpy walk":
                m.setattr(scan, "NUMPY_WALK_RECORD_BYTES", float("inf"))
            rec = Recording(path, batch_cycles=64)
            batches = list(rec.stream())
            tables = rec.can_tables() if len(rec.can) else {}
            out.append((rec, batches, tables))
    _assert_identical(out[0], out[2])
    return out[:2]


def _assert_identical(one, bulk):
    (rec_a, batches_a, tables_a), (rec_b, batches_b, tables_b) = one, bulk
    assert len(batches_a) == len(batches_b)
    for a, b in zip(batches_a, batches_b):
        assert (a.cylinder, a.start_angle_deg, a.resolution_deg) == (b.cylinder, b.start_angle_deg, b.resolution_deg)
        for name in ("cycle", "log_time_ns", "duration_s", "pegged", "samples"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    for name in ("log_time_ns", "bus", "frame_id", "extended", "length", "data"):
        x, y = getattr(rec_a.can, name), getattr(rec_b.can, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert tables_a.keys() == tables_b.keys()
    for name in tables_a:
        assert tables_a[name].equals(tables_b[name]) and tables_a[name].schema == tables_b[name].schema, name
    assert rec_a.automation_windows().equals(rec_b.automation_windows())
    assert [p.as_dict() for p in rec_a.problems] == [p.as_dict() for p in rec_b.problems]
    assert dict(rec_a.message_counts) == dict(rec_b.message_counts)
    assert (rec_a.first_log_time_ns, rec_a.last_log_time_ns) == (rec_b.first_log_time_ns, rec_b.last_log_time_ns)
    assert rec_a._pressure_index.keys() == rec_b._pressure_index.keys()


@pytest.mark.parametrize("name", ["steady-2pt.mcap", "wltp-tipout.mcap"])
def test_the_bundled_samples_read_the_same_through_the_chunk_path(name, monkeypatch):
    one, bulk = _read_both(SAMPLES_DIR / name, monkeypatch)
    assert len(bulk[0].can) > 1000 and bulk[1]
    _assert_identical(one, bulk)


def test_a_test_cell_like_recording_with_faults_reads_the_same_through_the_chunk_path(tmp_path, monkeypatch):
    out = tmp_path / "cell.mcap"
    simulate(SimulationOptions(test="free", out=out, duration_s=6.0, seed=5, chunk_size=200 * 1024,
                               faults=("unknown-can-id", "clock-step", "can-gap")))
    one, bulk = _read_both(out, monkeypatch)
    assert len(bulk[0].can) > 2000
    _assert_identical(one, bulk)


@pytest.fixture
def odd_pressure_recording(tmp_path):
    """Pressure blocks as other encoders write them (fields reversed, an unknown field, pegged written false, a
    10-byte cycle), and the bad ones the reader counts (duplicates, empty, cut short, out of range, wrong span)."""
    rng = np.random.default_rng(4)
    n = 64

    def block(i, **kw):
        values = dict(cylinder=1 + i % 2, cycle=i, start_angle_deg=-360.0, resolution_deg=720.0 / n, duration_s=0.06,
                      samples=rng.normal(size=n).astype("<f4").tobytes())
        values.update(kw)
        return PRESSURE(**values).SerializeToString()

    def field(number, wire_type, payload):
        return _varint(number << 3 | wire_type) + payload

    blocks = []
    for i in range(120):
        kind = i % 12
        if kind == 1:
            data = block(i)
            data = data[-(len(data) - data.index(b"\x32")):] + data[: data.index(b"\x32")]  # samples first
        elif kind == 2:
            data = block(i) + field(11, 0, b"\x05")  # an unknown field
        elif kind == 3:
            data = block(i) + field(7, 0, b"\x00")  # pegged written out as false
        elif kind == 4:
            data = block(i, cycle=2**63 + 5)  # beyond 2^63: bad header (10-byte varint, to the library)
        elif kind == 5:
            data = block(i, samples=b"")
        elif kind == 6:
            data = block(i)[:-3]  # cut short: unparsable
        elif kind == 7:
            data = block(i, cylinder=70)
        elif kind == 8:
            data = block(i, resolution_deg=1.0)  # 64 samples do not span 720 deg
        elif kind == 9:
            data = block(i, duration_s=float("nan"))
        else:
            data = block(i, pegged=bool(i % 3))
        blocks.append((mf.T0_NS + (i // 2) * 60_000_000, data))
    blocks += blocks[10:14]  # duplicates (same cylinder and start time)
    can = [(mf.T0_NS + 500 + i * 7_000_000, mf.can_payload(i % 2, 0x100, bytes(8))) for i in range(300)]
    return mf.write(tmp_path / "odd-pressure.mcap", blocks, can, chunk_size=2048)


def test_odd_pressure_blocks_read_the_same_through_the_chunk_path(odd_pressure_recording, monkeypatch):
    one, bulk = _read_both(odd_pressure_recording, monkeypatch)
    _assert_identical(one, bulk)
    kinds = {p.kind: p.count for p in bulk[0].problems}
    assert kinds["duplicate"] == 4 and kinds["unparsable"] == 10 and kinds["bad-block-header"] == 20
    assert sum(len(b) for b in bulk[1]) == 120 - 6 * 10  # kinds 4-9 skipped; 1-3 (other encodings) kept


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_the_same_through_the_chunk_path(compression, tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    pressure = [(mf.T0_NS + i * 60_000_000, mf.pressure_payload(1 + i % 4, i, rng.normal(size=7200) + 2.0))
                for i in range(40)]
    can = [(mf.T0_NS + 100 + i * 2_000_000, mf.can_payload(i % 2, 0x100 + i % 3, rng.bytes(8))) for i in range(1200)]
    path = mf.write(tmp_path / f"{compression}.mcap", pressure, can, compression=compression, chunk_size=100_000)
    one, bulk = _read_both(path, monkeypatch)
    _assert_identical(one, bulk)
