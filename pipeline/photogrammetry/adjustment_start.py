"""Starting values of the joint adjustment: each calibration image's camera pose by PnP
(OpenCV's SQPnP, refined by LM), and the rig built from them (BSK from the relative
orientation, the positions averaged over the two cameras).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.photogrammetry.adjustment import RigSolution
from pipeline.photogrammetry.geometry import Camera, Transform, bsk_from_cameras


def solution_from_poses(left: Camera, right: Camera, osk_to_left: Transform, osk_to_right: Transform,
                        positions_to_osk: dict[str, Transform]) -> RigSolution:
    """Build a solution from camera poses in OSK (BSK from the relative orientation)."""
    l2r = osk_to_right @ osk_to_left.inverse()
    l2b = bsk_from_cameras(l2r)
    b2o = osk_to_left.inverse() @ l2b.inverse()
    r2b = l2b @ l2r.inverse()
    # exact BSK form: right centre on +X (numerically already), left axis in XZ
    r2b = Transform(r2b.R, np.array([np.linalg.norm(r2b.t), 0.0, 0.0]), "right", "bsk")
    return RigSolution(left, right, l2b, r2b, b2o, dict(positions_to_osk))


def average_transforms(Ts: Sequence[Transform], weights: Sequence[float] | None = None) -> Transform:
    """Weighted mean of rigid transforms of the same frames (chordal mean rotation)."""
    w = np.ones(len(Ts)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    q = Rotation.from_matrix(np.stack([T.R for T in Ts])).mean(weights=w).as_matrix()
    t = np.sum([wk * T.t for wk, T in zip(w, Ts)], axis=0)
    return Transform(q, t, Ts[0].src, Ts[0].dst)





@dataclass(frozen=True)
class PnpPose:
    """Pose of one camera from one image alone (nominal interior orientation).

    Attributes
    ----------
    position_to_cam : Transform
        ``<position>_to_<side>``.
    rms_px : float
        Reprojection RMS with the nominal camera.
    n : int
        Points used.
    """

    image: str
    position: str
    side: str
    position_to_cam: Transform
    rms_px: float
    n: int


def pnp_pose(X: np.ndarray, xy: np.ndarray, cam: Camera, position: str, side: str, image: str) -> PnpPose:
    """Camera pose from object points (N, 3), mm, and pixels (N, 2): SQPnP, then LM refinement."""
    import cv2
    X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, 1, 3)
    uv = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(X, uv, cam.K, cam.dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise ValueError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(X, uv, cam.K, cam.dist, rvec, tvec)
    T = Transform.from_rotvec(rvec.ravel(), tvec.ravel(), position, side)
    proj = cam.project(X.reshape(-1, 3), T)
    rms = float(np.sqrt(np.mean(np.sum((proj - xy) ** 2, axis=1))))
    return PnpPose(image, position, side, T, rms, int(X.shape[0]))


def initial_solution(poses: dict[tuple[str, str], PnpPose], left: Camera, right: Camera,
                     positions: Sequence[str], reference: str) -> RigSolution:
    """Combine per-image PnP poses into starting values of the joint adjustment.

    The relative orientation is the mean over positions seen by both cameras; each
    position's pose is the mean of its left estimate and its right estimate carried
    through that relative orientation; OSK is the reference position's frame.
    """
    both = [p for p in positions if (p, "left") in poses and (p, "right") in poses]
    if not both:
        raise ValueError("no position is seen by both cameras")
    l2r = average_transforms([poses[(p, "right")].position_to_cam @ poses[(p, "left")].position_to_cam.inverse()
                              for p in both])
    p_to_left: dict[str, Transform] = {}
    for p in positions:
        est = []
        if (p, "left") in poses:
            est.append(poses[(p, "left")].position_to_cam)
        if (p, "right") in poses:
            est.append(l2r.inverse() @ poses[(p, "right")].position_to_cam)
        if est:
            p_to_left[p] = average_transforms(est)
    if reference not in p_to_left:
        raise ValueError(f"the reference position {reference!r} is not seen")
    osk_to_left = Transform(p_to_left[reference].R, p_to_left[reference].t, "osk", "left")
    pos = {p: Transform((osk_to_left.inverse() @ Transform(T.R, T.t, "osk", "left")).R,
                        (osk_to_left.inverse() @ Transform(T.R, T.t, "osk", "left")).t, p, "osk")
           for p, T in p_to_left.items()}
    pos[reference] = Transform.identity(reference, "osk")
    osk_to_right = Transform(l2r.R, l2r.t, "left", "right") @ osk_to_left
    return solution_from_poses(left, right, osk_to_left, osk_to_right, pos)


