"""Slot checks of the calibration and registration images (issue 20): is every image the one
its slot says it is?

Each function is pure: it measures one thing from what a stage already has (the decoded
pixels, the PnP poses from the nominal cameras, the joint adjustment's residuals, a pose's
arm marks) and returns :class:`pipeline.artifacts.CheckRec` records built by
:mod:`pipeline.photogrammetry.checks`. The stages (``detect_marks``, ``orient``,
``register_arm``) write them into their artifact's ``checks``, warn on ``warn`` and refuse on
``fail`` (:func:`pipeline.photogrammetry.checks.enforce`: exit 2 naming the files).

What each slot mistake does to them:

* the same image in two slots (a copy): :func:`distinct_images` (identical pixels);
* left and right swapped in a calibration position: :func:`stereo_vs_nominal` (the right
  camera on the wrong side of the left one, ~180 deg off the nominal baseline direction);
* a calibration image of another position or of another session: :func:`stereo_vs_nominal`
  when its pose is far off, :func:`image_fit` when it is near (the joint adjustment cannot fit
  the image together with the others: its residuals are many times those of every other image);
* a registration pose's image from another pose or session: the pose's left and right marks
  do not meet (:func:`pose_checks`, ``ray_gap``: the pose is set aside with its reason), and
  a pose's pair from another pose: the GZU is far from where its command puts it
  (:func:`gzu_residual`: refused).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.artifacts.base import CheckRec
from pipeline.common.distributions import chi2_ppf
from pipeline.common.images import pixel_digest  # the digest lives beside the decoder (detect_marks' workers)
from pipeline.photogrammetry.adjustment import SIDES, Observations
from pipeline.photogrammetry.adjustment_start import PnpPose, pnp_pose
from pipeline.photogrammetry.checks import at_least, at_most, skipped
from pipeline.photogrammetry.geometry import Camera, Transform, rotation_angle_deg

__all__ = ["pixel_digest", "distinct_images", "pnp_fit", "calibration_pnp", "stereo_vs_nominal", "stereo_row",
           "image_rms", "image_fit", "dot_fit", "pose_checks", "chi2_bound", "gzu_residual"]


# --------------------------------------------------------------------------- the same image twice


def distinct_images(digests: Mapping[str, str], stage: str, what: str = "calibration and registration") -> CheckRec:
    """One check: no two slots hold the same pixels.

    Parameters
    ----------
    digests : image path (session-relative) → :func:`pixel_digest`
    stage : the stage's name (the check is ``<stage>.distinct_images``)
    what : which images, in words

    Two images of a real camera are never equal pixel for pixel (sensor noise), so any equal
    pair is a file in the wrong slot: the threshold is 0 pairs.
    """
    by: dict[str, list[str]] = {}
    for rel, d in digests.items():
        by.setdefault(d, []).append(rel)
    groups = [sorted(g) for g in by.values() if len(g) > 1]
    dup = sum(len(g) - 1 for g in groups)
    files = [f for g in groups for f in g]
    ev = "; ".join(f"{' and '.join(g)} hold the same pixels" for g in groups)
    return at_most(f"{stage}.distinct_images", f"the decoded pixels of every {what} image against every other",
                   dup, 0, "copies", threshold_basis="two exposures are never equal pixel for pixel (sensor noise)",
                   evidence=f"{ev}: the same image in two slots" if groups else "", files=files)


# --------------------------------------------------------------------------- calibration: one image


def _short(image: str) -> str:
    """``calibration/to_left/left.png`` → ``to_left.left`` (for check names)."""
    return image.removeprefix("calibration/").rsplit(".", 1)[0].replace("/", ".")


def pnp_fit(image: str, rms_px: float, n: int, in_front: bool, max_rms_px: float) -> CheckRec:
    """An image's dots fit one camera pose (PnP with the nominal camera), in front of the camera.

    A non-finite ``rms_px`` (no pose found) or a pose behind the camera fails."""
    ok = in_front and np.isfinite(rms_px)
    return at_most(f"orient.pnp_fit.{_short(image)}",
                   f"the {n} dots of {image} against one camera pose with the nominal camera",
                   rms_px if ok else float("nan"), max_rms_px, "px",
                   threshold_basis="the nominal camera's misfit (focal and distortion a few % off) with margin: "
                                   "a gross test of the dots' identities",
                   evidence=f"its {n} dots do not fit one camera pose"
                            f"{'' if in_front else ' in front of the camera'}: wrong test object or wrong identities",
                   files=[image])


def calibration_pnp(obs: Observations, positions: Sequence[str], nominal: Mapping[str, Camera], max_rms_px: float
                    ) -> tuple[dict[tuple[str, str], PnpPose], list[CheckRec]]:
    """PnP per calibration image with the nominal cameras, and its :func:`pnp_fit` check.

    Returns the poses by (position, side) of the images that gave one, and one check per image
    (an image whose PnP raised has a failed check and no pose)."""
    poses: dict[tuple[str, str], PnpPose] = {}
    checks = []
    for k, img in enumerate(obs.images):
        p, side = positions[k // 2], SIDES[k % 2]
        sel = obs.image_index == k
        try:
            pose = pnp_pose(obs.X[sel], obs.xy[sel], nominal[side], p, side, img)
        except Exception:  # cv2.error on degenerate input: the check fails below
            checks.append(pnp_fit(img, float("nan"), int(sel.sum()), True, max_rms_px))
            continue
        checks.append(pnp_fit(img, pose.rms_px, pose.n, bool(pose.position_to_cam.t[2] > 0), max_rms_px))
        poses[(p, side)] = pose
    return poses, checks


# --------------------------------------------------------------------------- calibration: a position's pair


def _stereo(pos_to_left: Transform, pos_to_right: Transform, l2r: Transform) -> tuple[float, float, float]:
    """(baseline direction error deg, relative rotation error deg, baseline ratio) of a position's
    own stereo pose against ``l2r``."""
    own = pos_to_right @ pos_to_left.inverse()
    c, c_ref = own.src_origin_from_dst(), l2r.src_origin_from_dst()
    cosang = c @ c_ref / (np.linalg.norm(c) * np.linalg.norm(c_ref))
    ang = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    rot = rotation_angle_deg(own.R @ l2r.R.T)
    return ang, rot, float(np.linalg.norm(c) / np.linalg.norm(c_ref))


def stereo_vs_nominal(position: str, left: str, right: str, pos_to_left: Transform, pos_to_right: Transform,
                      nominal_l2r: Transform, swap_deg: float, rot_deg: float,
                      max_ratio: float = 2.0) -> list[CheckRec]:
    """A position's own stereo pose (its two PnP poses) against the nominal rig: three checks.

    Parameters
    ----------
    position : the calibration position
    left, right : its image paths
    pos_to_left, pos_to_right : ``<position>_to_left`` / ``_to_right`` from PnP, mm
    nominal_l2r : ``rig_nominal.left_to_right`` (session.yaml)
    swap_deg, rot_deg : refusal levels of the baseline direction and relative rotation errors, deg
    max_ratio : refusal level of the baseline length ratio (either way)

    The nominal rig is a starting value, a few degrees off the real one; the PnP poses use the
    nominal cameras. These are gross tests: left and right swapped put the right camera ~180 deg
    off, an image of another position turns the relative rotation by the positions' difference.
    """
    ang, rot, ratio = _stereo(pos_to_left, pos_to_right, nominal_l2r)
    files = [left, right]
    pair = f"{left} with {right}"
    swap_hint = ": left and right images swapped?" if ang > 90 else ": an image of another position or session?"
    basis = "the nominal rig's tolerance (a starting value, a few deg off the real one) with margin"
    return [
        at_most(f"orient.stereo_direction.{position}", f"the baseline direction of {pair} (PnP, nominal cameras) "
                "against the nominal rig's", ang, swap_deg, "deg", threshold_basis=basis, files=files,
                evidence=f"the right camera is {ang:.0f} deg off its nominal direction{swap_hint}"),
        at_most(f"orient.stereo_rotation.{position}", f"the relative rotation of {pair} (PnP, nominal cameras) "
                "against the nominal rig's", rot, rot_deg, "deg", threshold_basis=basis, files=files,
                evidence=f"the relative rotation is {rot:.1f} deg off the nominal{swap_hint}"),
        at_most(f"orient.stereo_baseline.{position}", f"the baseline length of {pair} (PnP) against the nominal "
                "rig's, as a ratio either way", max(ratio, 1 / ratio) if ratio > 0 else float("inf"), max_ratio,
                "x", threshold_basis=basis, files=files,
                evidence=f"the baseline is {ratio:.2f} x the nominal one: wrong images or wrong test object"),
    ]


def stereo_row(position: str, pos_to_left: Transform, pos_to_right: Transform, nominal_l2r: Transform,
               adjusted_l2r: Transform | None = None) -> dict[str, float | str]:
    """The report's row of a position: its own stereo pose against the nominal rig and, when
    given, against the adjusted one (``orientation.json: initial.stereo_checks``)."""
    ang, rot, ratio = _stereo(pos_to_left, pos_to_right, nominal_l2r)
    row: dict[str, float | str] = {"position": position, "baseline_direction_err_deg": ang,
                                   "rel_rotation_vs_nominal_deg": rot, "baseline_ratio": ratio}
    if adjusted_l2r is not None:
        a2, r2, q2 = _stereo(pos_to_left, pos_to_right, adjusted_l2r)
        row.update(baseline_direction_vs_adjusted_deg=a2, rel_rotation_vs_adjusted_deg=r2,
                   baseline_ratio_vs_adjusted=q2)
    return row


# --------------------------------------------------------------------------- calibration: after the adjustment


def image_rms(residuals_px: np.ndarray, image_index: np.ndarray, n_images: int) -> np.ndarray:
    """Per image, the RMS of the residual length of every one of its dots, inliers and rejected
    alike, px (n_images,); NaN for an image without dots."""
    r2 = np.sum(np.asarray(residuals_px, float) ** 2, axis=1)
    out = np.full(n_images, np.nan)
    for k in range(n_images):
        sel = image_index == k
        if sel.any():
            out[k] = float(np.sqrt(np.mean(r2[sel])))
    return out


def _others_median(rms_px: np.ndarray, k: int) -> float:
    """The median RMS of the images of every other position than image ``k``'s (two images a position)."""
    others = [r for j, r in enumerate(rms_px) if j // 2 != k // 2 and np.isfinite(r)]
    return float(np.median(others)) if others else float("nan")


def image_fit(images: Sequence[str], rms_px: np.ndarray, warn_k: float) -> list[CheckRec]:
    """Per calibration image: its residual RMS after the joint adjustment (all its dots,
    rejected ones too) against the median of the other positions' images. Warnings only: the
    refusal is :func:`dot_fit`'s, which these records explain.

    Parameters
    ----------
    images : the image paths, in the adjustment's order (``Observations.images``: two per position)
    rms_px : (n,) :func:`image_rms`
    warn_k : the ratio above which an image warns

    A wrong image spoils the adjusted rig for every image (on bench_small one image moved by 8 px
    raised every image's RMS from 0.04 px to 1.2-2.4 px), so this ratio stays near 2 for the
    wrong position's two images; it says which position, not whether.
    """
    out = []
    for k, (img, r) in enumerate(zip(images, rms_px)):
        name = f"orient.image_fit.{_short(img)}"
        med = _others_median(rms_px, k)
        if not np.isfinite(r) or not np.isfinite(med) or med <= 0:
            out.append(skipped(name, f"the residual RMS of {img} against the other positions' images", "x",
                               "no residuals to compare", [img]))
            continue
        ratio = float(r / med)
        out.append(at_most(name, f"the residual RMS of {img} after the joint adjustment (all its dots, rejected "
                           "ones too) against the median of the other positions' images", ratio, warn_k, "x",
                           refuse=False, threshold_basis="the other positions' images' RMS (the dots' σ as adjusted)",
                           evidence=f"its dots miss the adjusted rig by {r:.3g} px RMS, {ratio:.1f} x the other "
                                    f"positions' {med:.3g} px", files=[img]))
    return out


def dot_fit(images: Sequence[str], rms_px: np.ndarray, dot_sigma_px: float, k: float, warn_k: float) -> CheckRec:
    """The joint adjustment's residual RMS against the detector's σ of a dot: one check for the
    whole calibration, naming the position whose images fit worst.

    Parameters
    ----------
    images : the image paths (two per position); rms_px : (n,) :func:`image_rms`, px
    dot_sigma_px : the detector's median σ of a dot coordinate, px
    k, warn_k : refusal and warning levels, in units of ``sqrt(2)·dot_sigma_px`` (the expected
        length of a residual)

    Every image of one test object seen by one rig is explained by the rig and the positions'
    poses within a small multiple of the detection σ (bench_small: 0.043 px RMS, 1.8 x the
    detector's 0.017 px), whatever the session; an image of another position or session in a
    slot cannot be, and it drags the whole rig off (bench_small with one image's dots moved by
    8 px or turned by 2 deg: 1.2-2.0 px RMS, 50-85 x).
    """
    r = np.asarray(rms_px, float)
    fin = np.isfinite(r)
    total = float(np.sqrt(np.mean(r[fin] ** 2))) if fin.any() else float("nan")
    unit = float(np.sqrt(2.0) * dot_sigma_px)
    ratios = [r[j] / _others_median(r, j) if fin[j] else -1.0 for j in range(len(r))]
    worst = int(np.argmax(ratios)) if len(r) else 0
    pair = [images[2 * (worst // 2)], images[2 * (worst // 2) + 1]] if len(images) >= 2 else list(images)
    per = ", ".join(f"{_short(images[j]).split('.')[0]} {r[j]:.3g}/{r[j + 1]:.3g} px" for j in range(0, len(r) - 1, 2))
    return at_most("orient.dot_fit", "the joint adjustment's residual RMS over every calibration dot (rejected "
                   "ones too) against the detector's σ of a dot", total / unit if unit > 0 else float("nan"), k,
                   "x σ", warn_at=warn_k,
                   threshold_basis=f"{k:g} x the expected residual length sqrt(2)·{dot_sigma_px:.3g} px (the "
                                   "detector's median σ); bench_small fits at 1.8 x",
                   evidence=f"the rig cannot explain the images together ({total:.3g} px RMS; per position left/"
                            f"right {per}); {' and '.join(pair)} fit worst: an image of another position or session?",
                   files=pair)


# --------------------------------------------------------------------------- registration


def pose_checks(pose: str, files: Sequence[str], problem: str | None, fit_rms_mm: float | None,
                gap_px: float | None, max_fit_rms_mm: float, max_gap_px: float,
                chi2: float | None = None, chi2_bound: float | None = None,
                chi2_why: str | None = None, behind: bool = False) -> list[CheckRec]:
    """A registration pose's own checks; a miss sets the pose aside (``warn``), it never refuses.

    Parameters
    ----------
    pose : its name; files : its two image paths
    problem : why its marks cannot be measured at all (a mark missing, outside the image), or None
    fit_rms_mm : RMS of the triangulated marks against their design geometry, mm
    gap_px : the largest miss between a mark's left and right rays, px
    max_fit_rms_mm, max_gap_px : the levels that set the pose aside
    chi2, chi2_bound, chi2_why : the marks' χ² test (:class:`~pipeline.photogrammetry.marks_chi2.MarksTest`)
        and its bound, with its reason when it fails
    behind : the triangulated marks lie behind the left camera (what left and right swapped give)

    An image of another pose or session in one of the pose's slots: the left and right marks
    no longer meet (ray gap of many px) or their triangulation is not the design's shape.
    """
    fs = list(files)
    if problem is not None:
        return [at_least(f"register_arm.marks_found.{pose}", f"the design's arm marks found in {' and '.join(fs)}",
                         float("nan"), 1, "", refuse=False, evidence=f"set aside: {problem}", files=fs,
                         threshold_basis="every design mark in both images")]
    out = [at_most(f"register_arm.ray_gap.{pose}", f"the left and right rays of each arm mark of {pose}: "
                   "the largest miss", float("nan") if gap_px is None else gap_px, max_gap_px, "px", refuse=False,
                   threshold_basis="a few σ of the marks' detection plus the rig's (0.1 px each) with margin",
                   evidence="set aside: left and right marks do not correspond (an image of another pose or "
                            "session in one slot?)", files=fs),
           at_most(f"register_arm.marks_shape.{pose}", f"the triangulated arm marks of {pose} against their "
                   "design geometry, RMS", float("nan") if fit_rms_mm is None else fit_rms_mm, max_fit_rms_mm, "mm",
                   refuse=False, threshold_basis="a gross test: the marks' σ is a fraction of a mm",
                   evidence="set aside: the marks do not fit their design geometry"
                            + (" (they triangulate behind the cameras: left and right images swapped?)" if behind
                               else ""), files=fs)]
    if chi2 is not None and chi2_bound is not None and np.isfinite(chi2):
        out.append(at_most(f"register_arm.marks_chi2.{pose}", f"the arm marks of {pose} against the design "
                           "geometry, in their σ (χ²)", chi2, chi2_bound, "", refuse=False,
                           threshold_basis="χ² quantile of the marks' dof at marks_chi2_level, scaled by the "
                                           "session's median", evidence=f"set aside: {chi2_why or ''}", files=fs))
    return out


def chi2_bound(dof: int, level: float, scale: float = 1.0) -> float:
    """The bound of the marks' χ² test (:func:`~pipeline.photogrammetry.marks_chi2.marks_rejection`)."""
    return float(scale * chi2_ppf(level, dof)) if dof > 0 and level < 1 else float("inf")


def gzu_residual(residuals_mm: np.ndarray, poses: Sequence[str], max_mm: float) -> CheckRec:
    """The largest GZU residual of the OSK → OSKM fit against what the arm misses by.

    Parameters
    ----------
    residuals_mm : (P, 3) residuals of the used poses, mm
    poses : their names
    max_mm : the refusal level (``register_arm.max_residual_mm``)

    Pose folders swapped, a pose's pair from another pose, a command mistyped: the images and
    the commands do not agree by tens to hundreds of mm. The fit spreads the misfit over every
    pose, so the worst residuals need not be the culprits: the refusal names the poses and the
    commands together.
    """
    g = np.linalg.norm(np.asarray(residuals_mm, float), axis=1)
    worst = sorted(zip(g, poses), reverse=True)[:3]
    rms = float(np.sqrt(np.mean(g ** 2))) if len(g) else float("nan")
    return at_most("register_arm.gzu_residual", "the GZU centre measured in each pose's images against where "
                   "its command puts it, after the OSK → OSKM fit: the largest", float(g.max()) if len(g) else
                   float("nan"), max_mm, "mm",
                   threshold_basis="the arm's kinematic miss (a few mm, mostly absorbed by the radial terms) "
                                   "plus the marks' σ: 1.7 mm on bench_small, 12.6 mm with a mark 1.2 px off",
                   evidence=f"the GZU residuals of the fit reach {g.max():.0f} mm (RMS {rms:.0f} mm; "
                            f"{', '.join(f'{n} {v:.0f} mm' for v, n in worst)}), more than {max_mm:g} mm: the "
                            "poses' images and commands do not agree (pose folders swapped or renamed, a "
                            "pose's images from another pose, a command mistyped?)" if len(g) else "",
                   files=["registration.poses", "registration/"])


def radial_miss(radii_mm: Sequence[float], r_scale: float, dr_mm: float, poses: Sequence[str],
                max_mm: float) -> CheckRec:
    """The arm's radial miss the registration finds (``r·(r_scale − 1) + dr``, the realized GZU
    radius minus the commanded one) at the used poses, against what an arm can miss by.

    Parameters
    ----------
    radii_mm : (P,) commanded radii of the used poses, mm
    r_scale, dr_mm : the fitted radial terms (1, 0 where fixed)
    poses : their names
    max_mm : the refusal level (``register_arm.max_radial_miss_mm``)

    The arm misses a command by a few mm (SESSION_FORMAT.md). Radial terms of tens of mm mean
    the marks' design coordinates do not describe the arm in the images: two marks' ids swapped
    in ``manipulator.marks_pskm_mm`` (on a symmetric layout the marks still fit one rigid pose, a
    half turn away, and the GZU centre lands elsewhere by a fixed radial amount the fit takes up:
    measured 105 mm, every command 106 mm off, the registration's residuals 1.7 mm), a mark's or
    the GZU's coordinates mistyped, or every command's r off by the same amount.
    """
    r = np.asarray(radii_mm, float)
    miss = r * (r_scale - 1.0) + dr_mm
    k = int(np.argmax(np.abs(miss))) if len(miss) else 0
    worst = float(abs(miss[k])) if len(miss) else float("nan")
    return at_most("register_arm.radial_miss", "the arm's radial miss the registration finds (its radial "
                   "terms at the poses' radii) against what an arm misses by: the largest", worst, max_mm, "mm",
                   threshold_basis="the arm misses a command by a few mm (SESSION_FORMAT.md); the bench series "
                                   "simulate up to 16 mm (a 1 % scale error)",
                   evidence=f"the registration needs the arm to miss its commands radially by {worst:.0f} mm "
                            f"({poses[k] if len(miss) else '-'}: r_scale {r_scale:.4f}, dr {dr_mm:.1f} mm), more "
                            f"than {max_mm:g} mm: do the marks' ids and coordinates and gzu_center_pskm_mm in "
                            "session.yaml (manipulator) describe this arm (two marks' ids swapped?), and are the "
                            "poses' r right?",
                   files=["session.yaml: manipulator.marks_pskm_mm", "registration.poses"])


FIT_SIGMA0_MAX = 3.0
"""The least refusal level of :func:`fit_sigma0` (the registrations of 23 good sessions, 57 runs
on disk, reach sigma0 1.24)."""


def _sigma0_level(dof: int, level: float, least: float) -> float:
    """sigma0 at the χ² bound of ``dof`` degrees of freedom at ``level`` (:func:`chi2_bound`), at
    least ``least``; infinite without degrees of freedom."""
    return max(least, math.sqrt(chi2_bound(dof, level) / dof)) if dof > 0 else float("inf")


def sigma0_warn_level(dof: int) -> float:
    """The registration's sigma0 above which :func:`fit_sigma0` warns: the χ² bound of ``dof``
    degrees of freedom at 0.999 (at least 1)."""
    return _sigma0_level(dof, 0.999, 1.0)


def fit_sigma0(sigma0: float, dof: int, level: float = 0.99999, least: float = FIT_SIGMA0_MAX,
               residuals_mm: Sequence[float] = (), poses: Sequence[str] = ()) -> CheckRec:
    """The registration's residuals against their σ (the GZU centres' from the marks, with the
    orientation's): sigma0 at most the χ² bound of its degrees of freedom at ``level`` and at
    least ``least`` (a σ misjudged by that much is not the arm's: the covariance is scaled by
    sigma0² up to there).

    The spec's arm misses only radially, which the radial terms take up; residuals several times
    their σ in a pattern no radial error makes mean the design coordinates are not this arm's:
    ``gzu_center_pskm_mm`` mistyped across the arm (20 mm: sigma0 3.5, commands 26 mm off with a
    stated 3σ of 10 mm), a mark's coordinates, or commands off by varying amounts (one pose's h
    by 10 mm: sigma0 11.7; its az by 1°: 3.7). ``residuals_mm`` and ``poses``: each used pose's
    residual norm (mm) and name, the largest named in the evidence.
    """
    worst = ""
    if len(residuals_mm) and len(residuals_mm) == len(poses):
        k = int(np.argmax(residuals_mm))
        worst = f" (the largest, {residuals_mm[k]:.1f} mm, at {poses[k]})"

    bound, warn = _sigma0_level(dof, level, least), sigma0_warn_level(dof)
    return at_most("register_arm.fit_sigma0", "the registration's GZU residuals against their σ (marks, "
                   "orientation): sigma0", sigma0 if dof > 0 else 0.0, bound, "×σ", warn_at=warn,
                   threshold_basis=f"χ² of {dof} degrees of freedom at {level:g} (at least {least:g}); "
                                   f"warning above its 0.999 bound",
                   evidence=f"the GZU centres the marks give do not follow the commands as an arm does: their "
                            f"residuals are {sigma0:.1f} times their σ{worst}, in a pattern the arm's radial error "
                            "does not make: are gzu_center_pskm_mm and the marks' coordinates in session.yaml "
                            "(manipulator) this arm's, and the poses' commands right?",
                   files=["session.yaml: manipulator.gzu_center_pskm_mm", "registration.poses"])
