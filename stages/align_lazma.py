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
The alignment itself is ``pipeline.photogrammetry.lazma.align_gzu``.

Consistency checks (``pipeline.photogrammetry.lazma.consistency``, written into ``lazma.json``
``checks``): the two images must differ (not the same image twice); the arm marks in the control
image must be where ``control_command``, the registration and the rig put them (else swapped,
another command or another session); the marks in the reference image where the measured GZU
motion carries the control image's back; the reference image's GZU inside ``gzu_roi_px``; without
marks, the GZU's edges on its top-face plane must be more symmetric under a half turn about where
the control command puts its axis than about where a swapped pair puts it (``gzu_order``); and only
the arm may change between the two images (``same_view``, against ``survey/left.png``); without marks,
the control image's GZU where the registration images' (their marks seen) put it at ``control_command``
(``control_position``, ``registration/<pose>/left.png``). A failed
check is exit 2 naming both images and the evidence.
Verdict ``lazma``: pass when 3σ ≤ ``requirements.lazma_error_mm``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.artifacts import Lazma, write_artifact
from pipeline.common.errors import ConfigError, StageFailure
from pipeline.common.images import read_gray
from pipeline.common.seeding import seed_opencv
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.checks import warnings_of
from pipeline.photogrammetry.lazma import AlignOptions, ArmMarks, LazmaInputs, align_checked, command_confirmed
from pipeline.photogrammetry.rig import load_registration, load_rig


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
    systematic_mm: float = 0.03
    """Floor of the systematic σ (mm, per axis) of the offset that more points do not reduce;
    the errors the alignment's own consistency shows are added to it
    (``pipeline.lazma.systematic_parts``; BENCHMARKS.md, issue 21)."""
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
    max_method_sigma: float = 4.5
    """The arm marks alone and the GZU's points alone farther apart than this many σ of their
    difference (with the systematic floor; as ``max_disagreement_sigma``): a warning; their
    difference enters the σ's systematic part anyway."""


def options(params: Params) -> AlignOptions:
    """The library's alignment settings from the stage's parameters (same names)."""
    if params.geometry not in ("top_plane", "heights"):
        raise ConfigError("align_lazma.geometry", f"{params.geometry!r} is not top_plane or heights")
    return AlignOptions(**{f.name: getattr(params, f.name) for f in dataclasses.fields(AlignOptions)})


def run(ctx: StageContext) -> StageResult:
    """Align the GZU between the LAZMA images and compute the final command."""
    seed_opencv(ctx.seed)
    opts = options(ctx.params)
    m = ctx.session.manifest
    control = m.lazma.control_command.command()
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    rels = ctx.session.lazma_images()
    ref = read_gray(ctx.session.path(rels["reference"]), rels["reference"])
    ctl = read_gray(ctx.session.path(rels["control"]), rels["control"])
    if ref.shape != ctl.shape:
        raise StageFailure(rels["control"], f"image size {ctl.shape} differs from the reference's {ref.shape}")
    man = m.manipulator
    files = [rels["reference"], rels["control"]]
    arm = ArmMarks(man.dictionary, {n: mk.id for n, mk in man.marks_pskm_mm.items()},
                   {n: np.asarray(mk.center, float) for n, mk in man.marks_pskm_mm.items()},
                   {n: mk.size_mm for n, mk in man.marks_pskm_mm.items()})
    bg_rel = ctx.session.survey_images()["left"]
    bg_path = ctx.session.path(bg_rel)
    inputs = LazmaInputs(
        ref, ctl, files, ctx.session.path(files[0]).read_bytes() == ctx.session.path(files[1]).read_bytes(),
        lambda: read_gray(bg_path, bg_rel) if bg_path.is_file() else None, bg_rel,
        {p: r["left"] for p, r in ctx.session.registration_images().items() if ctx.session.path(r["left"]).is_file()},
        lambda rel: read_gray(ctx.session.path(rel), rel))
    sol, checks = align_checked(inputs, control, rig, reg, man.gzu_center_pskm_mm, man.gzu_top_pskm_mm,
                                m.lazma.gzu_roi_px, arm, opts, int(ctx.rng(5).integers(0, 2 ** 31 - 1)))
    verdict = "pass" if 3 * sol.sigma_mm <= m.requirements.lazma_error_mm else "fail"
    confirmed = command_confirmed(checks)
    write_artifact(ctx.outputs["lazma"], Lazma.build({
        **sol.body, "checks": checks, "control_command_check": confirmed[0] if confirmed else None,
        "control_command_confirmed_mm": confirmed[1] if confirmed else None}, ctx.session.id))
    off = sol.body["offset_oskm_mm"]
    metrics = {"offset_mm": float(np.linalg.norm(off)), "n_inliers": float(sol.n_used), "fit_rms_mm": sol.fit_rms_mm,
               "rotation_deg": sol.rotation_deg, "shift_px": float(np.linalg.norm(sol.shift_px)),
               "sigma_mm": sol.sigma_mm, "radius_3sigma_mm": 3 * sol.sigma_mm,
               **({"control_command_confirmed_mm": confirmed[1]} if confirmed else {})}
    ctx.log.info("align_lazma: offset (%.2f, %.2f) mm, %d of %d patches, σ %.2f mm", off[0], off[1], sol.n_used,
                 len(sol.uv_ref), sol.sigma_mm)
    return StageResult(metrics=metrics, details={"method": sol.body["methods"][sol.body["method"]]["method"],
                                                 "geometry_model": sol.body["geometry_model"]},
                       warnings=sol.warnings + warnings_of(checks), verdicts={"lazma": verdict})


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("align_lazma")
