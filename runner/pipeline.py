"""``pipeline.yaml``: loading with a safe loader, validation with file:line:column for every error.

The file names each stage, the registered function it uses, its inputs (a recording
channel ``recording.<name>`` or another stage's output ``<stage>.<output>``) and its
parameters, and which outputs become files::

    version: 1
    stages:
      cycle_metrics:
        function: cycle_metrics
        inputs: {batch: recording.pressure, engine: recording.engine}
        params: {smoothing_deg: 1.0}
    outputs:
      cycle_metrics.parquet: pegging.cycles

Validation reports every error at once: YAML syntax and tags, unknown keys, unknown
functions, missing or unknown inputs, parameters unknown or out of range (each stage's
pydantic model), duplicated stages or output files, cycles; unused outputs are warnings.
"""

from __future__ import annotations

import graphlib
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from resotherm.stages.registry import StageSpec, registry

RECORDING_INPUTS = {
    "pressure": "pressure batches, streamed (cycle stages only)",
    "can": "decoded CAN tables, one per DBC message",
    "automation": "steady windows of /automation/point",
    "engine": "the engine metadata as EngineGeometry",
    "metadata": "all metadata records",
    "info": "recording facts: first_log_time_ns, file hash, quality",
}
TOP_KEYS = {"version", "stages", "outputs"}
STAGE_KEYS = {"function", "inputs", "params"}
OUTPUT_SUFFIXES = (".parquet", ".csv", ".json", ".rrd", ".html", ".mf4")


@dataclass(frozen=True)
class Issue:
    file: str
    line: int
    column: int
    message: str
    severity: str = "error"

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}: {self.severity}: {self.message}"


@dataclass
class Stage:
    name: str
    spec: StageSpec
    inputs: dict[str, str]  # function argument -> "recording.x" or "stage.output"
    params: Any  # the validated parameter model
    line: int = 0

    def upstream(self) -> set[str]:
        return {ref.split(".", 1)[0] for ref in self.inputs.values() if not ref.startswith("recording.")}


@dataclass
class Pipeline:
    path: Path
    text_hash: str
    stages: dict[str, Stage]
    outputs: dict[str, str]  # file name -> "stage.output"
    order: list[str] = field(default_factory=list)
    warnings: list[Issue] = field(default_factory=list)

    def params_json(self) -> dict:
        return {name: s.params.model_dump(mode="json") for name, s in self.stages.items()}

    def with_overrides(self, overrides: dict[str, dict[str, Any]]) -> "Pipeline":
        """A copy with ``stage -> {param: value}`` applied and validated (raises PipelineError)."""
        issues, stages = [], dict(self.stages)
        for name, values in overrides.items():
            if name not in stages:
                issues.append(Issue("--set", 0, 0, f"no stage {name!r} in the pipeline (stages: {', '.join(stages)})"))
                continue
            st = stages[name]
            if not isinstance(values, dict):
                issues.append(Issue("--set", 0, 0, f"stage {name}: its parameters must be a mapping of name: value, "
                                                   f"not {type(values).__name__}"))
                continue
            try:
                params = st.spec.params(**{**st.params.model_dump(), **values})
            except ValidationError as exc:
                issues += [Issue("--set", 0, 0, f"{name}.{_loc(e)}: "
                                 + (f"unknown parameter (parameters: {', '.join(st.spec.params.model_fields)})"
                                    if e["type"] == "extra_forbidden" else e["msg"])) for e in exc.errors()]
                continue
            stages[name] = Stage(st.name, st.spec, st.inputs, params, st.line)
        if issues:
            raise PipelineError(issues)
        return Pipeline(self.path, self.text_hash, linked(stages, str(self.path)), self.outputs, self.order, self.warnings)


    def without_outputs(self, files: set[str]) -> "Pipeline":
        """A copy that writes none of ``files`` and runs only the stages the remaining outputs need."""
        outputs = {f: ref for f, ref in self.outputs.items() if f not in files}
        needed: set[str] = set()
        todo = [ref.split(".")[0] for ref in outputs.values()]
        while todo:
            name = todo.pop()
            if name in needed or name not in self.stages:
                continue
            needed.add(name)
            todo += [ref.split(".")[0] for ref in self.stages[name].inputs.values() if not ref.startswith("recording.")]
        stages = {n: st for n, st in self.stages.items() if n in needed}
        return Pipeline(self.path, self.text_hash, stages, outputs, [n for n in self.order if n in needed], self.warnings)


