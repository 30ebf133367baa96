"""The imports a run makes only after its pass (the writers' libraries: rerun, plotly, asammdf), made in a thread while
worker processes compute the pass: the reading process has time then, the serial tail after the pass has none."""

from __future__ import annotations

import importlib
import importlib.util
import sys
import threading
from collections.abc import Iterable


def _installed(name: str) -> bool:
    """Whether ``name``'s top-level package is installed: found without importing anything (``find_spec`` of a
    dotted name imports its parents, scipy's for scipy.ndimage, in the reading thread; the warm thread's own
    import then finds out about the submodule)."""
    try:
        return importlib.util.find_spec(name.partition(".")[0]) is not None
    except (ImportError, ValueError):
        return False


def start(modules: Iterable[str]) -> threading.Thread | None:
    """A started thread importing ``modules`` (those not imported yet and installed), or None when none is left.
    An import that fails is left to fail again where the module is used, with that place's error message."""
    todo = [m for m in dict.fromkeys(modules) if m not in sys.modules and _installed(m)]
    if not todo:
        return None

    def run() -> None:
        for name in todo:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001: the real import says what is wrong
                pass

    thread = threading.Thread(target=run, name="resotherm-warm-imports")
    thread.start()
    return thread
