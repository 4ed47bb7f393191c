"""Render a whole session folder (images, manifest, truth) from a scene.

Layout and keys follow ``shared/spec/SESSION_FORMAT.md`` (stereo-session/1).
"""
from __future__ import annotations

import csv
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile
import yaml

from . import rng as rngmod
from .bench import (
    KinematicError,
    Rig,
    actual_gzu_point,
    arm_objects,
    board_objects,
    board_world,
    build_rig,
    change_kinematics,
    change_rig,
    lazma_objects,
    lazma_window_command,
    placed_pose,
    sun_direction,
)
from .config import Command, Scene, draw, load_scene
from .geometry import Camera, Rigid
from .render import GroundBase, Layers, Lighting, SceneObject, World, render_ground, render_radiance
from .sensor import expose
from .terrain import Terrain, build_terrain

__all__ = ["render_session", "SessionTruth"]

log = logging.getLogger("simulator")
FORMAT = "stereo-session/1"


@dataclass(frozen=True)
class SessionTruth:
    """The drawn true values of one session (beyond the rig)."""

    kin: KinematicError
    control: Command
    window_command: tuple[float, float]
    control_height: float


# ----------------------------------------------------------------------------- helpers

def project_valid(cam: Camera, world_to_cam: Rigid, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) to true distorted pixels (N, 2).

    ``ok`` (N,) is True where the point is in front, inside the image and the
    distortion is invertible there (the pixel's ray goes back through the point).
    """
    Xc = world_to_cam.apply(np.atleast_2d(P))
    uv, front = cam.project_cam(Xc)
    ok = front & cam.inside(uv)
    xn, yn, inv_ok = cam.undistort(uv[:, 0], uv[:, 1])
    z = np.where(Xc[:, 2] > 1e-9, Xc[:, 2], 1e-9)
    back = np.hypot(xn - Xc[:, 0] / z, yn - Xc[:, 1] / z) * cam.fx < 1e-3
    return uv, ok & inv_ok & back


def _eye(cam_to_world: Rigid) -> np.ndarray:
    return cam_to_world.t


class _FlowDumper(yaml.SafeDumper):
    """YAML dumper writing short lists of numbers in flow style (``[1.0, 2.0, 3.0]``)."""


def _repr_list(dumper: yaml.SafeDumper, data: list):
    flow = len(data) <= 6 and all(isinstance(v, (int, float)) for v in data) or \
        (all(isinstance(v, list) for v in data) and len(data) <= 3)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowDumper.add_representer(list, _repr_list)


def dump_yaml(data: dict) -> str:
    """YAML text of the manifest, keys in insertion order, numeric lists inline."""
    return yaml.dump(data, Dumper=_FlowDumper, sort_keys=False, width=120)


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"cannot write {path}")


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            w.writerow([f"{v:.4f}" if isinstance(v, float) else v for v in r])


def _rim_points(center: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float, k: int = 12) -> np.ndarray:
    """(k, 3) points on a circle of ``radius`` about ``center`` in the plane spanned by unit a, b."""
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    return center + radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)


@dataclass(frozen=True)
class Sight:
    """What a camera sees of a scene split into raycasting scenes: the ground's (one for the
    whole session, its search structure built once) and the objects in front of it (small,
    built per test-object position or arm pose). A point is seen when the first hit along its
    ray is the point itself in each: as :meth:`World.visible` of one scene holding them all,
    whose first hit is the nearer of theirs, without building that scene's structure (most of
    it the ground's, ~1 M triangles) again for every position and pose."""

    worlds: tuple[World, ...]

    def visible(self, eye: np.ndarray, P: np.ndarray, tol_mm: float = 0.3) -> np.ndarray:
        """(N,) bool: surface points P (N, 3) are seen from ``eye`` (3,) (:meth:`World.visible`)."""
        ok = self.worlds[0].visible(eye, P, tol_mm)
        for w in self.worlds[1:]:
            ok &= w.visible(eye, P, tol_mm)
        return ok


def _visible_fractions(sight: Sight, cam: Camera, w2c: Rigid, eye: np.ndarray, pts: np.ndarray,
                       k: int) -> np.ndarray:
    """Per group of ``k`` consecutive points (n·k, 3) on a surface: the fraction both inside the
    image and unoccluded from ``eye`` (n,) (one ray cast for all groups)."""
    _, ok = project_valid(cam, w2c, pts)
    vis = sight.visible(eye, pts)
    return np.mean((ok & vis).reshape(-1, k), axis=1)


