"""Plane homographies (board mm → undistorted normalized coordinates) and their Jacobians.
"""

from __future__ import annotations

import cv2
import numpy as np

# --------------------------------------------------------------------------- homographies


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography (3, 3) mapping src (N, 2) → dst (N, 2) (normalized DLT +
    OpenCV's LM refinement); None when degenerate."""
    if len(src) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H / H[2, 2]


def apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a homography to points (..., 2)."""
    p = np.asarray(p, float)
    q = p @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def apply_h_batch(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-item homographies (D, 3, 3) applied to points (D, ..., 2)."""
    sh = p.shape
    pp = p.reshape(sh[0], -1, 2)
    u, v = pp[..., 0], pp[..., 1]
    h = H[:, :, :, None]
    w = h[:, 2, 0] * u + h[:, 2, 1] * v + h[:, 2, 2]
    x = (h[:, 0, 0] * u + h[:, 0, 1] * v + h[:, 0, 2]) / w
    y = (h[:, 1, 0] * u + h[:, 1, 1] * v + h[:, 1, 2]) / w
    return np.stack([x, y], -1).reshape(sh)


def h_jacobian(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d apply_h / d p at points (N, 2) → (N, 2, 2)."""
    p = np.asarray(p, float).reshape(-1, 2)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    J = (H[None, :2, :2] * w[:, None, None] - q[:, :2, None] * H[None, 2:3, :2]) / (w ** 2)[:, None, None]
    return J




def h_jacobian_batch(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-item homographies (D, 3, 3) differentiated at one point each (D, 2) → (D, 2, 2)
    (:func:`h_jacobian` of item d at point d, for all d at once)."""
    H = np.asarray(H, float)
    p = np.asarray(p, float).reshape(-1, 2)
    if len(p) == 0:
        return np.zeros((0, 2, 2))
    q = H[:, :, 0] * p[:, :1] + H[:, :, 1] * p[:, 1:2] + H[:, :, 2]                 # (D, 3)
    w = q[:, 2]
    J = (H[:, :2, :2] * w[:, None, None] - q[:, :2, None] * H[:, 2:3, :2]) / (w ** 2)[:, None, None]
    return J
