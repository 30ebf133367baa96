"""The command line: version, help on every command, one-line errors with exit status 2."""

import json

import pytest
from typer.testing import CliRunner

from resotherm import __version__
from resotherm.cli import app

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"resotherm {__version__}"


@pytest.mark.parametrize("command", [[], ["simulate"]])
def test_help_on_every_command(command):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0
    assert "Usage" in result.stdout


def test_simulate_writes_the_recording_and_its_truth(tmp_path):
    out = tmp_path / "free.mcap"
    result = runner.invoke(app, ["simulate", "--test", "free", "--duration-s", "2", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    for suffix in (".mcap", ".truth.parquet", ".truth-series.parquet", ".sim.json"):
        assert (tmp_path / f"free{suffix}").exists()
    record = json.loads((tmp_path / "free.sim.json").read_text())
    assert record["counts"]["pressure"] > 0
    assert not list(tmp_path.glob("*.partial"))  # nothing half-written left behind


@pytest.mark.parametrize("args, message", [
    (["--test", "bogus"], "unknown test 'bogus'"),
    (["--test", "free", "--fault", "meltdown"], "unknown fault 'meltdown'"),
    (["--test", "free", "--compression", "brotli"], "unknown compression 'brotli'"),
    (["--test", "free", "--egr-mode", "open"], "unknown EGR mode 'open'"),
])
def test_simulate_usage_errors_are_one_line_and_exit_2(tmp_path, args, message):
    out = tmp_path / "x.mcap"
    result = runner.invoke(app, ["simulate", *args, "--out", str(out), "--quiet"])
    assert result.exit_code == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1
    assert lines[0].startswith(f"error: {out}: simulate: ")
    assert message in lines[0]
    assert "Traceback" not in result.output
    assert not out.exists()
