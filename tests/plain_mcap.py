"""Reading a recording as any consumer of the contract could: plain ``mcap``, ``protobuf``, ``cantools``.

Shared by the conformance and fault tests; nothing from ``ingest`` or ``recordings`` is used.
The contract's constants are written out here again, from its page, so a drift on either
side shows.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import cantools
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

MCAP_MAGIC = b"\x89MCAP0\r\n"
PRESSURE_TOPIC, CAN_TOPIC, AUTOMATION_TOPIC = "/indicating/pressure", "/can/frames", "/automation/point"
CAN_PERIOD_S = {0x100: 0.010, 0x101: 0.010, 0x102: 0.010, 0x200: 0.100,
                0x300: 0.100, 0x301: 0.100, 0x302: 0.010, 0x303: 0.010}
# contract 1.1: sent only by cells with laboratory flow meters (0x304 TC_AirFuel); the others by every cell
OPTIONAL_CAN_PERIOD_S = {0x304: 0.100}
ALIVE_COUNTER_IDS = (0x100, 0x101, 0x102, 0x200)


def read_recording(path: Path, with_summary: bool = True) -> SimpleNamespace:
    """Every record of the file in file order (stream reader), plus its summary (seeking reader)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[Attachment] = []
    messages: dict[str, list[Message]] = defaultdict(list)
    with open(path, "rb") as f:
        for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                messages[channels[record.channel_id].topic].append(record)
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                attachments.append(record)
    summary = None
    if with_summary:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    by_topic = {ch.topic: ch for ch in channels.values()}
    return SimpleNamespace(path=path, schemas=schemas, channels=by_topic, metadata=metadata,
                           attachments=attachments, messages=dict(messages), summary=summary)


def schema_of(rec: SimpleNamespace, topic: str) -> Schema:
    return rec.schemas[rec.channels[topic].schema_id]


def message_classes(fds_bytes: bytes) -> dict[str, type]:
    """Protobuf classes from a serialized FileDescriptorSet (a schema record's data)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for file_proto in fds.file:
        pool.Add(file_proto)
    return {f"{fp.package}.{m.name}": message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{fp.package}.{m.name}"))
            for fp in fds.file for m in fp.message_type}


def message_class(rec: SimpleNamespace, topic: str) -> type:
    schema = schema_of(rec, topic)
    return message_classes(schema.data)[schema.name]


def attached_dbc(rec: SimpleNamespace):
    (att,) = [a for a in rec.attachments if a.name == "testcell.dbc"]
    return cantools.database.load_string(att.data.decode("ascii"), database_format="dbc")
