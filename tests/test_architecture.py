"""The layout's promises: the estimator never sees the simulator; CI runs the README's command."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from resotherm.runner.cache import SUBPACKAGES  # the repository's folders that install as resotherm.<name>

ROOT = Path(__file__).resolve().parents[1]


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
    for package in ("ingest", "stages", "recordings", "resotherm", "runner", "reports"):
        for path in (ROOT / package).rglob("*.py"):
            text = path.read_text()
            assert not re.search(r"['\"]\.\./shared", text), f"{path} refers to ../shared"
            assert "/work/" not in text, f"{path} holds a machine path"
            # nor does a docstring send the reader there: a clone has no ../shared (issue 35 item 7)
            assert "../shared" not in text, f"{path} points the reader to ../shared, which a clone does not have"


SHARED = ROOT.parent / "shared" / "recording-format"


@pytest.mark.parametrize("name", ["testcell.proto", "testcell.dbc", "testpoint.schema.json"])
def test_contract_copies_equal_the_cells_contract(name):
    if not SHARED.exists():
        pytest.skip("../shared/recording-format is not beside this checkout")
    assert (ROOT / "ingest" / "contract" / name).read_bytes() == (SHARED / name).read_bytes()


@pytest.mark.parametrize("copy, original", [("ingest/contract/README.md", "recording-format/README.md"),
                                             ("docs/contracts/recording-format.md", "recording-format/README.md"),
                                             ("docs/contracts/output-format.md", "output-format/README.md")])
def test_the_projects_copies_of_the_contracts_are_the_contracts(copy, original):
    """A clone stands alone: the contracts' descriptions are in the project, and they are the documents as they stand."""
    source = ROOT.parent / "shared" / original
    if not source.exists():
        pytest.skip(f"../shared/{original} is not beside this checkout")
    assert (ROOT / copy).read_bytes() == source.read_bytes(), f"{copy} differs from ../shared/{original}: copy it again"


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


# ------------------------------------------------------------------------- what the install puts in site-packages
def _setuptools_config() -> dict:
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_the_distribution_installs_only_under_resotherm():
    """No generic top-level name (``stages``, ``runner``...) that another distribution could hold: every package,
    package-dir and package-data entry is resotherm or below it, mapped from the repository's top-level folders."""
    config = _setuptools_config()
    names = [*config["packages"], *config["package-dir"], *config["package-data"]]
    assert names and all(n == "resotherm" or n.startswith("resotherm.") for n in names), names
    assert config["package-dir"] == {"resotherm": "resotherm", **{f"resotherm.{n}": n for n in SUBPACKAGES}}