class PipelineError(Exception):
    def __init__(self, issues: list[Issue]):
        super().__init__("\n".join(str(i) for i in issues))
        self.issues = issues


def _loc(error: dict) -> str:
    return ".".join(str(p) for p in error.get("loc", ())) or "params"


def _mark(node) -> tuple[int, int]:
    return node.start_mark.line + 1, node.start_mark.column + 1


def _plain(node) -> Any:
    """The Python value of a YAML node (safe types only)."""
    return yaml.SafeLoader(yaml.serialize(node)).get_single_data() if node is not None else None


def _mapping(node, what: str, file: str, issues: list[Issue]) -> list[tuple[Any, Any]]:
    if not isinstance(node, yaml.MappingNode):
        line, col = _mark(node)
        issues.append(Issue(file, line, col, f"{what} must be a mapping"))
        return []
    seen: dict[str, int] = {}
    pairs = []
    for key, value in node.value:
        if not isinstance(key, yaml.ScalarNode):
            line, col = _mark(key)
            issues.append(Issue(file, line, col, f"{what}: keys must be plain names"))
            continue
        if key.value in seen:
            line, col = _mark(key)
            issues.append(Issue(file, line, col, f"{what}: {key.value!r} is given twice (first at line {seen[key.value]})"))
            continue
        seen[key.value] = _mark(key)[0]
        pairs.append((key, value))
    return pairs


def load(path: str | Path) -> Pipeline:
    """Load and validate; raises :class:`PipelineError` with every issue found."""
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise PipelineError([Issue(file, 0, 0, f"cannot read the pipeline: {exc.strerror or exc}")]) from None
    except UnicodeDecodeError:
        raise PipelineError([Issue(file, 0, 0, "the pipeline is not UTF-8 text")]) from None
    issues: list[Issue] = []
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if getattr(event, "anchor", None) is not None:  # an anchor or an alias: no YAML bombs
                line, col = event.start_mark.line + 1, event.start_mark.column + 1
                issues.append(Issue(file, line, col, "anchors and aliases are not allowed in a pipeline"))
        if issues:
            raise PipelineError(issues)
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        _reject_tags(root, file, issues)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (0, 0)
        raise PipelineError([Issue(file, line, col, f"YAML: {exc.problem or exc}")]) from None
    except yaml.YAMLError as exc:
        raise PipelineError([Issue(file, 0, 0, f"YAML: {exc}")]) from None
    if issues:
        raise PipelineError(issues)
    if root is None:
        raise PipelineError([Issue(file, 1, 1, "the pipeline is empty")])
    top = dict((k.value, (k, v)) for k, v in _mapping(root, "the pipeline", file, issues))
    for name, (k, _) in top.items():
        if name not in TOP_KEYS:
            issues.append(Issue(file, *_mark(k), f"unknown top-level key {name!r} (expected {', '.join(sorted(TOP_KEYS))})"))
    if "version" not in top:
        issues.append(Issue(file, 1, 1, "no 'version' (this runner reads version 1)"))
    elif _plain(top["version"][1]) != 1:
        issues.append(Issue(file, *_mark(top["version"][1]), f"version {_plain(top['version'][1])!r}: this runner reads version 1"))
    known = registry()
    stages: dict[str, Stage] = {}
    declared_inputs: dict[str, list[tuple[str, str, tuple[int, int]]]] = {}
    if "stages" not in top:
        issues.append(Issue(file, 1, 1, "no 'stages'"))
    else:
        for key, body in _mapping(top["stages"][1], "stages", file, issues):
            stage = _stage(key, body, known, file, issues, declared_inputs)
            if stage is not None:
                stages[stage.name] = stage
    # inputs refer to something that exists
    produced = {f"{n}.{o}" for n, s in stages.items() for o in s.spec.outputs}
    used: set[str] = set()
    for name, refs in declared_inputs.items():
        for arg, ref, (line, col) in refs:
            if ref.startswith("recording."):
                channel = ref.split(".", 1)[1]
                if channel not in RECORDING_INPUTS:
                    issues.append(Issue(file, line, col, f"stage {name}: input {arg}: unknown recording input {ref!r} "
                                                         f"(known: {', '.join('recording.' + c for c in RECORDING_INPUTS)})"))
                elif channel == "pressure" and stages.get(name) and stages[name].spec.kind != "cycle":
                    issues.append(Issue(file, line, col, f"stage {name}: only cycle stages can take recording.pressure"))
            elif ref not in produced:
                upstream = ref.split(".", 1)[0]
                hint = (f"stage {upstream!r} has outputs {', '.join(stages[upstream].spec.outputs)}" if upstream in stages
                        else f"no stage {upstream!r}")
                issues.append(Issue(file, line, col, f"stage {name}: input {arg}: {ref!r} is not produced ({hint})"))
            else:
                used.add(ref)
                upstream = stages[ref.split(".", 1)[0]]
                if stages.get(name) and stages[name].spec.kind == "rows" and upstream.spec.kind == "table":
                    issues.append(Issue(file, line, col, f"stage {name}: input {arg}: {ref!r} is a whole-recording table; "
                                                         "a rows stage reads recording inputs, cycle and rows stages only"))
    outputs: dict[str, str] = {}
    if "outputs" in top:
        for key, value in _mapping(top["outputs"][1], "outputs", file, issues):
            ref = _plain(value)
            line, col = _mark(value)
            if not key.value.endswith(OUTPUT_SUFFIXES):
                issues.append(Issue(file, *_mark(key), f"output file {key.value!r} must end in {', '.join(OUTPUT_SUFFIXES)}"))
            if "/" in key.value or "\\" in key.value or key.value.startswith("."):
                issues.append(Issue(file, *_mark(key), f"output file {key.value!r} must be a plain file name"))
            if not isinstance(ref, str) or ref not in produced:
                issues.append(Issue(file, line, col, f"output {key.value}: {ref!r} is not a stage output"))
                continue
            outputs[key.value] = ref
            used.add(ref)
    order: list[str] = []
    if not issues:
        graph = {name: st.upstream() for name, st in stages.items()}
        try:
            order = list(graphlib.TopologicalSorter(graph).static_order())
        except graphlib.CycleError as exc:
            cycle = exc.args[1]
            line = stages[cycle[0]].line
            issues.append(Issue(file, line, 1, f"the stages form a cycle: {' -> '.join(cycle)}"))
    if issues:
        raise PipelineError(issues)
    warnings = [Issue(file, stages[ref.split('.')[0]].line, 1, f"output {ref!r} is never used", "warning")
                for ref in sorted(produced - used)]
    return Pipeline(path, hashlib.sha256(text.encode()).hexdigest(), linked(stages, file), outputs, order, warnings)


