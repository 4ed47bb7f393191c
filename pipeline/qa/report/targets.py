"""Section of ``compute_targets``: the targets with the verdict ``compute_targets`` wrote for
each, on the left survey image and on the orthoimage with their 3σ circles, and the target
explorer."""

from __future__ import annotations

import numpy as np

from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Section, cell, details, figure, no_figure, raw_json, row, table
from pipeline.qa.report.explorer import explorer_block
from pipeline.qa.report.inputs import Ctx


def section_targets(ctx: Ctx) -> Section:
    sec = Section("targets", "Targets and arm commands", [ctx.producer("targets") or ""])
    ctx.missing(sec, ["targets"])
    tg = ctx.src.artifact("targets")
    if tg is None:
        return sec
    bound = tg.requirement_mm if tg.requirement_mm is not None else ctx.manifest.requirements.target_error_mm
    n_pass = sum(1 for t in tg.targets.values() if t.verdict == "pass")
    n_reach = sum(1 for t in tg.targets.values() if t.reachable)
    sec.reading = (f"{len(tg.targets)} targets, {n_reach} reachable, {n_pass} within {bound:g} mm (predicted 3σ "
                   "placement radius); commands compensate the registration's radial kinematic error.")
    rows = []
    for tid, t in tg.targets.items():
        c = t.command
        rows.append([tid, t.source, cell(t.verdict.upper() if t.verdict else "—",
                                         {"pass": "pass", "fail": "fail"}.get(t.verdict or "", "muted"),
                                         t.verdict or ""),
                     *(t.xyz_oskm or [None] * 3), t.placement_radius_3sigma_mm,
                     c.az_deg if c else None, c.r_mm if c else None, c.h_mm if c else None,
                     cell("yes" if t.reachable else "no", "pass" if t.reachable else "fail"),
                     cell(t.reason or "", "muted")])
    sec.blocks.append(table("Targets (OSKM mm; command az deg, r mm, h mm)", [
        "id", "source", "verdict", "X", "Y", "Z", "3σ placement, mm", "az", "r", "h", "reachable", "reason"], rows,
        id="targets-table",
        note=f"verdict from targets.json (compute_targets): pass when reachable and the 3σ placement radius "
             f"(3·sqrt(trace(placement_cov_oskm))) is within {bound:g} mm."))
    figs = []
    orient = ctx.src.artifact("orientation")
    reg = ctx.src.artifact("registration")
    left = ctx.src.image(ctx.src.path("session:survey/left.png"))
    if orient is not None and left is not None:
        cam = Camera.from_json(orient.cameras.left.model_dump(exclude_none=True))
        o2l = Transform.from_json(orient.osk_to_left.model_dump(), "osk", "left")
        R = np.asarray(reg.osk_to_oskm.R, float) if reg is not None else None
        on_img = {}
        for tid, t in tg.targets.items():
            if t.xyz_osk is None:
                continue
            X = np.asarray(t.xyz_osk, float)
            uv = cam.project(X[None], o2l)[0]
            cov_px = None
            if t.cov_oskm is not None and R is not None:
                C = R.T @ np.asarray(t.cov_oskm, float) @ R
                J = np.stack([(cam.project((X + e)[None], o2l)[0] - cam.project((X - e)[None], o2l)[0]) / 0.2
                              for e in np.eye(3) * 0.1], axis=1)
                cov_px = J @ C @ J.T
            if np.isfinite(uv).all() and -0.5 <= uv[0] < left.shape[1] and -0.5 <= uv[1] < left.shape[0]:
                on_img[tid] = (uv, cov_px, bool(t.reachable))
        if on_img:
            figs.append(figure("On the left survey image",
                               rp.image_targets_cv(left, on_img, 560, ctx.opts.jpeg_quality),
                               "xyz_osk projected with the oriented left camera; 3σ ellipses of the position, px. "
                               "Green = reachable."))
        else:
            figs.append(no_figure("On the left survey image", "no target projects into the image"))
    else:
        figs.append(no_figure("On the left survey image", "orientation.json or survey/left.png is missing"))
    meta = ctx.src.artifact("dem_meta")
    ortho = ctx.src.grid_image("ortho")
    if meta is not None:
        ext = meta.extent()
        pts = {tid: (np.asarray(t.xyz_oskm[:2], float), t.placement_radius_3sigma_mm, t.verdict or "")
               for tid, t in tg.targets.items() if t.xyz_oskm is not None
               and ext[0] <= t.xyz_oskm[0] <= ext[1] and ext[2] <= t.xyz_oskm[1] <= ext[3]}
        if pts:
            figs.append(figure("On the orthoimage", rp.ortho_circles_cv(ortho, tuple(meta.shape), ext, pts, 560,
                                                                        ctx.opts.jpeg_quality),
                               "Circles: predicted 3σ placement radius, mm (green pass, red fail, orange "
                               "unreachable)."))
        else:
            figs.append(no_figure("On the orthoimage", "no target lies on the DEM grid"))
    else:
        figs.append(no_figure("On the orthoimage", "dem/dem.json is missing"))
    sec.blocks.append(row(*figs))
    ex = explorer_block(ctx, tg)
    if ex is not None:
        sec.blocks.append(ex)
    else:
        sec.blocks.append(no_figure("Target explorer", "it needs dem/dem.tif, dem/dem.json and targets.json"))
    sec.blocks.append(details("Raw targets.json", [raw_json("targets.json", lambda: tg.model_dump(exclude_unset=True),
                               path=ctx.src.path("targets"))]))
    return sec
