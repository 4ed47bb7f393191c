"""Toy stage: waits as a stage waiting on worker processes does, lending the time to the engine
(``ctx.idle``) until it has nothing more to do; says which toy modules were imported by then."""

from __future__ import annotations

import sys
import time

from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    wait_s: float = 0.3


def run(ctx: StageContext) -> StageResult:
    t_end = time.monotonic() + ctx.params.wait_s
    lent = 0
    while time.monotonic() < t_end:
        if ctx.idle():
            lent += 1
        else:
            time.sleep(0.01)
    for path in ctx.outputs.values():
        path.write_text(ctx.name)
    return StageResult(details={"lent": lent, "late_imported": "tests.toy_stages.late" in sys.modules,
                                "final_imported": "tests.toy_stages.late_final" in sys.modules})
