"""Section of ``detect_marks``: the detections on a thumbnail of every image; counts and the
detections refused (with reasons) folded."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

from pipeline.common.workers import worker_count
from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Section, cell, details, fmt, gallery, no_figure, raw_json, table
from pipeline.qa.report.inputs import Ctx, decode_image


def section_detection(ctx: Ctx) -> Section:
    arts = ["detections", "marks_overlays"]
    sec = Section("detection", "Detection of dots and arm marks", sorted({ctx.producer(a) or "" for a in arts}))
    ctx.missing(sec, arts)
    det = ctx.src.artifact("detections")
    expected = sorted(ctx.manifest.manipulator.marks_pskm_mm)
    folder = ctx.src.path("marks_overlays")
    if det is not None:
        cal = [d for d in det.images.values() if d.kind == "calibration"]
        reg = [d for d in det.images.values() if d.kind == "registration"]
        n_marks = sum(len(d.arm_marks) for d in reg)
        refused = [(rel, r) for rel, d in det.images.items() for r in d.rejected]
        boards_refused = [(rel, b, bd) for rel, d in det.images.items() for b, bd in d.boards.items()
                          if not bd.accepted]
        sec.reading = (f"{sum(d.n_dots for d in cal)} dots on {len(cal)} calibration images "
                       f"(fewest {min((d.n_dots for d in cal), default=0)} per image); "
                       f"{n_marks} of {len(expected) * len(reg)} arm marks on {len(reg)} registration images; "
                       f"{len(refused)} detections and {len(boards_refused)} boards refused.")
        items = []
        if folder is not None:
            shown = list(det.images.items())[: ctx.opts.max_overlays]

            def thumb(d: Any) -> tuple[str | None, str | None]:
                """The overlay's thumbnail (decoded, resized, encoded: OpenCV, without the GIL)."""
                img, problem = decode_image(folder / d.overlay, ctx.opts.thumb_px) if d.overlay else (None, None)
                return (rp.image_uri(img, ctx.opts.thumb_px, ctx.opts.jpeg_quality) if img is not None else None,
                        problem)

            n = worker_count(len(shown))
            if n > 1:
                with ThreadPoolExecutor(n) as ex:
                    thumbs = list(ex.map(thumb, [d for _, d in shown]))
            else:
                thumbs = [thumb(d) for _, d in shown]
            for (rel, d), (uri, problem) in zip(shown, thumbs):     # problems listed in the images' order
                if problem:
                    ctx.src.problems.append(problem)
                if uri is None:
                    continue
                lost = [k for k in expected if k not in d.arm_marks] if d.kind == "registration" else []
                what = (f"{d.n_dots} dots" if d.kind == "calibration" else
                        f"marks {', '.join(sorted(d.arm_marks)) or 'none'}" + (f" — MISSING {', '.join(lost)}"
                                                                             if lost else ""))
                items.append((uri, f"{rel}: {what}"))
        if items:
            sec.blocks.append(gallery("Detections on each image (dots: green, refused: orange, marks: magenta)",
                                      items))
        else:
            sec.blocks.append(no_figure("Detections on each image", "no overlay image was written"))
        boards = sorted({b for d in cal for b in d.boards})
        rows = []
        for rel, d in det.images.items():
            r = [rel]
            for b in boards:
                bd = d.boards.get(b)
                r.append(cell("—", "muted") if bd is None else
                         cell(fmt(bd.n_dots) if bd.accepted else f"refused ({bd.reason or ''})",
                              "num" if bd.accepted else "fail"))
            lost = [k for k in expected if k not in d.arm_marks]
            r.append(cell("" if d.kind == "calibration" else
                          (", ".join(sorted(d.arm_marks)) + (f" (missing {', '.join(lost)})" if lost else "")),
                          "fail" if d.kind == "registration" and lost else ""))
            r.append(len(d.rejected))
            rows.append(r)
        folded = [table("Per image and board", ["image"] + boards + ["arm marks", "refused"], rows)]
        if refused:
            folded.append(table(f"Refused detections ({len(refused)})", ["image", "kind", "what", "reason"],
                                [[rel, r.kind or "", fmt({k: v for k, v in r.model_dump(exclude_none=True).items()
                                                          if k not in ("kind", "reason")}), r.reason]
                                 for rel, r in refused[:500]]))
        folded.append(raw_json("detections.json", lambda: det.model_dump(exclude_unset=True),
                               path=ctx.src.path("detections")))
        sec.blocks.append(details("Counts per image, refused detections, raw detections.json", folded))
    return sec
