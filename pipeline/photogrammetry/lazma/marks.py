"""The arm marks as a third LAZMA method: where the marks (ArUco, known PSKM positions) are seen in
both LAZMA images, they measure the arm's horizontal motion at known heights, with the known
rig and registration, and need no GZU texture at all.

A mark's OSKM height is its PSKM height under the design pose of the control command (the
motion between the images is horizontal, so the same in both). One camera measures a horizontal
motion only together with the heights of what it sees (a point lower down, farther along its
ray, seems to move more); the marks' heights are known, which is what the GZU's own patches
lack when they are not on its top face.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.kinematics import Command, design_pskm_to_oskm
from pipeline.photogrammetry.marks import ArmMarkModel, DetectorParams, detect_image


@dataclass(frozen=True)
class MarkPoints:
    """The arm marks seen in both LAZMA images.

    Attributes
    ----------
    names : list of str
        Mark names (manifest ``marks_pskm_mm``), one per row.
    uv_ref, uv_ctl : (M, 2) arrays, px
        Mark centres in the reference and the control left image.
    info : (M, 2, 2) array, px⁻²
        Information of the control-image position (both images' centre σ combined).
    heights_mm : (M,) array
        OSKM height of each mark centre under the design pose of the control command.
    sigma_px : (M,) array
        Combined centre σ (px) of the two detections.
    missing : dict
        Mark name → why it is not used (not found in one image or the other).
    """

    names: list[str]
    uv_ref: np.ndarray
    uv_ctl: np.ndarray
    info: np.ndarray
    heights_mm: np.ndarray
    sigma_px: np.ndarray
    missing: dict[str, str]


def mark_heights(control: Command, gzu_center_pskm: np.ndarray, centres_pskm: np.ndarray) -> np.ndarray:
    """OSKM heights (M,) of PSKM points (M, 3) under the design pose of ``control``."""
    T = design_pskm_to_oskm(control, np.asarray(gzu_center_pskm, float))
    return T.apply(np.asarray(centres_pskm, float).reshape(-1, 3))[:, 2]


def lazma_marks(ref: np.ndarray, ctl: np.ndarray, cam: Camera, marks: Mapping[str, tuple[int, np.ndarray]],
                dictionary: str, control: Command, gzu_center_pskm: np.ndarray,
                floor_px: float = 0.03) -> MarkPoints:
    """Detect the arm marks in both LAZMA left images (the detector of ``detect_marks``).

    Parameters
    ----------
    ref, ctl : (H, W) float32 images in [0, 1]
    cam : Camera
        The left camera (its distortion for the corner refinement).
    marks : mapping name → (ArUco id, PSKM centre (3,), mm)
    dictionary : str
        The marks' ArUco dictionary.
    floor_px : float
        Added in quadrature to each detection's σ (the centre σ of a small mark is optimistic).
    """
    models = [ArmMarkModel(n, int(i), dictionary, 1.0) for n, (i, _) in marks.items()]
    p = DetectorParams()
    dr = detect_image(ref, "lazma/reference_left.png", cam, [], models, p)
    dc = detect_image(ctl, "lazma/control_left.png", cam, [], models, p)
    names, ur, uc, sg, cen, missing = [], [], [], [], [], {}
    for n, (_, c) in marks.items():
        a, b = dr.marks.get(n), dc.marks.get(n)
        if a is None or b is None:
            missing[n] = "not found in the " + ("reference" if a is None else "control") + " image"
            continue
        s = float(np.sqrt(a.sigma ** 2 + b.sigma ** 2 + floor_px ** 2))
        names.append(n)
        ur.append(a.xy)
        uc.append(b.xy)
        sg.append(s)
        cen.append(np.asarray(c, float))
    m = len(names)
    sig = np.asarray(sg, float)
    info = np.eye(2)[None] / np.maximum(sig, 1e-6)[:, None, None] ** 2 if m else np.zeros((0, 2, 2))
    z = mark_heights(control, gzu_center_pskm, np.asarray(cen).reshape(-1, 3)) if m else np.zeros(0)
    return MarkPoints(names, np.asarray(ur, float).reshape(-1, 2), np.asarray(uc, float).reshape(-1, 2), info, z,
                      sig, missing)
