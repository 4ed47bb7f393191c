"""Stage ``align_lazma``: the final command that puts the GZU over the LAZMA-LR window centre.

Reads the two left images of ``lazma/`` (reference: GZU over the window centre; control:
GZU at ``lazma.control_command``), ``orientation.json`` and ``registration.json``; writes
``lazma.json`` (SESSION_FORMAT.md): ``image_shift_px``, ``offset_oskm_mm``,
``final_command``, ``sigma_mm`` (RMS radius of the predicted horizontal placement error),
plus the alignment's method, geometry model, point counts and a subsample of the points.

Two methods measure the GZU's motion between the images: the direct (intensity-based) one,
which needs no distinctive corners (``pipeline.lazma.direct_flow``: change mask, masked NCC,
ECC, patch Lucas–Kanade), and SIFT (at least ``min_inliers`` consistent matches); both go
through the same OSKM geometry (``pipeline.lazma.fit_motion``: a horizontal rigid motion,
the points that move as the top face does). The direct one gives the command; SIFT, when it
finds enough matches, checks it, and a disagreement beyond ``max_disagreement_sigma`` of
their σ is exit 2. A GZU that is not visible enough (hidden, out of frame, saturated, too
few aligned patches) or an implausible motion is exit 2 with the reason, never a command.
Verdict ``lazma``: pass when 3σ ≤ ``requirements.lazma_error_mm``.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.artifacts import Lazma, write_artifact
from pipeline.common.errors import ConfigError, StageFailure
from pipeline.common.images import read_gray
from pipeline.common.seeding import seed_opencv
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.kinematics import Command, design_pskm_to_oskm
from pipeline.photogrammetry.checks import warnings_of
from pipeline.photogrammetry.lazma import (
    MotionFit,
    PatchFlow,
    combine_with_marks,
    lazma_marks,
    marks_search_box,
    method_check,
    systematic_parts,
    direct_flow,
    final_command,
    fit_motion,
    geometry_at_heights,
    gzu_search,
    match_gzu,
    roi_from_difference,
)
from pipeline.photogrammetry.propagation import chain_covariance, chain_state, radius_sigma
from pipeline.photogrammetry.rig import Registration, Rig, load_registration, load_rig
from pipeline.photogrammetry.targets import realized_point


class Params(StageParams):
    """Parameters of ``align_lazma``."""

    min_inliers: int = 20
    """Fewest consistent SIFT matches for the SIFT cross-check to count."""
    ransac_px: float = 1.0
    """RANSAC threshold of the SIFT image similarity, px."""
    min_patches: int = 12
    """Fewest aligned GZU patches (direct method)."""
    patch_mm: float = 10.0
    """Patch size of the direct method, mm on the top face."""
    block_mm: float = 30.0
    """Blocks (mm on the top face) within which the points' errors are taken as correlated
    (the cluster-robust covariance of the motion, when larger than the plain one)."""
    systematic_mm: float = 0.1
    """Floor of the systematic σ (mm, per axis) of the offset that more points do not reduce
    (on the GZU variants, bench/scenes/gzu_*.yaml, the misses stay at 0.2–0.3 mm from 1024 to
    2048 px); the errors the alignment's own consistency shows are added to it
    (``pipeline.lazma.systematic_parts``)."""
    geometry: str = "top_plane"
    """OSKM geometry of the points: ``top_plane`` (the points that move as the top face does,
    by RANSAC, the rest set aside) or ``heights`` (then a height per point, the top face held
    at its height; needs motions of tens of mm to resolve heights)."""
    sift_check: bool = True
    """Also run SIFT on the same images and refuse when it disagrees with the direct method."""
    max_disagreement_sigma: float = 4.5
    """The direct and SIFT offsets may differ by at most this many σ of their difference."""
    max_offset_mm: float = 40.0
    """A GZU offset from the window centre larger than this is implausible (exit 2); the image
    search covers motions up to 1.25 × this."""
    max_rotation_deg: float = 5.0
    """A GZU rotation between the images larger than this is implausible (exit 2)."""
    max_fit_rms_mm: float = 0.5
    """An RMS residual of the rigid fit (px along what each point measures, in mm on the top face)
    larger than this is implausible."""
    gzu_radius_mm: float = 65.0
    """The GZU is sought within this horizontal radius (mm) of its axis (plus ``max_offset_mm``),
    between its bottom and top heights, around where the design pose of the control command puts it."""
    n_points_saved: int = 40
    """Points written to lazma.json (a subsample)."""
    marks: bool = True
    """Use the arm marks seen in both LAZMA images (their heights known from the manifest) as
    points of known height: the GZU's points then each get the top face's height or their own
    (``pipeline.lazma.combine_with_marks``)."""
    gzu_radius_marks_mm: float = 130.0
    """``gzu_radius_mm`` when at least two marks are seen in both images (the points need not
    be on the top face then, so the search region may hold all of a large top face)."""
    max_method_sigma: float = 3.0
    """Two methods (marks alone, the GZU points alone, SIFT) farther apart than this many σ of
    their difference: a warning; their difference enters the σ's systematic part anyway."""


