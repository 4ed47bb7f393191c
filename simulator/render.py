"""Ray-cast rendering on open3d's RaycastingScene (CPU, headless).

One ray per sub-pixel through the distorted OpenCV camera, texture (albedo)
lookup at the hit point, Lambertian sun shading with cast shadows (a second
ray towards the sun) and an ambient term; the sub-pixels of a pixel are
averaged (box antialiasing), either everywhere or, adaptively, only where the
pixel-centre samples show an edge. Radiance is linear, ~1 for white paper in full sun.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from .geometry import Camera, Rigid
from .meshes import Mesh
from .prints import Albedo

__all__ = ["SceneObject", "World", "Lighting", "render_radiance", "camera_rays", "subpixel_grid",
           "needs_supersampling"]


@dataclass(frozen=True)
class SceneObject:
    """A mesh (world frame, mm) with its albedo function and a name.

    Adaptive rendering (:func:`needs_supersampling`) may sample an object once per
    pixel away from edges when it is ``smooth`` (smooth albedo and normals: the
    terrain) or ``piecewise`` (planar faces with a piecewise-constant albedo whose
    features are wider than a pixel: prints, plain parts); there an albedo step
    between neighbouring pixel centres counts as an edge. Anything else (the GZU's
    fine texture) is always supersampled.
    """

    name: str
    mesh: Mesh
    albedo: Albedo
    smooth: bool = False
    piecewise: bool = False


@dataclass(frozen=True)
class Lighting:
    """Sun direction (unit (3,), towards the sun, world frame), irradiance and ambient."""

    sun_dir: np.ndarray
    irradiance: float = 1.0
    ambient: float = 0.12


@dataclass
class World:
    """A set of objects in one raycasting scene.

    Geometry ids returned by open3d are indices into ``objects``;
    ``smooth_normals`` maps the ids of objects with vertex normals to their
    (triangles int32 (M, 3), normals float32 (N, 3)).
    """

    objects: list[SceneObject]
    scene: o3d.t.geometry.RaycastingScene = field(init=False, repr=False)
    smooth_normals: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.smooth_normals = {}
        for i, obj in enumerate(self.objects):
            if obj.mesh.normals is not None:
                self.smooth_normals[i] = (obj.mesh.T.astype(np.int32),
                                          obj.mesh.normals.astype(np.float32))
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


_RAY_CACHE: dict = {}
_RAY_LOCK = threading.Lock()


def _rotate(D: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``D @ R.T`` for (N, 3) float32 directions, computed column by column (fast for 3x3)."""
    R = R.astype(np.float32)
    out = np.empty_like(D)
    for k in range(3):
        out[:, k] = D[:, 0] * R[k, 0] + D[:, 1] * R[k, 1] + D[:, 2] * R[k, 2]
    return out


