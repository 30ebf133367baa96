"""The stage registry: what ``pipeline.yaml`` may name, and nothing else.

A stage is a pure function with a parameter model. Two kinds:

- ``cycle``: called once per pressure batch (``resotherm.ingest.recording.PressureBatch``) during the
  runner's single pass over a recording, with the batch, the engine geometry and its
  parameters; returns a dict of per-cycle columns (equal-length arrays). The runner
  concatenates them into one table. Cycle stages reduce each block to a few numbers, so
  the samples are never kept or cached.
- ``rows``: per-cycle arithmetic after the pass, called on chunks of cycles (the runner's
  ``batch_cycles``, rows ordered by cylinder and time) with the recording's tables whole;
  returns one row per input row, in the input's order. A stage with memory across cycles
  (a filter, a counter) takes a ``state`` dict, the same object for every chunk of a
  recording: chunks must give the numbers one call on all rows gives, bit for bit. Its
  inputs are recording inputs, cycle stages and other rows stages.
- ``table``: called once per recording with tables (polars) or plain values; returns a
  dict of named outputs (polars tables or JSON-able values).

``version`` is part of every cache key: bump it when a stage's results change. The hash
of the function's source is part of the key as well, so an edit without a bump still
invalidates the cache.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import shutil
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol

from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    import polars as pl

STAGE_MODULES = tuple(f"resotherm.stages.{name}" for name in (
    "cycle_metrics", "pegging", "resonance", "trapped_mass", "sensor_mass", "expansion", "filtered_mass",
    "temperatures", "cycle_table", "steady_windows", "summary", "speed_density", "exhaust_flow", "thermal_model",
    "lut_baseline", "turbine_table", "points", "thermocouple_check", "trace_blocks", "traces", "mdf4_export",
    "residual_gas", "egr"))
KINDS = ("cycle", "rows", "table")


class FileOutput(ABC):
    """An output too large to hold whole in memory: the runner calls :meth:`write` with the file to write (the
    output file, or the cache's copy first); a later call copies that file instead of building it again."""

    _written: Path | None = None

    @abstractmethod
    def build(self, path: Path) -> None:
        """Write the output to ``path``."""

    def write_done(self, path: Path) -> None:
        """The file was moved to ``path``: copy it from there next time."""
        self._written = Path(path)

    def write(self, path: Path) -> None:
        path = Path(path)
        if self._written is not None and self._written.is_file():
            shutil.copyfile(self._written, path)
        else:
            self.build(path)
        self._written = path


class Params(BaseModel):
    """Base of every stage's parameter model: unknown parameters are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoParams(Params):
    """For stages without parameters."""


class SlicedTable(Protocol):
    """What a stage's ``sliced`` input offers (a polars DataFrame has it too): the row count, the column names, a few
    whole columns, and rows ``offset`` to ``offset + length`` as a DataFrame."""

    @property
    def height(self) -> int: ...

    @property
    def columns(self) -> list[str]: ...

    def select(self, *columns: str) -> pl.DataFrame: ...

    def slice(self, offset: int, length: int) -> pl.DataFrame: ...


@dataclass(frozen=True)
class StageSpec:
    name: str
    kind: str
    function: Callable
    params: type[Params]
    inputs: tuple[str, ...]  # the function's input names, in order
    outputs: tuple[str, ...]
    version: str
    doc: str = field(default="", compare=False)
    params_from: tuple[tuple[str, str], ...] = ()  # (parameter, function): that stage's parameters, linked by the pipeline
    imports: tuple[str, ...] = field(default=(), compare=False)  # modules its outputs import late (the runner warms them)
    sliced: tuple[str, ...] = field(default=(), compare=False)  # inputs it reads by slices (see stage())

    @property
    def stateful(self) -> bool:
        """A rows stage that carries memory across chunks (its function takes ``state``)."""
        return "state" in inspect.signature(self.function).parameters

    @property
    def code_hash(self) -> str:
        """The stage module's source, and that of the ``reports`` modules when it writes through them (traces.rrd,
        results.mf4): an edited writer invalidates the cached output it wrote."""
        module = inspect.getmodule(self.function)
        sources = [inspect.getsource(module)]
        if any(getattr(v, "__module__", "").startswith("resotherm.reports.") for v in vars(module).values()):
            folder = Path(inspect.getfile(sys.modules["resotherm.reports"])).parent
            sources += [p.read_text() for p in sorted(folder.glob("*.py"))]
        return hashlib.sha256("".join(sources).encode()).hexdigest()[:16]


_REGISTRY: dict[str, StageSpec] = {}


def stage(name: str, *, kind: str, params: type[Params], inputs: tuple[str, ...], outputs: tuple[str, ...],
          version: str = "1", params_from: dict[str, str] | None = None, imports: tuple[str, ...] = (),
          sliced: tuple[str, ...] = ()):
    """Register ``function`` under ``name`` (decorator).

    ``params_from`` maps a parameter to another function: the pipeline sets that parameter to the
    parameters of the stage that runs that function (after ``--set`` and a calibration), so that a stage
    that must see what another saw (``trace_blocks`` the resonance's window and band) never holds a copy.
    ``imports`` names the modules the stage or its outputs import only when they run or are written (rerun,
    asammdf): the runner imports them in a thread while worker processes compute the pass, not after it.
    ``sliced`` names inputs the stage (or its output's writer) reads only through ``height``, ``columns``, ``select``
    of a few columns and ``slice``: a per-cycle table the runner spilled to disk is then given as itself
    (:class:`SlicedTable`), whose slices are read, not memory-mapped, so that a pass over every pressure trace of
    a recording (``--rrd full``) keeps one slice resident, where a mapping keeps every page it touched."""
    if kind not in KINDS:
        raise ValueError(f"stage {name}: kind must be one of {KINDS}")
    if not set(sliced) <= set(inputs):
        raise ValueError(f"stage {name}: sliced inputs {sorted(set(sliced) - set(inputs))} are not among its inputs")

    def register(function: Callable) -> Callable:
        if name in _REGISTRY and _REGISTRY[name].function is not function:
            raise ValueError(f"stage {name!r} is registered twice")
        _REGISTRY[name] = StageSpec(name, kind, function, params, tuple(inputs), tuple(outputs), version,
                                    inspect.getdoc(function) or "", tuple((params_from or {}).items()), tuple(imports),
                                    tuple(sliced))
        return function

    return register


def registry() -> dict[str, StageSpec]:
    """Every registered stage (imports the stage modules on first use)."""
    for module in STAGE_MODULES:
        importlib.import_module(module)
    return dict(_REGISTRY)
