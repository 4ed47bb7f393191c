"""LAZMA-LR alignment: the GZU's offset from the window centre from two left images.

The reference image shows the GZU over the window centre (taken on the ground bench), the
control image the GZU at the control command. The window and the spacecraft do not move
between them, the GZU does. Two ways to measure its image motion:

* direct (intensity-based; needs no distinctive corners): in the part of the image where the
  GZU can be (rays through the volume around its design pose), the pixels that changed; a
  masked normalized cross-correlation for the coarse shift, ECC for an affine start, then
  inverse-compositional Lucas–Kanade of small patches, each with its structure tensor as its
  information (an edge measures the motion across itself only; ``direct_flow``);
* SIFT + sequential RANSAC that sets the static background aside, then Lucas–Kanade to
  sub-pixel with a forward–backward check (``match_gzu``; needs a textured GZU).

Either set of matches goes through the same OSKM geometry (``fit_motion``): the GZU moves
horizontally (a rotation about the vertical by the azimuth change plus a translation, the
same height); the points that move as its top face does (at the height of
``gzu_top_pskm_mm`` under the command) are found by RANSAC and fitted, the others (side
faces, the stem, shadows the arm casts, occlusion edges) set aside; optionally every point
gets its own height along its ray, the top-face points anchoring the scale that one camera
leaves free. The motion carries the GZU centre from the control pose back to the reference
pose; the final command moves the GZU by minus that offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from pipeline.common.errors import StageFailure
from pipeline.common.images import to_uint8
from pipeline.photogrammetry.kinematics import (
    Command,
    apply_radial_error,
    command_to_oskm,
    design_pskm_to_oskm,
    invert_radial_error,
    oskm_to_command,
)
from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- GZU region


def roi_from_difference(ref: np.ndarray, ctl: np.ndarray, centre_px: np.ndarray | None = None,
                        radius_px: float | None = None, margin_px: int = 8) -> tuple[int, int, int, int] | None:
    """Inclusive box ``(x0, y0, x1, y1)`` around what changed between the reference and the
    control image (the arm moved, the window and the spacecraft did not), confined to the
    disc of ``radius_px`` around ``centre_px`` (where the GZU is expected) when given, else
    the largest changed region; None when nothing changed there beyond the noise."""
    a = cv2.GaussianBlur(np.asarray(ref, np.float32), (0, 0), 2.0)
    b = cv2.GaussianBlur(np.asarray(ctl, np.float32), (0, 0), 2.0)
    d = np.abs(a - b)
    noise = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    thr = max(6.0 * noise + float(np.median(d)), 0.03)
    m = (d > thr).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    H, W = ref.shape
    if centre_px is not None and radius_px is not None:
        yy, xx = np.mgrid[0:H, 0:W]
        m &= ((xx - centre_px[0]) ** 2 + (yy - centre_px[1]) ** 2 <= radius_px ** 2).astype(np.uint8)
        ys, xs = np.nonzero(m)
        if xs.size < 50:
            return None
        x, y, w, h = int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)
    else:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            return None
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[k, cv2.CC_STAT_AREA] < 50:
            return None
        x, y, w, h = (int(v) for v in stats[k, :4])
    return (max(0, x - margin_px), max(0, y - margin_px), min(W - 1, x + w - 1 + margin_px),
            min(H - 1, y + h - 1 + margin_px))


def expected_gzu_px(control: Command, reg: Registration, rig: Rig, gzu_center_pskm: np.ndarray,
                    gzu_top_pskm: np.ndarray, radius_mm: float) -> tuple[np.ndarray, float]:
    """Where the GZU top centre should appear in the left control image (px) under the
    design PSKM pose of the control command, and ``radius_mm`` on the top face in pixels there."""
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    top = T.apply(np.asarray(gzu_top_pskm, float))
    pts = top + np.array([[0, 0, 0], [radius_mm, 0, 0], [0, radius_mm, 0], [-radius_mm, 0, 0], [0, -radius_mm, 0]])
    uv = rig.left.project(reg.osk_to_oskm.inverse().apply(pts), rig.osk_to_left)
    return uv[0], float(np.max(np.linalg.norm(uv[1:] - uv[0], axis=1)))


# --------------------------------------------------------------------------- image matching


@dataclass(frozen=True)
class GzuMatch:
    """Matched GZU points between the reference and the control image.

    Attributes
    ----------
    uv_ref, uv_ctl : (N, 2) arrays, px
        Inlier matches (sub-pixel).
    similarity : (2, 3) array
        Reference → control image similarity of the inliers.
    n_candidates : int
        Tentative matches before RANSAC.
    method : str
    """

    uv_ref: np.ndarray
    uv_ctl: np.ndarray
    similarity: np.ndarray
    n_candidates: int
    method: str


def _sift(img8: np.ndarray, mask: np.ndarray, n: int):
    sift = cv2.SIFT.create(nfeatures=n, contrastThreshold=0.01)
    return sift.detectAndCompute(img8, mask)


def _box_mask(shape: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    x0, y0, x1, y1 = box
    m[y0:y1 + 1, x0:x1 + 1] = 255
    return m


def match_gzu(ref: np.ndarray, ctl: np.ndarray, roi: tuple[int, int, int, int], max_shift_px: float,
              min_inliers: int, ransac_px: float = 1.0, static_px: float = 0.3, seed: int = 0) -> GzuMatch:
    """Match the GZU between the reference and the control image inside the GZU region.

    SIFT features of the reference inside ``roi`` are matched (ratio test) to control
    features inside ``roi`` grown by ``max_shift_px``. A similarity is fitted by RANSAC; if
    the winning model is the static background (shift below ``static_px``), it is set aside
    and RANSAC runs again on the rest, so that the GZU's motion is the model kept (a static
    model is kept only when nothing else has ``min_inliers``). The inliers are refined by
    pyramidal Lucas–Kanade from the model's prediction, with a forward–backward check.

    Raises
    ------
    StageFailure
        No features in the region, or fewer than ``min_inliers`` consistent matches.
    """
    cv2.setRNGSeed(seed)
    r8, c8 = to_uint8(ref), to_uint8(ctl)
    H, W = ref.shape
    x0, y0, x1, y1 = roi
    g = int(math.ceil(max_shift_px))
    grown = (max(0, x0 - g), max(0, y0 - g), min(W - 1, x1 + g), min(H - 1, y1 + g))
    # SIFT on a crop around the search area (its pyramid is built for the whole image it is given)
    cx0, cy0, cx1, cy1 = (max(0, grown[0] - 16), max(0, grown[1] - 16), min(W - 1, grown[2] + 16),
                          min(H - 1, grown[3] + 16))
    sub = (slice(cy0, cy1 + 1), slice(cx0, cx1 + 1))

    def rel(b):
        return (b[0] - cx0, b[1] - cy0, b[2] - cx0, b[3] - cy0)

    shp = (cy1 - cy0 + 1, cx1 - cx0 + 1)
    kr, dr = _sift(np.ascontiguousarray(r8[sub]), _box_mask(shp, rel(roi)), 4000)
    kc, dc = _sift(np.ascontiguousarray(c8[sub]), _box_mask(shp, rel(grown)), 6000)
    kr = [cv2.KeyPoint(k.pt[0] + cx0, k.pt[1] + cy0, k.size, k.angle, k.response, k.octave) for k in kr]
    kc = [cv2.KeyPoint(k.pt[0] + cx0, k.pt[1] + cy0, k.size, k.angle, k.response, k.octave) for k in kc]
    if dr is None or dc is None or len(kr) < min_inliers or len(kc) < min_inliers:
        raise StageFailure("lazma", f"GZU not found: too few features in the GZU region {list(roi)} "
                                    f"({0 if dr is None else len(kr)} in the reference image)")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dr, dc, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pr = np.array([kr[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    pc = np.array([kc[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    ok = np.linalg.norm(pc - pr, axis=1) <= max_shift_px if len(good) else np.zeros(0, bool)
    pr, pc = pr[ok], pc[ok]
    if len(pr) < min_inliers:
        raise StageFailure("lazma", f"too few GZU matches between the reference and control images "
                                    f"({len(pr)} < {min_inliers})")
    model, inl = _ransac(pr, pc, ransac_px)
    method = "sift+ransac"
    if model is not None and _is_static(model, pr, static_px):
        rest = ~inl
        if rest.sum() >= min_inliers:
            m2, inl2 = _ransac(pr[rest], pc[rest], ransac_px)
            if m2 is not None and inl2.sum() >= min_inliers:
                model = m2
                inl = np.zeros(len(pr), bool)
                inl[np.nonzero(rest)[0][inl2]] = True
                method = "sift+ransac (static background set aside)"
    if model is None or inl.sum() < min_inliers:
        raise StageFailure("lazma", f"too few inliers in the GZU match ({0 if model is None else int(inl.sum())} "
                                    f"< {min_inliers})")
    pr, pc = pr[inl], pc[inl]
    pred = pr @ model[:, :2].T + model[:, 2]
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(r8, c8, pr.astype(np.float32).reshape(-1, 1, 2),
                                          pred.astype(np.float32).reshape(-1, 1, 2), winSize=(21, 21), maxLevel=1,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                          criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3))
    p0, st0, _ = cv2.calcOpticalFlowPyrLK(c8, r8, p1, pr.astype(np.float32).reshape(-1, 1, 2), winSize=(21, 21),
                                          maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                          criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3))
    p1 = p1.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(p0.reshape(-1, 2) - pr, axis=1)
    keep = (st1.ravel() == 1) & (st0.ravel() == 1) & (fb < 0.1) & (np.linalg.norm(p1 - pred, axis=1) < 2 * ransac_px)
    if keep.sum() >= min_inliers:
        pr, pc = pr[keep], p1[keep]
        method += " + Lucas-Kanade"
    return GzuMatch(pr, pc, model, int(ok.sum()), method)


def _ransac(pr: np.ndarray, pc: np.ndarray, thr: float) -> tuple[np.ndarray | None, np.ndarray]:
    if len(pr) < 3:
        return None, np.zeros(len(pr), bool)
    M, inl = cv2.estimateAffinePartial2D(pr.reshape(-1, 1, 2), pc.reshape(-1, 1, 2), method=cv2.RANSAC,
                                         ransacReprojThreshold=thr, maxIters=5000, confidence=0.999)
    if M is None:
        return None, np.zeros(len(pr), bool)
    return M, inl.ravel().astype(bool)


def _is_static(M: np.ndarray, pts: np.ndarray, static_px: float) -> bool:
    moved = pts @ M[:, :2].T + M[:, 2] - pts
    return float(np.max(np.linalg.norm(moved, axis=1))) < static_px


# --------------------------------------------------------------------------- OSKM geometry


def backproject_to_plane(uv: np.ndarray, rig: Rig, reg: Registration, z_oskm: float) -> np.ndarray:
    """Left-image pixels (N, 2) → points (N, 3), mm, OSKM, on the horizontal plane ``z = z_oskm``."""
    left_to_oskm = reg.osk_to_oskm @ rig.osk_to_left.inverse()
    d = rig.left.rays(np.asarray(uv, float).reshape(-1, 2)) @ left_to_oskm.R.T
    c = left_to_oskm.t
    lam = (z_oskm - c[2]) / d[:, 2]
    return c + lam[:, None] * d


def fit_rigid_2d(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares 2-D rigid motion ``Q ≈ R(θ) P + τ`` for (N, 2) point sets → (θ rad, τ (2,))."""
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    a, b = P - mp, Q - mq
    th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    R = _rot2(th)
    return th, mq - R @ mp


