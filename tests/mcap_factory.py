"""Tiny recordings written directly with python-mcap, for what the simulator never writes:
odd layouts, other writers' options (no summary, no indexes, no CRCs, no chunks), messages
out of order, foreign schemas. Physics-free: values are whatever the test asks for."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from resotherm.ingest import contract

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
T0_NS = 1_772_481_600_000_000_000


def pressure_payload(cylinder: int, cycle: int, samples: np.ndarray, duration_s: float = 0.06,
                     start_angle_deg: float = -360.0, resolution_deg: float = 0.1, pegged: bool = False) -> bytes:
    cls = contract.contract_message_classes()[contract.PRESSURE_SCHEMA]
    return cls(cylinder=cylinder, cycle=cycle, start_angle_deg=start_angle_deg, resolution_deg=resolution_deg,
               duration_s=duration_s, samples=np.asarray(samples, dtype="<f4").tobytes(), pegged=pegged).SerializeToString()


def can_payload(bus: int, frame_id: int, data: bytes) -> bytes:
    cls = contract.contract_message_classes()[contract.CAN_SCHEMA]
    return cls(bus=bus, id=frame_id, data=data).SerializeToString()


def write(path: Path, pressure=(), can=(), automation=(), *, compression="zstd", chunked=True, summary=True,
          indexes=True, crcs=True, pressure_schema=(contract.PRESSURE_SCHEMA, "protobuf", None),
          pressure_encoding="protobuf", attach_dbc: bytes | None = None, metadata=True, chunk_size=64 * 1024) -> Path:
    """Write a recording. ``pressure``/``can``/``automation``: iterables of (log_time_ns, payload bytes or dict),
    written in the order given (so out-of-order is the caller's choice)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=COMPRESSION[compression], use_chunking=chunked,
                   index_types=IndexType.ALL if indexes else IndexType.NONE, repeat_channels=summary,
                   repeat_schemas=summary, use_statistics=summary, use_summary_offsets=summary, enable_crcs=crcs)
        w.start()
        fds = contract.file_descriptor_set_bytes()
        name, encoding, data = pressure_schema
        ch_p = w.register_channel(contract.PRESSURE_TOPIC, pressure_encoding,
                                  w.register_schema(name, encoding, fds if data is None else data))
        ch_c = w.register_channel(contract.CAN_TOPIC, "protobuf", w.register_schema(contract.CAN_SCHEMA, "protobuf", fds)) if can else None
        ch_a = w.register_channel(contract.AUTOMATION_TOPIC, "json", w.register_schema(
            contract.AUTOMATION_SCHEMA, "jsonschema", contract.automation_schema_bytes())) if automation else None
        if metadata:
            w.add_metadata("test", {"test_id": "t", "test_type": "free", "egr_mode": "nominal", "cell_id": "X",
                                    "engine_id": "e", "started_at": "2026-03-02T20:00:00Z"})
        if attach_dbc is not None:
            w.add_attachment(T0_NS, T0_NS, contract.DBC_ATTACHMENT_NAME, contract.DBC_MEDIA_TYPE, attach_dbc)
        for channel, items in ((ch_p, pressure), (ch_c, can), (ch_a, automation)):
            for t, payload in items:
                if isinstance(payload, dict):
                    payload = json.dumps(payload).encode()
                w.add_message(channel, log_time=int(t), data=payload, publish_time=int(t))
        w.finish()
    return path