def linked(stages: dict[str, Stage], file: str = "pipeline") -> dict[str, Stage]:
    """``stages`` with each ``params_from`` parameter set to the parameters of the stage that runs the named
    function. No such stage, or two of them, is an error at the linking stage's line (raises PipelineError): a
    parameter left at its default there would silently differ from what the other stage ran with."""
    by_function: dict[str, list[Stage]] = {}
    for st in stages.values():
        by_function.setdefault(st.spec.name, []).append(st)
    out, issues = dict(stages), []
    for name, st in stages.items():
        update = {}
        for param, fn in st.spec.params_from:
            found = by_function.get(fn, [])
            if len(found) != 1:
                which = "no stage runs it" if not found else f"stages {', '.join(s.name for s in found)} all run it"
                issues.append(Issue(file, st.line, 1, f"stage {name}: its parameter {param!r} is the parameters of the "
                                                      f"stage that runs function {fn!r}, and {which}"))
                continue
            update[param] = found[0].params
        if update:
            out[name] = Stage(st.name, st.spec, st.inputs, st.params.model_copy(update=update), st.line)
    if issues:
        raise PipelineError(issues)
    return out


PLAIN_TAGS = {f"tag:yaml.org,2002:{t}" for t in ("map", "seq", "str", "int", "float", "bool", "null")}


def _reject_tags(node, file: str, issues: list[Issue], depth: int = 0) -> None:
    """Only plain YAML: no explicit tags (``!!python/object`` and the like)."""
    if node is None:
        return
    if depth > 50:
        issues.append(Issue(file, *_mark(node), "the pipeline is nested too deeply"))
        return
    if node.tag not in PLAIN_TAGS:
        issues.append(Issue(file, *_mark(node), f"tag {node.tag!r} is not allowed (plain YAML only)"))
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            _reject_tags(k, file, issues, depth + 1)
            _reject_tags(v, file, issues, depth + 1)
    elif isinstance(node, yaml.SequenceNode):
        for v in node.value:
            _reject_tags(v, file, issues, depth + 1)


