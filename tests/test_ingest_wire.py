"""The column decoder of the protobuf wire format (``ingest/wire.py``) against the protobuf library.

Every message the decoder calls regular must be one the library parses, to the same values;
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

from ingest import contract, wire
from ingest.recording import CAN_FIELDS, Recording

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


def _check_against_library(cls, fields, messages: list[bytes]) -> int:
    """Decode ``messages`` packed in one buffer; every regular one equals the library's parse. Returns how many
    were regular."""
    buf = np.frombuffer(b"\xaa" + b"".join(messages) + b"\xff\xff", dtype=np.uint8)  # bytes around: no reading past
    lengths = np.array([len(m) for m in messages], dtype=np.int64)
    starts = 1 + np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    columns, regular = wire.decode_flat(buf, starts, starts + lengths, fields)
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
