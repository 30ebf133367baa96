"""One test-cell recording, read in a single streaming pass.

>>> rec = Recording("night/run-17.mcap")
>>> for batch in rec.stream():          # pressure, batch by batch, as the file is read
...     batch.samples                   # (n_cycles, n_samples) float32, bar
>>> rec.can_tables()                    # one polars table per DBC message, units in the names
>>> rec.automation_windows()            # the steady windows of /automation/point
>>> rec.problems                        # everything found along the way, nothing silently dropped

Pressure is yielded as it is read (memory does not grow with the recording); CAN frames
(about 40 MB per test hour), automation messages and the quality record are collected
and are complete once :meth:`Recording.stream` is exhausted.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import jsonschema
import numpy as np
import polars as pl
from google.protobuf import descriptor
from google.protobuf.message import DecodeError

from . import can as can_decode
from . import contract, wire
from .batch import PressureBatch  # noqa: F401  (re-exported: the reader yields them)
from .errors import DbcError, IngestError, MissingChannel, NotAnMcapFile, SchemaMismatch
from .scan import DEFAULT_RECORD_LIMIT, MAGIC, BulkSink, Problem, ScanResult, scan

if TYPE_CHECKING:
    import cantools

MAX_SAMPLES_PER_BLOCK = 1 << 20
MAX_CYLINDERS = 64
CYCLE_DEG = 720.0  # a four-stroke cycle: every pressure block spans it (the recording contract)
CAN_DECODE_FRAMES = 8192  # CAN frames decoded together (bulk path): a fraction of a MB, whatever the recording
DUPLICATE_WINDOW = 4096  # pressure blocks remembered for duplicate detection (bounded memory)
_MAX_TIME_NS = (1 << 63) - 1  # log times are u64 in MCAP; beyond int64 no clock of ours can be
_MAX_CYCLE = (1 << 63) - 1  # a block of more than 1 M samples (4 MiB) is refused, not allocated
_FD = descriptor.FieldDescriptor
_INTEGER = {_FD.TYPE_UINT32, _FD.TYPE_UINT64, _FD.TYPE_INT32, _FD.TYPE_INT64, _FD.TYPE_SINT32, _FD.TYPE_SINT64,
            _FD.TYPE_FIXED32, _FD.TYPE_FIXED64}
_REAL = {_FD.TYPE_DOUBLE, _FD.TYPE_FLOAT}
PRESSURE_FIELDS = {"cylinder": _INTEGER, "cycle": _INTEGER, "start_angle_deg": _REAL, "resolution_deg": _REAL,
                   "duration_s": _REAL, "samples": {_FD.TYPE_BYTES}, "pegged": {_FD.TYPE_BOOL}}
CAN_FIELDS = {"bus": _INTEGER, "id": _INTEGER, "extended": {_FD.TYPE_BOOL}, "data": {_FD.TYPE_BYTES}}


@dataclass
class CanFrames:
    """Every CAN frame of the recording, in file order."""

    log_time_ns: np.ndarray
    bus: np.ndarray
    frame_id: np.ndarray
    extended: np.ndarray
    length: np.ndarray
    data: np.ndarray  # (n, 8) uint8, zero-padded

    def __len__(self) -> int:
        return int(self.frame_id.size)


def _check_fields(message_class, wanted: dict, path: str, topic: str, schema_name: str) -> None:
    fields = message_class.DESCRIPTOR.fields_by_name
    for name, types in wanted.items():
        if name not in fields:
            raise SchemaMismatch(path, topic, f"schema {schema_name!r} has no field {name!r}: not the contract's")
        if fields[name].type not in types:
            raise SchemaMismatch(path, topic, f"schema {schema_name!r}: field {name!r} has the wrong type")


def _in_range(length, bus, frame_id):
    """CAN frames the contract can hold: payload of at most 8 bytes, bus 0..255, an (extended) 29-bit id. Scalars
    (one frame parsed by protobuf) or arrays (the decoded columns, where a negative value reads as a huge uint64)."""
    return (length <= 8) & (bus >= 0) & (bus <= 255) & (frame_id >= 0) & (frame_id <= 0x1FFFFFFF)


def _decode_two_ways(buf, starts, ends, fields):
    """:func:`resotherm.ingest.wire.decode_canonical` for what protobuf's encoders write, :func:`resotherm.ingest.wire.decode_flat` for
    the messages it leaves (other valid encodings); what neither calls regular is the library's."""
    found = wire.decode_canonical(buf, starts, ends, fields)
    if found is None:
        return wire.decode_flat(buf, starts, ends, fields)
    columns, regular = found
    rest = np.flatnonzero(~regular)
    if rest.size:
        more, more_regular = wire.decode_flat(buf, starts[rest], ends[rest], fields)
        for name, col in more.items():
            if isinstance(col, tuple):
                columns[name][0][rest], columns[name][1][rest] = col
            else:
                columns[name][rest] = col
        regular[rest] = more_regular
    return columns, regular


