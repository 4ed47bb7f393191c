"""The oriented rig in COLMAP's text format, and in OpenCV's stereo YAML.

COLMAP (``cameras.txt``, ``images.txt``, ``points3D.txt``): one camera per side (model
``OPENCV``, or ``FULL_OPENCV`` when k3 ≠ 0), one image per calibration position and side
with its pose ``world_to_cam`` where the world is OSK (the cameras stand still, so the
images of one side share a pose), and the dots of each position as 3D points in OSK with
their tracks. COLMAP's pixel origin is the corner of the top-left pixel: +0.5 on every
pixel coordinate (SESSION_FORMAT.md).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.common.io import atomic_write_text, make_dirs
from pipeline.photogrammetry.adjustment import SIDES, Adjustment, Observations
from pipeline.photogrammetry.geometry import Camera, Transform

COLMAP_OFFSET = 0.5


@dataclass(frozen=True)
class ColmapImage:
    """One image: name, camera id (1 left, 2 right), ``osk_to_cam``, 2D points (N, 2) px
    (OpenCV convention) and the ids of their 3D points (N,)."""

    name: str
    camera_id: int
    osk_to_cam: Transform
    xy: np.ndarray
    point_ids: np.ndarray


def camera_line(cam_id: int, cam: Camera) -> str:
    """One ``cameras.txt`` line (OPENCV or FULL_OPENCV; principal point +0.5)."""
    k1, k2, p1, p2, k3 = cam.dist
    base = [cam.fx, cam.fy, cam.cx + COLMAP_OFFSET, cam.cy + COLMAP_OFFSET, k1, k2, p1, p2]
    if k3 != 0:
        model, params = "FULL_OPENCV", base + [k3, 0.0, 0.0, 0.0]
    else:
        model, params = "OPENCV", base
    return f"{cam_id} {model} {int(cam.width)} {int(cam.height)} " + " ".join(f"{v:.17g}" for v in params)


def write_colmap(folder: Path, cameras: dict[int, Camera], images: list[ColmapImage],
                 points: dict[int, np.ndarray], errors: dict[int, float] | None = None) -> None:
    """Write ``cameras.txt``, ``images.txt``, ``points3D.txt`` into ``folder``.

    Parameters
    ----------
    cameras : camera id → Camera
    images : the images (image ids are 1, 2, ... in list order)
    points : 3D point id → (3,) OSK, mm
    errors : 3D point id → mean reprojection error, px
    """
    make_dirs(folder)
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    lines += [camera_line(k, c) for k, c in sorted(cameras.items())]
    atomic_write_text(folder / "cameras.txt", "\n".join(lines) + "\n")
    tracks: dict[int, list[tuple[int, int]]] = {k: [] for k in points}
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(images)}"]
    for image_id, im in enumerate(images, start=1):
        qx, qy, qz, qw = Rotation.from_matrix(im.osk_to_cam.R).as_quat()
        t = im.osk_to_cam.t
        lines.append(" ".join([str(image_id)] + [f"{v:.17g}" for v in (qw, qx, qy, qz, *t)]
                              + [str(im.camera_id), im.name]))
        pts = []
        for k, ((x, y), pid) in enumerate(zip(im.xy, im.point_ids)):
            pts.append(f"{x + COLMAP_OFFSET:.6f} {y + COLMAP_OFFSET:.6f} {int(pid)}")
            if int(pid) in tracks:
                tracks[int(pid)].append((image_id, k))
        lines.append(" ".join(pts))
    atomic_write_text(folder / "images.txt", "\n".join(lines) + "\n")
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points)}"]
    for pid, X in sorted(points.items()):
        e = (errors or {}).get(pid, 0.0)
        tr = " ".join(f"{i} {k}" for i, k in tracks[pid])
        lines.append(f"{pid} {X[0]:.9g} {X[1]:.9g} {X[2]:.9g} 0 0 0 {e:.6g} {tr}")
    atomic_write_text(folder / "points3D.txt", "\n".join(lines) + "\n")


def write_stereo_yaml(path: Path, left: Camera, right: Camera, left_to_right: Transform) -> None:
    """``K1, D1, K2, D2, R, T, image_size`` (OpenCV's stereo calibration form; T in mm)."""
    # OpenCV writes into memory (it gives no reason when a file write fails); the text is written checked
    fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    try:
        fs.write("image_size", np.array([[left.width, left.height]], np.int32))
        fs.write("K1", left.K)
        fs.write("D1", left.dist.reshape(1, 5))
        fs.write("K2", right.K)
        fs.write("D2", right.dist.reshape(1, 5))
        fs.write("R", left_to_right.R)
        fs.write("T", left_to_right.t.reshape(3, 1))
    finally:
        text = fs.releaseAndGetString()
    atomic_write_text(Path(path), text)


def read_stereo_yaml(path: Path) -> dict[str, np.ndarray]:
    """Read back :func:`write_stereo_yaml`'s file."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        return {k: fs.getNode(k).mat() for k in ("image_size", "K1", "D1", "K2", "D2", "R", "T")}
    finally:
        fs.release()


# --------------------------------------------------------------------------- from the joint adjustment


def residuals_csv(adj: Adjustment, obs: Observations) -> str:
    """``orientation_residuals.csv``: one row per dot observation (image, point, measured and
    fitted pixel, residual, σ as adjusted, inlier or rejected with its reason)."""
    rejected = {(q.image, q.label): q.reason for q in adj.rejections}
    pred = obs.xy + adj.residuals_px
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["image", "point", "x", "y", "x_fit", "y_fit", "dx", "dy", "residual_px", "sigma_px", "status",
                "reason"])
    image_index = obs.image_index          # (a property: computed once, not per row)
    for k in range(len(obs)):
        img = obs.images[image_index[k]]
        dx, dy = adj.residuals_px[k]
        ok = bool(adj.inliers[k])
        w.writerow([img, obs.label[k], f"{obs.xy[k, 0]:.4f}", f"{obs.xy[k, 1]:.4f}", f"{pred[k, 0]:.4f}",
                    f"{pred[k, 1]:.4f}", f"{dx:.4f}", f"{dy:.4f}", f"{np.hypot(dx, dy):.4f}",
                    f"{obs.sigma[k] * adj.sigma0:.4f}", "inlier" if ok else "rejected",
                    "" if ok else rejected.get((img, obs.label[k]), "")])
    return buf.getvalue()


def write_adjustment_colmap(folder: Path, adj: Adjustment, obs: Observations, positions: Sequence[str]) -> None:
    """The joint adjustment's rig, images and dots (inliers) as a COLMAP text model in ``folder``."""
    sol = adj.solution
    points: dict[int, np.ndarray] = {}
    errors: dict[int, list[float]] = {}
    key_to_id: dict[tuple[int, str], int] = {}
    images = []
    image_index = obs.image_index
    err = np.hypot(adj.residuals_px[:, 0], adj.residuals_px[:, 1])
    for k, img in enumerate(obs.images):
        pi, si = k // 2, k % 2
        sel = np.flatnonzero((image_index == k) & adj.inliers)
        X_osk = sol.positions_to_osk[positions[pi]].apply(obs.X[sel])
        ids = []
        for n, q in enumerate(sel):
            key = (pi, obs.label[q])
            if key not in key_to_id:
                key_to_id[key] = len(key_to_id) + 1
                points[key_to_id[key]] = X_osk[n]
            pid = key_to_id[key]
            ids.append(pid)
            errors.setdefault(pid, []).append(float(err[q]))
        images.append(ColmapImage(img, si + 1, sol.osk_to(SIDES[si]), obs.xy[sel], np.asarray(ids, int)))
    write_colmap(folder, {1: sol.left, 2: sol.right}, images, points,
                 {k: float(np.mean(v)) for k, v in errors.items()})
