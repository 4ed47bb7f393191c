"""``evaluation.json`` (``python -m pipeline evaluate``, simulated sessions only): the outputs
scored against the simulator's truth. Sections hold flat ``figure: number`` maps (their
keys are the evaluation's own, e.g. ``dot_err_px.median``); the records the report and the
summary read are typed."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import ArtifactModel, Num, Record


class Headline(Record):
    value: Num = None
    goal: str = ""
    verdict: str = ""
    """meets | misses | n/a"""


class TargetEval(Record):
    err_mm: Num = None
    source: Optional[str] = None
    raw_err_mm: Num = None
    normalized: Num = None
    command_miss_mm: Num = None


class LazmaEval(Record):
    miss_mm: Num = None
    normalized: Num = None
    miss_mm_direct: Num = None
    """Miss of each alignment method's own final command (align_lazma's ``methods``)."""
    miss_mm_sift: Num = None
    miss_mm_combined: Num = None
    """The direct method's points fitted with the arm marks (issue 21)."""


class Evaluation(ArtifactModel):
    """``evaluation.json``."""

    path = "evaluation.json"
    marks: dict[str, Any] = {}
    orientation: dict[str, Any] = {}
    registration: dict[str, Any] = {}
    targets: dict[str, Any] = {}
    """``per_target: {id: TargetEval}`` and flat statistics."""
    lazma: Optional[LazmaEval] = None
    dem: dict[str, Any] = {}
    missing: list[str] = []
    headline: dict[str, Headline] = {}

    def per_target(self) -> dict[str, TargetEval]:
        return {str(k): TargetEval.model_validate(v, context={"read": True})
                for k, v in (self.targets.get("per_target") or {}).items()}