def _rot2(th: float) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class LazmaGeometry:
    """The GZU motion between the images, in the OSKM plane of the top face.

    Attributes
    ----------
    theta_rad : float
        Rotation about +Z from the reference to the control pose.
    tau_mm : (2,) array
    centre_ctl, centre_ref : (2,) arrays, mm, OSKM
        GZU centre (horizontal) at the control point (from the command and the estimated
        radial error) and carried back to the reference pose (= the window centre).
    offset_mm : (2,) array
        ``centre_ctl − centre_ref``.
    residual_mm : (N, 2) array
        Fit residuals of the matched points.
    inliers : (N,) bool array
    """

    theta_rad: float
    tau_mm: np.ndarray
    centre_ctl: np.ndarray
    centre_ref: np.ndarray
    offset_mm: np.ndarray
    residual_mm: np.ndarray
    inliers: np.ndarray


def control_centre(control: Command, reg: Registration) -> np.ndarray:
    """The GZU centre (3,), mm, OSKM, that the control command realizes under the estimated
    radial error."""
    return command_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm))


def lazma_geometry(uv_ref: np.ndarray, uv_ctl: np.ndarray, rig: Rig, reg: Registration, control: Command,
                   z_top: float, inliers: np.ndarray | None = None, reject_k: float = 0.0) -> LazmaGeometry:
    """Back-project the matches onto ``z = z_top`` and fit the 2-D rigid motion; with
    ``reject_k > 0`` iteratively drop points whose residual exceeds ``reject_k`` × a robust
    (median-based) σ, so that points not on the top face (link, shadows) leave the fit."""
    P = backproject_to_plane(uv_ref, rig, reg, z_top)[:, :2]
    Q = backproject_to_plane(uv_ctl, rig, reg, z_top)[:, :2]
    inl = np.ones(len(P), bool) if inliers is None else inliers.copy()
    for _ in range(10 if reject_k > 0 else 1):
        th, tau = fit_rigid_2d(P[inl], Q[inl])
        res = Q - (P @ _rot2(th).T + tau)
        if reject_k <= 0:
            break
        n = np.linalg.norm(res, axis=1)
        robust = 1.4826 * float(np.median(n[inl])) / 1.1774   # per-axis σ from the median 2-D radius
        new = n <= max(reject_k * robust, 1e-6)
        if np.array_equal(new, inl) or new.sum() < 3:
            break
        inl = new
    c = control_centre(control, reg)[:2]
    c_ref = _rot2(th).T @ (c - tau)
    return LazmaGeometry(th, tau, c, c_ref, c - c_ref, res, inl)


