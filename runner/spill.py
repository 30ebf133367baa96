"""Per-cycle columns on disk: what the single pass produces, kept out of memory.

Each cycle stage's batches are appended to an Arrow IPC file as the recording is read, so a test
hour's per-cycle arrays (about 2 kB a block: slice frequencies, pressure bins) cost disk and page
cache, not the process's memory. The rows stages then read it chunk by chunk, a stage's ``sliced``
inputs slice by slice, both by record batches (:meth:`ArrowFile.take`, :meth:`ArrowFile.slice`); a
table stage's other inputs get the file memory-mapped (:meth:`ArrowFile.frame`).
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


def nan_to_null(batch: pa.RecordBatch) -> pa.RecordBatch:
    """The batch as the output interface gives it: a NaN in a float column (unknown) becomes null."""
    import pyarrow.compute as pc

    columns = [pc.if_else(pc.is_nan(c), pa.scalar(None, c.type), c) if pa.types.is_floating(c.type) else c
               for c in batch.columns]
    return pa.RecordBatch.from_arrays(columns, schema=batch.schema)


class ArrowFile:
    """A per-cycle table stored as an Arrow IPC file (a spill or a cache entry), one record batch per pressure
    batch. :meth:`frame` maps it (for table stages: pages are read as they are used); :meth:`take` reads the
    record batches that hold the rows asked for into memory and nothing else, so a chunked pass over it never
    holds more than a chunk (a mapping would keep every page it touched resident)."""

    def __init__(self, path: Path, batch_rows: list[int] | None = None):
        self.path = Path(path)
        self._frame: pl.DataFrame | None = None
        # where the record batches start: from the writer (Spill) when it knows their rows, else read at open()
        self._offsets = None if batch_rows is None else np.concatenate([[0], np.cumsum(batch_rows)]).astype(np.int64)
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
        return int(self._offsets[-1]) if self._offsets is not None else self.frame().height

    @property
    def columns(self) -> list[str]:
        """The column names, from the file's footer."""
        return self._reader().schema.names

    def _empty(self) -> pl.DataFrame:
        """No rows, the table's columns (as the mapped frame's ``clear()``, without mapping the file)."""
        return pl.from_arrow(self._reader().schema.empty_table())

    def open(self) -> None:
        """Where the record batches start (once; :meth:`take` then only reads). A spill's writer gave them; a file
        from the cache has them read from its batches' headers, through a mapping (a page and its neighbours per
        batch stay mapped: the kernel maps 64 kB around a fault)."""
        if self._offsets is None:
            with pa.memory_map(str(self.path)) as source:  # the batches' row counts: their headers only
                mapped = ipc.open_file(source)
                lengths = [mapped.get_batch(i).num_rows for i in range(mapped.num_record_batches)]
            self._offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

    def write_parquet(self, path: Path, row_group_bytes: int = 64 << 20) -> None:
        """The table as a Parquet file, record batches gathered into row groups of about ``row_group_bytes``: never
        whole in memory (polars would copy the mapped table into one frame first), and read, not mapped, so that
        the pages it reads do not stay in the process."""
        import pyarrow.parquet as pq

        with pa.OSFile(str(self.path)) as source:
            reader = ipc.open_file(source)
            if any(pa.types.is_fixed_size_list(f.type) and f.type.list_size == 0 for f in reader.schema):
                # pyarrow encodes a zero-width per-cycle array (nothing per cycle) in a way polars does not read
                self.frame().with_columns(pl.col(pl.Float32, pl.Float64).fill_nan(None)).write_parquet(path)
                return
            with pq.ParquetWriter(str(path), reader.schema, compression="zstd") as writer:
                held, size = [], 0
                for i in range(reader.num_record_batches):
                    held.append(nan_to_null(reader.get_batch(i)))
                    size += held[-1].nbytes
                    if size >= row_group_bytes or i == reader.num_record_batches - 1:
                        writer.write_table(pa.Table.from_batches(held))
                        held, size = [], 0

    def select(self, *columns: str) -> pl.DataFrame:
        """Whole columns (a few small ones) copied out of a mapping that is let go at once: only their pages and
        those around every record batch's header (the kernel maps 64 kB around a fault, 48 MiB for a test hour's
        spill) are read, and none stays mapped once the copies are made (a file of one record batch, a short
        recording's, keeps its columns' few pages: one chunk is not copied). pyarrow's feather reader, asked for
        a few columns of a file it does not map, reads the whole record batches: 240 MiB for two columns of 864 MB
        of traces."""
        names = [c for group in columns for c in ([group] if isinstance(group, str) else group)]  # as polars takes them
        with pa.memory_map(str(self.path)) as source:
            table = ipc.open_file(source).read_all().select(names)
            return pl.DataFrame([pl.Series(name, table.column(name).combine_chunks()) for name in names])

    def slice(self, offset: int, length: int) -> pl.DataFrame:
        """Rows ``offset`` to ``offset + length`` (clipped to the table) in memory, read from the record batches
        that hold them: a pass over the table in slices holds one slice, where the mapping (:meth:`frame`) would
        keep every page it touched resident. A stage gets this object for its ``sliced`` inputs."""
        self.open()
        lo = min(max(int(offset), 0), self.height)
        hi = min(lo + max(int(length), 0), self.height)
        if hi == lo:
            return self._empty()
        first, last = (np.searchsorted(self._offsets, [lo, hi - 1], side="right") - 1).tolist()
        reader = self._reader()
        held = [reader.get_batch(b) for b in range(first, last + 1)]
        table = pa.Table.from_batches(held, schema=held[0].schema).slice(lo - int(self._offsets[first]), hi - lo)
        return pl.from_arrow(table, rechunk=False)

    def _reader(self) -> ipc.RecordBatchFileReader:
        """This thread's reader of the file (read, not mapped)."""
        reader = getattr(self._readers, "reader", None)
        if reader is None:
            reader = self._readers.reader = ipc.open_file(pa.OSFile(str(self.path)))
        return reader

    def take(self, rows: np.ndarray) -> pl.DataFrame:
        """``frame[rows]`` in memory, from the record batches that hold them (threads may share it once open)."""
        self.open()
        reader = self._reader()
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return self._empty()
        batch = np.searchsorted(self._offsets, rows, side="right") - 1
        breaks = np.flatnonzero(np.diff(batch) != 0) + 1
        runs = np.concatenate([[0], breaks])  # where each stretch of rows from one record batch starts
        held = [reader.get_batch(int(b)) for b in batch[runs]]
        # one Arrow table of the stretches' record batches, the rows gathered there, one conversion to polars
        first_row = np.repeat(np.cumsum([0] + [h.num_rows for h in held[:-1]]) - self._offsets[batch[runs]],
                              np.diff(np.concatenate([runs, [rows.size]])))
        index = _flat_array(rows + first_row)  # an Arrow index: numpy's would go through pa.array (pandas)
        return pl.from_arrow(pa.Table.from_batches(held, schema=held[0].schema).take(index))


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


