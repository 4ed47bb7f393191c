"""Toy stage: whether the session's survey images reach it decoded already (kept by the
engine's check of the run, :func:`pipeline.common.images.keep_decoded`)."""

from __future__ import annotations

from pipeline.common.images import kept_decoded
from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    pass


def run(ctx: StageContext) -> StageResult:
    survey = ctx.inputs["session:survey"]
    kept = [kept_decoded(survey / f"{side}.png") is not None for side in ("left", "right")]
    for path in ctx.outputs.values():
        path.write_text(" ".join(str(k) for k in kept))
    return StageResult(metrics={"kept": float(sum(kept))})