# ----------------------------------------------------------------------------- truth marks

def dot_marks(sight: Sight, scene: Scene, obj_to_world: Rigid, cam: Camera, cam_to_world: Rigid) -> list[list]:
    """Rows ``board,i,j,x,y,x_visible_frac`` of every dot whose centre is in the image and unoccluded."""
    w2c = cam_to_world.inv()
    eye = _eye(cam_to_world)
    rows = []
    for b in scene.test_object.boards:
        bw = board_world(b, obj_to_world)
        ij, P = bw.dot_centers()
        uv, ok = project_valid(cam, w2c, P)
        ok &= (eye - P) @ bw.n > 0
        ok &= sight.visible(eye, P)
        ks = np.nonzero(ok)[0]
        if len(ks) == 0:
            continue
        rims = np.concatenate([_rim_points(P[k], bw.u, bw.v, b.dots.diameter_mm / 2 + 1.0) for k in ks])
        fracs = _visible_fractions(sight, cam, w2c, eye, rims, len(rims) // len(ks))
        for k, frac in zip(ks, fracs):
            rows.append([b.name, int(ij[k, 0]), int(ij[k, 1]), float(uv[k, 0]), float(uv[k, 1]),
                         round(float(frac), 3)])
    return rows


def arm_marks(sight: Sight, scene: Scene, pskm_to_oskm: Rigid, cam: Camera, cam_to_world: Rigid) -> list[list]:
    """Rows ``mark,x,y,x_visible_frac`` of every arm mark whose centre is in the image and unoccluded."""
    w2c = cam_to_world.inv()
    eye = _eye(cam_to_world)
    rows = []
    for name, mk in scene.manipulator.marks_pskm_mm.items():
        n = pskm_to_oskm.apply_dir(np.asarray(mk.normal) / np.linalg.norm(mk.normal))
        up = pskm_to_oskm.apply_dir(np.asarray(mk.up) / np.linalg.norm(mk.up))
        right = np.cross(up, n)
        P = pskm_to_oskm.apply(np.asarray(mk.center, float))[None]
        uv, ok = project_valid(cam, w2c, P)
        if not (ok[0] and (eye - P[0]) @ n > 0 and sight.visible(eye, P)[0]):
            continue
        s = mk.size_mm / 2
        ring = np.array([P[0] + s * (a * right + c * up) for a in (-1, 0, 1) for c in (-1, 0, 1) if a or c])
        frac = float(_visible_fractions(sight, cam, w2c, eye, ring, len(ring))[0])
        rows.append([name, float(uv[0, 0]), float(uv[0, 1]), round(frac, 3)])
    return rows


# ----------------------------------------------------------------------------- survey

def surface_point(world: World, x: np.ndarray, y: np.ndarray, z_top: float = 2000.0) -> np.ndarray:
    """Top-most surface points (N, 3) above OSKM (x, y) by vertical ray casting (NaN z on a miss)."""
    o = np.stack([x, y, np.full(len(x), z_top)], 1)
    d = np.tile([0.0, 0.0, -1.0], (len(x), 1))
    t = world.cast(o, d)["t_hit"].astype(np.float64)
    return np.stack([x, y, z_top - t], 1)


def make_picks(world: World, scene: Scene, rig: Rig, light: Lighting, seed: int):
    """Operator picks on the survey pair.

    Returns
    -------
    rows : list of [id, kind, xl, yl, xr, yr] (true projection + N(0, noise) px)
    truth : {id: (3,) OSKM point}
    dem_rows : list of [id, kind, x, y] DEM picks and their truth in ``truth``
    """
    rng = rngmod.stream(seed, "picks")
    sv = scene.survey
    x0, x1 = sv.dem_x_mm
    y0, y1 = sv.dem_y_mm
    tid = world.index("terrain")
    cams = [(rig.left, rig.left_to_oskm), (rig.right, rig.right_to_oskm)]

    def usable(P: np.ndarray, need_lit: bool) -> np.ndarray:
        ok = np.isfinite(P[:, 2])
        for cam, c2w in cams:
            _, in_img = project_valid(cam, c2w.inv(), P)
            ok &= in_img & world.visible(c2w.t, P, tol_mm=0.2)
        if need_lit:
            ok &= ~world.occluded(P + np.array([0, 0, 0.05]), np.broadcast_to(light.sun_dir, P.shape))
        # keep picks on the terrain itself (not on the LAZMA box)
        r = world.cast(P + np.array([0, 0, 5.0]), np.tile([0, 0, -1.0], (len(P), 1)))
        ok &= r["geometry_ids"].astype(np.int64) == tid
        return ok

    def stratified(n: int, need_lit: bool, prefix: str, margin: float) -> list[tuple[str, np.ndarray]]:
        nx = int(np.ceil(np.sqrt(n * (x1 - x0) / (y1 - y0))))
        ny = int(np.ceil(n / nx))
        out = []
        cells = [(i, j) for j in range(ny) for i in range(nx)]
        order = rng.permutation(len(cells))
        for k in order:
            if len(out) >= n:
                break
            i, j = cells[k]
            for _ in range(20):
                x = x0 + margin + (i + rng.uniform()) * (x1 - x0 - 2 * margin) / nx
                y = y0 + margin + (j + rng.uniform()) * (y1 - y0 - 2 * margin) / ny
                P = surface_point(world, np.array([x]), np.array([y]))
                if usable(P, need_lit)[0]:
                    out.append((f"{prefix}{len(out) + 1:02d}", P[0]))
                    break
        return out

    targets = stratified(sv.n_targets, True, "T", 60.0)
    manual = stratified(sv.n_manual, False, "M", 10.0)
    rows, truth = [], {}
    for kind, items in (("target", targets), ("manual", manual)):
        for pid, P in items:
            uvl, _ = project_valid(rig.left, rig.left_to_oskm.inv(), P[None])
            uvr, _ = project_valid(rig.right, rig.right_to_oskm.inv(), P[None])
            nz = rng.normal(0.0, sv.pick_noise_px, 4)
            rows.append([pid, kind, float(uvl[0, 0] + nz[0]), float(uvl[0, 1] + nz[1]),
                         float(uvr[0, 0] + nz[2]), float(uvr[0, 1] + nz[3])])
            truth[pid] = (kind, P)
    dem_rows = []
    for k in range(sv.n_dem_targets):
        for _ in range(50):
            x = rng.uniform(x0 + 80, x1 - 80)
            y = rng.uniform(y0 + 80, y1 - 80)
            P = surface_point(world, np.array([x]), np.array([y]))
            r = world.cast(P + np.array([0, 0, 5.0]), np.array([[0, 0, -1.0]]))
            if np.isfinite(P[0, 2]) and int(r["geometry_ids"][0]) == tid:
                break
        pid = f"D{k + 1:02d}"
        dem_rows.append([pid, "target", round(float(x), 3), round(float(y), 3)])
        P = surface_point(world, np.array([round(float(x), 3)]), np.array([round(float(y), 3)]))
        truth[pid] = ("dem_target", P[0])
    return rows, truth, dem_rows


def dem_truth(world: World, scene: Scene) -> tuple[np.ndarray, dict]:
    """True surface heights (rows, cols) float32 on the truth grid (OSKM, mm) and its dem.json keys."""
    sv = scene.survey
    c = sv.truth_cell_mm
    nx = int(round((sv.dem_x_mm[1] - sv.dem_x_mm[0]) / c))
    ny = int(round((sv.dem_y_mm[1] - sv.dem_y_mm[0]) / c))
    xs = sv.dem_x_mm[0] + c / 2 + c * np.arange(nx)
    ys = sv.dem_y_mm[0] + c / 2 + c * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)
    Z = surface_point(world, X.ravel(), Y.ravel())[:, 2].reshape(ny, nx).astype(np.float32)
    meta = {"format": FORMAT, "origin_mm": [float(xs[0]), float(ys[0])], "cell_mm": float(c),
            "shape": [int(ny), int(nx)], "frame": "oskm"}
    return Z, meta