def _z(control: Command, manip, which: str) -> float:
    """Height (mm, OSKM) of the GZU top face (``gzu_top_pskm_mm``) or bottom
    (``gzu_center_pskm_mm``) at the control point under the design PSKM pose."""
    T = design_pskm_to_oskm(control, np.asarray(manip.gzu_center_pskm_mm, float))
    return float(T.apply(np.asarray(getattr(manip, which), float))[2])


def _summary(fit: MotionFit, n_points: int) -> dict:
    s = math.sqrt(max(float(np.trace(fit.cov_offset_mm)), 0.0))
    return {"offset_oskm_mm": fit.geometry.offset_mm, "sigma_match_mm": s,
            "rotation_deg": math.degrees(fit.geometry.theta_rad), "n_points": n_points,
            "n_used": int(fit.used.sum()), "residual_scale": fit.scale, "geometry_model": fit.model}


def run(ctx: StageContext) -> StageResult:
    """Align the GZU between the LAZMA images and compute the final command."""
    seed_opencv(ctx.seed)
    params: Params = ctx.params
    if params.geometry not in ("top_plane", "heights"):
        raise ConfigError("align_lazma.geometry", f"{params.geometry!r} is not top_plane or heights")
    m = ctx.session.manifest
    control = m.lazma.control_command.command()
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    state = chain_state(rig, reg)
    rels = ctx.session.lazma_images()
    ref = read_gray(ctx.session.path(rels["reference"]), rels["reference"])
    ctl = read_gray(ctx.session.path(rels["control"]), rels["control"])
    if ref.shape != ctl.shape:
        raise StageFailure(rels["control"], f"image size {ctl.shape} differs from the reference's {ref.shape}")
    man = m.manipulator
    centres = np.array([a.center for a in man.marks_pskm_mm.values()], float)
    mbox = marks_search_box(ref.shape, control, reg, rig, np.asarray(man.gzu_center_pskm_mm, float), centres,
                            max(a.size_mm for a in man.marks_pskm_mm.values()), params.max_offset_mm)
    marks = lazma_marks(ref, ctl, rig.left, {n: (a.id, np.asarray(a.center, float)) for n, a in
                                            man.marks_pskm_mm.items()} if params.marks and mbox else {},
                        man.dictionary, control, np.asarray(man.gzu_center_pskm_mm, float), box=mbox)
    radius = params.gzu_radius_marks_mm if len(marks.names) >= 2 else params.gzu_radius_mm
    search = gzu_search(ref.shape, control, reg, rig, man.gzu_center_pskm_mm, man.gzu_top_pskm_mm,
                        radius, params.max_offset_mm)
    z_top = _z(control, man, "gzu_top_pskm_mm")
    z_bottom = _z(control, man, "gzu_center_pskm_mm")
    heights = params.geometry == "heights"
    flow = direct_flow(ref, ctl, search, params.patch_mm, params.min_patches)
    init = flow.uv_ref @ flow.init[:, :2].T + flow.init[:, 2]
    block = params.block_mm * search.px_per_mm
    direct = fit_motion(flow.uv_ref, flow.uv_ctl, flow.info, rig, reg, control, z_top, z_bottom, heights=heights,
                        init_ctl=init, block_px=block)
    comb = combine_with_marks(flow, marks, direct, rig, reg, control, z_top)
    fit, pts = comb.fit, comb.points
    methods: dict = {"direct": {"method": flow.method, **_summary(direct, len(flow.uv_ref)),
                                "n_candidates": flow.n_candidates, "n_static": flow.n_static,
                                "final_command": final_command(direct.geometry, control, reg).to_json()}}
    if comb.marks_only is not None:
        methods["marks"] = {"method": "arm marks at their known heights", **comb.marks_only}
        methods["combined"] = {"method": pts.method, **_summary(fit, len(pts.uv_ref))}
    elif params.marks:
        methods["marks"] = {"error": f"{len(marks.names)} arm marks seen in both images (< 2): "
                                     + "; ".join(f"{k} {v}" for k, v in marks.missing.items())}
    warnings: list[str] = []
    agreement: dict | None = None
    if params.sift_check:
        methods["sift"], agreement = _sift_check(ref, ctl, m, search, rig, reg, control, z_top, z_bottom, heights,
                                                 fit, params, int(ctx.rng(5).integers(0, 2 ** 31 - 1)), block,
                                                 float(np.median(np.linalg.norm(flow.uv_ctl - flow.uv_ref, axis=1))),
                                                 marks)
        if agreement is not None and not agreement["agree"]:
            a, b = fit.geometry.offset_mm, methods["sift"]["offset_oskm_mm"]
            raise StageFailure("lazma", f"the GZU alignment methods disagree: direct offset ({a[0]:.2f}, "
                                        f"{a[1]:.2f}) mm, SIFT ({b[0]:.2f}, {b[1]:.2f}) mm, "
                                        f"{agreement['distance_sigma']:.1f} σ apart "
                                        f"(> {params.max_disagreement_sigma:g})")
    final_rec = {"offset_oskm_mm": fit.geometry.offset_mm, "cov_offset_mm": fit.cov_offset_mm}
    sys_parts, halves = systematic_parts(comb, rig, reg, control, params.systematic_mm, methods.get("sift"))
    files = [rels["reference"], rels["control"]]
    checks = [
        method_check("align_lazma.marks_vs_points", "the GZU's offset from the arm marks alone (known heights) "
                     "against the GZU's own points alone (at the heights the fit gave them)", comb.marks_only,
                     comb.points_only, params.max_method_sigma, files,
                     "fewer than two arm marks seen in both LAZMA images, or fewer than three GZU points"),
        method_check("align_lazma.direct_top_face_vs_marks", "the direct method with every point on the top face "
                     "against the arm marks alone: points kept as top-face points that are not on it",
                     {"offset_oskm_mm": direct.geometry.offset_mm, "cov_offset_mm": direct.cov_offset_mm},
                     comb.marks_only, params.max_method_sigma, files,
                     "fewer than two arm marks seen in both LAZMA images"),
        method_check("align_lazma.sift_vs_result", "the SIFT method (same geometry) against the result",
                     methods.get("sift"), final_rec, params.max_method_sigma, files,
                     "SIFT found too little: " + str(methods.get("sift", {}).get("error", "not run"))),
    ]
    fit = MotionFit(fit.geometry, fit.heights_mm, fit.top, fit.used, fit.cov_motion,
                    fit.cov_offset_mm + sys_parts["total"] ** 2 * np.eye(2), fit.scale, fit.pred_ctl, fit.model)
    geom = fit.geometry
    used = fit.used
    uv_r, uv_p, z_u = pts.uv_ref[used], fit.pred_ctl[used], fit.heights_mm[used]
    rms = _measured_rms_px(pts.uv_ctl[used] - uv_p, pts.info[used]) / search.px_per_mm
    off = geom.offset_mm
    rot = math.degrees(geom.theta_rad)
    if float(np.linalg.norm(off)) > params.max_offset_mm:
        raise StageFailure("lazma", f"GZU shift implausible: offset {np.linalg.norm(off):.1f} mm from the window "
                                    f"centre > {params.max_offset_mm:g} mm")
    if abs(rot) > params.max_rotation_deg:
        raise StageFailure("lazma", f"GZU shift implausible: rotation {rot:.2f} deg > {params.max_rotation_deg:g} deg")
    if rms > params.max_fit_rms_mm:
        raise StageFailure("lazma", f"GZU match inconsistent: the GZU points do not move rigidly and horizontally "
                                    f"(RMS {rms:.2f} mm > {params.max_fit_rms_mm:g} mm)")
    cmd = final_command(geom, control, reg)
    if "combined" in methods:
        methods["combined"]["final_command"] = cmd.to_json()
    s0, dr0 = reg.r_scale, reg.dr_mm
    realized_ctl = realized_point(control, s0, dr0)

    def placement(r: Rig, g: Registration, _m: np.ndarray) -> np.ndarray:
        # the fitted image motion at fixed points and heights, through another rig/registration
        gm = geometry_at_heights(uv_r, uv_p, z_u, r, g, control)
        fc = final_command(gm, control, g)
        # where the final command puts the GZU relative to the window centre (both on the
        # arm whose radial error is the estimate): zero at the estimate
        e = realized_point(fc, s0, dr0)[:2] - realized_ctl[:2] + off
        return np.concatenate([gm.offset_mm, e])

    c_match = fit.cov_offset_mm
    _, cc = chain_covariance(placement, rig, reg, np.zeros(0), np.zeros((0, 0)), state)
    cov_place = cc.chain[2:, 2:] + c_match
    sigma = radius_sigma(cov_place)

    def parts(b: slice) -> dict:
        """The chain's covariance of the offset (b = :2) or the placement (2:) by source."""
        assert cc.reg_fixed is not None     # chain_covariance always splits the fixed radial terms off
        fix = cc.reg_fixed[b, b]
        return {"chain": cc.chain[b, b] - fix, "rig": cc.rig[b, b], "registration": cc.reg[b, b] - fix,
                "fixed_radial_terms": fix, "match": c_match}

    # image shift of the GZU top centre
    top_ctl = np.array([geom.centre_ctl[0], geom.centre_ctl[1], z_top])
    top_ref = np.array([geom.centre_ref[0], geom.centre_ref[1], z_top])
    o2l = rig.osk_to_left
    inv = reg.osk_to_oskm.inverse()
    px_ctl = rig.left.project(inv.apply(top_ctl)[None], o2l)[0]
    px_ref = rig.left.project(inv.apply(top_ref)[None], o2l)[0]
    n_in = int(used.sum())
    k = np.linspace(0, n_in - 1, min(params.n_points_saved, n_in)).astype(int)
    req = m.requirements.lazma_error_mm
    verdict = "pass" if 3 * sigma <= req else "fail"
    out = {
        "image_shift_px": px_ctl - px_ref,
        "offset_oskm_mm": off,
        "final_command": cmd.to_json(),
        "sigma_mm": sigma, "radius_3sigma_mm": 3 * sigma, "cov_offset_mm": cc.chain[:2, :2] + c_match,
        "cov_placement_mm": cov_place, "cov_parts_mm": parts(slice(2, 4)), "cov_offset_parts_mm": parts(slice(0, 2)),
        "control_command": control.to_json(),
        "control_point_oskm_mm": realized_ctl,
        "window_centre_oskm_mm": [geom.centre_ref[0], geom.centre_ref[1], control.h_mm],
        "gzu_top_z_oskm_mm": z_top,
        "gzu_bottom_z_oskm_mm": z_bottom,
        "rotation_deg": rot,
        "method": "combined" if "combined" in methods else "direct",
        "geometry_model": fit.model,
        "methods": methods,
        "agreement": agreement,
        "search_centre_px": search.centre_px,
        "roi_px": _box(pts.uv_ref[used & (comb.surface != "mark")], ref.shape, params.patch_mm * search.px_per_mm),
        "n_candidates": flow.n_candidates, "n_inliers": n_in,
        "fit_rms_mm": rms,
        "residual_scale": fit.scale,
        "matched_points": {"reference_px": uv_r[k], "control_px": pts.uv_ctl[used][k], "height_oskm_mm": z_u[k],
                           "surface": [str(v) for v in comb.surface[used][k]]},
        "surfaces": {str(a): int(b) for a, b in zip(*np.unique(comb.surface[used], return_counts=True))},
        "systematic_mm": sys_parts, "consistency": halves,
        "checks": checks,
    }
    write_artifact(ctx.outputs["lazma"], Lazma.build(out, ctx.session.id))
    metrics = {"offset_mm": float(np.linalg.norm(off)), "n_inliers": float(n_in), "fit_rms_mm": rms,
               "rotation_deg": rot, "shift_px": float(np.linalg.norm(px_ctl - px_ref)),
               "sigma_mm": sigma, "radius_3sigma_mm": 3 * sigma}
    warnings += warnings_of(checks)
    if "error" in methods.get("sift", {}):
        warnings.append(f"SIFT cross-check not available: {methods['sift']['error']}")
    if state.rig_cov is None:
        warnings.append("orientation.json has no rig_covariance: the LAZMA σ omits the orientation's")
    ctx.log.info("align_lazma: offset (%.2f, %.2f) mm, %d of %d points, σ %.2f mm", off[0], off[1], n_in,
                 len(pts.uv_ref), sigma)
    return StageResult(metrics=metrics, details={"method": flow.method, "geometry_model": fit.model},
                       warnings=warnings, verdicts={"lazma": verdict})


