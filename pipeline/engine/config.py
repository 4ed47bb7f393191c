"""The declarative pipeline: ``configs/pipeline.yaml`` checked against a schema, and the
stage graph built from it (unique outputs, known artifacts, no cycles)."""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from graphlib import CycleError, TopologicalSorter
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.common.errors import ConfigError

PROJECT_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = PROJECT_ROOT / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "pipeline.yaml"
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # yaml.safe_load on libyaml: 7x less CPU

SESSION_PREFIX = "session:"
RUN_PREFIX = "run:"


class _StageDecl(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    module: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_.]*$")
    inputs: list[str] = []
    outputs: list[str] = Field(min_length=1)
    params: dict[str, Any] = {}
    description: str = ""
    verdicts: list[str] = []
    final: bool = False
    alone: bool = False
    """Run with no other stage beside it (a stage whose peak memory leaves no room for another)."""


class _PipelineDecl(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    version: int
    artifacts: dict[str, str]
    stages: dict[str, _StageDecl]


@dataclass(frozen=True)
class InputRef:
    """One declared input: an artifact, a session path or an engine file (``run:``)."""

    kind: str           # "artifact" | "session" | "run"
    name: str           # artifact name, session-relative path, or run file
    optional: bool

    @property
    def key(self) -> str:
        return {"artifact": self.name, "session": f"{SESSION_PREFIX}{self.name}",
                "run": f"{RUN_PREFIX}{self.name}"}[self.kind]


@dataclass(frozen=True)
class StageDef:
    name: str
    module: str
    inputs: tuple[InputRef, ...]
    outputs: tuple[str, ...]
    params: dict[str, Any]
    verdicts: tuple[str, ...] = ()
    final: bool = False
    preset_keys: tuple[str, ...] = ()      # parameters whose value comes from a preset
    preset_file: str = ""                  # that preset, for messages
    alone: bool = False                    # no other stage runs beside it (its memory)


@dataclass(frozen=True)
class PipelineDef:
    """The checked pipeline.

    Attributes
    ----------
    artifacts : dict str → str
        Artifact name → path under ``out/`` (a trailing ``/`` marks a folder).
    stages : dict str → StageDef
        In topological (execution) order.
    """

    artifacts: dict[str, str]
    stages: dict[str, StageDef]
    source: Path

    def producer(self, artifact: str) -> str:
        for s in self.stages.values():
            if artifact in s.outputs:
                return s.name
        raise KeyError(artifact)

    def upstream(self, stage: str) -> list[str]:
        """Stages that ``stage`` depends on, transitively, in execution order."""
        need: set[str] = set()
        todo = [stage]
        while todo:
            s = self.stages[todo.pop()]
            for ref in s.inputs:
                if ref.kind == "artifact":
                    p = self.producer(ref.name)
                    if p not in need:
                        need.add(p)
                        todo.append(p)
        return [n for n in self.stages if n in need]

    def downstream(self, stage: str) -> list[str]:
        return [n for n in self.stages if stage in self.upstream(n)]

    def is_dir(self, artifact: str) -> bool:
        return self.artifacts[artifact].endswith("/")

    @property
    def final_stage(self) -> str | None:
        """The stage declared ``final: true`` (runs last, also after a failure), if any."""
        return next((n for n, s in self.stages.items() if s.final), None)

    @property
    def verdict_names(self) -> list[str]:
        """Every QA verdict some stage declares (``verdicts:``), in stage order."""
        return [v for s in self.stages.values() for v in s.verdicts]


def _parse_input(text: str, where: str) -> InputRef:
    optional = text.endswith("?")
    body = text[:-1] if optional else text
    if body.startswith(SESSION_PREFIX):
        rel = body[len(SESSION_PREFIX):]
        if not rel or rel.startswith("/") or ".." in Path(rel).parts:
            raise ConfigError(where, f"bad session input {text!r}")
        return InputRef("session", rel, optional)
    if body.startswith(RUN_PREFIX):
        return InputRef("run", body[len(RUN_PREFIX):], True)
    return InputRef("artifact", body, optional)


def load_pipeline(path: Path | None = None, overrides: dict[str, Any] | None = None) -> PipelineDef:
    """Read, check and order the pipeline declaration.

    Parameters
    ----------
    path : Path, optional
        The YAML (default ``configs/pipeline.yaml``).
    overrides : dict stage → {param: value}, optional
        Parameter values from a preset, applied over the YAML's.

    Raises
    ------
    ConfigError
        Schema violation, duplicate output, unknown artifact or stage, or a cycle
        (naming the offending stages).
    """
    path = path or DEFAULT_CONFIG
    rel = path.name if path.parent == CONFIG_DIR else str(path)
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_SAFE_LOADER)
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(rel, f"cannot read pipeline declaration ({exc.__class__.__name__})") from None
    try:
        decl = _PipelineDecl.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ConfigError(f"{rel}: {'.'.join(map(str, err['loc']))}", err["msg"]) from None
    producers: dict[str, str] = {}
    stages: dict[str, StageDef] = {}
    for name, s in decl.stages.items():
        for out in s.outputs:
            if out not in decl.artifacts:
                raise ConfigError(f"{rel}: stages.{name}.outputs", f"unknown artifact {out!r}")
            if out in producers:
                raise ConfigError(f"{rel}: stages.{name}.outputs",
                                  f"artifact {out!r} is also written by stage {producers[out]!r}")
            producers[out] = name
        params = dict(s.params)
        mine = (overrides or {}).get(name, {})
        params.update(mine)
        inputs = tuple(_parse_input(i, f"{rel}: stages.{name}.inputs") for i in s.inputs)
        stages[name] = StageDef(name, s.module, inputs, tuple(s.outputs), params, tuple(s.verdicts), s.final,
                                tuple(mine), str((overrides or {}).get(PRESET_FILE_KEY, "")), s.alone)
    finals = [n for n, sd in stages.items() if sd.final]
    if len(finals) > 1:
        raise ConfigError(f"{rel}: stages", f"more than one final stage: {', '.join(finals)}")
    seen: dict[str, str] = {}
    for name, sd in stages.items():
        for v in sd.verdicts:
            if v in seen:
                raise ConfigError(f"{rel}: stages.{name}.verdicts",
                                  f"verdict {v!r} is also issued by stage {seen[v]!r}")
            seen[v] = name
    for name in (overrides or {}):
        if name not in stages and name != PRESET_FILE_KEY:
            raise ConfigError(f"{(overrides or {}).get(PRESET_FILE_KEY, 'preset')}: {name}",
                              f"unknown stage (stages: {', '.join(stages)})")
    graph: dict[str, set[str]] = {}
    for name, sd in stages.items():
        deps = set()
        for ref in sd.inputs:
            if ref.kind != "artifact":
                continue
            if ref.name not in decl.artifacts:
                raise ConfigError(f"{rel}: stages.{name}.inputs", f"unknown artifact {ref.name!r}")
            if ref.name not in producers:
                raise ConfigError(f"{rel}: stages.{name}.inputs", f"no stage writes artifact {ref.name!r}")
            deps.add(producers[ref.name])
        graph[name] = deps
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as exc:
        cyc = exc.args[1] if len(exc.args) > 1 else []
        raise ConfigError(rel, f"cycle between stages {' -> '.join(map(str, cyc))}") from None
    return PipelineDef(dict(decl.artifacts), {n: stages[n] for n in order}, path)


