"""ArUco markers: detection in every dictionary the session uses, and a second look for arm marks
hidden from ArUco by a shadow edge (a brightened copy).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .models import ArmMarkModel

# --------------------------------------------------------------------------- ArUco


@dataclass(frozen=True)
class MarkerHit:
    dictionary: str
    id: int
    corners: np.ndarray    # (4, 2) px, ArUco order


def detect_aruco(img_u8: np.ndarray, dictionaries: Iterable[str]) -> list[MarkerHit]:
    """ArUco markers of the given dictionaries, corners refined with CORNER_REFINE_SUBPIX."""
    out: list[MarkerHit] = []
    for name in sorted(set(dictionaries)):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        det = cv2.aruco.ArucoDetector(d, p)
        corners, ids, _ = det.detectMarkers(img_u8)
        if ids is None:
            continue
        for c, i in zip(corners, ids.ravel()):
            out.append(MarkerHit(name, int(i), np.asarray(c, float).reshape(4, 2)))
    return out


def retry_shadowed_marks(img_u8: np.ndarray, hits: list[MarkerHit], arm_marks: Sequence[ArmMarkModel],
                         gamma: float = 0.4) -> list[MarkerHit]:
    """Arm marks ArUco missed where others of the arm were found, looked for again in a
    brightened copy (``(I/255)^gamma``).

    A shadow edge across a mark (another mark's plate in a low sun) breaks ArUco's
    thresholding of its border; lifting the shadowed part's contrast recovers it. The corners
    are refined on the original image afterwards, with their own σ. Only the missing marks
    are taken, and only when the arm is in view (some mark found).
    """
    found = {(h.dictionary, h.id) for h in hits}
    want = {(m.dictionary, m.id) for m in arm_marks}
    missing = want - found
    if not missing or not (want & found):
        return []
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
    return [h for h in detect_aruco(cv2.LUT(img_u8, lut), {d for d, _ in missing}) if (h.dictionary, h.id) in missing]


def retry_blurred_markers(img_u8: np.ndarray, hits: list[MarkerHit], expected: set[tuple[str, int]],
                          sigma_px: float = 1.5, amount: float = 1.0) -> list[MarkerHit]:
    """Markers of the manifest that ArUco missed, looked for again in a sharpened copy.

    A blurred image (a soft lens, defocus, motion; at 1024² a 1.2 px PSF already) smears a
    marker's cells below ArUco's thresholding; an unsharp mask (``I + amount·(I − G_σ * I)``,
    symmetric, so it moves no edge) brings many back. Only the expected markers that were
    missing are taken, so the copy cannot add a stray id; their corners only seed the board
    homography (the dots are snapped to the image) or are refined on the original image (arm
    marks).

    Parameters
    ----------
    img_u8 : (H, W) uint8 array
        The image as ArUco saw it.
    hits : list of MarkerHit
        What ArUco found in it.
    expected : set of (dictionary name, id)
        Every marker the manifest puts on the boards and the arm.
    sigma_px, amount : float
        The unsharp mask's Gaussian σ (px) and gain.
    """
    missing = expected - {(h.dictionary, h.id) for h in hits}
    if not missing:
        return []
    sharp = cv2.addWeighted(img_u8, 1.0 + amount, cv2.GaussianBlur(img_u8, (0, 0), sigma_px), -amount, 0)
    return [h for h in detect_aruco(sharp, {d for d, _ in missing}) if (h.dictionary, h.id) in missing]
