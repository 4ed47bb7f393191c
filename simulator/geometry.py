"""Rigid transforms, rotations and the OpenCV camera model with Brown distortion.

All lengths are millimetres, angles degrees at the interfaces (radians inside
helpers whose names say so). A transform ``A_to_B`` maps points of frame A into
frame B: ``X_B = R @ X_A + t``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Rigid",
    "rot_x",
    "rot_y",
    "rot_z",
    "rot_axis_angle",
    "Camera",
]


def _num(v: float) -> float:
    """A float for JSON/YAML output, rounded to 1e-12 (drops 1e-17 round-off noise)."""
    return round(float(v), 12) + 0.0


def rot_x(deg: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +X by ``deg`` degrees (right-handed)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +Y by ``deg`` degrees (right-handed)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(deg: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +Z by ``deg`` degrees (right-handed)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_axis_angle(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rodrigues rotation (3, 3) about unit-normalised ``axis`` (3,) by ``deg``."""
    k = np.asarray(axis, float)
    n = np.linalg.norm(k)
    if n == 0 or deg == 0:
        return np.eye(3)
    k = k / n
    a = np.radians(deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


@dataclass(frozen=True)
class Rigid:
    """Rigid transform ``src_to_dst``: ``X_dst = R @ X_src + t`` (mm).

    Parameters
    ----------
    R : (3, 3) array
        Rotation matrix.
    t : (3,) array
        Translation, mm, expressed in ``dst``.
    src, dst : str
        Frame names; composition checks that they chain.
    """

    R: np.ndarray
    t: np.ndarray
    src: str = "?"
    dst: str = "?"

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, float).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, float).reshape(3))

    @staticmethod
    def identity(src: str = "?", dst: str = "?") -> Rigid:
        """The identity transform between two frame names."""
        return Rigid(np.eye(3), np.zeros(3), src, dst)

    def __matmul__(self, other: Rigid) -> Rigid:
        """Compose ``self ∘ other``: ``other.src -> other.dst == self.src -> self.dst``."""
        if "?" not in (self.src, other.dst) and self.src != other.dst:
            raise ValueError(f"cannot compose {self.src}_to_{self.dst} @ {other.src}_to_{other.dst}")
        return Rigid(self.R @ other.R, self.R @ other.t + self.t, other.src, self.dst)

    def inv(self) -> Rigid:
        """The inverse transform ``dst_to_src``."""
        return Rigid(self.R.T, -self.R.T @ self.t, self.dst, self.src)

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Map points (..., 3) from ``src`` to ``dst``."""
        X = np.asarray(X, float)
        return X @ self.R.T + self.t

    def apply_dir(self, D: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (..., 3) from ``src`` to ``dst``."""
        return np.asarray(D, float) @ self.R.T

    def to_json(self) -> dict:
        """``{"R": 3x3 row-major list, "t": [x, y, z]}`` as in the session spec."""
        return {"R": [[_num(v) for v in row] for row in self.R], "t": [_num(v) for v in self.t]}

    def named(self, src: str, dst: str) -> Rigid:
        """Same transform with new frame names."""
        return Rigid(self.R, self.t, src, dst)


def _distort_normalized(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply Brown distortion (k1, k2, p1, p2, k3) to normalised coordinates."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _distort_jacobian(x: np.ndarray, y: np.ndarray, d: np.ndarray):
    """Jacobian entries (dxd/dx, dxd/dy, dyd/dx, dyd/dy) of the distortion map."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    a = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    c = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    e = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    return a, b, c, e


@dataclass(frozen=True)
class Camera:
    """OpenCV pinhole camera with Brown distortion.

    Parameters
    ----------
    width, height : int
        Image size, px.
    fx, fy, cx, cy : float
        Focal lengths and principal point, px (origin at the centre of the
        top-left pixel).
    dist : (5,) array
        ``k1, k2, p1, p2, k3`` (OpenCV order).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        object.__setattr__(self, "dist", np.asarray(self.dist, float).reshape(5))

    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_json(self) -> dict:
        """Spec form: ``width, height, fx, fy, cx, cy, dist``."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "fx": _num(self.fx),
            "fy": _num(self.fy),
            "cx": _num(self.cx),
            "cy": _num(self.cy),
            "dist": [_num(v) for v in self.dist],
        }

    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted coordinates (N,) -> distorted pixel coordinates (N,), px."""
        xd, yd = _distort_normalized(np.asarray(xn, float), np.asarray(yn, float), self.dist)
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def undistort(
        self, u: np.ndarray, v: np.ndarray, iters: int = 30, tol_px: float = 1e-6
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Invert the distortion: pixel coordinates -> normalised undistorted coordinates.

        Newton iteration on the 2x2 distortion Jacobian, vectorised, started
        from the distorted normalised coordinates.

        Parameters
        ----------
        u, v : (...) arrays
            Distorted pixel coordinates, px.
        iters : int
            Maximum number of Newton steps.
        tol_px : float
            Convergence bound on the pixel residual.

        Returns
        -------
        xn, yn : (...) arrays
            Normalised coordinates (x/z, y/z) in the camera frame.
        ok : (...) bool array
            True where the inverse converged (residual < 1e-4 px, no fold-over).
        """
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x = xd.copy()
        y = yd.copy()
        if not np.any(self.dist):
            return x, y, np.ones(x.shape, bool)
        tol = tol_px / max(self.fx, self.fy)
        for _ in range(iters):
            fx_, fy_ = _distort_normalized(x, y, self.dist)
            rx = fx_ - xd
            ry = fy_ - yd
            if np.max(np.abs(rx)) < tol and np.max(np.abs(ry)) < tol:
                break
            a, b, c, e = _distort_jacobian(x, y, self.dist)
            det = a * e - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            dx = (e * rx - b * ry) / det
            dy = (-c * rx + a * ry) / det
            # damp huge steps (far outside the valid region)
            step = np.maximum(1.0, np.hypot(dx, dy) / 0.2)
            x -= dx / step
            y -= dy / step
        fx_, fy_ = _distort_normalized(x, y, self.dist)
        res = np.hypot((fx_ - xd) * self.fx, (fy_ - yd) * self.fy)
        a, b, c, e = _distort_jacobian(x, y, self.dist)
        ok = (res < 1e-4) & (a * e - b * c > 0.05)
        return x, y, ok

    def project_cam(self, Xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points (N, 3), mm, to distorted pixels (N, 2), px.

        Returns
        -------
        uv : (N, 2) array, px
        in_front : (N,) bool array, z > 0
        """
        Xc = np.atleast_2d(np.asarray(Xc, float))
        z = Xc[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        u, v = self.distort(Xc[:, 0] / zs, Xc[:, 1] / zs)
        return np.stack([u, v], 1), z > 1e-9

    def inside(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel coordinates (N, 2) lie inside the image (pixel-centre convention)."""
        uv = np.atleast_2d(uv)
        return (
            (uv[:, 0] >= -0.5 + margin)
            & (uv[:, 0] <= self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin)
            & (uv[:, 1] <= self.height - 0.5 - margin)
        )