def final_command(geom: LazmaGeometry, control: Command, reg: Registration) -> Command:
    """The command that moves the GZU by −offset onto the window centre (h unchanged),
    compensating the estimated radial error."""
    c = oskm_to_command(np.array([geom.centre_ref[0], geom.centre_ref[1], control.h_mm]))
    return invert_radial_error(Command(c.az_deg, c.r_mm, control.h_mm), reg.r_scale, reg.dr_mm)


def match_covariance(geom: LazmaGeometry, uv_ref: np.ndarray, rig: Rig, reg: Registration,
                     z_top: float) -> np.ndarray:
    """(2, 2) covariance (mm²) of the offset from the matching noise: the rigid fit's
    residual σ, through the translation (σ²/N) and the rotation (lever arm from the
    centroid of the matches to the GZU centre)."""
    inl = geom.inliers
    r = geom.residual_mm[inl]
    n = int(inl.sum())
    s2 = float(np.sum(r ** 2)) / max(1, 2 * n - 3)
    P = backproject_to_plane(uv_ref[inl], rig, reg, z_top)[:, :2]
    Qc = P @ _rot2(geom.theta_rad).T + geom.tau_mm
    mq = Qc.mean(axis=0)
    spread = float(np.sum((Qc - mq) ** 2))
    v = geom.centre_ctl - mq
    perp = np.array([-v[1], v[0]])
    return s2 / n * np.eye(2) + s2 / spread * np.outer(perp, perp)


# --------------------------------------------------------------------------- direct (intensity-based) alignment
#
# The GZU need not carry distinctive corners: the image motion of whatever the GZU shows
# (texture, painted stripes, its edges and silhouette, shadows on it) is measured by
# intensity-based alignment of small patches over the changed region (masked NCC for the
# coarse shift, ECC for an affine start, then inverse-compositional Lucas–Kanade per patch,
# with the patch's structure tensor as its information, so edges count in the direction
# they constrain), and the motion is fitted in OSKM as a horizontal rigid motion with a
# height per point (see ``fit_motion``).


def gzu_volume_mask(shape: tuple[int, int], rig: Rig, reg: Registration, axis_xy: np.ndarray, radius_mm: float,
                    z_lo: float, z_hi: float, box: tuple[int, int, int, int]) -> np.ndarray:
    """(H, W) bool: pixels inside ``box`` whose left-camera ray passes within ``radius_mm``
    (horizontally) of the vertical axis at ``axis_xy`` (OSKM) between the heights ``z_lo`` and
    ``z_hi``: where the GZU can appear, whatever its shape inside that cylinder."""
    H, W = shape
    x0, y0, x1, y1 = box
    # the rays of a grid every ``step`` px (the volume's outline is smooth), each pixel
    # taking its nearest grid point's answer
    step = 4
    gx = np.arange(x0, x1 + step, step, dtype=float)
    gy = np.arange(y0, y1 + step, step, dtype=float)
    yy, xx = np.meshgrid(gy, gx, indexing="ij")
    uv = np.stack([xx.ravel(), yy.ravel()], 1)
    left_to_oskm = reg.osk_to_oskm @ rig.osk_to_left.inverse()
    d = rig.left.rays(uv) @ left_to_oskm.R.T
    c = left_to_oskm.t
    pa = c + ((z_hi - c[2]) / d[:, 2])[:, None] * d
    pb = c + ((z_lo - c[2]) / d[:, 2])[:, None] * d
    a, b = pa[:, :2] - axis_xy, pb[:, :2] - axis_xy
    ab = b - a
    s = np.clip(-np.sum(a * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(a + s[:, None] * ab, axis=1)
    inside = (dist <= radius_mm).reshape(yy.shape)
    iy = np.clip(np.rint((np.arange(y0, y1 + 1) - y0) / step).astype(int), 0, len(gy) - 1)
    ix = np.clip(np.rint((np.arange(x0, x1 + 1) - x0) / step).astype(int), 0, len(gx) - 1)
    out = np.zeros((H, W), bool)
    out[y0:y1 + 1, x0:x1 + 1] = inside[np.ix_(iy, ix)]
    return out


def change_mask(ref: np.ndarray, ctl: np.ndarray, region: np.ndarray, grow_px: int) -> tuple[np.ndarray, float]:
    """(H, W) bool: what changed between the images inside ``region`` (the arm moved, the
    window and the spacecraft did not), grown by ``grow_px`` so that the GZU's edges and
    the texture next to them are inside; and the image noise σ (robust, of the difference)."""
    out = np.zeros(region.shape, bool)
    if not region.any():
        return out, 0.0
    x0, y0, x1, y1 = _bbox(region)
    H, W = region.shape
    g = 8 + int(grow_px)
    X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(W - 1, x1 + g), min(H - 1, y1 + g)
    sub = (slice(Y0, Y1 + 1), slice(X0, X1 + 1))
    reg = region[sub]
    r = np.asarray(ref[sub], np.float32)
    a = cv2.GaussianBlur(r, (0, 0), 1.5)
    b = cv2.GaussianBlur(np.asarray(ctl[sub], np.float32), (0, 0), 1.5)
    d = np.abs(a - b)
    noise_d = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    thr = max(6.0 * noise_d + float(np.median(d)), 0.02)
    m = ((d > thr) & reg).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    k = 2 * int(grow_px) + 1
    m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    hp = r - cv2.GaussianBlur(r, (0, 0), 1.0)
    noise = 1.4826 * float(np.median(np.abs(hp[reg])))
    out[sub] = (m > 0) & reg
    return out, noise


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def _dog(img: np.ndarray, s1: float, s2: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), s1) - cv2.GaussianBlur(img, (0, 0), s2)


def coarse_shift(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, max_shift_px: float) -> tuple[np.ndarray, float]:
    """Whole-pixel image shift (2,) ref → ctl of the masked reference region, by normalized
    cross-correlation of band-passed images (masked template matching over ± ``max_shift_px``,
    on images reduced so that the search is about ± 24 px); and the correlation peak."""
    k = max(1, int(round(max_shift_px / 24.0)))
    r = np.asarray(ref, np.float32)
    c = np.asarray(ctl, np.float32)
    if k > 1:
        r = cv2.resize(r, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA)
        c = cv2.resize(c, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.float32), None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA) > 0.5
    else:
        m = mask
    r, c = _dog(r, 1.0, 4.0), _dog(c, 1.0, 4.0)
    x0, y0, x1, y1 = _bbox(m)
    S = int(math.ceil(max_shift_px / k)) + 1
    templ = np.ascontiguousarray(r[y0:y1 + 1, x0:x1 + 1])
    tmask = np.ascontiguousarray(m[y0:y1 + 1, x0:x1 + 1].astype(np.float32))
    pad = cv2.copyMakeBorder(c, S, S, S, S, cv2.BORDER_REFLECT)
    search = np.ascontiguousarray(pad[y0:y1 + 1 + 2 * S, x0:x1 + 1 + 2 * S])
    res = cv2.matchTemplate(search, templ, cv2.TM_CCORR_NORMED, mask=tmask)
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    yy, xx = np.mgrid[0:res.shape[0], 0:res.shape[1]]
    res[(xx - S) ** 2 + (yy - S) ** 2 > (max_shift_px / k + 1) ** 2] = -1.0
    iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
    return np.array([(ix - S) * k, (iy - S) * k], float), float(res[iy, ix])


