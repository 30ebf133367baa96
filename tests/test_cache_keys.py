"""Cache keys that see all the code a stage runs (issue 21, item 1): the project modules its module reaches by
import, the versions of the libraries those import, the recording contract; ``run --explain`` says why."""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl

from resotherm.runner import cache as cache_mod
from resotherm.runner.cache import SUBPACKAGES, contract_hash, explain_change, function_components, module_closure, reader_components
from resotherm.stages.registry import registry

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "samples" / "steady-2pt.mcap"


def test_a_stage_key_sees_the_physics_helpers_it_imports_and_the_libraries_versions():
    specs = registry()
    parts = function_components(specs["trapped_mass"].function)
    assert {"resotherm.stages.trapped_mass", "resotherm.stages.physics.gas", "resotherm.stages.physics.resonance",
            "resotherm.stages.registry", "resotherm.stages"} <= set(parts["modules"])
    for lib in ("numpy", "polars"):
        assert parts["libraries"][lib] == md.version(lib)
    # scipy through a helper that imports it inside a function (physics.thermal's uniform_filter1d): the Bessel
    # zeros trapped_mass takes from physics.resonance are literals, so its key holds no scipy
    thermal = function_components(specs["thermal_model"].function)
    assert "resotherm.stages.physics.thermal" in thermal["modules"] and thermal["libraries"]["scipy"] == md.version("scipy")
    assert "scipy" not in parts["libraries"]
    assert parts["contract"] == contract_hash()
    for spec in specs.values():  # a stage reaches neither the runner, nor the simulator, nor the CLI
        reached = function_components(spec.function)["modules"]
        # every module reached is the project's, by its installed name (but a test's toy stage module itself)
        assert all(m.split(".")[0] == "resotherm" or m == spec.function.__module__ for m in reached), (spec.name, reached)
        assert not [m for m in reached if m.split(".")[1:2] in (["runner"], ["recordings"], ["cli"], ["progress"])], \
            spec.name
        assert spec.function.__module__ in reached
    assert "rerun-sdk" in function_components(specs["traces"].function)["libraries"]
    reader = reader_components()
    assert {"resotherm.ingest.recording", "resotherm.ingest.scan", "resotherm.ingest.contract"} <= set(reader["modules"])
    assert {"mcap", "numpy"} <= set(reader["libraries"])


def test_the_walk_finds_every_project_module_by_its_installed_name():
    """resotherm.stages.physics.gas and every other module of the repository's package folders (and resotherm's
    own) resolve to their source file, wherever the install maps the folders from."""
    for folder, package in [("resotherm", "resotherm"), *((n, f"resotherm.{n}") for n in SUBPACKAGES)]:
        for path in (ROOT / folder).rglob("*.py"):
            if "__pycache__" in path.parts or "samples" in path.parts:
                continue
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join([package, *(parts[:-1] if parts[-1] == "__init__" else parts)])
            found = cache_mod._module_file(name)
            assert found is not None and Path(found).resolve() == path.resolve(), (name, found)
    assert cache_mod._module_file("stages.physics.gas") is None  # the folder's own name is no module of ours


def test_the_walk_is_cheap_and_done_once_per_process():
    module_closure.cache_clear()
    import time

    t0 = time.perf_counter()
    for spec in registry().values():
        function_components(spec.function)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for spec in registry().values():
        function_components(spec.function)
    again = time.perf_counter() - t0
    assert again < 0.01 and again < first


def test_the_contract_files_are_part_of_the_key(tmp_path, monkeypatch):
    (tmp_path / "ingest" / "contract").mkdir(parents=True)
    (tmp_path / "ingest" / "contract" / "testcell.dbc").write_text("VERSION \"1\"\n")
    import resotherm.ingest.contract as contract

    monkeypatch.setattr(contract, "contract_dir", lambda: tmp_path / "ingest" / "contract")
    contract_hash.cache_clear()
    try:
        first = contract_hash()
        # the contract's folder alone: the ingest code beside it is in the module walk, not in the contract's part
        (tmp_path / "ingest" / "recording.py").write_text("x = 1\n")
        contract_hash.cache_clear()
        assert contract_hash() == first
        (tmp_path / "ingest" / "contract" / "testcell.dbc").write_text("VERSION \"2\"\n")
        contract_hash.cache_clear()
        assert contract_hash() != first
    finally:
        contract_hash.cache_clear()


