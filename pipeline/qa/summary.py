"""One HTML page across many sessions: key metrics, verdicts, links to each report, sortable.

:func:`write_summary` reads, for every ``out/`` folder it is given, ``metrics.json`` (the flat
figures and ``verdict.*``), ``run.json`` (stage statuses, failure, timings), ``targets.json``
and ``lazma.json`` (the predicted 3σ and the per-target verdicts the report's first screen
shows), ``evaluation.json`` when present, and the manifest beside it for the description;
all through their schemas (:mod:`pipeline.artifacts`). A folder
that lacks some of these still gets a row, saying what is missing. The table sorts by any
column (a few lines of inline JavaScript, no library); the page makes no network request.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.common.io import atomic_write_text

#: metrics.json keys shown as columns when any session has them (regular expressions, in order).
KEY_METRICS = [
    r"^orient\.rms_px$", r"^orient\..*rms", r"^orient\.n_rejected$", r"^register_arm\..*(rms|resid)",
    r"^build_dem\..*(coverage|known)", r"^build_manual_dem\..*(rms|mean)", r"^compute_targets\..*(3s|3sigma|radius)",
    r"^align_lazma\..*(3s|3sigma|radius|offset)", r"^render_report\.report_mb$",
]
MAX_METRIC_COLUMNS = 10
MAX_EVAL_COLUMNS = 6


@dataclass
class SessionRow:
    """What the summary knows of one session."""

    out_dir: Path
    session_id: str
    description: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    evaluation: dict[str, float] = field(default_factory=dict)
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    failed_stage: str | None = None
    failure_reason: str = ""
    report: Path | None = None
    problems: list[str] = field(default_factory=list)
    targets: dict[str, int] = field(default_factory=dict)
    """Per-target verdict counts from targets.json (pass, fail, unreachable, n)."""
    target_3s: float | None = None
    """Largest predicted 3σ placement radius over the reachable targets, mm."""
    lazma_3s: float | None = None

    @property
    def total_seconds(self) -> float | None:
        secs = [float(s.get("seconds") or 0) for s in self.stages.values() if s.get("status") == "ran"]
        return sum(secs) if self.stages else None

    def verdict(self, name: str) -> str:
        v = self.metrics.get(f"verdict.{name}")
        return str(v) if v is not None else "unknown"


def _read(cls: Any, path: Path, row: SessionRow) -> Any:
    """The typed file, or None (missing: silently; unreadable or malformed: a row problem)."""
    from pipeline.artifacts import read_artifact
    from pipeline.common.errors import SessionError

    if not path.is_file():
        return None
    try:
        return read_artifact(cls, path, path.name)
    except SessionError as exc:
        row.problems.append(f"{exc.where}: {exc.what}")
        return None


def load_row(out_dir: Path) -> SessionRow:
    """Read one session's out/ folder (never raises for missing or broken files)."""
    from pipeline.artifacts import Evaluation, Lazma, MetricsSummary, RunState, Targets

    out_dir = Path(out_dir)
    row = SessionRow(out_dir, out_dir.parent.name if out_dir.name == "out" else out_dir.name)
    if not out_dir.is_dir():
        row.problems.append("output folder does not exist")
        return row
    metrics = _read(MetricsSummary, out_dir / "metrics.json", row)
    run = _read(RunState, out_dir / "run.json", row)
    ev = _read(Evaluation, out_dir / "evaluation.json", row)
    tg = _read(Targets, out_dir / "targets.json", row)
    lz = _read(Lazma, out_dir / "lazma.json", row)
    if metrics is None:
        row.problems.append("metrics.json missing")
    else:
        row.metrics = metrics.values()
        row.session_id = str(metrics.session_id or row.session_id)
    if run is not None:
        row.session_id = str(run.session_id or row.session_id)
        stages = run.last_run or run.stages
        row.stages = {k: v.model_dump(exclude_unset=True) for k, v in stages.items()}
        for name, st in stages.items():
            if st.status == "failed":
                row.failed_stage = name
                row.failure_reason = str(st.reason or "")
                break
        if run.failure is not None and run.failure.stage:
            row.failed_stage = run.failure.stage
            row.failure_reason = f"{run.failure.where}: {run.failure.what}"
    else:
        row.problems.append("run.json missing")
    if tg is not None:
        v = [t.verdict for t in tg.targets.values()]
        row.targets = {"pass": v.count("pass"), "fail": v.count("fail"), "unreachable": v.count("unreachable"),
                       "n": len(v)}
        radii = [t.placement_radius_3sigma_mm for t in tg.targets.values()
                 if t.reachable and t.placement_radius_3sigma_mm is not None]
        row.target_3s = max(radii) if radii else None
    if lz is not None:
        row.lazma_3s = lz.radius_3sigma_mm
    if ev is not None:
        row.evaluation = {k: float(h.value) for k, h in ev.headline.items() if h.value is not None}
    rep = out_dir / "report.html"
    row.report = rep if rep.is_file() else None
    manifest = out_dir.parent / "session.yaml"
    if manifest.is_file():
        try:
            import yaml
            m = yaml.safe_load(manifest.read_text(encoding="utf-8"))
            if isinstance(m, dict):
                row.description = str(m.get("description") or "")
                row.session_id = str(m.get("id") or row.session_id)
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            row.problems.append(f"session.yaml: unreadable ({exc.__class__.__name__})")
    return row


