"""Stage ``render_report``: the self-contained HTML QA report of one session (``out/report.html``).

Inputs (all optional; what is missing is named on the page): the outputs of the other
stages (``configs/pipeline.yaml``), the engine's ``metrics`` folder, ``run`` record and, on
simulated sessions, ``evaluation``; the left survey image and the LAZMA images of the
session. The page is built by :mod:`pipeline.qa.report`; this module only maps parameters.
"""

from __future__ import annotations

from concurrent.futures import Executor

from pydantic import Field

from pipeline.common.workers import process_workers
from pipeline.engine.stage import StageContext, StageParams, StageResult


class Params(StageParams):
    """Parameters of ``render_report``: the size of the page (the ``bench`` report stays under
    15 MB with these)."""

    max_image_px: int = Field(900, ge=200, le=4096)
    """Larger side of an embedded image, px."""
    jpeg_quality: int = Field(80, ge=30, le=95)
    """JPEG quality of embedded photographs."""
    max_overlays: int = Field(64, ge=0)
    """Most detection thumbnails shown."""
    thumb_px: int = Field(240, ge=80, le=900)
    """Larger side of a detection thumbnail, px."""


WORKER_MODULES = ["pipeline.qa.report.sections"]
"""What the report's worker processes import (ahead, in the fork server: :mod:`pipeline.engine.warm`)."""


def _pool() -> Executor | None:
    """Two worker processes (forkserver) that draw the stage sections while this process
    assembles the page, so that this one imports no matplotlib; None when fewer than two cores
    are free (``pipeline.common.workers``). Their modules come imported from the fork server
    when the engine started it ahead (:mod:`pipeline.engine.warm`); else the server imports
    them when it starts here."""
    if process_workers(2) < 2:
        return None
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    mp = multiprocessing.get_context("forkserver")
    mp.set_forkserver_preload(WORKER_MODULES)      # (a server already running keeps its own)
    return ProcessPoolExecutor(2, mp_context=mp)


def _stop(pool: Executor) -> None:
    """Shut the worker down; one still busy after 2 s (its sections were drawn here after a
    timeout) is terminated, so that the run's exit does not wait for it."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.join(timeout=2.0)
        if proc.is_alive():
            proc.terminate()


def run(ctx: StageContext) -> StageResult:
    pool = _pool()
    try:
        from pipeline.qa.report import ReportOptions, write_report  # matplotlib: only when the page is drawn

        p: Params = ctx.params
        out = ctx.outputs["report"]
        opts = ReportOptions(p.max_image_px, p.jpeg_quality, p.max_overlays, p.thumb_px)
        problems = write_report(ctx.session, ctx.inputs, out, opts, pool, here=pool is None)
    finally:
        if pool is not None:
            _stop(pool)
    size = out.stat().st_size
    ctx.log.info("render_report: %s (%.2f MB, %d problems)", out.name, size / 1e6, len(problems))
    return StageResult(metrics={"report_mb": size / 1e6, "problems": float(len(problems))},
                       warnings=[f"report: {p}" for p in problems])


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("render_report")
