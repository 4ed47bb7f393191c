"""The detection overlay drawn for the report.
"""

from __future__ import annotations

import cv2
import numpy as np

from .models import ImageDetection

# --------------------------------------------------------------------------- overlay


def overlay(img: np.ndarray, det: ImageDetection, max_side: int = 1024, u8: np.ndarray | None = None) -> np.ndarray:
    """Downscaled BGR uint8 overlay: accepted dots (green), the boards' markers (blue),
    rejected boards' dots (orange), arm marks (magenta). ``u8``: the image as ``img · 255``
    rounded, when the caller has it (an 8-bit file's own pixels)."""
    h, w = img.shape
    s = min(1.0, max_side / max(h, w))
    if u8 is None:
        u8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    small = cv2.resize(u8, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    out = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    sh = 4
    def P(xy: np.ndarray) -> tuple[int, int]:
        f = s * (1 << sh)
        return int(round((xy[0] + 0.5) * f - 0.5 * (1 << sh))), int(round((xy[1] + 0.5) * f - 0.5 * (1 << sh)))
    for m in det.markers:
        pts = np.array([P(c) for c in m["corners"]], np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, (255, 128, 0) if m["owner"] else (0, 0, 255), 1, cv2.LINE_AA, sh)
    for bd in det.boards.values():
        if bd.dots is None:
            continue
        col = (0, 200, 0) if bd.accepted else (0, 140, 255)
        for xy in bd.dots.xy:
            cv2.circle(out, P(xy), int(3 * (1 << sh)), col, 1, cv2.LINE_AA, sh)
    for mk in det.marks.values():
        c = P(mk.xy)
        cv2.drawMarker(out, (c[0] >> sh, c[1] >> sh), (255, 0, 255), cv2.MARKER_CROSS, 12, 1)
        cv2.putText(out, mk.name, ((c[0] >> sh) + 6, (c[1] >> sh) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 0, 255), 1)
    return out
