"""Toy stage: writes a file (or a folder of files) carrying a stamp of its inputs."""

from __future__ import annotations

import hashlib
import time

from pipeline.common.errors import StageFailure
from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    factor: int = 1
    files: int = 1
    sleep_s: float = 0.0
    fail: bool = False
    crash: bool = False
    warn: int = 0


def _digest(ctx: StageContext) -> str:
    h = hashlib.sha256(str(ctx.params.factor).encode())
    for k in sorted(ctx.inputs):
        p = ctx.inputs[k]
        for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
            if f.is_file():
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def run(ctx: StageContext) -> StageResult:
    if ctx.params.fail:
        raise StageFailure("toy.yaml: fail", "asked to fail")
    if ctx.params.crash:
        raise RuntimeError("asked to crash")
    stamp = _digest(ctx)
    for name, path in ctx.outputs.items():
        if path.is_dir():
            for k in range(ctx.params.files):
                (path / f"part{k:03d}.txt").write_text(stamp * 1000)
                time.sleep(ctx.params.sleep_s)
        else:
            path.write_text(stamp)
    return StageResult(metrics={"stamp_len": len(stamp)}, details={"stamp": stamp},
                       warnings=[f"toy warning {k}" for k in range(ctx.params.warn)])