def test_every_package_of_the_tree_is_in_the_explicit_list():
    """``packages`` is written out (package-dir maps folders that find would not see under resotherm/): a new
    subpackage must be added there, or the install would lack it."""
    config = _setuptools_config()
    found = set()
    for package, folder in config["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            if "__pycache__" not in init.parts:
                found.add(".".join([package, *init.parent.relative_to(ROOT / folder).parts]))
    assert found == set(config["packages"])


def test_the_installed_project_has_no_plain_top_level_packages(tmp_path):
    """Imported outside the repository (where its folders are not on the path): resotherm.stages and the others
    import, and no ``stages``, ``ingest``... is importable at all (what the wheel holds: the wheel test below)."""
    code = ("import importlib.util, sys\n"
            "import resotherm.cli, resotherm.ingest, resotherm.stages, resotherm.runner, resotherm.reports\n"
            "import resotherm.recordings\n"
            f"names = {SUBPACKAGES!r}\n"
            "print([n for n in names if importlib.util.find_spec(n) is not None])\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_resotherm_links_the_folders_for_tools_that_read_the_tree():
    """resotherm/stages -> ../stages and so on: import-linter (grimp) walks resotherm's folder and sees the
    subpackages there, as installed; the folders themselves stay at the top of the repository."""
    for name in SUBPACKAGES:
        link = ROOT / "resotherm" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), link
        assert (ROOT / name / "__init__.py").is_file() and not (ROOT / name).is_symlink()


def test_outside_a_checkout_the_shipped_pipeline_is_the_default(tmp_path):
    """An installed resotherm run where there is no ./pipeline.yaml uses the one shipped in the package
    (resotherm/pipeline.yaml, a link to the repository's, package data in the wheel)."""
    link = ROOT / "resotherm" / "pipeline.yaml"
    assert link.is_symlink() and link.resolve() == (ROOT / "pipeline.yaml").resolve()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-m", "resotherm.cli", "validate"], cwd=tmp_path, env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert first.split(":")[0].endswith(os.path.join("resotherm", "pipeline.yaml")) and "stages" in first, first


def test_the_wheel_installs_only_resotherm_and_runs_the_samples_beside_a_package_named_reports(tmp_path):
    """Issue 21, item 5: the built wheel, installed into a fresh folder, leaves only ``resotherm`` and its
    ``.dist-info`` at the top; with another distribution's ``reports`` package ahead of it on the path, both
    import and ``resotherm run`` runs the bundled samples from the installed package (no checkout in sight)."""
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    src = tmp_path / "src"  # built from a copy: setuptools writes build/ beside the sources
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "dist", "results", "out", "site", "__pycache__", "*.egg-info", ".pytest_cache"))
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(tmp_path / "wheel"), str(src)], check=True, capture_output=True)
    wheel = next((tmp_path / "wheel").glob("resotherm-*.whl"))
    site = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-compile", "--target", str(site), str(wheel)], check=True,
                   capture_output=True)
    top = sorted(p.name for p in site.iterdir() if p.name != "bin")
    assert top[0] == "resotherm" and len(top) == 2 and top[1].startswith("resotherm-") and top[1].endswith(".dist-info"), top
    other = tmp_path / "other" / "reports"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text("NAME = 'another distribution'\n")
    deps = [p for p in sys.path if p.endswith("site-packages")]
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
           "PYTHONPATH": os.pathsep.join([str(tmp_path / "other"), str(site), *deps]), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    code = ("import sys, reports, resotherm\n"
            "assert reports.NAME == 'another distribution', reports.__file__\n"
            f"assert resotherm.__file__.startswith({str(site)!r}), resotherm.__file__\n"
            "from resotherm.cli import run_cli\n"
            "sys.argv = ['resotherm', 'run', '--out', 'results', '--quiet', '--rrd', 'none']\n"
            "run_cli()\n")
    work = tmp_path / "work"
    work.mkdir()
    r = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    for stem in ("steady-2pt", "wltp-tipout"):
        assert (work / "results" / stem / "summary.json").is_file(), stem


def _top_level_modules_after(code: str) -> set[str]:
    """The top-level packages in ``sys.modules`` after ``code`` runs in a fresh interpreter in the repository."""
    code += "\nimport json, sys\nprint(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return set(json.loads(r.stdout))


def test_what_each_process_imports_before_it_works():
    """The cycle workers' fork server imports no reader (mcap, protobuf, jsonschema: about 300 modules, 0.4-0.7 s
    before the workers exist), and the run's own process no scipy before it reads (the stages load without it)."""
    worker = _top_level_modules_after("import importlib\nfrom resotherm.runner.parallel import WORKER_IMPORTS\n"
                                      "for name in WORKER_IMPORTS:\n    importlib.import_module(name)")
    assert "scipy" in worker and not worker & {"mcap", "google", "jsonschema", "zstandard", "lz4", "cantools"}, worker
    run = _top_level_modules_after("import resotherm.cli, resotherm.runner.batch, resotherm.runner.execute\n"
                                   "from resotherm.runner.pipeline import load\nload('pipeline.yaml')")
    assert "polars" in run and "mcap" in run and not run & {"scipy", "rerun", "plotly", "pandas"}, run
