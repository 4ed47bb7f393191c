"""Stage ``render_report``: the self-contained HTML QA report of one session (``out/report.html``).

Inputs (all optional; what is missing is named on the page): the outputs of the other
stages (``configs/pipeline.yaml``), the engine's ``metrics`` folder, ``run`` record and, on
simulated sessions, ``evaluation``; the left survey image and the LAZMA images of the
session. The page is built by :mod:`pipeline.qa.report`; this module only maps parameters.
"""

from __future__ import annotations

from pydantic import Field

from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.qa.report import ReportOptions, builders, write_report

builders()   # the sections' modules and matplotlib imported with this one (the engine imports it ahead, in idle time)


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


def run(ctx: StageContext) -> StageResult:
    # the sections are drawn in this process's threads (pipeline.qa.report.build_sections); no
    # worker process (measured: more CPU and a longer wall than threads, BENCHMARKS.md issue 22)
    p: Params = ctx.params
    out = ctx.outputs["report"]
    opts = ReportOptions(p.max_image_px, p.jpeg_quality, p.max_overlays, p.thumb_px)
    problems = write_report(ctx.session, ctx.inputs, out, opts)
    size = out.stat().st_size
    ctx.log.info("render_report: %s (%.2f MB, %d problems)", out.name, size / 1e6, len(problems))
    return StageResult(metrics={"report_mb": size / 1e6, "problems": float(len(problems))},
                       warnings=[f"report: {p}" for p in problems])


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("render_report")
