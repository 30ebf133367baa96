"""A tolerant, streaming scan of an MCAP file's records.

Reads from the start to the end of the data section without needing the summary, the
chunk indexes or the footer, so that what a broken logger leaves is still read:

- a file that ends mid-record (an abrupt stop) yields every complete record before the
  cut and reports the truncation with its byte offset;
- a chunk whose CRC does not match its data is reported and skipped (what validates is
  kept); an attachment with a bad CRC likewise;
- a record whose declared length runs past the end of the file, or beyond a size limit,
  ends the scan with a problem instead of an allocation;
- chunks compressed with zstd, lz4 or not at all.

Record layouts follow the MCAP specification; the rare records (schema, channel,
metadata, attachment) are parsed by python-mcap's own record classes, messages inside
chunks by a struct fast path (no object per message).
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO, Callable, Iterator

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Metadata, Schema

from .wire import chunk_records, message_heads

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x09, 0x0C, 0x0F
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
# Chunks of records smaller than this on average (the last chunk's) are walked with numpy (resotherm.ingest.wire.chunk_records:
# about 1 ms per MiB of records, whatever their number), larger ones one by one (about 1.5 us per record): a
# test-cell chunk of pressure blocks and CAN frames averages 3 KB a record, a chunk of CAN frames alone 50 bytes.
NUMPY_WALK_RECORD_BYTES = 1500.0
DEFAULT_RECORD_LIMIT = 256 << 20  # no chunk or attachment of a test-cell recording comes near 256 MiB


@dataclass
class Problem:
    """Something found while reading: ``kind`` is a short tag, ``detail`` a sentence."""

    kind: str
    detail: str
    channel: str = "-"
    offset: int | None = None
    count: int = 1

    def as_dict(self) -> dict:
        return {"kind": self.kind, "channel": self.channel, "detail": self.detail, "offset": self.offset,
                "count": self.count}


@dataclass
class ScanResult:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    truncated: bool = False
    footer: bool = False
    bytes_read: int = 0
    chunks: int = 0
    chunks_skipped: int = 0
    compressions: set[str] = field(default_factory=set)
    chunk_record_bytes: float = 0.0  # mean record size of the last chunk: whether the next is walked with numpy


MessageSink = Callable[[int, int, int, memoryview], None]  # channel id, sequence, log time, data


class BulkSink:
    """Channels whose messages a chunk hands on all at once (``on_chunk``), not one call per message.

    ``channels`` may grow during the scan (a reader adds a channel once it knows how to read it);
    ``on_chunk(channel_id, log_times, starts, ends, data)`` gets, for one chunk, the channel's messages
    in file order: their log times, and where their data starts and ends in ``data`` (the chunk's records).
    """

    def __init__(self, on_chunk: Callable[[int, list, list, list, bytes], None]):
        self.channels: set[int] = set()
        self.on_chunk = on_chunk


def _decompress(compression: str, data: bytes, size: int, limit: int = DEFAULT_RECORD_LIMIT) -> bytes:
    """The chunk's records, never more than its declared ``size`` (+1, to see a lie) nor than ``limit`` bytes:
    a compression bomb is refused before any large allocation."""
    if size > limit:
        raise ValueError(f"chunk declares {size} uncompressed bytes (limit {limit})")
    if compression == "zstd":
        try:
            declared = zstandard.frame_content_size(data)
        except zstandard.ZstdError:
            declared = -1  # not a frame header: the decompressor says what is wrong
        if declared > size:  # the frame says more than the chunk: read the bounded start, the caller refuses it
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as reader:
                return reader.read(size + 1)
        # one call, one allocation of at most size + 1 bytes (no pieces to join: a test hour is 5 GB of records)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size + 1)
    if compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    if compression == "":
        return data
    raise ValueError(f"unknown chunk compression {compression!r}")


def _records(buf: bytes | memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, content start, content end) of complete records in buf[start:end]."""
    pos = start
    head = _RECORD_HEAD.size
    while pos + head <= end:
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        body = pos + head
        if body + length > end:
            raise EOFError(pos)
        yield opcode, body, body + length
        pos = body + length
    if pos != end:
        raise EOFError(pos)


def scan(f: BinaryIO, on_message: MessageSink, result: ScanResult, record_limit: int = DEFAULT_RECORD_LIMIT,
         file_size: int | None = None, bulk: BulkSink | None = None) -> Iterator[None]:
    """Read every record of ``f`` from its start; messages go to ``on_message`` as they come, or, inside
    chunks, those of ``bulk``'s channels to ``bulk`` chunk by chunk.

    A generator: it yields after each top-level record (a chunk is about 1 MiB), so that a
    caller can hand on what the sink collected while the scan goes on; ``result`` fills in.
    """
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
        raise ValueError("the file is empty" if not magic else "not an MCAP file (bad magic)")
    pos = len(MAGIC)
    head_size = _RECORD_HEAD.size
    while True:
        head = f.read(head_size)
        if not head:
            result.truncated = True
            result.problems.append(Problem("truncated", "the file ends without a footer", offset=pos))
            break
        if len(head) < head_size:
            result.truncated = True
            result.problems.append(Problem("truncated", "the file ends inside a record header", offset=pos))
            break
        opcode, length = _RECORD_HEAD.unpack(head)
        remaining = None if file_size is None else file_size - pos - head_size
        if length > record_limit or (remaining is not None and length > remaining):
            kind = "truncated" if remaining is not None and length > remaining and length <= record_limit else "corrupt"
            result.truncated = True
            what = (f"record 0x{opcode:02x} of {length} bytes at offset {pos} runs past the end of the file"
                    if kind == "truncated" else f"record 0x{opcode:02x} declares {length} bytes (limit {record_limit})")
            result.problems.append(Problem(kind, what, offset=pos))
            break
        body = f.read(length)
        if len(body) < length:
            result.truncated = True
            result.problems.append(Problem("truncated", f"the file ends inside record 0x{opcode:02x} at offset {pos}",
                                           offset=pos))
            break
        try:
            _record(opcode, body, pos, on_message, result, bulk)
        except (struct.error, ValueError, OverflowError, EOFError, UnicodeDecodeError, zstandard.ZstdError, RuntimeError,
                McapError) as exc:  # OverflowError: a length field beyond any index inside a record
            result.problems.append(Problem("corrupt", f"record 0x{opcode:02x} at offset {pos} does not parse: {exc}",
                                           offset=pos))
            if opcode == OP_CHUNK:
                result.chunks_skipped += 1
        pos += head_size + length
        result.bytes_read = pos
        if opcode == OP_FOOTER:
            result.footer = True
            break
        yield


def _record(opcode: int, body: bytes, pos: int, on_message: MessageSink, result: ScanResult,
            bulk: BulkSink | None = None) -> None:
    if opcode == OP_CHUNK:
        _chunk(body, pos, on_message, result, bulk)
    elif opcode == OP_MESSAGE:
        channel_id, sequence, log_time, _ = _MESSAGE_HEAD.unpack_from(body, 0)
        on_message(channel_id, sequence, log_time, memoryview(body)[_MESSAGE_HEAD.size:])
    elif opcode == OP_SCHEMA:
        _schema(Schema.read(ReadDataStream(io.BytesIO(body))), result)
    elif opcode == OP_CHANNEL:
        _channel(Channel.read(ReadDataStream(io.BytesIO(body))), result)
    elif opcode == OP_METADATA:
        m = Metadata.read(ReadDataStream(io.BytesIO(body)))
        result.metadata[m.name] = dict(m.metadata)
    elif opcode == OP_ATTACHMENT:
        _attachment(body, pos, result)
    # header, indexes, statistics, summary offsets, data end and unknown opcodes carry nothing we need


def _schema(schema: Schema, result: ScanResult) -> None:
    if schema.id in result.schemas and result.schemas[schema.id] != schema:
        result.problems.append(Problem("schema-conflict", f"schema id {schema.id} is defined twice, differently"))
    result.schemas.setdefault(schema.id, schema)


def _channel(channel: Channel, result: ScanResult) -> None:
    if channel.id in result.channels and result.channels[channel.id] != channel:
        result.problems.append(Problem("channel-conflict", f"channel id {channel.id} is defined twice, differently",
                                       channel=channel.topic))
    result.channels.setdefault(channel.id, channel)


def _attachment(body: bytes, pos: int, result: ScanResult) -> None:
    att = Attachment.read(ReadDataStream(io.BytesIO(body)))
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    if crc != 0 and zlib.crc32(memoryview(body)[:-4]) != crc:
        result.problems.append(Problem("crc", f"attachment {att.name!r} at offset {pos} fails its CRC: skipped",
                                       offset=pos))
        return
    result.attachments.append(att)


def _chunk(body: bytes, pos: int, on_message: MessageSink, result: ScanResult, bulk: BulkSink | None = None) -> None:
    _start, _end, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    off = _CHUNK_HEAD.size
    (clen,) = struct.unpack_from("<I", body, off)
    compression = bytes(body[off + 4 : off + 4 + clen]).decode("utf-8")
    off += 4 + clen
    (rlen,) = struct.unpack_from("<Q", body, off)
    off += 8
    if off + rlen > len(body):
        raise ValueError("chunk records run past the chunk")
    result.chunks += 1
    result.compressions.add(compression or "none")
    if compression not in ("zstd", "lz4", ""):
        result.chunks_skipped += 1
        result.problems.append(Problem("compression", f"chunk at offset {pos} uses unknown compression {compression!r}: "
                                                      "skipped", offset=pos))
        return
    data = _decompress(compression, body[off : off + rlen], size)
    if len(data) != size:
        raise ValueError(f"chunk decompresses to {len(data)} bytes, not the declared {size}")
    if crc != 0 and zlib.crc32(data) != crc:
        result.chunks_skipped += 1
        result.problems.append(Problem("crc", f"chunk at offset {pos} fails its CRC: its messages are skipped",
                                       offset=pos))
        return
    if bulk is not None and bulk.channels and result.chunk_record_bytes < NUMPY_WALK_RECORD_BYTES:
        found = chunk_records(data)
        if found is not None:
            result.chunk_record_bytes = len(data) / max(found[0].size, 1)
            _chunk_found(data, found, on_message, result, bulk)
            return
    counted = _Counted(_records(data, 0, len(data)))
    _chunk_walk(data, counted, on_message, result, bulk)
    result.chunk_record_bytes = len(data) / max(counted.n, 1)


class _Counted:
    """An iterator that counts what it hands on."""

    def __init__(self, it):
        self.it, self.n = it, 0

    def __iter__(self):
        for item in self.it:
            self.n += 1
            yield item


def _chunk_walk(data: bytes, records, on_message: MessageSink, result: ScanResult, bulk: BulkSink | None,
                held: dict | None = None) -> None:
    """A chunk's records one at a time (``records``: (opcode, start, end)); ``held``: bulk messages so far."""
    view = memoryview(data)
    msg_head = _MESSAGE_HEAD
    skip = msg_head.size
    in_bulk = bulk.channels if bulk is not None else ()
    held = {} if held is None else held  # bulk channel -> its messages' log times, starts, ends
    try:
        for opcode, a, b in records:
            if opcode == OP_MESSAGE:
                channel_id, sequence, log_time, _ = msg_head.unpack_from(data, a)
                if channel_id in in_bulk:
                    times, starts, ends = held.get(channel_id) or held.setdefault(channel_id, ([], [], []))
                    times.append(log_time)
                    starts.append(a + skip)
                    ends.append(b)
                else:
                    on_message(channel_id, sequence, log_time, view[a + skip : b])
            elif opcode == OP_SCHEMA:
                _schema(Schema.read(ReadDataStream(io.BytesIO(data[a:b]))), result)
            elif opcode == OP_CHANNEL:
                _channel(Channel.read(ReadDataStream(io.BytesIO(data[a:b]))), result)
    finally:  # what was read before a broken record is kept, as for the other channels
        for channel_id, (times, starts, ends) in held.items():
            bulk.on_chunk(channel_id, times, starts, ends, data)


def _chunk_found(data: bytes, found, on_message: MessageSink, result: ScanResult, bulk: BulkSink) -> None:
    """A chunk whose records :func:`resotherm.ingest.wire.chunk_records` found: the bulk channels' messages as arrays, the
    rest (other channels' messages, schemas, channels) one by one in file order, as :func:`_chunk_walk` would.
    Should a record make another channel a bulk one, the chunk's remaining records are walked one by one."""
    opcode, starts, ends = found
    is_msg = opcode == OP_MESSAGE
    channel, _sequence, log_time = message_heads(data, starts[is_msg])
    in_bulk = bulk.channels
    known = frozenset(in_bulk)
    to_bulk = np.zeros(opcode.size, dtype=bool)
    to_bulk[is_msg] = np.isin(channel, np.fromiter(known, dtype=np.int64, count=len(known)))
    rec_channel = np.zeros(opcode.size, dtype=np.int64)
    rec_channel[is_msg] = channel
    rec_time = np.zeros(opcode.size, dtype=np.uint64)
    rec_time[is_msg] = log_time
    done = opcode.size  # records handled (the bulk ones before it are handed on)
    view = memoryview(data)
    msg_head = _MESSAGE_HEAD
    skip = msg_head.size
    rest = None
    try:
        for j in np.flatnonzero(~to_bulk).tolist():
            done = j
            op, a, b = int(opcode[j]), int(starts[j]), int(ends[j])
            if op == OP_MESSAGE:
                channel_id, sequence, t, _ = msg_head.unpack_from(data, a)
                on_message(channel_id, sequence, t, view[a + skip : b])
            elif op == OP_SCHEMA:
                _schema(Schema.read(ReadDataStream(io.BytesIO(data[a:b]))), result)
            elif op == OP_CHANNEL:
                _channel(Channel.read(ReadDataStream(io.BytesIO(data[a:b]))), result)
            if len(in_bulk) != len(known):  # a channel became a bulk one: walk the rest one by one
                done = j + 1
                rest = zip(opcode[done:].tolist(), starts[done:].tolist(), ends[done:].tolist())
                break
        else:
            done = opcode.size
    finally:
        rows = np.flatnonzero(to_bulk[:done])
        held = {}
        for cid in np.unique(rec_channel[rows]).tolist():
            mine = rows[rec_channel[rows] == cid]
            held[cid] = (rec_time[mine], starts[mine] + skip, ends[mine])
        if rest is None:
            for cid, (times, a, b) in held.items():
                bulk.on_chunk(cid, times, a, b, data)
    if rest is not None:
        _chunk_walk(data, rest, on_message, result, bulk,
                    {cid: tuple(col.tolist() for col in cols) for cid, cols in held.items()})
