"""The detection overlay drawn for the report, and its file (JPEG).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.common.errors import OutputError
from pipeline.common.io import atomic_write_bytes

from .models import ImageDetection

OVERLAY_JPEG = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
"""How an overlay is encoded: JPEG at quality 90 without chroma subsampling (the 1-px coloured
circles stay sharp). Measured on a 1024² bench_small overlay, one thread: 0.006 s CPU and
0.32 MB, against 0.038 s and 1.8 MB as PNG (OpenCV's default level); decoded, no pixel is more
than 48 DN off the PNG (RMS 2.6 DN). The report shows the overlays as JPEG thumbnails anyway."""


def overlay_name(rel: str) -> str:
    """The overlay's path under ``overlays/marks/`` for the image ``rel``: its ``.png`` replaced
    by ``.jpg`` (another suffix is kept, ``.jpg`` appended)."""
    return (rel[:-4] if rel.lower().endswith(".png") else rel) + ".jpg"


def write_overlay(path: Path, img: np.ndarray) -> None:
    """An overlay (BGR uint8) as JPEG (:data:`OVERLAY_JPEG`), written whole or not at all.

    Raises
    ------
    OutputError
        OpenCV cannot encode the array, or the write failed (the OS's words).
    """
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), OVERLAY_JPEG)
    if not ok:
        raise OutputError(str(path), f"OpenCV cannot encode a JPEG of a {img.dtype} array of shape {img.shape}")
    atomic_write_bytes(Path(path), buf.tobytes())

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
