"""The engine's records: ``metrics/<stage>.json`` (one per stage), ``metrics.json`` (flat
``<stage>.<figure>`` plus ``verdict.<name>``), and the run state the report reads
(``state.json`` while running, the ``stages``/``failure`` part of ``run.json``)."""

from __future__ import annotations

import re
from typing import Any, Optional

from pydantic import ValidationInfo, model_validator

from pipeline.artifacts.base import ArtifactModel, Num, Record


class StageMetrics(ArtifactModel):
    """``metrics/<stage>.json``: the stage's figures, verdicts, warnings and details."""

    path = "metrics/<stage>.json"
    stage: str
    seconds: Num = None
    metrics: dict[str, Num] = {}
    verdicts: dict[str, str] = {}
    warnings: list[str] = []
    details: dict[str, Any] = {}


_FLAT_KEY = re.compile(r"^[A-Za-z0-9_]+\.[A-Za-z0-9_.]+$")


class MetricsSummary(ArtifactModel):
    """``metrics.json``: ``<stage>.<figure>`` numbers, ``verdict.<name>`` strings,
    ``warnings.count``. Its keys are dynamic by design: any ``a.b`` key is declared."""

    path = "metrics.json"

    @model_validator(mode="after")
    def _no_undeclared_keys(self, info: ValidationInfo) -> Any:
        bad = [k for k in (self.model_extra or {}) if not _FLAT_KEY.match(k)]
        if bad and not (info.context and info.context.get("read")):
            raise ValueError(f"metrics.json: keys must be <stage>.<figure>, not {sorted(bad)}")
        return self

    def values(self) -> dict[str, Any]:
        return dict(self.model_extra or {})

    def verdict(self, name: str) -> str:
        return str((self.model_extra or {}).get(f"verdict.{name}", "unknown"))


class StageStatus(Record):
    status: str
    """ran | skipped | failed | not_run | blocked | stale | earlier"""
    reason: Optional[str] = ""
    seconds: Num = None
    cache_key: Optional[str] = None
    peak_rss_mb_so_far: Num = None
    key_parts: Optional[dict[str, Any]] = None
    declared_params: Optional[str] = None
    inputs: Optional[dict[str, Any]] = None
    stale: Optional[bool] = None
    outputs: Optional[dict[str, Any]] = None
    finished: Optional[str] = None


class Failure(Record):
    stage: Optional[str] = None
    where: str = ""
    what: str = ""


class RunState(ArtifactModel):
    """The run's live state (``state.json``; also the shape of ``run.json``)."""

    path = "state.json"
    pipeline: Optional[str] = None
    packages: dict[str, str] = {}
    inputs: dict[str, str] = {}
    stages: dict[str, StageStatus] = {}
    last_run: Optional[dict[str, StageStatus]] = None
    failure: Optional[Failure] = None
    warnings: list[str] = []
    images_checked: Optional[dict[str, Any]] = None
    hash_cache: Optional[dict[str, Any]] = None
