"""Consistency checks of the LAZMA alignment (issue 20): what the earlier stages predict the two
images must show, against what they show. Each check is one :class:`pipeline.artifacts.CheckRec`
(:mod:`pipeline.photogrammetry.checks`).

What can be predicted without the alignment:

* the control image differs from the reference (the arm moved between them): a copy of one
  image in both slots, or two near-identical files, changes no pixel beyond the noise;
* where the arm is in the control image: the control command, the estimated radial error, the
  design PSKM pose and the registration (``osk_to_oskm``) put the arm marks (``marks_pskm_mm``)
  at known OSKM points, and the rig projects them. A control image taken at another command,
  of another session, or the two images swapped, shows the marks elsewhere (by the control
  offset when swapped, and then the reference image shows them where the control command puts
  them).

And with it: the measured motion carries the arm from the control pose back to the reference
pose, so the marks in the reference image, and the GZU there within ``lazma.gzu_roi_px`` when
the manifest gives it.

Without marks (and without the GZU's size): which image shows the GZU where the control command
puts it, from the half-turn symmetry of the GZU's edges on its top-face plane about the predicted
axis against about the axis a swapped pair implies (:func:`gzu_order`, :mod:`.silhouette`).

σ of the prediction: the registration's residual at its own poses (``registration.json``
``rms_mm``: the GZU centre realized by the commands against where the images put it, so it holds
the registration's and the kinematic model's error at a pose) and the mark detection's; the
refusal level is ``K_SIGMA`` (4) of it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_least, at_most, skipped
from pipeline.photogrammetry.kinematics import Command, apply_radial_error, design_pskm_to_oskm
from pipeline.photogrammetry.marks.arm import diagonal_center
from pipeline.photogrammetry.marks.aruco import detect_aruco
from pipeline.photogrammetry.rig import Registration, Rig

from .direct import change_mask
from .geometry import LazmaGeometry, backproject_to_plane
from .locate import MIN_POINTS as LOCATE_MIN_POINTS
from .locate import control_position as locate_control
from .locate import control_position_check, pose_views
from .search import GzuSearch
from .silhouette import MIN_POINTS, RING, RING_MARKS, gain_offset, gzu_order_check, image_noise, order_figures
from .solve import LazmaSolution

__all__ = ["ArmMarks", "MarkPositions", "MarksSeen", "arm_marks_px", "changed_area_check", "checks_after",
           "checks_before", "control_marks_check", "control_position", "gzu_order", "mark_errors", "marks_at_command",
           "marks_moved_back", "prediction_sigma_mm", "reference_marks_check", "reference_roi_check",
           "registration_sigma_mm",
           "same_view_check"]

K_SIGMA = 4.0
"""Refusal level of the position checks, in σ of the prediction (σ: the RMS radius of a horizontal
error; a 2-D Gaussian error exceeds k times its RMS radius with probability exp(−k²): 1e-7 at 4)."""
MARK_SIGMA_PX = 0.3
"""σ (px) of an ArUco marker centre from its four sub-pixel corners (the diagonals' intersection),
a conservative bound of what ``detect_marks`` measures on the arm marks (0.05–0.2 px)."""


# --------------------------------------------------------------------------- measurements


def arm_marks_px(img: np.ndarray, dictionary: str, marks: Mapping[str, int], rig: Rig,
                 size_px: Mapping[str, float] | None = None) -> dict[str, np.ndarray]:
    """The arm marks found in a left image: name → centre (2,) px (the intersection of the
    ArUco marker's diagonals, in undistorted coordinates, mapped back to pixels).

    Parameters
    ----------
    img : (H, W) float image in [0, 1]
    dictionary : the ArUco dictionary name (``cv2.aruco`` constant, e.g. ``DICT_4X4_50``)
    marks : mark name → ArUco id; an id seen more than once is ambiguous and left out
    size_px : mark name → its expected side (px, size over depth, face on); a marker whose mean
        diagonal / √2 is outside 0.5–1.6 times it is not that mark (a false decode) and left out
    """
    u8 = np.clip(np.rint(np.asarray(img, float) * 255.0), 0, 255).astype(np.uint8)
    hits = detect_aruco(u8, [dictionary])
    cam = rig.left
    out: dict[str, np.ndarray] = {}
    for name, mid in marks.items():
        h = [x for x in hits if x.id == mid]
        if len(h) != 1:
            continue
        if size_px is not None and name in size_px:
            q = h[0].corners
            side = 0.5 * (np.linalg.norm(q[0] - q[2]) + np.linalg.norm(q[1] - q[3])) / math.sqrt(2.0)
            if not 0.5 <= side / size_px[name] <= 1.6:
                continue
        c = diagonal_center(cam.undistort_normalized(h[0].corners))
        out[name] = cam.normalized_to_pixels(c[None])[0]
    return out


def marks_at_command(control: Command, reg: Registration, gzu_center_pskm: ArrayLike,
                     marks_pskm: Mapping[str, ArrayLike]) -> dict[str, np.ndarray]:
    """Where the arm marks are (name → (3,) mm, OSKM) when the arm realizes ``control`` under the
    estimated radial error, in the design PSKM pose."""
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    return {n: T.apply(np.asarray(x, float)[None])[0] for n, x in marks_pskm.items()}


def marks_moved_back(marks_oskm: Mapping[str, np.ndarray], geom: LazmaGeometry) -> dict[str, np.ndarray]:
    """The marks carried from the control pose back to the reference pose by the measured GZU
    motion (``Q = R(θ) P + τ`` horizontally, reference → control; heights unchanged)."""
    c, s = math.cos(geom.theta_rad), math.sin(geom.theta_rad)
    R = np.array([[c, -s], [s, c]])
    return {n: np.array([*(R.T @ (x[:2] - geom.tau_mm)), x[2]]) for n, x in marks_oskm.items()}


@dataclass(frozen=True)
class MarkPositions:
    """Arm marks seen in one image against where they are predicted.

    Attributes
    ----------
    names : the marks seen (and predicted)
    error_mm : (M, 2) array, mm, OSKM
        Seen minus predicted, horizontally, at the predicted mark's height.
    px_per_mm : float
        Image scale at the marks (mean), px per mm.
    """

    names: list[str]
    error_mm: np.ndarray
    px_per_mm: float

    @property
    def rms_mm(self) -> float:
        """RMS horizontal distance (mm) of the marks from their predicted places (nan without marks)."""
        if not self.names:
            return float("nan")
        return math.sqrt(float(np.mean(np.sum(self.error_mm ** 2, axis=1))))


def mark_errors(seen_px: Mapping[str, np.ndarray], pred_oskm: Mapping[str, np.ndarray], rig: Rig,
                reg: Registration) -> MarkPositions:
    """Each seen mark back-projected onto the horizontal plane of its predicted centre, minus the
    predicted centre (mm, OSKM)."""
    names = [n for n in seen_px if n in pred_oskm]
    err = np.zeros((len(names), 2))
    ppm = []
    for i, n in enumerate(names):
        X = pred_oskm[n]
        err[i] = backproject_to_plane(np.asarray(seen_px[n])[None], rig, reg, float(X[2]))[0, :2] - X[:2]
        Xc = (rig.osk_to_left @ reg.osk_to_oskm.inverse()).apply(X[None])[0]
        ppm.append(rig.left.fx / max(Xc[2], 1e-6))
    return MarkPositions(names, err, float(np.mean(ppm)) if ppm else float("nan"))


def registration_sigma_mm(pose_residuals_mm: Sequence[float], rms_mm: float | None) -> float | None:
    """RMS (mm, 3-D) of the registration's GZU residuals at its poses, the largest left out when
    there are more than three (one pose with a bad mark does not set the σ of every prediction);
    ``rms_mm`` when the poses' residuals are not given."""
    r = np.asarray([v for v in pose_residuals_mm if v is not None and math.isfinite(v)], float)
    if r.size == 0:
        return rms_mm
    if r.size > 3:
        r = np.sort(r)[:-1]
    return math.sqrt(float(np.mean(r ** 2)))


def prediction_sigma_mm(registration_rms_mm: float | None, px_per_mm: float) -> float:
    """σ (mm, RMS radius of the horizontal error) of where a mark is predicted at a command: the
    registration's GZU residual at its poses (:func:`registration_sigma_mm`, an RMS of 3-D residuals:
    registration and kinematic model; its horizontal part √(2/3) of it; 2 mm when the registration
    gives none) and the detection's (``MARK_SIGMA_PX`` per axis through the image scale)."""
    ok = registration_rms_mm is not None and math.isfinite(registration_rms_mm)
    reg_s = math.sqrt(2.0 / 3.0) * float(registration_rms_mm) if ok else 2.0  # type: ignore[arg-type]
    det = math.sqrt(2.0) * MARK_SIGMA_PX / px_per_mm if math.isfinite(px_per_mm) and px_per_mm > 0 else 0.0
    return math.hypot(reg_s, det)


# --------------------------------------------------------------------------- checks


def changed_area_check(ref: np.ndarray, ctl: np.ndarray, grow_px: int, min_area_px: float, identical: bool,
                       files: Sequence[str]) -> CheckRec:
    """``align_lazma.images_differ``: the pixels that differ between the two images beyond 6σ of
    their noise (``change_mask`` over the whole image, after a global gain and offset), against
    the fewest the direct method needs near the GZU (``min_area_px``: four patches).
    ``identical``: the two files hold the same bytes."""
    full = np.ones(ref.shape, bool)
    # a global gain and offset between the two (another day's exposure) is not a change
    gain, bias = gain_offset(ref, ctl)
    t = np.multiply(ref, gain, dtype=np.float64)
    t += bias
    mask, _ = change_mask(t.astype(np.float32), ctl, full, grow_px, with_noise=False)
    n = float(mask.sum())
    if identical:
        ev = f"{files[0]} and {files[1]} are the same file content: is the reference image given twice?"
    else:
        ev = (f"{files[1]} differs from {files[0]} nowhere beyond the noise ({n:.0f} px changed), although the arm "
              "moved between them: is the same image given twice (a copy)?")
    return at_least("align_lazma.images_differ", "pixels that differ between the reference and the control image "
                    "(beyond 6σ of the noise) against the area the direct method needs near the GZU",
                    0.0 if identical else n, min_area_px, "px",
                    threshold_basis="change beyond 6σ of the image noise; at least 4 patches (the direct "
                                    "method's own minimum inside the GZU region)", evidence=ev, files=files)


def differs_mask(a: np.ndarray, b: np.ndarray, noise: tuple[float, float] | None = None) -> np.ndarray:
    """(H, W) bool: where ``b`` differs from ``a`` beyond 6σ of the noise of their 3 × 3 mean
    difference, after a global gain and offset (another exposure); σ from each image's own noise
    (:func:`.silhouette.image_noise`; ``noise``: the two, when already measured), not from the
    difference (which a wholly different image would inflate)."""
    gain, bias = gain_offset(a, b)
    # b − (gain · a + bias) in float64, in one buffer
    t = np.multiply(a, gain, dtype=np.float64)
    t += bias
    np.subtract(b, t, out=t, dtype=np.float64)
    d = cv2.blur(t.astype(np.float32), (3, 3))
    na, nb = (image_noise(a), image_noise(b)) if noise is None else noise
    sigma = math.hypot(gain * na, nb) / 3.0
    return np.asarray(np.abs(d) > 6.0 * max(sigma, 1e-4))


def same_view_check(ref: np.ndarray, ctl: np.ndarray, background: np.ndarray | None, files: Sequence[str],
                    background_file: str, noise: Sequence[float] | None = None) -> CheckRec:
    """``align_lazma.same_view``: the fraction of the image that differs between the reference and
    the control image, at most twice the arm's silhouette (the smaller of the two images' areas
    that differ from ``background``, the survey's left image: the same fixed camera, arm stowed).

    Between two images of one session only the arm (and its shadow) changes, so what changes
    is the arm's in one of them; an image of another session (another terrain, another rig, another
    pointing) differs from the other nearly everywhere. The evidence names the image that differs
    more from the background. ``noise``: the three images' :func:`.silhouette.image_noise`
    (reference, control, background), when already measured."""
    name = "align_lazma.same_view"
    what = (f"the image area that differs between the reference and the control image against the arm's silhouette "
            f"in them (where they differ from {background_file})")
    if background is None or background.shape != ref.shape:
        return skipped(name, what, "fraction", f"{background_file} not found or of another size", files)
    n_ref, n_ctl, n_bg = ((image_noise(ref), image_noise(ctl), image_noise(background)) if noise is None
                          else (float(noise[0]), float(noise[1]), float(noise[2])))
    changed = float(differs_mask(ref, ctl, (n_ref, n_ctl)).mean())
    arm_ref = float(differs_mask(background, ref, (n_bg, n_ref)).mean())
    arm_ctl = float(differs_mask(background, ctl, (n_bg, n_ctl)).mean())
    thr = 2.0 * min(arm_ref, arm_ctl)
    odd = files[1] if arm_ctl > arm_ref else files[0]
    ev = (f"{changed:.0%} of the image differs between {files[0]} and {files[1]}, where the arm covers "
          f"{arm_ref:.0%} and {arm_ctl:.0%} of them (against {background_file}): is {odd} of another session or "
          f"another camera pointing?")
    return at_most(name, what, changed, thr, "fraction",
                   threshold_basis=f"what changes between the images is the arm's in one of them: twice the smaller "
                                   f"arm silhouette (the images' difference from {background_file} beyond 6σ of "
                                   "their noise)", evidence=ev, files=files)


def control_marks_check(ctl: MarkPositions, ref_at_control: MarkPositions, sigma_mm: float,
                        files: Sequence[str]) -> CheckRec:
    """``align_lazma.control_marks``: the arm marks in the control image against where
    ``control_command`` puts them (RMS horizontal distance, mm), at most ``K_SIGMA`` σ of the
    prediction. The evidence says what the reference image shows there (swapped, or neither)."""
    name = "align_lazma.control_marks"
    what = "arm marks seen in the control image against where control_command, the registration and the rig put them"
    if not ctl.names:
        return skipped(name, what, "mm", "no arm mark found in the control image", files)
    e = ctl.rms_mm
    thr = K_SIGMA * sigma_mm
    if ref_at_control.names and ref_at_control.rms_mm <= thr < e:
        hint = (f"the reference image shows them where control_command puts them ({ref_at_control.rms_mm:.1f} mm): "
                "are reference and control swapped?")
    else:
        hint = "was the control image taken at another command, or in another session?"
    ev = (f"the arm marks ({', '.join(ctl.names)}) in {files[1]} are {e:.1f} mm from where control_command puts "
          f"them, σ {sigma_mm:.2f} mm: {hint}")
    return at_most(name, what, e, thr, "mm", threshold_basis=f"{K_SIGMA:g}σ of the prediction (σ {sigma_mm:.2f} mm: "
                   "the registration's GZU residual RMS at its poses without the largest, registration and "
                   "kinematic model, with the mark detection's)", evidence=ev, files=files)


def reference_marks_check(ref: MarkPositions, sigma_mm: float, files: Sequence[str]) -> CheckRec:
    """``align_lazma.reference_marks``: the arm marks in the reference image against where the
    measured GZU motion carries the same marks of the control image back (RMS horizontal distance,
    mm): the arm's motion that the marks show against the GZU's that the alignment measured."""
    name = "align_lazma.reference_marks"
    what = ("arm marks seen in the reference image against the control image's, carried back by the measured "
            "GZU motion")
    if not ref.names:
        return skipped(name, what, "mm", "no arm mark found in both images", files)
    ev = (f"the arm marks ({', '.join(ref.names)}) in {files[0]} are {ref.rms_mm:.1f} mm from where the GZU motion "
          f"measured between the images puts them, σ {sigma_mm:.2f} mm: are both images of this session, is the "
          f"GZU in {files[0]} over the window? (else the GZU alignment is off by as much)")
    return at_most(name, what, ref.rms_mm, K_SIGMA * sigma_mm, "mm",
                   threshold_basis=f"{K_SIGMA:g}σ (σ {sigma_mm:.2f} mm: the mark detection's in both images, the "
                                   "measured offset's and its rotation's at the marks' lever arm)", evidence=ev,
                   files=files)


ROI_FIELD = "session.yaml: lazma.gzu_roi_px"
"""The manifest field a reference_roi refusal names beside the two images (either may be wrong)."""


def reference_roi_check(uv_ref: np.ndarray, uv_ctl: np.ndarray, roi_px: ArrayLike | None, margin_px: float,
                        px_per_mm: float, files: Sequence[str], min_near: float = 0.2) -> CheckRec:
    """``align_lazma.reference_roi``: how far (mm on the top face, 90th percentile) the GZU points
    of the reference image lie outside ``lazma.gzu_roi_px`` (grown by ``margin_px``, half a
    patch), at most 2 mm; the evidence says whether the control image's points fit the box better.

    Only the points that lie in the box in one image at least count, when they are at least
    ``min_near`` of all: at a small motion the points' heights are resolved too coarsely to tell
    the top face from the arm beside it, and those of the arm lie outside the box in both images
    (they say nothing of which image is which). A box that holds too few points in either image
    is judged on all of them (a box of another image)."""
    name = "align_lazma.reference_roi"
    what = "GZU points of the reference image against lazma.gzu_roi_px (the GZU's box in the reference image)"
    if roi_px is None:
        return skipped(name, what, "mm", "lazma.gzu_roi_px not given", files)
    if len(uv_ref) == 0:
        return skipped(name, what, "mm", "no GZU points", files)
    x0, y0, x1, y1 = (float(v) for v in np.asarray(roi_px, float).ravel()[:4])

    def outside(uv: np.ndarray) -> np.ndarray:
        dx = np.maximum(0.0, np.maximum(x0 - margin_px - uv[:, 0], uv[:, 0] - x1 - margin_px))
        dy = np.maximum(0.0, np.maximum(y0 - margin_px - uv[:, 1], uv[:, 1] - y1 - margin_px))
        return np.hypot(dx, dy) / px_per_mm

    o_ref, o_ctl = outside(np.asarray(uv_ref, float)), outside(np.asarray(uv_ctl, float))
    near = (o_ref == 0.0) | (o_ctl == 0.0)
    enough = bool(near.sum() >= max(3, min_near * len(near)))
    keep = near if enough else np.ones_like(near)
    e_ref, e_ctl = (float(np.percentile(o[keep], 90)) for o in (o_ref, o_ctl))
    hint = ("the control image's GZU lies inside it: are reference and control swapped?" if enough and e_ctl < e_ref
            else "is gzu_roi_px of this reference image?")
    used = (f"{int(keep.sum())} of {len(keep)} points, those in the box in either image" if enough
            else f"all {len(keep)} points: too few lie in the box in either image")
    ev = f"the GZU in {files[0]} lies {e_ref:.1f} mm outside lazma.gzu_roi_px ({used}): {hint}"
    return at_most(name, what, e_ref, 2.0, "mm", threshold_basis="the box's own rounding and the patch half size "
                   "(margin), plus 2 mm", evidence=ev, files=[*files, ROI_FIELD])


# --------------------------------------------------------------------------- the stage's checks


@dataclass(frozen=True)
class ArmMarks:
    """The arm marks of the manifest: ArUco ``dictionary``, name → id, name → centre (3,) mm, PSKM,
    name → side (mm)."""

    dictionary: str
    ids: dict[str, int]
    centres_pskm: dict[str, np.ndarray]
    sizes_mm: dict[str, float]


@dataclass(frozen=True)
class MarksSeen:
    """Arm marks found in the two images (name → centre px), and the σ (mm) of their predicted places."""

    reference: dict[str, np.ndarray]
    control: dict[str, np.ndarray]
    sigma_mm: float
    at_control: dict[str, np.ndarray]


def checks_before(ref: np.ndarray, ctl: np.ndarray, identical: bool, search: GzuSearch, control: Command, rig: Rig,
                  reg: Registration, pose_residuals_mm: Sequence[float], registration_rms_mm: float | None,
                  gzu_center_pskm: ArrayLike, arm: ArmMarks,
                  patch_mm: float, files: Sequence[str]) -> tuple[list[CheckRec], MarksSeen]:
    """The checks that need no alignment (``images_differ``, ``control_marks``), run before it.

    Parameters
    ----------
    ref, ctl : (H, W) float images in [0, 1] (reference, control)
    identical : the two files hold the same bytes
    pose_residuals_mm, registration_rms_mm : the registration's GZU residual (mm) at each pose it
        used, and their RMS (``registration.json``)
    files : the two images' session-relative paths (reference, control)
    """
    patch = max(9, int(round(patch_mm * search.px_per_mm)) | 1)
    out = [changed_area_check(ref, ctl, patch // 2, 4 * patch * patch, identical, files)]
    pred = marks_at_command(control, reg, gzu_center_pskm, arm.centres_pskm)
    to_left = rig.osk_to_left @ reg.osk_to_oskm.inverse()
    size = {n: arm.sizes_mm[n] * rig.left.fx / max(float(to_left.apply(x[None])[0, 2]), 1e-6)
            for n, x in pred.items() if n in arm.sizes_mm}
    seen_ctl = arm_marks_px(ctl, arm.dictionary, arm.ids, rig, size)
    seen_ref = arm_marks_px(ref, arm.dictionary, arm.ids, rig, size)
    e_ctl = mark_errors(seen_ctl, pred, rig, reg)
    e_ref = mark_errors(seen_ref, pred, rig, reg)
    ppm = e_ctl.px_per_mm if e_ctl.names else e_ref.px_per_mm
    sigma = prediction_sigma_mm(registration_sigma_mm(pose_residuals_mm, registration_rms_mm), ppm)
    out.append(control_marks_check(e_ctl, e_ref, sigma, files))
    return out, MarksSeen(seen_ref, seen_ctl, sigma, pred)


def gzu_order(sol: LazmaSolution, ref: np.ndarray, ctl: np.ndarray, background: np.ndarray | None, seen: MarksSeen,
              rig: Rig, reg: Registration, files: Sequence[str], why_not: str = "",
              noise: Sequence[float] | None = None) -> CheckRec:
    """``align_lazma.gzu_order`` (:mod:`.silhouette`): which image shows the GZU where the control
    command puts it, from the half-turn symmetry of the GZU's edges on its top-face plane (no
    marks, no GZU size).

    Parameters
    ----------
    ref, ctl : (H, W) float images in [0, 1] (reference, control)
    background : the survey's left image, or None; not needed by the figure (it is kept in the
        signature for the stage; ``why_not`` is not used either)
    noise : the two images' :func:`.silhouette.image_noise` (reference, control), when already measured
    """
    marks = bool(seen.control)
    used = sol.fit.used
    if int(used.sum()) < MIN_POINTS:
        return gzu_order_check(None, seen.sigma_mm, marks, files,
                               f"{int(used.sum())} GZU points on its top face (< {MIN_POINTS})")
    z = sol.search.z_top
    to_cam = reg.osk_to_oskm.inverse()

    def uv_of(xy: np.ndarray) -> np.ndarray:
        return rig.left.project(to_cam.apply(np.column_stack([xy, np.full(len(xy), z)])), rig.osk_to_left)

    camera = (reg.osk_to_oskm @ rig.osk_to_left.inverse()).t[:2]
    fig = order_figures(ref, ctl, uv_of, backproject_to_plane(sol.uv_ctl[used], rig, reg, z)[:, :2],
                        sol.fit.geometry.centre_ctl, np.asarray(sol.body["offset_oskm_mm"], float)[:2], camera,
                        seen.sigma_mm, None if noise is None else (float(noise[0]), float(noise[1])),
                        RING_MARKS if marks else RING)
    return gzu_order_check(fig, seen.sigma_mm, marks, files)


def checks_after(sol: LazmaSolution, seen: MarksSeen, rig: Rig, reg: Registration, roi_px: ArrayLike | None,
                 patch_mm: float, files: Sequence[str]) -> list[CheckRec]:
    """The checks of the alignment's result (``reference_marks``, ``reference_roi``, and the
    direct/SIFT agreement as a record); ``gzu_order`` is :func:`gzu_order`."""
    geom = sol.fit.geometry
    used = sol.fit.used
    both = [n for n in seen.reference if n in seen.control]
    ctl_at = mark_errors({n: seen.control[n] for n in both}, seen.at_control, rig, reg)
    seen_ctl = {n: seen.at_control[n] + np.array([*ctl_at.error_mm[i], 0.0]) for i, n in enumerate(ctl_at.names)}
    e_ref = mark_errors({n: seen.reference[n] for n in both}, marks_moved_back(seen_ctl, geom), rig, reg)
    off_s = math.sqrt(max(float(np.trace(np.asarray(sol.body["cov_offset_mm"], float))), 0.0))
    det = 2.0 * MARK_SIGMA_PX / e_ref.px_per_mm if e_ref.names else 0.0
    # the motion's rotation error at the marks' lever arm from the GZU centre
    lever = [float(np.linalg.norm(seen.at_control[n][:2] - geom.centre_ctl)) for n in e_ref.names]
    rot_s = math.sqrt(max(float(sol.fit.cov_motion[0, 0]), 0.0)) * (math.sqrt(float(np.mean(np.square(lever))))
                                                                    if lever else 0.0)
    out = [reference_marks_check(e_ref, math.sqrt(det ** 2 + off_s ** 2 + rot_s ** 2), files)]
    ppm = sol.search.px_per_mm
    out.append(reference_roi_check(sol.uv_ref[used], sol.uv_ctl[used], roi_px, 0.5 * patch_mm * ppm, ppm, files))
    ag = sol.body.get("agreement")
    what = "the direct method's GZU offset against SIFT's, in σ of their difference"
    if ag is None:
        out.append(skipped("align_lazma.methods_agree", what, "sigma", "SIFT found too little to compare", files))
    else:
        out.append(at_most("align_lazma.methods_agree", what, float(ag["distance_sigma"]), float(ag["max_sigma"]),
                           "sigma", threshold_basis="max_disagreement_sigma σ of the two offsets' difference "
                           "(their matching covariances)", evidence="the two alignment methods disagree", files=files))
    return out


def control_position(sol: LazmaSolution, ctl: np.ndarray, control: Command, seen: MarksSeen, rig: Rig,
                     reg: Registration, gzu_center_pskm: ArrayLike, gzu_top_pskm: ArrayLike,
                     registration_left: Mapping[str, str], read: Callable[[str], np.ndarray],
                     files: Sequence[str]) -> CheckRec:
    """``align_lazma.control_position`` (:mod:`.locate`): the control image's GZU against where
    ``control_command`` puts it, located by the registration images' top faces (where their arm marks
    put the GZU). With arm marks seen in the control image (``control_marks`` compares them and
    refuses) it is recorded and warns at most; without registration images it cannot be made.

    Parameters
    ----------
    registration_left : pose name → the pose's left image (session-relative path; those that exist)
    read : session-relative path → (H, W) float image in [0, 1]
    """
    marks = bool(seen.control)
    poses = pose_views(reg, rig, gzu_center_pskm, gzu_top_pskm, registration_left, ctl.shape)
    if not poses:
        return control_position_check(None, seen.sigma_mm, marks, files,
                                      "no registration left image shows the GZU's top face")
    used = sol.fit.used
    fig = locate_control(ctl, sol.uv_ctl[used], control, rig, reg, gzu_center_pskm, gzu_top_pskm, poses, read)
    why = f"{int(used.sum())} GZU points on its top face (< {LOCATE_MIN_POINTS})" if fig is None else ""
    return control_position_check(fig, seen.sigma_mm, marks, files, why,
                                  np.asarray(sol.body["offset_oskm_mm"], float)[:2])
