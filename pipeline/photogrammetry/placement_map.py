"""The placement-accuracy map: at every DEM cell, the predicted 3σ placement radius (mm) of a
command to that point, as ``compute_targets`` predicts it for a DEM pick there
(``dem/placement_3sigma.tif``, stage ``map_placement``).

The model is the one of a ``survey/dem_picks.csv`` row (:func:`~pipeline.photogrammetry.targets.
dem_height`, :func:`~pipeline.photogrammetry.targets.dem_pick_chain`): the pick's height is the
DEM's bilinear height, its own σ ``s = max(floor, terrain spread, DEM σ)``; the rig and the
registration move the DEM point (its height read at the fixed X, Y: ``δP_z − slope · δP_xy``)
and the command computed for it (realized under the estimated radial error); the pick's σ adds
to the height. Here it runs on every cell centre at once: the heights, spreads, slopes and σ as
array operations that reproduce the per-point functions, and only the diagonal of the chain's
covariance (:func:`~pipeline.photogrammetry.propagation.chain_variances`).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.common.workers import worker_count
from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.propagation import chain_variances
from pipeline.photogrammetry.rig import Registration, Rig
from pipeline.photogrammetry.targets import DemGridInfo


@dataclass(frozen=True)
class PlacementMap:
    """The map on the DEM grid (memory order: row 0 the smallest Y).

    Attributes
    ----------
    radius_3sigma_mm : (rows, cols) float32
        Predicted 3σ placement radius, mm; NaN where the DEM gives no height (the cell or a
        neighbour of its bilinear block unknown) or the command is outside the arm's limits.
    sigma_z_mm : (rows, cols) float32
        σ of the height a DEM pick gets there, mm (NaN as above, out of reach too).
    reachable : (rows, cols) bool
        The command to the cell's point is inside the limits (False where the height is unknown).
    """

    radius_3sigma_mm: np.ndarray
    sigma_z_mm: np.ndarray
    reachable: np.ndarray


def bilinear_many(img: np.ndarray, info: DemGridInfo, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`~pipeline.photogrammetry.targets.dem_height`'s bilinear value at many OSKM points
    (N,): NaN outside the grid or where a cell of the 2×2 block is unknown."""
    rows, cols = img.shape
    fc = (np.asarray(x, float) - info.origin_mm[0]) / info.cell_mm
    fr = (np.asarray(y, float) - info.origin_mm[1]) / info.cell_mm
    inside = (fc >= 0) & (fc <= cols - 1) & (fr >= 0) & (fr <= rows - 1)
    c0 = np.minimum(np.floor(np.where(inside, fc, 0)).astype(int), cols - 2)
    r0 = np.minimum(np.floor(np.where(inside, fr, 0)).astype(int), rows - 2)
    u, v = fc - c0, fr - r0
    g = img.astype(float)
    z = (g[r0, c0] * (1 - u) * (1 - v) + g[r0, c0 + 1] * u * (1 - v) + g[r0 + 1, c0] * (1 - u) * v
         + g[r0 + 1, c0 + 1] * u * v)
    block_ok = (np.isfinite(g[r0, c0]) & np.isfinite(g[r0, c0 + 1]) & np.isfinite(g[r0 + 1, c0])
                & np.isfinite(g[r0 + 1, c0 + 1]))
    return np.where(inside & block_ok, z, np.nan)