def cached_camera_rays(cam: Camera, r0: int, r1: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`camera_rays` of rows [r0, r1) flattened to (n, 3) float32 and (n,) bool, memoised.

    The cache keeps the rays of the four most recently used (camera, s) pairs
    (a session alternates between two cameras, each at 1 and s×s samples).
    """
    key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, tuple(cam.dist), s)
    with _RAY_LOCK:
        per_cam = _RAY_CACHE.pop(key, None)
        if per_cam is None:
            per_cam = {}
            while len(_RAY_CACHE) >= 4:
                _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        _RAY_CACHE[key] = per_cam  # most recent last
        hit = per_cam.get((r0, r1))
    if hit is None:
        d, ok = camera_rays(cam, np.arange(r0, r1), s)
        hit = (d.reshape(-1, 3).astype(np.float32), ok.ravel())
        with _RAY_LOCK:
            per_cam[(r0, r1)] = hit
    return hit


def shade(world: World, light: Lighting, eye: np.ndarray, dirs: np.ndarray,
          info: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Radiance of rays from one eye point.

    Parameters
    ----------
    world, light : scene and lighting
    eye : (3,) ray origin, world frame, mm
    dirs : (N, 3) float32 unit directions, world frame
    info : also return what each ray hit

    Returns
    -------
    L : (N,) float64 radiance: albedo × (sun × cos × unshadowed + ambient); 0 for misses (black sky)
    gid : (N,) int32 geometry id hit, −1 for a miss (only with ``info``)
    lit : (N,) bool, the hit point is in the sun (only with ``info``)
    albedo : (N,) float64 albedo at the hit point, 0 for misses (only with ``info``)
    """
    r = world.cast(np.broadcast_to(eye.astype(np.float32), dirs.shape), dirs)
    t = r["t_hit"]
    idx = np.nonzero(np.isfinite(t))[0]
    L = np.zeros(len(dirs))
    gid_all = np.full(len(dirs), -1, np.int32)
    lit_all = np.zeros(len(dirs), bool)
    alb_all = np.zeros(len(dirs))
    if len(idx) == 0:
        return (L, gid_all, lit_all, alb_all) if info else L
    D = dirs[idx]
    P = eye + t[idx, None].astype(np.float64) * D
    gid = r["geometry_ids"][idx]
    N = r["primitive_normals"][idx]
    alb = np.empty(len(idx))
    for g in np.unique(gid):
        sel = np.nonzero(gid == g)[0]
        obj = world.objects[int(g)]
        if int(g) in world.smooth_normals:
            T, nv = world.smooth_normals[int(g)]
            tri = T[r["primitive_ids"][idx[sel]]]
            uv = r["primitive_uvs"][idx[sel]]
            w1, w2 = uv[:, 0:1], uv[:, 1:2]
            n = (1 - w1 - w2) * nv[tri[:, 0]] + w1 * nv[tri[:, 1]] + w2 * nv[tri[:, 2]]
            N[sel] = n / np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
        Ns = N[sel]
        flip = np.einsum("ij,ij->i", Ns, D[sel]) > 0
        Ns[flip] *= -1
        N[sel] = Ns
        alb[sel] = obj.albedo(P[sel], Ns.astype(np.float64))
    cos = N @ light.sun_dir.astype(np.float32)
    li = np.nonzero(cos > 0)[0]
    sun = np.zeros(len(idx))
    if len(li):
        o = P[li] + 0.02 * N[li]
        shadow = world.occluded(o, np.broadcast_to(light.sun_dir, o.shape))
        sun[li] = np.where(shadow, 0.0, cos[li])
    L[idx] = alb * (light.irradiance * sun + light.ambient)
    if not info:
        return L
    gid_all[idx] = gid.astype(np.int32)
    lit_all[idx] = sun > 0
    alb_all[idx] = alb
    return L, gid_all, lit_all, alb_all


_K3 = np.ones((3, 3), np.uint8)


def _max3(a: np.ndarray) -> np.ndarray:
    """3×3 maximum filter (edge pixels replicated, as scipy's 'reflect' at radius 1)."""
    return cv2.dilate(a, _K3, borderType=cv2.BORDER_REPLICATE)


def _range3(a: np.ndarray) -> np.ndarray:
    """3×3 maximum minus 3×3 minimum of ``a`` (uint8 or float32 (H, W))."""
    return cv2.dilate(a, _K3, borderType=cv2.BORDER_REPLICATE) - cv2.erode(a, _K3, borderType=cv2.BORDER_REPLICATE)


def needs_supersampling(L: np.ndarray, gid: np.ndarray, lit: np.ndarray, smooth: np.ndarray,
                        contrast: float, albedo: np.ndarray | None = None,
                        piecewise: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels that adaptive rendering supersamples.

    From the pixel-centre samples: every pixel whose 3×3 neighbourhood touches an
    object that is neither ``smooth`` nor ``piecewise`` (the GZU texture), changes
    object or sunlit state, spans a radiance range above ``contrast``, or, near a
    ``piecewise`` object (or a miss), changes albedo. A straight or convex albedo
    edge wider than a pixel that crosses a pixel's footprint always puts a
    neighbouring centre on its other side, so those pixels get exactly the uniform
    s×s mean; a skipped pixel's footprint is one flat, uniformly lit albedo.

    Parameters
    ----------
    L : (H, W) radiance of the centre samples
    gid : (H, W) int geometry ids (−1 miss)
    lit : (H, W) bool sunlit
    smooth : (n_objects,) bool, per geometry id
    contrast : radiance range that counts as an edge
    albedo : (H, W) albedo of the centre samples (needed with ``piecewise``)
    piecewise : (n_objects,) bool, per geometry id; None: no object is
    """
    pw = np.zeros(len(smooth) + 1, bool) if piecewise is None else np.append(piecewise, True)
    pwm = pw[gid]  # gid −1 (miss) -> last entry: a miss is black, piecewise constant
    sm = np.append(smooth, False)[gid] | pwm
    edge = cv2.erode(sm.astype(np.uint8), _K3, borderType=cv2.BORDER_REPLICATE) == 0
    if piecewise is not None and np.any(pwm):
        edge |= (_range3(albedo.astype(np.float32)) > 1e-6) & (_max3(pwm.astype(np.uint8)) > 0)
    edge |= _range3(gid.astype(np.float32)) > 0
    edge |= _range3(lit.astype(np.uint8)) > 0
    edge |= _range3(L.astype(np.float32)) > contrast
    return edge


def render_radiance(world: World, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int,
                    row_chunk: int = 64, threads: int = 2, adaptive: bool = False,
                    contrast: float = 0.2) -> np.ndarray:
    """Render a linear radiance image (H, W) float64 with s×s supersampling.

    Parameters
    ----------
    world : the objects (world frame = OSKM)
    light : sun and ambient
    cam : true camera (intrinsics and distortion)
    cam_to_world : camera frame -> world, mm
    s : sub-pixels per pixel along each axis
    row_chunk : image rows per ray batch
    threads : ray batches processed concurrently (results do not depend on it)
    adaptive : first one ray per pixel centre, then s×s only where
        :func:`needs_supersampling` asks for it (those pixels get exactly the
        uniform s×s mean; smooth terrain pixels keep their centre sample)
    contrast : radiance range that counts as an edge (adaptive only)
    """
    H, W = cam.height, cam.width
    img = np.zeros((H, W))
    eye = cam_to_world.t
    starts = range(0, H, row_chunk)

    def run(fn) -> None:
        # two chunks in flight: one casting (open3d, GIL released) while the other shades (numpy)
        with ThreadPoolExecutor(max_workers=threads) as ex:
            list(ex.map(fn, starts))

    if not adaptive or s == 1:
        def chunk(r0: int) -> None:
            r1 = min(H, r0 + row_chunk)
            d, okf = cached_camera_rays(cam, r0, r1, s)
            L = np.zeros(len(d))
            if np.any(okf):
                L[okf] = shade(world, light, eye, _rotate(d[okf], cam_to_world.R))
            img[r0:r1] = L.reshape(r1 - r0, s, W, s).mean(axis=(1, 3))

        run(chunk)
        return img

    gid = np.full((H, W), -1, np.int32)
    lit = np.zeros((H, W), bool)
    alb = np.zeros((H, W))

    def centres(r0: int) -> None:
        r1 = min(H, r0 + row_chunk)
        d, okf = cached_camera_rays(cam, r0, r1, 1)
        L, g, li, a = np.zeros(len(d)), np.full(len(d), -1, np.int32), np.zeros(len(d), bool), np.zeros(len(d))
        if np.any(okf):
            L[okf], g[okf], li[okf], a[okf] = shade(world, light, eye, _rotate(d[okf], cam_to_world.R), info=True)
        img[r0:r1], gid[r0:r1], lit[r0:r1], alb[r0:r1] = (L.reshape(-1, W), g.reshape(-1, W), li.reshape(-1, W),
                                                          a.reshape(-1, W))

    run(centres)
    mask = needs_supersampling(img, gid, lit, np.array([o.smooth for o in world.objects], bool), contrast,
                               alb, np.array([o.piecewise for o in world.objects], bool))
    sy, sx = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")

    def edges(r0: int) -> None:
        r1 = min(H, r0 + row_chunk)
        rr, cc = np.nonzero(mask[r0:r1])
        if len(rr) == 0:
            return
        d, okf = cached_camera_rays(cam, r0, r1, s)
        sub = (((rr[:, None, None] * s + sy[None]) * W + cc[:, None, None]) * s + sx[None]).reshape(-1)
        L = np.zeros(len(sub))
        ok = okf[sub]
        if np.any(ok):
            L[ok] = shade(world, light, eye, _rotate(d[sub[ok]], cam_to_world.R))
        img[r0 + rr, cc] = L.reshape(len(rr), s * s).mean(axis=1)

    run(edges)
    return img