def test_explain_names_the_component_that_changed():
    old = {"modules": {"resotherm.stages.physics.gas": "a", "resotherm.stages.pegging": "b"}, "libraries": {"numpy": "1.26.4"},
           "contract": "c", "params": {"k": 1.0}}
    new = {"modules": {"resotherm.stages.physics.gas": "x", "resotherm.stages.pegging": "b"}, "libraries": {"numpy": "2.0.0"},
           "contract": "d", "params": {"k": 2.0}}
    why = explain_change(old, new)
    assert "module resotherm.stages.physics.gas changed" in why
    assert "library numpy 1.26.4 -> 2.0.0" in why
    assert "contract changed" in why and "params changed: k" in why
    assert "resotherm.stages.pegging" not in why


def _copy_of_the_package(dest: Path) -> Path:
    """The project's package as installed (``resotherm/stages/...``) and pipeline.yaml in ``dest`` (the samples stay
    behind: the recording is given)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "samples", "simulator")
    shutil.copytree(ROOT / "resotherm", dest / "resotherm", ignore=shutil.ignore_patterns("__pycache__", *SUBPACKAGES))
    for name in SUBPACKAGES:
        shutil.copytree(ROOT / name, dest / "resotherm" / name, ignore=ignore)
    shutil.copy(ROOT / "pipeline.yaml", dest / "pipeline.yaml")
    return dest


def _run(pkg: Path, out: Path, cache: Path) -> tuple[subprocess.CompletedProcess, dict[str, str]]:
    env = {**os.environ, "PYTHONPATH": str(pkg), "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, "-m", "resotherm.cli", "run", str(SAMPLE), "--out", str(out), "--cache",
                           str(cache), "--explain", "--rrd", "none"], capture_output=True, text=True, cwd=pkg, env=env)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    prefix = f"explain {SAMPLE}: "
    lines = [line[len(prefix):] for line in proc.stdout.splitlines() if line.startswith(prefix)]
    return proc, dict(line.split(": ", 1) for line in lines)


def test_an_edited_physics_helper_reruns_the_stages_that_use_it_and_nothing_else(tmp_path):
    pkg = _copy_of_the_package(tmp_path / "pkg")
    out, cache = tmp_path / "out", tmp_path / "cache"
    first, why = _run(pkg, out, cache)
    # the copy is what runs (not the editable install's sources)
    assert json.loads((out / "steady-2pt" / "manifest.json").read_text())["status"] == "ok"
    assert all(v.startswith("ran: no cache entry") for k, v in why.items() if k != "recording"), why
    before = pl.read_parquet(out / "steady-2pt" / "cycles.parquet")["mass_raw_kg"].median()

    again, why = _run(pkg, out, cache)  # nothing changed: the whole previous result stands
    assert "cached" in again.stdout and "1 cached" in again.stdout, again.stdout
    assert why["all stages"].startswith("the previous result of this very file stands")

    gas = pkg / "resotherm" / "stages" / "physics" / "gas.py"  # the edit: gamma_from_lambda by a factor 1.05
    original = "    return gamma_mixture(T_K, burned_fraction_from_lambda(lambda_))"
    assert original in gas.read_text()
    gas.write_text(gas.read_text().replace(original, original.replace("return ", "return 1.05 * ")))
    edited, why = _run(pkg, out, cache)
    assert "ran: key changed: module resotherm.stages.physics.gas changed" in why["trapped_mass"], why
    users = {n for n, spec in registry().items() if "resotherm.stages.physics.gas" in function_components(spec.function)["modules"]}
    for name, line in why.items():
        if name in ("recording",):
            assert "code of stage trapped_mass" in line
            continue
        if name in users:
            assert line.startswith("ran: key changed: module resotherm.stages.physics.gas changed"), (name, line)
        elif line.startswith("ran"):  # downstream of an edited stage: its input changed
            assert "input " in line and "changed" in line, (name, line)
    assert why["cycle_metrics"] == "from the cache" or "cycle_metrics" in users
    after = pl.read_parquet(out / "steady-2pt" / "cycles.parquet")["mass_raw_kg"].median()
    assert after != before  # the edit is in the results, as --no-cache would give

    fresh, why = _run(pkg, tmp_path / "out2", cache)  # change nothing: every stage from the cache
    assert why.pop("recording").startswith("no previous good result of this very file")
    assert why and all(v == "from the cache" for v in why.values()), why
    assert "0 stages run, " in fresh.stdout