# ----------------------------------------------------------------------------- manifest

def _board_yaml(b) -> dict:
    return {
        "name": b.name,
        "origin_mm": [float(v) for v in b.origin_mm],
        "u_axis": [float(v) for v in b.u_axis],
        "v_axis": [float(v) for v in b.v_axis],
        "size_mm": [float(v) for v in b.size_mm],
        "dots": {"pitch_mm": float(b.dots.pitch_mm), "first_mm": [float(v) for v in b.dots.first_mm],
                 "count": [int(v) for v in b.dots.count], "diameter_mm": float(b.dots.diameter_mm)},
        "aruco": {"dictionary": b.aruco.dictionary, "markers": [
            {"id": int(m.id), "center_mm": [float(v) for v in m.center_mm], "size_mm": float(m.size_mm),
             "rotation_deg": float(m.rotation_deg)} for m in b.aruco.markers]},
    }


def manifest(scene: Scene, session_id: str, rig: Rig, st: SessionTruth, roi: list[int] | None) -> dict:
    """The ``session.yaml`` content (spec keys only)."""
    m = scene.manipulator
    poses = scene.registration_poses[: scene.registration_limit]
    lz: dict = {"control_command": {"az_deg": st.control.az_deg, "r_mm": st.control.r_mm, "h_mm": st.control.h_mm}}
    if roi is not None:
        lz["gzu_roi_px"] = roi
    out = {
        "format": FORMAT,
        "id": session_id,
        "description": scene.description or f"simulated session {session_id}",
        "cameras": {"left": rig.left_nominal.to_json(), "right": rig.right_nominal.to_json()},
        "rig_nominal": {"left_to_right": rig.left_to_right_nominal.to_json()},
        "test_object": {"boards": [_board_yaml(b) for b in scene.test_object.boards]},
        "manipulator": {
            "marks_pskm_mm": {k: {"id": int(v.id), "center": [float(x) for x in v.center],
                                  "normal": [float(x) for x in v.normal], "up": [float(x) for x in v.up],
                                  "size_mm": float(v.size_mm)} for k, v in m.marks_pskm_mm.items()},
            "dictionary": m.dictionary,
            "gzu_center_pskm_mm": [float(v) for v in m.gzu_center_pskm_mm],
            "gzu_top_pskm_mm": [float(v) for v in m.gzu_top_pskm_mm],
            "limits": {k: [float(v[0]), float(v[1])] for k, v in m.limits.items()},
        },
        "calibration": {"positions": list(scene.test_object.positions),
                        "reference_position": scene.test_object.reference_position},
        "registration": {"poses": [{"name": p.name, "az_deg": float(p.az_deg), "r_mm": float(p.r_mm),
                                    "h_mm": float(p.h_mm)} for p in poses]},
        "survey": {"picks": "survey/picks.csv",
                   "dem": {"x_mm": [float(v) for v in scene.survey.dem_x_mm],
                           "y_mm": [float(v) for v in scene.survey.dem_y_mm],
                           "cell_mm": float(scene.survey.dem_cell_mm)}},
        "lazma": lz,
        "requirements": {"target_error_mm": float(scene.requirements.target_error_mm),
                         "lazma_error_mm": float(scene.requirements.lazma_error_mm)},
    }
    return out


