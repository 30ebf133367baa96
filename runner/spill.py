"""Per-cycle columns on disk: what the single pass produces, kept out of memory.

Each cycle stage's batches are appended to an Arrow IPC file as the recording is read; after
the pass the file is memory-mapped, so a test hour's per-cycle arrays (about 2 kB a block:
slice frequencies, pressure bins) cost page cache, not the process's memory. The rows
stages then read it chunk by chunk (``resotherm.stages.tables.take_rows`` copies only the rows asked for).
"""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.ipc as ipc

from resotherm.stages.registry import FileOutput


class ArrowFile:
    """A per-cycle table stored as an Arrow IPC file (a spill or a cache entry), one record batch per pressure
    batch. :meth:`frame` maps it (for table stages: pages are read as they are used); :meth:`take` reads the
    record batches that hold the rows asked for into memory and nothing else, so a chunked pass over it never
    holds more than a chunk (a mapping would keep every page it touched resident)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._frame: pl.DataFrame | None = None
        self._offsets: np.ndarray | None = None
        self._readers = threading.local()  # a file reader per thread: the rows chain takes from two at once

    def check(self) -> None:
        """Read the file's footer (an unreadable file raises here)."""
        with pa.OSFile(str(self.path)) as source:
            ipc.open_file(source)

    def frame(self) -> pl.DataFrame:
        if self._frame is None:
            self._frame = open_arrow(self.path)
        return self._frame

    @property
    def height(self) -> int:
        return self.frame().height

    def open(self) -> None:
        """Map the file and read where its record batches start (once; :meth:`take` then only reads)."""
        self.frame()
        if self._offsets is None:
            with pa.memory_map(str(self.path)) as source:  # the batches' row counts: their headers only
                mapped = ipc.open_file(source)
                lengths = [mapped.get_batch(i).num_rows for i in range(mapped.num_record_batches)]
            self._offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

    def take(self, rows: np.ndarray) -> pl.DataFrame:
        """``frame[rows]`` in memory, from the record batches that hold them (threads may share it once open)."""
        self.open()
        reader = getattr(self._readers, "reader", None)
        if reader is None:
            reader = self._readers.reader = ipc.open_file(pa.OSFile(str(self.path)))
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return self.frame().clear()
        batch = np.searchsorted(self._offsets, rows, side="right") - 1
        breaks = np.flatnonzero(np.diff(batch) != 0) + 1
        runs = np.concatenate([[0], breaks])  # where each stretch of rows from one record batch starts
        held = [reader.get_batch(int(b)) for b in batch[runs]]
        # one Arrow table of the stretches' record batches, the rows gathered there, one conversion to polars
        first_row = np.repeat(np.cumsum([0] + [h.num_rows for h in held[:-1]]) - self._offsets[batch[runs]],
                              np.diff(np.concatenate([runs, [rows.size]])))
        return pl.from_arrow(pa.Table.from_batches(held, schema=held[0].schema).take(rows + first_row))


class TableParts:
    """A table written chunk by chunk as Parquet files ``<folder>/<n>.parquet`` (a rows stage's output on its way to
    the cache): the parts in order are the table."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.count = 0

    def put(self, number: int, table: pl.DataFrame) -> None:
        """Part ``number`` (from 0; parts may come in any order, from several threads)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        table.write_parquet(self.folder / f"{number:08d}.parquet")
        self.count = max(self.count, number + 1)

    def files(self) -> list[Path]:
        return [self.folder / f"{i:08d}.parquet" for i in range(self.count)]


def read_parts(files: list[Path]) -> pl.DataFrame:
    return pl.concat([pl.read_parquet(f) for f in files], rechunk=True)


class StoredFile(FileOutput):
    """An output file kept in the cache: writing it is a copy."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.write_done(self.path)

    def build(self, path: Path) -> None:
        shutil.copyfile(self.path, path)


def open_arrow(path: Path) -> pl.DataFrame:
    """The table of an Arrow IPC file, memory-mapped (nothing is read until used)."""
    with pa.memory_map(str(path)) as source:
        table = ipc.open_file(source).read_all()
    return pl.from_arrow(table, rechunk=False)


def _arrow_column(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values)
    if values.ndim == 2:  # polars' export also takes a width of 0 (a stage with nothing per cycle), pyarrow's does not
        return pl.Series(values).to_arrow()
    return pa.array(values)


class Spill:
    """The batches of one cycle stage, appended to ``<path>``; a batch of another shape (a recording that
    changes its sample layout) starts another part, and :meth:`close` pads the parts to one width."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.parts: list[Path] = []
        self._file = None
        self._writer = None
        self._schema = None

    def append(self, columns: dict[str, np.ndarray]) -> None:
        batch = pa.record_batch({name: _arrow_column(np.asarray(v)) for name, v in columns.items()})
        if self._writer is None or batch.schema != self._schema:
            self._close_part()
            part = self.path.with_suffix(f".{len(self.parts)}.arrow")
            self.parts.append(part)
            self._file = open(part, "wb")
            self._writer = ipc.new_file(self._file, batch.schema)
            self._schema = batch.schema
        self._writer.write_batch(batch)

    def _close_part(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._file.close()
            self._writer = self._file = None

    def close(self) -> ArrowFile | pl.DataFrame:
        """The stage's table: its file when it is one part, else the parts padded to one width, in memory."""
        self._close_part()
        if not self.parts:
            return pl.DataFrame()
        if len(self.parts) == 1:
            return ArrowFile(self.parts[0])
        frames = [open_arrow(p) for p in self.parts]
        names = list(frames[0].columns)
        columns = {c: concat_padded([_numpy(f[c]) for f in frames]) for c in names}
        return pl.DataFrame([pl.Series(c, v) for c, v in columns.items()])


def _numpy(series: pl.Series) -> np.ndarray:
    return series.to_numpy() if not isinstance(series.dtype, pl.Array) else np.asarray(series.to_numpy())


def concat_padded(parts: list[np.ndarray]) -> np.ndarray:
    """Join a cycle stage's column over the batches; per-cycle arrays of different widths (a recording that
    changes its sample layout, e.g. its resolution) are padded with NaN to the widest."""
    if all(p.ndim == 2 for p in parts) and len({p.shape[1] for p in parts}) > 1:
        width = max(p.shape[1] for p in parts)
        parts = [np.pad(p.astype(np.result_type(p.dtype, np.float32)), ((0, 0), (0, width - p.shape[1])),
                        constant_values=np.nan) for p in parts]
    return np.concatenate(parts)
