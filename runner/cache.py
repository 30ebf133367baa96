"""A content-addressed cache of stage outputs, safe to share between runs.

An entry lives in ``<root>/<key[:2]>/<key>/``: one file per output (polars tables as
Parquet, a cycle stage's spilled table as its Arrow IPC file, memory-mapped when read back,
dicts of tables as a folder of Parquet files, everything else as JSON) and an
``entry.json`` that lists them. It is written in a temporary folder beside it and renamed
into place, so a reader sees a whole entry or none, whatever is killed when; two runs that
compute the same entry keep the first. The key is a hash of the stage's name and version, the
source of every project module its function reaches by import (:func:`module_closure`), the
versions of the libraries those import, the recording contract's files, its parameters and its
inputs' keys (see ``resotherm.runner.execute``). Clear it by deleting
the folder (``resotherm run --cache DIR``; default ``$RESOTHERM_CACHE`` or ``~/.cache/resotherm``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import polars as pl

from resotherm.stages.registry import FileOutput

from .spill import ArrowFile, StoredFile, TableParts, read_parts

ENTRY = "entry.json"


def default_root() -> Path:
    env = os.environ.get("RESOTHERM_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "resotherm"


def make_key(*parts: Any) -> str:
    """sha256 of the parts' canonical JSON."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str, separators=(",", ":")).encode()).hexdigest()