class _Buffer:
    """Growing columns of one cylinder and sample layout."""

    def __init__(self):
        self.cycle, self.time, self.duration, self.pegged, self.samples = [], [], [], [], []

    def __len__(self):
        return len(self.cycle)


class Recording:
    """A recording file; read it with :meth:`stream` (once) or :meth:`read`."""

    def __init__(self, path: str | os.PathLike, dbc: str | os.PathLike | None = None, batch_cycles: int = 256,
                 record_limit: int = DEFAULT_RECORD_LIMIT):
        self.path = Path(path)
        self.name = str(path)
        self.batch_cycles = max(1, int(batch_cycles))
        self.record_limit = record_limit
        self.user_dbc = Path(dbc) if dbc is not None else None
        self.scan = ScanResult()
        self.message_counts: dict[str, int] = defaultdict(int)
        self.first_log_time_ns: int | None = None
        self.last_log_time_ns: int | None = None
        self._handlers: dict[int, object] = {}
        self._bulk = BulkSink(self._on_chunk)  # channels decoded a chunk at a time (CAN: 90 % of the messages)
        self._bulk_readers: dict[int, object] = {}
        self._buffers: dict[tuple, _Buffer] = {}
        self._ready: deque[PressureBatch] = deque()
        self._pressure_index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
        # duplicates are repeats a logger writes close together: remember the latest keys only
        self._pressure_seen: set[tuple[int, int]] = set()
        self._pressure_seen_order: deque[tuple[int, int]] = deque()
        self._can_parts: list[tuple] = []
        self._can_rows: list[tuple] = []
        self._can_pending: list[tuple] = []  # (log times, compact message bytes, lengths) of chunks not decoded yet
        self._can_pending_frames = 0
        self._can_decoder = None
        self._automation: list[tuple[int, dict]] = []
        self._channel_times: dict[str, list[np.ndarray]] = defaultdict(list)
        self._channel_pending: dict[str, list[int]] = defaultdict(list)
        self._counts = defaultdict(int)  # problem tallies by (kind, channel)
        self._undefined_channels: dict[int, int] = defaultdict(int)
        self._streamed = False
        self.can: CanFrames | None = None
        self._dbc: tuple[cantools.database.can.Database, str] | None = None

    # ------------------------------------------------------------------ reading
    @property
    def problems(self) -> list[Problem]:
        return self.scan.problems

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return self.scan.metadata

    @property
    def attachments(self):
        return self.scan.attachments

    @property
    def topics(self) -> dict[str, str]:
        """topic -> schema name of every channel seen."""
        return {ch.topic: (self.scan.schemas[ch.schema_id].name if ch.schema_id in self.scan.schemas else "")
                for ch in self.scan.channels.values()}

    def stream(self) -> Iterator[PressureBatch]:
        """Pressure batches as the file is read; CAN, automation and quality are complete afterwards."""
        if self._streamed:
            raise RuntimeError(f"{self.name}: a recording is streamed once; open it again to re-read")
        self._streamed = True
        try:
            size = self.path.stat().st_size
            f = open(self.path, "rb")
        except OSError as exc:
            raise IngestError(self.name, "-", f"cannot open: {exc.strerror or exc}") from None
        with f:
            try:
                for _ in scan(f, self._on_message, self.scan, self.record_limit, size, self._bulk):
                    self._flush_can_rows()
                    self._flush_times()
                    while self._ready:
                        yield self._ready.popleft()
            except ValueError as exc:  # magic: nothing of this file is MCAP
                raise NotAnMcapFile(self.name, "-", str(exc)) from None
        for key in list(self._buffers):
            self._flush(key)
        self._flush_can_rows(final=True)
        self._flush_times()
        while self._ready:
            yield self._ready.popleft()
        self._finish()

    def close(self) -> None:
        """Let go of what the pass gathered for the tables (the raw CAN frames, every channel's times, the pressure
        index) once they have been taken (:meth:`can_tables` and the rest), and of the message handlers: they refer
        to the recording, a reference cycle that would keep all of it until the garbage collector runs (a test
        hour's raw frames through the per-cycle chain). Metadata, counts, problems and quality stay."""
        self._handlers.clear()
        self._bulk_readers.clear()
        self._bulk = self._can_decoder = None
        self._buffers.clear()
        self._ready.clear()
        self._pressure_index.clear()
        self._pressure_seen.clear()
        self._pressure_seen_order.clear()
        self._can_parts, self._can_rows, self._can_pending = [], [], []
        self._channel_times.clear()
        self._channel_pending.clear()
        self.can = None

    def read(self) -> dict[int, PressureBatch]:
        """The whole recording at once: one batch per cylinder (small files and tests)."""
        per_cylinder: dict[int, list[PressureBatch]] = defaultdict(list)
        for batch in self.stream():
            per_cylinder[batch.cylinder].append(batch)
        return {c: concat_batches(b) for c, b in sorted(per_cylinder.items())}

    # ------------------------------------------------------------------ per message
    def _on_message(self, channel_id: int, sequence: int, log_time: int, data: memoryview) -> None:
        if log_time > _MAX_TIME_NS:
            self._tally("bad-time", "-")
            return
        handler = self._handlers.get(channel_id)
        if handler is None:
            handler = self._handler_for(channel_id)
            if handler is None:
                return
        if self.first_log_time_ns is None or log_time < self.first_log_time_ns:
            self.first_log_time_ns = log_time
        if self.last_log_time_ns is None or log_time > self.last_log_time_ns:
            self.last_log_time_ns = log_time
        handler(log_time, data)

    def _handler_for(self, channel_id: int):
        channel = self.scan.channels.get(channel_id)
        if channel is None:
            self._undefined_channels[channel_id] += 1
            return None
        topic = channel.topic
        schema = self.scan.schemas.get(channel.schema_id)
        if topic == contract.PRESSURE_TOPIC:
            cls = self._protobuf_class(topic, channel, schema, contract.PRESSURE_SCHEMA, PRESSURE_FIELDS, fatal=True)
            handler = self._pressure_handler(cls)  # one block at a time: a chunk-at-a-time reader measured no faster
        elif topic == contract.CAN_TOPIC:
            cls = self._protobuf_class(topic, channel, schema, contract.CAN_SCHEMA, CAN_FIELDS, fatal=False)
            handler = self._can_handler(cls) if cls is not None else self._ignore(topic)
            fields = wire.flat_fields(cls, CAN_FIELDS) if cls is not None else None
            if fields is not None:
                self._bulk_readers[channel_id] = self._can_chunk_reader(cls, fields)
                self._bulk.channels.add(channel_id)
        elif topic == contract.AUTOMATION_TOPIC:
            handler = self._automation_handler(topic, channel, schema)
        else:
            handler = self._ignore(topic)
        self._handlers[channel_id] = handler
        return handler

    def _ignore(self, topic: str):
        def handle(log_time, data):
            self.message_counts[topic] += 1
        return handle

    def _protobuf_class(self, topic, channel, schema, expected, fields, fatal: bool):
        try:
            if channel.message_encoding != "protobuf":
                raise SchemaMismatch(self.name, topic, f"message encoding {channel.message_encoding!r}, "
                                                       "the contract says 'protobuf'")
            if schema is None:
                raise SchemaMismatch(self.name, topic, f"schema id {channel.schema_id} is not defined in the file")
            if schema.name != expected or schema.encoding != "protobuf":
                raise SchemaMismatch(self.name, topic, f"schema {schema.name!r} ({schema.encoding}), "
                                                       f"the contract says {expected!r} (protobuf)")
            try:
                classes = contract.message_classes_from_fds(schema.data)
            except (DecodeError, TypeError, KeyError, ValueError) as exc:
                raise SchemaMismatch(self.name, topic, f"schema {schema.name!r}: the FileDescriptorSet does not parse "
                                                       f"({exc})") from None
            if expected not in classes:
                raise SchemaMismatch(self.name, topic, f"schema {schema.name!r}: its FileDescriptorSet does not define "
                                                       f"{expected!r}")
            _check_fields(classes[expected], fields, self.name, topic, schema.name)
            return classes[expected]
        except SchemaMismatch as exc:
            if fatal:
                raise
            self.problems.append(Problem("schema", f"{exc.what}: channel not read", channel=topic))
            return None

    def _parse(self, cls, topic: str, data):
        """The message counted and decoded, or None (counted as unparsable)."""
        self.message_counts[topic] += 1
        try:
            return cls.FromString(data)
        except DecodeError:
            self._tally("unparsable", topic)
            return None

    def _pressure_handler(self, cls):
        topic = contract.PRESSURE_TOPIC
        buffers = self._buffers
        batch = self.batch_cycles

        def handle(log_time, data):
            m = self._parse(cls, topic, data)
            if m is None:
                return
            nbytes = len(m.samples)
            if nbytes % 4 or nbytes == 0:
                self._tally("bad-samples", topic)
                return
            if nbytes // 4 > MAX_SAMPLES_PER_BLOCK:
                self._tally("oversized-block", topic)
                return
            if (not (m.duration_s > 0.0) or not math.isfinite(m.duration_s) or not (m.resolution_deg > 0.0)
                    or not math.isfinite(m.resolution_deg) or not math.isfinite(m.start_angle_deg)):
                self._tally("bad-block-timing", topic)
                return
            if not 1 <= m.cylinder <= MAX_CYLINDERS or m.cycle > _MAX_CYCLE:
                self._tally("bad-block-header", topic)
                return
            if abs(nbytes // 4 * m.resolution_deg - CYCLE_DEG) > 0.5 * m.resolution_deg:
                self._tally("bad-block-span", topic)  # the contract: a block spans the 720 deg cycle
                return
            key = (m.cylinder, log_time)  # one cylinder starts one block at a time, whatever its cycle counter says
            if key in self._pressure_seen:
                self._tally("duplicate", topic)
                return
            self._pressure_seen.add(key)
            self._pressure_seen_order.append(key)
            if len(self._pressure_seen_order) > DUPLICATE_WINDOW:
                self._pressure_seen.discard(self._pressure_seen_order.popleft())
            layout = (m.cylinder, nbytes // 4, float(m.start_angle_deg), float(m.resolution_deg))
            buf = buffers.get(layout)
            if buf is None:
                buf = buffers[layout] = _Buffer()
            buf.cycle.append(m.cycle)
            buf.time.append(log_time)
            buf.duration.append(m.duration_s)
            buf.pegged.append(m.pegged)
            buf.samples.append(m.samples)
            self._channel_pending[topic].append(log_time)
            if len(buf) >= batch:
                self._flush(layout)

        return handle

    def _flush(self, layout) -> None:
        buf = self._buffers.pop(layout, None)
        if not buf:
            return
        cylinder, n, start, res = layout
        # one copy (the join); the array stays read-only: stages read samples, they never write them
        samples = np.frombuffer(b"".join(buf.samples), dtype="<f4").reshape(len(buf), n)
        bad = ~np.isfinite(samples).all(axis=1)
        if bad.any():
            self._tally("non-finite", contract.PRESSURE_TOPIC, int(bad.sum()))
        batch = PressureBatch(int(cylinder), start, res, np.array(buf.cycle, dtype=np.int64),
                              np.array(buf.time, dtype=np.int64), np.array(buf.duration, dtype=float),
                              np.array(buf.pegged, dtype=bool), samples)
        self._pressure_index[int(cylinder)].append((batch.cycle, batch.log_time_ns, n))
        self._ready.append(batch)

    def _can_handler(self, cls):
        topic = contract.CAN_TOPIC
        rows = self._can_rows

        def handle(log_time, data):
            m = self._parse(cls, topic, data)
            if m is None:
                return
            if not _in_range(len(m.data), m.bus, m.id):
                self._tally("bad-frame", topic)
                return
            rows.append((log_time, m.bus, m.id, m.extended, m.data))

        return handle

    def _on_chunk(self, channel_id: int, log_times: list, starts: list, ends: list, data: bytes) -> None:
        """One chunk's messages of a bulk channel (see :meth:`_on_message` for one message)."""
        t = np.array(log_times, dtype=np.uint64)
        keep = t <= np.uint64(_MAX_TIME_NS)
        if not keep.all():
            self._tally("bad-time", "-", int((~keep).sum()))
        if not keep.any():
            return
        t = t[keep].astype(np.int64)
        first, last = int(t.min()), int(t.max())
        if self.first_log_time_ns is None or first < self.first_log_time_ns:
            self.first_log_time_ns = first
        if self.last_log_time_ns is None or last > self.last_log_time_ns:
            self.last_log_time_ns = last
        self._bulk_readers[channel_id](t, np.array(starts, dtype=np.int64)[keep], np.array(ends, dtype=np.int64)[keep],
                                       data)

    def _can_chunk_reader(self, cls, fields):
        """Gathers a chunk's CAN messages into a compact buffer; :meth:`_decode_can` decodes them every
        ``CAN_DECODE_FRAMES`` frames (one numpy pass costs about the same for 300 frames as for 8,000)."""

        def read(t, starts, ends, data):
            if self._can_rows:
                self._flush_can_rows()  # frames handled one by one earlier in the file come first
            lengths = ends - starts
            first = np.cumsum(lengths) - lengths  # each message's start in the compact buffer
            where = np.repeat(starts - first, lengths) + np.arange(int(lengths.sum()))
            pending = self._can_pending
            pending.append((t, np.frombuffer(data, dtype=np.uint8)[where], lengths))
            self._can_pending_frames += t.size
            if self._can_pending_frames >= CAN_DECODE_FRAMES:
                self._decode_can(cls, fields)

        self._can_decoder = lambda: self._decode_can(cls, fields)
        return read

    def _decode_can(self, cls, fields) -> None:
        """The pending CAN frames as columns (:func:`resotherm.ingest.wire.decode_flat`); messages it calls irregular are
        parsed by protobuf one by one, so what is accepted or counted unparsable is protobuf's."""
        if not self._can_pending:
            return
        topic = contract.CAN_TOPIC
        t, buf, lengths = (np.concatenate(col) for col in zip(*self._can_pending))
        self._can_pending.clear()
        self._can_pending_frames = 0
        self.message_counts[topic] += t.size
        ends = np.cumsum(lengths)
        starts = ends - lengths
        columns, regular = _decode_two_ways(buf, starts, ends, fields)
        bus, fid, ext = columns["bus"], columns["id"], columns["extended"]
        offset, length = columns["data"]
        parsed = np.ones(t.size, dtype=bool)
        payloads = {}  # the library's payloads of the irregular messages
        for i in np.flatnonzero(~regular):
            try:
                m = cls.FromString(buf[starts[i]:ends[i]].tobytes())
            except DecodeError:
                self._tally("unparsable", topic)
                parsed[i] = False
                continue
            if not _in_range(len(m.data), m.bus, m.id):
                self._tally("bad-frame", topic)
                parsed[i] = False
                continue
            bus[i], fid[i], ext[i], length[i] = m.bus, m.id, m.extended, len(m.data)
            payloads[i] = m.data
        good = parsed & _in_range(length, bus, fid)
        bad = parsed & regular & ~good
        if bad.any():
            self._tally("bad-frame", topic, int(bad.sum()))
        rows = np.flatnonzero(good)
        k = np.arange(8)
        at = np.minimum(offset[rows, None] + k, max(buf.size - 1, 0))
        payload = np.where(k < length[rows, None], buf[at] if buf.size else 0, 0).astype(np.uint8)
        for i, p in payloads.items():
            payload[np.searchsorted(rows, i)] = np.frombuffer(p.ljust(8, b"\0"), dtype=np.uint8)
        self._can_parts.append((t[rows], bus[rows].astype(np.uint8), fid[rows].astype(np.uint32), ext[rows],
                                length[rows].astype(np.uint8), payload))
        self._channel_times[topic].append(t[rows])

    def _flush_can_rows(self, final: bool = False) -> None:
        """CAN frames handled one by one, after the pending ones of the bulk path (file order); ``final``: the
        pending ones in any case."""
        if self._can_pending and (self._can_rows or final):
            self._can_decoder()
        rows = self._can_rows
        if not rows:
            return
        t, bus, fid, ext, payload = zip(*rows)
        length = np.fromiter((len(p) for p in payload), dtype=np.uint8, count=len(payload))
        data = np.frombuffer(b"".join(p.ljust(8, b"\0") for p in payload), dtype=np.uint8).reshape(len(rows), 8)
        self._can_parts.append((np.array(t, dtype=np.int64), np.array(bus, dtype=np.uint8),
                                np.array(fid, dtype=np.uint32), np.array(ext, dtype=bool), length, data))
        self._channel_times[contract.CAN_TOPIC].append(self._can_parts[-1][0])
        rows.clear()

    def _flush_times(self) -> None:
        for topic, times in self._channel_pending.items():
            if times:
                self._channel_times[topic].append(np.array(times, dtype=np.int64))
                times.clear()

    def _automation_handler(self, topic, channel, schema):
        if channel.message_encoding != "json" or schema is None or schema.name != contract.AUTOMATION_SCHEMA:
            name = schema.name if schema is not None else f"id {channel.schema_id}"
            self.problems.append(Problem("schema", f"message encoding {channel.message_encoding!r}, schema {name!r}: "
                                                   f"the contract says json / {contract.AUTOMATION_SCHEMA!r}: channel not read",
                                         channel=topic))
            return self._ignore(topic)
        validator = jsonschema.Draft202012Validator(contract.automation_schema())

        def handle(log_time, data):
            self.message_counts[topic] += 1
            self._channel_pending[topic].append(log_time)
            try:
                message = json.loads(bytes(data))
            except (UnicodeDecodeError, ValueError):
                self._tally("unparsable", topic)
                return
            if not validator.is_valid(message):
                self._tally("invalid", topic)
                return
            self._automation.append((log_time, message))

        return handle

    def _tally(self, kind: str, channel: str, n: int = 1) -> None:
        self._counts[(kind, channel)] += n

    # ------------------------------------------------------------------ after the pass
    def _finish(self) -> None:
        if contract.PRESSURE_TOPIC not in {ch.topic for ch in self.scan.channels.values()}:
            if self.scan.truncated:
                cut = max(self.scan.bytes_read, len(MAGIC))  # the magic was read: a file of the magic alone ends at 8
                raise MissingChannel(self.name, contract.PRESSURE_TOPIC, f"the file is cut at byte {cut} "
                                                                         "before its pressure channel is defined")
            raise MissingChannel(self.name, contract.PRESSURE_TOPIC, "the recording has no pressure channel "
                                                                     "(the contract requires it)")
        parts = self._can_parts
        if parts:
            self.can = CanFrames(*(np.concatenate(col) for col in zip(*parts)))
        else:
            self.can = CanFrames(np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.uint32),
                                 np.zeros(0, bool), np.zeros(0, np.uint8), np.zeros((0, 8), np.uint8))
        self._can_parts = []
        words = {
            "unparsable": "messages that do not parse: skipped",
            "bad-samples": "blocks whose sample bytes are empty or not a whole number of float32: skipped",
            "oversized-block": f"blocks of more than {MAX_SAMPLES_PER_BLOCK} samples: refused",
            "bad-block-timing": "blocks with a non-positive or non-finite duration or resolution, or a non-finite start "
                                "angle: skipped",
            "bad-block-span": f"blocks whose samples x resolution do not span the {CYCLE_DEG:g} deg cycle: skipped",
            "duplicate": "duplicated blocks (same cylinder and start time): the repeats are skipped",
            "non-finite": "blocks with NaN or infinite samples (kept; the stages decide)",
            "bad-frame": "frames longer than 8 bytes, or with a bus or id out of range: skipped",
            "bad-block-header": f"blocks with a cylinder outside 1..{MAX_CYLINDERS} or a cycle counter beyond 2^63: skipped",
            "bad-time": "messages with a log time beyond 2^63 ns: skipped",
            "invalid": "messages that do not follow testpoint.schema.json: skipped",
        }
        for (kind, channel), n in sorted(self._counts.items()):
            self.problems.append(Problem(kind, f"{n} {words.get(kind, kind)}", channel=channel, count=n))
        for cid, n in self._undefined_channels.items():
            self.problems.append(Problem("undefined-channel", f"{n} messages on channel id {cid}, which the file never "
                                                              "defines: skipped", count=n))
        from .quality import assess  # late import: quality needs the finished arrays

        self.problems.extend(assess(self))

    # ------------------------------------------------------------------ derived tables
    def dbc(self) -> tuple[cantools.database.can.Database, str]:
        """The DBC to decode with: the attached one, else the user's, else the project's copy (also when the
        attachment does not parse, recorded as a problem). Parsed once."""
        if self._dbc is None:
            self._dbc = self._load_dbc()
        return self._dbc

    def _load_dbc(self) -> tuple[cantools.database.can.Database, str]:
        cantools = contract.import_cantools()

        attached = [a for a in self.attachments if a.name == contract.DBC_ATTACHMENT_NAME]
        unparsable = None
        if attached:
            try:
                text = bytes(attached[0].data).decode("ascii")
                return cantools.database.load_string(text, database_format="dbc"), "attachment"
            except (UnicodeDecodeError, cantools.database.UnsupportedDatabaseFormatError, ValueError, KeyError) as exc:
                unparsable = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if self.user_dbc is not None:
            try:
                db, source = cantools.database.load_file(str(self.user_dbc), database_format="dbc"), str(self.user_dbc)
            except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError, KeyError) as exc:
                raise DbcError(self.name, contract.CAN_TOPIC, f"the DBC {self.user_dbc} does not parse: {exc}") from None
        else:
            db, source = contract.dbc_database(), "project"
        if unparsable is not None:  # what a contract-following cell sends still decodes: recover, and say so
            self.problems.append(Problem(
                "dbc-unparsable", channel=contract.CAN_TOPIC,
                detail=f"the attached {contract.DBC_ATTACHMENT_NAME} does not parse ({unparsable}): CAN decoded with "
                       + ("the contract's DBC" if source == "project" else source)))
            source += " (attachment unparsable)"
        return db, source

    def t_s(self, log_time_ns) -> np.ndarray:
        """Seconds since the recording's first message."""
        origin = self.first_log_time_ns or 0
        return (np.asarray(log_time_ns, dtype=np.int64) - origin) * 1e-9

    def can_tables(self) -> dict[str, pl.DataFrame]:
        """One table per DBC message: ``t_s`` and ``<signal>_<unit>`` columns (see :func:`resotherm.ingest.can.units`)."""
        if self.can is None:
            raise RuntimeError("stream the recording first")
        db, _ = self.dbc()
        c = self.can  # in file order (the logger's; a clock step shows as time going back, see quality)
        tables, _ = can_decode.decode_tables(db, self.t_s(c.log_time_ns), c.frame_id, c.data, c.length)
        return tables

    def automation_windows(self) -> pl.DataFrame:
        """The steady windows: one row per ``point_id`` with both a ``start`` and an ``end``."""
        starts: dict[str, tuple[int, dict]] = {}
        rows = []
        for log_time, m in sorted(self._automation, key=lambda x: x[0]):
            pid = m["point_id"]
            if m["event"] == "start":
                starts[pid] = (log_time, m)
            elif pid in starts:
                t0, m0 = starts.pop(pid)
                settings = m0.get("settings") or {}
                rows.append({
                    "point_id": pid, "kind": m0["kind"], "cluster": m0.get("cluster"),
                    "speed_rpm": m0.get("speed_rpm"), "bmep_bar": m0.get("bmep_bar"),
                    "soi_deg": settings.get("soi_deg"), "egr_pct": settings.get("egr_pct"),
                    "p_int_bar": settings.get("p_int_bar"), "p_rail_bar": settings.get("p_rail_bar"),
                    "start_ns": t0, "end_ns": log_time,
                    "t_start_s": float(self.t_s(t0)), "t_end_s": float(self.t_s(log_time)),
                })
        schema = {"point_id": pl.String, "kind": pl.String, "cluster": pl.Int64, "speed_rpm": pl.Float64,
                  "bmep_bar": pl.Float64, "soi_deg": pl.Float64, "egr_pct": pl.Float64, "p_int_bar": pl.Float64,
                  "p_rail_bar": pl.Float64, "start_ns": pl.Int64, "end_ns": pl.Int64, "t_start_s": pl.Float64,
                  "t_end_s": pl.Float64}
        return pl.DataFrame(rows, schema=schema)

    def unpaired_automation(self) -> list[str]:
        """point_ids with a start but no end, or an end with no start."""
        open_, unpaired = set(), []
        for _, m in sorted(self._automation, key=lambda x: x[0]):
            pid = m["point_id"]
            if m["event"] == "start":
                if pid in open_:
                    unpaired.append(pid)
                open_.add(pid)
            elif pid in open_:
                open_.discard(pid)
            else:
                unpaired.append(pid)
        return unpaired + sorted(open_)


def concat_batches(batches: list[PressureBatch]) -> PressureBatch:
    """Join batches of one cylinder and one layout (in the order given)."""
    first = batches[0]
    if any((b.cylinder, b.n_samples, b.start_angle_deg, b.resolution_deg) !=
           (first.cylinder, first.n_samples, first.start_angle_deg, first.resolution_deg) for b in batches):
        raise ValueError("batches of different cylinders or sample layouts cannot be joined")
    return PressureBatch(first.cylinder, first.start_angle_deg, first.resolution_deg,
                         *(np.concatenate([getattr(b, f) for b in batches])
                           for f in ("cycle", "log_time_ns", "duration_s", "pegged", "samples")))
