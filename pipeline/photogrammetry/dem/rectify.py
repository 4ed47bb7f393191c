"""Rectification of the survey pair with the adjusted orientation: both cameras turned to a
common orientation whose X axis is the baseline, one focal length, one principal point
(split from :mod:`pipeline.photogrammetry.dem.dense`, which matches the rectified pair).

Conventions: pixels in the OpenCV convention (origin at the centre of the top-left pixel); the
rectified left frame ``rect`` has the left camera centre as origin, X along the baseline, and
``X_rect = R_left @ X_left``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera, Transform


@dataclass(frozen=True)
class Rectification:
    """A rectified stereo geometry.

    Attributes
    ----------
    size : (int, int)
        Rectified image (width, height), px.
    f_px : float
        Focal length of both rectified cameras, px.
    cx, cy : float
        Principal point of both rectified cameras, px.
    baseline_mm : float
        Distance between the camera centres, mm.
    R_left, R_right : (3, 3) arrays
        Rotations camera frame → rectified frame (``X_rect = R @ X_cam``).
    maps_left, maps_right : tuple of two (H, W) float32 arrays
        ``cv2.remap`` maps: rectified pixel → original (distorted) pixel.
    """

    size: tuple[int, int]
    f_px: float
    cx: float
    cy: float
    baseline_mm: float
    R_left: np.ndarray
    R_right: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]

    @property
    def fb(self) -> float:
        """``f · B`` (px · mm): depth ``Z = fb / d``."""
        return self.f_px * self.baseline_mm

    @property
    def rect_to_left(self) -> Transform:
        """Rectified left frame → left camera frame."""
        return Transform(self.R_left.T, np.zeros(3), "rect", "left")

    def rows(self, r0: int, r1: int) -> Rectification:
        """The same geometry for the rows ``r0 … r1 − 1`` of the rectified images (a crop: the
        principal point moves up by ``r0``; the maps are views of those rows)."""
        w, h = self.size
        r0, r1 = max(0, int(r0)), min(h, int(r1))

        def crop(m: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
            return (m[0][r0:r1], m[1][r0:r1]) if m[0].size else m

        return Rectification((w, r1 - r0), self.f_px, self.cx, self.cy - r0, self.baseline_mm, self.R_left,
                             self.R_right, crop(self.maps_left), crop(self.maps_right))

    def window(self, r0: int, r1: int, c0: int, c1: int) -> Rectification:
        """The same geometry for the rows ``r0 … r1 − 1`` and the columns ``c0 … c1 − 1`` of the
        rectified images (a crop: the principal point moves by ``(−c0, −r0)``; the maps are views of
        that window). Only left-image quantities are meaningful on the cropped right map: a
        column of the left crop matches a right column outside it."""
        w, h = self.size
        r0, r1 = max(0, int(r0)), min(h, int(r1))
        c0, c1 = max(0, int(c0)), min(w, int(c1))

        def crop(m: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
            return (m[0][r0:r1, c0:c1], m[1][r0:r1, c0:c1]) if m[0].size else m

        return Rectification((c1 - c0, r1 - r0), self.f_px, self.cx - c0, self.cy - r0, self.baseline_mm,
                             self.R_left, self.R_right, crop(self.maps_left), crop(self.maps_right))

    def scaled(self, factor: int) -> Rectification:
        """The same geometry for images downsampled by an integer ``factor`` (maps dropped)."""
        w, h = self.size
        empty = (np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32))
        return Rectification(((w + factor - 1) // factor, (h + factor - 1) // factor), self.f_px / factor,
                             (self.cx + 0.5) / factor - 0.5, (self.cy + 0.5) / factor - 0.5,
                             self.baseline_mm, self.R_left, self.R_right, empty, empty)


def _boundary_pixels(cam: Camera, n: int = 64) -> np.ndarray:
    """(4n, 2) pixels along the image border (pixel-centre convention)."""
    w, h = cam.width, cam.height
    s = np.linspace(0.0, 1.0, n)
    xs, ys = s * (w - 1), s * (h - 1)
    return np.concatenate([np.stack([xs, np.zeros(n)], 1), np.stack([xs, np.full(n, h - 1.0)], 1),
                           np.stack([np.zeros(n), ys], 1), np.stack([np.full(n, w - 1.0), ys], 1)])


def _rectified_normalized(cam: Camera, R: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Original pixels (N, 2) → normalized coordinates (N, 2) in the rectified frame
    (``cv2.undistortPoints`` iterated to convergence)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, cam.K, cam.dist, R=R, criteria=crit).reshape(-1, 2)


def rectify_points(rect: Rectification, cam: Camera, side: str, uv: np.ndarray) -> np.ndarray:
    """Original pixels (N, 2) of camera ``side`` → rectified pixels (N, 2)."""
    R = rect.R_left if side == "left" else rect.R_right
    n = _rectified_normalized(cam, R, uv)
    return np.stack([rect.f_px * n[:, 0] + rect.cx, rect.f_px * n[:, 1] + rect.cy], 1)


def stereo_rectify(cam_left: Camera, cam_right: Camera, left_to_right: Transform,
                   max_growth: float = 1.3, maps: bool = True) -> Rectification:
    """Rectify a stereo pair (Bouguet's rotations, our own common intrinsics).

    The rotations come from ``cv2.stereoRectify``; the focal length is the mean of the
    original ones (no loss of resolution at the centre), the image spans the union of the
    two cameras' rectified extents, at most ``max_growth`` times the original size
    (centred cut).

    Parameters
    ----------
    cam_left, cam_right : Camera
        Adjusted interior orientation.
    left_to_right : Transform
        Relative orientation (``X_right = R X_left + t``, mm).
    max_growth : float
        Bound on the rectified size relative to the original.
    maps : bool
        Compute the ``cv2.remap`` maps (False: empty maps, the geometry alone, what
        :func:`rectify_points` needs; :func:`with_maps` adds them later, the same arrays).

    Returns
    -------
    Rectification
    """
    size = cam_left.size
    R1, R2, _, _, _, _, _ = cv2.stereoRectify(cam_left.K, cam_left.dist, cam_right.K, cam_right.dist, size,
                                              left_to_right.R, left_to_right.t.reshape(3, 1),
                                              flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    f = float(np.mean([cam_left.fx, cam_left.fy, cam_right.fx, cam_right.fy]))
    nl = _rectified_normalized(cam_left, R1, _boundary_pixels(cam_left))
    nr = _rectified_normalized(cam_right, R2, _boundary_pixels(cam_right))
    # the union of both cameras' extents (black corners cost little; the coverage masks
    # keep them out of the matching)
    both = np.concatenate([nl, nr])
    x0, x1 = both[:, 0].min(), both[:, 0].max()
    y0, y1 = both[:, 1].min(), both[:, 1].max()
    width = max(cam_left.width, cam_right.width)
    height = max(cam_left.height, cam_right.height)
    w = int(min(np.ceil(f * (x1 - x0)) + 1, max_growth * width))
    h = int(min(np.ceil(f * (y1 - y0)) + 1, max_growth * height))
    cx = -f * x0 - max(0.0, (np.ceil(f * (x1 - x0)) + 1 - w) / 2)
    cy = -f * y0 - max(0.0, (np.ceil(f * (y1 - y0)) + 1 - h) / 2)
    empty = (np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32))
    rect = Rectification((w, h), f, float(cx), float(cy), float(np.linalg.norm(left_to_right.t)),
                         np.asarray(R1), np.asarray(R2), empty, empty)
    return with_maps(rect, cam_left, cam_right) if maps else rect


def with_maps(rect: Rectification, cam_left: Camera, cam_right: Camera) -> Rectification:
    """``rect`` (of :func:`stereo_rectify`, full size) with its ``cv2.remap`` maps for the two cameras."""
    w, h = rect.size
    P = np.array([[rect.f_px, 0, rect.cx], [0, rect.f_px, rect.cy], [0, 0, 1.0]])
    ml = cv2.initUndistortRectifyMap(cam_left.K, cam_left.dist, rect.R_left, P, (w, h), cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(cam_right.K, cam_right.dist, rect.R_right, P, (w, h), cv2.CV_32FC1)
    return dataclasses.replace(rect, maps_left=ml, maps_right=mr)


def rectify_image(img: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Resample an image (H0, W0) onto the rectified grid (H, W) (bilinear; outside → 0)."""
    return cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def rectified_coverage(maps: tuple[np.ndarray, np.ndarray], cam: Camera) -> np.ndarray:
    """(H, W) bool: rectified pixels that fall inside the original image."""
    mx, my = maps
    return (mx >= 0) & (mx <= cam.width - 1) & (my >= 0) & (my <= cam.height - 1)
