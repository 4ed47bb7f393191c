"""The stage contract.

A stage is a module in ``stages/`` exporting

* ``Params``: a frozen pydantic model of its parameters (values come from
  ``configs/pipeline.yaml`` and presets; the cache key hashes them), and
* ``run(ctx: StageContext) -> StageResult``: reads its declared inputs from
  ``ctx.inputs`` (artifact name → path), writes every declared output to
  ``ctx.outputs`` (artifact name → path inside a staging folder), and returns its
  figures. It never builds another stage's path by convention, reads only the session's input folders,
  and raises :class:`pipeline.common.errors.StageFailure` (or another ``SessionError``) when it
  cannot succeed on the session.

``python -m stages.<name> SESSION`` runs one stage alone through the engine
(:func:`pipeline.cli.stage_main`).
"""

from __future__ import annotations

import dataclasses
import logging
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model

from pipeline.session.manifest import Session

T = TypeVar("T")


class StageParams(BaseModel):
    """Base of every stage's ``Params``: frozen, unknown keys refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def dataclass_params(name: str, *classes: type, defaults: Mapping[str, Any] | None = None) -> type[StageParams]:
    """A :class:`StageParams` base whose fields are those of library settings dataclasses.

    A stage that hands its parameters to library code (``MatchParams``, ``DemParams``,
    ``DetectorParams``) derives its ``Params`` from this, so every setting keeps one
    definition, one type and one default (the dataclass's), and ``configs/pipeline.yaml``
    can still override each by name. Fields of the classes must not clash.

    Parameters
    ----------
    name : the model's name (for messages)
    classes : frozen stdlib dataclasses
    defaults : shipped values that differ from a dataclass's default, by field name
        (the stage says why in its docstring)

    Returns
    -------
    A pydantic model class; :func:`settings` builds the dataclass instances back from it.
    """
    fields: dict[str, Any] = {}
    over = dict(defaults or {})
    for cls in classes:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in fields:
                raise TypeError(f"{name}: field {f.name!r} is in more than one settings class")
            if f.name in over:
                default: Any = over.pop(f.name)
            elif f.default is not dataclasses.MISSING:
                default = f.default
            else:
                default = Field(default_factory=f.default_factory)  # type: ignore[arg-type]
            fields[f.name] = (hints[f.name], default)
    if over:
        raise TypeError(f"{name}: defaults for unknown fields {sorted(over)}")
    return create_model(name, __base__=StageParams, **fields)


def settings(cls: type[T], params: BaseModel) -> T:
    """The dataclass ``cls`` filled from the same-named fields of stage parameters."""
    return cls(**{f.name: getattr(params, f.name) for f in dataclasses.fields(cls)})  # type: ignore[arg-type]


@dataclass(frozen=True)
class StageContext:
    """What a stage gets.

    Attributes
    ----------
    name : str
        The stage's name in ``configs/pipeline.yaml``.
    session : Session
        The validated session (manifest + root; image paths via ``session.path(rel)``).
    inputs : mapping str → Path
        Declared input artifacts (final locations, read-only). Optional inputs that do
        not exist are absent.
    outputs : mapping str → Path
        Declared output artifacts, in the staging folder: write each one (a file, or a
        directory for artifacts declared with a trailing ``/``). Parents exist.
    params : StageParams
        This stage's parameters.
    seed : int
        Seed for every random step (derived from the session id and stage name).
    log : logging.Logger
        The run log.
    progress_enabled : bool
        Show a progress bar (a terminal).
    idle : callable () → bool
        For a stage whose thread waits on its worker processes: call it while they work, again
        while it returns True (each call does one bounded piece of the engine's work, e.g. it
        imports the module of a stage that runs later, when no other stage runs beside this
        one: :meth:`pipeline.engine.runner.Runner._ahead`); False: nothing (more) to do now.
    """

    name: str
    session: Session
    inputs: Mapping[str, Path]
    outputs: Mapping[str, Path]
    params: Any
    seed: int
    log: logging.Logger
    progress_enabled: bool = False
    idle: Callable[[], bool] = field(default=lambda: False, repr=False, compare=False)

    def rng(self, salt: int = 0) -> np.random.Generator:
        """A seeded generator (same session → same numbers)."""
        return np.random.default_rng([self.seed, salt])

    def progress(self, items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
        """Iterate with a progress bar on a terminal, plain log lines otherwise."""
        items = list(items) if total is None else items
        n = total if total is not None else len(items)  # type: ignore[arg-type]
        if self.progress_enabled:
            from rich.progress import track
            yield from track(items, description=f"{self.name}: {desc}", total=n, transient=True)
            return
        step = max(1, n // 5)
        for k, it in enumerate(items):
            if k % step == 0:
                self.log.info("%s: %s %d/%d", self.name, desc, k, n)
            yield it


@dataclass
class StageResult:
    """What a stage returns.

    Attributes
    ----------
    metrics : dict str → float
        Flat figures (merged into ``metrics.json`` as ``<stage>.<key>``).
    details : dict
        Any JSON-serialisable detail for the report (written with the metrics to
        ``metrics/<stage>.json``).
    warnings : list of str
        One line each; shown in the run log and the report.
    verdicts : dict str → str
        QA verdicts (``"pass"`` / ``"fail"``), e.g. ``{"target": "pass"}``.
    """

    metrics: dict[str, float] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    verdicts: dict[str, str] = field(default_factory=dict)


RunFn = Callable[[StageContext], StageResult]
