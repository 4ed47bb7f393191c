"""Ray-cast rendering on open3d's RaycastingScene (CPU, headless).

One ray per sub-pixel through the distorted OpenCV camera, texture (albedo)
lookup at the hit point, Lambertian sun shading with cast shadows (a second
ray towards the sun) and an ambient term; the sub-pixels of a pixel are
averaged (box antialiasing), either everywhere or, adaptively, only where the
pixel-centre samples show an edge. Radiance is linear, ~1 for white paper in full sun.

The camera of a session never moves, only the objects in front of it (test object, arm):
:func:`render_ground` renders the ground alone once per camera, and :func:`render_radiance`
with that ``base`` then casts the full scene only where the objects or their shadows can
change a sample (:func:`affected_pixels`); everywhere else the image is the ground's.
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

__all__ = ["SceneObject", "World", "Layers", "Lighting", "GroundBase", "render_radiance", "render_ground",
           "affected_pixels", "camera_rays", "subpixel_grid", "needs_supersampling"]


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


class Layers:
    """The ground's :class:`World` and a world of the objects in front of it, cast as one scene
    (what :func:`shade` and :func:`render_radiance` use of a :class:`World`): each ray's hit is
    the nearer of the two scenes' (the ground's on a tie), geometry ids are the ground's followed
    by the objects'. The ground's search structure (~1 M triangles) is built once for a whole
    session instead of once per test-object position and arm pose with the objects in it."""

    def __init__(self, ground: World, parts: World) -> None:
        self.ground, self.parts = ground, parts
        self.objects = ground.objects + parts.objects
        n = len(ground.objects)
        self.smooth_normals = {**ground.smooth_normals, **{n + k: v for k, v in parts.smooth_normals.items()}}

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`World.cast` of the two scenes, merged ray by ray."""
        a, b = self.ground.cast(origins, dirs), self.parts.cast(origins, dirs)
        near = b["t_hit"] < a["t_hit"]
        if not np.any(near):
            return a
        out = {}
        for k, va in a.items():
            vb = b[k]
            if k == "geometry_ids":
                vb = vb + np.asarray(len(self.ground.objects), vb.dtype)
            sel = near.reshape(near.shape + (1,) * (va.ndim - 1))
            out[k] = np.where(sel, vb, va)
        return out

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: float = np.inf) -> np.ndarray:
        """:meth:`World.occluded`: something of either scene is hit along the rays within (0, tfar)."""
        return self.ground.occluded(origins, dirs, tfar) | self.parts.occluded(origins, dirs, tfar)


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


def shade(world: World | Layers, light: Lighting, eye: np.ndarray, dirs: np.ndarray,
          info: bool = False, points: bool = False) -> np.ndarray | tuple[np.ndarray, ...]:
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
    P : (N, 3) float32 hit points, world frame, mm, NaN for misses (only with ``info`` and ``points``)
    """
    r = world.cast(np.broadcast_to(eye.astype(np.float32), dirs.shape), dirs)
    t = r["t_hit"]
    idx = np.nonzero(np.isfinite(t))[0]
    L = np.zeros(len(dirs))
    gid_all = np.full(len(dirs), -1, np.int32)
    lit_all = np.zeros(len(dirs), bool)
    alb_all = np.zeros(len(dirs))
    P_all = np.full((len(dirs) if points else 0, 3), np.nan, np.float32)
    if len(idx) == 0:
        return ((L, gid_all, lit_all, alb_all) + ((P_all,) if points else ())) if info else L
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
    if points:
        P_all[idx] = P
        return L, gid_all, lit_all, alb_all, P_all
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


@dataclass
class GroundBase:
    """One camera's render of the ground alone (:func:`render_ground`), the base of every image
    with objects in front of the same camera.

    Attributes
    ----------
    img : (H, W) float64 radiance, as :func:`render_radiance` of the ground world
    L, gid, lit, alb : (H, W) the pixel-centre samples (radiance, geometry id −1 miss, sunlit,
        albedo; see :func:`shade`)
    P : (H, W, 3) float32 centre hit points, world frame, mm (NaN: miss)
    """

    img: np.ndarray
    L: np.ndarray
    gid: np.ndarray
    lit: np.ndarray
    alb: np.ndarray
    P: np.ndarray


def render_radiance(world: World | Layers, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int,
                    row_chunk: int = 64, threads: int = 2, adaptive: bool = False,
                    contrast: float = 0.2, base: GroundBase | None = None,
                    parts: World | None = None) -> np.ndarray:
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
    base : the ground's render by the same camera, sampled the same way (:func:`render_ground`);
        ``world`` must then be the ground's objects followed by those of ``parts``
    parts : the objects in front of the ground, alone (with ``base``): the full scene is cast
        only at :func:`affected_pixels`, the other pixels are the base's
    """
    region = None
    if base is not None:
        if parts is None:
            raise ValueError("render_radiance: base needs parts")
        region = affected_pixels(parts, light, cam, cam_to_world, s, base, row_chunk)
    return _render(world, light, cam, cam_to_world, s, row_chunk, threads, adaptive, contrast, region, base)[0]


