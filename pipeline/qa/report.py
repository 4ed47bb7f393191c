"""The per-session QA report: read what exists, build typed sections, render one HTML file.

A QA engineer judges a session from this page alone, offline: every figure is an inline
data URI (:mod:`pipeline.qa.report_plots`), the style sheet is inlined, no script is needed.
Any input may be missing (a failed or not-yet-run stage) or unreadable: each section then
says what is missing and why (the stage's status from the run record), and the rest of the
page is drawn anyway. Text from the session (description, ids, reasons) is escaped by the
template engine (autoescape on).

:func:`write_report` is the entry point (the ``render_report`` stage and the evaluation step
call it); it reads only the artifact paths it is given.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import cv2
import numpy as np

from pipeline import __version__
from pipeline.qa import report_plots as rp
from pipeline.common.io import atomic_write_text, read_float_tif, read_json

REPORTS_DIR = Path(__file__).resolve().parents[2] / "reports"

#: Section → the stages whose outputs it shows (for "missing because …" notes).
SECTION_STAGES = {
    "detection": ["detect_marks"],
    "orientation": ["orient"],
    "registration": ["register_arm"],
    "dem": ["build_dem", "build_manual_dem"],
    "targets": ["compute_targets"],
    "lazma": ["align_lazma"],
}
#: Artifact → the stage that writes it (configs/pipeline.yaml), for missing-input notes.
ARTIFACT_STAGE = {
    "detections": "detect_marks", "marks_overlays": "detect_marks",
    "orientation": "orient", "orient_residuals": "orient",
    "registration": "register_arm",
    "dem": "build_dem", "dem_meta": "build_dem", "dem_sigma": "build_dem", "dem_flags": "build_dem",
    "ortho": "build_dem", "manual_dem": "build_manual_dem", "dem_compare": "build_manual_dem",
    "targets": "compute_targets", "lazma": "align_lazma",
}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class ReportOptions:
    """Size knobs of the page (see ``stages.render_report.Params``)."""

    max_image_px: int = 900
    jpeg_quality: int = 80
    max_overlays: int = 64
    surface_cells: int = 70


# --------------------------------------------------------------------------- blocks


def fmt(v: Any, digits: int = 4) -> str:
    """Human-readable cell text: numbers with sensible precision, ``—`` for None/NaN."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            return "—"
        a = abs(f)
        if a == 0:
            return "0"
        if a >= 1e5 or a < 1e-3:
            return f"{f:.{digits - 1}e}"
        if a >= 100:
            return f"{f:.1f}"
        if a >= 1:
            return f"{f:.{digits - 1}f}"
        return f"{f:.{digits}f}"
    if isinstance(v, (list, tuple)) and len(v) <= 6 and all(isinstance(x, (int, float)) or x is None for x in v):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    if isinstance(v, (dict, list, tuple)):
        s = json.dumps(v, default=str)
        return s if len(s) <= 160 else s[:157] + "…"
    return str(v)


def cell(text: Any, cls: str = "") -> dict[str, str]:
    """A table cell with a CSS class (``pass``, ``fail``, ``num``, ``muted``)."""
    return {"text": text if isinstance(text, str) else fmt(text), "cls": cls}


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]], note: str = "",
          numeric: bool = True) -> dict[str, Any]:
    """A table block; plain values are formatted with :func:`fmt` (numbers right-aligned)."""
    out = []
    for r in rows:
        out.append([c if isinstance(c, dict) else cell(c, "num" if numeric and isinstance(c, (int, float, np.number))
                                                        and not isinstance(c, bool) else "") for c in r])
    return {"kind": "table", "title": title, "columns": list(columns), "rows": out, "note": note}


def kv(title: str, items: Iterable[tuple[str, Any]], note: str = "") -> dict[str, Any]:
    """A two-column key/value table."""
    return table(title, ["quantity", "value"], [(k, v) for k, v in items], note)


def figure(title: str, uri: str, caption: str = "", alt: str = "") -> dict[str, Any]:
    return {"kind": "figure", "title": title, "uri": uri, "caption": caption, "alt": alt or title}


def gallery(title: str, items: list[tuple[str, str]], note: str = "") -> dict[str, Any]:
    """Images in a grid: (data URI, caption)."""
    return {"kind": "gallery", "title": title, "items": [{"uri": u, "caption": c} for u, c in items], "note": note}


def note(text: str, level: str = "info") -> dict[str, Any]:
    """A paragraph (level ``info``, ``warn`` or ``error``)."""
    return {"kind": "note", "text": text, "level": level}


def listing(title: str, lines: Sequence[str], level: str = "warn") -> dict[str, Any]:
    return {"kind": "list", "title": title, "items": list(lines), "level": level}


def pre(title: str, text: str) -> dict[str, Any]:
    """Raw JSON or text, folded."""
    return {"kind": "pre", "title": title, "text": text}


@dataclass
class Section:
    """One part of the page."""

    id: str
    title: str
    stages: list[str]
    blocks: list[dict[str, Any]] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    status: str = "ok"        # ok | partial | missing | failed


# --------------------------------------------------------------------------- generic rendering


def is_transform(v: Any) -> bool:
    return isinstance(v, dict) and "R" in v and "t" in v and len(v) <= 4


def transform_summary(d: Mapping[str, Any]) -> tuple[float, list[float], list[float]]:
    """(rotation angle deg, rotation vector deg (3,), t mm (3,)) of a ``{R, t}`` record."""
    from pipeline.photogrammetry.geometry import matrix_to_rotvec, project_to_so3

    R = project_to_so3(np.asarray(d["R"], float).reshape(3, 3))
    rv = np.degrees(matrix_to_rotvec(R))
    return float(np.linalg.norm(rv)), rv.tolist(), np.asarray(d["t"], float).reshape(3).tolist()


def flatten(obj: Any, prefix: str = "", max_list: int = 6) -> dict[str, Any]:
    """Nested dict → {dotted key: scalar or short list}; long lists are summarised by length."""
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k), max_list))
    elif isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        for i, v in enumerate(obj):
            name = v.get("name", v.get("id", i)) if isinstance(v, dict) else i
            out.update(flatten(v, f"{prefix}[{name}]", max_list))
    elif isinstance(obj, list) and len(obj) > max_list:
        out[prefix] = f"list of {len(obj)}"
    else:
        out[prefix] = obj
    return out


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, (str, int, float, bool))


def _short(v: Any) -> bool:
    return _scalar(v) or (isinstance(v, list) and len(v) <= 6 and all(_scalar(x) for x in v))


