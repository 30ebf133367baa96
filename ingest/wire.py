"""Protobuf wire format, decoded for many small messages at once.

A test hour holds about 1.9 million ``CanFrame`` messages; a protobuf object per frame costs
more than reading the file. :func:`decode_flat` walks the fields of every message of one
chunk together (one numpy step per field, not per message) and returns columns. It handles
what a well-behaved encoder writes: the wanted singular scalar and bytes fields in any
order, repeated (the last wins, as in protobuf), absent (the type's zero), and unknown
fields skipped by wire type. Anything else (a varint beyond the field's range, a field with
an unexpected wire type, a group, a message cut short) is marked irregular: the caller
parses those with the protobuf library, so what it accepts, rejects or reads stays the
library's. :func:`decode_canonical` does the same in one numpy step per field for the layout
protobuf's own encoders write (fields in number order, each at most once), leaving the rest to
:func:`decode_flat`. :func:`chunk_records` finds a decompressed chunk's records with numpy (the
scan uses it for chunks of small records, where a Python step per record costs more).
``tests/test_ingest_wire.py`` checks the columns against the library on fuzzed encodings, the
records against the one-by-one walk, and whole recordings read both ways.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from google.protobuf import descriptor

_FD = descriptor.FieldDescriptor
MAX_FIELDS = 32  # fields walked per message before the rest go to the library
_VARINT_BYTES = 9  # up to 63 bits: every in-range value of the types below (longer ones go to the library)

# type -> (wire type, kind, largest value as read off the wire)
_TYPES = {
    _FD.TYPE_UINT32: (0, "uint", (1 << 32) - 1),
    _FD.TYPE_UINT64: (0, "uint", None),  # 64-bit types: a 10-byte varint (beyond 2^63) goes to the library anyway
    _FD.TYPE_INT32: (0, "uint", (1 << 31) - 1),  # non-negative only: a negative int32 is a 10-byte varint
    _FD.TYPE_INT64: (0, "uint", None),
    _FD.TYPE_SINT32: (0, "zigzag", (1 << 32) - 1),
    _FD.TYPE_SINT64: (0, "zigzag", None),
    _FD.TYPE_BOOL: (0, "bool", 1),
    _FD.TYPE_FIXED32: (5, "uint", (1 << 32) - 1),
    _FD.TYPE_FIXED64: (1, "uint", None),
    _FD.TYPE_FLOAT: (5, "float", None),
    _FD.TYPE_DOUBLE: (1, "double", None),
    _FD.TYPE_BYTES: (2, "bytes", None),
}


@dataclass(frozen=True)
class Field:
    name: str
    number: int
    wire_type: int
    kind: str
    max_raw: int | None


def flat_fields(message_class, names) -> dict[int, Field] | None:
    """The wanted fields of a message class, by number, or None when one is of a shape this module does not
    decode (repeated, a message, a string): then every message goes to the library."""
    fields = {}
    for name in names:
        fd = message_class.DESCRIPTOR.fields_by_name[name]
        if fd.type not in _TYPES or fd.is_repeated:
            return None
        wire_type, kind, max_raw = _TYPES[fd.type]
        fields[fd.number] = Field(name, fd.number, wire_type, kind, max_raw)
    return fields


def _varints(buf: np.ndarray, pos: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value uint64, position after it, ok) of the varint at each ``pos``; not ok when it runs to ``end`` or
    beyond 63 bits. One-byte varints (tags, small values) take one gather; the rest a window of bytes."""
    first = buf[np.minimum(pos, buf.size - 1)]
    ok = (first < 0x80) & (pos < end)
    value, after = first.astype(np.uint64), pos + 1
    longer = np.flatnonzero(~ok)
    if longer.size:
        p, e = pos[longer], end[longer]
        k = np.arange(_VARINT_BYTES)
        at = p[:, None] + k
        window = buf[np.minimum(at, buf.size - 1)]
        last = (at < e[:, None]) & (window < 0x80)
        ok[longer] = last.any(axis=1)
        length = np.argmax(last, axis=1) + 1
        bits = (window & 0x7F).astype(np.uint64) << (7 * k).astype(np.uint64)
        value[longer] = np.where(k < length[:, None], bits, np.uint64(0)).sum(axis=1, dtype=np.uint64)
        after[longer] = p + length
    return value, after, ok


