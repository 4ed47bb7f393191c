"""LAZMA-LR alignment: the GZU's offset from the window centre from two left images.

The reference image shows the GZU over the window centre (taken on the ground bench), the
control image the GZU at the control command. The window and the spacecraft do not move
between them, the GZU does: its textured top face is matched between the two images
inside the GZU region (SIFT + sequential RANSAC that sets the static background aside,
then Lucas–Kanade to sub-pixel with a forward–backward check), the matched points are
back-projected with the oriented left camera onto the horizontal OSKM plane at the top
face's height, and a 2-D rigid motion (rotation about the vertical by the azimuth change,
plus a translation) fitted between them carries the GZU centre from the control pose back
to the reference pose. The final command moves the GZU by minus that offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.common.errors import StageFailure
from pipeline.common.images import to_uint8
from pipeline.photogrammetry.kinematics import (Command, apply_radial_error, command_to_oskm, design_pskm_to_oskm, invert_radial_error,
                                 oskm_to_command)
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
    sift = cv2.SIFT_create(nfeatures=n, contrastThreshold=0.01)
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
    kr, dr = _sift(r8, _box_mask(ref.shape, roi), 4000)
    kc, dc = _sift(c8, _box_mask(ctl.shape, grown), 6000)
    if dr is None or dc is None or len(kr) < min_inliers or len(kc) < min_inliers:
        raise StageFailure("lazma", f"GZU not found: too few features in the GZU region {list(roi)} "
                                    f"({0 if dr is None else len(kr)} in the reference image)")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dr, dc, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pr = np.float64([kr[m.queryIdx].pt for m in good]).reshape(-1, 2)
    pc = np.float64([kc[m.trainIdx].pt for m in good]).reshape(-1, 2)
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
