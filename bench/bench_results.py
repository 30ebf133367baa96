"""Kept benchmark results: ``bench/results/<name>.json`` with the command, commit and machine beside the figures.

A figure quoted in a note or the README must come from one of these files (DEVELOPERS.md).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _strict(value):
    """NaN and infinities as null, recursively: the file is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def provenance() -> dict:
    """The command, the commit (and whether the tree had changes), the machine, the time."""
    root = Path(__file__).resolve().parent.parent
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""
    return {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": git("rev-parse", "HEAD"),
        # changes to the kept results themselves (an earlier bench of the same session) are not changes to what ran
        "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)bench/results")),
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version(), "system": platform.platform()},
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def write_result(name: str, figures: dict) -> Path:
    """Write ``bench/results/<name>.json`` (atomically) and return its path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_strict({**provenance(), "figures": figures}), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def judge(name: str, figures: dict, checks: list[tuple[str, float | None, float]]) -> None:
    """Write the result with the checks that missed (a figure above its anchor, or none), print them, and exit 1
    when one did: ``checks`` are (label, value, anchor) with "lower is better"."""
    missed = [label for label, value, anchor in checks if value is None or value > anchor]
    figures["anchors_missed"] = missed
    print(f"wrote {write_result(name, figures)}")
    if missed:
        print(f"missed the paper's anchors: {', '.join(missed)}")
        sys.exit(1)
