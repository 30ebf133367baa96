"""The layout's promises: the estimator never sees the simulator; CI runs the README's command."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the repository's top-level folders that install as resotherm.<name> (pyproject's package-dir)
SUBPACKAGES = ("ingest", "stages", "runner", "reports", "recordings")


def test_import_contracts_hold():
    lint = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    result = subprocess.run([lint, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_the_import_contract_can_fail(tmp_path):
    """A copy of the package (as installed: resotherm/stages/...) with a stage that imports the simulator must break
    the contract."""
    shutil.copytree(ROOT / "resotherm", tmp_path / "resotherm",
                    ignore=shutil.ignore_patterns("*.mcap", "*.parquet", "__pycache__", *SUBPACKAGES))
    for name in SUBPACKAGES:
        shutil.copytree(ROOT / name, tmp_path / "resotherm" / name,
                        ignore=shutil.ignore_patterns("*.mcap", "*.parquet", "__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "resotherm" / "stages" / "probe.py").write_text("import resotherm.recordings.simulator.engine\n")
    lint = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    result = subprocess.run([lint, "--config", str(tmp_path / "pyproject.toml"), "--no-cache"], cwd=tmp_path,
                            capture_output=True, text=True, env=env)
    assert result.returncode != 0, result.stdout
    assert "resotherm.stages.probe -> resotherm.recordings.simulator.engine" in result.stdout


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


SHARED = ROOT.parent / "shared" / "recording-format"


@pytest.mark.parametrize("name", ["testcell.proto", "testcell.dbc", "testpoint.schema.json"])
def test_contract_copies_equal_the_cells_contract(name):
    if not SHARED.exists():
        pytest.skip("../shared/recording-format is not beside this checkout")
    assert (ROOT / "ingest" / "contract" / name).read_bytes() == (SHARED / name).read_bytes()


def test_compiled_descriptor_set_matches_the_proto(tmp_path):
    """testcell.fds is what protoc makes of testcell.proto (regenerate: see ingest/contract.py)."""
    from google.protobuf import descriptor_pb2
    from grpc_tools import protoc

    contract_dir = ROOT / "ingest" / "contract"
    out = tmp_path / "testcell.fds"
    assert protoc.main(["protoc", f"-I{contract_dir}", f"--descriptor_set_out={out}", "testcell.proto"]) == 0
    fresh = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    shipped = descriptor_pb2.FileDescriptorSet.FromString((contract_dir / "testcell.fds").read_bytes())
    assert fresh == shipped
    assert [m.name for m in shipped.file[0].message_type] == ["PressureCycle", "CanFrame"]

