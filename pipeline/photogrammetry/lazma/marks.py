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
from pipeline.photogrammetry.kinematics import Command, apply_radial_error, design_pskm_to_oskm
from pipeline.photogrammetry.marks import ArmMarkModel, DetectorParams, MarkDetection, detect_arm_mark, detect_aruco
from pipeline.photogrammetry.rig import Registration, Rig


@dataclass(frozen=True)
class MarkSet:
    """The manifest's arm marks: name → (ArUco id, PSKM centre (3,), mm), their dictionary and
    their largest size (mm)."""

    marks: dict[str, tuple[int, np.ndarray]]
    dictionary: str
    size_mm: float

    @classmethod
    def of(cls, arm) -> MarkSet:
        """From ``consistency.ArmMarks`` (dictionary, ids, centres_pskm, sizes_mm)."""
        return cls({n: (int(i), np.asarray(arm.centres_pskm[n], float)) for n, i in arm.ids.items()},
                   arm.dictionary, float(max(arm.sizes_mm.values())) if arm.sizes_mm else 0.0)

    @property
    def centres(self) -> np.ndarray:
        """(M, 3) PSKM centres, mm."""
        return np.array([c for _, c in self.marks.values()], float).reshape(-1, 3)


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


def _detect(img: np.ndarray, cam: Camera, models: list[ArmMarkModel], box: tuple[int, int, int, int] | None,
            p: DetectorParams) -> dict[str, MarkDetection]:
    """The arm marks in one image: ArUco in ``box`` (x0, y0, x1, y1; the whole image when None),
    corners refined and centres found on the whole image (``detect_arm_mark``)."""
    H, W = img.shape
    x0, y0, x1, y1 = box if box is not None else (0, 0, W - 1, H - 1)
    u8 = np.clip(img[y0:y1 + 1, x0:x1 + 1] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    hits = detect_aruco(u8, {m.dictionary for m in models})
    by_id = {m.id: m for m in models}
    seen: dict[int, int] = {}
    for h in hits:
        seen[h.id] = seen.get(h.id, 0) + 1
    out: dict[str, MarkDetection] = {}
    for h in hits:
        m = by_id.get(h.id)
        if m is None or seen[h.id] > 1:
            continue
        hit = type(h)(h.dictionary, h.id, h.corners + np.array([x0, y0], float))
        out[m.name] = detect_arm_mark(img, cam, m, hit, p)
    return out


def marks_box(shape: tuple[int, int], uv: np.ndarray, margin_px: float) -> tuple[int, int, int, int] | None:
    """Box around predicted mark centres (M, 2) px, grown by ``margin_px``, inside the image
    (None when it is empty)."""
    H, W = shape
    if len(uv) == 0 or not np.all(np.isfinite(uv)):
        return None
    lo = np.floor(uv.min(axis=0) - margin_px).astype(int)
    hi = np.ceil(uv.max(axis=0) + margin_px).astype(int)
    x0, y0, x1, y1 = max(0, lo[0]), max(0, lo[1]), min(W - 1, hi[0]), min(H - 1, hi[1])
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def marks_search_box(shape: tuple[int, int], control: Command, reg: Registration, rig: Rig,
                     gzu_center_pskm: np.ndarray, centres_pskm: np.ndarray, size_mm: float,
                     max_offset_mm: float) -> tuple[int, int, int, int] | None:
    """Where the marks can be in the left LAZMA images: their centres under the design pose of
    the control command, grown by the image size of ``1.25 max_offset_mm + size_mm`` there
    (the reference pose is within the offset of it)."""
    T = design_pskm_to_oskm(apply_radial_error(control, reg.r_scale, reg.dr_mm), np.asarray(gzu_center_pskm, float))
    P = T.apply(np.asarray(centres_pskm, float).reshape(-1, 3))
    o2l = rig.osk_to_left
    inv = reg.osk_to_oskm.inverse()
    uv = rig.left.project(inv.apply(P), o2l)
    d = 1.25 * max_offset_mm + size_mm
    ppm = [float(np.linalg.norm(rig.left.project(inv.apply(p[None] + np.array([[d, 0, 0]])), o2l)[0] - u)) / d
           for p, u in zip(P, uv)]
    return marks_box(shape, uv, d * max(ppm))


def lazma_marks(ref: np.ndarray, ctl: np.ndarray, cam: Camera, marks: Mapping[str, tuple[int, np.ndarray]],
                dictionary: str, control: Command, gzu_center_pskm: np.ndarray,
                floor_px: float = 0.03, box: tuple[int, int, int, int] | None = None) -> MarkPoints:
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
    box : (x0, y0, x1, y1) or None
        Where ArUco looks (``marks_box`` around the predicted marks); the whole image when None.
    """
    models = [ArmMarkModel(n, int(i), dictionary, 1.0) for n, (i, _) in marks.items()]
    p = DetectorParams()
    dr = _detect(ref, cam, models, box, p) if marks else {}
    dc = _detect(ctl, cam, models, box, p) if marks else {}
    names, ur, uc, sg, cen, missing = [], [], [], [], [], {}
    for n, (_, c) in marks.items():
        a, b = dr.get(n), dc.get(n)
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
