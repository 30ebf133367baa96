"""``traces.rrd``: the Rerun recording of a run (the writer is ``resotherm.reports.rerun_traces``). The stage returns what
to write; the file is streamed when the runner writes the outputs, so a test hour's 150 MB is never in memory."""

from __future__ import annotations

import polars as pl

from .physics.geometry import EngineGeometry
from .registry import FileOutput, NoParams, SlicedTable, stage
from .tables import rows_matching


# what writing the file imports: the writer with rerun, and pandas, which pyarrow imports (when it is installed, as
# asammdf brings it) at the first pa.array of a NumPy array, as rerun's columns are (0.4-0.5 s)
WRITER_IMPORTS = ("resotherm.reports.rerun_traces", "pandas")


class RrdOutput(FileOutput):
    """``traces.rrd``, streamed to its file when the runner writes it."""

    def __init__(self, *args, recording_id: str):
        self.args, self.recording_id = args, recording_id

    def build(self, path) -> None:
        # rerun (0.3-0.6 s of imports) is imported when the file is written, not while a run starts (see WRITER_IMPORTS)
        from resotherm.reports.rerun_traces import write_rrd

        write_rrd(path, *self.args, recording_id=self.recording_id)


@stage("traces", kind="table", params=NoParams,
       inputs=("cycles", "blocks", "resonance", "temperatures", "windows", "info", "engine"), outputs=("rrd",), version="2",
       imports=WRITER_IMPORTS, sliced=("blocks", "resonance"))  # blocks: with --rrd full, every cycle's trace, read a
# slice at a time; resonance: every cycle's lines, of which four columns are read (not mapped: see ArrowFile.select)
def traces(cycles: pl.DataFrame, blocks: SlicedTable, resonance: SlicedTable, temperatures: pl.DataFrame,
           windows: pl.DataFrame, info: dict, engine: EngineGeometry, params: NoParams) -> dict:
    """``rrd``: per-cycle mass, quality, outliers and temperatures, the kept blocks with their spectrogram, the
    turbine-inlet temperatures with their band, the CAN signals used and the steady windows, and a blueprint."""
    if resonance.height and blocks.height:  # the kept blocks' slices only: not the whole per-cycle table
        resonance = rows_matching(resonance.select("cylinder", "log_time_ns", "f_slices_Hz", "theta_slices_deg"),
                                  blocks.select("cylinder", "log_time_ns"))
    return {"rrd": RrdOutput(cycles, blocks, resonance, temperatures, windows, engine,
                             recording_id=str(info.get("sha256") or info.get("recording") or "recording"))}
