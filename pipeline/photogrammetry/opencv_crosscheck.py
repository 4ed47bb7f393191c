"""The OpenCV cross-check of the orientation: ``cv2.stereoCalibrate`` on the same dots, so that
the report can show how far the joint adjustment is from OpenCV's own solution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.photogrammetry.adjustment import Observations
from pipeline.photogrammetry.geometry import Camera, Transform


@dataclass(frozen=True)
class OpenCvStereo:
    """cv2.stereoCalibrate's solution on the same detections."""

    left: Camera
    right: Camera
    left_to_right: Transform
    osk_to_left: Transform | None
    rms_px: float
    n_points: int


def opencv_stereo_calibrate(obs: Observations, positions: Sequence[str], reference: str, left: Camera,
                            right: Camera, fit_k3: bool) -> OpenCvStereo:
    """Calibrate each camera (calibrateCamera, intrinsic guess = nominal), then
    stereoCalibrate jointly (intrinsic guess), on the points seen by both cameras per
    position; object points in each position's frame."""
    import cv2
    obj, il, ir, views = [], [], [], []
    for pi, p in enumerate(positions):
        ml = (obs.position == pi) & (obs.side == 0)
        mr = (obs.position == pi) & (obs.side == 1)
        lab_l = {obs.label[k]: k for k in np.flatnonzero(ml)}
        lab_r = {obs.label[k]: k for k in np.flatnonzero(mr)}
        common = sorted(set(lab_l) & set(lab_r))
        if len(common) < 12:
            continue
        kl = [lab_l[c] for c in common]
        kr = [lab_r[c] for c in common]
        obj.append(obs.X[kl].astype(np.float32))
        il.append(obs.xy[kl].astype(np.float32))
        ir.append(obs.xy[kr].astype(np.float32))
        views.append(p)
    if not obj:
        raise ValueError("no position has points seen by both cameras")
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (0 if fit_k3 else cv2.CALIB_FIX_K3)
    size = left.size
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, il, size, left.K.copy(), left.dist.reshape(1, 5).copy(), flags=flags)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, ir, size, right.K.copy(), right.dist.reshape(1, 5).copy(), flags=flags)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    res = cv2.stereoCalibrateExtended(obj, il, ir, K1, D1, K2, D2, size, None, None, None, None,
                                      flags=flags, criteria=crit)
    rms, K1, D1, K2, D2, R, T = res[:7]
    rvecs, tvecs = res[9], res[10]
    o2l = None
    if reference in views:
        k = views.index(reference)
        o2l = Transform.from_rotvec(np.asarray(rvecs[k]).ravel(), np.asarray(tvecs[k]).ravel(), "osk", "left")

    def cam(K: np.ndarray, D: np.ndarray, c: Camera) -> Camera:
        return Camera(c.width, c.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(D).ravel()[:5])

    return OpenCvStereo(cam(K1, D1, left), cam(K2, D2, right), Transform(R, np.asarray(T).ravel(), "left", "right"),
                        o2l, float(rms), int(sum(len(o) for o in obj)))
