"""Typed geometric records: rigid transforms between named frames, and cameras.

Conventions (SESSION_FORMAT.md): millimetres, OpenCV pixel and camera frames
(pixel origin at the centre of the top-left pixel; camera x right, y down, z forward),
a transform ``a_to_b`` maps ``X_b = R @ X_a + t``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pipeline.common.errors import SessionError

# --------------------------------------------------------------------------- rotations


def rotvec_to_matrix(rotvec: ArrayLike) -> np.ndarray:
    """Rotation vector (3,) (rad, axis × angle) → (3, 3) rotation matrix.

    Rodrigues' formula ``I + sin θ/θ K + (1 − cos θ)/θ² K²`` (K the cross-product matrix of the
    vector, θ its norm; ``1 − cos θ`` as ``2 sin²(θ/2)``), with the series of both factors below
    θ = 1e-4: the same matrix as scipy's ``Rotation.from_rotvec`` to ~1e-16, about 7× faster for
    one vector (the covariance propagation's numerical Jacobians call it ~1,100 times a session).
    """
    x, y, z = np.asarray(rotvec, dtype=float).reshape(3).tolist()
    xx, yy, zz = x * x, y * y, z * z
    th2 = xx + yy + zz
    if th2 < 1e-8:
        a, b = 1.0 - th2 / 6.0 + th2 * th2 / 120.0, 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, 2.0 * math.sin(th / 2.0) ** 2 / th2   # no cancellation at small θ
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array([[1.0 - b * (yy + zz), bxy - a * z, bxz + a * y],
                     [bxy + a * z, 1.0 - b * (xx + zz), byz - a * x],
                     [bxz - a * y, byz + a * x, 1.0 - b * (xx + yy)]])


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix → rotation vector (3,), rad."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (deg) of the rotation R, i.e. ``|rotvec(R)|``."""
    return float(np.degrees(np.linalg.norm(matrix_to_rotvec(R))))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a (3, 3) matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rot_z_deg(angle_deg: float) -> np.ndarray:
    """(3, 3) rotation about +Z by ``angle_deg`` (counter-clockwise seen from +Z)."""
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- transforms


@dataclass(frozen=True)
class Transform:
    """Rigid transform from frame ``src`` to frame ``dst``: ``X_dst = R @ X_src + t``.

    Attributes
    ----------
    R : (3, 3) array
        Rotation.
    t : (3,) array
        Translation, mm, in ``dst``.
    src, dst : str
        Frame names (``left``, ``right``, ``bsk``, ``osk``, ``oskm``, ``pskm``, positions).
    """

    R: np.ndarray
    t: np.ndarray
    src: str
    dst: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=float).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=float).reshape(3))

    @property
    def name(self) -> str:
        """The key under which the transform is stored, ``src_to_dst``."""
        return f"{self.src}_to_{self.dst}"

    @classmethod
    def identity(cls, src: str, dst: str) -> Transform:
        return cls(np.eye(3), np.zeros(3), src, dst)

    @classmethod
    def from_rotvec(cls, rotvec: ArrayLike, t: ArrayLike, src: str, dst: str) -> Transform:
        return cls(rotvec_to_matrix(rotvec), np.asarray(t, float), src, dst)

    def __matmul__(self, other: Transform) -> Transform:
        """Compose: ``(b_to_c @ a_to_b) = a_to_c``; frames must chain."""
        if not isinstance(other, Transform):
            return NotImplemented
        if other.dst != self.src:
            raise ValueError(f"cannot compose {self.name} @ {other.name}: {other.dst} != {self.src}")
        return Transform(self.R @ other.R, self.R @ other.t + self.t, other.src, self.dst)

    def inverse(self) -> Transform:
        """``dst_to_src``."""
        return Transform(self.R.T, -self.R.T @ self.t, self.dst, self.src)

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Map points (..., 3) in ``src`` to ``dst`` (mm)."""
        X = np.asarray(X, dtype=float)
        return X @ self.R.T + self.t

    def rotvec(self) -> np.ndarray:
        return matrix_to_rotvec(self.R)

    def to_json(self) -> dict[str, Any]:
        """``{"R": 3x3 row-major list, "t": [x, y, z]}``."""
        return {"R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any], src: str, dst: str, where: str = "") -> Transform:
        """Read ``{"R", "t"}``; R must be a rotation (orthonormalised to 1e-6)."""
        try:
            R = np.asarray(d["R"], dtype=float).reshape(3, 3)
            t = np.asarray(d["t"], dtype=float).reshape(3)
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(where or f"{src}_to_{dst}", f"not a transform {{R: 3x3, t: [3]}} ({exc})") from None
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise SessionError(where or f"{src}_to_{dst}", "transform has NaN or infinite values")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise SessionError(where or f"{src}_to_{dst}", "R is not a rotation matrix (tolerance 1e-6)")
        return cls(project_to_so3(R), t, src, dst)

    def center_in_dst(self) -> np.ndarray:
        """Origin of ``src`` expressed in ``dst`` (= t)."""
        return self.t.copy()

    def src_origin_from_dst(self) -> np.ndarray:
        """Origin of ``dst`` expressed in ``src`` (camera centre when ``src`` is a world frame)."""
        return -self.R.T @ self.t


def transform_error(est: Transform, true: Transform) -> tuple[float, float]:
    """(rotation error in deg, translation error in mm) between two transforms of the same frames."""
    dR = est.R @ true.R.T
    return rotation_angle_deg(dR), float(np.linalg.norm(est.t - true.t))


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class Camera:
    """OpenCV pinhole camera with Brown distortion ``k1, k2, p1, p2, k3``.

    Attributes
    ----------
    width, height : int
        Image size, px.
    fx, fy, cx, cy : float
        Interior orientation, px (principal point in the OpenCV pixel convention).
    dist : (5,) array
        ``k1, k2, p1, p2, k3``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        d = np.zeros(5)
        src = np.asarray(self.dist, dtype=float).ravel()
        d[: min(5, src.size)] = src[:5]
        object.__setattr__(self, "dist", d)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (int(self.width), int(self.height))

    def with_params(self, **kw: Any) -> Camera:
        vals: dict[str, Any] = dict(width=self.width, height=self.height, fx=self.fx, fy=self.fy,
                                    cx=self.cx, cy=self.cy, dist=self.dist)
        vals.update(kw)
        return Camera(**vals)

    def to_json(self) -> dict[str, Any]:
        return {"width": int(self.width), "height": int(self.height), "fx": float(self.fx),
                "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "dist": [float(v) for v in self.dist]}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Camera:
        return cls(int(d.get("width", 0)), int(d.get("height", 0)), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]), np.asarray(d.get("dist", [0] * 5), float))

    # -- projection ------------------------------------------------------------------

    def distort_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Apply Brown distortion to normalized coordinates (N, 2) → (N, 2)."""
        xd, yd = self._distort(xn[..., 0], xn[..., 1])
        return np.stack([xd, yd], axis=-1)

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Brown model on coordinate arrays: ``x·radial + 2·p1·x·y + p2·(r² + 2x²)`` and its
        ``y`` twin, each product rounded as that expression's left-to-right order rounds it (so
        the same doubles), with the shared terms computed once (``2·x·x`` is ``2·(x·x)``
        exactly: a product by 2 is exact)."""
        k1, k2, p1, p2, k3 = self.dist
        xx = x * x
        yy = y * y
        r2 = xx + yy
        radial = _radial(r2, k1, k2, k3)
        xd = x * radial
        xd += (2 * p1 * x) * y
        t = xx * 2
        t += r2
        t *= p2
        xd += t
        yd = y * radial
        t = yy * 2
        t += r2
        t *= p1
        yd += t
        yd += (2 * p2 * x) * y
        return xd, yd

    def project_cam(self, Xc: np.ndarray) -> np.ndarray:
        """Project points in this camera's frame (N, 3), mm → pixels (N, 2)."""
        Xc = np.asarray(Xc, dtype=float)
        xn = Xc[..., :2] / Xc[..., 2:3]
        xd = self.distort_normalized(xn)
        return np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], axis=-1)

    def project(self, X: np.ndarray, world_to_cam: Transform) -> np.ndarray:
        """Project world points (N, 3) through ``world_to_cam`` → pixels (N, 2)."""
        return self.project_cam(world_to_cam.apply(X))

    def normalized_to_pixels(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (..., 2) → distorted pixels (..., 2)."""
        xn = np.asarray(xn, float)
        xd, yd = self._distort(xn[..., 0], xn[..., 1])
        out = np.empty(xd.shape + (2,))
        np.multiply(xd, self.fx, out=out[..., 0])
        out[..., 0] += self.cx
        np.multiply(yd, self.fy, out=out[..., 1])
        out[..., 1] += self.cy
        return out

    def undistort_normalized(self, uv: np.ndarray, max_steps: int = 12, start: np.ndarray | None = None) -> np.ndarray:
        """Distorted pixels (..., 2) → undistorted normalized coordinates (..., 2); NaN passes.

        The one inverse of the Brown model in the project: Newton iteration with its analytic
        2×2 Jacobian, vectorized, started from the distorted coordinates; it converges to
        < 1e-12 in a few steps for any realistic lens (stops early once every step is below 1e-14).

        Parameters
        ----------
        uv : (..., 2) array, px
            Pixel coordinates (OpenCV convention).
        max_steps : int
            Newton steps at most.
        start : (..., 2) array, optional
            Where the iteration starts instead (the same pixels undistorted by a nearly equal
            camera: the same fixed point in fewer steps; the placement map's perturbed cameras).

        Returns
        -------
        (..., 2) array
            Undistorted normalized coordinates (x/z, y/z in this camera's frame).
        """
        px = np.asarray(uv, float)
        xd = (px[..., 0] - self.cx) / self.fx
        yd = (px[..., 1] - self.cy) / self.fy
        if not np.any(self.dist):
            return np.stack([xd, yd], -1)
        k1, k2, p1, p2, k3 = self.dist
        if xd.size <= _FEW_POINTS and start is None:
            few = _undistort_few(xd.ravel().tolist(), yd.ravel().tolist(),
                                 tuple(float(v) for v in self.dist), max_steps)
            if few is not None:
                return np.stack([np.reshape(few[0], xd.shape), np.reshape(few[1], yd.shape)], -1)
        if start is None:
            x, y = xd.copy(), yd.copy()
        else:
            x, y = np.array(start[..., 0], float), np.array(start[..., 1], float)
        # the expressions of _undistort_few, each product rounded as there (left to right), the
        # shared terms once and in place: the same doubles (2·x·x is 2·(x·x) exactly)
        tp1, tp2, sp1, sp2, tk2, hk3 = 2 * p1, 2 * p2, 6 * p1, 6 * p2, 2 * k2, 3 * k3
        for _ in range(max_steps):
            xx2 = x * x
            yy2 = y * y
            r2 = xx2 + yy2
            xx2 *= 2
            yy2 *= 2
            rad = _radial(r2, k1, k2, k3)
            drad = hk3 * r2
            drad += tk2
            drad *= r2
            drad += k1
            tp1x = tp1 * x
            tp2x = tp2 * x
            fx_ = x * rad
            fx_ += tp1x * y
            t = r2 + xx2
            t *= p2
            fx_ += t
            fx_ -= xd
            fy_ = y * rad
            t = r2 + yy2
            t *= p1
            fy_ += t
            fy_ += tp2x * y
            fy_ -= yd
            a = xx2 * drad
            a += rad
            a += tp1 * y
            a += sp2 * x
            b = x * y
            b *= 2
            b *= drad
            b += tp1x
            b += tp2 * y
            e = yy2 * drad
            e += rad
            e += sp1 * y
            e += tp2x
            det = a * e
            det -= b * b
            dx = e * fx_
            dx -= b * fy_
            dx /= det
            b *= -1
            b *= fx_
            a *= fy_
            b += a
            dy = b
            dy /= det
            x = x - dx
            y = y - dy
            np.abs(dx, out=dx)
            np.abs(dy, out=dy)
            dx += dy
            if np.nanmax(dx, initial=0.0) < 1e-14:
                break
        return np.stack([x, y], -1)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) → unit ray directions (N, 3) in this camera's frame."""
        xn = self.undistort_normalized(np.asarray(uv, float).reshape(-1, 2))
        d = np.concatenate([xn, np.ones((xn.shape[0], 1))], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


_FEW_POINTS = 8
"""Up to this many points the undistortion iterates on Python floats (:func:`_undistort_few`):
numpy's per-call cost dominates for the one or two points of a pick or a numerical Jacobian."""


def _radial(r2: np.ndarray, k1: float, k2: float, k3: float) -> np.ndarray:
    """The Brown model's radial factor ``1 + k1·r² + k2·r⁴ + k3·r⁶`` as ``((k3·r² + k2)·r² + k1)·r² + 1``,
    each step rounded in that order, in place on one new array (the doubles of the plain expression
    in :func:`_undistort_few`)."""
    rad = r2 * k3
    rad += k2
    rad *= r2
    rad += k1
    rad *= r2
    rad += 1
    return rad


def _undistort_few(xd: list[float], yd: list[float], dist: tuple[float, ...],
                   max_steps: int) -> tuple[list[float], list[float]] | None:
    """:meth:`Camera.undistort_normalized`'s Newton iteration for a few points on Python floats:
    the same operations in the same order, so the same numbers (IEEE doubles both ways), and
    the same stopping rule (every point's step below 1e-14, NaN ignored). None when a Jacobian
    is singular (the array version then gives numpy's inf/NaN)."""
    k1, k2, p1, p2, k3 = dist
    x, y = list(xd), list(yd)
    for _ in range(max_steps):
        worst = 0.0
        for i in range(len(x)):
            xi, yi = x[i], y[i]
            r2 = xi * xi + yi * yi
            rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            fx_ = xi * rad + 2 * p1 * xi * yi + p2 * (r2 + 2 * xi * xi) - xd[i]
            fy_ = yi * rad + p1 * (r2 + 2 * yi * yi) + 2 * p2 * xi * yi - yd[i]
            a = rad + 2 * xi * xi * drad + 2 * p1 * yi + 6 * p2 * xi
            b = 2 * xi * yi * drad + 2 * p1 * xi + 2 * p2 * yi
            e = rad + 2 * yi * yi * drad + 6 * p1 * yi + 2 * p2 * xi
            det = a * e - b * b
            if det == 0.0:
                return None
            dx = (e * fx_ - b * fy_) / det
            dy = (-b * fx_ + a * fy_) / det
            x[i], y[i] = xi - dx, yi - dy
            step = abs(dx) + abs(dy)
            if step > worst:          # NaN compares false: ignored, as by nanmax
                worst = step
        if worst < 1e-14:
            break
    return x, y


# --------------------------------------------------------------------------- triangulation


def triangulate_rays(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint triangulation of ray pairs.

    Parameters
    ----------
    c1, c2 : (3,) or (N, 3) arrays
        Ray origins (camera centres), mm, common frame.
    d1, d2 : (N, 3) arrays
        Ray directions (unit), same frame.

    Returns
    -------
    X : (N, 3) array
        Midpoints of the closest approach, mm.
    gap : (N,) array
        Distance between the rays at closest approach, mm.
    """
    d1 = np.atleast_2d(d1)
    d2 = np.atleast_2d(d2)
    w0 = np.broadcast_to(c1, d1.shape) - np.broadcast_to(c2, d2.shape)
    a = np.sum(d1 * d1, 1)
    b = np.sum(d1 * d2, 1)
    c = np.sum(d2 * d2, 1)
    d = np.sum(d1 * w0, 1)
    e = np.sum(d2 * w0, 1)
    den = a * c - b * b
    s = (b * e - c * d) / den
    u = (a * e - b * d) / den
    p1 = c1 + s[:, None] * d1
    p2 = c2 + u[:, None] * d2
    return 0.5 * (p1 + p2), np.linalg.norm(p1 - p2, axis=1)


def triangulate_pixels(uv_left: np.ndarray, uv_right: np.ndarray, cam_left: Camera, cam_right: Camera,
                       world_to_left: Transform, world_to_right: Transform) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate pixel pairs (N, 2) + (N, 2) into world points (N, 3), mm, with ray gaps (N,), mm.

    The world frame is ``world_to_left.src`` (must equal ``world_to_right.src``)."""
    if world_to_left.src != world_to_right.src:
        raise ValueError("left and right transforms must start from the same frame")
    dl = cam_left.rays(uv_left) @ world_to_left.R     # camera → world: R^T d
    dr = cam_right.rays(uv_right) @ world_to_right.R
    cl = world_to_left.src_origin_from_dst()
    cr = world_to_right.src_origin_from_dst()
    return triangulate_rays(cl, dl, cr, dr)


def bsk_from_cameras(left_to_right: Transform, optical_axis_left: np.ndarray | None = None) -> Transform:
    """The basis frame BSK from the relative orientation: ``left_to_bsk``.

    BSK: origin at the left camera centre, X along the baseline towards the right camera
    centre, Y = normalize(z_left × X), Z = X × Y (SESSION_FORMAT.md, Frames).
    """
    c_right_in_left = left_to_right.src_origin_from_dst()   # right centre in left frame
    X = c_right_in_left / np.linalg.norm(c_right_in_left)
    zl = np.array([0.0, 0.0, 1.0]) if optical_axis_left is None else optical_axis_left
    Y = np.cross(zl, X)
    Y /= np.linalg.norm(Y)
    Z = np.cross(X, Y)
    R = np.stack([X, Y, Z])          # rows: BSK axes in left coordinates → X_bsk = R X_left
    return Transform(R, np.zeros(3), "left", "bsk")