def _stage(key, body, known, file, issues, declared_inputs) -> Stage | None:
    name = key.value
    line = _mark(key)[0]
    if not name.isidentifier():
        issues.append(Issue(file, *_mark(key), f"stage name {name!r} must be an identifier"))
        return None
    fields = dict((k.value, (k, v)) for k, v in _mapping(body, f"stage {name}", file, issues))
    for f, (k, _) in fields.items():
        if f not in STAGE_KEYS:
            issues.append(Issue(file, *_mark(k), f"stage {name}: unknown key {f!r} (expected {', '.join(sorted(STAGE_KEYS))})"))
    if "function" not in fields:
        issues.append(Issue(file, *_mark(key), f"stage {name}: no 'function'"))
        return None
    fnode = fields["function"][1]
    fname = _plain(fnode)
    if not isinstance(fname, str) or fname not in known:
        issues.append(Issue(file, *_mark(fnode), f"stage {name}: unknown function {fname!r} "
                                                 f"(registered: {', '.join(sorted(known))})"))
        return None
    spec = known[fname]
    refs = []
    given = {}
    if "inputs" in fields:
        for k, v in _mapping(fields["inputs"][1], f"stage {name}: inputs", file, issues):
            ref = _plain(v)
            if k.value not in spec.inputs:
                issues.append(Issue(file, *_mark(k), f"stage {name}: {fname} has no input {k.value!r} "
                                                     f"(inputs: {', '.join(spec.inputs)})"))
                continue
            if not isinstance(ref, str) or "." not in ref:
                issues.append(Issue(file, *_mark(v), f"stage {name}: input {k.value}: {ref!r} must be "
                                                     "'recording.<channel>' or '<stage>.<output>'"))
                continue
            given[k.value] = ref
            refs.append((k.value, ref, _mark(v)))
    missing = [i for i in spec.inputs if i not in given]
    if missing:
        where = _mark(fields["inputs"][1]) if "inputs" in fields else _mark(key)
        issues.append(Issue(file, *where, f"stage {name}: missing input {', '.join(missing)} of {fname}"))
    declared_inputs[name] = refs
    raw_params = {}
    pnode = fields.get("params", (None, None))[1]
    marks = {}
    if pnode is not None:
        for k, v in _mapping(pnode, f"stage {name}: params", file, issues):
            raw_params[k.value] = _plain(v)
            marks[k.value] = _mark(v) if k.value in spec.params.model_fields else _mark(k)
    try:
        params = spec.params(**raw_params)
    except ValidationError as exc:
        for e in exc.errors():
            field_name = str(e["loc"][0]) if e.get("loc") else ""
            line_col = marks.get(field_name, _mark(pnode) if pnode is not None else _mark(key))
            msg = ("unknown parameter" if e["type"] == "extra_forbidden" else e["msg"])
            issues.append(Issue(file, *line_col, f"stage {name}: params.{_loc(e)}: {msg}"))
        return None
    return Stage(name, spec, given, params, line)


def parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """``stage.param=value`` overrides (values parsed as YAML scalars); ValueError on a bad form."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, sep, raw = item.partition("=")
        stage, dot, param = target.partition(".")
        if not sep or not dot or not stage or not param:
            raise ValueError(f"--set {item!r}: expected stage.param=value")
        out.setdefault(stage, {})[param] = yaml.safe_load(raw) if raw.strip() else raw
    return out


def describe(pipeline: Pipeline) -> str:
    lines = [f"{pipeline.path}: {len(pipeline.stages)} stages, {len(pipeline.outputs)} output files"]
    for name in pipeline.order:
        st = pipeline.stages[name]
        ins = ", ".join(f"{k}={v}" for k, v in st.inputs.items())
        lines.append(f"  {name} [{st.spec.kind}] = {st.spec.name}({ins}) {json.dumps(st.params.model_dump(mode='json'))}")
    for file, ref in pipeline.outputs.items():
        lines.append(f"  {file} <- {ref}")
    return "\n".join(lines)
