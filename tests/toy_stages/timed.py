"""Toy stage: sleeps, then writes its inputs' stamp; reports when it started and ended."""

from __future__ import annotations

import hashlib
import time

from pipeline.common.errors import StageFailure
from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    sleep_s: float = 0.0
    fail_after_s: float | None = None
    crash: bool = False


def run(ctx: StageContext) -> StageResult:
    t0 = time.time()
    if ctx.params.fail_after_s is not None:
        time.sleep(ctx.params.fail_after_s)
        raise StageFailure("toy.yaml: fail", "asked to fail")
    if ctx.params.crash:
        raise RuntimeError("asked to crash")
    time.sleep(ctx.params.sleep_s)
    h = hashlib.sha256(ctx.name.encode())
    for k in sorted(ctx.inputs):
        p = ctx.inputs[k]
        for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
            if f.is_file() and f.name != "state.json":
                h.update(f.read_bytes())
    for path in ctx.outputs.values():
        path.write_text(h.hexdigest())
    return StageResult(metrics={"one": 1.0}, details={"t0": t0, "t1": time.time()})
