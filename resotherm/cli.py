"""The ``resotherm`` command line (interface: ``../shared/output-format/README.md``).

Exit status: 0 success, 1 when a recording failed, 2 for a usage or definition error.
Errors are one line on stderr, ``error: <file>: <channel or stage>: <what is wrong>``;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import __version__
from .progress import progress

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Exhaust (turbine-inlet) temperature from in-cylinder pressure resonance.")
_state = {"debug": False}


def fail(file: str, where: str, what: str, code: int = 2) -> None:
    """Print one ``error: <file>: <channel or stage>: <what>`` line and exit with ``code``."""
    typer.echo(f"error: {file}: {where}: {what}", err=True)
    raise typer.Exit(code)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"resotherm {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks instead of one-line errors.")] = False,
) -> None:
    _state["debug"] = debug


@app.command()
def simulate(
    test: Annotated[str, typer.Option(help="Test programme: steady, steps, wltp or free.")],
    out: Annotated[Path, typer.Option(help="MCAP file to write; the truth files are written beside it.")],
    seed: Annotated[int, typer.Option(help="Randomness of this recording (noise, excitation, faults).")] = 0,
    engine: Annotated[str, typer.Option(help="Engine name: derives all hidden engine constants.")] = "cell-A",
    egr_mode: Annotated[str, typer.Option(help="closed or nominal (the 'test' metadata).")] = "nominal",
    duration_s: Annotated[Optional[float], typer.Option(help="Length of the test, s (wltp: 1800 per WLTC, repeated).")] = None,
    start_s: Annotated[float, typer.Option(help="Skip this much of the programme before recording starts, s (the engine runs).")] = 0.0,
    points: Annotated[Optional[int], typer.Option(help="steady: this many points spread over the 342-point campaign.")] = None,
    window_s: Annotated[Optional[float], typer.Option(help="steady: measurement window per point, s (20); steps: hold per step (120).")] = None,
    settle_s: Annotated[Optional[float], typer.Option(help="steady: settling time before each window, s (45).")] = None,
    compression: Annotated[str, typer.Option(help="Chunk compression: zstd, lz4 or none.")] = "zstd",
    fault: Annotated[Optional[list[str]], typer.Option(help="Inject a fault, NAME or NAME=VALUE (repeatable): truncate, "
                                                             "clock-step, can-gap, unknown-can-id, spikes, misfire, "
                                                             "thermocouple-drift, lambda-fault.")] = None,
    speed_rpm: Annotated[float, typer.Option(help="free: engine speed, rpm.")] = 2000.0,
    bmep_bar: Annotated[float, typer.Option(help="free: load, BMEP in bar.")] = 8.0,
    started_at: Annotated[str, typer.Option(help="Start time written to the metadata (ISO 8601).")] = "2026-03-02T20:00:00Z",
    no_can: Annotated[bool, typer.Option("--no-can", help="Write a pressure-only recording (no CAN channel).")] = False,
    jobs: Annotated[int, typer.Option(help="Worker processes for the cycle physics (the file is identical for any value).")] = 1,
    quiet: Annotated[bool, typer.Option(help="No progress output.")] = False,
) -> None:
    """Write a simulated test-cell recording that follows the recording contract, and its truth."""
    from recordings.simulator.writer import SimulationOptions, simulate as run_simulation, truth_paths

    try:
        with progress(f"simulate {out.name}", quiet) as update:
            record = run_simulation(SimulationOptions(
                test=test, out=out, seed=seed, engine=engine, egr_mode=egr_mode, duration_s=duration_s, start_s=start_s, points=points,
                window_s=window_s, settle_s=settle_s, compression=compression, faults=tuple(fault or ()),
                speed_rpm=speed_rpm, bmep_bar=bmep_bar, started_at=started_at, can=not no_can, jobs=max(1, jobs),
                progress=update))
    except (ValueError, OSError) as exc:
        if _state["debug"]:
            raise
        fail(str(out), "simulate", str(exc))
    if not quiet:
        paths = truth_paths(out)
        counts = record["counts"]
        typer.echo(f"{out}: {record['duration_s']:.1f} s, {counts['pressure']} pressure blocks, {counts['can']} CAN frames, "
                   f"{counts['automation']} automation messages, {record['file_bytes'] / 1e6:.1f} MB"
                   + (f", faults: {', '.join(record['faults'])}" if record["faults"] else ""))
        typer.echo(f"truth: {paths['truth']}, {paths['series']}, {paths['sim']}")


@app.command()
def inspect(
    recording: Annotated[Path, typer.Argument(help="The MCAP recording to describe.")],
    json_output: Annotated[bool, typer.Option("--json", help="Print the description as JSON.")] = False,
    dbc: Annotated[Optional[Path], typer.Option(help="DBC to decode CAN with when the file has none attached.")] = None,
) -> None:
    """What a recording holds: channels, counts, time span, metadata, attachments and every problem found.

    Exit status 0 when the file was read (problems are listed, not fatal), 1 when it cannot be read at all.
    """
    import json

    from ingest.errors import IngestError
    from ingest.inspect import format_report, inspect_recording

    try:
        info = inspect_recording(recording, dbc=dbc)
    except IngestError as exc:
        if _state["debug"]:
            raise
        fail(exc.file, exc.channel, exc.what, code=1)
    typer.echo(json.dumps(info, indent=2, default=str) if json_output else format_report(info))


def run() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
