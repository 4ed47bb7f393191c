"""The GZU's motion in the horizontal OSKM plane of its top face: points back-projected to the
top-face height, the 2-D rigid motion between them, the offset from the window centre and
the final command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.photogrammetry.kinematics import (
    Command,
    apply_radial_error,
    command_to_oskm,
    invert_radial_error,
    oskm_to_command,
)
from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- GZU region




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