def bsk_to(rig: Rig, left_to_x: Rigid) -> Rigid:
    """``bsk_to_<x>`` from the true rig: origin at the left centre, X towards the right centre."""
    l2r = rig.left_to_right
    c_r = l2r.inv().t  # right centre in the left frame
    X = c_r / np.linalg.norm(c_r)
    Y = np.cross([0.0, 0.0, 1.0], X)
    Y /= np.linalg.norm(Y)
    Z = np.cross(X, Y)
    bsk_to_left = Rigid(np.stack([X, Y, Z], 1), np.zeros(3), "bsk", "left")
    return (left_to_x @ bsk_to_left)


# ----------------------------------------------------------------------------- main entry

def _draw_truth(scene: Scene, seed: int, truth_seed: int | None = None) -> SessionTruth:
    rk = rngmod.stream(seed if truth_seed is None else truth_seed, "kinematics")
    kin = KinematicError(draw(scene.manipulator.kinematic_error.r_scale, rk),
                         draw(scene.manipulator.kinematic_error.dr_mm, rk))
    rl = rngmod.stream(seed, "lazma")
    az_w, r_w = lazma_window_command(scene.lazma)
    h = scene.lazma.window_center_oskm_mm[2] + scene.lazma.clearance_mm
    control = Command(az_deg=round(az_w + draw(scene.lazma.control_daz_deg, rl), 3),
                      r_mm=round(r_w + draw(scene.lazma.control_dr_mm, rl), 2), h_mm=round(h, 2))
    return SessionTruth(kin, control, (az_w, r_w), h)


