"""Ray-cast rendering on open3d's RaycastingScene (CPU, headless).

One ray per sub-pixel through the distorted OpenCV camera, texture (albedo)
lookup at the hit point, Lambertian sun shading with cast shadows (a second
ray towards the sun) and an ambient term; the sub-pixels of a pixel are
averaged (box antialiasing). Radiance is linear, ~1 for white paper in full sun.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from .geometry import Camera, Rigid
from .meshes import Mesh
from .prints import Albedo

__all__ = ["SceneObject", "World", "Lighting", "render_radiance", "camera_rays", "subpixel_grid"]


@dataclass(frozen=True)
class SceneObject:
    """A mesh (world frame, mm) with its albedo function and a name."""

    name: str
    mesh: Mesh
    albedo: Albedo


@dataclass(frozen=True)
class Lighting:
    """Sun direction (unit (3,), towards the sun, world frame), irradiance and ambient."""

    sun_dir: np.ndarray
    irradiance: float = 1.0
    ambient: float = 0.12


@dataclass
class World:
    """A set of objects in one raycasting scene.

    Geometry ids returned by open3d are indices into ``objects``.
    """

    objects: list[SceneObject]
    scene: o3d.t.geometry.RaycastingScene = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        for i, obj in enumerate(self.objects):
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(obj.mesh.V.astype(np.float32))
            m.triangle.indices = o3d.core.Tensor(obj.mesh.T.astype(np.uint32))
            gid = self.scene.add_triangles(m)
            if gid != i:
                raise RuntimeError("unexpected open3d geometry id")

    def index(self, name: str) -> int:
        """Geometry id of the object called ``name``."""
        return [o.name for o in self.objects].index(name)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays (N, 3) origins and (N, 3) unit directions; returns open3d's result as numpy."""
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        r = self.scene.cast_rays(o3d.core.Tensor(rays))
        return {k: v.numpy() for k, v in r.items()}

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: float = np.inf) -> np.ndarray:
        """(N,) bool: something is hit along the rays within (0, tfar)."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        return self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar)).numpy().astype(bool)

    def visible(self, eye: np.ndarray, P: np.ndarray, tol_mm: float = 0.3) -> np.ndarray:
        """(N,) bool: surface points P (N, 3) are seen from ``eye`` (3,): the first hit is P itself."""
        P = np.atleast_2d(P)
        if len(P) == 0:
            return np.zeros(0, bool)
        d = P - eye
        dist = np.linalg.norm(d, axis=1)
        r = self.cast(np.broadcast_to(eye, P.shape), d / dist[:, None])
        return r["t_hit"] >= dist - tol_mm


def subpixel_grid(s: int) -> np.ndarray:
    """(s,) offsets of the sub-pixel centres inside a pixel, px, symmetric about 0."""
    return (np.arange(s) + 0.5) / s - 0.5


def camera_rays(cam: Camera, rows: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit ray directions of all sub-pixels of the given image rows.

    Parameters
    ----------
    cam : the (true) camera
    rows : (nr,) pixel row indices
    s : sub-pixels per pixel along each axis

    Returns
    -------
    dirs : (nr, s, W, s, 3) float64 unit vectors, camera frame (OpenCV)
    ok : (nr, s, W, s) bool, the distortion could be inverted there
    """
    off = subpixel_grid(s)
    v = (rows[:, None] + off[None, :])[:, :, None, None]
    u = (np.arange(cam.width)[:, None] + off[None, :])[None, None, :, :]
    u, v = np.broadcast_arrays(u, v)
    xn, yn, ok = cam.undistort(u, v)
    d = np.stack([xn, yn, np.ones_like(xn)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d, ok


def shade(world: World, light: Lighting, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Radiance (N,) of rays: albedo × (sun × cos × unshadowed + ambient); 0 for misses (black sky)."""
    r = world.cast(origins, dirs)
    t = r["t_hit"].astype(np.float64)
    hit = np.isfinite(t)
    L = np.zeros(len(origins))
    if not np.any(hit):
        return L
    idx = np.nonzero(hit)[0]
    P = origins[idx] + t[idx, None] * dirs[idx]
    gid = r["geometry_ids"][idx].astype(np.int64)
    prim = r["primitive_ids"][idx].astype(np.int64)
    uv = r["primitive_uvs"][idx].astype(np.float64)
    N = r["primitive_normals"][idx].astype(np.float64)
    alb = np.zeros(len(idx))
    for g in np.unique(gid):
        sel = gid == g
        obj = world.objects[g]
        if obj.mesh.normals is not None:
            tri = obj.mesh.T[prim[sel]]
            w1, w2 = uv[sel, 0:1], uv[sel, 1:2]
            n = (1 - w1 - w2) * obj.mesh.normals[tri[:, 0]] + w1 * obj.mesh.normals[tri[:, 1]] \
                + w2 * obj.mesh.normals[tri[:, 2]]
            N[sel] = n / np.linalg.norm(n, axis=1, keepdims=True)
        flip = np.einsum("ij,ij->i", N[sel], dirs[idx[sel]]) > 0
        Ns = N[sel]
        Ns[flip] *= -1
        N[sel] = Ns
        alb[sel] = obj.albedo(P[sel], N[sel])
    cos = N @ light.sun_dir
    lit = cos > 0
    li = np.nonzero(lit)[0]
    if len(li):
        o = P[li] + 0.02 * N[li]
        shadow = world.occluded(o, np.broadcast_to(light.sun_dir, o.shape))
        lit[li[shadow]] = False
    L[idx] = alb * (light.irradiance * np.where(lit, cos, 0.0) + light.ambient)
    return L


def render_radiance(world: World, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int,
                    row_chunk: int = 64) -> np.ndarray:
    """Render a linear radiance image (H, W) float64 with s×s supersampling.

    Parameters
    ----------
    world : the objects (world frame = OSKM)
    light : sun and ambient
    cam : true camera (intrinsics and distortion)
    cam_to_world : camera frame -> world, mm
    s : sub-pixels per pixel along each axis
    row_chunk : image rows per ray batch
    """
    H, W = cam.height, cam.width
    img = np.zeros((H, W))
    eye = cam_to_world.t
    for r0 in range(0, H, row_chunk):
        rows = np.arange(r0, min(H, r0 + row_chunk))
        d, ok = camera_rays(cam, rows, s)
        dw = cam_to_world.apply_dir(d.reshape(-1, 3))
        okf = ok.ravel()
        L = np.zeros(len(dw))
        if np.any(okf):
            L[okf] = shade(world, light, np.broadcast_to(eye, (int(okf.sum()), 3)), dw[okf])
        img[rows] = L.reshape(len(rows), s, W, s).mean(axis=(1, 3))
    return img
