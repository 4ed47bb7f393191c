"""The bench: cameras, test object, manipulator and LAZMA-LR placed in OSKM.

World frame = OSKM (fixed manipulator frame, Z up, origin on the azimuth
axis at h = 0). Everything the renderer draws is built here from a
:class:`~simulator.config.Scene` and already-drawn random values.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rng as rngmod
from .config import Board, Command, LazmaCfg, ManipulatorCfg, PlacedPose, RigChange, Scene, TestObjectCfg, draw
from .geometry import Camera, Rigid, rot_x, rot_y, rot_z
from .meshes import box, cylinder
from .prints import BoxTexture, Constant, GzuPainted, GzuTop, Marker, PlanarPrint, marker_bits
from .render import SceneObject
from .terrain import _noise_image

__all__ = [
    "BoardWorld",
    "LazmaTop",
    "lazma_window_command",
    "sun_direction",
    "Rig",
    "KinematicError",
    "build_rig",
    "change_rig",
    "change_kinematics",
    "placed_pose",
    "board_objects",
    "board_world",
    "arm_objects",
    "pskm_pose",
    "actual_gzu_point",
    "lazma_objects",
    "gzu_texture",
]


@dataclass(frozen=True)
class Rig:
    """True and nominal stereo cameras.

    Attributes
    ----------
    left, right : true cameras (intrinsics, distortion)
    left_nominal, right_nominal : nominal cameras written to session.yaml
    left_to_oskm, right_to_oskm : true camera poses (camera frame -> OSKM)
    left_to_right_nominal : nominal relative orientation
    """

    left: Camera
    right: Camera
    left_nominal: Camera
    right_nominal: Camera
    left_to_oskm: Rigid
    right_to_oskm: Rigid
    left_to_right_nominal: Rigid

    @property
    def left_to_right(self) -> Rigid:
        """True relative orientation, left camera -> right camera."""
        return (self.right_to_oskm.inv() @ self.left_to_oskm).named("left", "right")


@dataclass(frozen=True)
class KinematicError:
    """Radial error of the arm: the GZU goes to radius ``r*r_scale + dr_mm``."""

    r_scale: float
    dr_mm: float


def _mount(yaw: float, depression: float) -> np.ndarray:
    """Camera-to-OSKM rotation (3, 3) for a camera looking at azimuth ``yaw`` and ``depression`` (deg)."""
    a, d = np.radians(yaw), np.radians(depression)
    z = np.array([np.sin(a) * np.cos(d), np.cos(a) * np.cos(d), -np.sin(d)])
    x = np.array([np.cos(a), -np.sin(a), 0.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _small_rotation(rng: np.random.Generator, value) -> np.ndarray:
    """Rotation (3, 3) made of three independent small angles, each drawn from ``value`` (deg)."""
    ang = [draw(value, rng) for _ in range(3)]
    return rot_x(ang[0]) @ rot_y(ang[1]) @ rot_z(ang[2])


def build_rig(scene: Scene, seed: int) -> Rig:
    """Nominal rig from ``scene.rig`` and true cameras drawn from the seed's "rig" stream."""
    rng = rngmod.stream(seed, "rig")
    c = scene.cameras
    img = scene.image
    nom = Camera(img.width, img.height, c.nominal.fx, c.nominal.fy, c.nominal.cx, c.nominal.cy, np.zeros(5))
    trues = []
    for t in (c.left_true, c.right_true):
        fx = c.nominal.fx * draw(t.fx_rel, rng)
        fyr = draw(t.fy_rel, rng)
        fy = fx * c.nominal.fy / c.nominal.fx if t.fy_equals_fx else c.nominal.fy * fyr
        cx = c.nominal.cx + draw(t.dcx_px, rng)
        cy = c.nominal.cy + draw(t.dcy_px, rng)
        dist = np.array([draw(v, rng) for v in t.dist])
        trues.append(Camera(img.width, img.height, fx, fy, cx, cy, dist))
    r = scene.rig
    R0 = _mount(r.yaw_deg, r.depression_deg)
    x = R0[:, 0]
    C = np.asarray(r.center_oskm_mm, float)
    Cl, Cr = C - x * r.baseline_mm / 2, C + x * r.baseline_mm / 2
    Rl = R0 @ rot_y(r.convergence_deg / 2)
    Rr = R0 @ rot_y(-r.convergence_deg / 2)
    l_nom = Rigid(Rl, Cl, "left", "oskm")
    r_nom = Rigid(Rr, Cr, "right", "oskm")
    l2r_nom = (r_nom.inv() @ l_nom).named("left", "right")
    Rl_t = Rl @ _small_rotation(rng, r.left_rot_err_deg)
    Rr_t = Rr @ _small_rotation(rng, r.right_rot_err_deg)
    Cr_t = Cr + np.array([draw(r.baseline_err_mm, rng) for _ in range(3)])
    return Rig(trues[0], trues[1], nom, nom, Rigid(Rl_t, Cl, "left", "oskm"),
               Rigid(Rr_t, Cr_t, "right", "oskm"), l2r_nom)


