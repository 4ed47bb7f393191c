"""Where the GZU is in the control image, absolutely, without the arm marks (issue 20):
``align_lazma.control_position``.

The alignment measures the GZU's motion between the two LAZMA images, not where the GZU is; with
no arm mark in view nothing else locates it, so a control image taken at another command (or a
control image of another session with the same terrain) gives a confident command that misses by
the command's error. What does locate it: the registration images. Each ``registration/<pose>/left.png``
shows the same GZU, through the same left camera, at a commanded pose where its marks are seen, and
``registration.json`` holds where the marks put its centre there (``poses[].gzu_osk``). So the GZU's
top face in a registration image, at that measured place, is a template of the top face at a known
place; the control image's top face, where ``control_command`` predicts it, must match it there.

* the views: each image resampled on the horizontal plane of its own top face (the top face is
  flat and horizontal: it appears as from above, undistorted), in the GZU's own axes (PSKM X, Y:
  the GZU turns with the azimuth, ``design_pskm_to_oskm``), at ``STEP_MM``, about the predicted top
  centre (control) and about the measured one (registration pose);
* the template: the control view's square that holds the alignment's top-face points (they are on
  the top face, wherever it is), its rim included; the registration view blurred or not so that
  both have the coarser one's resolution;
* the match: normalized cross-correlation of the template over the registration view, its peak
  to a sub-sample by a parabola: the template sits ``p`` from the registration's measured centre
  where it sat ``c`` from the predicted centre in the control view, so the control GZU is
  ``c − p`` (GZU axes, turned into OSKM) from where ``control_command`` puts it;
* each of the ``N_POSES`` registration poses with the finest view of the top face gives one
  figure; the median is the measurement (one pose whose top face is hidden by the arm does not
  decide).

σ: the prediction's (:func:`.consistency.prediction_sigma_mm`: the registration's GZU residual at its
poses, registration and kinematic model), the registration's own measurement of the pose's centre
(``gzu_osk_cov``), and the match's: ``MATCH_PX`` of the coarser image's pixel on the top face (the
two images' views of the top face differ by more than their noise: another viewing direction, the
stem over another part, another pixel grid).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_most, skipped
from pipeline.photogrammetry.kinematics import Command, apply_radial_error, design_pskm_to_oskm
from pipeline.photogrammetry.rig import Registration, Rig

from .geometry import backproject_to_plane

__all__ = ["ControlPosition", "PoseView", "control_position", "control_position_check", "locate_in_pose",
           "pose_views", "top_view"]

STEP_MM = 1.0
"""Sampling step (mm) of the top-face views (the registration images see the top face at
0.3–1 px per mm)."""
SEARCH_MM = 45.0
"""The control GZU is sought this far (mm) from where ``control_command`` puts it."""
N_POSES = 3
"""Registration poses matched (those with the finest view of the top face)."""
MATCH_PX = 0.5
"""σ (px of the coarser image, per axis) of the match between two views of the top face."""
CONTROL_FIELD = "session.yaml: lazma.control_command"
"""The manifest field a refusal names beside the images."""
K_SIGMA = 4.0
"""Refusal level (σ of the figure; as the other position checks)."""
MIN_POINTS = 6
"""Fewest top-face points of the alignment to set the template."""
MIN_PEAK = 0.2
"""A match whose correlation peak is lower than this is no match (the top face hidden there). The
right place's peak on the bench sessions with the arm marks hidden: 0.23–0.84 (BENCHMARKS.md, issue
20, branch s10-trust-sweep); a false peak among the poses is set aside by their agreement."""
MIN_AGREE = 2
"""Fewest registration poses that must agree on where the control GZU is."""
FAR_K = 3.0
"""A pose that does not agree must lie this many agreement tolerances from those that do (else
the poses' views disagree by degrees, and the figure is not made)."""
RIM_MM = 6.0
"""The template reaches this far (mm) beyond the alignment's top-face points (the top face's rim)."""


@dataclass(frozen=True)
class PoseView:
    """A registration pose usable as a template of the top face: its name, the left image's path,
    the measured top centre (3,) mm OSKM, its azimuth (deg), σ (mm, horizontal RMS radius) of the
    measured centre, and the image scale on the top face (px per mm)."""

    name: str
    image: str
    top_oskm: np.ndarray
    az_deg: float
    sigma_mm: float
    px_per_mm: float


def _uv_of(rig: Rig, reg: Registration) -> Callable[[np.ndarray], np.ndarray]:
    to_osk = reg.osk_to_oskm.inverse()

    def uv(X: np.ndarray) -> np.ndarray:
        return rig.left.project(to_osk.apply(np.asarray(X, float).reshape(-1, 3)), rig.osk_to_left)

    return uv


def _axes(az_deg: float) -> np.ndarray:
    """(2, 2): the GZU's own horizontal axes (PSKM X, Y) in OSKM at azimuth ``az_deg``, as columns."""
    a = math.radians(-az_deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def px_per_mm_at(rig: Rig, reg: Registration, X: np.ndarray) -> float:
    """Image scale (px per mm) of the horizontal plane at the OSKM point ``X`` (3,): the square root
    of the area scale of the projection there."""
    uv = _uv_of(rig, reg)(np.array([X, X + [1.0, 0.0, 0.0], X + [0.0, 1.0, 0.0]]))
    a, b = uv[1] - uv[0], uv[2] - uv[0]
    return math.sqrt(abs(float(a[0] * b[1] - a[1] * b[0])))


def top_view(img: np.ndarray, rig: Rig, reg: Registration, top_oskm: np.ndarray, az_deg: float,
             half_mm: float) -> np.ndarray:
    """``img`` ((H, W) float) resampled on the horizontal plane through ``top_oskm`` ((3,) mm, OSKM),
    in the GZU's axes at ``az_deg``: (n, n) float32, sample (i, j) at GZU offset
    ``(−half + STEP·j, −half + STEP·i)`` mm from ``top_oskm``. Outside the image: NaN."""
    n = int(round(2.0 * half_mm / STEP_MM)) + 1
    g = -half_mm + STEP_MM * np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2)
    xy = np.asarray(top_oskm, float)[:2] + g @ _axes(az_deg).T
    uv = _uv_of(rig, reg)(np.column_stack([xy, np.full(len(xy), float(top_oskm[2]))])).reshape(n, n, 2)
    uv = uv.astype(np.float32)
    return cv2.remap(np.asarray(img, np.float32), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


def pose_views(reg: Registration, rig: Rig, gzu_center_pskm: ArrayLike, gzu_top_pskm: ArrayLike,
               images: Mapping[str, str], shape: tuple[int, int]) -> list[PoseView]:
    """The registration poses whose measured GZU top centre projects into the left image, with the
    left image given (``images``: pose name → path), finest view first.

    The measured centre: ``osk_to_oskm`` applied to the pose's ``gzu_osk`` (where its marks put the
    GZU centre), plus the design offset from the centre to the top (turned by the azimuth)."""
    raw = reg.raw or {}
    dz = np.asarray(gzu_top_pskm, float) - np.asarray(gzu_center_pskm, float)
    out: list[PoseView] = []
    for p in raw.get("poses", []):
        name = p.get("name")
        if not p.get("used", True) or p.get("gzu_osk") is None or name not in images:
            continue
        az = float(p["command"]["az_deg"])
        top = reg.osk_to_oskm.apply(np.asarray(p["gzu_osk"], float)[None])[0]
        top = top + np.array([*(_axes(az) @ dz[:2]), dz[2]])
        uv = _uv_of(rig, reg)(top[None])[0]
        if not (0 <= uv[0] < shape[1] and 0 <= uv[1] < shape[0]):
            continue
        cov = p.get("gzu_osk_cov")
        s = math.sqrt(max(float(np.trace(np.asarray(cov, float)[:2, :2])), 0.0)) if cov is not None else 0.0
        out.append(PoseView(name, images[name], top, az, s, px_per_mm_at(rig, reg, top)))
    return sorted(out, key=lambda v: -v.px_per_mm)


@dataclass(frozen=True)
class PoseMatch:
    """One registration pose's figure: ``error_mm`` (2,) OSKM, the control GZU minus where
    ``control_command`` puts it; ``peak``, the match's correlation; ``px_per_mm``, the coarser scale."""

    name: str
    error_mm: np.ndarray
    peak: float
    px_per_mm: float


def _blur_to(view: np.ndarray, ppm_self: float, ppm_target: float) -> np.ndarray:
    """``view`` blurred so that its resolution is that of an image at ``ppm_target`` px per mm
    (a pixel's footprint ~ a Gaussian of σ 0.5 px), when it is finer."""
    s2 = (0.5 / ppm_target) ** 2 - (0.5 / ppm_self) ** 2
    if s2 <= (0.1 * STEP_MM) ** 2:
        return view
    return cv2.GaussianBlur(view, (0, 0), math.sqrt(s2) / STEP_MM)


def _subsample_peak(r: np.ndarray, allowed: np.ndarray | None = None) -> tuple[float, float, float]:
    """The peak of a correlation map (row, column, value), to a sub-sample by a parabola per axis;
    ``allowed`` (bool, r's shape): where the peak may be (the parabola still uses the neighbours)."""
    i, j = np.unravel_index(int(np.nanargmax(r if allowed is None else np.where(allowed, r, np.nan))), r.shape)
    v = float(r[i, j])

    def par(a: float, b: float, c: float) -> float:
        d = a - 2.0 * b + c
        return 0.0 if d >= 0 else 0.5 * (a - c) / d

    di = par(r[i - 1, j], v, r[i + 1, j]) if 0 < i < r.shape[0] - 1 else 0.0
    dj = par(r[i, j - 1], v, r[i, j + 1]) if 0 < j < r.shape[1] - 1 else 0.0
    return i + di, j + dj, v


def locate_in_pose(ctl_view: np.ndarray, ctl_half_mm: float, box: tuple[float, float, float],
                   reg_img: np.ndarray, pose: PoseView, rig: Rig, reg: Registration, ppm_ctl: float,
                   az_ctl_deg: float) -> PoseMatch | None:
    """The control GZU's error against one registration pose (None: the template or the pose's
    view leaves its image, or no match).

    Parameters
    ----------
    ctl_view : the control image's top view (:func:`top_view`) about the predicted top centre,
        half side ``ctl_half_mm``
    box : (cu, cv, a) mm: the template's centre in the control view (GZU axes, from the predicted
        top centre) and its half side
    """
    cu, cv_, a = box
    na = int(round(a / STEP_MM))
    i0, j0 = int(round((cv_ + ctl_half_mm) / STEP_MM)), int(round((cu + ctl_half_mm) / STEP_MM))
    tpl = ctl_view[i0 - na:i0 + na + 1, j0 - na:j0 + na + 1]
    if tpl.shape != (2 * na + 1, 2 * na + 1) or not np.all(np.isfinite(tpl)):
        return None
    half = a + SEARCH_MM + max(abs(cu), abs(cv_))
    rv = top_view(reg_img, rig, reg, pose.top_oskm, pose.az_deg, half)
    if not np.all(np.isfinite(rv)):
        rv = np.where(np.isfinite(rv), rv, np.nanmedian(rv)).astype(np.float32)
    ppm = min(ppm_ctl, pose.px_per_mm)
    tpl = _blur_to(tpl, ppm_ctl, ppm)
    rv = _blur_to(rv, pose.px_per_mm, ppm)
    if float(np.std(tpl)) <= 0:
        return None
    r = cv2.matchTemplate(rv, tpl, cv2.TM_CCOEFF_NORMED)
    # the view is square and larger than the search (it holds the template beside the centre): the peak
    # is sought only where the control GZU lies within SEARCH_MM of where control_command puts it
    ii, jj = np.mgrid[0:r.shape[0], 0:r.shape[1]]
    allowed = np.hypot(cu - ((jj + na) * STEP_MM - half), cv_ - ((ii + na) * STEP_MM - half)) <= SEARCH_MM
    pi, pj, peak = _subsample_peak(r, allowed)
    # the template's centre in the registration view, mm from its measured top centre
    p = np.array([pj + na, pi + na]) * STEP_MM - half
    e_local = np.array([cu, cv_]) - p
    return PoseMatch(pose.name, _axes(az_ctl_deg) @ e_local, peak, ppm)


@dataclass(frozen=True)
class ControlPosition:
    """The figure of ``control_position``: the poses' matches; when they agree (:attr:`decided`),
    their mean is the error."""

    matches: list[PoseMatch]

    @property
    def usable(self) -> list[PoseMatch]:
        return [m for m in self.matches if m.peak >= MIN_PEAK]

    @property
    def pose_sigma_mm(self) -> float:
        """σ (mm, per axis) of one pose's figure from the match: ``MATCH_PX`` of the coarser image."""
        return MATCH_PX / min(m.px_per_mm for m in self.usable)

    @property
    def agreeing(self) -> list[PoseMatch]:
        """The usable poses within ``K_SIGMA`` σ (radial, √2 per-axis σ) of the poses' median."""
        us = self.usable
        if not us:
            return []
        med = np.median(np.array([m.error_mm for m in us]), axis=0)
        return [m for m in us if float(np.linalg.norm(m.error_mm - med)) <= self.tolerance_mm]

    @property
    def tolerance_mm(self) -> float:
        """How far (mm) a pose's figure may lie from another's and agree: ``K_SIGMA`` σ radially."""
        return K_SIGMA * math.sqrt(2.0) * self.pose_sigma_mm

    @property
    def decided(self) -> bool:
        """At least ``MIN_AGREE`` poses, most of those matched, agree with their median, and every
        other pose is far from them (``FAR_K`` times the agreement tolerance: its match found
        another place, a false peak). A pose between the two, near but not agreeing, shows the views
        disagreeing on the place by degrees (texture off the top face seen from another side, the
        top face under another shadow): then none is trusted."""
        a, u = self.agreeing, self.usable
        if len(a) < MIN_AGREE or 2 * len(a) <= len(u):
            return False
        mean = np.mean(np.array([m.error_mm for m in a]), axis=0)
        far = FAR_K * self.tolerance_mm
        return all(float(np.linalg.norm(m.error_mm - mean)) > far for m in u if m not in a)

    @property
    def error_mm(self) -> np.ndarray:
        """(2,) mm, OSKM: the agreeing poses' mean error."""
        return np.mean(np.array([m.error_mm for m in self.agreeing]), axis=0)

    @property
    def distance_mm(self) -> float:
        return float(np.linalg.norm(self.error_mm))

    @property
    def sigma_match_mm(self) -> float:
        """σ (mm, RMS radius) of :attr:`error_mm` from the matches: each pose's σ (``MATCH_PX``, or
        the agreeing poses' own scatter about their mean when larger), over √n."""
        a = self.agreeing
        s = self.pose_sigma_mm
        if len(a) > 1:
            e = np.array([m.error_mm for m in a])
            scat = math.sqrt(float(np.sum((e - e.mean(axis=0)) ** 2)) / (2.0 * (len(a) - 1)))
            s = max(s, scat)
        return math.sqrt(2.0) * s / math.sqrt(max(len(a), 1))


def predicted_top(control: Command, reg: Registration, gzu_center_pskm: ArrayLike,
                  gzu_top_pskm: ArrayLike) -> np.ndarray:
    """Where ``control_command`` puts the GZU top centre ((3,) mm, OSKM): the design pose under the
    estimated radial error."""
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    return T.apply(np.asarray(gzu_top_pskm, float)[None])[0]


def control_position(ctl: np.ndarray, top_uv_ctl: np.ndarray, control: Command, rig: Rig, reg: Registration,
                     gzu_center_pskm: ArrayLike, gzu_top_pskm: ArrayLike, poses: Sequence[PoseView],
                     read: Callable[[str], np.ndarray]) -> ControlPosition | None:
    """The control GZU against where ``control_command`` puts it, matched against the registration
    poses' views (None: too few top-face points).

    Parameters
    ----------
    ctl : (H, W) float control image
    top_uv_ctl : (N, 2) px, the alignment's top-face points in the control image
    poses : :func:`pose_views` (finest first); the first ``N_POSES`` are used
    read : path → (H, W) float image (the registration left images, read only when used)
    """
    if len(top_uv_ctl) < MIN_POINTS:
        return None
    top = predicted_top(control, reg, gzu_center_pskm, gzu_top_pskm)
    P = backproject_to_plane(np.asarray(top_uv_ctl, float), rig, reg, float(top[2]))[:, :2]
    loc = (P - top[:2]) @ _axes(control.az_deg)  # GZU axes, mm from the predicted top centre
    lo, hi = np.percentile(loc, 5, axis=0), np.percentile(loc, 95, axis=0)
    c = 0.5 * (lo + hi)
    a = float(np.clip(0.5 * float(np.max(hi - lo)) + RIM_MM, 12.0, 80.0))
    half = float(np.max(np.abs(c))) + a + 2.0
    view = top_view(ctl, rig, reg, top, control.az_deg, half)
    ppm = px_per_mm_at(rig, reg, top)
    out = []
    for pose in poses[:N_POSES]:
        m = locate_in_pose(view, half, (float(c[0]), float(c[1]), a), read(pose.image), pose, rig, reg, ppm,
                           control.az_deg)
        if m is not None:
            out.append(m)
    return ControlPosition(out)


def control_position_check(fig: ControlPosition | None, sigma_pred_mm: float, marks_seen: bool,
                           files: Sequence[str], why_not: str = "", offset_mm: ArrayLike | None = None) -> CheckRec:
    """``align_lazma.control_position``: the distance (mm) of the control image's GZU from where
    ``control_command`` puts it (:func:`control_position`), at most ``K_SIGMA`` σ (the prediction's
    and the match's). With arm marks seen in the control image (``control_marks`` compares them and
    refuses) it is recorded and only warns. Skipped when it cannot be made: no registration image, too
    few top-face points, no pose's view matched, or the poses do not agree on where the GZU is.

    ``offset_mm``: (2,) mm, the alignment's offset (control minus reference); a control GZU that far
    from the prediction is where a swapped pair puts it, and the evidence says so."""
    name = "align_lazma.control_position"
    what = ("the GZU in the control image against where control_command puts it, located by the GZU's views in "
            "the registration images (where their arm marks put it)")
    out_files = [*files, CONTROL_FIELD]
    if fig is None or not fig.usable:
        return skipped(name, what, "mm", why_not or "no registration image's view of the GZU matched the control "
                       "image's", out_files)
    poses = "; ".join(f"{m.name} ({m.error_mm[0]:+.1f}, {m.error_mm[1]:+.1f}) mm, peak {m.peak:.2f}"
                      for m in fig.usable)
    if not fig.decided:
        return skipped(name, what, "mm", f"the registration images do not agree on where the GZU in {files[1]} is "
                       f"({poses}): nothing locates it against lazma.control_command", out_files)
    sigma = math.hypot(sigma_pred_mm, fig.sigma_match_mm)
    d = fig.distance_mm
    swapped = offset_mm is not None and float(np.linalg.norm(fig.error_mm - np.asarray(offset_mm, float)[:2])) <= \
        K_SIGMA * sigma
    hint = (f"was the control image taken at another command, or are reference and control swapped (it is where "
            f"{files[0]} should show it)?" if swapped else
            "was the control image taken at another command, or in another session?")
    ev = (f"the GZU in {files[1]} is {d:.1f} mm from where lazma.control_command puts it, σ {sigma:.2f} mm (against "
          f"the registration images' GZU: {poses}): {hint}")
    return at_most(name, what, d, K_SIGMA * sigma, "mm", refuse=not marks_seen,
                   threshold_basis=f"{K_SIGMA:g}σ (σ {sigma:.2f} mm: the prediction's {sigma_pred_mm:.2f} mm, the "
                                   "registration's GZU residual at its poses, and the match's "
                                   f"{fig.sigma_match_mm:.2f} mm: {MATCH_PX:g} px of the coarser image per axis, or "
                                   f"the agreeing poses' scatter, over √{len(fig.agreeing)}); with arm marks seen, "
                                   "a warning above it (control_marks refuses)",
                   evidence=ev, files=out_files)
