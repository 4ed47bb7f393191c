"""Where the GZU is in the left images: the changed region around the design pose's prediction.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.photogrammetry.kinematics import (
    Command,
    apply_radial_error,
    design_pskm_to_oskm,
)
from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- GZU region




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