def _rot3(deg: tuple[float, float, float]) -> np.ndarray:
    return rot_x(deg[0]) @ rot_y(deg[1]) @ rot_z(deg[2])


def _camera_change(cam: Camera, f_rel: float, dc: tuple[float, float]) -> Camera:
    return Camera(cam.width, cam.height, cam.fx * (1 + f_rel), cam.fy * (1 + f_rel), cam.cx + dc[0],
                  cam.cy + dc[1], cam.dist)


def change_rig(rig: Rig, ch: RigChange) -> Rig:
    """The true rig moved by a series change (nominal cameras and nominal rig unchanged)."""
    left = _camera_change(rig.left, ch.left_f_rel, ch.left_dc_px)
    right = _camera_change(rig.right, ch.right_f_rel, ch.right_dc_px)
    Rl = rig.left_to_oskm.R @ _rot3(ch.left_rot_deg)
    Rr = rig.right_to_oskm.R @ _rot3(ch.right_rot_deg)
    Cl = rig.left_to_oskm.t
    Cr = rig.right_to_oskm.t + np.asarray(ch.right_shift_mm, float)
    M = _rot3(ch.rig_rot_deg)
    mid = (Cl + Cr) / 2
    shift = np.asarray(ch.rig_shift_mm, float)
    l2o = Rigid(M @ Rl, mid + M @ (Cl - mid) + shift, "left", "oskm")
    r2o = Rigid(M @ Rr, mid + M @ (Cr - mid) + shift, "right", "oskm")
    return Rig(left, right, rig.left_nominal, rig.right_nominal, l2o, r2o, rig.left_to_right_nominal)


def change_kinematics(kin: KinematicError, ch: RigChange) -> KinematicError:
    """The arm's radial error moved by a series change."""
    return KinematicError(kin.r_scale * (1 + ch.arm_r_scale_rel), kin.dr_mm + ch.arm_dr_mm)


def placed_pose(p: PlacedPose, src: str, dst: str = "oskm") -> Rigid:
    """``src_to_dst`` of a placed pose: ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``t = origin``."""
    R = rot_z(p.yaw_deg) @ rot_y(p.pitch_deg) @ rot_x(p.roll_deg)
    return Rigid(R, np.asarray(p.origin_oskm_mm, float), src, dst)