def render_ground(world: World, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int,
                  row_chunk: int = 64, threads: int = 2, adaptive: bool = False,
                  contrast: float = 0.2) -> GroundBase:
    """:func:`render_radiance` of the ground alone, with its centre samples and hit points kept
    (the parameters are :func:`render_radiance`'s); its ``img`` is that render."""
    img, base = _render(world, light, cam, cam_to_world, s, row_chunk, threads, adaptive, contrast, None, None,
                        keep=True)
    assert base is not None
    return base


def affected_pixels(parts: World, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int, base: GroundBase,
                    row_chunk: int = 64, margin_px: int = 2) -> np.ndarray:
    """(H, W) bool: the pixels where objects in front of the ground can change the render.

    A pixel is affected when its centre ray or one of its s×s sub-pixel rays hits one of
    ``parts`` (exact: the very rays the render casts), or when the sun ray from the ground's
    centre hit point of a pixel within ``margin_px`` hits one (a shadow; the margin covers the
    sub-pixel samples between centres, for shadows wider than a pixel). Everywhere else every
    sample and its shadow ray see the ground alone, so the render with the objects equals the
    ground's there (adaptive sampling: a pixel whose 3×3 neighbourhood is unaffected keeps the
    ground's decision too, see :func:`render_radiance`).
    """
    H, W = cam.height, cam.width
    eye = cam_to_world.t.astype(np.float32)
    hit = np.zeros((H, W), bool)
    hulls = _hulls(parts, cam_to_world)
    for r0 in range(0, H, row_chunk):
        r1 = min(H, r0 + row_chunk)
        d1, ok1 = cached_camera_rays(cam, r0, r1, 1)
        cand = ok1 & _in_hulls(d1.reshape(r1 - r0, W, 3), hulls).ravel()
        if not np.any(cand):
            continue
        pix = np.nonzero(cand)[0]
        for ss in sorted({1, s}):
            d, okf = cached_camera_rays(cam, r0, r1, ss)
            if ss == 1:
                k = pix
            else:
                sy, sx = np.meshgrid(np.arange(ss), np.arange(ss), indexing="ij")
                k = ((((pix // W)[:, None, None] * ss + sy[None]) * W + (pix % W)[:, None, None]) * ss
                     + sx[None]).ravel()
                k = k[okf[k]]
            if len(k) == 0:
                continue
            t = parts.cast(np.broadcast_to(eye, (len(k), 3)), _rotate(d[k], cam_to_world.R))["t_hit"]
            k = k[np.isfinite(t)]
            rr, _, cc, _ = np.unravel_index(k, (r1 - r0, ss, W, ss))
            hit[r0 + rr, cc] = True
    shadow = np.zeros((H, W), bool)
    li = np.nonzero(base.lit.ravel())[0]
    if len(li):
        P = base.P.reshape(-1, 3)[li].astype(np.float64)
        shadow.ravel()[li] = parts.occluded(P, np.broadcast_to(light.sun_dir, P.shape))
    k = 2 * margin_px + 1
    shadow = cv2.dilate(shadow.astype(np.uint8), np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE) > 0
    return hit | shadow


def _hulls(parts: World, cam_to_world: Rigid) -> list[np.ndarray | None]:
    """Per object: the convex hull (n, 2) of its vertices in normalized (undistorted pinhole)
    coordinates x/z, y/z of the camera frame, counter-clockwise; None when a vertex is not in
    front of the camera (then the object may be anywhere). The object is inside the cone of
    rays through its hull (the cone over the convex hull of its vertices)."""
    out: list[np.ndarray | None] = []
    for obj in parts.objects:
        Vc = (np.asarray(obj.mesh.V, float) - cam_to_world.t) @ cam_to_world.R
        if np.any(Vc[:, 2] <= 1e-6):
            out.append(None)
            continue
        xy = (Vc[:, :2] / Vc[:, 2:3]).astype(np.float32)
        out.append(cv2.convexHull(xy, clockwise=False).reshape(-1, 2).astype(np.float64))
    return out


def _in_hulls(d: np.ndarray, hulls: list[np.ndarray | None]) -> np.ndarray:
    """(nr, W) bool: the pixels whose centre ray d (nr, W, 3) (unit, camera frame) is within one
    of ``hulls`` widened by twice the largest distance between neighbouring centre rays in
    normalized coordinates (so no sub-pixel ray of a pixel outside can hit the object)."""
    z = np.where(d[..., 2] > 1e-9, d[..., 2], np.nan)
    xn, yn = d[..., 0] / z, d[..., 1] / z
    step = max(float(np.nanmax(np.hypot(np.diff(xn, axis=1), np.diff(yn, axis=1)))),
               float(np.nanmax(np.hypot(np.diff(xn, axis=0), np.diff(yn, axis=0)))) if len(d) > 1 else 0.0)
    m = 2 * step
    out = np.zeros(d.shape[:2], bool)
    front = np.isfinite(z)
    for h in hulls:
        if h is None:
            out[:] = True
            break
        lo, hi = h.min(0) - m, h.max(0) + m
        sel = front & (xn >= lo[0]) & (xn <= hi[0]) & (yn >= lo[1]) & (yn <= hi[1])
        rr, cc = np.nonzero(sel)
        if len(rr) == 0:
            continue
        px, py = xn[rr, cc], yn[rr, cc]
        inside = np.ones(len(rr), bool)
        if len(h) >= 3:
            e = np.roll(h, -1, axis=0) - h
            ln = np.hypot(e[:, 0], e[:, 1])
            for k in np.nonzero(ln > 0)[0]:
                # left of a counter-clockwise edge (image axes: x right, y down) within m
                cross = (e[k, 0] * (py - h[k, 1]) - e[k, 1] * (px - h[k, 0])) / ln[k]
                inside &= cross >= -m
        out[rr[inside], cc[inside]] = True
    return out


def _render(world: World | Layers, light: Lighting, cam: Camera, cam_to_world: Rigid, s: int, row_chunk: int,
            threads: int, adaptive: bool, contrast: float, region: np.ndarray | None, base: GroundBase | None,
            keep: bool = False) -> tuple[np.ndarray, GroundBase | None]:
    """:func:`render_radiance` (``region``: cast only there, the rest from ``base``); with ``keep``
    also the centre samples as a :class:`GroundBase` (adaptive or not)."""
    H, W = cam.height, cam.width
    eye = cam_to_world.t
    starts = range(0, H, row_chunk)
    sy, sx = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")

    def run(fn) -> None:
        # two chunks in flight: one casting (open3d, GIL released) while the other shades (numpy)
        with ThreadPoolExecutor(max_workers=threads) as ex:
            list(ex.map(fn, starts))

    def supersample(todo: np.ndarray, img: np.ndarray) -> None:
        """img[todo] = the s×s mean of the full scene's sub-pixel samples."""
        def edges(r0: int) -> None:
            r1 = min(H, r0 + row_chunk)
            rr, cc = np.nonzero(todo[r0:r1])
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

    if base is not None:
        cen, gid, lit, alb = base.L.copy(), base.gid.copy(), base.lit.copy(), base.alb.copy()
    else:
        cen, gid, lit, alb = np.zeros((H, W)), np.full((H, W), -1, np.int32), np.zeros((H, W), bool), np.zeros((H, W))
    P = np.full((H, W, 3), np.nan, np.float32) if keep else None
    uniform = not adaptive or s == 1

    if uniform and not keep and region is None:
        img = np.zeros((H, W))

        def chunk(r0: int) -> None:
            r1 = min(H, r0 + row_chunk)
            d, okf = cached_camera_rays(cam, r0, r1, s)
            L = np.zeros(len(d))
            if np.any(okf):
                L[okf] = shade(world, light, eye, _rotate(d[okf], cam_to_world.R))
            img[r0:r1] = L.reshape(r1 - r0, s, W, s).mean(axis=(1, 3))

        run(chunk)
        return img, None

    def centres(r0: int) -> None:
        r1 = min(H, r0 + row_chunk)
        d, okf = cached_camera_rays(cam, r0, r1, 1)
        sel = okf if region is None else okf & region[r0:r1].ravel()
        k = np.nonzero(sel)[0]
        if len(k) == 0:
            return
        out = shade(world, light, eye, _rotate(d[k], cam_to_world.R), info=True, points=keep)
        rr, cc = r0 + k // W, k % W
        cen[rr, cc], gid[rr, cc], lit[rr, cc], alb[rr, cc] = out[:4]
        if P is not None:
            P[rr, cc] = out[4]

    if not uniform or keep:
        run(centres)
    kept = GroundBase(cen, cen, gid, lit, alb, P) if keep and P is not None else None
    if uniform:
        if base is not None and region is not None:
            img = base.img.copy()
            supersample(region, img)
        else:
            img = np.zeros((H, W))
            supersample(np.ones((H, W), bool), img)
        if kept is not None:
            kept.img = img
        return img, kept
    mask = needs_supersampling(cen, gid, lit, np.array([o.smooth for o in world.objects], bool), contrast,
                               alb, np.array([o.piecewise for o in world.objects], bool))
    if base is None or region is None:
        img = cen.copy()
        todo = mask
    else:
        img = base.img.copy()
        near = cv2.dilate(region.astype(np.uint8), _K3, borderType=cv2.BORDER_REPLICATE) > 0
        flat = near & ~mask
        img[flat] = cen[flat]
        todo = mask & near
    supersample(todo, img)
    if kept is not None:
        kept.img = img
    return img, kept
