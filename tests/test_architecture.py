"""The layout's promises: the estimator never sees the simulator; CI runs the README's command."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold():
    lint = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    result = subprocess.run([lint, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_the_import_contract_can_fail(tmp_path):
    """A copy of the tree with a stage that imports the simulator must break the contract."""
    for name in ("ingest", "stages", "recordings", "resotherm"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("*.mcap", "*.parquet", "__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "stages" / "probe.py").write_text("import recordings.simulator.engine\n")
    lint = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    result = subprocess.run([lint, "--config", str(tmp_path / "pyproject.toml"), "--no-cache"], cwd=tmp_path,
                            capture_output=True, text=True, env=env)
    assert result.returncode != 0, result.stdout
    assert "stages.probe -> recordings.simulator.engine" in result.stdout


def readme_commands():
    lines = (ROOT / "README.md").read_text().splitlines()[:25]
    return [line.strip() for line in lines if line.strip().startswith("python3 -m venv")]


def test_readme_starts_with_the_two_commands_and_ci_runs_the_test_one():
    commands = readme_commands()
    assert len(commands) == 2
    run, test = commands
    assert "resotherm" in run and "pytest" in test
    ci = (ROOT / ".ci" / "run").read_text()
    assert test in ci.splitlines()


def test_nothing_reads_the_shared_folder_at_run_time():
    for package in ("ingest", "stages", "recordings", "resotherm"):
        for path in (ROOT / package).rglob("*.py"):
            text = path.read_text()
            assert not re.search(r"['\"]\.\./shared", text), f"{path} refers to ../shared"
            assert "/work/" not in text, f"{path} holds a machine path"