def ecc_affine(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, shift: np.ndarray,
               max_shift_px: float) -> np.ndarray | None:
    """Affine image motion (2, 3) ref → ctl (``ctl(A [x, 1]) ≈ ref(x)``) of the masked region by
    ``cv2.findTransformECC`` from ``shift``; None when ECC does not converge."""
    x0, y0, x1, y1 = _bbox(mask)
    H, W = ref.shape
    g = int(math.ceil(max_shift_px)) + 8
    X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(W - 1, x1 + g), min(H - 1, y1 + g)
    t = np.ascontiguousarray(ref[Y0:Y1 + 1, X0:X1 + 1], np.float32)
    i = np.ascontiguousarray(ctl[Y0:Y1 + 1, X0:X1 + 1], np.float32)
    tm = np.ascontiguousarray(mask[Y0:Y1 + 1, X0:X1 + 1].astype(np.uint8))
    # crop coordinates (the same crop of both images): x_i = A x_t + b  with  X = x + origin
    w = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32)
    try:
        _, w = cv2.findTransformECC(t, i, w, cv2.MOTION_AFFINE,
                                    (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5), tm, 5)
    except cv2.error:
        return None
    A = w[:, :2].astype(float)
    o = np.array([X0, Y0], float)
    b = w[:, 2].astype(float) + o - A @ o
    return np.column_stack([A, b])


@dataclass(frozen=True)
class PatchFlow:
    """Image motion of small reference patches into the control image.

    Attributes
    ----------
    uv_ref, uv_ctl : (N, 2) arrays, px
        Patch centres in the reference image and where they went in the control image.
    info : (N, 2, 2) array, px⁻²
        Information of ``uv_ctl`` (structure tensor / residual intensity variance): an edge
        constrains the motion across it only.
    n_candidates : int
        Patches tried (textured and inside the mask).
    n_static : int
        Patches dropped because they match better where they are (static background).
    init : (2, 3) array
        The affine start (ECC, else the coarse shift).
    method : str
    """

    uv_ref: np.ndarray
    uv_ctl: np.ndarray
    info: np.ndarray
    n_candidates: int
    n_static: int
    init: np.ndarray
    method: str


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at float coordinates (N, P) (border replicated)."""
    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def _ic_lk(R: np.ndarray, C: np.ndarray, cx: np.ndarray, cy: np.ndarray, ox: np.ndarray, oy: np.ndarray,
           d: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-compositional Lucas–Kanade of translating patches with gain and offset
    (zero-mean, variance-matched), all patches at once.

    Returns the displacements (N, 2), the structure tensors (N, 2, 2), the residual intensity
    RMS (N,) and the residual RMS of the static hypothesis (d = 0) (N,)."""
    gx = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(R, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    X = cx[:, None] + ox[None, :]
    Y = cy[:, None] + oy[None, :]
    T = _sample(R, X, Y).astype(np.float64)
    Gx = _sample(gx, X, Y).astype(np.float64)
    Gy = _sample(gy, X, Y).astype(np.float64)
    Tz = T - T.mean(axis=1, keepdims=True)
    Hm = np.stack([np.stack([np.sum(Gx * Gx, 1), np.sum(Gx * Gy, 1)], -1),
                   np.stack([np.sum(Gx * Gy, 1), np.sum(Gy * Gy, 1)], -1)], 1)
    lam = 1e-2 * np.trace(Hm, axis1=1, axis2=2)[:, None, None] * np.eye(2) + 1e-9 * np.eye(2)
    Hinv = np.linalg.inv(Hm + lam)
    sT = np.sqrt(np.sum(Tz * Tz, 1)) + 1e-12
    d = d.astype(np.float64).copy()

    def resid(dd: np.ndarray) -> np.ndarray:
        Iw = _sample(C, X + dd[:, :1], Y + dd[:, 1:]).astype(np.float64)
        Iz = Iw - Iw.mean(axis=1, keepdims=True)
        return Iz * (sT / (np.sqrt(np.sum(Iz * Iz, 1)) + 1e-12))[:, None] - Tz

    for _ in range(iters):
        e = resid(d)
        b = np.stack([np.sum(Gx * e, 1), np.sum(Gy * e, 1)], -1)
        step = np.einsum("nij,nj->ni", Hinv, b)
        d -= step
        if float(np.max(np.abs(step))) < 1e-3:
            break
    P = ox.size
    rms = np.sqrt(np.sum(resid(d) ** 2, 1) / (P - 4))
    rms0 = np.sqrt(np.sum(resid(np.zeros_like(d)) ** 2, 1) / (P - 4))
    return d, Hm, rms, rms0


def patch_flow(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, init: np.ndarray, patch_px: int,
               noise: float, max_dev_px: float, min_contrast: float = 4.0, floor_px: float = 0.05) -> PatchFlow:
    """Patch motion over the mask: a grid of ``patch_px`` patches (no overlap), each started at
    the affine ``init`` and aligned by IC Lucas–Kanade (a coarse pass on blurred images, then a
    fine one). A patch is kept when it has structure (largest eigenvalue of its structure
    tensor ≥ ``min_contrast``² × noise² × patch pixels), it converged within ``max_dev_px``
    of the start, its residual is not an outlier, and it matches better moved than in place
    (else it is the static background: the LAZMA box, the bezel, the spacecraft)."""
    H, W = ref.shape
    half = patch_px // 2
    x0, y0, x1, y1 = _bbox(mask)
    gxs = np.arange(x0 + half, x1 - half + 1, patch_px)
    gys = np.arange(y0 + half, y1 - half + 1, patch_px)
    cx, cy = (a.ravel().astype(float) for a in np.meshgrid(gxs, gys))
    inside = (cx >= half + 2) & (cx < W - half - 2) & (cy >= half + 2) & (cy < H - half - 2)
    cx, cy = cx[inside], cy[inside]
    frac = cv2.boxFilter(mask.astype(np.float32), -1, (patch_px, patch_px))[cy.astype(int), cx.astype(int)]
    keep = frac >= 0.5
    cx, cy = cx[keep], cy[keep]
    oy, ox = (a.ravel().astype(float) for a in np.mgrid[-half:half + 1, -half:half + 1])
    R = np.asarray(ref, np.float32)
    C = np.asarray(ctl, np.float32)
    d0 = np.stack([init[0, 0] * cx + init[0, 1] * cy + init[0, 2] - cx,
                   init[1, 0] * cx + init[1, 1] * cy + init[1, 2] - cy], -1)
    # structure test on the unblurred reference
    _, Hm, _, _ = _ic_lk(R, C, cx, cy, ox, oy, d0, iters=0)
    lmax = np.linalg.eigvalsh(Hm)[:, 1]
    textured = lmax >= (min_contrast * max(noise, 1e-4)) ** 2 * ox.size
    cx, cy, d0 = cx[textured], cy[textured], d0[textured]
    n_cand = int(cx.size)
    if n_cand == 0:
        return PatchFlow(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), 0, 0, init, "direct")
    s_coarse = max(1.5, patch_px / 8.0)
    d, _, _, _ = _ic_lk(cv2.GaussianBlur(R, (0, 0), s_coarse), cv2.GaussianBlur(C, (0, 0), s_coarse), cx, cy,
                        ox, oy, d0)
    d, Hm, rms, rms0 = _ic_lk(R, C, cx, cy, ox, oy, d)
    ok = np.all(np.isfinite(d), axis=1) & (np.linalg.norm(d - d0, axis=1) <= max_dev_px)
    ok &= (cx + d[:, 0] >= half) & (cx + d[:, 0] < W - half) & (cy + d[:, 1] >= half) & (cy + d[:, 1] < H - half)
    med = float(np.median(rms[ok])) if ok.any() else 0.0
    ok &= rms <= 3.0 * med + 1e-6
    moved = np.linalg.norm(d, axis=1) > 0.5
    static = moved & (rms0 <= 1.2 * rms)
    ok &= ~static
    var = np.maximum(rms, 0.25 * med + 1e-6) ** 2
    cov = np.linalg.inv(Hm + 1e-9 * np.trace(Hm, axis1=1, axis2=2)[:, None, None] * np.eye(2)) * var[:, None, None]
    info = np.linalg.inv(cov + floor_px ** 2 * np.eye(2))
    uv_r = np.stack([cx, cy], -1)
    return PatchFlow(uv_r[ok], (uv_r + d)[ok], info[ok], n_cand, int(np.sum(static)), init, "direct")