def nearest_many(img: np.ndarray, info: DemGridInfo, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The value of the pixel holding each OSKM point (N,) (the nearest cell centre: what a GIS
    samples there); NaN outside the grid."""
    rows, cols = img.shape
    c = np.floor((np.asarray(x, float) - info.origin_mm[0]) / info.cell_mm + 0.5).astype(int)
    r = np.floor((np.asarray(y, float) - info.origin_mm[1]) / info.cell_mm + 0.5).astype(int)
    inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
    return np.where(inside, img.astype(float)[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], np.nan)


def spread_many(dem: np.ndarray, info: DemGridInfo, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The terrain spread (mm) ``dem_height`` gives at many points (N,): the RMS residual, with
    ``n − 3`` degrees of freedom, of the known cells of the 4×4 neighbourhood about a fitted
    plane (0 with fewer than 4 cells). Points outside the grid get 0 (they have no height)."""
    rows, cols = dem.shape
    fc = np.clip((np.asarray(x, float) - info.origin_mm[0]) / info.cell_mm, 0, cols - 1)
    fr = np.clip((np.asarray(y, float) - info.origin_mm[1]) / info.cell_mm, 0, rows - 1)
    c0 = np.minimum(np.floor(fc + 0.5).astype(int), cols - 2)     # the nearest cell, as dem_height
    r0 = np.minimum(np.floor(fr + 0.5).astype(int), rows - 2)
    pad = np.pad(dem.astype(float), ((1, 2), (1, 2)), constant_values=np.nan)   # the window clipped = NaN
    k = np.arange(4)
    win = pad[r0[:, None, None] + k[None, :, None], c0[:, None, None] + k[None, None, :]].reshape(len(r0), 16)
    w = np.isfinite(win)
    zz = np.where(w, win, 0.0)
    A = np.stack([np.repeat(k, 4), np.tile(k, 4), np.ones(16)], 1).astype(float)       # (16, 3)
    # N = Σ_k w_k A_k A_kᵀ and b = Σ_k z_k A_k as matrix products (einsum's three-operand loop
    # was a quarter of the spread's time)
    N = (w.astype(float) @ (A[:, :, None] * A[:, None, :]).reshape(16, 9)).reshape(-1, 3, 3)
    b = zz @ A
    beta = np.einsum("nab,nb->na", _pinv3(N), b)        # = lstsq on the known cells
    res = np.where(w, zz - beta @ A.T, 0.0)
    n = w.sum(1)
    out = np.sqrt(np.sum(res ** 2, 1) / np.maximum(1, n - 3))
    return np.where(n >= 4, out, 0.0)


def _pinv3(N: np.ndarray) -> np.ndarray:
    """``np.linalg.pinv`` of many symmetric 3×3 matrices (n, 3, 3): the inverse where well
    conditioned (the same matrix to rounding, without an SVD each), the SVD's pseudo-inverse on the
    others (too few known cells, or all on a line)."""
    out = np.zeros_like(N)
    # the inverse by the adjugate (closed form for 3×3: numpy's batched LU took most of this)
    adj = np.empty_like(N)
    for i in range(3):
        for j in range(3):
            r0, r1 = (j + 1) % 3, (j + 2) % 3
            c0, c1 = (i + 1) % 3, (i + 2) % 3
            adj[:, i, j] = N[:, r0, c0] * N[:, r1, c1] - N[:, r0, c1] * N[:, r1, c0]
    det = N[:, 0, 0] * adj[:, 0, 0] + N[:, 0, 1] * adj[:, 1, 0] + N[:, 0, 2] * adj[:, 2, 0]
    scale = np.einsum("nii->n", N) ** 3
    ok = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300)
    if np.any(ok):
        out[ok] = adj[ok] / det[ok, None, None]
    if np.any(~ok):
        out[~ok] = np.linalg.pinv(N[~ok])
    return out