def _fixed(buf: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    """Little-endian unsigned integers of ``width`` bytes at each ``pos`` (the caller checked the bounds)."""
    b = buf[np.minimum(pos[:, None] + np.arange(width), buf.size - 1)].astype(np.uint64)
    return (b << (8 * np.arange(width, dtype=np.uint64))).sum(axis=1, dtype=np.uint64)


def decode_flat(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, fields: dict[int, Field]):
    """Columns of the messages ``buf[starts[i]:ends[i]]`` (uint8 buffer, int64 offsets).

    Returns ``(columns, regular)``: ``columns[name]`` is uint64 (integers; zigzag already undone as the
    two's-complement bit pattern), bool, float32/float64, or for bytes an ``(offset, length)`` pair of int64
    arrays into ``buf``; ``regular[i]`` is False for a message to hand to the library (its columns are then
    meaningless).
    """
    n = starts.size
    pos = starts.astype(np.int64, copy=True)
    end = ends.astype(np.int64, copy=False)
    regular = np.ones(n, dtype=bool)
    raw = {num: np.zeros(n, dtype=np.uint64) for num in fields}
    offset = {num: np.zeros(n, dtype=np.int64) for num, f in fields.items() if f.kind == "bytes"}
    active = np.flatnonzero(pos < end)
    for _ in range(MAX_FIELDS):
        if active.size == 0:
            break
        p, e = pos[active], end[active]
        tag, p, ok = _varints(buf, p, e)
        number, wire = (tag >> np.uint64(3)).astype(np.int64), (tag & np.uint64(7)).astype(np.int64)
        ok &= (number > 0) & (number < 1 << 29)  # what protobuf accepts as a field number
        value = np.zeros(active.size, dtype=np.uint64)
        after = p.copy()
        # the wire types: the value's bounds first, then its bytes
        is_varint, is_len = ok & (wire == 0), ok & (wire == 2)
        for mask, width in ((ok & (wire == 1), 8), (ok & (wire == 5), 4)):
            after[mask] = p[mask] + width
            fits = mask & (after <= e)
            value[fits] = _fixed(buf, p[fits], width)
            ok &= ~mask | fits
        if is_varint.any():
            v, a, good = _varints(buf, p[is_varint], e[is_varint])
            value[is_varint], after[is_varint] = v, a
            ok[is_varint] &= good
        length = np.zeros(active.size, dtype=np.int64)
        if is_len.any():
            v, a, good = _varints(buf, p[is_len], e[is_len])
            length[is_len] = np.minimum(v, np.uint64(1 << 62)).astype(np.int64)
            after[is_len] = a + length[is_len]
            ok[is_len] &= good & (after[is_len] <= e[is_len])
        ok &= (wire == 0) | (wire == 1) | (wire == 2) | (wire == 5)  # 3, 4: groups; 6, 7: no such wire type
        for num, f in fields.items():
            mine = ok & (number == num)
            if not mine.any():
                continue
            wrong = mine & (wire != f.wire_type)
            if f.max_raw is not None:
                wrong |= mine & (value > np.uint64(f.max_raw))
            ok &= ~wrong
            mine &= ~wrong
            rows = active[mine]
            if f.kind == "bytes":
                offset[num][rows], raw[num][rows] = after[mine] - length[mine], length[mine].astype(np.uint64)
            else:
                raw[num][rows] = value[mine]
        regular[active[~ok]] = False
        pos[active] = after
        active = active[ok & (after < e)]
    regular[active] = False  # more fields than walked
    return _columns(raw, offset, fields), regular


def decode_canonical(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, fields: dict[int, Field]):
    """As :func:`decode_flat`, for messages laid out as protobuf's own encoders write them: the wanted fields in
    the order of their numbers, each at most once (absent: the default), nothing else. One numpy step per field,
    whatever the message; a message laid out otherwise (other order, unknown or repeated fields, a wrong wire type,
    a value out of range, cut short) is not regular: hand it to :func:`decode_flat` or the library. None when a
    field's tag takes more than one byte (numbers from 16): then use :func:`decode_flat`."""
    if any((num << 3 | f.wire_type) >= 0x80 for num, f in fields.items()):
        return None
    n = starts.size
    pos = starts.astype(np.int64, copy=True)
    end = ends.astype(np.int64, copy=False)
    regular = np.ones(n, dtype=bool)
    raw = {num: np.zeros(n, dtype=np.uint64) for num in fields}
    offset = {num: np.zeros(n, dtype=np.int64) for num, f in fields.items() if f.kind == "bytes"}
    last = max(buf.size - 1, 0)
    for num in sorted(fields):
        f = fields[num]
        here = np.flatnonzero((pos < end) & (buf[np.minimum(pos, last)] == (num << 3 | f.wire_type)))
        if here.size == 0:
            continue
        p, e = pos[here] + 1, end[here]
        if f.wire_type == 0:
            value, after, ok = _varints(buf, p, e)
            if f.max_raw is not None:
                ok &= value <= np.uint64(f.max_raw)
        elif f.wire_type == 2:
            length, data_at, ok = _varints(buf, p, e)
            length = np.minimum(length, np.uint64(1 << 62)).astype(np.int64)
            after = data_at + length
            ok &= after <= e
            offset[num][here] = data_at
            value = length.astype(np.uint64)
        else:
            width = 8 if f.wire_type == 1 else 4
            after = p + width
            ok = after <= e
            value = _fixed(buf, np.where(ok, p, 0), width)
        raw[num][here] = np.where(ok, value, np.uint64(0))
        regular[here[~ok]] = False
        pos[here] = after
    regular &= pos == end
    return _columns(raw, offset, fields), regular


def _columns(raw: dict[int, np.ndarray], offset: dict[int, np.ndarray], fields: dict[int, Field]) -> dict:
    columns = {}
    for num, f in fields.items():
        r = raw[num]
        if f.kind == "bytes":
            columns[f.name] = (offset[num], r.astype(np.int64))
        elif f.kind == "zigzag":
            columns[f.name] = (r >> np.uint64(1)) ^ (np.uint64(0) - (r & np.uint64(1)))
        elif f.kind == "bool":
            columns[f.name] = r != 0
        elif f.kind == "float":
            columns[f.name] = r.astype(np.uint32).view(np.float32)
        elif f.kind == "double":
            columns[f.name] = r.view(np.float64)
        else:
            columns[f.name] = r
    return columns


# ---------------------------------------------------------------------------------------------- chunk records
MESSAGE_HEAD = 22  # an MCAP message record's fixed part: channel id u16, sequence u32, log time u64, publish time u64
_RECORD_OPCODES = (0x03, 0x04, 0x05)  # what a chunk holds: schemas, channels, messages


def chunk_records(data) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(opcode uint8, body start int64, body end int64) of every record of a decompressed chunk, found with numpy
    instead of one Python step per record; None when this shortcut cannot vouch for the result (the caller then
    walks the records one by one, which also says what is wrong with them).

    Every position that could start a message record (the opcode byte, and a length whose high bytes are zero so
    that the record ends inside the chunk) is a candidate (schema and channel records too, when the messages alone
    do not make the chain); the records are the chain of candidates from offset 0, each starting where the one
    before ends, which must end exactly at the chunk's end. The chain proves itself: a candidate that merely looks
    like a record (a 0x05 byte before zeros inside a payload) is never reached from a true record; a true record
    the candidates miss (an unknown opcode) breaks the chain and gives None. Message records shorter than their
    fixed head give None too.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    n = buf.size
    if n < 9:
        return None
    head = buf[: n - 8]  # positions where a record head (opcode, u64 length) fits
    found = _chain(buf, np.flatnonzero(head == 0x05))  # messages only: one compare over the chunk
    if found is None:  # schemas or channels in the chunk (or no chain at all)
        found = _chain(buf, np.flatnonzero((head - np.uint8(_RECORD_OPCODES[0])) < np.uint8(len(_RECORD_OPCODES))))
    if found is None:
        return None
    opcode, start, end = found
    if (end[opcode == 0x05] - start[opcode == 0x05] < MESSAGE_HEAD).any():
        return None
    return found


def _chain(buf: np.ndarray, cand: np.ndarray):
    """The records among the candidate offsets ``cand`` (sorted), chained from 0 to the end, or None."""
    n = buf.size
    if cand.size == 0 or cand[0] != 0:
        return None
    high = max(1, (n.bit_length() + 7) // 8)  # a length that fits the chunk has bytes high..7 zero
    for k in range(8, high, -1):  # the length's bytes high..7, at p + 1 + high .. p + 8
        cand = cand[buf[cand + k] == 0]
        if cand.size == 0 or cand[0] != 0:
            return None
    length = buf[cand + 1].astype(np.int64)
    for k in range(1, high):
        length |= buf[cand + 1 + k].astype(np.int64) << (8 * k)
    after = cand + 9 + length
    fits = after <= n
    cand, after = cand[fits], after[fits]
    if cand.size == 0 or cand[0] != 0:
        return None
    if not (after[-1] == n and np.array_equal(after[:-1], cand[1:])):
        # some candidates are not records: follow the chain from 0 (Python per record, but rare)
        succ = np.searchsorted(cand, after)
        hit = (succ < cand.size) & (cand[np.minimum(succ, cand.size - 1)] == after)
        path, i, after_l, succ_l, hit_l = [], 0, after.tolist(), succ.tolist(), hit.tolist()
        while True:
            path.append(i)
            if after_l[i] == n:
                break
            if not hit_l[i]:
                return None
            i = succ_l[i]
        path = np.array(path, dtype=np.int64)
        cand, after = cand[path], after[path]
    return buf[cand], cand + 9, after


def message_heads(data, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(channel id int64, sequence int64, log time uint64) of the message records whose bodies start at ``starts``."""
    buf = np.frombuffer(data, dtype=np.uint8)
    head = buf[starts[:, None] + np.arange(14)]  # channel id, sequence, log time
    channel = head[:, 0].astype(np.int64) | head[:, 1].astype(np.int64) << 8
    sequence = np.ascontiguousarray(head[:, 2:6]).view("<u4").reshape(-1).astype(np.int64)
    log_time = np.ascontiguousarray(head[:, 6:14]).view("<u8").reshape(-1)
    return channel, sequence, log_time