_SERIES_GROUND: dict[str, tuple[Terrain, dict[str, GroundBase], World]] = {}
"""The last series session's terrain, ground renders (by :func:`_camera_key`) and the ground's
raycasting scene (its search structure built once for the series), in this process:
the sessions of a series (``history`` scenes, bench/history_series.py) are rendered in turn, and one
whose true terrain and camera equal the previous one's takes them from here (the same arrays the
render would make: a ground render depends only on the key's inputs). A lone session keeps nothing."""
_SERIES_BASES = 4
"""At most this many ground renders kept (two sessions' two cameras; 33 MB each at 1024²)."""


def _ground_key(sc: Scene, truth_seed: int) -> str:
    """Hash of everything the terrain and the ground's objects and light depend on."""
    parts = [sc.terrain.model_dump(mode="json"), [b.model_dump(mode="json") for b in sc.test_object.blobs],
             sc.lazma.model_dump(mode="json"), sc.sun.model_dump(mode="json"),
             sc.image.model_dump(mode="json"), int(truth_seed)]
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _camera_key(cam: Camera, c2w: Rigid) -> str:
    """Hash of a true camera (intrinsics, distortion, pose in OSKM) as rendered."""
    h = hashlib.sha256(repr((cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)).encode())
    for a in (cam.dist, c2w.R, c2w.t):
        h.update(np.ascontiguousarray(a, float).tobytes())
    return h.hexdigest()


