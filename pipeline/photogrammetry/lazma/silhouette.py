"""Which LAZMA image shows the GZU where ``control_command`` puts it, without the arm marks and
without the GZU's size (issue 20): ``align_lazma.gzu_order``.

The alignment measures the GZU's motion between the two images, not where the GZU is: with the
reference and the control image swapped the offset's sign flips and every relative figure stays
as good (the final command then misses by twice the offset). What is absolute is the
prediction: ``control_command``, the registration and the rig put the GZU's axis at a known
place in the control image (σ: the registration's residual at its poses), and the measured
motion carries it back into the reference image. A swapped pair has the GZU the offset away
from both predictions: in the control slot at the prediction plus the offset.

Without marks the GZU itself must show where its axis is. Two things are known of it without
its size: its top face is at ``gzu_top_pskm_mm``'s height, and it is centrally symmetric about
its axis (a box or a cylinder; any GZU the design documents describe by a centre). So a point
of its top face reflected about the true axis is a point of its top face again, which the
image shows as part of the arm; reflected about a wrong axis (off by the offset), part of the
reflections land beside the GZU, on the background.

* the arm in an image: where the image differs from the survey's left image (the same fixed
  camera, the arm stowed out of view: the background without the arm), inside the volume the
  GZU can occupy, together with the convex hull of the alignment's own top-face points (a plain
  top face in front of a plain LAZMA box of the same grey differs from neither);
* the points: the top-face points the alignment kept, on the top-face plane, in each image;
* the figure: for each image, the mean distance (mm, capped at 30) from the reflected points to
  the nearest arm pixel, about the predicted axis and about the axis a swapped pair implies
  (the prediction plus the measured offset in the control image, the carried-back prediction
  plus it in the reference image); the check compares the first with the second, averaged over
  the two images (``Δ``): negative for a correct pair, positive for a swapped one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_most, skipped

__all__ = ["ARM_NOISE_K", "ORDER_K", "OrderFigures", "arm_evidence", "arm_silhouette", "gzu_order_check",
           "mean_reflected_off_arm_mm", "order_figures"]

ARM_NOISE_K = 6.0
"""A pixel belongs to the arm where the image differs from the background by more than this many
σ of their difference's noise (MAD outside the GZU's volume)."""
ORDER_K = 2.0
"""The refusal level of ``gzu_order``: ``Δ`` above ``2 · ORDER_K`` σ of the predicted axis (a
reflection about an axis off by e moves by 2e, so a correct pair's Δ moves by at most 2|e|)."""
CAP_MM = 30.0
"""Distances are capped (a reflection far outside the image counts as this far off the arm)."""
MIN_POINTS = 6
"""Fewest top-face points for the figure."""


def arm_silhouette(img: np.ndarray, background: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of ``region`` where ``img`` differs from ``background`` (the same
    camera without the arm) beyond ``ARM_NOISE_K`` σ of their difference's noise.

    A global gain and offset between the two (another exposure) is fitted outside ``region``
    and removed first; the difference is smoothed over 3 × 3 pixels and the mask opened and
    closed by 3 × 3 (single noisy pixels and pinholes).

    Parameters
    ----------
    img, background : (H, W) float images in [0, 1]
    region : (H, W) bool, where the arm may be (the GZU's volume around the prediction)
    """
    a = np.asarray(img, np.float64)
    b = np.asarray(background, np.float64)
    out = ~region
    rs, cs = b[out][::5], a[out][::5]
    gain, bias = np.polyfit(rs, cs, 1) if rs.size > 10 and float(np.std(rs)) > 0 else (1.0, 0.0)
    d = cv2.blur((a - (gain * b + bias)).astype(np.float32), (3, 3))
    dout = d[out]
    noise = 1.4826 * float(np.median(np.abs(dout - np.median(dout)))) if dout.size else 0.0
    mask = (np.abs(d) > ARM_NOISE_K * max(noise, 1e-4)) & region
    k = np.ones((3, 3), np.uint8)
    m8 = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, k)
    m8 = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, k)
    return m8.astype(bool) & region


def arm_evidence(img: np.ndarray, background: np.ndarray, region: np.ndarray, uv_top: np.ndarray) -> np.ndarray:
    """(H, W) bool: the arm's silhouette (:func:`arm_silhouette`) with the convex hull of the
    top-face points ``uv_top`` ((N, 2) px, on the GZU's convex top face) filled in."""
    m = arm_silhouette(img, background, region).astype(np.uint8)
    if len(uv_top) >= 3:
        cv2.fillConvexPoly(m, cv2.convexHull(np.rint(uv_top).astype(np.int32).reshape(-1, 1, 2)), 1)
    return m.astype(bool)


def mean_reflected_off_arm_mm(arm: np.ndarray, uv_of: Callable[[np.ndarray], np.ndarray], points_xy: np.ndarray,
                              axis_xy: np.ndarray, px_per_mm: float) -> float:
    """Mean distance (mm at the GZU's image scale, each capped at ``CAP_MM``) from the top-face
    points ``points_xy`` ((N, 2) mm, OSKM, on the top-face plane) reflected about the vertical axis
    at ``axis_xy`` to the nearest pixel of ``arm``; ``uv_of`` maps (N, 2) top-face points to pixels."""
    uv = uv_of(2.0 * np.asarray(axis_xy, float) - np.asarray(points_xy, float))
    dist = cv2.distanceTransform((~arm).astype(np.uint8), cv2.DIST_L2, 5)
    H, W = arm.shape
    x, y = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    d = np.full(len(uv), CAP_MM)
    d[inside] = np.minimum(dist[y[inside], x[inside]] / px_per_mm, CAP_MM)
    return float(np.mean(d))


@dataclass(frozen=True)
class OrderFigures:
    """The reflection figures of the two images (mm): about the predicted axis (``*_pred``) and
    about the axis a swapped pair implies (``*_swap``), in the reference and the control image."""

    ref_pred: float
    ref_swap: float
    ctl_pred: float
    ctl_swap: float
    n_points: int

    @property
    def delta_mm(self) -> float:
        """Mean over the two images of (about the prediction − about the swapped order)."""
        return 0.5 * ((self.ctl_pred - self.ctl_swap) + (self.ref_pred - self.ref_swap))


def order_figures(arm_ref: np.ndarray, arm_ctl: np.ndarray, uv_of: Callable[[np.ndarray], np.ndarray],
                  top_ref_xy: np.ndarray, top_ctl_xy: np.ndarray, axis_ctl_xy: np.ndarray, offset_xy: np.ndarray,
                  px_per_mm: float) -> OrderFigures:
    """The figures of :class:`OrderFigures`.

    Parameters
    ----------
    arm_ref, arm_ctl : (H, W) bool, the arm in each image (:func:`arm_evidence`)
    top_ref_xy, top_ctl_xy : (N, 2) mm, OSKM, the same top-face points on the top-face plane in
        each image
    axis_ctl_xy : (2,) mm, the GZU axis where the control command puts it
    offset_xy : (2,) mm, the measured offset (control minus reference)
    """
    a_ctl = np.asarray(axis_ctl_xy, float)
    off = np.asarray(offset_xy, float)
    a_ref = a_ctl - off

    def f(arm: np.ndarray, pts: np.ndarray, axis: np.ndarray) -> float:
        return mean_reflected_off_arm_mm(arm, uv_of, pts, axis, px_per_mm)

    return OrderFigures(f(arm_ref, top_ref_xy, a_ref), f(arm_ref, top_ref_xy, a_ref + off),
                        f(arm_ctl, top_ctl_xy, a_ctl), f(arm_ctl, top_ctl_xy, a_ctl + off), len(top_ctl_xy))


def gzu_order_check(fig: OrderFigures | None, sigma_axis_mm: float, marks_measured: bool, files: Sequence[str],
                    why_not: str = "") -> CheckRec:
    """``align_lazma.gzu_order``: ``Δ`` (:attr:`OrderFigures.delta_mm`) at most ``2 · ORDER_K``
    σ of the predicted axis (``sigma_axis_mm``, the registration's GZU residual at its poses: the
    σ of ``control_marks``'s prediction).

    Pass when Δ is at most minus the threshold (the predicted order fits better, by more than
    its σ can explain); warn between (the two orders cannot be told apart: the offset is small
    against the GZU's top-face points, or their reflections land on the arm either way); refuse
    above. When the arm marks were measured (``control_marks`` checked the order, and refuses a
    swapped pair itself), the figure is recorded without a warning level and a figure above the
    threshold is a warning, not a refusal; without marks a figure that cannot be made is a warning.
    """
    name = "align_lazma.gzu_order"
    what = ("the GZU's top-face points reflected about where control_command puts its axis, against about where a "
            "swapped pair would put it: mean distance from the arm (against the survey's left image), the first "
            "minus the second")
    if fig is None:
        why = why_not or "no figure"
        if marks_measured:
            return skipped(name, what, "mm", why, files)
        return at_most(name, what, float("nan"), 0.0, "mm", refuse=False, files=files,
                       evidence=f"{why}, and no arm mark is seen in the LAZMA images: nothing shows that "
                                f"{files[0]} and {files[1]} are in their right slots")
    thr = 2.0 * ORDER_K * max(sigma_axis_mm, 0.25)
    d = fig.delta_mm
    ev = (f"the GZU's top-face points in {files[1]} and {files[0]}, reflected about where control_command and the "
          f"measured motion put its axis, land {fig.ctl_pred:.1f} and {fig.ref_pred:.1f} mm off the arm, and "
          f"{fig.ctl_swap:.1f} and {fig.ref_swap:.1f} mm about where a swapped pair puts it (Δ {d:+.1f} mm, "
          f"σ of the axis {sigma_axis_mm:.2f} mm): ")
    ev += ("are reference and control swapped?" if d > thr else
           "the two orders cannot be told apart (a small offset against the GZU, or a GZU of another shape)")
    return at_most(name, what, d, thr, "mm", warn_at=None if marks_measured else -thr, refuse=not marks_measured,
                   threshold_basis=f"2·{ORDER_K:g}σ of the predicted GZU axis (σ {sigma_axis_mm:.2f} mm: the "
                                   "registration's GZU residual at its poses; a reflection about an axis off by e "
                                   "moves by 2e); without arm marks, a warning above minus the threshold",
                   evidence=ev, files=files)