def generic_blocks(title: str, obj: Any, skip: Iterable[str] = (), depth: int = 0,
                   max_depth: int = 2) -> list[dict[str, Any]]:
    """Tables for any JSON value: scalars → key/value, dict of records / list of records → a table,
    transforms → angle + translation, deeper structure → recursively down to ``max_depth``, then
    folded raw JSON."""
    skip = set(skip) | {"format", "session_id"}
    if isinstance(obj, dict):
        obj = {k: v for k, v in obj.items() if k not in skip}
        if not obj:
            return []
        blocks: list[dict[str, Any]] = []
        simple = [(k, v) for k, v in obj.items() if _short(v)]
        if simple:
            blocks.append(kv(title, simple))
        tr = [(k, v) for k, v in obj.items() if is_transform(v)]
        if tr:
            rows = []
            for k, v in tr:
                try:
                    ang, rv, t = transform_summary(v)
                    rows.append([k, ang, fmt(rv), fmt(t)])
                except (ValueError, TypeError, KeyError):
                    rows.append([k, "unreadable", "", ""])
            blocks.append(table(f"{title}: transforms", ["transform", "rotation, deg", "rotation vector, deg",
                                                         "t, mm"], rows))
        for k, v in obj.items():
            if _short(v) or is_transform(v):
                continue
            blocks += _nested(f"{title} › {k}", v, depth, max_depth)
        return blocks
    if isinstance(obj, list):
        return _nested(title, obj, depth, max_depth)
    return [kv(title, [("value", obj)])]


def _nested(title: str, v: Any, depth: int, max_depth: int) -> list[dict[str, Any]]:
    recs = None
    if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
        recs = [("key", k, x) for k, x in v.items()]
    elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
        recs = [("#", i, x) for i, x in enumerate(v)]
    if recs is not None:
        flat = [(a, k, {c: y for c, y in flatten(r).items()}) for a, k, r in recs]
        cols = []
        for _, _, r in flat:
            cols += [c for c in r if c not in cols]
        if len(cols) <= 24 and all(all(_short(y) for y in r.values()) for _, _, r in flat):
            recs = flat
        else:
            recs = None
    if recs is not None:
        rows = [[k] + [r.get(c) for c in cols] for _, k, r in recs[:500]]
        more = f"{len(recs) - 500} more rows not shown" if len(recs) > 500 else ""
        return [table(title, [recs[0][0]] + cols, rows, note=more)]
    if isinstance(v, dict) and depth < max_depth:
        return generic_blocks(title, v, depth=depth + 1, max_depth=max_depth)
    if isinstance(v, list) and all(_scalar(x) for x in v):
        return [kv(title, [("values", f"{len(v)} values: " + fmt(v))])]
    text = json.dumps(v, indent=1, default=str)
    if len(text) > 20000:
        text = text[:20000] + "\n… (cut)"
    return [pre(title, text)]


# --------------------------------------------------------------------------- inputs


class Sources:
    """Read-side access to the report's inputs (artifact name → path); records every problem."""

    def __init__(self, inputs: Mapping[str, Path]):
        self.inputs = dict(inputs)
        self.problems: list[str] = []
        self._json: dict[str, Any] = {}

    def path(self, name: str) -> Path | None:
        p = self.inputs.get(name)
        return Path(p) if p is not None and Path(p).exists() else None

    def json(self, name: str) -> dict[str, Any] | None:
        if name in self._json:
            return self._json[name]
        p = self.path(name)
        out = None
        if p is not None:
            try:
                out = read_json(p, p.name)
                if not isinstance(out, dict):
                    self.problems.append(f"{p.name}: not a JSON object")
                    out = None
            except Exception as exc:   # an unreadable input is reported on the page, not raised
                self.problems.append(f"{p.name}: {getattr(exc, 'what', exc)}")
        self._json[name] = out
        return out

    def tif(self, name: str) -> np.ndarray | None:
        p = self.path(name)
        if p is None:
            return None
        try:
            return read_float_tif(p)
        except Exception as exc:
            self.problems.append(f"{p.name}: cannot read TIFF ({exc.__class__.__name__})")
            return None

    def image(self, p: Path | None) -> np.ndarray | None:
        if p is None or not p.is_file():
            return None
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            self.problems.append(f"{p.name}: cannot decode image")
            return None
        if img.ndim == 3 and img.shape[2] == 4:
            img = img[:, :, :3]
        return img

    def metrics(self) -> dict[str, dict[str, Any]]:
        """metrics/<stage>.json records by stage name."""
        folder = self.path("metrics")
        out: dict[str, dict[str, Any]] = {}
        if folder is None or not folder.is_dir():
            return out
        for f in sorted(folder.glob("*.json")):
            try:
                d = read_json(f, f"metrics/{f.name}")
            except Exception as exc:
                self.problems.append(f"metrics/{f.name}: {getattr(exc, 'what', exc)}")
                continue
            if isinstance(d, dict):
                out[str(d.get("stage", f.stem))] = d
        return out


@dataclass
class Run:
    """The run record (``run`` input): stage statuses, failure, package versions."""

    data: dict[str, Any]

    @property
    def stages(self) -> dict[str, dict[str, Any]]:
        s = self.data.get("stages") or {}
        return s if isinstance(s, dict) else {}

    @property
    def failure(self) -> dict[str, Any] | None:
        f = self.data.get("failure")
        return f if isinstance(f, dict) else None

    def status_line(self, stage: str) -> str:
        st = self.stages.get(stage)
        if not st:
            return f"{stage}: no record in this run"
        reason = st.get("reason")
        return f"{stage}: {st.get('status', 'unknown')}" + (f" ({reason})" if reason else "")


# --------------------------------------------------------------------------- sections


@dataclass
class Ctx:
    """Everything a section builder may use."""

    src: Sources
    run: Run
    metrics: dict[str, dict[str, Any]]
    manifest: Any
    opts: ReportOptions
    session_warnings: list[str] = field(default_factory=list)


def _missing(ctx: Ctx, sec: Section, names: Sequence[str]) -> list[str]:
    """Names in ``names`` that are absent; notes them on the section with the producing stage's status."""
    absent = [n for n in names if ctx.src.path(n) is None]
    for n in absent:
        st = ARTIFACT_STAGE.get(n)
        sec.missing.append(f"{n}" + (f" — {ctx.run.status_line(st)}" if st else ""))
    return absent


def _stage_figures(ctx: Ctx, stage: str) -> list[dict[str, Any]]:
    m = ctx.metrics.get(stage)
    if not m:
        return []
    blocks: list[dict[str, Any]] = []
    if m.get("metrics"):
        blocks.append(kv(f"figures reported by {stage}", sorted(m["metrics"].items()),
                         note=f"{fmt(m.get('seconds'))} s" if m.get("seconds") is not None else ""))
    if m.get("details"):
        blocks += generic_blocks(f"{stage} details", m["details"])
    if m.get("warnings"):
        blocks.append(listing(f"warnings from {stage}", [str(w) for w in m["warnings"]]))
    return blocks


