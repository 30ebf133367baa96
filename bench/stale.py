"""Kept results that match the code: which files in ``bench/results/`` are older than a change to what they measure.

Every kept result states the commit it ran at (``bench/bench_results.py``). A result is **stale** when a later
commit changed the code it measures (:data:`MEASURES`: each result's name pattern and the paths of the code behind
its figures), or when its commit is not in this clone's history. A stale result must be regenerated, or declared in
``bench/stale.json`` with why it is not (a result quoted as current while the code moved on is the hearsay the
project forbids). The check fails (exit 1) on a stale result that is not declared, on a declared one that is no
longer stale (the list must not hide anything), and on a result file without a commit; it runs in CI
(``.ci/run``) without running any bench. In a shallow clone a commit older than the clone's depth cannot be
compared with: such a result is reported as unknown, not failed.

    .venv/bin/python bench/stale.py [--root DIR] [--json]
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ["ingest", "stages", "runner", "reports", "resotherm", "recordings/simulator", "pipeline.yaml", "pyproject.toml"]
CHAIN = ["stages", "runner", "ingest", "recordings/simulator", "pipeline.yaml"]
# result name pattern -> the code its figures depend on (the bench script itself included)
MEASURES = {
    "engines*": CHAIN + ["bench/engines.py", "bench/engine_lists.json"],
    "thermal-*": CHAIN + ["bench/thermal_engines.py", "bench/thermal.py", "bench/engine_lists.json"],
    "thermal": CHAIN + ["bench/thermal.py"],
    "tc_installation": ["stages/physics", "stages/thermal_model.py", "recordings/simulator", "bench/tc_installation.py"],
    "mass": CHAIN + ["bench/mass.py"],
    "ingest": ["ingest", "bench/ingest.py"],
    "hour*": PACKAGE + ["bench/hour.py"],
    "batch": PACKAGE + ["bench/batch.py"],
    "night*": PACKAGE + ["bench/night.py"],
    "first_run": PACKAGE + ["bench/first_run.py"],
    "profile*": PACKAGE + ["bench/profile.py"],
}
DEFAULT = PACKAGE  # a result no pattern names: the whole package


def git(root: Path, *args: str) -> tuple[int, str]:
    res = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True)
    return res.returncode, res.stdout.strip()


def measured_paths(name: str) -> list[str]:
    for pattern, paths in MEASURES.items():
        if fnmatch.fnmatch(name, pattern):
            return paths
    return DEFAULT


def check(root: Path) -> dict:
    """Each result's state: ``fresh``, ``stale`` (with the commits since that changed what it measures) or
    ``unknown`` (no commit, or a commit not in this history); and the declared list's problems."""
    shallow = git(root, "rev-parse", "--is-shallow-repository")[1] == "true"
    declared_file = root / "bench" / "stale.json"
    declared = json.loads(declared_file.read_text())["declared"] if declared_file.exists() else {}
    rows, problems = {}, []
    for path in sorted((root / "bench" / "results").glob("*.json")):
        name = path.stem
        commit = json.loads(path.read_text()).get("commit") or ""
        if not commit or git(root, "cat-file", "-e", f"{commit}^{{commit}}")[0] != 0:
            rows[name] = {"state": "unknown", "commit": commit or None, "since": []}
        else:
            _, out = git(root, "log", "--format=%h %s", f"{commit}..HEAD", "--", *measured_paths(name))
            since = [line[:100] for line in out.splitlines() if line]
            rows[name] = {"state": "stale" if since else "fresh", "commit": commit[:10], "since": since}
        rows[name]["declared"] = declared.get(name)
        if rows[name]["state"] == "unknown" and shallow:
            rows[name]["state"] = "unknown (shallow clone: its commit is not here to compare with)"
            continue
        if rows[name]["state"] != "fresh" and name not in declared:
            problems.append(f"{path.name}: {rows[name]['state']} (commit {rows[name]['commit']}, "
                            f"{len(rows[name]['since'])} changes since to what it measures): regenerate it, or declare "
                            "it in bench/stale.json with why")
        if rows[name]["state"] == "fresh" and name in declared:
            problems.append(f"{path.name}: fresh, yet declared stale in bench/stale.json: remove the declaration")
    for name in declared:
        if name not in rows:
            problems.append(f"bench/stale.json declares {name}, which bench/results/ does not hold")
    return {"results": rows, "problems": problems}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if git(args.root, "rev-parse", "HEAD")[0] != 0:
        print(f"error: {args.root}: not a git checkout: the kept results' commits cannot be checked", file=sys.stderr)
        raise SystemExit(1)
    report = check(args.root)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for name, r in report["results"].items():
            note = f" (declared: {r['declared']})" if r["declared"] else ""
            print(f"{name:32s} {r['state']:7s} at {r['commit']}, {len(r['since'])} changes since{note}")
        for p in report["problems"]:
            print(f"error: {p}", file=sys.stderr)
    raise SystemExit(1 if report["problems"] else 0)


if __name__ == "__main__":
    main()