def render_session(scene: str | Path, out_dir: Path, seed: int | None = None,
                   session_id: str | None = None) -> Path:
    """Render one complete session folder.

    Parameters
    ----------
    scene : a scene name (``sample_sessions/<name>/scene.yaml``) or a path to a scene.yaml
    out_dir : the session folder to write (created; existing files are overwritten)
    seed : overrides the scene's seed (all randomness derives from it)
    session_id : overrides the session id (default: the scene id, suffixed ``-s<seed>`` when
        the seed is overridden)

    Returns
    -------
    Path of the session folder.
    """
    t_start = time.perf_counter()
    sc = load_scene(scene)
    seed = sc.seed if seed is None else int(seed)
    sid = session_id or (sc.id if seed == sc.seed else f"{sc.id}-s{seed}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hist = sc.history
    truth_seed = seed if hist is None else hist.truth_seed
    rig = build_rig(sc, truth_seed)
    st = _draw_truth(sc, seed, truth_seed)
    if hist is not None:
        rig = change_rig(rig, hist.change)
        st = SessionTruth(change_kinematics(st.kin, hist.change), st.control, st.window_command, st.control_height)
    light = Lighting(sun_direction(sc.sun.azimuth_deg, sc.sun.elevation_deg), sc.sun.irradiance, sc.sun.ambient)
    t0 = time.perf_counter()
    gkey = _ground_key(sc, truth_seed)
    terrain: Terrain
    known: dict[str, GroundBase]
    if hist is not None and gkey in _SERIES_GROUND:
        terrain, known, ground_world = _SERIES_GROUND[gkey]
        log.info("terrain of the previous series session (the same true terrain)")
    else:
        terrain, known = build_terrain(sc.terrain, rngmod.stream(truth_seed, "terrain"), sc.test_object.blobs), {}
        log.info("terrain built in %.1f s", time.perf_counter() - t0)
        ground = [SceneObject("terrain", terrain.mesh(), terrain.albedo, smooth=True)]
        ground += lazma_objects(sc.lazma, sc.terrain.base_z_mm)
        ground_world = World(ground)   # one search structure: the ground renders, the survey, the truth marks
        _SERIES_GROUND.clear()
        if hist is not None:
            _SERIES_GROUND[gkey] = (terrain, known, ground_world)
    s = sc.image.supersample
    cams = {"left": (rig.left, rig.left_to_oskm), "right": (rig.right, rig.right_to_oskm)}

    bases: dict[str, GroundBase] = {}

    def ground_base(side: str) -> GroundBase:
        """The ground alone through one camera, rendered on first use (it stands still all session;
        a series session takes it from the previous one when its true camera is the same)."""
        if side not in bases:
            cam, c2w = cams[side]
            ck = _camera_key(cam, c2w)
            if ck in known:
                log.info("the ground through the %s camera from the previous series session", side)
            else:
                t1 = time.perf_counter()
                known[ck] = render_ground(ground_world, light, cam, c2w, s, sc.image.row_chunk,
                                          adaptive=sc.image.adaptive, contrast=sc.image.edge_contrast)
                log.info("rendered the ground through the %s camera in %.1f s", side, time.perf_counter() - t1)
                while len(known) > _SERIES_BASES:
                    known.pop(next(iter(known)))
            bases[side] = known[ck]
        return bases[side]

    def shoot(world: World | Layers, alone: World | None, names: dict[str, str]) -> None:
        """Render and write one image per camera side of ``world``: the ground with the objects of
        ``alone`` (their world, None: the ground alone) in front; ``names`` maps side -> relative path."""
        for side, rel in names.items():
            cam, c2w = cams[side]
            t1 = time.perf_counter()
            base = ground_base(side)
            rad = base.img if alone is None else render_radiance(
                world, light, cam, c2w, s, sc.image.row_chunk, adaptive=sc.image.adaptive,
                contrast=sc.image.edge_contrast, base=base, parts=alone)
            img = expose(rad, sc.effects, rngmod.stream(seed, f"noise:{rel}"), sc.image.bit_depth)
            _write_png(out / rel, img)
            log.info("rendered %s in %.1f s", rel, time.perf_counter() - t1)

    def pair(folder: str) -> dict[str, str]:
        return {"left": f"{folder}/left.png", "right": f"{folder}/right.png"}

    # --- calibration
    frames: dict[str, Rigid] = {}
    osk_to_oskm = placed_pose(sc.test_object.positions[sc.test_object.reference_position], "osk")
    for pos, pp in sc.test_object.positions.items():
        p2w = placed_pose(pp, pos)
        frames[f"{pos}_to_osk"] = (osk_to_oskm.inv() @ p2w).named(pos, "osk")
        parts = board_objects(sc.test_object, p2w)
        alone = World(parts)
        world = Layers(ground_world, alone)
        if sc.calibration_images:
            shoot(world, alone, pair(f"calibration/{pos}"))
        for side, (cam, c2w) in cams.items():
            rows = dot_marks(Sight((ground_world, alone)), sc, p2w, cam, c2w)
            _write_csv(out / "truth" / "marks" / f"calibration/{pos}/{side}.png.csv",
                       ["board", "i", "j", "x", "y", "x_visible_frac"], rows)
    # --- registration
    reg_truth = {}
    for pose in sc.registration_poses[: sc.registration_limit]:
        G = actual_gzu_point(pose, st.kin)
        parts, p2o = arm_objects(sc.manipulator, pose.az_deg, G, seed)
        alone = World(parts)
        world = Layers(ground_world, alone)
        if sc.registration_images:
            shoot(world, alone, pair(f"registration/{pose.name}"))
        for side, (cam, c2w) in cams.items():
            rows = arm_marks(Sight((ground_world, alone)), sc, p2o, cam, c2w)
            _write_csv(out / "truth" / "marks" / f"registration/{pose.name}/{side}.png.csv",
                       ["mark", "x", "y", "x_visible_frac"], rows)
        reg_truth[pose.name] = {"gzu_center_oskm_mm": G.tolist(), "pskm_to_oskm": p2o.to_json()}
    # --- survey
    world = ground_world
    truth_pts: dict = {}
    if sc.render_survey:
        shoot(world, None, pair("survey"))
        rows, truth_pts, dem_rows = make_picks(world, sc, rig, light, seed)
        _write_csv(out / "survey" / "picks.csv", ["id", "kind", "x_left", "y_left", "x_right", "y_right"], rows)
        _write_csv(out / "survey" / "dem_picks.csv", ["id", "kind", "x_oskm", "y_oskm"], dem_rows)
        Z, meta = dem_truth(world, sc)
        (out / "truth").mkdir(parents=True, exist_ok=True)
        tifffile.imwrite(out / "truth" / "dem_truth.tif", Z)
        meta["session_id"] = sid
        (out / "truth" / "dem_truth.json").write_text(json.dumps(meta, indent=1) + "\n")
    # --- LAZMA-LR
    roi = None
    lz_truth = {}
    if sc.render_lazma:
        wc = np.asarray(sc.lazma.window_center_oskm_mm, float)
        ref_point = np.array([wc[0], wc[1], st.control_height])
        ctl_point = actual_gzu_point(st.control, st.kin)
        for tag, az, G in (("reference", st.window_command[0], ref_point), ("control", st.control.az_deg, ctl_point)):
            parts, p2o = arm_objects(sc.manipulator, az, G, seed)
            alone = World(parts)
            shoot(Layers(ground_world, alone), alone, {"left": f"lazma/{tag}_left.png"})
            top = p2o.apply(np.asarray(sc.manipulator.gzu_top_pskm_mm, float))
            lz_truth[tag] = {"gzu_center_oskm_mm": G.tolist(), "gzu_top_oskm_mm": top.tolist(),
                             "pskm_to_oskm": p2o.to_json(), "az_deg": float(az)}
            if tag == "reference":
                roi = gzu_roi(sc, p2o, rig)
        r_final = (st.window_command[1] - st.kin.dr_mm) / st.kin.r_scale
        lz_truth["offset_oskm_mm"] = (ctl_point[:2] - wc[:2]).tolist()
        lz_truth["ideal_final_command"] = {"az_deg": st.window_command[0], "r_mm": float(r_final),
                                           "h_mm": st.control.h_mm}
    # --- manifest and truth
    man = manifest(sc, sid, rig, st, roi)
    if hist is not None and hist.taken_at is not None:
        man = {**{k: man[k] for k in ("format", "id", "description")}, "taken_at": hist.taken_at, **man}
    (out / "session.yaml").write_text(dump_yaml(man))
    osk_to_left = (rig.left_to_oskm.inv() @ osk_to_oskm).named("osk", "left")
    osk_to_right = (rig.right_to_oskm.inv() @ osk_to_oskm).named("osk", "right")
    truth = {
        "format": FORMAT,
        "session_id": sid,
        "cameras": {"left": rig.left.to_json(), "right": rig.right.to_json()},
        "left_to_right": rig.left_to_right.to_json(),
        "osk_to_left": osk_to_left.to_json(),
        "osk_to_right": osk_to_right.to_json(),
        **{k: v.to_json() for k, v in frames.items()},
        "osk_to_oskm": osk_to_oskm.to_json(),
        "bsk_to_osk": bsk_to(rig, osk_to_left.inv()).to_json(),
        "baseline_mm": float(np.linalg.norm(rig.left_to_right.t)),
        "targets": {k: {"xyz_oskm": [float(v) for v in P], "source": "dem" if kind == "dem_target" else "picks"}
                    for k, (kind, P) in truth_pts.items() if kind in ("target", "dem_target")},
        "manual": {k: {"xyz_oskm": [float(v) for v in P]} for k, (kind, P) in truth_pts.items() if kind == "manual"},
        "kinematic_error": {"r_scale": st.kin.r_scale, "dr_mm": st.kin.dr_mm},
        "lazma_window_center_oskm_mm": [float(v) for v in sc.lazma.window_center_oskm_mm],
        "left_to_oskm": rig.left_to_oskm.to_json(),
        "right_to_oskm": rig.right_to_oskm.to_json(),
        "registration": reg_truth,
        "lazma": lz_truth,
        "sun_dir_oskm": light.sun_dir.tolist(),
        "seed": seed,
    }
    if hist is not None:
        truth["history"] = {"truth_seed": hist.truth_seed, "change": hist.change.model_dump(mode="json")}
    (out / "truth" / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    log.info("session %s rendered in %.1f s -> %s", sid, time.perf_counter() - t_start, out)
    return out


def gzu_roi(scene: Scene, pskm_to_oskm: Rigid, rig: Rig, margin: int = 3) -> list[int]:
    """Inclusive pixel box ``[x0, y0, x1, y1]`` of the GZU box in the left image (true projection)."""
    m = scene.manipulator
    g = np.asarray(m.gzu_center_pskm_mm, float)
    top = np.asarray(m.gzu_top_pskm_mm, float)
    gx, gy = m.gzu_size_mm
    corners = np.array([[g[0] + a * gx / 2, g[1] + b * gy / 2, z] for a in (-1, 1) for b in (-1, 1)
                        for z in (g[2], top[2])])
    uv, _ = rig.left.project_cam(rig.left_to_oskm.inv().apply(pskm_to_oskm.apply(corners)))
    x0, y0 = np.floor(uv.min(0)).astype(int) - margin
    x1, y1 = np.ceil(uv.max(0)).astype(int) + margin
    W, H = rig.left.width, rig.left.height
    return [int(np.clip(x0, 0, W - 1)), int(np.clip(y0, 0, H - 1)), int(np.clip(x1, 0, W - 1)),
            int(np.clip(y1, 0, H - 1))]