# --------------------------------------------------------------------------- OSKM motion with per-point heights
#
# The GZU moves horizontally between the images: a rotation θ about the vertical and a
# horizontal translation, the same height. A reference pixel is a point on its ray at some
# height z; the motion carries it to a point that projects onto the control pixel. One camera
# fixes the motion only up to a scale about the camera centre (points farther along their
# rays moving more), so the heights need one anchor: the GZU's top face, at the height of
# ``gzu_top_pskm_mm`` under the command. The points on it are found as the highest dense
# cluster of the points' heights (height order and ratios do not depend on the scale); they
# are held at the top-face height, every other point (side faces, the stem, shadows on the
# ground) gets its own height.


class _Rays:
    """The left camera's rays of fixed reference pixels in OSKM, and projection back."""

    def __init__(self, uv: np.ndarray, rig: Rig, reg: Registration):
        left_to_oskm = reg.osk_to_oskm @ rig.osk_to_left.inverse()
        self.d = rig.left.rays(np.asarray(uv, float).reshape(-1, 2)) @ left_to_oskm.R.T
        self.c = left_to_oskm.t
        self.cam = rig.left
        self.oskm_to_left = left_to_oskm.inverse()

    def lift(self, z: np.ndarray) -> np.ndarray:
        """Points (N, 3), OSKM, where the rays reach the heights ``z`` (N,)."""
        return self.c + ((np.asarray(z, float) - self.c[2]) / self.d[:, 2])[:, None] * self.d

    def project(self, X: np.ndarray) -> np.ndarray:
        return self.cam.project(X, self.oskm_to_left)


