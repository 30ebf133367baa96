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


class RunProgress:
    """Per recording and stage: a rich bar on a terminal, one log line per step otherwise, nothing when quiet."""

    def __init__(self, total: int, quiet: bool = False):
        self.quiet = quiet
        self.tty = sys.stderr.isatty() and not quiet
        self._bar = None
        self._tasks: dict[str, int] = {}
        if self.tty:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                                 TimeElapsedColumn(), transient=True)
            self._overall = self._bar.add_task("recordings", total=total)
            self._bar.start()

    def step(self, recording: str, message: str) -> None:
        if self.quiet:
            return
        name = recording.rsplit("/", 1)[-1]
        if self._bar is None:
            print(f"{name}: {message}", file=sys.stderr, flush=True)
            return
        if name not in self._tasks:
            self._tasks[name] = self._bar.add_task(name, total=None)
        self._bar.update(self._tasks[name], description=f"{name}: {message}")

    def done(self, recording: str) -> None:
        if self._bar is not None:
            name = recording.rsplit("/", 1)[-1]
            if name in self._tasks:
                self._bar.remove_task(self._tasks.pop(name))
            self._bar.advance(self._overall)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
