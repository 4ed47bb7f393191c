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
its axis (a box or a cylinder, its top face's pattern too: any GZU the design documents describe
by a centre). So the image seen on the top-face plane (each image resampled onto the horizontal
plane of the top face through the rig and the registration: the top face appears undistorted,
as from above) is symmetric under a half turn about the true axis, and not about an axis off by
the offset.

* the view: each image resampled at ``STEP_MM`` on the top-face plane, around the axis;
* the edges: the gradient magnitude of the view (the top face's rim and pattern);
* the score of an axis: the normalized correlation of the edges in a disc around it (radius: the
  alignment's top-face points' reach) with the same edges turned by 180° about it, leaving out
  the samples in the band the stem and the arm above the top face project onto (from the axis
  away from the camera, ``STEM_HALF_MM`` either side: not on the plane, not symmetric on it; the
  band still enters as the turned image of the samples toward the camera);
* the figure ``Δ``: mean over the two images of [score about the axis a swapped pair implies −
  score about the predicted axis]: negative for a correct pair, positive for a swapped one;
* each score is the best of the axes within ``ORDER_K`` σ of its hypothesis (the prediction's σ:
  the registration's GZU residual at its poses), so an axis error that large is allowed for;
* its threshold: ``NOISE_K`` σ of the figure from the image noise (the four axes' scores made
  again with the images' own noise added); a figure within it cannot tell the orders apart
  (warning).

What it does not do: locate the GZU. The score's maximum is not at the axis (on the bench
sessions it lies 0.5–23 mm from it: the left-out band moves with the axis), so a control image
taken at another command, with the two hypotheses both wrong, is not refused by it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import at_most, skipped

__all__ = ["MIN_POINTS", "ORDER_K", "RING", "RING_MARKS", "OrderFigures", "PlaneGrid", "PlaneView", "gain_offset",
           "gzu_order_check", "image_crop", "image_noise", "order_figures", "plane_grid", "plane_view", "plane_view_on",
           "symmetry_score"]

ORDER_K = 2.0
"""The predicted axis may be off by this many σ: the threshold is the score's change over it."""
STEP_MM = 0.5
"""Sampling step (mm) of the top-face-plane view."""
STEM_HALF_MM = 20.0
"""Half width (mm) of the band left out of the score: from the axis away from the camera, where
the stem and the arm above the top face project on its plane."""
RADIUS_MM = (15.0, 70.0)
"""The score's disc radius (mm): the 90th percentile of the top-face points' distance from the
predicted axis, within these bounds."""
RING = 8
"""Directions of each ring of axes around a hypothesis (at ``ORDER_K`` σ and half of it)."""
RING_MARKS = 4
"""``RING`` where the arm marks were measured (``control_marks`` decides the order then; the figure
is recorded, a warning at most): every second direction, 44 half-turn scores in place of 76."""
NOISE_REPEATS = 2
"""The figure made again this many times with the images' own noise added: its σ from the noise."""
NOISE_K = 4.0
"""The refusal level of ``gzu_order``, in σ of the figure from the image noise."""
MIN_THRESHOLD = 0.005
"""The smallest threshold (normalized correlation), when the noise's σ comes out smaller."""
MIN_POINTS = 6
"""Fewest top-face points for the figure."""


@dataclass(frozen=True)
class PlaneView:
    """Edges (gradient magnitude) of an image resampled on the top-face plane: ``edges`` (n, n),
    sample (i, j) at OSKM ``origin_xy + STEP_MM · (j, i)`` (mm); ``away`` (2,), the unit
    horizontal direction from the camera to the axis (the stem's band on the plane)."""

    edges: np.ndarray
    origin_xy: np.ndarray
    away: np.ndarray


def plane_view(img: np.ndarray, uv_of: Callable[[np.ndarray], np.ndarray], centre_xy: np.ndarray, half_mm: float,
               away: np.ndarray) -> PlaneView:
    """The edges of ``img`` ((H, W) float in [0, 1]) seen on the top-face plane in a square of
    half side ``half_mm`` around ``centre_xy`` ((2,) mm, OSKM); ``uv_of`` maps (N, 2) top-face
    points (mm) to pixels. Outside the image the view is the image's median (no edge)."""
    grid = plane_grid(uv_of, centre_xy, half_mm)
    return plane_view_on(image_crop(img, grid), grid, away)


@dataclass(frozen=True)
class PlaneGrid:
    """Where the samples of a top-face-plane view are in the image: ``uv`` (n, n, 2) float32 px
    (sample (i, j) at OSKM ``origin_xy + STEP_MM · (j, i)`` mm), and the image box that holds
    every sample's bilinear neighbours, ``box`` = (x0, y0, x1, y1) inclusive px, or None when a
    sample falls outside the image (then the whole image is needed: its median is the border)."""

    uv: np.ndarray
    origin_xy: np.ndarray
    box: tuple[int, int, int, int] | None


def plane_grid(uv_of: Callable[[np.ndarray], np.ndarray], centre_xy: np.ndarray, half_mm: float,
               shape: tuple[int, int] | None = None) -> PlaneGrid:
    """The sample grid of a view around ``centre_xy`` ((2,) mm) of half side ``half_mm``
    (:func:`plane_view`), projected once (``uv_of``) so that several views of it (the image, the
    image with noise added) share it; ``shape`` (H, W) of the image, when known, sets the box."""
    n = int(round(2.0 * half_mm / STEP_MM)) + 1
    origin = np.asarray(centre_xy, float) - half_mm
    g = origin[None, :] + STEP_MM * np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2)
    uv = uv_of(g).reshape(n, n, 2).astype(np.float32)
    return PlaneGrid(uv, origin, None if shape is None else _grid_box(uv, shape))


def _grid_box(uv: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """The inclusive pixel box that holds the bilinear neighbours of every sample ``uv`` (n, n, 2),
    None when a sample is not strictly inside the image (its interpolation would reach the border)."""
    H, W = shape
    lo, hi = np.nanmin(uv.reshape(-1, 2), axis=0), np.nanmax(uv.reshape(-1, 2), axis=0)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or lo[0] < 0 or lo[1] < 0 or hi[0] > W - 2 \
            or hi[1] > H - 2:
        return None
    x0, y0 = max(0, int(np.floor(lo[0])) - 2), max(0, int(np.floor(lo[1])) - 2)
    x1, y1 = min(W - 1, int(np.ceil(hi[0])) + 2), min(H - 1, int(np.ceil(hi[1])) + 2)
    return x0, y0, x1, y1


def image_crop(img: np.ndarray, grid: PlaneGrid) -> np.ndarray:
    """The part of ``img`` (H, W) that a view on ``grid`` samples (all of it without a box), float32."""
    if grid.box is None:
        return np.asarray(img, np.float32)
    x0, y0, x1, y1 = grid.box
    return np.asarray(img[y0:y1 + 1, x0:x1 + 1], np.float32)


def plane_view_on(crop: np.ndarray, grid: PlaneGrid, away: np.ndarray) -> PlaneView:
    """The view of :func:`plane_view` from ``crop`` (:func:`image_crop` of the image on ``grid``):
    the same samples as from the whole image (the crop holds every sample's neighbours, and a float32
    coordinate minus a whole number of pixels is exact, so the interpolation is the same)."""
    uv = grid.uv
    if grid.box is None:
        border = float(np.median(crop))
    else:
        uv = uv - np.array([grid.box[0], grid.box[1]], np.float32)
        border = 0.0     # never reached: every sample is inside the crop with its neighbours
    v = cv2.remap(crop, np.ascontiguousarray(uv[..., 0]), np.ascontiguousarray(uv[..., 1]), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    v = cv2.GaussianBlur(v, (0, 0), 1.0)
    gx = cv2.Sobel(v, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(v, cv2.CV_32F, 0, 1, ksize=3)
    return PlaneView(np.hypot(gx, gy), grid.origin_xy,
                     np.asarray(away, float) / max(float(np.linalg.norm(away)), 1e-12))


def symmetry_score(view: PlaneView, axis_xy: np.ndarray, radius_mm: float) -> float:
    """Normalized correlation (−1 … 1) of the view's edges in the disc of ``radius_mm`` around
    ``axis_xy`` ((2,) mm, OSKM) with the same edges turned by 180° about it. The samples in the
    stem's band (``STEM_HALF_MM`` either side of the axis, from it away from the camera) are left
    out as the first factor (their half-turn images, toward the camera, are not: the band enters
    only as the turned image of those)."""
    e = view.edges
    n = e.shape[0]
    c = np.asarray(axis_xy, float)
    r = int(np.ceil(radius_mm / STEP_MM))
    ci, cj = (c[1] - view.origin_xy[1]) / STEP_MM, (c[0] - view.origin_xy[0]) / STEP_MM
    # the disc's rows and columns as a column and a row (broadcast: the same values per sample as
    # on a full index grid, without making one)
    ii = np.arange(int(np.floor(ci)) - r, int(np.ceil(ci)) + r + 1)[:, None]
    jj = np.arange(int(np.floor(cj)) - r, int(np.ceil(cj)) + r + 1)[None, :]
    dx, dy = (jj - cj) * STEP_MM, (ii - ci) * STEP_MM
    du = dx * view.away[0] + dy * view.away[1]
    dw = -dx * view.away[1] + dy * view.away[0]
    keep = (np.hypot(dx, dy) <= radius_mm) & ~((np.abs(dw) < STEM_HALF_MM) & (du > -STEM_HALF_MM))
    keep &= ((ii >= 0) & (ii < n)) & ((jj >= 0) & (jj < n))
    ki, kj = np.nonzero(keep)
    ki, kj = ii[ki, 0], jj[0, kj]
    a = e[ki, kj].astype(np.float64)
    b = _half_turn(e, 2.0 * ci, 2.0 * cj, ki, kj).astype(np.float64)
    a, b = a - a.mean(), b - b.mean()
    den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / den) if den > 0 else 0.0


def _half_turn(e: np.ndarray, ci2: float, cj2: float, ki: np.ndarray, kj: np.ndarray) -> np.ndarray:
    """``map_coordinates(e, [ci2 - ki, cj2 - kj], order=1, cval=0.0)`` ((N,) float32, ``e`` (n, n)
    float32, ``ki``, ``kj`` (N,) whole indices): the same values, made faster where every sample's
    bilinear neighbours are inside ``e``. A half turn moves every sample by a whole number of
    pixels from one point, so all share one pair of bilinear weights: four gathers of ``e`` (in
    float64, each corner's value × its row weight × its column weight, summed in scipy's order,
    the weights as scipy makes them: ``1 − t`` and ``1 − (1 − t)``), then float32 as scipy returns
    them. Near the border (cval reached) scipy's own call is made."""
    n0, n1 = e.shape
    fi, fj = np.floor(ci2), np.floor(cj2)
    i0, j0 = int(fi) - ki, int(fj) - kj
    if e.dtype != np.float32 or ki.size == 0 or i0.min() < 0 or j0.min() < 0 or i0.max() + 1 > n0 - 1 \
            or j0.max() + 1 > n1 - 1:
        return map_coordinates(e, [ci2 - ki, cj2 - kj], order=1, cval=0.0)
    wi0 = 1.0 - (ci2 - fi)
    wj0 = 1.0 - (cj2 - fj)
    wi1, wj1 = 1.0 - wi0, 1.0 - wj0
    flat = np.ravel(e)
    k = i0 * n1 + j0
    t = flat[k].astype(np.float64) * wi0 * wj0
    t += flat[k + 1].astype(np.float64) * wi0 * wj1
    t += flat[k + n1].astype(np.float64) * wi1 * wj0
    t += flat[k + n1 + 1].astype(np.float64) * wi1 * wj1
    return t.astype(np.float32)


@dataclass(frozen=True)
class OrderFigures:
    """The symmetry scores of the two images: about the predicted axis (``*_pred``) and about the
    axis a swapped pair implies (``*_swap``), in the reference and the control image, each the best
    within ``ORDER_K`` σ of its axis; ``sigma``, the σ of :attr:`delta` from the image
    noise; ``radius_mm``, the disc's radius."""

    ref_pred: float
    ref_swap: float
    ctl_pred: float
    ctl_swap: float
    sigma: float
    radius_mm: float
    n_points: int

    @property
    def delta(self) -> float:
        """Mean over the two images of (about the swapped order − about the prediction)."""
        return 0.5 * ((self.ctl_swap - self.ctl_pred) + (self.ref_swap - self.ref_pred))


def _best_near(view: PlaneView, axis: np.ndarray, radius_mm: float, r_mm: float,
               ring: int = RING) -> tuple[float, float]:
    """The best score of the axes within ``r_mm`` of ``axis`` (the axis itself and rings at r/2
    and r, ``ring`` directions each): the axis may be off by that much; and the axis's own score."""
    s0 = symmetry_score(view, axis, radius_mm)
    ang = 2.0 * np.pi * np.arange(ring) / ring
    scores = [symmetry_score(view, axis + f * r_mm * np.array([np.cos(a), np.sin(a)]), radius_mm)
              for f in (0.5, 1.0) for a in ang]
    return max([s0, *scores]), s0


def order_figures(ref: np.ndarray, ctl: np.ndarray, uv_of: Callable[[np.ndarray], np.ndarray], top_ctl_xy: np.ndarray,
                  axis_ctl_xy: np.ndarray, offset_xy: np.ndarray, camera_xy: np.ndarray,
                  sigma_axis_mm: float, noise: tuple[float, float] | None = None, ring: int = RING) -> OrderFigures:
    """The figures of :class:`OrderFigures`.

    Parameters
    ----------
    ref, ctl : (H, W) float images in [0, 1] (reference, control)
    uv_of : (N, 2) mm on the top-face plane (OSKM) → (N, 2) px in the left image
    top_ctl_xy : (N, 2) mm, OSKM, the alignment's top-face points in the control image, on the
        top-face plane (their reach sets the disc's radius)
    axis_ctl_xy : (2,) mm, the GZU axis where the control command puts it
    offset_xy : (2,) mm, the measured offset (control minus reference)
    camera_xy : (2,) mm, the left camera's centre (OSKM, horizontal)
    sigma_axis_mm : σ (mm) of the predicted axis
    noise : the two images' :func:`image_noise`, when already measured
    ring : directions of each ring of axes searched around an axis (``RING``; ``RING_MARKS`` where
        the arm marks were measured)
    """
    a_ctl = np.asarray(axis_ctl_xy, float)
    off = np.asarray(offset_xy, float)
    reach = float(np.percentile(np.linalg.norm(np.asarray(top_ctl_xy, float) - a_ctl, axis=1), 90))
    radius = float(np.clip(reach, *RADIUS_MM))
    away = a_ctl - np.asarray(camera_xy, float)
    r_err = ORDER_K * sigma_axis_mm
    half = radius + 2.0 * float(np.linalg.norm(off)) + 2.0 * r_err + 4.0

    # each slot's view grid, projected once: the same samples for the image and for it with noise added
    slots = (("ref", ref, a_ctl - off), ("ctl", ctl, a_ctl))
    grids = {slot: plane_grid(uv_of, pred + 0.5 * off, half, np.shape(img)) for slot, img, pred in slots}
    crops = {slot: image_crop(img, grids[slot]) for slot, img, _ in slots}

    def views(imgs: dict[str, np.ndarray]) -> dict[str, PlaneView]:
        return {slot: plane_view_on(imgs[slot], grids[slot], away) for slot, _, _ in slots}

    def scores(vs: dict[str, PlaneView]) -> dict[str, float]:
        """The score about each of the four axes themselves."""
        return {f"{slot}_{hyp}": symmetry_score(vs[slot], axis, radius)
                for slot, _, pred in slots for hyp, axis in (("pred", pred), ("swap", pred + off))}

    def best_scores(vs: dict[str, PlaneView], near: float) -> tuple[dict[str, float], dict[str, float]]:
        """The best score within ``near`` of each axis, and the axis's own (:func:`_best_near`)."""
        if near <= 0:
            own = scores(vs)
            return own, own
        both = {f"{slot}_{hyp}": _best_near(vs[slot], axis, radius, near, ring)
                for slot, _, pred in slots for hyp, axis in (("pred", pred), ("swap", pred + off))}
        return {k: v[0] for k, v in both.items()}, {k: v[1] for k, v in both.items()}

    def delta(x: dict[str, float]) -> float:
        return 0.5 * (x["ctl_swap"] - x["ctl_pred"] + x["ref_swap"] - x["ref_pred"])

    plain = views(crops)
    s, own = best_scores(plain, r_err)
    # the figure's σ from the image noise: the scores about the four axes themselves, again with as
    # much noise added (to the part of each image its view samples), twice (the search within
    # ORDER_K σ is left out there: the noise's effect, not the axis error's, is measured)
    rng = np.random.default_rng(0)
    nr, nc = (image_noise(ref), image_noise(ctl)) if noise is None else noise
    ns = {"ref": nr, "ctl": nc}
    d0 = delta(own)
    again = [delta(scores(views({k: (v + rng.normal(0.0, ns[k], v.shape)).astype(np.float32)
                                 for k, v in crops.items()}))) - d0 for _ in range(NOISE_REPEATS)]
    sigma = float(np.sqrt(np.mean(np.square(again))))
    return OrderFigures(s["ref_pred"], s["ref_swap"], s["ctl_pred"], s["ctl_swap"], sigma, radius, len(top_ctl_xy))


def image_noise(img: np.ndarray) -> float:
    """σ of the image noise (same units as ``img``): the MAD of horizontal neighbour differences / √2."""
    a = np.asarray(img)
    # the neighbour differences in float64 (exact for the images' float32 samples: np.diff of the
    # float64 image), without a float64 copy of the whole image
    d = np.subtract(a[:, 1:], a[:, :-1], dtype=np.float64).ravel()[::3]
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))


def gain_offset(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """The global gain and offset of ``b`` against ``a`` (another exposure): the least-squares line
    ``b ≈ gain · a + offset`` through every 7th pixel (float64; ``np.polyfit(a, b, 1)`` in closed
    form), (1, 0) when ``a`` is constant there."""
    r = np.asarray(a).ravel()[::7].astype(np.float64)
    c = np.asarray(b).ravel()[::7].astype(np.float64)
    if not float(np.std(r)) > 0:
        return 1.0, 0.0
    rm, cm = float(r.mean()), float(c.mean())
    r -= rm
    c -= cm
    gain = float(np.dot(r, c) / np.dot(r, r))
    return gain, cm - gain * rm


def gzu_order_check(fig: OrderFigures | None, sigma_axis_mm: float, marks_measured: bool, files: Sequence[str],
                    why_not: str = "") -> CheckRec:
    """``align_lazma.gzu_order``: ``Δ`` (:attr:`OrderFigures.delta`) at most ``NOISE_K`` σ of its
    own noise (:attr:`OrderFigures.sigma`); each score is the best within ``ORDER_K`` σ of the
    predicted axis (``sigma_axis_mm``), so an axis error within it is allowed for.

    Pass when Δ is at most minus the threshold (the predicted order is more symmetric, beyond the
    noise); warn between (the two orders cannot be told apart:
    a small offset against the GZU, or a top face whose pattern repeats by the offset); refuse
    above. When the arm marks were measured (``control_marks`` checked the order, and refuses a
    swapped pair itself), the figure is recorded without a warning level and a figure above the
    threshold is a warning, not a refusal; without marks a figure that cannot be made is a warning.
    """
    name = "align_lazma.gzu_order"
    what = ("the half-turn symmetry of the GZU's edges on its top-face plane about where a swapped pair would put "
            "its axis, minus about where control_command puts it (normalized correlation, mean of the two images)")
    if fig is None:
        why = why_not or "no figure"
        if marks_measured:
            return skipped(name, what, "ncc", why, files)
        return at_most(name, what, float("nan"), 0.0, "ncc", refuse=False, files=files,
                       evidence=f"{why}, and no arm mark is seen in the LAZMA images: nothing shows that "
                                f"{files[0]} and {files[1]} are in their right slots")
    thr = max(NOISE_K * fig.sigma, MIN_THRESHOLD)
    d = fig.delta
    ev = (f"the GZU's edges on its top-face plane are symmetric about where control_command puts its axis by "
          f"{fig.ctl_pred:.3f} in {files[1]} and {fig.ref_pred:.3f} in {files[0]} (the measured motion carried "
          f"back), about where a swapped pair puts it by {fig.ctl_swap:.3f} and {fig.ref_swap:.3f} (Δ {d:+.3f}, σ "
          f"{fig.sigma:.4f} from the image noise; each the best within {ORDER_K:g}σ = "
          f"{ORDER_K * sigma_axis_mm:.1f} mm of the axis): ")
    if d > thr:
        ev += ("are reference and control swapped? Or was the control image taken at another command than "
               "lazma.control_command (it places the axis)?")
    elif d <= -thr:
        ev += "the order control_command predicts is the more symmetric, beyond the noise"
    else:
        ev += ("the two orders cannot be told apart (a small offset against the GZU, or a top face whose pattern "
               "repeats by the offset)" + ("; the arm marks decided the order" if marks_measured else ""))
    return at_most(name, what, d, thr, "ncc", warn_at=None if marks_measured else -thr, refuse=not marks_measured,
                   threshold_basis=f"{NOISE_K:g}σ of the figure from the image noise (the scores made again with "
                                   f"the images' own noise added, {NOISE_REPEATS} times; each score the best within "
                                   f"{ORDER_K:g}σ of the predicted GZU axis, σ {sigma_axis_mm:.2f} mm: the "
                                   "registration's GZU residual at its poses); without arm marks, a warning above "
                                   "minus it",
                   evidence=ev, pass_evidence=ev, files=files)
