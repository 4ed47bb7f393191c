"""Toy stage: whether session images reach it decoded already (kept by the engine's check of
the run, :func:`pipeline.common.images.keep_decoded`); ``rels``: which (session-relative)."""

from __future__ import annotations

from pipeline.common.images import kept_decoded
from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    rels: list[str] = ["survey/left.png", "survey/right.png"]


def run(ctx: StageContext) -> StageResult:
    kept = [kept_decoded(ctx.session.root / rel) is not None for rel in ctx.params.rels]
    for path in ctx.outputs.values():
        path.write_text(" ".join(str(k) for k in kept))
    return StageResult(metrics={"kept": float(sum(kept))})