def _flat_array(values: np.ndarray) -> pa.Array:
    """A 1-D numeric array as Arrow, zero-copy from its buffer: ``pa.array`` would give the same, but
    its first call imports pandas (installed with asammdf), 0.4-2 s of the main process's start on 2 cores. A
    byte-swapped array is swapped to this machine's order first (Arrow's buffers are in it)."""
    values = np.ascontiguousarray(values)
    if not values.dtype.isnative:
        values = values.astype(values.dtype.newbyteorder("="))
    if values.dtype.kind not in "iuf":
        return pa.array(values)
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), len(values), [None, pa.py_buffer(values)])


def _arrow_column(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values)
    if values.ndim == 2 and values.shape[1] > 0 and values.dtype.kind in "iuf":
        return pa.FixedSizeListArray.from_arrays(_flat_array(values.reshape(-1)), values.shape[1])
    if values.ndim == 2 or values.dtype.kind == "b":  # polars' export also takes a width of 0 (a stage with nothing
        return pl.Series(values).to_arrow()           # per cycle), pyarrow's does not; and packs bools to bits
    return _flat_array(values)


class Spill:
    """The batches of one cycle stage, appended to ``<path>``; a batch of another shape (a recording that
    changes its sample layout) starts another part, and :meth:`close` pads the parts to one width."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.parts: list[Path] = []
        self._file = None
        self._writer = None
        self._schema = None
        self._batch_rows: list[int] = []  # every part's record batches' rows, in order: the file's batches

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
        self._batch_rows.append(batch.num_rows)

    def _close_part(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._file.close()
            self._writer = self._file = None

    def close(self) -> ArrowFile | pl.DataFrame:
        """The stage's table as one Arrow file: its file when it is one part, else the parts joined into
        ``<path>.arrow`` a record batch at a time (:func:`join_parts`), never whole in memory."""
        self._close_part()
        if not self.parts:
            return pl.DataFrame()
        if len(self.parts) == 1:
            return ArrowFile(self.parts[0], self._batch_rows)
        joined = join_parts(self.parts, self.path.with_suffix(".arrow"))  # batch by batch, in order
        for part in self.parts:
            part.unlink()
        return ArrowFile(joined, self._batch_rows)


def join_parts(parts: list[Path], path: Path) -> Path:
    """Write the Arrow IPC files ``parts`` (one cycle stage's batches, in order) as one file ``path``, record batch
    by record batch. Per-cycle arrays of different widths (a recording that changes its sample layout, or a
    per-cycle array whose length follows the speed, like the spectrogram's slices) are padded with NaN to the
    widest, in a floating type that holds them (an integer array becomes float64, float32 stays); columns of one
    value per cycle take the type that holds all parts (NumPy's promotion, as ``np.concatenate``'s)."""
    schemas = []
    for part in parts:
        with pa.memory_map(str(part)) as source:
            schemas.append(ipc.open_file(source).schema)
    names = schemas[0].names
    schema = pa.schema([(name, _joined_type([s.field(name).type for s in schemas])) for name in names])
    with pa.OSFile(str(path), "wb") as sink, ipc.new_file(sink, schema) as writer:
        for part in parts:
            with pa.memory_map(str(part)) as source:
                reader = ipc.open_file(source)
                for i in range(reader.num_record_batches):
                    batch = reader.get_batch(i)
                    writer.write_batch(pa.record_batch([_conform(batch.column(name), schema.field(name).type)
                                                        for name in names], schema=schema))
    return path


def _joined_type(types: list[pa.DataType]) -> pa.DataType:
    if all(t == types[0] for t in types):
        return types[0]
    if all(pa.types.is_fixed_size_list(t) for t in types):
        values = [np.dtype(t.value_type.to_pandas_dtype()) for t in types]
        if len({t.list_size for t in types}) > 1:  # padded with NaN: a floating type
            values = [np.result_type(v, np.float32) for v in values]
        return pa.list_(pa.from_numpy_dtype(np.result_type(*values)), max(t.list_size for t in types))
    return pa.from_numpy_dtype(np.result_type(*[np.dtype(t.to_pandas_dtype()) for t in types]))


def _conform(column: pa.Array, to: pa.DataType) -> pa.Array:
    """``column`` as type ``to``: a per-cycle array padded with NaN on the right to ``to``'s width."""
    if column.type == to:
        return column
    if not pa.types.is_fixed_size_list(to):
        return column.cast(to)
    width = column.type.list_size
    values = pl.from_arrow(column.flatten()).to_numpy().reshape(len(column), width)  # polars: no pandas import
    values = np.pad(values.astype(to.value_type.to_pandas_dtype()), ((0, 0), (0, to.list_size - width)),
                    constant_values=np.nan)
    return pa.FixedSizeListArray.from_arrays(_flat_array(values.ravel()), to.list_size)
