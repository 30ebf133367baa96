"""Progress reporting for long commands: a bar on a terminal, plain lines otherwise, or nothing."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Callable, Iterator


@contextmanager
def progress(label: str, quiet: bool = False) -> Iterator[Callable[[float], None]]:
    """Yield ``update(fraction)``; shows a rich bar on a TTY, a line per 10 % when logging to a file."""
    if quiet:
        yield lambda fraction: None
        return
    if sys.stderr.isatty():
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f} %"),
                      TimeElapsedColumn(), TimeRemainingColumn(), transient=False) as bar:
            task = bar.add_task(label, total=1.0)
            yield lambda fraction: bar.update(task, completed=fraction)
        return
    start = time.monotonic()
    state = {"next": 0.1}

    def update(fraction: float) -> None:
        if fraction >= state["next"] or fraction >= 1.0:
            print(f"{label}: {100 * fraction:.0f} % ({time.monotonic() - start:.1f} s)", file=sys.stderr, flush=True)
            while state["next"] <= fraction:
                state["next"] += 0.1

    yield update
