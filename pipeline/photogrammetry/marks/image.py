"""One image: ArUco, every board, the arm marks; boards that ArUco misses are placed through the
boards found (the test object is rigid).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera

from .arm import detect_arm_mark
from .aruco import MarkerHit, detect_aruco, retry_blurred_markers, retry_shadowed_marks
from .boards import detect_board, grow_board
from .homography import apply_h, fit_homography
from .models import ArmMarkModel, BoardDetection, BoardModel, DetectorParams, ImageDetection, _quiet

# --------------------------------------------------------------------------- one image


def find_markers(img: np.ndarray, boards: Sequence[BoardModel], arm_marks: Sequence[ArmMarkModel],
                 u8: np.ndarray | None = None) -> list[MarkerHit]:
    """The ArUco markers of one image (every dictionary the boards and the arm use), with the
    second looks for a blurred image and for shadowed arm marks.

    They depend on the pixels only (no camera model), so a second detection pass of the same
    image with another camera can reuse them (:func:`detect_image`'s ``hits``).

    Parameters
    ----------
    img : (H, W) float32 image in [0, 1]
    u8 : (H, W) uint8 array, optional
        The same image as ``img · 255`` rounded (an 8-bit file's own pixels), when the caller has it.
    """
    if u8 is None:
        u8 = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    dicts = {b.dictionary for b in boards} | {m.dictionary for m in arm_marks}
    hits = detect_aruco(u8, dicts)
    if not hits:    # a blurred image: with any marker found, boards ArUco misses are placed by PnP instead
        expected = {(b.dictionary, i) for b in boards for i in b.marker_ids} | {(m.dictionary, m.id)
                                                                               for m in arm_marks}
        hits = retry_blurred_markers(u8, hits, expected)
    hits += retry_shadowed_marks(u8, hits, arm_marks)
    return hits


@_quiet
def detect_image(img: np.ndarray, image: str, cam: Camera, boards: Sequence[BoardModel],
                 arm_marks: Sequence[ArmMarkModel], p: DetectorParams, quick: bool = False,
                 hits: Sequence[MarkerHit] | None = None, seed: ImageDetection | None = None) -> ImageDetection:
    """Detect the boards' dots and the arm marks in one image.

    Parameters
    ----------
    img : (H, W) float32 image in [0, 1]
    image : str
        Its path relative to the session (for the reasons).
    cam : Camera
        Camera model used for the distortion (nominal, or a prefit).
    quick : bool
        A first pass (see :func:`detect_board`).
    hits : list of MarkerHit, optional
        This image's markers from :func:`find_markers` (an earlier pass); found here when None.
    seed : ImageDetection, optional
        An earlier pass of this image (another camera model): each board it accepted starts
        from its dots (:func:`~.boards.grow_board`'s ``start``) instead of growing again from
        the markers.
    """
    det = ImageDetection(image)
    hits = find_markers(img, boards, arm_marks) if hits is None else list(hits)
    owner: dict[tuple[str, int], tuple[str, str]] = {}
    for b in boards:
        for i in b.marker_ids:
            owner[(b.dictionary, i)] = ("board", b.name)
    for m in arm_marks:
        owner[(m.dictionary, m.id)] = ("mark", m.name)
    seen: dict[tuple[str, int], int] = {}
    for h in hits:
        seen[(h.dictionary, h.id)] = seen.get((h.dictionary, h.id), 0) + 1
    by_board: dict[str, list[MarkerHit]] = {}
    by_mark: dict[str, MarkerHit] = {}
    for h in hits:
        key = (h.dictionary, h.id)
        kind, name = owner.get(key, ("", ""))
        det.markers.append({"id": h.id, "dictionary": h.dictionary, "owner": f"{kind} {name}".strip() or None,
                            "corners": h.corners.tolist()})
        if not kind:
            det.reject("marker", f"ArUco id {h.id} ({h.dictionary}) is not in the manifest", id=h.id)
        elif seen[key] > 1:
            det.reject("marker", f"ArUco id {h.id} seen {seen[key]} times in one image (ambiguous identity)", id=h.id)
        elif kind == "board":
            # ArUco's corners (pixels off on small markers) only start the board homography:
            # snap_homography pins it to the dots around the marker, so they are not refined
            # here (refining them cost a quarter of the detection and changed no dot by more
            # than 0.02 px on bench)
            by_board.setdefault(name, []).append(h)
        else:
            by_mark[name] = h
    for b in boards:
        if b.name not in by_board:
            continue
        bd = detect_board(img, cam, b, by_board[b.name], p, image, det, quick,
                          None if seed is None else seed.boards.get(b.name))
        det.boards[b.name] = bd
        if not bd.accepted:
            det.reject("board", bd.reason, board=b.name)
    lost = [b for b in boards if b.name not in by_board and b.placement is not None]
    pose = object_pose(cam, boards, det) if lost else None
    for b in lost if pose is not None else []:
        assert pose is not None
        pred = predict_board(cam, b, pose, img.shape)
        if pred is None:
            continue
        H, seeds = pred
        bd = grow_board(img, cam, b, H, [], b.uv[seeds], seeds.tolist(), p, det,
                        BoardDetection(b.name, [], {}, H, None, False), quick,
                        None if seed is None else seed.boards.get(b.name))
        strays = [h.id for h in hits if (h.dictionary, h.id) not in owner
                  and _on_board(cam, b, bd, h.corners.mean(0))] if bd.accepted else []
        if strays:
            bd.accepted = False
            bd.reason = (f"its dots are where the other boards put them, but the markers on it carry ids "
                         f"{', '.join(map(str, sorted(strays)))}, not the manifest's: wrong marker ids in the manifest")
        det.boards[b.name] = bd
        if not bd.accepted:
            det.reject("board", f"no marker found; {bd.reason}", board=b.name)
    for m in arm_marks:
        if m.name in by_mark:
            det.marks[m.name] = detect_arm_mark(img, cam, m, by_mark[m.name], p)
    return det


def _on_board(cam: Camera, model: BoardModel, bd: BoardDetection, xy: np.ndarray) -> bool:
    """The image point ``xy`` (px) lies on the board's face (through its homography)."""
    if bd.H is None:
        return False
    uv = apply_h(np.linalg.inv(bd.H), cam.undistort_normalized(np.asarray(xy, float)[None]))[0]
    return bool(np.all(uv >= 0) and np.all(uv <= model.size_mm))


def object_pose(cam: Camera, boards: Sequence[BoardModel], det: ImageDetection, min_points: int = 8,
                max_rms_px: float = 2.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The test object's pose in the camera from the boards already accepted in this image.

    The boards are one rigid object (their placements in the manifest), so the dots of the
    boards identified by their markers place the others. PnP (SQPnP, then Levenberg–Marquardt)
    with the camera as given.

    Returns
    -------
    (rvec (3,), tvec (3,)) object → camera (OpenCV), or None with fewer than ``min_points``
    dots or a reprojection RMS above ``max_rms_px``.
    """
    X, x = [], []
    for b in boards:
        bd = det.boards.get(b.name)
        if bd is None or not bd.accepted or bd.dots is None or b.placement is None:
            continue
        index = {(int(i), int(j)): k for k, (i, j) in enumerate(b.ij)}
        idx = np.array([index[(int(i), int(j))] for i, j in bd.dots.ij], int)
        X.append(b.object_points(idx))
        x.append(bd.dots.xy)
    if not X or sum(len(a) for a in X) < min_points:
        return None
    Xa, xa = np.concatenate(X), np.concatenate(x)
    K, dist = cam.K, np.asarray(cam.dist, float)
    ok, rvec, tvec = cv2.solvePnP(Xa, xa, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(Xa, xa, K, dist, rvec, tvec)
    proj = cv2.projectPoints(Xa, rvec, tvec, K, dist)[0].reshape(-1, 2)
    if float(np.sqrt(np.mean(np.sum((proj - xa) ** 2, axis=1)))) > max_rms_px:
        return None
    return rvec.ravel(), tvec.ravel()


def predict_board(cam: Camera, model: BoardModel, pose: tuple[np.ndarray, np.ndarray], shape: tuple[int, int],
                  min_dots: int = 6, min_cos: float = 0.15) -> tuple[np.ndarray, np.ndarray] | None:
    """A board's homography and its dots inside the image, predicted through the object pose.

    Parameters
    ----------
    cam : the camera
    model : the board (with its placement)
    pose : (rvec, tvec) object → camera (:func:`object_pose`)
    shape : (H, W) of the image
    min_dots : fewest dots inside the image worth growing from
    min_cos : the board is skipped when seen more obliquely than this (cosine of the angle
        between its normal and the line of sight)

    Returns
    -------
    (H (3, 3) board mm → normalized image coordinates, indices (n,) of the dots predicted
    inside the image), or None.
    """
    R = cv2.Rodrigues(np.asarray(pose[0], float))[0]
    Xc = model.object_points() @ R.T + np.asarray(pose[1], float)
    if model.placement is None:
        return None
    o, u, v = model.placement
    n_c = R @ np.cross(u, v)
    centre = Xc.mean(axis=0)
    if np.any(Xc[:, 2] <= 0) or abs(float(n_c @ centre)) < min_cos * float(np.linalg.norm(centre)):
        return None
    xn = Xc[:, :2] / Xc[:, 2:3]
    px = cam.normalized_to_pixels(xn)
    h, w = shape
    inside = np.flatnonzero((px[:, 0] >= 2) & (px[:, 0] < w - 3) & (px[:, 1] >= 2) & (px[:, 1] < h - 3))
    if len(inside) < min_dots:
        return None
    Hb = fit_homography(model.uv, xn)
    return (Hb, inside) if Hb is not None else None