@dataclass(frozen=True)
class BoardWorld:
    """A board placed in the world: origin, unit u, v, normal (3,) in OSKM."""

    board: Board
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    n: np.ndarray

    def dot_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Dot indices (K, 2) (i along u, j along v) and 3-D centres (K, 3), OSKM mm."""
        d = self.board.dots
        ii, jj = np.meshgrid(np.arange(d.count[0]), np.arange(d.count[1]), indexing="ij")
        ij = np.stack([ii.ravel(), jj.ravel()], 1)
        uv = np.asarray(d.first_mm) + d.pitch_mm * ij
        return ij, self.origin + uv[:, :1] * self.u + uv[:, 1:] * self.v


def board_world(board: Board, obj_to_world: Rigid) -> BoardWorld:
    """Place a board (defined in the test-object frame) with the object pose."""
    u = obj_to_world.apply_dir(np.asarray(board.u_axis, float))
    v = obj_to_world.apply_dir(np.asarray(board.v_axis, float))
    n = np.cross(u, v)
    return BoardWorld(board, obj_to_world.apply(np.asarray(board.origin_mm, float)), u, v, n / np.linalg.norm(n))


def board_objects(cfg: TestObjectCfg, obj_to_world: Rigid) -> list[SceneObject]:
    """Solid, printed boards and the occluder rods of the test object at one position."""
    out = []
    for b in cfg.boards:
        bw = board_world(b, obj_to_world)
        su, sv = b.size_mm
        th = cfg.thickness_mm
        center = bw.origin + bw.u * su / 2 + bw.v * sv / 2 - bw.n * th / 2
        mesh = box(center, np.stack([bw.u, bw.v, bw.n], 1), np.array([su, sv, th]))
        d = b.dots
        markers = tuple(Marker(tuple(m.center_mm), m.size_mm, marker_bits(b.aruco.dictionary, m.id), m.rotation_deg)
                        for m in b.aruco.markers)
        pr = PlanarPrint(bw.origin, bw.u, bw.v, tuple(b.size_mm),
                         (d.first_mm[0], d.first_mm[1], d.pitch_mm, d.count[0], d.count[1], d.diameter_mm / 2),
                         markers, cfg.white, cfg.black, cfg.side_albedo)
        out.append(SceneObject(f"board:{b.name}", mesh, pr, piecewise=True))
    for k, rod in enumerate(cfg.occluders):
        m = cylinder(obj_to_world.apply(np.asarray(rod.p0_mm)), obj_to_world.apply(np.asarray(rod.p1_mm)),
                     rod.radius_mm, 32)
        out.append(SceneObject(f"occluder:{k}", m, Constant(rod.albedo), piecewise=True))
    return out


def actual_gzu_point(cmd: Command, err: KinematicError | None) -> np.ndarray:
    """Where the GZU centre really goes for a command (OSKM, mm); ``err=None``: exactly commanded."""
    r = cmd.r_mm if err is None else cmd.r_mm * err.r_scale + err.dr_mm
    a = np.radians(cmd.az_deg)
    return np.array([r * np.sin(a), r * np.cos(a), cmd.h_mm])


def pskm_pose(az_deg: float, gzu_point: np.ndarray, m: ManipulatorCfg) -> Rigid:
    """``pskm_to_oskm`` of the design pose: +Y radial at ``az_deg``, GZU centre at ``gzu_point``."""
    R = rot_z(-az_deg)
    return Rigid(R, np.asarray(gzu_point, float) - R @ np.asarray(m.gzu_center_pskm_mm, float), "pskm", "oskm")


def gzu_texture(seed: int, size_xy: tuple[float, float], cell: float = 0.25) -> tuple[np.ndarray, float]:
    """A fixed high-contrast random texture (H, W) for the GZU top (rows along +y), and its texel size."""
    rng = rngmod.stream(seed, "gzu_texture")
    shape = (int(size_xy[1] / cell) + 3, int(size_xy[0] / cell) + 3)
    t = sum(a * _noise_image(rng, shape, cell, c) for c, a in ((12.0, 1.0), (4.0, 0.8), (1.5, 0.5)))
    t = 0.5 + 0.4 * np.tanh(1.2 * t)
    return t.astype(np.float32), cell


def arm_objects(m: ManipulatorCfg, az_deg: float, gzu_point: np.ndarray, seed: int) -> tuple[list[SceneObject], Rigid]:
    """The arm in its design pose for a GZU centre position (OSKM), and its ``pskm_to_oskm``.

    Parts (PSKM, origin at the wrist when ``gzu_center_pskm_mm`` = (0, 0, −300)): a mast on the
    azimuth axis, a horizontal boom from the mast to the wrist, a wrist block, a crossbar and posts
    carrying the mark plates, a vertical link down to the GZU box whose top face is textured.
    """
    T = pskm_pose(az_deg, gzu_point, m)
    R, t = T.R, T.t
    g = np.asarray(m.gzu_center_pskm_mm, float)
    top = np.asarray(m.gzu_top_pskm_mm, float)
    r_act = float(np.hypot(*(t[:2])))

    def wbox(c, size, axes=np.eye(3)):
        return box(R @ np.asarray(c, float) + t, R @ axes, np.asarray(size, float))

    grey = Constant(0.55)
    parts: list[SceneObject] = []
    # mast on the azimuth axis (OSKM), boom along -Y of PSKM back to the axis
    parts.append(SceneObject("arm:mast", cylinder([0, 0, t[2] - 60], [0, 0, m.mast_top_z_mm], 45), Constant(0.5),
                             piecewise=True))
    parts.append(SceneObject("arm:boom", wbox([0, (-r_act + 25) / 2, 0], [40, r_act + 25, 40]), grey, piecewise=True))
    parts.append(SceneObject("arm:wrist", wbox([0, 0, 0], [60, 60, 60]), grey, piecewise=True))
    parts.append(SceneObject("arm:crossbar", wbox([0, 0, 40], [260, 30, 20]), grey, piecewise=True))
    parts.append(SceneObject("arm:link", cylinder(R @ np.array([0, 0, -30.0]) + t, R @ top + t, m.stem_radius_mm), grey,
                             piecewise=True))
    gx, gy = m.gzu_size_mm
    hz = top[2] - g[2]
    if m.gzu_pattern == "random":
        gtex, cell = gzu_texture(seed, (gx, gy))
        gz = GzuTop(R.T, -R.T @ t, top[2], gtex, -gx / 2, -gy / 2, cell)
    else:
        gz = GzuPainted(R.T, -R.T @ t, (float(g[0]), float(g[1]), float(g[2])), (gx, gy, hz), m.gzu_pattern,
                        n_sectors=m.gzu_sectors)
    parts.append(SceneObject("arm:gzu", wbox([g[0], g[1], g[2] + hz / 2], [gx, gy, hz]), gz))
    for i, br in enumerate(m.brackets):
        lo = min(min(br.center_pskm_mm), 0.0) - max(br.size_mm) - 10
        hi = max(max(br.center_pskm_mm), 0.0) + max(br.size_mm) + 10
        tex, cell = gzu_texture(seed + 101 * (i + 1), (hi - lo, hi - lo), cell=0.5)
        tex = (0.5 + (tex - 0.5) * br.albedo_contrast / 0.4).astype(np.float32)
        parts.append(SceneObject(f"arm:bracket{i}", wbox(br.center_pskm_mm, br.size_mm),
                                 BoxTexture(R.T, -R.T @ t, tex, lo, cell)))
    for name, mk in m.marks_pskm_mm.items():
        n = np.asarray(mk.normal, float)
        n /= np.linalg.norm(n)
        up = np.asarray(mk.up, float)
        up /= np.linalg.norm(up)
        right = np.cross(up, n)
        c = np.asarray(mk.center, float)
        side = mk.size_mm + 12
        parts.append(SceneObject(
            f"mark:{name}", wbox(c - n * 2, [side, side, 4], np.stack([right, up, n], 1)),
            PlanarPrint(R @ (c - right * side / 2 - up * side / 2) + t, R @ right, R @ up, (side, side), None,
                        (Marker((side / 2, side / 2), mk.size_mm, marker_bits(m.dictionary, mk.id)),),
                        0.85, 0.04, 0.5), piecewise=True))
        if c[2] > 80:  # a post from the crossbar up to the plate's back
            back = c - n * 6
            parts.append(SceneObject(f"post:{name}", wbox([back[0], back[1], (50 + back[2]) / 2],
                                                          [16, 16, back[2] - 50]), grey, piecewise=True))
    return parts, T


@dataclass(frozen=True)
class LazmaTop:
    """LAZMA-LR box albedo: grey, with a dark round receiving window in a bright ring on the top face."""

    center: np.ndarray
    radius: float
    top_z: float

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        out = np.full(len(P), 0.6)
        top = (np.abs(P[:, 2] - self.top_z) < 0.05) & (N[:, 2] > 0.9)
        rho = np.hypot(P[:, 0] - self.center[0], P[:, 1] - self.center[1])
        out[top & (rho <= self.radius + 5)] = 0.9
        out[top & (rho <= self.radius)] = 0.08
        return out


def lazma_objects(cfg: LazmaCfg, ground_z: float) -> list[SceneObject]:
    """The LAZMA-LR box standing on the ground, its top face at the window centre's height."""
    c = np.asarray(cfg.window_center_oskm_mm, float)
    bottom = ground_z - 150
    h = c[2] - bottom
    mesh = box([c[0], c[1], bottom + h / 2], rot_z(cfg.box_yaw_deg), [cfg.box_size_mm[0], cfg.box_size_mm[1], h])
    return [SceneObject("lazma", mesh, LazmaTop(c, cfg.window_radius_mm, c[2]), piecewise=True)]


def lazma_window_command(cfg: LazmaCfg) -> tuple[float, float]:
    """(az_deg, r_mm) that nominally puts the GZU over the window centre."""
    c = cfg.window_center_oskm_mm
    return float(np.degrees(np.arctan2(c[0], c[1]))), float(np.hypot(c[0], c[1]))


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector (3,) towards the sun in OSKM (azimuth from +Y towards +X)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])

