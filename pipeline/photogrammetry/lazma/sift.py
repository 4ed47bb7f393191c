"""The SIFT method: features matched inside the GZU region, sequential RANSAC that sets the static
background aside, Lucas–Kanade to sub-pixel with a forward–backward check (the cross-check of
the direct method).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.common.errors import StageFailure
from pipeline.common.images import to_uint8

# --------------------------------------------------------------------------- GZU region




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


