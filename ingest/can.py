"""CAN decoding from the DBC, vectorised over all frames of one id.

cantools parses the DBC; the decode itself works on the (n, 8) payload matrix from each
signal's metadata (start bit, length, byte order, sign, scale, offset), little- and
big-endian alike. ``tests/test_ingest_can.py`` checks it against cantools'
``decode_message`` on every frame of a recording.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import numpy as np
import polars as pl

if TYPE_CHECKING:
    import cantools

_UNIT_WORDS = {"%": "pct", "/": "_per_", " ": "_", "°": "deg"}


def unit_suffix(unit: str | None) -> str:
    """A column-name form of a DBC unit: ``kg/h`` -> ``kg_per_h``, ``deg aTDC`` -> ``deg_aTDC``, ``%`` -> ``pct``."""
    if not unit:
        return ""
    text = unit.strip()
    for a, b in _UNIT_WORDS.items():
        text = text.replace(a, b)
    return re.sub(r"[^0-9A-Za-z_]+", "", text)


def column_name(signal) -> str:
    suffix = unit_suffix(signal.unit)
    return f"{signal.name}_{suffix}" if suffix else signal.name


def raw_values(payload: np.ndarray, signal) -> np.ndarray:
    """Raw (integer) values of ``signal`` in every row of ``payload`` (n, 8) uint8, as int64."""
    n = payload.shape[0]
    padded = np.zeros((n, 8), dtype=np.uint8)
    padded[:, : payload.shape[1]] = payload[:, :8]
    length = signal.length
    mask = np.uint64((1 << length) - 1) if length < 64 else np.uint64(0xFFFFFFFFFFFFFFFF)
    if signal.byte_order == "little_endian":
        word = padded.view("<u8").reshape(n)
        lsb = signal.start
    else:
        # DBC big-endian: ``start`` is the MSB in the byte-wise sawtooth numbering; in the
        # payload read as a big-endian integer that bit sits at (7 - start // 8) * 8 + start % 8.
        word = padded.view(">u8").reshape(n).astype(np.uint64)
        lsb = (7 - signal.start // 8) * 8 + signal.start % 8 - (length - 1)
    raw = (word >> np.uint64(lsb)) & mask
    if signal.is_signed and length < 64:
        sign = np.uint64(1 << (length - 1))
        return (raw ^ sign).astype(np.int64) - np.int64(1 << (length - 1))
    return raw.astype(np.int64)


def decode_message(payload: np.ndarray, message) -> dict[str, np.ndarray]:
    """Physical values of every signal of ``message`` (a cantools Message) for each payload row."""
    return {sig.name: raw_values(payload, sig) * float(sig.scale) + float(sig.offset) for sig in message.signals}


def decode_tables(db: cantools.database.can.Database, t_s: np.ndarray, frame_id: np.ndarray, payload: np.ndarray,
                  length: np.ndarray) -> tuple[dict[str, pl.DataFrame], dict[str, int]]:
    """One polars table per DBC message (``t_s`` then ``<signal>_<unit>`` columns), and the
    number of malformed frames per message (shorter than the DBC length: skipped).

    Each table's columns carry the DBC unit in their name; the same mapping is returned by
    :func:`units`.
    """
    tables, malformed = {}, {}
    for message in db.messages:
        sel = frame_id == message.frame_id
        short = sel & (length < message.length)
        if short.any():
            malformed[message.name] = int(short.sum())
        rows = np.flatnonzero(sel & ~short)
        values = decode_message(payload[rows], message)
        columns = {"t_s": t_s[rows]}
        for sig in message.signals:
            columns[column_name(sig)] = values[sig.name]
        tables[message.name] = pl.DataFrame(columns)
    return tables, malformed


def units(db: cantools.database.can.Database) -> dict[str, dict[str, str]]:
    """Per message, column name -> DBC unit ("" where the DBC gives none)."""
    return {m.name: {column_name(s): s.unit or "" for s in m.signals} for m in db.messages}
