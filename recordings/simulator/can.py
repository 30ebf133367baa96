"""CAN frames of the test cell: sensor signals per DBC message, encoded vectorised.

The encoder packs physical values into payload bytes from the DBC's signal metadata
(start bit, length, sign, scale, offset), all frames of one id at once, from the DBC as cantools parses it
(not the reader's contract module); the tests check it against cantools' own ``encode_message`` and
``decode_message``.
"""

from __future__ import annotations

import functools
from importlib.resources import files

import numpy as np

DBC_FILE = ("contract", "testcell.dbc")  # the cell's DBC, in the package that ships the contract's files


@functools.cache
def dbc_database():
    """The cell's DBC parsed by cantools itself, not through the reader's ``ingest.contract``: the judge and the judged
    must not share the step from the file to the signals' scaling."""
    import cantools

    text = files("resotherm.ingest").joinpath(*DBC_FILE).read_text(encoding="ascii")
    return cantools.database.load_string(text, database_format="dbc")


def encode(frame_id: int, signals: dict[str, np.ndarray], n: int) -> np.ndarray:
    """Payloads (n, length) uint8 of message ``frame_id`` from physical signal values.

    Values are rounded to the raw resolution and saturated to the raw range, as an ECU
    would; signals not given are sent as raw 0. Only little-endian (Intel) layouts, the
    only ones in the cell's DBC, are supported here.
    """
    message = dbc_database().get_message_by_frame_id(frame_id)
    acc = np.zeros(n, dtype=np.uint64)
    for sig in message.signals:
        if sig.byte_order != "little_endian":
            raise NotImplementedError(f"{message.name}.{sig.name}: big-endian signals are not simulated")
        if sig.name not in signals:
            continue
        phys = np.broadcast_to(np.asarray(signals[sig.name], dtype=float), (n,))
        raw = np.rint((phys - sig.offset) / sig.scale)
        if sig.is_signed:
            lo, hi = -(2 ** (sig.length - 1)), 2 ** (sig.length - 1) - 1
        else:
            lo, hi = 0, 2**sig.length - 1
        raw = np.clip(np.nan_to_num(raw, nan=0.0), lo, hi).astype(np.int64)
        bits = raw.astype(np.uint64) & np.uint64(2**sig.length - 1)  # two's complement for negatives
        acc |= bits << np.uint64(sig.start)
    data = acc.astype("<u8").view(np.uint8).reshape(n, 8)
    return np.ascontiguousarray(data[:, : message.length])


def bus_of(frame_id: int) -> int:
    """Bus 0 carries the engine ECU (0x1xx, 0x2xx), bus 1 the test-cell DAQ (0x3xx)."""
    return 1 if frame_id >= 0x300 else 0
