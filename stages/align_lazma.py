"""Stage ``align_lazma``: the final command that puts the GZU over the LAZMA-LR window centre.

Reads the two left images of ``lazma/`` (reference: GZU over the window centre; control:
GZU at ``lazma.control_command``), ``orientation.json`` and ``registration.json``; writes
``lazma.json`` (SESSION_FORMAT.md): ``image_shift_px``, ``offset_oskm_mm``,
``final_command``, ``sigma_mm`` (RMS radius of the predicted horizontal placement error),
plus the GZU region, the method, the inlier count and a subsample of the matched points.
A match that fails (GZU not found, too few inliers, implausible motion) is exit 2 with the
reason, never a command. Verdict ``lazma``: pass when 3σ ≤ ``requirements.lazma_error_mm``.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.common.seeding import seed_opencv
from pipeline.common.errors import StageFailure
from pipeline.common.images import read_gray
from pipeline.artifacts import Lazma, write_artifact
from pipeline.photogrammetry.kinematics import Command, design_pskm_to_oskm
from pipeline.photogrammetry.lazma import (expected_gzu_px, final_command, lazma_geometry, match_covariance, match_gzu,
                            roi_from_difference)
from pipeline.photogrammetry.propagation import chain_covariance, chain_state, radius_sigma
from pipeline.photogrammetry.rig import Registration, Rig, load_registration, load_rig
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.targets import realized_point


class Params(StageParams):
    """Parameters of ``align_lazma``."""

    min_inliers: int = 20
    """Fewest consistent GZU matches accepted."""
    ransac_px: float = 1.0
    """RANSAC threshold of the image similarity, px."""
    reject_k: float = 3.0
    """Matches whose OSKM-plane residual exceeds this × RMS are dropped from the rigid fit."""
    max_offset_mm: float = 40.0
    """A GZU offset from the window centre larger than this is implausible (exit 2); the image
    search covers motions up to 1.25 × this."""
    max_rotation_deg: float = 5.0
    """A GZU rotation between the images larger than this is implausible (exit 2)."""
    max_fit_rms_mm: float = 0.5
    """An RMS residual of the rigid fit in the top-face plane larger than this is implausible."""
    gzu_radius_mm: float = 65.0
    """Without gzu_roi_px: the GZU region is sought within this radius (mm on the top face) of
    where the design pose of the control command puts the GZU."""
    roi_margin_px: int = 8
    """Margin around the changed region when the GZU region is found from the image difference."""
    n_points_saved: int = 40
    """Matched points written to lazma.json (a subsample)."""
    propagate: bool = True
    """Propagate the orientation and registration covariances into σ. Off only in the
    reruns of ``bench/montecarlo.py``, which need the final command alone (``sigma_mm`` and
    the covariances are then null and the verdict is ``fail``)."""


_MATCH_CACHE: dict[tuple, object] = {}
"""The last GZU match of this process, keyed by the two image files (path, size, mtime) and
the search settings (a hard link of the same file is the same file): the match depends on
nothing else, so a process that reruns the stage
with the same images (the Monte Carlo reruns, which perturb detections and picks only)
matches once."""


def _match_cached(paths: tuple[Path, Path], ref: np.ndarray, ctl: np.ndarray, roi, max_shift_px: float,
                  params: Params, seed: int):
    key = tuple((q.stat().st_dev, q.stat().st_ino, q.stat().st_size, q.stat().st_mtime_ns) for q in paths) + \
        (tuple(roi), max_shift_px, params.min_inliers, params.ransac_px, seed)
    if key not in _MATCH_CACHE:
        _MATCH_CACHE.clear()
        _MATCH_CACHE[key] = match_gzu(ref, ctl, roi, max_shift_px, params.min_inliers, params.ransac_px, seed=seed)
    return _MATCH_CACHE[key]


def _z_top(control: Command, manip) -> float:
    """Height (mm, OSKM) of the GZU top face at the control point: h + (top_z − centre_z) of
    the design PSKM pose (PSKM is +Z up)."""
    T = design_pskm_to_oskm(control, np.asarray(manip.gzu_center_pskm_mm, float))
    return float(T.apply(np.asarray(manip.gzu_top_pskm_mm, float))[2])


def run(ctx: StageContext) -> StageResult:
    """Match the GZU between the LAZMA images and compute the final command."""
    seed_opencv(ctx.seed)
    params: Params = ctx.params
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
    centre, radius = expected_gzu_px(control, reg, rig, m.manipulator.gzu_center_pskm_mm,
                                     m.manipulator.gzu_top_pskm_mm, params.gzu_radius_mm)
    # motions searched for (whole pixels: a search range, not a measurement)
    max_shift_px = float(math.ceil(1.25 * params.max_offset_mm * radius / params.gzu_radius_mm))
    if m.lazma.gzu_roi_px is not None:
        x0, y0, x1, y1 = m.lazma.gzu_roi_px
        H, W = ref.shape
        if not (0 <= x0 < x1 < W and 0 <= y0 < y1 < H):
            raise StageFailure("session.yaml: lazma.gzu_roi_px", f"{[x0, y0, x1, y1]} is not a box inside the image")
        roi, roi_source = (x0, y0, x1, y1), "manifest"
    else:
        found = roi_from_difference(ref, ctl, centre, radius, params.roi_margin_px)
        if found is None:
            raise StageFailure("lazma", "GZU not found: the control image does not differ from the reference "
                                        f"near where the GZU should be ({centre[0]:.0f}, {centre[1]:.0f}) px, "
                                        "and session.yaml gives no lazma.gzu_roi_px")
        roi, roi_source = found, "image difference"
    match = _match_cached((ctx.session.path(rels["reference"]), ctx.session.path(rels["control"])), ref, ctl, roi,
                          max_shift_px, params, int(ctx.rng(5).integers(0, 2 ** 31 - 1)))
    z_top = _z_top(control, m.manipulator)
    geom = lazma_geometry(match.uv_ref, match.uv_ctl, rig, reg, control, z_top, reject_k=params.reject_k)
    n_in = int(geom.inliers.sum())
    rms = math.sqrt(float(np.mean(np.sum(geom.residual_mm[geom.inliers] ** 2, axis=1))))
    off = geom.offset_mm
    rot = math.degrees(geom.theta_rad)
    if n_in < params.min_inliers:
        raise StageFailure("lazma", f"too few inliers in the GZU match ({n_in} < {params.min_inliers})")
    if float(np.linalg.norm(off)) > params.max_offset_mm:
        raise StageFailure("lazma", f"GZU shift implausible: offset {np.linalg.norm(off):.1f} mm from the window "
                                    f"centre > {params.max_offset_mm:g} mm")
    if abs(rot) > params.max_rotation_deg:
        raise StageFailure("lazma", f"GZU shift implausible: rotation {rot:.2f} deg > {params.max_rotation_deg:g} deg")
    if rms > params.max_fit_rms_mm:
        raise StageFailure("lazma", f"GZU match inconsistent: the matched points do not move rigidly in the "
                                    f"top-face plane (RMS {rms:.2f} mm > {params.max_fit_rms_mm:g} mm)")
    cmd = final_command(geom, control, reg)
    inl = geom.inliers
    uv_r, uv_c = match.uv_ref[inl], match.uv_ctl[inl]
    s0, dr0 = reg.r_scale, reg.dr_mm
    realized_ctl = realized_point(control, s0, dr0)

    def placement(r: Rig, g: Registration, _m: np.ndarray) -> np.ndarray:
        gm = lazma_geometry(uv_r, uv_c, r, g, control, z_top)
        fc = final_command(gm, control, g)
        # where the final command puts the GZU relative to the window centre (both on the
        # arm whose radial error is the estimate): zero at the estimate
        e = realized_point(fc, s0, dr0)[:2] - realized_ctl[:2] + off
        return np.concatenate([gm.offset_mm, e])

    c_match = match_covariance(geom, match.uv_ref, rig, reg, z_top)
    cov: dict = {"sigma_mm": None, "radius_3sigma_mm": None, "cov_offset_mm": None, "cov_placement_mm": None,
                 "cov_parts_mm": None, "cov_offset_parts_mm": None}
    sigma = math.nan
    if params.propagate:
        _, cc = chain_covariance(placement, rig, reg, np.zeros(0), np.zeros((0, 0)), state)
        cov_place = cc.chain[2:, 2:] + c_match
        sigma = radius_sigma(cov_place)

        def parts(b: slice) -> dict:
            """The chain's covariance of the offset (b = :2) or the placement (2:) by source."""
            fix = cc.reg_fixed[b, b]
            return {"chain": cc.chain[b, b] - fix, "rig": cc.rig[b, b], "registration": cc.reg[b, b] - fix,
                    "fixed_radial_terms": fix, "match": c_match}

        cov = {"sigma_mm": sigma, "radius_3sigma_mm": 3 * sigma, "cov_offset_mm": cc.chain[:2, :2] + c_match,
               "cov_placement_mm": cov_place, "cov_parts_mm": parts(slice(2, 4)),
               "cov_offset_parts_mm": parts(slice(0, 2))}
    # image shift of the GZU top centre
    top_ctl = np.array([geom.centre_ctl[0], geom.centre_ctl[1], z_top])
    top_ref = np.array([geom.centre_ref[0], geom.centre_ref[1], z_top])
    o2l = rig.osk_to_left
    inv = reg.osk_to_oskm.inverse()
    px_ctl = rig.left.project(inv.apply(top_ctl)[None], o2l)[0]
    px_ref = rig.left.project(inv.apply(top_ref)[None], o2l)[0]
    k = np.linspace(0, n_in - 1, min(params.n_points_saved, n_in)).astype(int)
    req = m.requirements.lazma_error_mm
    verdict = "pass" if 3 * sigma <= req else "fail"
    out = {
        "image_shift_px": px_ctl - px_ref,
        "offset_oskm_mm": off,
        "final_command": cmd.to_json(),
        **cov,
        "control_command": control.to_json(),
        "control_point_oskm_mm": realized_ctl,
        "window_centre_oskm_mm": [geom.centre_ref[0], geom.centre_ref[1], control.h_mm],
        "gzu_top_z_oskm_mm": z_top,
        "rotation_deg": rot,
        "roi_px": list(roi), "roi_source": roi_source,
        "method": match.method,
        "n_candidates": match.n_candidates, "n_inliers": n_in,
        "fit_rms_mm": rms,
        "matched_points": {"reference_px": uv_r[k], "control_px": uv_c[k]},
    }
    write_artifact(ctx.outputs["lazma"], Lazma.build(out, ctx.session.id))
    metrics = {"offset_mm": float(np.linalg.norm(off)), "n_inliers": float(n_in), "fit_rms_mm": rms,
               "rotation_deg": rot, "shift_px": float(np.linalg.norm(px_ctl - px_ref))}
    warnings = []
    if params.propagate:
        metrics.update(sigma_mm=sigma, radius_3sigma_mm=3 * sigma)
    else:
        warnings.append("covariance not propagated (align_lazma.propagate: false): no σ, verdict fail")
    if state.rig_cov is None:
        warnings.append("orientation.json has no rig_covariance: the LAZMA σ omits the orientation's")
    ctx.log.info("align_lazma: offset (%.2f, %.2f) mm, %d inliers, σ %.2f mm", off[0], off[1], n_in, sigma)
    return StageResult(metrics=metrics, details={"method": match.method, "roi_px": list(roi)},
                       warnings=warnings, verdicts={"lazma": verdict})


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("align_lazma")
