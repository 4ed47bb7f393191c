"""The renderer is right: images agree with truth, without any pipeline code.

Bounds are for the small (1024 px) render; the full-size benchmark checks the issue's figures.
"""
from __future__ import annotations

import csv
import filecmp
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from simulator import render_session
from simulator.bench import build_rig
from simulator.config import load_scene
from simulator.geometry import Camera

HERE = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------- helpers

def rigid(d: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(d["R"], float), np.asarray(d["t"], float)


def compose(a: dict, b: dict) -> dict:
    """a ∘ b for spec transforms (b applied first)."""
    Ra, ta = rigid(a)
    Rb, tb = rigid(b)
    return {"R": Ra @ Rb, "t": Ra @ tb + ta}


def inverse(a: dict) -> dict:
    R, t = rigid(a)
    return {"R": R.T, "t": -R.T @ t}


def apply(a: dict, X: np.ndarray) -> np.ndarray:
    R, t = rigid(a)
    return np.atleast_2d(X) @ R.T + t


def kd(cam: dict) -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    return K, np.asarray(cam["dist"], float)


def project(cam: dict, Xc: np.ndarray) -> np.ndarray:
    """OpenCV projection of camera-frame points (N, 3) -> (N, 2) px."""
    K, D = kd(cam)
    uv, _ = cv2.projectPoints(np.asarray(Xc, float).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(-1, 2)


def undistort(cam: dict, uv: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> normalised undistorted coordinates (N, 2) (OpenCV, iterated to convergence)."""
    K, D = kd(cam)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    return cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), K, D, None, None, None, crit).reshape(-1, 2)


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def osk_to(s, side: str) -> dict:
    return s.truth[f"osk_to_{side}"]


def oskm_to(s, side: str) -> dict:
    return compose(osk_to(s, side), inverse(s.truth["osk_to_oskm"]))


def board_point(board: dict, u: float, v: float) -> np.ndarray:
    return np.asarray(board["origin_mm"], float) + u * np.asarray(board["u_axis"], float) + \
        v * np.asarray(board["v_axis"], float)


def detect_aruco(img: np.ndarray) -> dict[int, np.ndarray]:
    """id -> (4, 2) corners (contour-refined: line fits to the marker border), px."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    corners, ids, _ = cv2.aruco.ArucoDetector(d, p).detectMarkers(img)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def diagonal_centre(cam: dict, corners: np.ndarray) -> np.ndarray:
    """Marker centre: diagonals intersected in undistorted coordinates, re-distorted, px."""
    q = np.c_[undistort(cam, corners), np.ones(4)]
    x = np.cross(np.cross(q[0], q[2]), np.cross(q[1], q[3]))
    return project(cam, np.array([x[0] / x[2], x[1] / x[2], 1.0]))[0]


def refine_corners(img: np.ndarray, cam: dict, corners: np.ndarray, reach: float = 1.4) -> np.ndarray | None:
    """Sub-pixel corners of a marker's outer border from cv2.aruco's corners (4, 2), px.

    Each border edge is re-located at 15 places by the mid-level crossing of a short
    (±``reach`` px) intensity profile across it; the points are undistorted with the
    true camera, a line is fitted to each edge, adjacent lines are intersected.
    Returns None when an edge has too little contrast.
    """
    from scipy import ndimage

    imgf = img.astype(np.float64)
    c0 = corners.mean(0)
    d = np.linspace(-reach, reach, 29)
    lines = []
    for k in range(4):
        p0, p1 = corners[k], corners[(k + 1) % 4]
        t = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = np.array([t[1], -t[0]])
        n = n if ((p0 + p1) / 2 - c0) @ n > 0 else -n  # outwards: black inside, white outside
        pts = []
        for s_ in np.linspace(0.2, 0.8, 15):
            base = p0 + s_ * (p1 - p0)
            q = base[None] + d[:, None] * n[None]
            prof = ndimage.map_coordinates(imgf, [q[:, 1], q[:, 0]], order=1)
            lo, hi = prof[:4].mean(), prof[-4:].mean()
            lev = (lo + hi) / 2
            up = np.nonzero((prof[:-1] < lev) & (prof[1:] >= lev))[0]
            if hi - lo < 15 or len(up) != 1:
                continue
            i = up[0]
            pts.append(base + (d[i] + (lev - prof[i]) / (prof[i + 1] - prof[i]) * (d[1] - d[0])) * n)
        if len(pts) < 6:
            return None
        u = undistort(cam, np.array(pts))
        m = u.mean(0)
        nn = np.linalg.svd(u - m)[2][1]
        lines.append(np.array([nn[0], nn[1], -nn @ m]))
    X = np.array([np.cross(lines[k - 1], lines[k]) for k in range(4)])
    X = X[:, :2] / X[:, 2:]
    return project(cam, np.c_[X, np.ones(4)])


def marker_centre(img: np.ndarray, cam: dict, corners: np.ndarray) -> np.ndarray | None:
    """Centre of a detected marker (diagonals of the refined border corners), px; None if not refinable."""
    c = refine_corners(img, cam, corners)
    return None if c is None else diagonal_centre(cam, c)


# ----------------------------------------------------------------------------- geometry of the images

def marker_corners_uv(m: dict) -> np.ndarray:
    """(4, 2) board (u, v) of a marker's corners in cv2.aruco order (TL, TR, BR, BL of the marker image)."""
    s = m["size_mm"] / 2
    a = np.radians(m.get("rotation_deg", 0.0))
    local = np.array([[-s, s], [s, s], [s, -s], [-s, -s]])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return np.asarray(m["center_mm"], float) + local @ rot.T


def test_board_marker_centres_match_truth(small):
    """Centres of fully visible board markers found by cv2.aruco agree with the truth projection (median < 0.15 px).

    cv2.aruco finds the markers and their corners; the border edges are refined to sub-pixel
    (:func:`refine_corners`) because at 1024 px a marker is only ~18 px wide.
    """
    errs, corner_errs = [], []  # corner_errs: per marker, corner order as the spec says
    boards = small.manifest["test_object"]["boards"]
    for pos in small.manifest["calibration"]["positions"]:
        for side in ("left", "right"):
            cam = small.truth["cameras"][side]
            img = cv2.imread(str(small.path / f"calibration/{pos}/{side}.png"), cv2.IMREAD_GRAYSCALE)
            found = detect_aruco(img)
            pos_to_cam = compose(osk_to(small, side), small.truth[f"{pos}_to_osk"])
            for b in boards:
                for m in b["aruco"]["markers"]:
                    uvs = np.vstack([np.asarray(m["center_mm"], float), marker_corners_uv(m)])
                    Xc = apply(pos_to_cam, np.array([board_point(b, *q) for q in uvs]))
                    uv = project(cam, Xc)
                    n = rigid(pos_to_cam)[0] @ np.cross(b["u_axis"], b["v_axis"])
                    facing = float(n @ -Xc[0]) > 0
                    inside = np.all((uv > 5) & (uv < [img.shape[1] - 6, img.shape[0] - 6]))
                    if facing and inside and m["id"] in found:
                        dist = np.linalg.norm(found[m["id"]][:, None] - uv[None, 1:], axis=2)
                        corner_errs.append(np.all(np.argmin(dist, axis=1) == np.arange(4)))
                        c = marker_centre(img, cam, found[m["id"]])
                        if c is not None:
                            errs.append(np.linalg.norm(c - uv[0]))
    errs = np.array(errs)
    assert len(errs) >= 30, f"only {len(errs)} markers detected"
    assert np.median(errs) < 0.15, f"median {np.median(errs):.3f} px"
    assert np.percentile(errs, 90) < 0.4
    # the marker lies on its plane as the spec says: detected corner k is nearest to truth corner k
    assert all(corner_errs)


@pytest.mark.parametrize("mode", ["uniform", "adaptive", "adaptive-smooth", "adaptive-piecewise"])
def test_frontal_dot_centroids_unbiased(mode):
    """A fronto-parallel dot grid seen through a distorted camera: dot centroids = projected centres (bias < 0.01 px).

    ``adaptive``: a non-smooth object is always supersampled, so the image equals the uniform one;
    ``adaptive-smooth``: the board treated like terrain, its dot edges must still be supersampled;
    ``adaptive-piecewise``: the board as a piecewise-constant print, sampled once per pixel away from
    albedo steps; the image still equals the uniform one, with far fewer pixels supersampled.
    """
    from simulator.geometry import Rigid
    from simulator.meshes import box
    from simulator.prints import PlanarPrint
    from simulator.render import Lighting, SceneObject, World, render_radiance

    cam = Camera(400, 300, 500, 500, 199.5, 149.5, np.array([-0.1, 0.02, 0.001, -0.001, 0]))
    u, v = np.array([1.0, 0, 0]), np.array([0, -1.0, 0])  # printed side towards the camera (-z)
    O = np.array([-400.0, 300.0, 1000.0])
    n = np.cross(u, v)
    pr = PlanarPrint(O, u, v, (800, 600), (23.0, 17.0, 50.0, 16, 12, 8.0), (), 0.9, 0.1, 0.5)
    mesh = box(O + u * 400 + v * 300 - n * 2, np.stack([u, v, n], 1), [800, 600, 4])
    world = World([SceneObject("board", mesh, pr, smooth=mode == "adaptive-smooth",
                               piecewise=mode == "adaptive-piecewise")])
    light, pose = Lighting(np.array([0, 0, -1.0]), 1.0, 0.0), Rigid(np.eye(3), np.zeros(3))
    img = render_radiance(world, light, cam, pose, 3, 50, adaptive=mode != "uniform")
    if mode in ("adaptive", "adaptive-piecewise"):
        assert np.allclose(img, render_radiance(world, light, cam, pose, 3, 50), rtol=0, atol=1e-12)
    if mode == "adaptive-piecewise":
        from simulator.render import camera_rays, needs_supersampling, shade
        d, _ = camera_rays(cam, np.arange(cam.height), 1)
        L, g, lit, alb = shade(world, light, pose.t, d.reshape(-1, 3).astype(np.float32), info=True)
        hw = (cam.height, cam.width)
        mask = needs_supersampling(L.reshape(hw), g.reshape(hw), lit.reshape(hw), np.array([False]), 0.2,
                                   alb.reshape(hw), np.array([True]))
        assert 0.02 < mask.mean() < 0.2  # the dot rims and the board's outline, not the whole board
    errs = []
    for i in range(1, 15):
        for j in range(1, 11):
            P = O + (23 + 50 * i) * u + (17 + 50 * j) * v
            c = project(cam.to_json(), P[None])[0]
            x0, y0 = int(round(c[0])) - 8, int(round(c[1])) - 8
            if x0 < 0 or y0 < 0 or x0 + 17 > 400 or y0 + 17 > 300:
                continue
            wgt = 0.9 - img[y0:y0 + 17, x0:x0 + 17]
            yy, xx = np.mgrid[y0:y0 + 17, x0:x0 + 17]
            errs.append([(wgt * xx).sum() / wgt.sum() - c[0], (wgt * yy).sum() / wgt.sum() - c[1]])
    e = np.array(errs)
    assert len(e) > 100
    assert np.all(np.abs(e.mean(0)) < 0.01) and np.abs(e).max() < 0.1


def test_arm_mark_centres_match_truth(small):
    """Arm marks found by cv2.aruco agree with the truth projection of the mark centre (median < 0.15 px)."""
    marks = small.manifest["manipulator"]["marks_pskm_mm"]
    errs, n_truth = [], 0
    for pose in small.manifest["registration"]["poses"]:
        p2o = small.truth["registration"][pose["name"]]["pskm_to_oskm"]
        for side in ("left", "right"):
            cam = small.truth["cameras"][side]
            img = cv2.imread(str(small.path / f"registration/{pose['name']}/{side}.png"), cv2.IMREAD_GRAYSCALE)
            found = detect_aruco(img)
            rel = f"truth/marks/registration/{pose['name']}/{side}.png.csv"
            listed = {r["mark"]: r for r in read_csv(small.path / rel)}
            for name, mk in marks.items():
                uv = project(cam, apply(compose(oskm_to(small, side), p2o), np.asarray(mk["center"], float)))[0]
                if name in listed:
                    n_truth += 1
                    assert np.hypot(float(listed[name]["x"]) - uv[0], float(listed[name]["y"]) - uv[1]) < 1e-3
                    if float(listed[name]["x_visible_frac"]) == 1.0 and mk["id"] in found:
                        c = marker_centre(img, cam, found[mk["id"]])
                        if c is not None:
                            errs.append(np.linalg.norm(c - uv))
    assert n_truth >= 0.9 * 3 * 2 * len(small.manifest["registration"]["poses"])
    assert len(errs) >= 0.8 * n_truth, f"{len(errs)} of {n_truth} marks detected"
    assert np.median(errs) < 0.15, f"median {np.median(errs):.3f} px"


def test_truth_dot_marks_are_projections(small):
    """truth/marks dot rows are the projections of the 3-D dot centres through the true cameras."""
    boards = {b["name"]: b for b in small.manifest["test_object"]["boards"]}
    for pos in small.manifest["calibration"]["positions"]:
        for side in ("left", "right"):
            rows = read_csv(small.path / f"truth/marks/calibration/{pos}/{side}.png.csv")
            assert len(rows) > 150
            b = [boards[r["board"]] for r in rows]
            X = np.array([board_point(bb, *(np.asarray(bb["dots"]["first_mm"]) + bb["dots"]["pitch_mm"] *
                                            np.array([int(r["i"]), int(r["j"])]))) for bb, r in zip(b, rows)])
            pos_to_cam = compose(osk_to(small, side), small.truth[f"{pos}_to_osk"])
            uv = project(small.truth["cameras"][side], apply(pos_to_cam, X))
            got = np.array([[float(r["x"]), float(r["y"])] for r in rows])
            assert np.max(np.abs(uv - got)) < 1e-3


def _dot_centroids(img: np.ndarray) -> np.ndarray:
    """Centroids (K, 2) of dark blobs (intensity-weighted, local threshold), px."""
    thr = cv2.adaptiveThreshold(img, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY_INV, 41, 25)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(thr, 8)
    out = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if area < 12 or area > 2000 or w > 3 * h or h > 3 * w:
            continue
        x0, y0, x1, y1 = max(x - 3, 0), max(y - 3, 0), min(x + w + 3, img.shape[1]), min(y + h + 3, img.shape[0])
        patch = img[y0:y1, x0:x1].astype(float)
        hi = np.percentile(patch, 90)
        wgt = np.clip(hi - patch, 0, None)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        out.append([(wgt * xx).sum() / wgt.sum(), (wgt * yy).sum() / wgt.sum()])
    return np.array(out)


def test_dot_spacing_is_50mm(small):
    """Dot centroids in the image, back-projected onto their board with the true pose, sit on the 50 mm grid."""
    pos, side = "to_center", "left"
    cam = small.truth["cameras"][side]
    img = cv2.imread(str(small.path / f"calibration/{pos}/{side}.png"), cv2.IMREAD_GRAYSCALE)
    cents = _dot_centroids(img)
    rows = read_csv(small.path / f"truth/marks/calibration/{pos}/{side}.png.csv")
    tr = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    full = np.array([float(r["x_visible_frac"]) == 1.0 for r in rows])
    boards = {b["name"]: b for b in small.manifest["test_object"]["boards"]}
    cam_to_pos = inverse(compose(osk_to(small, side), small.truth[f"{pos}_to_osk"]))
    uvs = {}
    for k, r in enumerate(rows):
        if not full[k]:
            continue
        d = np.linalg.norm(cents - tr[k], axis=1)
        j = int(np.argmin(d))
        if d[j] > 1.5:
            continue
        b = boards[r["board"]]
        ray = np.r_[undistort(cam, cents[j:j + 1])[0], 1.0]
        o = apply(cam_to_pos, np.zeros(3))[0]
        dirn = rigid(cam_to_pos)[0] @ ray
        n = np.cross(b["u_axis"], b["v_axis"])
        P = o + dirn * ((np.asarray(b["origin_mm"]) - o) @ n) / (dirn @ n)
        q = P - np.asarray(b["origin_mm"], float)
        uvs[(r["board"], int(r["i"]), int(r["j"]))] = np.array([q @ b["u_axis"], q @ b["v_axis"]])
    assert len(uvs) > 200
    spacing, pos_err = [], []
    for (bn, i, j), uv in uvs.items():
        b = boards[bn]
        pos_err.append(np.linalg.norm(uv - (np.asarray(b["dots"]["first_mm"]) + 50 * np.array([i, j]))))
        for di, dj in ((1, 0), (0, 1)):
            nb = uvs.get((bn, i + di, j + dj))
            if nb is not None:
                spacing.append(np.linalg.norm(nb - uv))
    spacing = np.array(spacing)
    assert abs(np.median(spacing) - 50.0) < 0.1, np.median(spacing)
    assert np.percentile(np.abs(spacing - 50), 90) < 0.6
    assert np.median(pos_err) < 0.3


def test_truth_picks_triangulate_to_truth(small):
    """Noise-free projections of the truth picks, triangulated with the true cameras, land on the truth (< 0.1 mm)."""
    pts = {**{k: v["xyz_oskm"] for k, v in small.truth["targets"].items() if v.get("source") == "picks"},
           **{k: v["xyz_oskm"] for k, v in small.truth["manual"].items()}}
    ids = sorted(pts)
    X = np.array([pts[k] for k in ids])
    proj = {}
    P = {}
    for side in ("left", "right"):
        T = oskm_to(small, side)
        proj[side] = undistort(small.truth["cameras"][side], project(small.truth["cameras"][side], apply(T, X)))
        R, t = rigid(T)
        P[side] = np.c_[R, t]
    H = cv2.triangulatePoints(P["left"], P["right"], proj["left"].T, proj["right"].T)
    Xt = (H[:3] / H[3]).T
    assert np.max(np.linalg.norm(Xt - X, axis=1)) < 0.1
    # picks.csv = those projections + operator noise N(0, 0.3 px)
    rows = {r["id"]: r for r in read_csv(small.path / "survey/picks.csv")}
    assert set(rows) == set(ids)
    res = []
    for k, i in zip(ids, range(len(ids))):
        r = rows[k]
        for side, (cx, cy) in (("left", ("x_left", "y_left")), ("right", ("x_right", "y_right"))):
            uv = project(small.truth["cameras"][side], apply(oskm_to(small, side), X[i]))[0]
            res += [float(r[cx]) - uv[0], float(r[cy]) - uv[1]]
    assert 0.2 < np.std(res) < 0.4
    assert sum(r["kind"] == "target" for r in rows.values()) >= 4
    assert sum(r["kind"] == "manual" for r in rows.values()) >= 35


def test_picks_match_image_content(small):
    """Around each manual pick, the left patch is found in the right image at the true projection (median < 0.3 px)."""
    L = cv2.imread(str(small.path / "survey/left.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    R = cv2.imread(str(small.path / "survey/right.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    errs = []
    for k, v in small.truth["manual"].items():
        X = np.asarray(v["xyz_oskm"], float)
        ul = project(small.truth["cameras"]["left"], apply(oskm_to(small, "left"), X))[0]
        ur = project(small.truth["cameras"]["right"], apply(oskm_to(small, "right"), X))[0]
        tpl = cv2.getRectSubPix(L, (11, 11), (float(ul[0]), float(ul[1])))
        win = cv2.getRectSubPix(R, (31, 31), (float(ur[0]), float(ur[1])))
        if tpl.std() < 3:
            continue
        ncc = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
        _, best, _, (mx, my) = cv2.minMaxLoc(ncc)
        if best < 0.7 or not (0 < mx < ncc.shape[1] - 1 and 0 < my < ncc.shape[0] - 1):
            continue
        dx = 0.5 * (ncc[my, mx - 1] - ncc[my, mx + 1]) / (ncc[my, mx - 1] - 2 * best + ncc[my, mx + 1])
        dy = 0.5 * (ncc[my - 1, mx] - ncc[my + 1, mx]) / (ncc[my - 1, mx] - 2 * best + ncc[my + 1, mx])
        errs.append(np.hypot(mx + dx - (ncc.shape[1] - 1) / 2, my + dy - (ncc.shape[0] - 1) / 2))
    assert len(errs) >= 20
    assert np.median(errs) < 0.3, np.median(errs)


def test_picks_lie_on_true_dem(small):
    """Truth picks lie on the true DEM surface (bilinear height within 1 mm at most points)."""
    Z = tifffile.imread(small.path / "truth/dem_truth.tif")
    meta = json.loads((small.path / "truth/dem_truth.json").read_text())
    assert Z.dtype == np.float32 and list(Z.shape) == meta["shape"] and meta["frame"] == "oskm"
    assert np.isfinite(Z).mean() > 0.99
    (x0, y0), c = meta["origin_mm"], meta["cell_mm"]
    d = []
    for v in list(small.truth["manual"].values()) + list(small.truth["targets"].values()):
        x, y, z = v["xyz_oskm"]
        col, row = (x - x0) / c, (y - y0) / c
        i, j = int(np.floor(row)), int(np.floor(col))
        fr, fc = row - i, col - j
        zz = (Z[i, j] * (1 - fc) + Z[i, j + 1] * fc) * (1 - fr) + (Z[i + 1, j] * (1 - fc) + Z[i + 1, j + 1] * fc) * fr
        d.append(abs(zz - z))
    assert np.median(d) < 0.3 and np.percentile(d, 80) < 1.0


def test_lazma_offset_is_a_few_mm(small):
    """The control GZU position misses the window centre by a few mm to ~15 mm; the ROI holds the GZU."""
    lz = small.truth["lazma"]
    off = np.hypot(*lz["offset_oskm_mm"])
    assert 0.5 < off < 20
    w = np.asarray(small.truth["lazma_window_center_oskm_mm"])
    assert np.allclose(lz["reference"]["gzu_center_oskm_mm"][:2], w[:2])
    x0, y0, x1, y1 = small.manifest["lazma"]["gzu_roi_px"]
    top_oskm = np.asarray(lz["reference"]["gzu_top_oskm_mm"])
    top = project(small.truth["cameras"]["left"], apply(oskm_to(small, "left"), top_oskm))[0]
    assert x0 < top[0] < x1 and y0 < top[1] < y1


def test_lazma_images_show_the_true_gzu_shift(small):
    """The GZU top texture moves between reference and control images by its true projected shift (< 0.5 px)."""
    lz = small.truth["lazma"]
    cam = small.truth["cameras"]["left"]
    T = oskm_to(small, "left")
    ref_uv, ctl_uv = (project(cam, apply(T, np.asarray(lz[k]["gzu_top_oskm_mm"])))[0] for k in ("reference", "control"))
    ref = cv2.imread(str(small.path / "lazma/reference_left.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    ctl = cv2.imread(str(small.path / "lazma/control_left.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    x0, y0, x1, y1 = small.manifest["lazma"]["gzu_roi_px"]
    half = int(0.3 * min(x1 - x0, y1 - y0))  # the middle of the GZU (top face, link, upper sides)
    reach = 2 * half
    tpl = cv2.getRectSubPix(ref, (2 * half + 1, 2 * half + 1), (float(ref_uv[0]), float(ref_uv[1])))
    win = cv2.getRectSubPix(ctl, (2 * (half + reach) + 1,) * 2, (float(ref_uv[0]), float(ref_uv[1])))
    ncc = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
    _, best, _, (mx, my) = cv2.minMaxLoc(ncc)
    assert best > 0.8
    dx = 0.5 * (ncc[my, mx - 1] - ncc[my, mx + 1]) / (ncc[my, mx - 1] - 2 * best + ncc[my, mx + 1])
    dy = 0.5 * (ncc[my - 1, mx] - ncc[my + 1, mx]) / (ncc[my - 1, mx] - 2 * best + ncc[my + 1, mx])
    shift = np.array([mx + dx - reach, my + dy - reach])
    truth = ctl_uv - ref_uv
    assert 2 < np.linalg.norm(truth) < reach
    assert np.linalg.norm(shift - truth) < 0.5, (shift, truth)


# ----------------------------------------------------------------------------- camera model

@pytest.mark.parametrize("scene", ["bench_small", "bench", "hard"])
def test_distortion_round_trip(scene):
    """distort(undistort(p)) == p to < 1e-4 px over the whole image, and the model is OpenCV's."""
    sc = load_scene(scene)
    rig = build_rig(sc, sc.seed)
    for cam in (rig.left, rig.right):
        u, v = np.meshgrid(np.linspace(-0.5, cam.width - 0.5, 81), np.linspace(-0.5, cam.height - 0.5, 81))
        xn, yn, ok = cam.undistort(u.ravel(), v.ravel())
        assert ok.all()
        uu, vv = cam.distort(xn, yn)
        assert np.max(np.hypot(uu - u.ravel(), vv - v.ravel())) < 1e-4
        ref = project(cam.to_json(), np.c_[xn, yn, np.ones_like(xn)])
        assert np.max(np.abs(ref - np.c_[uu, vv])) < 1e-6


def test_hard_scene_has_strong_distortion():
    """The hard scene's distortion moves the image corners by tens of pixels."""
    sc = load_scene("hard")
    cam = build_rig(sc, sc.seed).left
    xn, yn, _ = cam.undistort(np.array([0.0]), np.array([0.0]))
    pinhole = np.array([cam.fx * xn[0] + cam.cx, cam.fy * yn[0] + cam.cy])
    assert np.linalg.norm(pinhole) > 50 * np.sqrt(2) and cam.dist[0] < -0.15


# ----------------------------------------------------------------------------- format

SPEC_KEYS = {
    "format", "id", "description", "cameras", "rig_nominal", "test_object", "manipulator",
    "calibration", "registration", "survey", "lazma", "requirements",
}


def test_session_yaml_has_only_spec_keys(small):
    """session.yaml has the spec's sections and keys, nothing simulator-specific."""
    m = small.manifest
    assert set(m) == SPEC_KEYS
    assert m["format"] == "stereo-session/1"
    for side in ("left", "right"):
        assert set(m["cameras"][side]) == {"width", "height", "fx", "fy", "cx", "cy", "dist"}
    assert set(m["rig_nominal"]) == {"left_to_right"} and set(m["rig_nominal"]["left_to_right"]) == {"R", "t"}
    for b in m["test_object"]["boards"]:
        assert set(b) == {"name", "origin_mm", "u_axis", "v_axis", "size_mm", "dots", "aruco"}
        assert set(b["dots"]) == {"pitch_mm", "first_mm", "count", "diameter_mm"}
        assert set(b["aruco"]) == {"dictionary", "markers"}
        for mk in b["aruco"]["markers"]:
            assert set(mk) == {"id", "center_mm", "size_mm", "rotation_deg"}
    assert set(m["manipulator"]) == {"marks_pskm_mm", "dictionary", "gzu_center_pskm_mm", "gzu_top_pskm_mm", "limits"}
    assert set(m["manipulator"]["marks_pskm_mm"]) == {"M1", "M2", "M3"}
    for mk in m["manipulator"]["marks_pskm_mm"].values():
        assert set(mk) == {"id", "center", "normal", "up", "size_mm"}
    assert set(m["calibration"]) == {"positions", "reference_position"}
    assert m["calibration"]["positions"] == ["to_left", "to_center", "to_right"]
    assert set(m["registration"]) == {"poses"} and len(m["registration"]["poses"]) >= 5
    assert set(m["survey"]) <= {"picks", "dem"}
    assert set(m["lazma"]) <= {"control_command", "gzu_roi_px"}
    assert set(m["lazma"]["control_command"]) == {"az_deg", "r_mm", "h_mm"}
    assert set(m["requirements"]) == {"target_error_mm", "lazma_error_mm"}
    for rel in ["survey/left.png", "survey/right.png", "survey/picks.csv", "lazma/reference_left.png",
                "lazma/control_left.png"] + [f"calibration/{p}/{s}.png" for p in m["calibration"]["positions"]
                                             for s in ("left", "right")] + \
            [f"registration/{p['name']}/{s}.png" for p in m["registration"]["poses"] for s in ("left", "right")]:
        assert (small.path / rel).is_file(), rel


def test_truth_files_follow_spec(small):
    """truth/ holds the spec's keys and files, with consistent frames."""
    t = small.truth
    need = {"cameras", "left_to_right", "osk_to_left", "osk_to_right", "osk_to_oskm", "targets",
            "kinematic_error", "lazma_window_center_oskm_mm", "format", "session_id"}
    need |= {f"{p}_to_osk" for p in small.manifest["calibration"]["positions"]}
    assert need <= set(t)
    assert t["session_id"] == small.manifest["id"] and t["format"] == "stereo-session/1"
    assert set(t["kinematic_error"]) >= {"r_scale", "dr_mm"}
    assert np.allclose(rigid(t["to_center_to_osk"])[0], np.eye(3)) and np.allclose(rigid(t["to_center_to_osk"])[1], 0)
    l2r = compose(t["osk_to_right"], inverse(t["osk_to_left"]))
    assert np.allclose(l2r["R"], rigid(t["left_to_right"])[0]) and np.allclose(l2r["t"], rigid(t["left_to_right"])[1])
    for v in t["targets"].values():
        assert len(v["xyz_oskm"]) == 3
    dem_ids = {r["id"] for r in read_csv(small.path / "survey/dem_picks.csv")}
    pick_ids = {r["id"] for r in read_csv(small.path / "survey/picks.csv") if r["kind"] == "target"}
    assert dem_ids and dem_ids | pick_ids == set(t["targets"])
    for pos in small.manifest["calibration"]["positions"]:
        for side in ("left", "right"):
            with open(small.path / f"truth/marks/calibration/{pos}/{side}.png.csv") as f:
                assert f.readline().strip().split(",")[:5] == ["board", "i", "j", "x", "y"]
    for p in small.manifest["registration"]["poses"]:
        for side in ("left", "right"):
            with open(small.path / f"truth/marks/registration/{p['name']}/{side}.png.csv") as f:
                assert f.readline().strip().split(",")[:3] == ["mark", "x", "y"]
    dem_keys = set(json.loads((small.path / "truth/dem_truth.json").read_text()))
    assert dem_keys >= {"origin_mm", "cell_mm", "shape", "frame"}


def test_kinematic_error_moves_the_gzu(small):
    """Registration GZU positions are the commands through r*r_scale+dr (spec's kinematics)."""
    ke = small.truth["kinematic_error"]
    assert abs(ke["r_scale"] - 1) < 0.01 and abs(ke["dr_mm"]) < 10
    for p in small.manifest["registration"]["poses"]:
        r = p["r_mm"] * ke["r_scale"] + ke["dr_mm"]
        a = np.radians(p["az_deg"])
        g = small.truth["registration"][p["name"]]["gzu_center_oskm_mm"]
        assert np.allclose(g, [r * np.sin(a), r * np.cos(a), p["h_mm"]], atol=1e-9)
    rs = {(p["r_mm"], p["az_deg"], p["h_mm"]) for p in small.manifest["registration"]["poses"]}
    assert len({r for r, _, _ in rs}) >= 4 and len({a for _, a, _ in rs}) >= 4 and len({h for _, _, h in rs}) >= 3


# ----------------------------------------------------------------------------- determinism

def test_same_seed_same_bytes(tmp_path):
    """Same scene and seed give byte-identical folders; another seed gives other images."""
    scene = HERE / "tiny_scene.yaml"
    a = render_session(scene, tmp_path / "a")
    b = render_session(scene, tmp_path / "b")
    c = render_session(scene, tmp_path / "c", seed=8)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 15
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        assert filecmp.cmp(a / f, b / f, shallow=False), f
    assert not filecmp.cmp(a / "survey/left.png", c / "survey/left.png", shallow=False)
    assert json.loads((c / "truth/truth.json").read_text())["session_id"] == "tiny-s8"


def test_ensure_session_caches_and_survives_races(tmp_path, monkeypatch):
    """ensure_session renders once into STEREO_CACHE; concurrent callers all get the same complete folder."""
    from concurrent.futures import ThreadPoolExecutor

    from simulator import ensure_session

    monkeypatch.setenv("STEREO_CACHE", str(tmp_path))
    scene = str(HERE / "tiny_scene.yaml")
    with ThreadPoolExecutor(2) as ex:
        paths = list(ex.map(lambda _: ensure_session(scene, seed=3), range(2)))
    assert paths[0] == paths[1] and paths[0].parent == tmp_path
    assert paths[0].name.startswith("tiny_scene-s3-")
    stamp = (paths[0] / "truth/truth.json").stat().st_mtime_ns
    assert ensure_session(scene, seed=3) == paths[0]
    assert (paths[0] / "truth/truth.json").stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [paths[0].name]  # no temporary folders left
    from simulator.config import load_scene
    own = load_scene(scene).seed
    assert own != 3 and ensure_session(scene, seed=own) == ensure_session(scene)  # its own seed: one render


def test_gzu_sectors_and_brackets():
    """The sectors GZU (issue 21): the top face's albedo takes two values, alternating across
    ``gzu_sectors`` straight edges through the axis; a bracket carries a fine texture on its faces."""
    import numpy as np

    from simulator.prints import BoxTexture, GzuPainted

    g = GzuPainted(np.eye(3), np.zeros(3), (0.0, 0.0, 0.0), (100.0, 100.0, 60.0), "sectors", n_sectors=4)
    ang = np.radians(np.arange(0, 360, 5) + 2.5)
    P = np.column_stack([30 * np.cos(ang), 30 * np.sin(ang), np.full(len(ang), 60.0)])
    up = np.tile([0.0, 0.0, 1.0], (len(ang), 1))
    a = g(P, up)
    assert set(np.round(a, 3)) == {round(g.dark, 3), round(g.light, 3)}
    assert int(np.sum(np.diff(a) != 0)) + int(a[0] != a[-1]) == 4          # four edges around the axis
    # the same direction farther out: the same sector (edges run through the axis)
    assert np.array_equal(g(P * [1.5, 1.5, 1.0], up), a)
    tex = np.random.default_rng(0).uniform(0.2, 0.8, (400, 400)).astype(np.float32)
    b = BoxTexture(np.eye(3), np.zeros(3), tex, -100.0, 0.5)
    side = np.tile([1.0, 0.0, 0.0], (50, 1))
    Q = np.column_stack([np.full(50, 20.0), np.linspace(-20, 20, 50), np.full(50, -10.0)])
    assert np.std(b(Q, side)) > 0.05