def _move(P: np.ndarray, m: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Horizontal rigid motion ``m = (θ rad, tx, ty)`` about the vertical through ``pivot`` (2,)."""
    R = _rot2(float(m[0]))
    Q = P.copy()
    Q[:, :2] = (P[:, :2] - pivot) @ R.T + pivot + m[1:3]
    return Q


@dataclass(frozen=True)
class MotionFit:
    """The GZU's horizontal rigid motion (reference → control) in OSKM from point matches.

    Attributes
    ----------
    geometry : LazmaGeometry
        θ, τ (``Q = R(θ) P + τ`` about the OSKM origin), the centres and the offset.
    heights_mm : (N,) array
        OSKM height of each point (the top-face height for the top-face points).
    top : (N,) bool array
        Points held on the top face.
    used : (N,) bool array
        Points kept by the robust fit.
    cov_motion : (3, 3) array
        Covariance of (θ rad, tx mm, ty mm) about the pivot, scaled by the residuals.
    cov_offset_mm : (2, 2) array
        Covariance of the offset from the matching (``cov_motion`` carried through).
    scale : float
        Residual RMS in units of the points' own σ (the factor applied to their covariances).
    pred_ctl : (N, 2) array, px
        Where the fitted motion puts each point in the control image.
    model : str
        ``per-point heights, top face held at gzu_top`` or ``top-face plane`` (all points
        at the top-face height).
    """

    geometry: LazmaGeometry
    heights_mm: np.ndarray
    top: np.ndarray
    used: np.ndarray
    cov_motion: np.ndarray
    cov_offset_mm: np.ndarray
    scale: float
    pred_ctl: np.ndarray
    model: str


def _whiten(info: np.ndarray) -> np.ndarray:
    """Cholesky factors L (N, 2, 2) with ``info = L Lᵀ`` (regularized)."""
    tr = np.trace(info, axis1=1, axis2=2)[:, None, None]
    return np.linalg.cholesky(info + 1e-9 * tr * np.eye(2) + 1e-12 * np.eye(2))


def _solve(rays: _Rays, uv_ctl: np.ndarray, L: np.ndarray, pivot: np.ndarray, m0: np.ndarray, z0: np.ndarray,
           free: np.ndarray, z_prior: float, sz_prior: float, loss: str, f_scale: float):
    """Least squares for the motion and the free heights; the others stay at ``z0``."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    N = len(z0)
    idx = np.nonzero(free)[0]
    k = idx.size

    def unpack(x):
        z = z0.copy()
        z[idx] = x[3:]
        return x[:3], z

    def fun(x):
        m, z = unpack(x)
        e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
        r = np.einsum("nji,nj->ni", L, e).ravel()
        return np.concatenate([r, (x[3:] - z_prior) / sz_prior])

    S = lil_matrix((2 * N + k, 3 + k), dtype=int)
    S[:2 * N, :3] = 1
    for j, i in enumerate(idx):
        S[2 * i, 3 + j] = 1
        S[2 * i + 1, 3 + j] = 1
        S[2 * N + j, 3 + j] = 1
    x0 = np.concatenate([m0, z0[idx]])
    res = least_squares(fun, x0, jac_sparsity=S if k else None, method="trf", loss=loss, f_scale=f_scale,
                        x_scale="jac", max_nfev=200)
    m, z = unpack(res.x)
    r = res.fun[:2 * N].reshape(N, 2)
    return m, z, r, res


def point_heights(rays: _Rays, uv_ctl: np.ndarray, info: np.ndarray, m: np.ndarray, pivot: np.ndarray,
                  z0: np.ndarray, iters: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Each point's height (N,) under the motion ``m``, by Gauss–Newton along its ray, and its
    σ (N,) in units of the points' σ (multiply by the residual scale)."""
    z = np.asarray(z0, float).copy()
    a = np.ones_like(z)
    for _ in range(iters):
        u0 = rays.project(_move(rays.lift(z), m, pivot))
        uz = rays.project(_move(rays.lift(z + 1.0), m, pivot)) - u0
        a = np.einsum("ni,nij,nj->n", uz, info, uz)
        b = np.einsum("ni,nij,nj->n", uz, info, uv_ctl - u0)
        z = z + np.clip(b / np.maximum(a, 1e-12), -200, 200)
    return z, 1.0 / np.sqrt(np.maximum(a, 1e-12))


def top_cluster(z: np.ndarray, sz: np.ndarray, lo: float, hi: float, min_share: float = 0.25) -> float | None:
    """The highest dense cluster of heights in [lo, hi]: the highest peak of their kernel
    density (each point a Gaussian of its σ, at least 1.5 mm) reaching ``min_share`` of the
    density's maximum; None without points there."""
    k = (z >= lo) & (z <= hi)
    if k.sum() < 3:
        return None
    zz, ss = z[k], np.maximum(sz[k], 1.5)
    grid = np.arange(lo, hi + 0.25, 0.25)
    dens = np.sum(np.exp(-0.5 * ((grid[:, None] - zz[None]) / ss[None]) ** 2) / ss[None], axis=1)
    peak = (dens >= np.roll(dens, 1)) & (dens >= np.roll(dens, -1)) & (dens >= min_share * dens.max())
    peak[[0, -1]] = False
    if not peak.any():
        return float(grid[int(np.argmax(dens))])
    return float(grid[np.nonzero(peak)[0][-1]])


def consensus_top_plane(rays: _Rays, uv_ctl: np.ndarray, info: np.ndarray, pivot: np.ndarray, m0: np.ndarray,
                        z_top: float, chi2_max: float = 16.0, n_hyp: int = 600, seed: int = 0) -> np.ndarray:
    """RANSAC for the points that move as the top-face plane does: hypotheses from three
    points each (the prediction linearized about ``m0``, weighted by the points' information),
    scored by the number of points within ``chi2_max`` (Mahalanobis², their own σ). What is
    not on the top face (side faces, the stem above, shadows that the arm casts and that do
    not move rigidly with it, the static background at an occlusion edge) falls out.
    Returns the consensus (N,) bool."""
    N = len(uv_ctl)
    z = np.full(N, float(z_top))
    u0 = rays.project(_move(rays.lift(z), m0, pivot))
    J = np.zeros((N, 2, 3))
    for j, h in enumerate((1e-4, 0.05, 0.05)):
        dm = np.zeros(3)
        dm[j] = h
        J[:, :, j] = (rays.project(_move(rays.lift(z), m0 + dm, pivot)) - u0) / h
    e0 = uv_ctl - u0
    A = np.einsum("nki,nkl,nlj->nij", J, info, J)          # (N, 3, 3)
    b = np.einsum("nki,nkl,nl->ni", J, info, e0)           # (N, 3)
    rng = np.random.default_rng(seed)
    best, best_n, best_cost = np.ones(N, bool), -1, np.inf
    for _ in range(max(1, n_hyp // 100)):
        idx = np.stack([rng.choice(N, 3, replace=False) for _ in range(100)])
        Ah = A[idx].sum(axis=1) + 1e-9 * np.eye(3)
        bh = b[idx].sum(axis=1)
        dm = np.linalg.solve(Ah, bh[..., None])[..., 0]   # (100, 3)
        r = e0[None] - np.einsum("nij,hj->hni", J, dm)     # (100, N, 2)
        c2 = np.einsum("hni,nij,hnj->hn", r, info, r)
        inl = c2 <= chi2_max
        n = inl.sum(axis=1)
        cost = np.sum(np.minimum(c2, chi2_max), axis=1)
        k = int(np.lexsort((cost, -n))[0])
        if n[k] > best_n or (n[k] == best_n and cost[k] < best_cost):
            best, best_n, best_cost = inl[k], int(n[k]), float(cost[k])
    return best


def fit_motion(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, rig: Rig, reg: Registration,
               control: Command, z_top: float, z_bottom: float, heights: bool = False, min_top: int = 6,
               max_height_sigma_mm: float = 40.0, top_tol_mm: float = 3.0,
               init_ctl: np.ndarray | None = None, block_px: float = 0.0, systematic_mm: float = 0.0) -> MotionFit:
    """Fit the GZU's horizontal rigid motion reference → control to point matches (see the
    section comment): first with every point on the top-face plane, then (``heights``) with
    the top-face points found as the highest dense height cluster between ``z_bottom`` − 60
    and ``z_top`` + 60 mm held there and a height per other point, repeated until the
    top-face set is stable. The points that move as the top face does are found by RANSAC
    (``consensus_top_plane``), the fit is robust (soft-L1) and then plain least squares on the
    inliers; the covariance is scaled by its residuals (cluster-robust over ``block_px``
    blocks when larger), and the offset's gets a systematic part of ``systematic_mm`` per
    axis that more points do not reduce (shading that changes as the GZU turns, shadows the
    arm casts on itself, occlusion edges, points a little off the top face).

    Raises
    ------
    StageFailure
        Fewer than 6 points, or the fit does not converge.
    """
    N = len(uv_ref)
    if N < 6:
        raise StageFailure("lazma", f"GZU not visible enough to align: {N} usable GZU points (< 6)")
    rays = _Rays(uv_ref, rig, reg)
    L = _whiten(info)
    pivot = control_centre(control, reg)[:2]
    zmid, zpr = 0.5 * (z_top + z_bottom), 300.0
    all_fixed = np.zeros(N, bool)

    def robust(m0, z0, free):
        m, z = m0, z0
        for _ in range(3):
            e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
            s = 1.4826 * float(np.median(np.abs(np.einsum("nji,nj->ni", L, e)))) + 1e-9
            m, z, r, _ = _solve(rays, uv_ctl, L, pivot, m, z, free, zmid, zpr, "soft_l1", 2.0 * s)
        s = 1.4826 * float(np.median(np.abs(r))) + 1e-9
        used = np.sqrt(np.sum(r ** 2, axis=1) / 2) <= 3.0 * s
        return m, z, used

    z = np.full(N, float(z_top))
    g0 = lazma_geometry(uv_ref, uv_ctl if init_ctl is None else init_ctl, rig, reg, control, z_top, reject_k=3.0)
    R0 = _rot2(g0.theta_rad)
    m0 = np.array([g0.theta_rad, *(g0.tau_mm - pivot + R0 @ pivot)])
    cons = consensus_top_plane(rays, uv_ctl, info, pivot, m0, z_top)
    if cons.sum() < 6:
        raise StageFailure("lazma", f"GZU not visible enough to align: {int(cons.sum())} of {N} GZU points move "
                                    "consistently with its top face (< 6)")
    sub = rays_sub(rays, cons)
    m, _, r, _ = _solve(sub, uv_ctl[cons], L[cons], pivot, m0, z[cons], np.zeros(int(cons.sum()), bool), 0.0, 1.0,
                        "soft_l1", 3.0)
    e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
    c2 = np.einsum("ni,nij,nj->n", e, info, e)
    s2 = float(np.median(c2[cons])) / 1.386 + 1e-12       # median of χ²(2) is 1.386
    used = c2 <= max(16.0, 11.8 * s2)                      # 99.7 % of χ²(2), scaled
    top = np.ones(N, bool)
    model = "top-face plane"
    if heights:
        # every height free (the scale held only by a weak prior): the matching noise, and the
        # heights up to the scale
        mf, zf, used_f = robust(m, z, ~all_fixed)
        s_free = _scale(rays, uv_ctl, L, mf, pivot, zf, used_f)
        m_cur, z_cur, used_cur = mf, zf, used_f
        for it in range(4):
            zh, sz = point_heights(rays, uv_ctl, info, m_cur, pivot, z_cur)
            sz = sz * s_free
            obs = used_cur & (sz <= max_height_sigma_mm)
            zc = top_cluster(zh[obs], sz[obs], z_bottom - 60.0, z_top + 60.0) if it == 0 else float(z_top)
            if zc is None:
                break
            new_top = obs & (np.abs(zh - zc) <= np.maximum(2.5 * sz, top_tol_mm))
            if new_top.sum() < min_top:
                break
            if it > 0 and np.array_equal(new_top, top):
                break
            top = new_top
            z0 = np.where(top, z_top, zh)
            m, z, used = robust(m_cur, z0, ~top)
            m_cur, z_cur, used_cur = m, z, used
            model = "per-point heights, top face held at gzu_top"
    # final: plain least squares on the inliers
    free = ~top
    keep = used
    m, zk, r, res = _solve(rays_sub(rays, keep), uv_ctl[keep], L[keep], pivot, m, z[keep], free[keep], zmid, zpr,
                           "linear", 1.0)
    z = z.copy()
    z[keep] = zk
    n_res = 2 * int(keep.sum())
    n_par = 3 + int(free[keep].sum())
    dof = max(1, n_res - n_par)
    s2 = float(np.sum(r ** 2)) / dof
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    Hinv = np.linalg.pinv(J.T @ J)
    cov_m = (Hinv * s2)[:3, :3]
    if block_px > 0:
        # errors of neighbouring points are correlated (a shadow edge, an occlusion edge, the
        # texture's rendering): the cluster-robust (sandwich) covariance over blocks of
        # ``block_px``, kept when larger
        nk = int(keep.sum())
        g = np.floor(uv_ref[keep] / block_px).astype(int)
        _, lab = np.unique(g[:, 0] * 100003 + g[:, 1], return_inverse=True)
        G = int(lab.max()) + 1
        Jr = J[:2 * nk] * r.ravel()[:, None]
        S = np.zeros((G, J.shape[1]))
        np.add.at(S, np.repeat(lab, 2), Jr)
        if G > 3:
            cov_s = (Hinv @ (S.T @ S) @ Hinv)[:3, :3] * G / (G - 1)
            if np.trace(cov_s) > np.trace(cov_m):
                cov_m = cov_s
    geom = _geometry(m, pivot, control, reg, rays, z, uv_ctl)
    Jo = np.zeros((2, 3))
    for j, h in enumerate((1e-5, 1e-3, 1e-3)):
        dm = np.zeros(3)
        dm[j] = h
        Jo[:, j] = (_geometry(m + dm, pivot, control, reg, rays, z, uv_ctl).offset_mm -
                    _geometry(m - dm, pivot, control, reg, rays, z, uv_ctl).offset_mm) / (2 * h)
    pred = rays.project(_move(rays.lift(z), m, pivot))
    cov_off = Jo @ cov_m @ Jo.T + systematic_mm ** 2 * np.eye(2)
    return MotionFit(geom, z, top, keep, cov_m, cov_off, math.sqrt(s2), pred, model)


def rays_sub(rays: _Rays, k: np.ndarray) -> _Rays:
    """The rays of a subset of the points."""
    out = object.__new__(_Rays)
    out.d, out.c, out.cam, out.oskm_to_left = rays.d[k], rays.c, rays.cam, rays.oskm_to_left
    return out


def _scale(rays, uv_ctl, L, m, pivot, z, used) -> float:
    e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
    r = np.einsum("nji,nj->ni", L, e)[used]
    return math.sqrt(float(np.sum(r ** 2)) / max(1, 2 * len(r) - 3))


def _geometry(m: np.ndarray, pivot: np.ndarray, control: Command, reg: Registration, rays: _Rays, z: np.ndarray,
              uv_ctl: np.ndarray) -> LazmaGeometry:
    th = float(m[0])
    R = _rot2(th)
    tau = pivot - R @ pivot + m[1:3]
    c = control_centre(control, reg)[:2]
    c_ref = R.T @ (c - tau)
    n = len(z)
    return LazmaGeometry(th, tau, c, c_ref, c - c_ref, np.zeros((n, 2)), np.ones(n, bool))


def geometry_at_heights(uv_ref: np.ndarray, uv_ctl: np.ndarray, z: np.ndarray, rig: Rig, reg: Registration,
                        control: Command) -> LazmaGeometry:
    """The motion from matches whose heights are known: both pixels lifted onto their point's
    height (the motion keeps heights), a 2-D rigid fit between them (closed form). For the
    propagation of the chain's covariance (rig, registration) at fixed matches and heights."""
    P = _Rays(uv_ref, rig, reg).lift(z)[:, :2]
    Q = _Rays(uv_ctl, rig, reg).lift(z)[:, :2]
    th, tau = fit_rigid_2d(P, Q)
    res = Q - (P @ _rot2(th).T + tau)
    c = control_centre(control, reg)[:2]
    c_ref = _rot2(th).T @ (c - tau)
    return LazmaGeometry(th, tau, c, c_ref, c - c_ref, res, np.ones(len(z), bool))


# --------------------------------------------------------------------------- the direct method, end to end


@dataclass(frozen=True)
class GzuSearch:
    """Where the GZU is sought in the images (from the design pose of the control command).

    Attributes
    ----------
    centre_px : (2,) array
        The GZU top centre in the control image under the design pose.
    px_per_mm : float
        Image scale on the top face there.
    max_shift_px : float
        Largest image motion searched.
    z_top, z_bottom : float
        OSKM heights of the top face and of the bottom (``gzu_center_pskm_mm``) at the control point.
    region : (H, W) bool array
        Pixels whose rays pass through the volume the GZU can occupy (see ``gzu_volume_mask``).
    """

    centre_px: np.ndarray
    px_per_mm: float
    max_shift_px: float
    z_top: float
    z_bottom: float
    region: np.ndarray


def gzu_search(shape: tuple[int, int], control: Command, reg: Registration, rig: Rig, gzu_center_pskm: ArrayLike,
               gzu_top_pskm: ArrayLike, radius_mm: float, max_offset_mm: float) -> GzuSearch:
    """The search for the GZU in the left images.

    Raises
    ------
    StageFailure
        The GZU's volume projects outside the image (out of frame).
    """
    H, W = shape
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    top = T.apply(np.asarray(gzu_top_pskm, float))
    bottom = T.apply(np.asarray(gzu_center_pskm, float))
    centre, radius_px = expected_gzu_px(control, reg, rig, np.asarray(gzu_center_pskm, float),
                                        np.asarray(gzu_top_pskm, float), radius_mm)
    ppm = radius_px / radius_mm
    max_shift = float(math.ceil(1.25 * max_offset_mm * ppm))
    R = radius_mm + max_offset_mm
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.concatenate([np.column_stack([top[0] + R * np.cos(ang), top[1] + R * np.sin(ang), np.full(24, z)])
                           for z in (top[2], bottom[2])])
    uv = rig.left.project(reg.osk_to_oskm.inverse().apply(ring), rig.osk_to_left)
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int)
    depth = (rig.osk_to_left @ reg.osk_to_oskm.inverse()).apply(top[None])[0, 2]
    if depth <= 0 or not (0 <= centre[0] < W and 0 <= centre[1] < H) or x1 < 0 or y1 < 0 or x0 >= W or y0 >= H:
        raise StageFailure("lazma", f"GZU out of frame: the control command puts its top centre at "
                                    f"({centre[0]:.0f}, {centre[1]:.0f}) px, outside the {W}x{H} left image"
                                    + (" (behind the camera)" if depth <= 0 else ""))
    box = (max(0, x0), max(0, y0), min(W - 1, x1), min(H - 1, y1))
    region = gzu_volume_mask(shape, rig, reg, top[:2], R, bottom[2], top[2], box)
    return GzuSearch(centre, ppm, max_shift, float(top[2]), float(bottom[2]), region)


def _ring(region: np.ndarray, grow: float) -> np.ndarray:
    """(H, W) bool: the box around ``region`` grown by ``grow`` × its size, minus ``region``
    (background near the GZU; mostly static)."""
    x0, y0, x1, y1 = _bbox(region)
    H, W = region.shape
    gx, gy = int(grow * (x1 - x0)), int(grow * (y1 - y0))
    out = np.zeros_like(region)
    out[max(0, y0 - gy):min(H, y1 + gy + 1), max(0, x0 - gx):min(W, x1 + gx + 1)] = True
    return out & ~region


def equalize_blur(ref: np.ndarray, ctl: np.ndarray, static: np.ndarray,
                  sigmas: tuple[float, ...] = (0.4, 0.7, 1.0, 1.4, 2.0),
                  min_gain: float = 0.6) -> tuple[np.ndarray, np.ndarray, float]:
    """Blur the sharper image so that both are equally sharp (the reference may come from
    another day's focus): the Gaussian σ (px) that, applied to one image, best reproduces the
    other on the ``static`` pixels (background that did not change), when it brings their
    difference below ``min_gain`` × the unblurred one. Returns the two images
    and the signed σ (> 0: the reference was blurred, < 0: the control, 0: neither)."""
    if static.sum() < 500:
        return ref, ctl, 0.0
    x0, y0, x1, y1 = _bbox(static)
    sub = (slice(y0, y1 + 1), slice(x0, x1 + 1))
    r, c, m = np.asarray(ref[sub], np.float32), np.asarray(ctl[sub], np.float32), static[sub]

    def d2(a: np.ndarray, b: np.ndarray) -> float:
        """Mean squared difference of the band-passed, normalized images on the static pixels
        (insensitive to a change of gain, offset or gamma)."""
        a, b = _dog(a, 0.01, 6.0)[m], _dog(b, 0.01, 6.0)[m]
        sa, sb = 1.4826 * np.median(np.abs(a)) + 1e-9, 1.4826 * np.median(np.abs(b)) + 1e-9
        return float(np.median((a / sa - b / sb) ** 2))     # median: moving parts of the arm do not count

    d0 = d2(r, c)
    best, best_s = d0, 0.0
    for sg in sigmas:
        er = d2(cv2.GaussianBlur(r, (0, 0), sg), c)
        ec = d2(cv2.GaussianBlur(c, (0, 0), sg), r)
        if er < best:
            best, best_s = er, sg
        if ec < best:
            best, best_s = ec, -sg
    if best > min_gain * d0:     # noise alone makes a little blur look better: only a clear gain counts
        return ref, ctl, 0.0
    if best_s > 0:
        return cv2.GaussianBlur(np.asarray(ref, np.float32), (0, 0), best_s), ctl, best_s
    if best_s < 0:
        return ref, cv2.GaussianBlur(np.asarray(ctl, np.float32), (0, 0), -best_s), best_s
    return ref, ctl, 0.0


def direct_flow(ref: np.ndarray, ctl: np.ndarray, search: GzuSearch, patch_mm: float = 10.0,
                min_patches: int = 12, saturated_share: float = 0.5) -> PatchFlow:
    """The direct method's patch motion: change mask inside the search region, masked NCC
    shift, ECC affine start, patch IC Lucas–Kanade (``patch_flow``).

    Raises
    ------
    StageFailure
        Nothing changed near the GZU (hidden, or it did not move), the GZU region is
        saturated, or fewer than ``min_patches`` patches could be aligned.
    """
    patch = max(9, int(round(patch_mm * search.px_per_mm)) | 1)
    mask, noise = change_mask(ref, ctl, search.region, patch // 2)
    if mask.sum() < 4 * patch * patch:
        raise StageFailure("lazma", "GZU not visible enough to align: the control image does not differ from the "
                                    f"reference near where the GZU should be ({search.centre_px[0]:.0f}, "
                                    f"{search.centre_px[1]:.0f}) px (hidden, out of frame, or it did not move)")
    for img, name in ((ref, "reference"), (ctl, "control")):
        sat = float(np.mean((img[mask] >= 0.995) | (img[mask] <= 0.002)))
        if sat > saturated_share:
            raise StageFailure("lazma", f"GZU not visible enough to align: {100 * sat:.0f} % of the GZU region of the "
                                        f"{name} image is saturated")
    ref, ctl, blur = equalize_blur(ref, ctl, _ring(search.region, 0.4))
    shift, _ = coarse_shift(ref, ctl, mask, search.max_shift_px)
    A = ecc_affine(ref, ctl, mask, shift, search.max_shift_px)
    method = "direct: masked NCC, ECC affine, patch IC Lucas-Kanade"
    if blur:
        method += f" ({'reference' if blur > 0 else 'control'} blurred by {abs(blur):g} px to match the other)"
    if A is None or np.linalg.norm(A[:, 2] + (A[:, :2] - np.eye(2)) @ search.centre_px - shift) > 0.5 * patch:
        A = np.column_stack([np.eye(2), shift])
        method = method.replace("ECC affine", "ECC did not converge")
    flow = patch_flow(ref, ctl, mask, A, patch, noise, max_dev_px=max(3.0, 0.05 * search.max_shift_px + 0.25 * patch))
    if len(flow.uv_ref) < min_patches:
        raise StageFailure("lazma", f"GZU not visible enough to align: {len(flow.uv_ref)} patches of the GZU could be "
                                    f"aligned (< {min_patches}) of {flow.n_candidates} with structure")
    return PatchFlow(flow.uv_ref, flow.uv_ctl, flow.info, flow.n_candidates, flow.n_static, flow.init, method)