class Cache:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def _dir(self, key: str) -> Path:
        return self.root / key[:2] / key

    def has(self, key: str) -> bool:
        return (self._dir(key) / ENTRY).is_file()

    def get(self, key: str) -> dict[str, Any] | None:
        """The outputs stored under ``key``, or None (a damaged entry counts as absent and is removed)."""
        folder = self._dir(key)
        try:
            text = (folder / ENTRY).read_text()
        except FileNotFoundError:  # no entry
            self.misses += 1
            return None
        except OSError:
            text = ""
        try:  # from here anything missing or unreadable is a damaged entry: removed, so that it is stored again
            entry = json.loads(text)
            out = {}
            for name, kind in entry["outputs"].items():
                if kind == "table":
                    out[name] = pl.read_parquet(folder / f"{name}.parquet")
                elif kind == "arrow":
                    out[name] = ArrowFile(folder / f"{name}.arrow")
                    out[name].check()  # reads the footer: a damaged file is a miss here, not a failure later
                elif kind == "bytes":
                    out[name] = (folder / f"{name}.bin").read_bytes()
                elif kind == "file":
                    if not (folder / f"{name}.bin").is_file():
                        raise ValueError(f"{name}.bin is missing")  # damaged: removed below
                    out[name] = StoredFile(folder / f"{name}.bin")
                elif kind == "parts":
                    files = sorted((folder / name).glob("*.parquet"))
                    if len(files) != entry["parts"][name]:
                        raise ValueError(f"{name}: {len(files)} parts of {entry['parts'][name]}")
                    out[name] = read_parts(files)
                elif kind == "tables":
                    sub = folder / name
                    out[name] = {p.stem: pl.read_parquet(p) for p in sorted(sub.glob("*.parquet"))}
                else:
                    out[name] = json.loads((folder / f"{name}.json").read_text())
        except (OSError, ValueError, KeyError, pl.exceptions.PolarsError):
            shutil.rmtree(folder, ignore_errors=True)
            self.misses += 1
            return None
        self.hits += 1
        return out

    def put(self, key: str, outputs: dict[str, Any]) -> None:
        folder = self._dir(key)
        if folder.exists():
            return
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key[:12]}.", suffix=".partial", dir=folder.parent))
        try:
            kinds, parts = {}, {}
            for name, value in outputs.items():
                if isinstance(value, ArrowFile):  # a spilled cycle table: copied, never read into memory
                    shutil.copyfile(value.path, tmp / f"{name}.arrow")
                    kinds[name] = "arrow"
                elif isinstance(value, pl.DataFrame):
                    value.write_parquet(tmp / f"{name}.parquet")
                    kinds[name] = "table"
                elif isinstance(value, bytes):
                    (tmp / f"{name}.bin").write_bytes(value)
                    kinds[name] = "bytes"
                elif isinstance(value, TableParts):  # a rows stage's table, chunk by chunk
                    (tmp / name).mkdir()
                    for part in value.files():
                        shutil.copyfile(part, tmp / name / part.name)
                    kinds[name] = "parts"
                    parts[name] = value.count
                elif isinstance(value, FileOutput):  # built once, into the cache; the output copies it
                    value.write(tmp / f"{name}.bin")
                    kinds[name] = "file"
                elif isinstance(value, dict) and value and all(isinstance(v, pl.DataFrame) for v in value.values()):
                    (tmp / name).mkdir()
                    for sub, table in value.items():
                        table.write_parquet(tmp / name / f"{sub}.parquet")
                    kinds[name] = "tables"
                else:
                    (tmp / f"{name}.json").write_text(json.dumps(value, default=_json))
                    kinds[name] = "json"
            (tmp / ENTRY).write_text(json.dumps({"outputs": kinds, "parts": parts}))
            for path in tmp.rglob("*"):
                if path.is_file():
                    with open(path, "rb") as f:
                        os.fsync(f.fileno())
            try:
                os.rename(tmp, folder)
            except OSError:  # another run stored the same entry first
                shutil.rmtree(tmp, ignore_errors=True)
            for name, value in outputs.items():
                if isinstance(value, FileOutput):
                    value.write_done(folder / f"{name}.bin")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def _json(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot store {type(o).__name__} in the cache")


# ---------------------------------------------------------------------------------------------------- what a key sees
# A stage's results depend on more than its own module: the physics helpers it imports (and what they import), the
# libraries that compute (numpy, scipy, polars, ...) and, for what reads the recording, the recording contract. The
# walk below follows the imports of a module through the project's packages, by their source (a regular expression
# over the text; only the packages' parents are imported, to find their folders), and hashes each file reached; it
# runs once per module and process, so a cached rerun pays a few milliseconds for it.

PROJECT = "resotherm"  # every project module is resotherm or below it (resotherm.stages.physics.gas, ...)
# its subpackages, each in a folder of its own (pyproject's package-dir: the repository's stages/ is resotherm.stages;
# tests/test_architecture.py holds the two to one another)
SUBPACKAGES = ("stages", "ingest", "reports", "recordings", "runner")
# imports that are not computing libraries: they do not change a stage's numbers
_NOT_COMPUTING = frozenset({"typing_extensions"})


@functools.cache
def _package_dir(package: str) -> Path | None:
    """The folder of project package ``package`` (``resotherm`` or ``resotherm.<subpackage>``) where it is imported
    from, installed or editable; found by the import system (its parent is imported, not the package itself)."""
    import importlib.util

    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


@functools.cache
def _source_hash(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


@functools.cache
def _module_file(name: str) -> str | None:
    """The source file of project module ``name`` (a package's ``__init__.py``), or None when there is none."""
    parts = name.split(".")
    if parts[0] == PROJECT:
        depth = 2 if len(parts) > 1 and parts[1] in SUBPACKAGES else 1  # resotherm.stages.physics: in stages' folder
        folder = _package_dir(".".join(parts[:depth]))
        if folder is None:
            return None
        base = folder.joinpath(*parts[depth:])
        for candidate in ((base.with_suffix(".py"),) if parts[depth:] else ()) + (base / "__init__.py",):
            if candidate.is_file():
                return str(candidate)
        return None
    # a stage defined elsewhere (a test's toy stages): its own file
    path = getattr(sys.modules.get(name), "__file__", None)
    if path and path.endswith(".py") and os.path.isfile(path):
        return path
    return None


def _is_project(name: str) -> bool:
    return name.split(".")[0] == PROJECT


# top-level module -> distribution where the names differ (others are looked up by their own name first)
_DISTRIBUTION_OF = {"google": "protobuf", "yaml": "PyYAML", "rerun": "rerun-sdk", "sklearn": "scikit-learn"}


@functools.cache
def _distributions() -> dict[str, tuple[str, ...]]:
    import importlib.metadata as md

    return {k: tuple(v) for k, v in md.packages_distributions().items()}


@functools.cache
def library_version(top: str) -> str | None:
    """``dist==version`` of the distribution that provides top-level module ``top`` (None: stdlib or unknown)."""
    import importlib.metadata as md

    if top in sys.stdlib_module_names or top in _NOT_COMPUTING or top == PROJECT:
        return None
    first = _DISTRIBUTION_OF.get(top, top)
    try:
        return f"{first}=={md.version(first)}"
    except md.PackageNotFoundError:
        pass
    if top not in sys.modules:  # not a module anything imported (a word of a docstring that looked like an import)
        return None
    for dist in _distributions().get(top, ()):  # the slow, complete look-up: only when the name did not match
        try:
            return f"{dist}=={md.version(dist)}"
        except md.PackageNotFoundError:
            continue
    return None


# ``import a.b, c as d`` and ``from .a import (b, c)``, at any indentation (imports inside functions count); a
# match inside a docstring only adds a module that exists anyway or a name that is no library: harmless. A regular
# expression and not ``ast``: parsing every module reached took a second, this a few milliseconds.
_IMPORT = re.compile(r"^[ \t]*(?:from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]*)|import[ \t]+([^\n#;]+))",
                     re.MULTILINE)


@functools.cache
def _imports_of(name: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(project modules, top-level outside modules) that module ``name``'s source imports, anywhere in it."""
    path = _module_file(name)
    if path is None:
        return (), ()
    with open(path, "rb") as f:
        text = f.read().decode("utf-8", "replace")
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    project, outside = set(), set()

    def add(target: str) -> None:
        parts = target.split(".")
        if not all(p.isidentifier() for p in parts):
            return
        if parts[0] != PROJECT:
            outside.add(parts[0])
            return
        for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__.py and a/b/__init__.py first
            if _module_file(".".join(parts[:i])) is not None:
                project.add(".".join(parts[:i]))

    for match in _IMPORT.finditer(text):
        source, names, plain = match.groups()
        if plain is not None:
            for item in plain.split(","):
                add(item.split(" as ")[0].strip())
            continue
        level = len(source) - len(source.lstrip("."))
        module = source[level:]
        if level:
            base = package.split(".") if package else []
            base = base[: len(base) - (level - 1)] if level > 1 else base
            module = ".".join(base + ([module] if module else []))
        if not module:
            continue
        add(module)
        if _is_project(module):
            for item in names.strip("()").replace("\\", " ").split(","):
                alias = item.split(" as ")[0].strip()
                if alias and _module_file(f"{module}.{alias}") is not None:  # ``from resotherm.stages.physics import gas``
                    add(f"{module}.{alias}")
    project.discard(name)
    return tuple(sorted(project)), tuple(sorted(outside))


@functools.cache
def module_closure(name: str) -> tuple[dict[str, str], dict[str, str]]:
    """({project module: source hash}, {distribution: version}) of everything module ``name`` reaches by import,
    itself included (once per process)."""
    seen: dict[str, str] = {}
    libraries: dict[str, str] = {}
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(mod)
        if path is None:
            continue
        seen[mod] = _source_hash(path)
        project, outside = _imports_of(mod)
        todo += [m for m in project if m not in seen]
        for top in outside:
            version = library_version(top)
            if version is not None:
                dist, _, ver = version.partition("==")
                libraries[dist] = ver
    return dict(sorted(seen.items())), dict(sorted(libraries.items()))


@functools.cache
def contract_hash() -> str:
    """The recording contract's files (``ingest/contract/*``): the DBC, the schemas, the descriptors."""
    from resotherm.ingest.contract import contract_dir

    folder = contract_dir()
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(folder)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def function_components(function: Any) -> dict[str, Any]:
    """What a stage function's results depend on besides its parameters and inputs: ``modules`` (every project
    module its module reaches, by source hash), ``libraries`` (the versions of the libraries they import) and
    ``contract``."""
    modules, libraries = module_closure(function.__module__)
    return {"modules": modules, "libraries": libraries, "contract": contract_hash()}


def reader_components() -> dict[str, Any]:
    """The same for reading a recording (``resotherm.ingest.recording`` and what it reaches)."""
    modules, libraries = module_closure("resotherm.ingest.recording")
    return {"modules": modules, "libraries": libraries, "contract": contract_hash()}


def code_key(components: dict[str, Any]) -> str:
    return make_key("code", components)[:16]


def explain_change(old: dict[str, Any] | None, new: dict[str, Any]) -> str:
    """Why a key made of ``new`` components differs from one made of ``old``: the components that changed, named
    (``module resotherm.stages.physics.gas changed``, ``library numpy 1.26.4 -> 2.0.0``, ``params``, ``inputs``...)."""
    if not old:
        return "no previous key to compare with"
    why = []
    for part in sorted(set(old) | set(new)):
        a, b = old.get(part), new.get(part)
        if a == b:
            continue
        if part in ("modules", "libraries") and isinstance(a, dict) and isinstance(b, dict):
            what = "module" if part == "modules" else "library"
            for k in sorted(set(a) | set(b)):
                if k not in a:
                    why.append(f"{what} {k} added" if part == "modules" else f"library {k} {b[k]} added")
                elif k not in b:
                    why.append(f"{what} {k} no longer imported")
                elif a[k] != b[k]:
                    why.append(f"module {k} changed" if part == "modules" else f"library {k} {a[k]} -> {b[k]}")
        elif part == "inputs" and isinstance(a, dict) and isinstance(b, dict):
            changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            why.append("inputs changed: " + ", ".join(changed))
        elif part == "stage":
            why.append(f"stage function:version {a} -> {b}")
        elif part == "params" and isinstance(a, dict) and isinstance(b, dict):
            changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            why.append("params changed: " + ", ".join(changed))
        else:
            why.append(f"{part} changed")
    return "; ".join(why) or "unchanged components"
