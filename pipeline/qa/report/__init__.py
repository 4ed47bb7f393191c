"""The per-session QA report: typed artifacts in, one self-contained HTML file out.

A reviewer reads the first screen (verdicts against the requirements with the predicted 3σ
and, on simulated sessions, the evaluated error; warnings; what failed and how to resume),
then one section per stage with the few figures that show its quality; full tables and raw
JSON are folded in closed ``<details>``. Every figure is an inline data URI, the style sheet
and the target explorer's script are inline: the page works from ``file://`` with no
network (its Content-Security-Policy forbids any fetch).

Which stage made which artifact comes from the pipeline definition
(``configs/pipeline.yaml`` via :mod:`pipeline.engine.config`); every verdict shown is one a
stage wrote. :func:`write_report` is the entry point (``stages/render_report.py``).
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.artifacts import RunState
from pipeline.common.io import atomic_write_text
from pipeline.common.workers import worker_count
from pipeline.qa.report.blocks import Section
from pipeline.qa.report.first_screen import section_first, stage_chips
from pipeline.qa.report.inputs import SCHEMAS, Ctx, ReportOptions, Sources, load_pipe

REPORTS_DIR = Path(__file__).resolve().parents[3] / "reports"
CODE_DATA = ["reports"]
"""Templates, style sheet and script of the page: part of the render stage's cache key."""

SECTION_NAMES = ("section_detection", "section_orientation", "section_registration", "section_dem",
                 "section_targets", "section_lazma")
"""The names of the stage sections' builders (:data:`pipeline.qa.report.sections.BUILDERS`)."""

__all__ = ["ReportOptions", "render_report", "write_report", "jinja_env", "REPORTS_DIR"]


def builders() -> dict[str, Callable[[Ctx], Section]]:
    """The stage sections' builders by name, in :data:`SECTION_NAMES`' order. The page's template
    is compiled here too (once per process: :func:`jinja_env` keeps it), so that the engine, which
    imports the stage module ahead in its idle time, compiles it then."""
    from pipeline.qa.report.sections import BUILDERS

    jinja_env().get_template("report.html.j2")

    by_name = {fn.__name__: fn for fn in BUILDERS}
    return {n: by_name[n] for n in SECTION_NAMES}


def _build(fn: Callable[[Ctx], Section], ctx: Ctx) -> Section:
    """One section; a builder that raises yields a section that says so (the page is still written)."""
    try:
        return fn(ctx)
    except Exception as exc:   # the report is written whatever happens; the error is shown on it
        name = fn.__name__.replace("section_", "")
        sec = Section(name, name.capitalize(), [])
        sec.problems.append(f"this section could not be drawn: {exc.__class__.__name__}: {exc}")
        return sec


def build_sections(ctx: Ctx, threads: int | None = None) -> list[Section]:
    """First screen, then the stage sections in pipeline order; a builder that raises yields a
    section that says so (the page is still written). The builders run in ``threads`` threads
    (None: :func:`pipeline.common.workers.worker_count`). matplotlib holds the GIL while it draws
    a figure, so the figures are drawn one at a time, but the images' decoding, resizing and
    encoding (OpenCV, the figures' PNG included) release it and run beside them; worker processes
    drawing figures on the other core cost more CPU (pickled context, start) than they gave back
    on the loaded 2-core machine where it was measured (BENCHMARKS.md, issue 22, s11-report-mpl)."""
    n = worker_count(len(SECTION_NAMES) + 1) if threads is None else max(1, int(threads))
    if n > 1:
        # the artifacts are read first, here, so that the problems met reading them are
        # listed in the same order whatever the threads do
        for name in SCHEMAS:
            if ctx.src.path(name) is not None:
                ctx.src.artifact(name)
        ctx.src.evaluation()
        _ = ctx.src.metrics, ctx.metrics
    fns: list[Callable[[Ctx], Section]] = [section_first, *builders().values()]
    if n > 1:
        with ThreadPoolExecutor(n) as ex:
            built = list(ex.map(lambda fn: _build(fn, ctx), fns))
    else:
        built = [_build(fn, ctx) for fn in fns]
    out = []
    for sec in built:
        sec.stages = [s for s in sec.stages if s]
        if sec.problems:
            sec.status = "partial" if sec.blocks else "failed"
        elif sec.missing and sec.status == "ok":
            sec.status = "partial" if sec.blocks else "missing"
        for st in sec.stages:
            info = ctx.run.stages.get(st)
            if info is not None and info.status == "failed":
                sec.status = "failed"
        out.append(sec)
    order = list(ctx.pipe.stages)
    first, rest = out[0], out[1:]
    rest.sort(key=lambda s: min((order.index(x) for x in s.stages if x in order), default=len(order)))
    return [first] + rest


@functools.cache
def jinja_env():
    """The report templates (``reports/``), autoescape on; one environment per process, which keeps
    the compiled templates (it recompiles one whose file changed)."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(REPORTS_DIR)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["tojson_safe"] = lambda v: json.dumps(v).replace("<", "\\u003c").replace(">", "\\u003e") \
        .replace("&", "\\u0026")
    return env


def render_report(session: Any, inputs: Mapping[str, Path], opts: ReportOptions = ReportOptions(),
                  threads: int | None = None) -> tuple[str, list[str]]:
    """The report HTML and the problems met (one line each).

    Parameters
    ----------
    session : pipeline.session.manifest.Session
    inputs : mapping artifact name → Path
        The available inputs (artifact names of ``configs/pipeline.yaml``, ``metrics`` folder,
        ``run`` state, ``evaluation``, ``session:survey/left.png``, ``session:lazma``).
    threads : int, optional
        Threads drawing the sections (:func:`build_sections`; None: one per free core).
    """
    src = Sources(inputs)
    run = src.run_state() or RunState()
    root = getattr(session, "root", None)
    ctx = Ctx(src, run, session.manifest, Path(root) if root else None, opts, load_pipe(), list(session.warnings))
    sections = build_sections(ctx, threads)
    if src.path("run") is None:
        sections[0].missing.append("run state: stage statuses unknown")
    problems = list(dict.fromkeys(src.problems + [f"{s.title}: {p}" for s in sections for p in s.problems]))
    m = session.manifest
    css = (REPORTS_DIR / "report.css").read_text(encoding="utf-8")
    js = (REPORTS_DIR / "explorer.js").read_text(encoding="utf-8")
    html = jinja_env().get_template("report.html.j2").render(
        session_id=m.id, description=m.description, sections=sections, failure=run.failure,
        problems=problems, css=css, js=js, version=__version__, chips=stage_chips(ctx),
        generated=_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        requirements=m.requirements, stages=run.stages)
    return html, problems


def write_report(session: Any, inputs: Mapping[str, Path], out: Path,
                 opts: ReportOptions = ReportOptions(), threads: int | None = None) -> list[str]:
    """Render the report and write it atomically to ``out``; return the problems met."""
    html, problems = render_report(session, inputs, opts, threads)
    atomic_write_text(Path(out), html)
    return problems