def section_summary(ctx: Ctx) -> Section:
    sec = Section("summary", "Summary", [])
    m = ctx.manifest
    req = m.requirements
    fail = ctx.run.failure
    if fail:
        sec.blocks.append(note(f"Stage {fail.get('stage', '?')} failed: {fail.get('where', '')}: "
                               f"{fail.get('what', '')}. The report shows what exists.", "error"))
        sec.status = "failed"
    evaluation = ctx.src.json("evaluation")
    ev_flat = {k: v for k, v in flatten(evaluation or {}).items()
               if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("format",)}
    rows = []
    for name, bound, stage in (("target", req.target_error_mm, "compute_targets"),
                               ("lazma", req.lazma_error_mm, "align_lazma")):
        verdict, by = None, stage
        for st, rec in ctx.metrics.items():
            v = (rec.get("verdicts") or {}).get(name)
            if v is not None:
                verdict, by = v, st
        pred = {k: v for k, v in ((ctx.metrics.get(by) or {}).get("metrics") or {}).items()
                if re.search(r"3s|3sigma|sigma3|radius|pred", k, re.I)}
        head = (evaluation or {}).get("headline") or {}
        keys = {"target": ("target_err_rms_mm", "target_err_max_mm", "command_miss_max_mm"),
                "lazma": ("lazma_miss_mm",)}[name]
        evals = {k: head[k]["value"] for k in keys if k in head} or {
            k: v for k, v in ev_flat.items()
            if name in k.lower() and re.search(r"err|miss|dist", k, re.I) and "sigma" not in k.lower()}
        ev_text = "; ".join(f"{k} = {fmt(v)} ({'pass' if v <= bound else 'fail'})" for k, v in evals.items())
        ev_cls = "" if not evals else ("pass" if all(v <= bound for v in evals.values()) else "fail")
        rows.append([
            {"target": "target accuracy (GZU to target)", "lazma": "LAZMA alignment (GZU to window centre)"}[name],
            cell(f"{bound:g} mm"),
            cell(verdict.upper() if verdict else "no verdict", verdict if verdict in ("pass", "fail") else "muted"),
            cell("; ".join(f"{k} = {fmt(v)}" for k, v in pred.items()) or ctx.run.status_line(by), ""),
            cell(ev_text or ("no evaluation" if evaluation is None else "no matching figure"), ev_cls or "muted"),
        ])
    other = [(st, k, v) for st, rec in ctx.metrics.items() for k, v in (rec.get("verdicts") or {}).items()
             if k not in ("target", "lazma")]
    for st, k, v in other:
        rows.append([f"{k} ({st})", cell("—"), cell(str(v).upper(), v if v in ("pass", "fail") else ""), cell(""),
                     cell("")])
    sec.blocks.append(table("Verdicts against the requirements", [
        "requirement", "bound", "verdict (predicted 3σ within bound)", "evidence", "evaluated errors (simulated)"],
        rows, note="The verdict is the stage's own: pass when the predicted 3σ radius is within the bound."))

    warnings = [f"{w}" for w in ctx.run.data.get("warnings") or []]
    for st, rec in ctx.metrics.items():
        warnings += [f"{st}: {w}" for w in rec.get("warnings") or []]
    warnings += [f"session: {w}" for w in ctx.session_warnings]
    if warnings:
        sec.blocks.append(listing(f"Warnings ({len(warnings)})", list(dict.fromkeys(warnings))))
    else:
        sec.blocks.append(note("No warnings."))

    stages = ctx.run.stages
    if stages:
        rows = []
        for name, st in stages.items():
            status = str(st.get("status", "?"))
            cls = {"failed": "fail", "ran": "pass", "skipped": "muted", "stale": "warn", "not_run": "muted"}.get(status, "")
            rows.append([name, cell(status, cls), st.get("seconds"), cell("yes" if status == "skipped" else "no"),
                         cell(str(st.get("cache_key") or "")[:12], "mono"), cell(str(st.get("reason") or ""))])
        hits = sum(1 for s in stages.values() if s.get("status") == "skipped")
        total = sum(float(s.get("seconds") or 0) for s in stages.values())
        sec.blocks.append(table("Stages", ["stage", "status", "seconds", "cache hit", "cache key", "reason"], rows,
                                note=f"{hits} of {len(stages)} stages were cache hits; {total:.1f} s in total."))
        timed = [(n, float(s.get("seconds") or 0)) for n, s in stages.items() if s.get("seconds") is not None]
        if timed:
            sec.blocks.append(figure("Stage timings", rp.bar_chart([n for n, _ in timed], [t for _, t in timed],
                                                                   "wall time, s")))
    else:
        sec.blocks.append(note("No run record: stage statuses, timings and versions are unknown.", "warn"))
    pk = ctx.run.data.get("packages") or {}
    vers = [("pipeline", __version__)] + sorted((str(k), str(v)) for k, v in pk.items() if k != "pipeline")
    sec.blocks.append(kv("Versions", vers))
    head = (evaluation or {}).get("headline") or {}
    if head:
        sec.blocks.append(table("Evaluated against the simulation: headline figures", [
            "figure", "value", "goal", "verdict"],
            [[k, fmt(r.get("value")), r.get("goal", ""), cell(r.get("verdict", ""),
              {"meets": "pass", "misses": "fail"}.get(r.get("verdict"), "muted"))] for k, r in head.items()],
            note="From evaluation.json (simulated sessions only); goals are the issues' bench figures."))
    if evaluation is not None:
        sec.blocks.append(kv("Evaluation against the simulation (evaluation.json)", sorted(
            (k, v) for k, v in flatten(evaluation).items() if k not in ("format", "session_id"))))
    return sec


def section_detection(ctx: Ctx) -> Section:
    sec = Section("detection", "Detection", SECTION_STAGES["detection"])
    _missing(ctx, sec, ["detections", "marks_overlays"])
    det = ctx.src.json("detections")
    if det is not None:
        sec.blocks += detection_blocks(det, sorted(ctx.manifest.manipulator.marks_pskm_mm))
    folder = ctx.src.path("marks_overlays")
    if folder is not None and folder.is_dir():
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        items = []
        for p in files[: ctx.opts.max_overlays]:
            img = ctx.src.image(p)
            if img is not None:
                items.append((rp.image_uri(img, ctx.opts.max_image_px, ctx.opts.jpeg_quality),
                              str(p.relative_to(folder))))
        extra = f"{len(files) - ctx.opts.max_overlays} more overlays not shown" if len(files) > ctx.opts.max_overlays else ""
        if items:
            sec.blocks.append(gallery("Images with the detected dots and marks", items, note=extra))
        else:
            sec.blocks.append(note("The overlay folder holds no images.", "warn"))
    sec.blocks += _stage_figures(ctx, "detect_marks")
    return sec


