"""Toy final stage (a report) imported when its turn comes, or ahead by the engine
(``tests/pipeline/test_engine_ahead.py``)."""

from __future__ import annotations

from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    pass


def run(ctx: StageContext) -> StageResult:
    for path in ctx.outputs.values():
        path.write_text(ctx.name)
    return StageResult()