def slope_many(dem: np.ndarray, info: DemGridInfo, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 2) ``dem_slope`` at many points: central differences over one cell, zero where a
    neighbour has no height."""
    h = info.cell_mm / 2
    zs = [bilinear_many(dem, info, x + dx, y + dy) for dx, dy in ((h, 0), (-h, 0), (0, h), (0, -h))]
    ok = np.all(np.isfinite(np.stack(zs)), 0)
    s = np.stack([(zs[0] - zs[1]) / (2 * h), (zs[2] - zs[3]) / (2 * h)], 1)
    return np.where(ok[:, None], s, 0.0)


def placement_map(dem: np.ndarray, info: DemGridInfo, sig_img: np.ndarray | None, rig: Rig, reg: Registration,
                  state, s0: float, dr0: float, sigma_floor_mm: float, limits) -> PlacementMap:
    """The predicted 3σ placement radius of a DEM pick at every cell centre of the DEM.

    Parameters
    ----------
    dem : (rows, cols) float
        Heights, mm, OSKM Z, memory order (row 0 the smallest Y); NaN unknown.
    info : DemGridInfo
        Its grid (memory order).
    sig_img : (rows, cols) float or None
        The DEM's 1σ (``dem_sigma.tif``), mm.
    rig, reg, state
        The estimates and the chain's state covariance (:func:`~pipeline.photogrammetry.
        propagation.chain_state`).
    s0, dr0 : float
        The radial error the arm is assumed to have (the registration's estimate), as in
        ``compute_targets``.
    sigma_floor_mm : float
        The least height σ of a DEM pick (``dem.json``'s ``pick_sigma_floor_mm``, as in ``compute_targets``).
    limits
        The arm's limits (manifest ``manipulator.limits``).
    """
    rows, cols = dem.shape
    cc, rr = np.meshgrid(np.arange(cols), np.arange(rows))
    x = info.origin_mm[0] + cc.ravel() * info.cell_mm
    y = info.origin_mm[1] + rr.ravel() * info.cell_mm
    z = bilinear_many(dem, info, x, y)
    known = np.isfinite(z)
    r3 = np.full(x.size, np.nan)
    szo = np.full(x.size, np.nan)
    reach = np.zeros(x.size, bool)
    idx = np.flatnonzero(known)
    if idx.size:
        reach[idx] = reachable_many(np.stack([x[idx], y[idx], z[idx]], 1), reg, limits)
    idx = np.flatnonzero(reach)            # the chain only where a command is possible
    if idx.size:
        P = np.stack([x[idx], y[idx], z[idx]], 1)
        vz, tr, spread = _chain_parts_parallel(P, dem, info, rig, reg, state, s0, dr0)
        s = np.maximum(sigma_floor_mm, spread)
        if sig_img is not None:
            sv = bilinear_many(sig_img, info, P[:, 0], P[:, 1])
            s = np.where(np.isfinite(sv), np.maximum(s, sv), s)
        s2 = np.square(s)
        r3[idx] = 3.0 * np.sqrt(np.maximum(0.0, tr + s2))
        szo[idx] = np.sqrt(np.maximum(0.0, vz + s2))
    shape = (rows, cols)
    return PlacementMap(r3.reshape(shape).astype(np.float32), szo.reshape(shape).astype(np.float32),
                        reach.reshape(shape))


def reachable_many(P: np.ndarray, reg: Registration, limits) -> np.ndarray:
    """(N,) whether the command to each OSKM point (N, 3) is inside the arm's limits: the command of
    :func:`~pipeline.photogrammetry.targets.command_for_point` (az = atan2(x, y), r compensated
    for the radial error, h = z) against :func:`~pipeline.photogrammetry.targets.reachability`'s
    closed intervals."""
    cmd = {"az_deg": np.degrees(np.arctan2(P[:, 0], P[:, 1])),
           "r_mm": (np.hypot(P[:, 0], P[:, 1]) - reg.dr_mm) / reg.r_scale, "h_mm": P[:, 2]}
    ok = np.ones(len(P), bool)
    for name, v in cmd.items():
        lo, hi = getattr(limits, name)
        ok &= (lo <= v) & (v <= hi)
    return ok


class _RayCache:
    """:func:`~pipeline.photogrammetry.geometry.triangulate_pixels` of fixed pixel pairs under many
    rigs: a camera's rays (its undistortion, the costly part) are computed once per interior
    orientation, so a perturbation of one camera's pose, or of the other camera, reuses them. The
    same arithmetic as ``triangulate_pixels`` (the midpoint of
    :func:`~pipeline.photogrammetry.geometry.triangulate_rays`), so the same points to rounding, on
    arrays of one coordinate each ((3, N), :func:`_rotate`): numpy's products and row sums of
    (N, 3) arrays took most of the map's time."""

    def __init__(self, uv_left: np.ndarray, uv_right: np.ndarray) -> None:
        self.uv = (uv_left, uv_right)
        self.seen: dict[tuple[int, tuple[float, ...]], np.ndarray] = {}
        self.base_xn: dict[int, np.ndarray] = {}

    def _rays(self, side: int, cam: Camera) -> np.ndarray:
        key = (side, (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist.tolist()))
        if key not in self.seen:
            if len(self.seen) >= 8:         # a perturbed camera is seen twice at most (±step)
                self.seen.pop(next(k for k in self.seen if k != self._base[side]))
            # Camera.rays; a perturbed camera's Newton iteration starts from the base camera's
            # undistortion (the same fixed point, to 1e-14, in about half the steps)
            xn = cam.undistort_normalized(self.uv[side], start=self.base_xn.get(side))
            if key == self._base[side]:
                self.base_xn[side] = xn
            d = np.concatenate([xn, np.ones((xn.shape[0], 1))], axis=1)
            self.seen[key] = np.ascontiguousarray((d / np.linalg.norm(d, axis=1, keepdims=True)).T)
        return self.seen[key]

    def triangulate(self, r: Rig) -> np.ndarray:
        """(3, N) OSK points of the pixel pairs under rig ``r``."""
        if not hasattr(self, "_base"):
            self._base = {s: (s, (c.width, c.height, c.fx, c.fy, c.cx, c.cy, *c.dist.tolist()))
                          for s, c in ((0, r.left), (1, r.right))}
        if r.osk_to_left.src != r.osk_to_right.src:
            raise ValueError("left and right transforms must start from the same frame")
        d1 = _rotate(r.osk_to_left.R.T, self._rays(0, r.left))         # camera → OSK: R^T d
        d2 = _rotate(r.osk_to_right.R.T, self._rays(1, r.right))
        c1, c2 = r.osk_to_left.src_origin_from_dst(), r.osk_to_right.src_origin_from_dst()
        w0 = c1 - c2
        a, b, c = _dot(d1, d1), _dot(d1, d2), _dot(d2, d2)
        d = d1[0] * w0[0] + d1[1] * w0[1] + d1[2] * w0[2]
        e = d2[0] * w0[0] + d2[1] * w0[1] + d2[2] * w0[2]
        den = a * c - b * b
        s = (b * e - c * d) / den
        u = (a * e - b * d) / den
        return np.stack([0.5 * ((c1[k] + s * d1[k]) + (c2[k] + u * d2[k])) for k in range(3)])


def _rotate(R: np.ndarray, X: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """``R X + t`` for points (3, N), one output coordinate at a time."""
    out = np.empty_like(X)
    for k in range(3):
        row = out[k]
        np.multiply(X[0], R[k, 0], out=row)
        row += X[1] * R[k, 1]
        row += X[2] * R[k, 2]
        if t is not None:
            row += t[k]
    return out


def _dot(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per-point dot products of vectors (3, N)."""
    return A[0] * B[0] + A[1] * B[1] + A[2] * B[2]


def _chain_parts_parallel(P: np.ndarray, dem: np.ndarray, info: DemGridInfo, rig: Rig, reg: Registration, state,
                          s0: float, dr0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point (N, 3) the DEM slope, :func:`chain_parts` and the terrain spread
    (:func:`spread_many`), the points split into blocks, one per worker thread (numpy releases the
    GIL; every point's terms are its own, so the blocks give the same values; the spread, a tenth
    of the map's time, computed in the blocks too, and only where the map has a value)."""
    def block(ab: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Q = P[ab[0]:ab[1]]
        vz, tr = chain_parts(Q, slope_many(dem, info, Q[:, 0], Q[:, 1]), rig, reg, state, s0, dr0)
        return vz, tr, spread_many(dem, info, Q[:, 0], Q[:, 1])

    n = worker_count(max(1, len(P) // 4000))
    if n == 1:
        return block((0, len(P)))
    cuts = np.linspace(0, len(P), n + 1).astype(int)
    with ThreadPoolExecutor(n) as pool:
        parts = list(pool.map(block, zip(cuts[:-1], cuts[1:])))
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))    # type: ignore[return-value]


def chain_parts(P: np.ndarray, slope: np.ndarray, rig: Rig, reg: Registration, state, s0: float,
                 dr0: float) -> tuple[np.ndarray, np.ndarray]:
    """The rig + registration variance of the height and the trace of the placement covariance
    (mm²) of DEM picks at OSKM ``P`` (N, 3) with DEM slopes ``slope`` (N, 2)."""
    X_osk = reg.osk_to_oskm.inverse().apply(P)
    m = np.hstack([rig.left.project(X_osk, rig.osk_to_left), rig.right.project(X_osk, rig.osk_to_right)])
    az = np.arctan2(P[:, 0], P[:, 1])
    rho = np.hypot(P[:, 0], P[:, 1])

    rays = _RayCache(m[:, :2], m[:, 2:])
    X0 = rays.triangulate(rig)

    def many(r: Rig, g: Registration) -> np.ndarray:
        T = g.osk_to_oskm
        return _rotate(T.R, X0 if r is rig else rays.triangulate(r), T.t)   # rig unchanged: the OSK points stay

    P0 = many(rig, reg)
    zP, sx, sy = P[:, 2], slope[:, 0], slope[:, 1]
    sin_az, cos_az = np.sin(az), np.cos(az)

    def f(r: Rig, g: Registration) -> np.ndarray:
        dP = many(r, g) - P0
        ze = zP + dP[2] - (sx * dP[0] + sy * dP[1])
        rr_ = ((rho - g.dr_mm) / g.r_scale) * s0 + dr0
        return np.concatenate([ze, rr_ * sin_az, rr_ * cos_az, ze])

    n = len(P)
    var = chain_variances(f, rig, reg, state).reshape(4, n)
    return var[0], var[1] + var[2] + var[3]
