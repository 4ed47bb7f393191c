"""A small synthetic stereo scene for the dense-matching and DEM tests: a textured height
field (a hill and a steep rock that casts a shadow and hides ground from one camera),
ray-cast with open3d from two converging cameras, with known geometry everywhere.

World frame = OSKM (Z up). ``osk_to_oskm`` is a fixed non-trivial transform so that the
frame chain of the pipeline is exercised.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.geometry import Camera, Transform, rot_z_deg


@dataclass(frozen=True)
class SyntheticPair:
    left: np.ndarray              # (H, W) float32 [0, 1]
    right: np.ndarray
    cam: Camera                   # both cameras
    osk_to_left: Transform
    osk_to_right: Transform
    osk_to_oskm: Transform
    sun_dir: np.ndarray

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return surface_height(x, y)


ROCK = (120.0, 850.0, 45.0, 35.0)     # x, y, radius, height (mm)


def surface_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True OSKM height (mm) of the synthetic surface."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z = -750.0 + 25.0 * np.exp(-((x + 150) ** 2 + (y - 800) ** 2) / (2 * 120.0 ** 2))
    z += 4.0 * np.sin(x / 70.0) * np.cos(y / 90.0)
    rx, ry, rr, rh = ROCK
    rho2 = ((x - rx) ** 2 + (y - ry) ** 2) / rr ** 2
    z += rh * np.clip(1 - rho2, 0, None) ** 0.5
    return z


def _camera_pose(center: np.ndarray, yaw_deg: float, depression_deg: float, toe_deg: float) -> Transform:
    a, d = np.radians(yaw_deg + toe_deg), np.radians(depression_deg)
    z = np.array([np.sin(a) * np.cos(d), np.cos(a) * np.cos(d), -np.sin(d)])
    x = np.array([np.cos(a), -np.sin(a), 0.0])
    y = np.cross(z, x)
    R_cam_to_world = np.stack([x, y, z], 1)
    return Transform(R_cam_to_world, center, "cam", "oskm")


def _albedo_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    tex = np.zeros(shape, np.float32)
    for cell, amp in [(60.0, 0.15), (12.0, 0.2), (3.0, 0.25), (1.0, 0.2)]:
        small = (max(2, int(shape[0] / cell)), max(2, int(shape[1] / cell)))
        n = rng.normal(0, 1, small).astype(np.float32)
        tex += amp * cv2.resize(n, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(0.35 * (1 + tex), 0.03, 0.9)


def render_pair(size: int = 512, seed: int = 3, supersample: int = 2, sun_elevation_deg: float = 25.0,
                noise: float = 0.002, dist: tuple[float, ...] = (-0.05, 0.01, 0, 0, 0)) -> SyntheticPair:
    """Render the synthetic pair (``size``² px, the fixed bench-like geometry)."""
    rng = np.random.default_rng(seed)
    f = 0.7 * size
    cam = Camera(size, size, f, f, (size - 1) / 2, (size - 1) / 2, np.asarray(dist, float))
    centre = np.array([0.0, 100.0, 250.0])
    base = _camera_pose(centre, 0.0, 48.0, 0.0)
    xaxis = base.R[:, 0]
    l2w = _camera_pose(centre - 100 * xaxis, 0.0, 48.0, 2.0)
    r2w = _camera_pose(centre + 100 * xaxis, 0.0, 48.0, -2.0)
    # height field mesh
    xs = np.arange(-900.0, 900.0 + 1e-9, 2.0)
    ys = np.arange(150.0, 2200.0 + 1e-9, 2.0)
    X, Y = np.meshgrid(xs, ys)
    Z = surface_height(X, Y)
    V = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    nx = len(xs)
    i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
    T = np.concatenate([np.stack([i, i + 1, i + nx + 1], -1).reshape(-1, 3),
                        np.stack([i, i + nx + 1, i + nx], -1).reshape(-1, 3)]).astype(np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(V)
    m.triangle.indices = o3d.core.Tensor(T)
    scene.add_triangles(m)
    tex = _albedo_texture(rng, (2100, 1850))      # 1 mm texels over x ∈ [-925, 925], y ∈ [100, 2200]
    az, el = np.radians(60.0), np.radians(sun_elevation_deg)
    sun = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])

    def render(cam_to_world: Transform) -> np.ndarray:
        off = (np.arange(supersample) + 0.5) / supersample - 0.5
        v, u = np.mgrid[0:size, 0:size].astype(float)
        uu = (u[:, :, None, None] + off[None, None, None, :]) + 0 * off[None, None, :, None]
        vv = (v[:, :, None, None] + off[None, None, :, None]) + 0 * off[None, None, None, :]
        uv = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
        n = cv2.undistortPoints(uv, cam.K, cam.dist,
                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
        d = np.concatenate([n, np.ones((len(n), 1))], 1)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)) @ cam_to_world.R.T
        o = np.broadcast_to(cam_to_world.t, d.shape)
        r = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        t = r["t_hit"].numpy().astype(float)
        hit = np.isfinite(t)
        P = o + np.where(hit, t, 0)[:, None] * d
        N = r["primitive_normals"].numpy().astype(float)
        N *= np.sign(N[:, 2:3] + 1e-12)
        npx = P.shape[0]
        side = int(np.ceil(np.sqrt(npx)))
        mx = np.zeros(side * side, np.float32)
        my = np.zeros(side * side, np.float32)
        mx[:npx], my[:npx] = P[:, 0] + 925.0, P[:, 1] - 100.0
        alb = cv2.remap(tex, mx.reshape(side, side), my.reshape(side, side), cv2.INTER_LINEAR).ravel()[:npx]
        cos = np.clip(N @ sun, 0, None)
        so = P + 0.05 * N
        occ = scene.test_occlusions(o3d.core.Tensor(np.concatenate([so, np.broadcast_to(sun, so.shape)], 1)
                                                    .astype(np.float32))).numpy().astype(bool)
        L = alb * (1.8 * np.where(occ, 0.0, cos) + 0.2)
        L = np.where(hit, L, 0.0)
        img = L.reshape(size, size, supersample * supersample).mean(-1)
        img = img + rng.normal(0, noise, img.shape)
        return np.clip(img, 0, 1).astype(np.float32)

    osk_to_oskm = Transform(rot_z_deg(12.0), np.array([30.0, 650.0, -720.0]), "osk", "oskm")
    osk_to_left = Transform(l2w.R, l2w.t, "left", "oskm").inverse() @ osk_to_oskm
    osk_to_right = Transform(r2w.R, r2w.t, "right", "oskm").inverse() @ osk_to_oskm
    return SyntheticPair(render(l2w), render(r2w), cam, osk_to_left, osk_to_right, osk_to_oskm, sun)