def _measured_rms_px(e: np.ndarray, info: np.ndarray) -> float:
    """RMS (px) of the residuals (N, 2) along the direction each point measures best (the
    major axis of its information; an edge measures across itself only)."""
    _, v = np.linalg.eigh(info)
    return math.sqrt(float(np.mean(np.einsum("ni,ni->n", e, v[:, :, 1]) ** 2)))


def _box(uv: np.ndarray, shape: tuple[int, int], margin: float) -> list[int]:
    """Inclusive box [x0, y0, x1, y1] around the points, grown by ``margin`` px, inside the image."""
    H, W = shape
    lo = np.floor(uv.min(axis=0) - margin).astype(int)
    hi = np.ceil(uv.max(axis=0) + margin).astype(int)
    return [int(max(0, lo[0])), int(max(0, lo[1])), int(min(W - 1, hi[0])), int(min(H - 1, hi[1]))]


def _sift_check(ref, ctl, m, search, rig, reg, control, z_top, z_bottom, heights, fit, params, seed, block,
                direct_px, marks):
    """The SIFT method on the same images, through the same geometry; and its agreement with
    the direct method's offset (None when SIFT found too little)."""
    roi: tuple[int, int, int, int] | None
    if m.lazma.gzu_roi_px is not None:
        x0, y0, x1, y1 = m.lazma.gzu_roi_px
        roi = (x0, y0, x1, y1)
    else:
        roi = roi_from_difference(ref, ctl, search.centre_px, params.gzu_radius_mm * search.px_per_mm)
    if roi is None:
        return {"error": "no changed region near the GZU"}, None
    try:
        mg = match_gzu(ref, ctl, roi, search.max_shift_px, params.min_inliers, params.ransac_px, seed=seed)
        info = np.repeat(np.eye(2)[None] / 0.1 ** 2, len(mg.uv_ref), axis=0)
        moved = float(np.median(np.linalg.norm(mg.uv_ctl - mg.uv_ref, axis=1)))
        if moved < 0.5 and direct_px > 2.0:
            raise StageFailure("lazma", f"SIFT matched only the static background (median motion {moved:.2f} px)")
        sf = fit_motion(mg.uv_ref, mg.uv_ctl, info, rig, reg, control, z_top, z_bottom, heights=heights,
                        block_px=block)
        if len(marks.names) >= 2:
            pf = PatchFlow(mg.uv_ref, mg.uv_ctl, info, len(mg.uv_ref), 0, np.zeros((2, 3)), mg.method)
            sf = combine_with_marks(pf, marks, sf, rig, reg, control, z_top).fit
        if int(sf.used.sum()) < params.min_inliers:
            raise StageFailure("lazma", f"too few inliers in the GZU match ({int(sf.used.sum())} < "
                                        f"{params.min_inliers})")
    except StageFailure as exc:
        return {"error": exc.what}, None
    res = {"method": mg.method, **_summary(sf, len(mg.uv_ref)), "cov_offset_mm": sf.cov_offset_mm,
           "final_command": final_command(sf.geometry, control, reg).to_json()}
    d = fit.geometry.offset_mm - sf.geometry.offset_mm
    C = fit.cov_offset_mm + sf.cov_offset_mm + 2 * params.systematic_mm ** 2 * np.eye(2)
    dist = math.sqrt(max(float(d @ np.linalg.solve(C, d)), 0.0))
    return res, {"difference_mm": d, "distance_sigma": dist, "max_sigma": params.max_disagreement_sigma,
                 "agree": dist <= params.max_disagreement_sigma}


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("align_lazma")
