"""The LAZMA alignment end to end: the direct method's motion through the OSKM geometry, the SIFT
cross-check, the plausibility tests, the final command and its placement covariance; one record
(:class:`LazmaSolution`) that the stage writes as ``lazma.json``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pipeline.common.errors import StageFailure
from pipeline.photogrammetry.kinematics import Command, design_pskm_to_oskm
from pipeline.photogrammetry.propagation import ChainState, chain_covariance, radius_sigma
from pipeline.photogrammetry.rig import Registration, Rig
from pipeline.photogrammetry.targets import realized_point

from .anchored import method_systematic, refit_geometry
from .combine import combine_with_marks, method_check, motion_of, systematic_parts
from .direct import PatchFlow
from .geometry import LazmaGeometry, final_command
from .heights import MotionFit, fit_motion, geometry_at_heights
from .marks import MarkPoints, MarkSet, lazma_marks, marks_search_box
from .region import roi_from_difference
from .search import GzuSearch, blur_equalizer, direct_flow, gzu_search
from .sift import match_gzu

__all__ = ["AlignOptions", "AlignmentStopped", "LazmaSolution", "PlacementCov", "align_gzu", "gzu_heights",
           "lazma_search", "method_checks", "method_summary", "measured_rms_px", "placement_covariance", "plausibility",
           "points_box", "sift_crosscheck"]


@dataclass(frozen=True)
class AlignOptions:
    """Settings of the alignment (the stage's ``Params``; see ``stages/align_lazma.py`` for each)."""

    min_inliers: int = 20
    ransac_px: float = 1.0
    min_patches: int = 12
    patch_mm: float = 10.0
    block_mm: float = 30.0
    systematic_mm: float = 0.03
    geometry: str = "top_plane"
    sift_check: bool = True
    max_disagreement_sigma: float = 4.5
    max_offset_mm: float = 40.0
    max_rotation_deg: float = 5.0
    max_fit_rms_mm: float = 0.5
    gzu_radius_mm: float = 65.0
    n_points_saved: int = 40
    marks: bool = True
    gzu_radius_marks_mm: float = 130.0
    max_method_sigma: float = 4.5


def gzu_heights(control: Command, gzu_center_pskm: ArrayLike, gzu_top_pskm: ArrayLike) -> tuple[float, float]:
    """Heights (mm, OSKM) of the GZU top face (``gzu_top_pskm_mm``) and bottom
    (``gzu_center_pskm_mm``) at the control point under the design PSKM pose."""
    c = np.asarray(gzu_center_pskm, float)
    T = design_pskm_to_oskm(control, c)
    return float(T.apply(np.asarray(gzu_top_pskm, float))[2]), float(T.apply(c)[2])


def method_summary(fit: MotionFit, n_points: int) -> dict[str, Any]:
    """One method's figures for ``lazma.json`` ``methods``: offset (mm, OSKM), its matching σ (mm,
    RMS radius), rotation (deg), point counts, residual scale and geometry model."""
    s = math.sqrt(max(float(np.trace(fit.cov_offset_mm)), 0.0))
    return {"offset_oskm_mm": fit.geometry.offset_mm, "sigma_match_mm": s,
            "rotation_deg": math.degrees(fit.geometry.theta_rad), "n_points": n_points,
            "n_used": int(fit.used.sum()), "residual_scale": fit.scale, "geometry_model": fit.model}


def measured_rms_px(e: np.ndarray, info: np.ndarray) -> float:
    """RMS (px) of the residuals (N, 2) along the direction each point measures best (the
    major axis of its information (N, 2, 2); an edge measures across itself only)."""
    _, v = np.linalg.eigh(info)
    return math.sqrt(float(np.mean(np.einsum("ni,ni->n", e, v[:, :, 1]) ** 2)))


def points_box(uv: np.ndarray, shape: tuple[int, int], margin: float) -> list[int]:
    """Inclusive box [x0, y0, x1, y1] (px) around the points (N, 2), grown by ``margin`` px, inside the image."""
    H, W = shape
    lo = np.floor(uv.min(axis=0) - margin).astype(int)
    hi = np.ceil(uv.max(axis=0) + margin).astype(int)
    return [int(max(0, lo[0])), int(max(0, lo[1])), int(min(W - 1, hi[0])), int(min(H - 1, hi[1]))]


def sift_crosscheck(ref: np.ndarray, ctl: np.ndarray, roi_px: ArrayLike | None, search: GzuSearch, rig: Rig,
                    reg: Registration, control: Command, z_top: float, z_bottom: float, fit: MotionFit,
                    opts: AlignOptions, seed: int, block_px: float,
                    direct_px: float, marks: MarkPoints | None = None) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The SIFT method on the same images, through the same geometry; and its agreement with
    the direct method's offset (None when SIFT found too little: the first dict is then ``{error}``).

    Parameters
    ----------
    roi_px : the manifest's ``lazma.gzu_roi_px`` (inclusive px box in the reference), or None
        (then the changed region near the GZU)
    z_top, z_bottom : OSKM heights (mm) of the GZU top face and bottom at the control point
    direct_px : the direct method's median image motion, px
    marks : the arm marks seen in both images; with two or more, the SIFT points are fitted
        with them (``combine_with_marks``) as the direct method's are
    """
    roi: tuple[int, int, int, int] | None
    if roi_px is not None:
        x0, y0, x1, y1 = (int(v) for v in np.asarray(roi_px, float).ravel()[:4])
        roi = (x0, y0, x1, y1)
    else:
        roi = roi_from_difference(ref, ctl, search.centre_px, opts.gzu_radius_mm * search.px_per_mm)
    if roi is None:
        return {"error": "no changed region near the GZU"}, None
    heights = opts.geometry == "heights"
    try:
        mg = match_gzu(ref, ctl, roi, search.max_shift_px, opts.min_inliers, opts.ransac_px, seed=seed)
        info = np.repeat(np.eye(2)[None] / 0.1 ** 2, len(mg.uv_ref), axis=0)
        moved = float(np.median(np.linalg.norm(mg.uv_ctl - mg.uv_ref, axis=1)))
        if moved < 0.5 and direct_px > 2.0:
            raise StageFailure("lazma", f"SIFT matched only the static background (median motion {moved:.2f} px)")
        sf = fit_motion(mg.uv_ref, mg.uv_ctl, info, rig, reg, control, z_top, z_bottom,
                        heights=heights, block_px=block_px)
        if marks is not None and len(marks.names) >= 2:
            pf = PatchFlow(mg.uv_ref, mg.uv_ctl, info, len(mg.uv_ref), 0, np.zeros((2, 3)), mg.method)
            sf = combine_with_marks(pf, marks, sf, rig, reg, control, z_top).fit
        if int(sf.used.sum()) < opts.min_inliers:
            raise StageFailure("lazma", f"too few inliers in the GZU match ({int(sf.used.sum())} < "
                                        f"{opts.min_inliers})")
    except StageFailure as exc:
        return {"error": exc.what}, None
    res = {"method": mg.method, **method_summary(sf, len(mg.uv_ref)), "cov_offset_mm": sf.cov_offset_mm,
           "final_command": final_command(sf.geometry, control, reg).to_json()}
    d = fit.geometry.offset_mm - sf.geometry.offset_mm
    # each method's matching covariance with the systematic floor (the agreement test's σ)
    C = fit.cov_offset_mm + sf.cov_offset_mm + 2 * opts.systematic_mm ** 2 * np.eye(2)
    dist = math.sqrt(max(float(d @ np.linalg.solve(C, d)), 0.0))
    return res, {"difference_mm": d, "distance_sigma": dist, "max_sigma": opts.max_disagreement_sigma,
                 "agree": dist <= opts.max_disagreement_sigma}


def plausibility(offset_mm: np.ndarray, rotation_deg: float, fit_rms_mm: float, opts: AlignOptions) -> None:
    """The motion a GZU can make between the images: offset (mm) from the window centre,
    rotation (deg) and the RMS (mm) of the rigid fit within their limits.

    Raises
    ------
    StageFailure
        Naming the figure and its limit.
    """
    if float(np.linalg.norm(offset_mm)) > opts.max_offset_mm:
        raise StageFailure("lazma", f"GZU shift implausible: offset {np.linalg.norm(offset_mm):.1f} mm from the "
                                    f"window centre > {opts.max_offset_mm:g} mm")
    if abs(rotation_deg) > opts.max_rotation_deg:
        raise StageFailure("lazma", f"GZU shift implausible: rotation {rotation_deg:.2f} deg > "
                                    f"{opts.max_rotation_deg:g} deg")
    if fit_rms_mm > opts.max_fit_rms_mm:
        raise StageFailure("lazma", f"GZU match inconsistent: the GZU points do not move rigidly and horizontally "
                                    f"(RMS {fit_rms_mm:.2f} mm > {opts.max_fit_rms_mm:g} mm)")


@dataclass(frozen=True)
class PlacementCov:
    """Covariance of the offset and of the final placement.

    Attributes
    ----------
    sigma_mm : float
        RMS radius of the predicted horizontal placement error (mm).
    cov_offset, cov_placement : (2, 2) arrays, mm², OSKM
        Chain (rig + registration) plus matching covariance of the offset and of where the
        final command puts the GZU relative to the window centre.
    parts_offset, parts_placement : dict of (2, 2) arrays
        By source: chain, rig, registration, fixed_radial_terms, match.
    """

    sigma_mm: float
    cov_offset: np.ndarray
    cov_placement: np.ndarray
    parts_offset: dict[str, np.ndarray]
    parts_placement: dict[str, np.ndarray]


def placement_covariance(uv_ref: np.ndarray, uv_pred: np.ndarray, z_mm: np.ndarray, offset_mm: np.ndarray,
                         c_match: np.ndarray, control: Command, rig: Rig, reg: Registration,
                         state: ChainState,
                         refit: Callable[[Rig, Registration], LazmaGeometry] | None = None) -> PlacementCov:
    """The offset's and the placement's covariance: the motion through the rig and registration's
    covariance (``chain_covariance``), plus the matching covariance ``c_match`` (2, 2) mm² of the
    offset. The motion under another rig and registration: ``refit`` (the fit run again on the
    same measurements, its free heights fitted again: ``anchored.refit_geometry``), or without
    it the fitted image motion (points ``uv_ref`` (N, 2) px → ``uv_pred`` (N, 2) px) at fixed
    points and heights ``z_mm`` (N,), OSKM."""
    s0, dr0 = reg.r_scale, reg.dr_mm
    realized_ctl = realized_point(control, s0, dr0)

    def placement(r: Rig, g: Registration, _m: np.ndarray) -> np.ndarray:
        # the motion through another rig/registration
        gm = refit(r, g) if refit is not None else geometry_at_heights(uv_ref, uv_pred, z_mm, r, g, control)
        fc = final_command(gm, control, g)
        # where the final command puts the GZU relative to the window centre (both on the
        # arm whose radial error is the estimate): zero at the estimate
        e = realized_point(fc, s0, dr0)[:2] - realized_ctl[:2] + offset_mm
        return np.concatenate([gm.offset_mm, e])

    _, cc = chain_covariance(placement, rig, reg, np.zeros(0), np.zeros((0, 0)), state)
    cov_place = cc.chain[2:, 2:] + c_match

    def parts(b: slice) -> dict[str, np.ndarray]:
        """The chain's covariance of the offset (b = :2) or the placement (2:) by source."""
        assert cc.reg_fixed is not None     # chain_covariance always splits the fixed radial terms off
        fix = cc.reg_fixed[b, b]
        return {"chain": cc.chain[b, b] - fix, "rig": cc.rig[b, b], "registration": cc.reg[b, b] - fix,
                "fixed_radial_terms": fix, "match": c_match}

    return PlacementCov(radius_sigma(cov_place), cc.chain[:2, :2] + c_match, cov_place, parts(slice(0, 2)),
                        parts(slice(2, 4)))


@dataclass(frozen=True)
class LazmaSolution:
    """The alignment's result.

    Attributes
    ----------
    body : dict
        The fields of ``lazma.json`` (numpy allowed; ``pipeline.artifacts.Lazma``).
    search : GzuSearch
        Where the GZU was sought (from the design pose of the control command).
    fit : MotionFit
        The direct method's motion fit.
    uv_ref, uv_ctl : (N, 2) arrays, px
        The direct method's patch centres in the reference and the control image (all, ``fit.used`` marks
        the points the fit kept).
    shift_px : (2,) array
        Image shift of the GZU top centre, control minus reference (px).
    sigma_mm, fit_rms_mm, rotation_deg : float
    n_used : int
    warnings : list of str
    """

    body: dict[str, Any]
    search: GzuSearch
    fit: MotionFit
    uv_ref: np.ndarray
    uv_ctl: np.ndarray
    shift_px: np.ndarray
    sigma_mm: float
    fit_rms_mm: float
    rotation_deg: float
    n_used: int
    warnings: list[str]


def lazma_search(shape: tuple[int, int], control: Command, rig: Rig, reg: Registration, gzu_center_pskm: ArrayLike,
                 gzu_top_pskm: ArrayLike, opts: AlignOptions) -> GzuSearch:
    """Where the GZU is sought in the left images (:func:`gzu_search` with the options' radius and offset)."""
    return gzu_search(shape, control, reg, rig, gzu_center_pskm, gzu_top_pskm, opts.gzu_radius_mm, opts.max_offset_mm)


class AlignmentStopped(Exception):
    """The alignment was stopped by its caller (:func:`align_gzu`'s ``stop``)."""


def _check_stop(stop: threading.Event | None) -> None:
    if stop is not None and stop.is_set():
        raise AlignmentStopped("the LAZMA alignment was stopped: its result is not needed")


def align_gzu(ref: np.ndarray, ctl: np.ndarray, control: Command, rig: Rig, reg: Registration, state: ChainState,
              gzu_center_pskm: ArrayLike, gzu_top_pskm: ArrayLike, roi_px: ArrayLike | None, opts: AlignOptions,
              seed: int, search: GzuSearch | None = None, arm_marks: MarkSet | None = None,
              files: tuple[str, str] = ("lazma/reference_left.png", "lazma/control_left.png"),
              stop: threading.Event | None = None) -> LazmaSolution:
    """Align the GZU between the reference and the control image (both (H, W) floats in [0, 1])
    and compute the final command and its σ (``search``: :func:`lazma_search`'s, when already made).

    With ``arm_marks`` (and ``opts.marks``), the marks seen in both images are points of known
    height: the GZU's points are then fitted with them, each on the top face or at its own
    height (``combine_with_marks``), and the search radius is ``gzu_radius_marks_mm``. The
    offset's σ gets a systematic part from the alignment's own consistency
    (``systematic_parts``); the methods' comparisons are check records (``body["checks"]``).

    Raises
    ------
    StageFailure
        The GZU is out of frame, not visible enough, its motion implausible, or the SIFT
        cross-check disagrees with the result beyond ``max_disagreement_sigma``.
    AlignmentStopped
        ``stop`` was set (the caller no longer needs the result: a check that runs beside the
        alignment refused the inputs); looked at between the alignment's steps.
    """
    if search is None:
        search = lazma_search(ref.shape, control, rig, reg, gzu_center_pskm, gzu_top_pskm, opts)
    core = search
    gc = np.asarray(gzu_center_pskm, float)
    mbox = None
    if arm_marks is not None and opts.marks and arm_marks.marks:
        mbox = marks_search_box(ref.shape, control, reg, rig, gc, arm_marks.centres, arm_marks.size_mm,
                                opts.max_offset_mm)
    z_top, z_bottom = gzu_heights(control, gzu_center_pskm, gzu_top_pskm)
    heights = opts.geometry == "heights"
    # the direct method as it is (core search region, every point on the top face): its own record,
    # and the motion the consistency checks compare the marks with; the arm marks are detected
    # beside it (in a thread: their image work releases the GIL)
    direct: MotionFit | None = None
    flow_core: PatchFlow | None = None
    failed: StageFailure | None = None
    equalized = blur_equalizer(ref, ctl, core.region)   # both direct flows compare the blur on one ring
    with ThreadPoolExecutor(1, thread_name_prefix="lazma-marks") as pool:
        marks_job = pool.submit(lazma_marks, ref, ctl, rig.left,
                                arm_marks.marks if (arm_marks is not None and mbox) else {},
                                arm_marks.dictionary if arm_marks is not None else "DICT_4X4_50", control, gc, box=mbox)
        try:
            flow_core = direct_flow(ref, ctl, core, opts.patch_mm, opts.min_patches, equalized=equalized)
            init = flow_core.uv_ref @ flow_core.init[:, :2].T + flow_core.init[:, 2]
            direct = fit_motion(flow_core.uv_ref, flow_core.uv_ctl, flow_core.info, rig, reg, control, z_top,
                                z_bottom, heights=heights, init_ctl=init, block_px=opts.block_mm * core.px_per_mm)
        except StageFailure as exc:
            failed = exc
        marks = marks_job.result()
    with_marks = len(marks.names) >= 2
    if failed is not None and not with_marks:
        raise failed
    _check_stop(stop)
    flow, fit0 = flow_core, direct
    if with_marks and opts.gzu_radius_marks_mm != opts.gzu_radius_mm:
        # the marks give the points their heights: the search region may hold all of a large top face
        search = gzu_search(ref.shape, control, reg, rig, gzu_center_pskm, gzu_top_pskm, opts.gzu_radius_marks_mm,
                            opts.max_offset_mm)
        flow = direct_flow(ref, ctl, search, opts.patch_mm, opts.min_patches, blur_region=core.region,
                           equalized=equalized)
        init = flow.uv_ref @ flow.init[:, :2].T + flow.init[:, 2]
        fit0 = fit_motion(flow.uv_ref, flow.uv_ctl, flow.info, rig, reg, control, z_top, z_bottom, heights=heights,
                          init_ctl=init, block_px=opts.block_mm * search.px_per_mm)
    assert flow is not None and fit0 is not None
    _check_stop(stop)
    block = opts.block_mm * search.px_per_mm
    comb = combine_with_marks(flow, marks, fit0, rig, reg, control, z_top)
    fit, pts = comb.fit, comb.points
    methods: dict[str, Any] = {}
    if direct is not None and flow_core is not None:
        methods["direct"] = {"method": flow_core.method, **method_summary(direct, len(flow_core.uv_ref)),
                             "n_candidates": flow_core.n_candidates, "n_static": flow_core.n_static,
                             "final_command": final_command(direct.geometry, control, reg).to_json()}
    else:
        methods["direct"] = {"error": "too few GZU patches in the core search region (gzu_radius_mm)"}
    if comb.marks_only is not None:
        methods["marks"] = {"method": "arm marks at their known heights", **comb.marks_only}
        if direct is not None:
            f2 = 2 * opts.systematic_mm ** 2 * np.eye(2)
            methods["direct"]["vs_marks_sigma"] = method_systematic(
                direct.geometry.offset_mm, direct.cov_offset_mm + f2, comb.marks_only["offset_oskm_mm"],
                comb.marks_only["cov_offset_mm"])[0]
        methods["combined"] = {"method": pts.method, **method_summary(fit, len(pts.uv_ref))}
    elif arm_marks is not None and opts.marks:
        methods["marks"] = {"error": f"{len(marks.names)} arm marks seen in both images (< 2)"
                                     + "".join(f"; {k} {v}" for k, v in marks.missing.items())}
    agreement: dict[str, Any] | None = None
    _check_stop(stop)
    if opts.sift_check:
        methods["sift"], agreement = sift_crosscheck(
            ref, ctl, roi_px, search, rig, reg, control, z_top, z_bottom, fit, opts, seed, block,
            float(np.median(np.linalg.norm(flow.uv_ctl - flow.uv_ref, axis=1))), marks)
        if agreement is not None and not agreement["agree"]:
            a, b = fit.geometry.offset_mm, methods["sift"]["offset_oskm_mm"]
            raise StageFailure("lazma", f"the GZU alignment methods disagree: direct offset ({a[0]:.2f}, "
                                        f"{a[1]:.2f}) mm, SIFT ({b[0]:.2f}, {b[1]:.2f}) mm, "
                                        f"{agreement['distance_sigma']:.1f} σ apart "
                                        f"(> {opts.max_disagreement_sigma:g})")
    _check_stop(stop)
    sys_parts, halves = systematic_parts(comb, rig, reg, control, opts.systematic_mm, methods.get("sift"))
    checks = method_checks(comb, direct, opts, list(files))
    geom = fit.geometry
    used = fit.used
    uv_r, uv_p, z_u = pts.uv_ref[used], fit.pred_ctl[used], fit.heights_mm[used]
    rms = measured_rms_px(pts.uv_ctl[used] - uv_p, pts.info[used]) / search.px_per_mm
    off = geom.offset_mm
    rot = math.degrees(geom.theta_rad)
    plausibility(off, rot, rms, opts)
    cmd = final_command(geom, control, reg)
    if "combined" in methods:
        methods["combined"]["final_command"] = cmd.to_json()
    c_match = fit.cov_offset_mm + sys_parts["total"] ** 2 * np.eye(2)
    _check_stop(stop)
    refit = refit_geometry(uv_r, pts.uv_ctl[used], pts.info[used], z_u, comb.free[used], rig, reg, control,
                           motion_of(fit, control, reg))
    pc = placement_covariance(uv_r, uv_p, z_u, off, c_match, control, rig, reg, state, refit)

    # image shift of the GZU top centre
    top_ctl = np.array([geom.centre_ctl[0], geom.centre_ctl[1], z_top])
    top_ref = np.array([geom.centre_ref[0], geom.centre_ref[1], z_top])
    inv = reg.osk_to_oskm.inverse()
    px_ctl = rig.left.project(inv.apply(top_ctl)[None], rig.osk_to_left)[0]
    px_ref = rig.left.project(inv.apply(top_ref)[None], rig.osk_to_left)[0]
    n_in = int(used.sum())
    k = np.linspace(0, n_in - 1, min(opts.n_points_saved, n_in)).astype(int)
    surf = comb.surface[used]
    body = {
        "image_shift_px": px_ctl - px_ref,
        "offset_oskm_mm": off,
        "final_command": cmd.to_json(),
        "sigma_mm": pc.sigma_mm, "radius_3sigma_mm": 3 * pc.sigma_mm, "cov_offset_mm": pc.cov_offset,
        "cov_placement_mm": pc.cov_placement, "cov_parts_mm": pc.parts_placement,
        "cov_offset_parts_mm": pc.parts_offset,
        "control_command": control.to_json(),
        "control_point_oskm_mm": realized_point(control, reg.r_scale, reg.dr_mm),
        "window_centre_oskm_mm": [geom.centre_ref[0], geom.centre_ref[1], control.h_mm],
        "gzu_top_z_oskm_mm": z_top,
        "gzu_bottom_z_oskm_mm": z_bottom,
        "rotation_deg": rot,
        "method": "combined" if "combined" in methods else "direct",
        "geometry_model": fit.model,
        "methods": methods,
        "agreement": agreement,
        "search_centre_px": search.centre_px,
        "roi_px": points_box(uv_r[surf != "mark"], ref.shape, opts.patch_mm * search.px_per_mm),
        "n_candidates": flow.n_candidates, "n_inliers": n_in,
        "fit_rms_mm": rms,
        "residual_scale": fit.scale,
        "matched_points": {"reference_px": uv_r[k], "control_px": pts.uv_ctl[used][k], "height_oskm_mm": z_u[k],
                           "surface": [str(v) for v in surf[k]]},
        "surfaces": {str(a): int(b) for a, b in zip(*np.unique(surf, return_counts=True))},
        "systematic_mm": sys_parts, "consistency": halves,
        "checks": checks,
    }
    warnings: list[str] = []
    if "error" in methods.get("sift", {}):
        warnings.append(f"SIFT cross-check not available: {methods['sift']['error']}")
    if "error" in methods.get("marks", {}):
        warnings.append(f"arm marks not used: {methods['marks']['error']}; the GZU points are all taken to be on its "
                        "top face, and a point that is not biases the offset beyond what the σ can show")
    if state.rig_cov is None:
        warnings.append("orientation.json has no rig_covariance: the LAZMA σ omits the orientation's")
    # the solution's fit, for the consistency checks (consistency.checks_after): the motion of the
    # direct method in the core region (every point on the top face), without the marks, so that
    # the marks can check it (the combined fit when the direct method found too little); its
    # points: those of the result on the GZU's top face (the others may be on brackets, the stem
    # or the arm, outside the GZU's box)
    on_top = used & (comb.surface == "top face")
    gzu = dataclasses.replace(direct if direct is not None else fit, used=on_top if on_top.sum() >= 3
                              else np.zeros_like(on_top))
    return LazmaSolution(body, search, gzu, pts.uv_ref, pts.uv_ctl, px_ctl - px_ref, pc.sigma_mm, rms, rot, n_in,
                         warnings)


def method_checks(comb, direct: MotionFit | None, opts: AlignOptions, files: list[str]) -> list:
    """The comparison of the arm marks alone with the GZU's points alone, one check record (a
    warning: their difference enters the σ); direct against SIFT is ``align_lazma.methods_agree``.
    The direct method's top-face fit against the marks is a figure in ``methods["direct"]``
    (``vs_marks_sigma``): the result does not use that fit when the marks are seen."""
    return [method_check("align_lazma.marks_vs_points", "the GZU's offset from the arm marks alone (known heights) "
                         "against the GZU's own points alone (at the heights the fit gave them)", comb.marks_only,
                         comb.points_only, opts.max_method_sigma, files,
                         "fewer than two arm marks seen in both LAZMA images, or fewer than three GZU points on "
                         "its top face", floor_mm=opts.systematic_mm)]