PRESET_FILE_KEY = "__file__"      # in load_preset's result: the preset file, for messages


def preset_names() -> list[str]:
    """The presets shipped in ``configs/presets/``."""
    return sorted(p.stem for p in (CONFIG_DIR / "presets").glob("*.yaml"))


def load_preset(name: str | None) -> dict[str, Any]:
    """Parameter overrides from ``configs/presets/<name>.yaml`` ({stage: {param: value}}, plus
    the file's name under :data:`PRESET_FILE_KEY`)."""
    if not name:
        return {}
    rel = f"configs/presets/{name}.yaml"
    p = CONFIG_DIR / "presets" / f"{name}.yaml"
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or not p.is_file():
        raise ConfigError(f"--preset {name}", f"no preset file {rel} (presets: {', '.join(preset_names()) or 'none'})")
    try:
        data = yaml.load(p.read_text(encoding="utf-8"), Loader=_SAFE_LOADER) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(rel, f"cannot read the preset ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ConfigError(rel, "must map stage names to parameter mappings")
    return {**data, PRESET_FILE_KEY: rel}


def stage_module(s: StageDef) -> Any:
    """Import a stage's module; it must export ``run`` and ``Params``."""
    try:
        mod = importlib.import_module(s.module)
    except ModuleNotFoundError as exc:
        if exc.name and s.module.startswith(exc.name):
            raise ConfigError(f"pipeline.yaml: stages.{s.name}.module", f"no module {s.module!r}") from None
        raise
    if not callable(getattr(mod, "run", None)) or not isinstance(getattr(mod, "Params", None), type):
        raise ConfigError(f"pipeline.yaml: stages.{s.name}.module", f"{s.module} must export run() and Params")
    return mod


def stage_params(s: StageDef, mod: Any) -> BaseModel:
    try:
        return mod.Params(**s.params)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = '.'.join(map(str, err['loc']))
        if err["loc"] and err["loc"][0] in s.preset_keys:
            raise ConfigError(f"{s.preset_file}: {s.name}.{key}", err["msg"]) from None
        raise ConfigError(f"pipeline.yaml: stages.{s.name}.params.{key}", err["msg"]) from None


def preflight(pipe: PipelineDef, session: Any, stages: list[str] | None = None) -> None:
    """Each stage's own check of the session before anything runs: a stage module may define
    ``preflight(session, params)``, raising the error its ``run`` would raise later (a DEM grid
    too large for ``build_dem``); ``python -m pipeline validate`` calls every one (``stages``:
    only these), so that a session it passes is not refused later for what could be seen up front."""
    for name, s in pipe.stages.items():
        if stages is not None and name not in stages:
            continue
        mod = stage_module(s)
        check = getattr(mod, "preflight", None)
        if callable(check):
            check(session, stage_params(s, mod))


@dataclass(frozen=True)
class ParamValue:
    """One resolved stage parameter and where its value comes from."""

    value: Any
    source: str          # "preset" | "pipeline.yaml" (the declaration) | "default" (the stage's code)


def effective_params(path: Path | None = None, preset: str | None = None) -> dict[str, dict[str, ParamValue]]:
    """Every stage's parameter values as a run would use them, each with its source.

    Parameters
    ----------
    path : Path, optional
        The pipeline declaration (default ``configs/pipeline.yaml``).
    preset : str, optional
        A preset name (``configs/presets/<name>.yaml``).

    Raises
    ------
    ConfigError
        Unknown preset, stage or parameter, or a value of the wrong type.
    """
    overrides = load_preset(preset)
    declared = load_pipeline(path)
    pipe = load_pipeline(path, overrides)
    out: dict[str, dict[str, ParamValue]] = {}
    for name, s in pipe.stages.items():
        values = stage_params(s, stage_module(s)).model_dump(mode="json")
        mine, yaml_params = s.preset_keys, declared.stages[name].params
        out[name] = {k: ParamValue(v, "preset" if k in mine else "pipeline.yaml" if k in yaml_params else "default")
                     for k, v in values.items()}
    return out