def detection_blocks(det: dict[str, Any], expected_marks: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Counts per image and board, and the rejected detections with their reasons, from detections.json.

    Reads the records it recognises (per-image dicts or lists holding counts and ``rejected``
    lists), and shows everything else as generic tables.
    """
    blocks: list[dict[str, Any]] = []
    rejected: list[list[Any]] = []

    def walk(obj: Any, where: str) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                if re.search(r"reject", str(k), re.I) and isinstance(v, list):
                    for r in v:
                        if isinstance(r, dict):
                            reason = r.get("reason", r.get("why", ""))
                            what = {a: b for a, b in r.items() if a not in ("reason", "why")}
                            rejected.append([where, fmt(what), str(reason)])
                        else:
                            rejected.append([where, fmt(r), ""])
                else:
                    walk(v, f"{where}/{k}" if where else ("" if k == "images" else str(k)))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                label = v.get("image", v.get("name", i)) if isinstance(v, dict) else i
                walk(v, f"{where}[{label}]")

    walk(det, "")
    blocks += _count_table(det, expected_marks)
    if rejected:
        blocks.append(table(f"Rejected detections ({len(rejected)})", ["where", "detection", "reason"],
                            rejected[:1000], note="" if len(rejected) <= 1000 else f"{len(rejected) - 1000} more"))
    else:
        blocks.append(note("No rejected detections are listed in detections.json."))
    blocks += generic_blocks("detections.json", det, max_depth=0)
    return blocks


def _count_table(det: dict[str, Any], expected_marks: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Image × board table of counts (and boards refused, with reasons) from per-image records of
    detections.json: ``images: {image: {boards: {name: count | {n_measured|n_dots|count, accepted,
    reason}}, arm_marks: {name: ...}, rejected: [...]}}`` (a list of records with ``image`` also works)."""
    images = det.get("images")
    if isinstance(images, list):
        images = {str(r.get("image", r.get("name", i))): r for i, r in enumerate(images) if isinstance(r, dict)}
    if not isinstance(images, dict):
        return []
    rows: dict[str, dict[str, Any]] = {}
    refused: list[list[Any]] = []
    for img, rec in images.items():
        if not isinstance(rec, dict):
            continue
        row = rows.setdefault(str(img), {})
        for key in ("boards", "counts"):
            c = rec.get(key)
            if not isinstance(c, dict):
                continue
            for b, n in c.items():
                if isinstance(n, (int, float)) and not isinstance(n, bool):
                    row[str(b)] = n
                elif isinstance(n, dict):
                    cnt = next((n[k] for k in ("n_measured", "n_dots", "count", "n") if isinstance(n.get(k), (int, float))),
                               None)
                    ok = n.get("accepted", True)
                    row[str(b)] = cell(fmt(cnt) if ok else f"refused ({fmt(cnt)})", "num" if ok else "fail")
                    if not ok:
                        refused.append([img, b, str(n.get("reason") or "")])
        marks = rec.get("arm_marks")
        if isinstance(marks, dict) and (marks or rec.get("kind") == "registration"):
            lost = [k for k in expected_marks if k not in marks]
            text = ", ".join(sorted(marks)) or "none"
            row["arm marks"] = cell(f"{text} (missing {', '.join(lost)})", "fail") if lost else text
        if isinstance(rec.get("rejected"), list):
            row["rejected"] = len(rec["rejected"])
    rows = {k: v for k, v in rows.items() if v}
    if not rows:
        return []
    cols = sorted({c for r in rows.values() for c in r if c not in ("arm marks", "rejected")})
    cols += [c for c in ("arm marks", "rejected") if any(c in r for r in rows.values())]
    out = [table("Detections per image and board", ["image"] + cols,
                 [[i] + [r.get(c, cell("—", "muted")) for c in cols] for i, r in rows.items()],
                 note="dots measured per board; arm marks found in registration images")]
    if refused:
        out.append(table(f"Boards refused ({len(refused)})", ["image", "board", "reason"], refused))
    return out


INTERIOR = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def _tokens(name: str) -> list[str]:
    return [t for t in re.split(r"[^A-Za-z0-9]+", name.lower()) if t]


def parameter_group(name: str, positions: Sequence[str], reference: str) -> str:
    """The paper's grouping of an adjusted parameter: relative orientation (angles of the cameras in
    BSK, baseline), BSK → OSK, test-object positions (``<position>_to_osk``), interior orientation."""
    low = name.lower()
    toks = _tokens(name)
    if "bsk_to_osk" in low or low.startswith("bsk"):
        return "BSK → OSK"
    if any(p.lower() in low for p in positions) and "to_osk" in low:
        return "test-object positions"
    if any(t in INTERIOR for t in toks) or "dist" in low or "focal" in low:
        return "interior orientation"
    if ("baseline" in low or "left_to_right" in low or "relative" in low
            or (toks and toks[0] in ("left", "right") and toks[-1] in ROTATION_NAMES)):
        return "relative orientation"
    return "other"


ROTATION_NAMES = ("phi", "kappa", "omega", "rx", "ry", "rz", "tx", "ty", "tz")
GROUP_ORDER = ["relative orientation", "BSK → OSK", "test-object positions", "interior orientation", "other"]


def section_orientation(ctx: Ctx) -> Section:
    sec = Section("orientation", "Orientation", SECTION_STAGES["orientation"])
    _missing(ctx, sec, ["orientation", "orient_residuals"])
    o = ctx.src.json("orientation")
    handled = {"cameras", "parameters", "covariance", "rig_covariance", "correlations", "x_opencv_crosscheck",
               "rms_px", "n_observations", "n_rejected", "baseline_mm"}
    m = ctx.manifest
    if o is not None:
        sec.blocks.append(kv("Adjustment", [("RMS reprojection residual, px", o.get("rms_px")),
                                            ("observations", o.get("n_observations")),
                                            ("rejected observations", o.get("n_rejected")),
                                            ("baseline, mm", o.get("baseline_mm"))]))
        params = [p for p in o.get("parameters") or [] if isinstance(p, dict) and "name" in p]
        cams = o.get("cameras") or {}
        if cams:
            rows = []
            for key in INTERIOR:
                row: list[Any] = [key]
                for side in ("left", "right"):
                    c = cams.get(side) or {}
                    val = c.get(key)
                    if val is None and key in ("k1", "k2", "p1", "p2", "k3") and isinstance(c.get("dist"), list):
                        idx = ("k1", "k2", "p1", "p2", "k3").index(key)
                        val = c["dist"][idx] if idx < len(c["dist"]) else None
                    sig = next((p.get("sigma") for p in params if side in _tokens(p["name"])
                                and key in _tokens(p["name"])), None)
                    row += [val, sig]
                rows.append(row)
            sec.blocks.append(table("Interior orientation", ["parameter", "left", "σ left", "right", "σ right"], rows,
                                    note="fx, fy, cx, cy in px; distortion dimensionless (OpenCV order)."))
        trs = [(k, v) for k, v in o.items() if is_transform(v)]
        if trs:
            rows = []
            for k, v in trs:
                ang, rv, t = transform_summary(v)
                rows.append([k, ang, fmt(rv), fmt(t), float(np.linalg.norm(t))])
                handled.add(k)
            sec.blocks.append(table("Exterior and relative orientation (transforms X_b = R X_a + t)",
                                    ["transform", "rotation, deg", "rotation vector, deg", "t, mm", "|t|, mm"], rows))
        if params:
            groups: dict[str, list[list[Any]]] = {}
            for p in params:
                g = parameter_group(str(p["name"]), m.calibration.positions, m.calibration.reference_position)
                groups.setdefault(g, []).append([p["name"], p.get("value"), p.get("sigma"),
                                                 p.get("unit", "")])
            for g in GROUP_ORDER:
                if g in groups:
                    sec.blocks.append(table(f"Parameters: {g} ({len(groups[g])})", ["name", "value", "σ", "unit"],
                                            groups[g]))
        cov = o.get("covariance") or o.get("rig_covariance")
        if isinstance(cov, dict) and cov.get("names") and cov.get("matrix"):
            C = np.asarray(cov["matrix"], float)
            if C.shape == (len(cov["names"]),) * 2:
                sec.blocks.append(figure("Correlation of the adjusted parameters",
                                         rp.correlation_heatmap([str(n) for n in cov["names"]], C)))
            else:
                sec.problems.append("orientation.json: covariance matrix shape does not match its names")
        cc = o.get("x_opencv_crosscheck")
        if cc is not None:
            sec.blocks += generic_blocks("Cross-check against cv2.stereoCalibrate", cc)
        else:
            sec.blocks.append(note("orientation.json has no x_opencv_crosscheck.", "warn"))
        rest = {k: v for k, v in o.items() if k not in handled}
        sec.blocks += generic_blocks("Other orientation results", rest)
    res = ctx.src.path("orient_residuals")
    if res is not None:
        size = (m.cameras.left.width, m.cameras.left.height)
        sec.blocks += residual_blocks(res, size)
    sec.blocks += _stage_figures(ctx, "orient")
    return sec


def _col(header: Sequence[str], *cands: str) -> str | None:
    low = {h.lower(): h for h in header}
    for c in cands:
        if c in low:
            return low[c]
    return None


def residual_blocks(path: Path, size: tuple[int, int]) -> list[dict[str, Any]]:
    """Histogram and vector field of the reprojection residuals per camera, from the residual CSV.

    Recognised columns: camera (``camera``/``side``/``cam``), position (``x``, ``y`` px),
    residual (``dx, dy`` or ``rx, ry`` … px) or its norm (``r_px``/``residual``/``norm``).
    """
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return [note(f"{path.name} is empty.", "warn")]
    header = list(rows[0].keys())
    cam = _col(header, "camera", "side", "cam")
    x, y = _col(header, "x", "x_px", "u", "x_obs"), _col(header, "y", "y_px", "v", "y_obs")
    dx = _col(header, "dx", "dx_px", "rx", "res_x", "residual_x", "ex", "du", "rx_px")
    dy = _col(header, "dy", "dy_px", "ry", "res_y", "residual_y", "ey", "dv", "ry_px")
    rn = _col(header, "residual_px", "r_px", "residual", "norm", "r", "err_px")
    rej = _col(header, "rejected", "outlier", "inlier", "used")
    status = _col(header, "status")
    image = _col(header, "image", "file")

    def num(r: dict[str, str], k: str | None) -> float:
        try:
            return float(r[k]) if k else float("nan")
        except (TypeError, ValueError):
            return float("nan")

    def camera(r: dict[str, str]) -> str:
        if cam:
            return str(r.get(cam, ""))
        if image:
            stem = Path(str(r.get(image, ""))).stem.lower()
            return next((s for s in ("left", "right") if s in stem), "all")
        return "all"

    n_all = len(rows)
    if status:
        rows = [r for r in rows if str(r.get(status, "")).strip().lower() in ("inlier", "ok", "used", "accepted", "")]
    groups: dict[str, list[dict[str, str]]] = {}
    for r in sorted(rows, key=camera):
        groups.setdefault(camera(r), []).append(r)
    blocks: list[dict[str, Any]] = []
    norms: dict[str, np.ndarray] = {}
    panels: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for g, rs in groups.items():
        if rej:
            flag = np.array([str(r.get(rej, "")).strip().lower() in ("1", "true", "yes") for r in rs])
            keep = flag if rej.lower() in ("inlier", "used") else ~flag
            rs = [r for r, k in zip(rs, keep) if k]
        if dx and dy:
            d = np.array([[num(r, dx), num(r, dy)] for r in rs])
            norms[g] = np.linalg.norm(d, axis=1)
            if x and y:
                xy = np.array([[num(r, x), num(r, y)] for r in rs])
                ok = np.isfinite(xy).all(1) & np.isfinite(d).all(1)
                panels[g] = (xy[ok], d[ok])
        elif rn:
            norms[g] = np.array([num(r, rn) for r in rs])
    if norms:
        left_out = n_all - len(rows)
        blocks.append(figure("Reprojection residuals per camera", rp.histogram(norms, "residual norm, px"),
                             caption=f"from {path.name}" + (f"; {left_out} rejected observations left out"
                                                             if status or rej else "")))
        blocks.append(table("Residual statistics", ["camera", "n", "RMS, px", "median, px", "max, px"],
                            [[g, int(np.isfinite(v).sum()), float(np.sqrt(np.nanmean(v ** 2))), float(np.nanmedian(v)),
                              float(np.nanmax(v))] for g, v in norms.items() if np.isfinite(v).any()]))
    if panels:
        blocks.append(figure("Residual vector field per camera", rp.vector_field(panels, size)))
    if not norms:
        blocks.append(note(f"{path.name}: no residual columns recognised (columns: {', '.join(header)}).", "warn"))
    return blocks


def _pose_records(reg: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per-pose records from registration.json (a dict by pose name, or a list of records with a name)."""
    for k, v in reg.items():
        if "pose" not in k.lower():
            continue
        if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
            return {str(n): x for n, x in v.items()}
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            return {str(x.get("name", x.get("pose", i))): x for i, x in enumerate(v)}
    return {}


def _vec3(rec: dict[str, Any], pattern: str) -> np.ndarray | None:
    for k, v in rec.items():
        if re.search(pattern, k, re.I) and isinstance(v, list) and len(v) == 3 and all(
                isinstance(x, (int, float)) for x in v):
            return np.asarray(v, float)
    return None


def section_registration(ctx: Ctx) -> Section:
    from pipeline.photogrammetry.kinematics import Command, command_to_oskm

    sec = Section("registration", "Registration", SECTION_STAGES["registration"])
    _missing(ctx, sec, ["registration"])
    reg = ctx.src.json("registration")
    m = ctx.manifest
    commanded = {p.name: command_to_oskm(Command(p.az_deg, p.r_mm, p.h_mm)) for p in m.registration.poses}
    measured: dict[str, np.ndarray] = {}
    residuals: dict[str, np.ndarray] = {}
    if reg is not None:
        recs = _pose_records(reg)
        rows = []
        for p in m.registration.poses:
            rec = recs.get(p.name, {})
            res = _vec3(rec, r"resid")
            mea = _vec3(rec, r"meas|gzu.*oskm|oskm|xyz")
            if res is not None:
                residuals[p.name] = res
            if mea is not None:
                measured[p.name] = mea
            norm_v = rec.get("residual_norm_mm", float(np.linalg.norm(res)) if res is not None else None)
            rows.append([p.name, p.az_deg, p.r_mm, p.h_mm] + (res.tolist() if res is not None else [None] * 3)
                        + [norm_v, cell("yes" if rec else "no record", "" if rec else "muted")])
        sec.blocks.append(table("Per-pose GZU residuals", ["pose", "az, deg", "r, mm", "h, mm", "dX, mm", "dY, mm",
                                                          "dZ, mm", "|d|, mm", "in registration.json"], rows))
        extra = set(recs) - set(commanded)
        if extra:
            sec.problems.append(f"registration.json: poses not in the manifest: {', '.join(sorted(extra))}")
        pose_key = next((k for k in reg if "pose" in k.lower()), None)
        skip = [pose_key] if pose_key else []
        for k, v in reg.items():
            if isinstance(v, dict) and v.get("names") and isinstance(v.get("matrix"), list):
                C = np.asarray(v["matrix"], float)
                if C.shape == (len(v["names"]),) * 2:
                    sec.blocks.append(figure(f"Correlation ({k})", rp.correlation_heatmap([str(n) for n in v["names"]], C)))
                    skip.append(k)
        sec.blocks += generic_blocks("registration.json", reg, skip=skip)
    dem_extent = None
    meta = ctx.src.json("dem_meta")
    if meta is not None:
        try:
            dem_extent = rp.grid_extent(meta["origin_mm"], float(meta["cell_mm"]), meta["shape"])
        except (KeyError, TypeError, ValueError):
            pass
    targets = {}
    tj = ctx.src.json("targets")
    if tj is not None:
        for tid, t in (tj.get("targets") or {}).items():
            if isinstance(t, dict) and isinstance(t.get("xyz_oskm"), list):
                targets[str(tid)] = np.asarray(t["xyz_oskm"], float)
    cc = m.lazma.control_command
    lim = m.manipulator.limits
    sec.blocks.append(figure(
        "Registration poses on the working area (top view, OSKM)",
        rp.working_area({"az_deg": lim.az_deg, "r_mm": lim.r_mm}, commanded, measured, residuals, dem_extent,
                        targets, command_to_oskm(Command(cc.az_deg, cc.r_mm, cc.h_mm))),
        caption="Commanded GZU centres of the registration poses, the arm's reach, the DEM grid, targets and "
                "the LAZMA control point."))
    sec.blocks += _stage_figures(ctx, "register_arm")
    return sec


def _grid(meta: dict[str, Any], shape: tuple[int, ...]) -> tuple[tuple[float, float, float, float], float]:
    cell_mm = float(meta["cell_mm"])
    return rp.grid_extent(meta["origin_mm"], cell_mm, shape[:2]), cell_mm


def section_dem(ctx: Ctx) -> Section:
    sec = Section("dem", "DEM", SECTION_STAGES["dem"])
    _missing(ctx, sec, ["dem", "dem_meta", "dem_sigma", "dem_flags", "ortho", "manual_dem", "dem_compare"])
    dem = ctx.src.tif("dem")
    meta = ctx.src.json("dem_meta")
    if dem is not None and meta is not None:
        ext, cell_mm = _grid(meta, dem.shape)
        fin = np.isfinite(dem)
        sec.blocks.append(kv("Grid and coverage", [
            ("frame", meta.get("frame", "oskm")), ("cell, mm", cell_mm), ("shape (rows, cols)", list(dem.shape)),
            ("X range, mm", [ext[0], ext[1]]), ("Y range, mm", [ext[2], ext[3]]),
            ("known cells, %", 100.0 * fin.mean()),
            ("Z min / mean / max, mm", [float(np.nanmin(dem)), float(np.nanmean(dem)), float(np.nanmax(dem))]
             if fin.any() else None)]))
        if fin.any():
            shade = rp.hillshade(dem, cell_mm)
            sec.blocks.append(figure("Hillshade", rp.map_figure(shade, ext, "shaded relief (light from NW, 45°)",
                                                                None, cmap="gray", vmin=0, vmax=1)))
            sec.blocks.append(figure("Height map", rp.map_figure(dem, ext, "height Z, OSKM", "Z_OSKM, mm",
                                                                 cmap="terrain", gray=shade)))
            sec.blocks.append(figure("3D view", rp.surface_views(dem, ext, ctx.opts.surface_cells),
                                     caption="Rendered perspective views of the DEM surface."))
        else:
            sec.blocks.append(note("The DEM has no known cell.", "error"))
        sig = ctx.src.tif("dem_sigma")
        if sig is not None and sig.shape == dem.shape and np.isfinite(sig).any():
            sec.blocks.append(figure("Height uncertainty", rp.map_figure(sig, ext, "predicted σ of Z", "σ_Z, mm",
                                                                         cmap="magma")))
        flags = ctx.src.tif("dem_flags")
        if flags is not None and flags.shape == dem.shape:
            vals, counts = np.unique(flags[np.isfinite(flags)], return_counts=True)
            sec.blocks.append(table("DEM flags", ["flag value", "cells", "share, %"],
                                    [[float(v), int(c), 100.0 * c / flags.size] for v, c in zip(vals, counts)]))
            if 1 < len(vals) <= 32:
                sec.blocks.append(figure("Flag map", rp.map_figure(flags, ext, "DEM flags", "flag value",
                                                                   cmap="tab20")))
        ortho = ctx.src.image(ctx.src.path("ortho"))
        if ortho is not None:
            ox, _ = _grid(meta, ortho.shape)
            sec.blocks.append(figure("Orthoimage", rp.ortho_targets(ortho, ox, {}, ctx.opts.jpeg_quality,
                                                                    title="orthoimage"),
                                     caption="Orthoimage on the DEM grid (row 0 at the smallest Y)."))
        manual = ctx.src.tif("manual_dem")
        if manual is not None:
            if manual.shape == dem.shape:
                diff = dem - manual
                v = diff[np.isfinite(diff)]
                if v.size:
                    sec.blocks.append(figure("Dense − manual DEM", rp.difference_figure(diff, ext)))
                    sec.blocks.append(kv("Dense − manual statistics (mm)", [
                        ("cells compared", int(v.size)), ("mean", float(v.mean())), ("median", float(np.median(v))),
                        ("std", float(v.std())), ("RMS", float(np.sqrt(np.mean(v ** 2)))),
                        ("max |d|", float(np.abs(v).max())), ("95th percentile |d|", float(np.percentile(np.abs(v), 95)))]))
                else:
                    sec.blocks.append(note("The dense and manual DEMs share no known cell.", "warn"))
            else:
                sec.problems.append(f"manual DEM shape {manual.shape} differs from the DEM's {dem.shape}")
    elif dem is not None:
        sec.problems.append("dem.tif exists but dem.json is missing or unreadable: the grid is unknown")
    comp = ctx.src.json("dem_compare")
    if comp is not None:
        sec.blocks += generic_blocks("compare.json", comp)
    if meta is not None:
        sec.blocks += generic_blocks("dem.json", meta, skip=["origin_mm", "cell_mm", "shape", "frame"])
    sec.blocks += _stage_figures(ctx, "build_dem") + _stage_figures(ctx, "build_manual_dem")
    return sec


def target_radius_3s(cov: Any) -> float | None:
    """3·sqrt(largest eigenvalue) of a 3×3 covariance (mm): the predicted 3σ radius."""
    try:
        C = np.asarray(cov, float).reshape(3, 3)
    except (TypeError, ValueError):
        return None
    if not np.isfinite(C).all():
        return None
    return 3.0 * float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (C + C.T)).max(), 0.0)))


def section_targets(ctx: Ctx) -> Section:
    from pipeline.photogrammetry.geometry import Camera, Transform

    sec = Section("targets", "Targets", SECTION_STAGES["targets"])
    _missing(ctx, sec, ["targets"])
    tj = ctx.src.json("targets")
    if tj is None:
        sec.blocks += _stage_figures(ctx, "compute_targets")
        return sec
    targets = {str(k): v for k, v in (tj.get("targets") or {}).items() if isinstance(v, dict)}
    bound = ctx.manifest.requirements.target_error_mm
    rows = []
    for tid, t in targets.items():
        xyz = t.get("xyz_oskm") or [None] * 3
        cov = t.get("cov_oskm")
        sig = np.sqrt(np.clip(np.diag(np.asarray(cov, float).reshape(3, 3)), 0, None)).tolist() if cov else [None] * 3
        r3 = target_radius_3s(cov) if cov else None
        cmd = t.get("command") or {}
        raw = t.get("raw") or {}
        d_raw = (float(np.linalg.norm(np.asarray(xyz, float) - np.asarray(raw["xyz_oskm"], float)))
                 if isinstance(raw, dict) and isinstance(raw.get("xyz_oskm"), list) and None not in xyz else None)
        reach = t.get("reachable")
        rows.append([tid, t.get("source", ""), *xyz, *sig,
                     cell(fmt(r3), "num " + ("pass" if r3 is not None and r3 <= bound else "fail" if r3 else "")),
                     cmd.get("az_deg"), cmd.get("r_mm"), cmd.get("h_mm"),
                     cell("yes" if reach else "no", "pass" if reach else "fail"), d_raw, str(t.get("reason", ""))])
    sec.blocks.append(table("Targets (OSKM, mm; command az deg, r mm, h mm)", [
        "id", "source", "X", "Y", "Z", "σX", "σY", "σZ", "3σ radius", "az", "r", "h", "reachable",
        "|refined − raw|", "reason"], rows,
        note=f"3σ radius = 3·sqrt(largest eigenvalue of cov_oskm); requirement {bound:g} mm."))
    # on the orthoimage
    meta = ctx.src.json("dem_meta")
    ortho = ctx.src.image(ctx.src.path("ortho"))
    on_map = {tid: (np.asarray(t["xyz_oskm"], float),
                    np.asarray(t["cov_oskm"], float).reshape(3, 3)[:2, :2] if t.get("cov_oskm") else None,
                    bool(t.get("reachable"))) for tid, t in targets.items() if isinstance(t.get("xyz_oskm"), list)}
    if meta is not None and on_map:
        shape = ortho.shape if ortho is not None else tuple(meta.get("shape", (1, 1)))
        ext, _ = _grid(meta, shape)
        inside = {k: v for k, v in on_map.items() if ext[0] <= v[0][0] <= ext[1] and ext[2] <= v[0][1] <= ext[3]}
        outside = sorted(set(on_map) - set(inside))
        sec.blocks.append(figure("Targets on the orthoimage", rp.ortho_targets(ortho, ext, inside,
                                                                               ctx.opts.jpeg_quality),
                                 caption=f"outside the DEM grid: {', '.join(outside)}" if outside else ""))
    # on the left survey image
    orient = ctx.src.json("orientation")
    reg = ctx.src.json("registration")
    left = ctx.src.image(ctx.src.path("session:survey/left.png"))
    if orient is not None and left is not None and targets:
        cam = Camera.from_json(orient["cameras"]["left"])
        osk_to_left = Transform.from_json(orient["osk_to_left"], "osk", "left")
        R_osk_oskm = (np.asarray(reg["osk_to_oskm"]["R"], float) if reg is not None and "osk_to_oskm" in reg else None)
        on_img = {}
        for tid, t in targets.items():
            if not isinstance(t.get("xyz_osk"), list):
                continue
            X = np.asarray(t["xyz_osk"], float)
            uv = cam.project(X[None], osk_to_left)[0]
            cov_px = None
            if t.get("cov_oskm") and R_osk_oskm is not None:
                C = R_osk_oskm.T @ np.asarray(t["cov_oskm"], float).reshape(3, 3) @ R_osk_oskm   # OSKM → OSK
                J = np.stack([(cam.project((X + e)[None], osk_to_left)[0] - cam.project((X - e)[None], osk_to_left)[0])
                              / 0.2 for e in np.eye(3) * 0.1], axis=1)
                cov_px = J @ C @ J.T
            if np.isfinite(uv).all() and -0.5 <= uv[0] < left.shape[1] and -0.5 <= uv[1] < left.shape[0]:
                on_img[tid] = (uv, cov_px, bool(t.get("reachable")))
        if on_img:
            sec.blocks.append(figure("Targets on the left survey image",
                                     rp.image_targets(left, on_img, ctx.opts.max_image_px, ctx.opts.jpeg_quality),
                                     caption="xyz_osk projected with the oriented left camera; 3σ ellipses "
                                             "propagated from cov_oskm."))
        else:
            sec.blocks.append(note("No target projects into the left survey image.", "warn"))
    elif left is None:
        sec.missing.append("survey/left.png")
    sec.blocks += generic_blocks("targets.json", {k: v for k, v in tj.items() if k != "targets"})
    sec.blocks += _stage_figures(ctx, "compute_targets")
    return sec


def _find_matches(lz: dict[str, Any]) -> np.ndarray | None:
    """(N, 4) ``x_ref, y_ref, x_ctl, y_ctl`` px from a key of lazma.json naming matches, when present."""
    for k, v in lz.items():
        if "match" not in k.lower():
            continue
        try:
            if isinstance(v, dict):
                a = [np.asarray(x, float) for x in v.values() if isinstance(x, list)]
                if len(a) >= 2 and a[0].ndim == 2 and a[0].shape == a[1].shape and a[0].shape[1] == 2:
                    return np.hstack([a[0], a[1]])
            elif isinstance(v, list) and v:
                if isinstance(v[0], dict):
                    vals = [[np.ravel(np.asarray(x, float)) for x in r.values() if isinstance(x, list)] for r in v]
                    arr = np.array([np.concatenate(r)[:4] for r in vals if sum(len(x) for x in r) >= 4])
                else:
                    arr = np.asarray(v, float).reshape(len(v), -1)
                if arr.ndim == 2 and arr.shape[1] >= 4:
                    return arr[:, :4]
        except (TypeError, ValueError):
            continue
    return None


def section_lazma(ctx: Ctx) -> Section:
    sec = Section("lazma", "LAZMA alignment", SECTION_STAGES["lazma"])
    _missing(ctx, sec, ["lazma"])
    lz = ctx.src.json("lazma")
    m = ctx.manifest
    bound = m.requirements.lazma_error_mm
    folder = ctx.src.path("session:lazma")
    ref = ctx.src.image(folder / "reference_left.png") if folder is not None else None
    ctl = ctx.src.image(folder / "control_left.png") if folder is not None else None
    if folder is None:
        sec.missing.append("session lazma/ images")
    cc = m.lazma.control_command
    if lz is not None:
        off = lz.get("offset_oskm_mm")
        sig = lz.get("sigma_mm")
        fc = lz.get("final_command") or {}
        sig_f = float(sig) if isinstance(sig, (int, float)) else None
        rows = [["control command", cc.az_deg, cc.r_mm, cc.h_mm], ["final command", fc.get("az_deg"),
                                                                    fc.get("r_mm"), fc.get("h_mm")]]
        sec.blocks.append(table("Commands", ["", "az, deg", "r, mm", "h, mm"], rows))
        sec.blocks.append(kv("Alignment", [
            ("image shift (control − reference), px", lz.get("image_shift_px")),
            ("offset of the GZU from the window centre (dX, dY), mm", off),
            ("|offset|, mm", float(np.hypot(*off[:2])) if isinstance(off, list) and len(off) >= 2 else None),
            ("predicted σ, mm", sig_f), ("predicted 3σ, mm", 3 * sig_f if sig_f is not None else None),
            ("requirement, mm", bound)]))
        if isinstance(off, list) and len(off) >= 2:
            sec.blocks.append(figure("Offset vector at the control point",
                                     rp.offset_figure(np.asarray(off[:2], float), sig_f, bound)))
    if ref is not None and ctl is not None:
        shift = None
        if lz is not None and isinstance(lz.get("image_shift_px"), list) and len(lz["image_shift_px"]) >= 2:
            shift = np.asarray(lz["image_shift_px"][:2], float)
        roi = m.lazma.gzu_roi_px
        if roi is None and lz is not None:
            roi = next((v for k, v in lz.items() if "roi" in k.lower() and isinstance(v, list) and len(v) == 4), None)
        h, w = ref.shape[:2]
        if roi is None:
            roi = [w // 4, h // 4, 3 * w // 4, 3 * h // 4]
            sec.blocks.append(note("No GZU box is known (lazma.gzu_roi_px): the crops show the image centre.", "warn"))
        x0, y0, x1, y1 = (float(v) for v in roi)
        s = shift if shift is not None else np.zeros(2)
        cbox = (x0 + s[0], y0 + s[1], x1 + s[0], y1 + s[1])

        def crop(img: np.ndarray, box: Sequence[float]) -> tuple[np.ndarray, tuple[int, int]]:
            mx = 0.4 * (box[2] - box[0]) + 10
            my = 0.4 * (box[3] - box[1]) + 10
            a = int(max(0, math.floor(box[0] - mx)))
            b = int(max(0, math.floor(box[1] - my)))
            c = int(min(img.shape[1], math.ceil(box[2] + mx) + 1))
            d = int(min(img.shape[0], math.ceil(box[3] + my) + 1))
            return img[b:d, a:c], (a, b)

        rc, ro = crop(ref, (x0, y0, x1, y1))
        kc, ko = crop(ctl, cbox)
        if rc.size and kc.size:
            matches = _find_matches(lz) if lz is not None else None
            sec.blocks.append(figure("Reference and control crops", rp.lazma_figure(
                rc, kc, (x0, y0, x1, y1), cbox, ro, ko, matches, shift, ctx.opts.jpeg_quality),
                caption=(f"{len(matches)} matched features" if matches is not None else
                         "lazma.json lists no matched features") + "; the arrow is the measured image shift."))
        else:
            sec.problems.append("the GZU box lies outside the LAZMA images")
    if lz is not None:
        sec.blocks += generic_blocks("lazma.json", lz, skip=["image_shift_px", "offset_oskm_mm", "final_command",
                                                              "sigma_mm"] + [k for k in lz if "match" in k.lower()])
    sec.blocks += _stage_figures(ctx, "align_lazma")
    return sec


BUILDERS: list[tuple[str, str, Callable[[Ctx], Section]]] = [
    ("summary", "Summary", section_summary),
    ("detection", "Detection", section_detection),
    ("orientation", "Orientation", section_orientation),
    ("registration", "Registration", section_registration),
    ("dem", "DEM", section_dem),
    ("targets", "Targets", section_targets),
    ("lazma", "LAZMA alignment", section_lazma),
]


def build_sections(ctx: Ctx) -> list[Section]:
    """Every section; a builder that raises yields a section that says so (the page is still written)."""
    out = []
    for sid, title, fn in BUILDERS:
        try:
            sec = fn(ctx)
        except Exception as exc:   # the report is written whatever happens; the error is shown on it
            sec = Section(sid, title, SECTION_STAGES.get(sid, []))
            sec.problems.append(f"this section could not be drawn: {exc.__class__.__name__}: {exc}")
        if sec.problems:
            sec.status = "partial" if sec.blocks else "failed"
        elif sec.missing and sec.status == "ok":
            sec.status = "partial" if any(b["kind"] in ("figure", "table", "gallery") for b in sec.blocks) else "missing"
        for st in sec.stages:
            info = ctx.run.stages.get(st, {})
            if info.get("status") == "failed":
                sec.status = "failed"
        out.append(sec)
    return out


# --------------------------------------------------------------------------- rendering


def jinja_env():
    """The report templates (``reports/``), autoescape on for every template."""
    import jinja2

    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(REPORTS_DIR)), autoescape=True,
                              undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def render_report(session: Any, inputs: Mapping[str, Path], opts: ReportOptions = ReportOptions()) -> tuple[str, list[str]]:
    """The report HTML and the list of problems met (one line each).

    Parameters
    ----------
    session : pipeline.session.manifest.Session
        The session (manifest and warnings).
    inputs : mapping artifact name → Path
        The available inputs (``orientation``, ``dem``, …, ``metrics`` folder, ``run`` JSON,
        ``evaluation`` JSON, ``session:survey/left.png``, ``session:lazma``); absent ones are missing.
    """
    src = Sources(inputs)
    run = Run(src.json("run") or {})
    ctx = Ctx(src, run, {k: v for k, v in src.metrics().items() if k != "render_report"}, session.manifest, opts,
              list(session.warnings))
    sections = build_sections(ctx)
    for n in ("run",):
        if src.path(n) is None:
            sections[0].missing.append("run record (run.json): stage statuses unknown")
    problems = list(dict.fromkeys(src.problems + [f"{s.title}: {p}" for s in sections for p in s.problems]))
    m = session.manifest
    css = (REPORTS_DIR / "report.css").read_text(encoding="utf-8")
    html = jinja_env().get_template("report.html.j2").render(
        session_id=m.id, description=m.description, sections=sections, failure=run.failure,
        problems=problems, css=css, version=__version__,
        generated=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        requirements=m.requirements, stages=run.stages)
    return html, problems


def write_report(session: Any, inputs: Mapping[str, Path], out: Path,
                 opts: ReportOptions = ReportOptions()) -> list[str]:
    """Render the report and write it atomically to ``out``; return the problems met."""
    html, problems = render_report(session, inputs, opts)
    atomic_write_text(Path(out), html)
    return problems
