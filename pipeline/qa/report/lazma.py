"""Section of ``align_lazma``: reference and control crops with the matched region and the
offset arrow; the offset against the requirement."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Block, Section, details, figure, fmt, no_figure, raw_json, row, table
from pipeline.qa.report.inputs import Ctx


def section_lazma(ctx: Ctx) -> Section:
    sec = Section("lazma", "LAZMA-LR alignment", [ctx.producer("lazma") or ""])
    ctx.missing(sec, ["lazma"])
    lz = ctx.src.artifact("lazma")
    m = ctx.manifest
    bound = m.requirements.lazma_error_mm
    folder = ctx.src.path("session:lazma")
    ref = ctx.src.image(folder / "reference_left.png") if folder is not None else None
    ctl = ctx.src.image(folder / "control_left.png") if folder is not None else None
    figs = []
    if lz is not None:
        off = np.asarray(lz.offset_oskm_mm[:2], float)
        sec.reading = (f"GZU {fmt(float(np.hypot(*off)))} mm from the window centre at the control point "
                       f"(predicted 3σ {fmt(lz.radius_3sigma_mm)} mm, {lz.n_inliers} inlier matches, method "
                       f"{lz.method}); the final command moves it by −offset.")
        if lz.control_command_confirmed_mm is not None:
            sec.reading += (f" The final command holds only if the control image was taken at control_command: "
                            f"the images confirm that command to within {fmt(lz.control_command_confirmed_mm)} mm "
                            f"({lz.control_command_check}); an error of it below that is not seen and passes into "
                            "the final command whole.")
        elif lz.control_command is not None:
            sec.reading += (" No check could place the GZU absolutely in the control image: control_command is "
                            "taken as the command the control image was taken at, unchecked.")
        if lz.surfaces:
            sec.reading += (" Points used: " + ", ".join(f"{n} on {k}" if k != "own height" else f"{n} at their own "
                                                         "heights" for k, n in lz.surfaces.items()) + ".")
    if ref is not None and ctl is not None:
        roi = lz.roi_px if lz is not None and lz.roi_px else m.lazma.gzu_roi_px
        h, w = ref.shape[:2]
        if roi is None:
            roi = [w // 4, h // 4, 3 * w // 4, 3 * h // 4]
        x0, y0, x1, y1 = (float(v) for v in roi)
        s = np.asarray(lz.image_shift_px[:2], float) if lz is not None else np.zeros(2)
        cbox = (x0 + s[0], y0 + s[1], x1 + s[0], y1 + s[1])

        def crop(img: np.ndarray, box) -> tuple[np.ndarray, tuple[int, int]]:
            mx, my = 0.4 * (box[2] - box[0]) + 10, 0.4 * (box[3] - box[1]) + 10
            a, b = int(max(0, math.floor(box[0] - mx))), int(max(0, math.floor(box[1] - my)))
            c = int(min(img.shape[1], math.ceil(box[2] + mx) + 1))
            d = int(min(img.shape[0], math.ceil(box[3] + my) + 1))
            return img[b:d, a:c], (a, b)

        rc, ro = crop(ref, (x0, y0, x1, y1))
        kc, ko = crop(ctl, cbox)
        mp = lz.matched_points if lz is not None else None
        matches = (np.hstack([np.asarray(mp.reference_px, float), np.asarray(mp.control_px, float)])
                   if mp is not None and mp.reference_px else None)
        if rc.size and kc.size:
            figs.append(figure("Reference and control crops", rp.lazma_figure(
                rc, kc, (x0, y0, x1, y1), cbox, ro, ko, matches, s if lz is not None else None,
                ctx.opts.jpeg_quality, mp.surface if mp is not None else None),
                "Box: the matched GZU region (roi_px) in the reference, moved by the measured shift in the control; "
                f"lines: {len(matches) if matches is not None else 0} matched features (a subsample; colour: the "
                "surface each is taken on: green the top face, orange its own fitted height, magenta an arm mark); "
                "arrow: the image shift."))
        else:
            sec.problems.append("the GZU box lies outside the LAZMA images")
    else:
        figs.append(no_figure("Reference and control crops", "lazma/reference_left.png or control_left.png is "
                                                             "missing"))
    if lz is not None:
        figs.append(figure("Offset at the control point", rp.offset_figure(off, lz.sigma_mm, bound),
                           f"GZU minus window centre, OSKM mm; green circle: the {bound:g} mm requirement."))
    if figs:
        sec.blocks.append(row(*figs))
    if lz is not None:
        cc = m.lazma.control_command
        fc = lz.final_command
        folded = [table("Commands", ["", "az, deg", "r, mm", "h, mm"],
                        [["control", cc.az_deg, cc.r_mm, cc.h_mm], ["final", fc.az_deg, fc.r_mm, fc.h_mm]]),
                  raw_json("lazma.json", lambda: lz.model_dump(exclude_unset=True),
                               path=ctx.src.path("lazma"))]
        sec.blocks.append(_sigma_table(lz))
        sec.blocks.append(details("Commands, raw lazma.json", folded))
    return sec


def _sigma_table(lz: Any) -> Block:
    """The offset's σ by source and the methods' offsets (what lazma.json holds)."""
    rows = []
    for name, mm in (lz.methods or {}).items():
        if isinstance(mm, dict) and "offset_oskm_mm" in mm:
            o = mm["offset_oskm_mm"]
            rows.append([name, fmt(float(o[0])), fmt(float(o[1])), fmt(mm.get("sigma_match_mm")),
                         mm.get("n_used", mm.get("n_marks", ""))])
        elif isinstance(mm, dict):
            rows.append([name, "", "", "", mm.get("error", "")])
    sysr = [[k, fmt(v)] for k, v in (lz.systematic_mm or {}).items()]
    blocks = [table("Methods: offset (OSKM mm) and matching σ (mm)", ["method", "dx", "dy", "σ match", "points"], rows)]
    if sysr:
        blocks.append(table("Systematic σ of the offset, mm per axis, by source (in the σ)", ["source", "σ"], sysr))
    return details("Methods and the σ's systematic part", blocks)