def metric_columns(rows: list[SessionRow]) -> list[str]:
    """The metrics.json keys shown as columns: :data:`KEY_METRICS` matches present in any row."""
    keys = sorted({k for r in rows for k, v in r.metrics.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)})
    cols: list[str] = []
    for pat in KEY_METRICS:
        for k in keys:
            if re.search(pat, k) and k not in cols:
                cols.append(k)
    return cols[:MAX_METRIC_COLUMNS]


EVAL_FIRST = ("target_err_max_mm", "command_miss_max_mm", "lazma_miss_mm")


def eval_columns(rows: list[SessionRow]) -> list[str]:
    """evaluation.json headline figures shown as columns: the report's first-screen ones first."""
    keys = sorted({k for r in rows for k in r.evaluation})
    cols = [k for k in EVAL_FIRST if k in keys]
    cols += [k for k in keys if re.search(r"err|miss", k, re.I) and k not in cols]
    return cols[:MAX_EVAL_COLUMNS]


def _num(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        a = abs(v)
        return "0" if a == 0 else (f"{v:.3e}" if a >= 1e5 or a < 1e-3 else f"{v:.4g}")
    return str(v)


def _sort_value(v: Any) -> str:
    """``data-sort`` attribute: numbers as numbers, text lowercased, unknown last."""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, (int, float)) and math.isfinite(v):
        return repr(float(v))
    return str(v or "").lower()


def summary_context(rows: list[SessionRow], out_html: Path) -> dict[str, Any]:
    """Template variables of the summary page."""
    mcols = metric_columns(rows)
    ecols = eval_columns(rows)
    base = Path(out_html).resolve().parent
    columns = ["session", "description", "target verdict", "targets pass / fail / unreachable",
               "target 3σ max, mm", "LAZMA verdict", "LAZMA 3σ, mm", "failed stage", "stages ran",
               "cache hits", "run time, s"] + mcols + [f"eval: {c}" for c in ecols] + ["report"]
    numeric = [False, False, False, False, True, False, True, False, True, True, True] + \
        [True] * (len(mcols) + len(ecols)) + [False]
    body = []
    counts = {"target": {}, "lazma": {}}
    for r in rows:
        for k in counts:
            v = r.verdict(k)
            counts[k][v] = counts[k].get(v, 0) + 1
        n_ran = sum(1 for s in r.stages.values() if s.get("status") == "ran")
        n_hit = sum(1 for s in r.stages.values() if s.get("status") == "skipped")
        link = os.path.relpath(r.report.resolve(), base) if r.report is not None else None
        cells = [
            {"text": r.session_id, "sort": r.session_id.lower(), "cls": "mono"},
            {"text": r.description, "sort": r.description.lower(), "cls": ""},
            {"text": r.verdict("target").upper(), "sort": r.verdict("target"), "cls": r.verdict("target")},
            {"text": (f"{r.targets['pass']} / {r.targets['fail']} / {r.targets['unreachable']}" if r.targets
                      else "—"), "sort": _sort_value(r.targets.get("pass")), "cls": ""},
            {"text": _num(r.target_3s), "sort": _sort_value(r.target_3s), "cls": "num"},
            {"text": r.verdict("lazma").upper(), "sort": r.verdict("lazma"), "cls": r.verdict("lazma")},
            {"text": _num(r.lazma_3s), "sort": _sort_value(r.lazma_3s), "cls": "num"},
            {"text": (f"{r.failed_stage}: {r.failure_reason}" if r.failed_stage else "—"),
             "sort": r.failed_stage or "", "cls": "fail" if r.failed_stage else ""},
            {"text": str(n_ran), "sort": _sort_value(n_ran), "cls": "num"},
            {"text": str(n_hit), "sort": _sort_value(n_hit), "cls": "num"},
            {"text": _num(r.total_seconds), "sort": _sort_value(r.total_seconds), "cls": "num"},
        ]
        for c in mcols:
            v = r.metrics.get(c)
            cells.append({"text": _num(v), "sort": _sort_value(v), "cls": "num"})
        for c in ecols:
            v = r.evaluation.get(c)
            cells.append({"text": _num(v), "sort": _sort_value(v), "cls": "num"})
        body.append({"cells": cells, "link": link, "problems": r.problems})
    return {"columns": columns, "numeric": numeric, "rows": body, "counts": counts, "n": len(rows),
            "generated": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "version": __version__}


def write_summary(session_out_dirs: list[Path], out_html: Path) -> Path:
    """Write the summary page of the given ``out/`` folders to ``out_html``; return its path.

    Parameters
    ----------
    session_out_dirs : list of Path
        Each session's output folder (``<session>/out`` or the ``--out`` used).
    out_html : Path
        The page to write (links to the reports are relative to its folder).
    """
    from pipeline.qa.report import REPORTS_DIR, jinja_env

    rows = [load_row(Path(d)) for d in session_out_dirs]
    ctx = summary_context(rows, out_html)
    css = (REPORTS_DIR / "report.css").read_text(encoding="utf-8")
    html = jinja_env().get_template("summary.html.j2").render(css=css, **ctx)
    out_html = Path(out_html)
    atomic_write_text(out_html, html)
    return out_html
