"""The session-history page (``reports/history.html.j2``) and its JSON summary.

:func:`write_history` reads the sessions (:func:`pipeline.qa.history.load_record`), orders
them, runs the change tests and writes one self-contained HTML page (figures inline, no
network request) plus ``<page stem>.json`` beside it. Figures: per group and component, the
value against the session with ±σ error bars; a changed consecutive pair is marked.
"""
from __future__ import annotations

import datetime as _dt
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from pipeline import __version__
from pipeline.common.io import atomic_write_text
from pipeline.qa.history import (
    DEFAULT_LEVEL,
    GROUPS,
    PairComparison,
    SessionRecord,
    group_difference,
    history_summary,
    load_record,
    order_records,
)

REPORTS_DIR = Path(__file__).resolve().parents[2] / "reports"
DPI = 96


def _png_uri(fig: Figure) -> str:
    from pipeline.qa.report.plots import data_uri
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return data_uri(buf.getvalue(), "image/png")


def group_figure(records: Sequence[SessionRecord], group: str, changed_after: Sequence[int] = ()) -> str | None:
    """Time series of one group (a PNG data URI): one panel per component with a σ, the value
    minus the first session's (rotations: the small rotation from the first session's, deg)
    against the session (in order), ±σ bars; a dashed line before each session in
    ``changed_after`` (indices) marks a flagged change. None when no session has the group."""
    est = [(k, r.groups[group]) for k, r in enumerate(records) if group in r.groups]
    if not est:
        return None
    labels, units = est[0][1].labels, est[0][1].units
    comps = [c for c in range(len(labels)) if any(e.sigma[c] > 0 for _, e in est)]
    if not comps:
        return None
    ncol = min(3, len(comps))
    nrow = int(np.ceil(len(comps) / ncol))
    fig = Figure(figsize=(9.0, 2.1 * nrow), layout="constrained")
    x = [k for k, _ in est]
    first = est[0][1]
    rel = np.array([group_difference(first, e) for _, e in est])   # rotations: small rotation from the first
    for p, c in enumerate(comps):
        ax = fig.add_subplot(nrow, ncol, p + 1)
        s = np.array([e.sigma[c] for _, e in est])
        ax.errorbar(x, rel[:, c], yerr=s, fmt="o", ms=4, capsize=3, color="#1f5fa8")
        for k in changed_after:
            ax.axvline(k - 0.5, color="#c0392b", ls="--", lw=1)
        unit = units[c] or "1"
        if first.rotation is not None and c < 3:
            ax.set_title(f"rotation about {labels[c][1]} from the first session", fontsize=9)
        else:
            ax.set_title(f"{labels[c]} − {first.value[c]:.6g} {units[c]}".strip(), fontsize=9)
        ax.set_ylabel(unit, fontsize=8)
        ax.set_xticks(range(len(records)))
        ax.set_xticklabels([r.session_id for r in records], fontsize=7, rotation=30, ha="right")
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(alpha=0.3)
    return _png_uri(fig)


def page_context(records: Sequence[SessionRecord], summary: dict[str, Any],
                 pairs: Sequence[PairComparison]) -> dict[str, Any]:
    """Template variables of the history page."""
    ids = [r.session_id for r in records]
    groups = []
    for g, title in GROUPS.items():
        changed = [ids.index(p.b) for p in pairs if p.kind == "consecutive" and g in p.flagged]
        groups.append({"key": g, "title": title, "figure": group_figure(records, g, changed),
                       "n": sum(1 for r in records if g in r.groups)})
    rows = []
    for p in pairs:
        place = []
        for g, v in p.placement_mm.items():
            n = np.linalg.norm(v, axis=1)
            place.append({"group": "whole calibration" if g == "all" else GROUPS[g],
                          "points": [f"{n[k]:.2f} mm (dx {v[k, 0]:+.2f}, dy {v[k, 1]:+.2f}, dz {v[k, 2]:+.2f})"
                                     for k in range(len(v))]})
        rows.append({"a": p.a, "b": p.b, "kind": p.kind, "flagged": p.flagged,
                     "tests": [{"group": GROUPS[g], "line": t.line, "flagged": t.flagged, "chi2": f"{t.chi2:.1f}",
                                "dof": t.dof, "p": f"{t.p_value:.2g}"} for g, t in p.tests.items()],
                     "placement": place})
    return {"sessions": summary["sessions"], "groups": groups, "pairs": rows, "level": summary["level"],
            "inflation": summary["variance_inflation"], "ordered_by": summary["ordered_by"],
            "reference": summary["reference"], "version": __version__,
            "generated": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")}


def write_history(sessions: Sequence[Path], html: Path, reference: str | None = None,
                  level: float = DEFAULT_LEVEL, inflation: float = 1.0) -> tuple[Path, Path]:
    """Write the history page and ``<html stem>.json``; return both paths.

    Parameters
    ----------
    sessions : session folders (each with ``out/orientation.json`` and ``out/registration.json``)
    html : the page to write
    reference, level, inflation : see :func:`pipeline.qa.history.history_summary`
    """
    import jinja2

    records = order_records([load_record(Path(s)) for s in sessions])
    summary, pairs = history_summary(records, reference, level, inflation)
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(REPORTS_DIR)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    css = (REPORTS_DIR / "report.css").read_text(encoding="utf-8")
    text = env.get_template("history.html.j2").render(css=css, **page_context(records, summary, pairs))
    html = Path(html)
    js = html.with_suffix(".json")
    atomic_write_text(js, json.dumps(summary, indent=1, ensure_ascii=False) + "\n")
    atomic_write_text(html, text)
    return html, js
