"""The digital elevation model: a regular OSKM X/Y grid of heights, built from a dense
rectified disparity map, and its products (σ map, flags, mesh, orthoimage).

Grid convention (SESSION_FORMAT.md, ``dem/dem.json``): ``origin_mm`` is the OSKM (X, Y)
of the centre of cell [0, 0]; columns run along +X, rows along +Y (row 0 has the
smallest Y); heights are OSKM Z in mm, NaN where unknown.

Heights are taken at the cell centres (the paper: heights at the cell centres by
bilinear interpolation): for each cell centre the vertical line through it is
intersected with the measured surface, i.e. the height Z is found at which the point
(X, Y, Z) projects into the rectified left image where the bilinearly interpolated
disparity equals the point's own disparity. The per-cell robust mean of the
triangulated points seeds and checks that search.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np
from scipy import ndimage

from pipeline.photogrammetry.dense import (MatchParams, Rectification, disparity_search_range, disparity_to_rect_points,
                            match_stereo, rectified_coverage, rectify_image, remove_speckles, stereo_rectify,
                            to_uint8_image)
from pipeline.common.errors import StageFailure
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.photogrammetry.rig import Rig

FLAG_SHADOW = 1
FLAG_OCCLUDED = 2
FLAG_FILLED = 4
FLAG_MEANINGS = {
    str(FLAG_SHADOW): "shadow: the cell centre lies in a cast shadow in the texture image; height estimated "
                      "from the shadowed texture where it allowed",
    str(FLAG_OCCLUDED): "occluded: the cell is hidden from one camera (height NaN unless measured)",
    str(FLAG_FILLED): "filled: no measurement at the cell centre; height interpolated from neighbouring cells",
}


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class DemGrid:
    """A regular OSKM X/Y grid.

    Attributes
    ----------
    x0, y0 : float
        OSKM X, Y of the centre of cell [0, 0], mm.
    cell_mm : float
        Cell size, mm.
    rows, cols : int
        Number of cells along Y, X.
    """

    x0: float
    y0: float
    cell_mm: float
    rows: int
    cols: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def xs(self) -> np.ndarray:
        """(cols,) OSKM X of the cell centres, mm."""
        return self.x0 + self.cell_mm * np.arange(self.cols)

    @property
    def ys(self) -> np.ndarray:
        """(rows,) OSKM Y of the cell centres, mm."""
        return self.y0 + self.cell_mm * np.arange(self.rows)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cells' outer edges, mm."""
        h = self.cell_mm / 2
        return (self.x0 - h, self.x0 + self.cell_mm * (self.cols - 1) + h,
                self.y0 - h, self.y0 + self.cell_mm * (self.rows - 1) + h)

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) OSKM X and Y of every cell centre, mm."""
        return np.meshgrid(self.xs, self.ys)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell (row, col) containing OSKM points (N,), and whether they are inside the grid."""
        c = np.floor((np.asarray(x) - self.x0) / self.cell_mm + 0.5).astype(np.int64)
        r = np.floor((np.asarray(y) - self.y0) / self.cell_mm + 0.5).astype(np.int64)
        inside = (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return r, c, inside

    def to_json(self) -> dict[str, Any]:
        """The ``dem.json`` grid keys."""
        return {"origin_mm": [self.x0, self.y0], "cell_mm": self.cell_mm, "shape": [self.rows, self.cols],
                "frame": "oskm"}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "DemGrid":
        return cls(float(d["origin_mm"][0]), float(d["origin_mm"][1]), float(d["cell_mm"]),
                   int(d["shape"][0]), int(d["shape"][1]))

    @classmethod
    def from_extent(cls, x_mm: tuple[float, float], y_mm: tuple[float, float], cell_mm: float) -> "DemGrid":
        """Cells tiling the box ``[x0, x1] × [y0, y1]`` (centres half a cell inside)."""
        cols = max(1, int(round((x_mm[1] - x_mm[0]) / cell_mm)))
        rows = max(1, int(round((y_mm[1] - y_mm[0]) / cell_mm)))
        return cls(x_mm[0] + cell_mm / 2, y_mm[0] + cell_mm / 2, float(cell_mm), rows, cols)


def grid_from_points(P: np.ndarray, cell_mm: float, percentiles: tuple[float, float] = (2.0, 98.0),
                     max_cells: int = 1000) -> DemGrid:
    """The default grid: the X/Y extent of the points both cameras see (robust percentiles),
    snapped to whole cells, at most ``max_cells`` cells along each axis (centred cut).

    Parameters
    ----------
    P : (N, 3) array
        Triangulated points, mm, OSKM.
    cell_mm : float
    percentiles : (float, float)
    max_cells : int
    """
    lo = np.percentile(P[:, :2], percentiles[0], axis=0)
    hi = np.percentile(P[:, :2], percentiles[1], axis=0)
    lo = np.floor(lo / cell_mm) * cell_mm
    hi = np.ceil(hi / cell_mm) * cell_mm
    span = np.minimum(hi - lo, max_cells * cell_mm)
    mid = np.round((lo + hi) / 2 / cell_mm) * cell_mm
    lo, hi = mid - np.round(span / 2 / cell_mm) * cell_mm, mid + np.round(span / 2 / cell_mm) * cell_mm
    return DemGrid.from_extent((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), cell_mm)


# --------------------------------------------------------------------------- binning


@dataclass(frozen=True)
class CellStats:
    """Per-cell robust statistics of the triangulated points.

    Attributes
    ----------
    z : (rows, cols) float
        Trimmed mean height, mm (NaN: no point).
    spread : (rows, cols) float
        Standard deviation of the kept heights, mm.
    count : (rows, cols) int
        Number of kept points.
    offset : (rows, cols) float
        Distance from the cell centre to the kept points' X/Y centroid, in cells.
    """

    z: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    offset: np.ndarray


def bin_points(grid: DemGrid, P: np.ndarray, clip_sigma: float = 2.5, floor_mm: float = 0.5) -> CellStats:
    """Robust per-cell mean: mean and σ, then the mean of the points within
    ``clip_sigma·σ + floor_mm`` of it.

    Parameters
    ----------
    grid : DemGrid
    P : (N, 3) array
        Points, mm, OSKM.
    """
    r, c, inside = grid.cell_index(P[:, 0], P[:, 1])
    idx = (r * grid.cols + c)[inside]
    z = P[inside, 2].astype(float)
    n_cells = grid.rows * grid.cols

    def moments(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = np.bincount(idx, weights=w, minlength=n_cells)
        s1 = np.bincount(idx, weights=w * z, minlength=n_cells)
        s2 = np.bincount(idx, weights=w * z * z, minlength=n_cells)
        with np.errstate(invalid="ignore", divide="ignore"):
            m = s1 / n
            v = np.maximum(s2 / n - m * m, 0.0)
        return n, m, np.sqrt(v)

    n, m, s = moments(np.ones_like(z))
    keep = np.abs(z - m[idx]) <= clip_sigma * s[idx] + floor_mm
    w = keep.astype(float)
    n, m, s = moments(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.bincount(idx, weights=w * P[inside, 0], minlength=n_cells) / n
        cy = np.bincount(idx, weights=w * P[inside, 1], minlength=n_cells) / n
    X, Y = grid.centers()
    off = np.hypot(cx - X.ravel(), cy - Y.ravel()) / grid.cell_mm
    m[n == 0] = np.nan
    s[n == 0] = np.nan
    return CellStats(m.reshape(grid.shape), s.reshape(grid.shape), n.astype(np.int64).reshape(grid.shape),
                     off.reshape(grid.shape))


# --------------------------------------------------------------------------- heights at cell centres


def bilinear_nan(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample of ``img`` (H, W) at pixels (u = x, v = y) (N,); NaN if any of the
    four neighbours is NaN or outside. Also returns the span (max − min) of the four."""
    H, W = img.shape
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < W - 1) & (y0 < H - 1) & np.isfinite(u) & np.isfinite(v)
    x0c = np.where(ok, x0, 0)
    y0c = np.where(ok, y0, 0)
    a, b = (u - x0c), (v - y0c)
    q00 = img[y0c, x0c].astype(float)
    q01 = img[y0c, x0c + 1].astype(float)
    q10 = img[y0c + 1, x0c].astype(float)
    q11 = img[y0c + 1, x0c + 1].astype(float)
    val = (1 - b) * ((1 - a) * q00 + a * q01) + b * ((1 - a) * q10 + a * q11)
    q = np.stack([q00, q01, q10, q11])
    span = q.max(0) - q.min(0)
    val = np.where(ok, val, np.nan)
    return val, np.where(ok, span, np.nan)


@dataclass(frozen=True)
class CentreHeights:
    """Heights found at the cell centres.

    Attributes
    ----------
    z : (M,) float
        OSKM Z, mm (NaN: no consistent intersection).
    dz_dd : (M,) float
        Sensitivity of the height to a disparity offset, mm/px (for σ; also where the
        intersection was refused).
    u, v : (M,) float
        Rectified left pixel where the cell centre's surface point projects.
    """

    z: np.ndarray
    dz_dd: np.ndarray
    u: np.ndarray
    v: np.ndarray


def heights_at_centres(x: np.ndarray, y: np.ndarray, z0: np.ndarray, disp: np.ndarray, rect: Rectification,
                       oskm_to_rect: Transform, iterations: int = 8, jump_px: float = 1.5,
                       tol_px: float = 0.02, max_step_mm: float = 20.0) -> CentreHeights:
    """Intersect the vertical lines through OSKM (x, y) with the measured surface.

    Solves ``r(Z) = d_meas(u(Z), v(Z)) − f B / z_rect(Z) = 0`` by the secant method, where
    ``(u, v)`` is the rectified left projection of ``(x, y, Z)`` and ``d_meas`` the disparity
    map sampled bilinearly. Intersections that interpolate across a depth discontinuity
    (the four disparities around the sample span more than ``jump_px``) or touch an unknown
    pixel are refused (NaN): no ridge or spike is made across occlusion edges.

    Parameters
    ----------
    x, y : (M,) arrays
        Cell centres, mm, OSKM.
    z0 : (M,) array
        Starting heights (the cells' robust means), mm.
    disp : (H, W) float32
        Rectified left disparity, px, NaN unknown.
    rect : Rectification
    oskm_to_rect : Transform
        OSKM → rectified left frame.

    Returns
    -------
    CentreHeights
    """
    R, t = oskm_to_rect.R, oskm_to_rect.t
    p0 = np.stack([x, y, np.zeros_like(x)], 1) @ R.T + t
    a = R[:, 2]
    f, cx, cy, fb = rect.f_px, rect.cx, rect.cy, rect.fb

    def residual(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        P = p0 + Z[:, None] * a
        u = f * P[:, 0] / P[:, 2] + cx
        v = f * P[:, 1] / P[:, 2] + cy
        d, span = bilinear_nan(disp, u, v)
        return d - fb / P[:, 2], span, u, v

    Za = np.asarray(z0, float).copy()
    Zb = Za + 0.5
    ra = residual(Za)[0]
    rb, span, u, v = residual(Zb)
    slope = np.full_like(Za, np.nan)
    for _ in range(iterations):
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (rb - ra) / (Zb - Za)
            step = np.where(np.abs(s) > 1e-9, -rb / s, 0.0)
        step = np.clip(np.nan_to_num(step), -max_step_mm, max_step_mm)
        slope = np.where(np.isfinite(s) & (np.abs(s) > 1e-9), s, slope)
        moving = np.abs(step) > 1e-4
        Za, ra = Zb, rb
        Zb = Zb + step
        rb, span, u, v = residual(Zb)
        if not np.any(moving):
            break
    ok = np.isfinite(rb) & (np.abs(rb) <= tol_px) & (span <= jump_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        dz_dd = np.abs(1.0 / slope)
    return CentreHeights(np.where(ok, Zb, np.nan), dz_dd, u, v)


# --------------------------------------------------------------------------- occlusion and filling


def camera_centre_oskm(oskm_to_cam: Transform) -> np.ndarray:
    """(3,) camera centre in OSKM, mm."""
    return oskm_to_cam.src_origin_from_dst()


def occluded_from(grid: DemGrid, z_surface: np.ndarray, cells: np.ndarray, eye: np.ndarray,
                  tol_mm: float | np.ndarray = 1.0, step_cells: float = 0.5) -> np.ndarray:
    """Which cells are hidden from a camera by the surface.

    Marches from each cell's surface point towards the camera centre and reports a cell
    as hidden when the surface rises above the line of sight by more than ``tol_mm``
    before the line leaves the grid or climbs above the highest surface point.

    Parameters
    ----------
    grid : DemGrid
    z_surface : (rows, cols) float
        A gap-free surface (heights, mm, OSKM; NaN cells are treated as lowest).
    cells : (M, 2) int array
        (row, col) of the cells to test.
    eye : (3,) array
        Camera centre, mm, OSKM.
    tol_mm : float or (M,) array
        How far (mm) the surface must rise above the line of sight to hide the cell.

    Returns
    -------
    (M,) bool
    """
    if len(cells) == 0:
        return np.zeros(0, bool)
    zs = np.where(np.isfinite(z_surface), z_surface, -np.inf)
    zmax = float(np.max(zs[np.isfinite(zs)])) if np.any(np.isfinite(zs)) else 0.0
    X, Y = grid.xs[cells[:, 1]], grid.ys[cells[:, 0]]
    Z = z_surface[cells[:, 0], cells[:, 1]]
    tol = np.broadcast_to(np.asarray(tol_mm, float), (len(cells),))
    start = np.stack([X, Y, Z], 1)
    d = eye[None, :] - start
    horiz = np.linalg.norm(d[:, :2], axis=1)
    # parameter along the line where it climbs above the highest surface point
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = np.where(d[:, 2] > 0, (zmax + tol - Z) / d[:, 2], 1.0)
    t_top = np.clip(np.nan_to_num(t_top, nan=0.0), 0.0, 1.0)
    hidden = np.zeros(len(cells), bool)
    dt = (step_cells * grid.cell_mm) / np.maximum(horiz, 1e-9)   # parameter step of one march step
    n_max = np.ceil(t_top / dt).astype(np.int64)                   # steps until the line is above all
    idx = np.nonzero(n_max >= 2)[0]
    k = 2
    while idx.size:
        t = k * dt[idx]
        P = start[idx] + t[:, None] * d[idx]
        col = (P[:, 0] - grid.x0) / grid.cell_mm
        row = (P[:, 1] - grid.y0) / grid.cell_mm
        zi = ndimage.map_coordinates(zs, [row, col], order=1, mode="constant", cval=-np.inf)
        hit = zi > P[:, 2] + tol[idx]
        hidden[idx[hit]] = True
        inside = (col > -1) & (col < grid.cols) & (row > -1) & (row < grid.rows)
        idx = idx[~hit & inside & (n_max[idx] > k)]                 # the rest march on
        k += 1
    return hidden


def remove_dem_speckles(z: np.ndarray, max_cells: int, jump_mm: float) -> np.ndarray:
    """NaN out (in place) connected groups of at most ``max_cells`` known cells, where
    4-neighbours belong together when their heights differ by at most ``jump_mm``:
    isolated spikes and small floating patches. Returns the (rows, cols) bool of removed cells."""
    known = np.isfinite(z)
    if max_cells <= 0 or not np.any(known):
        return np.zeros(z.shape, bool)
    zmin = float(np.nanmin(z))
    scale = 16.0 / jump_mm                      # 16 units per jump: fits int16 for 2 km of relief
    q = np.where(known, np.clip(np.rint((z - zmin) * scale), 0, 32000), -1).astype(np.int16)
    cv2.filterSpeckles(q, -1, int(max_cells), 16)
    removed = known & (q < 0)
    z[removed] = np.nan
    return removed


def wall_cells(z: np.ndarray, jump_mm: float) -> np.ndarray:
    """(rows, cols) bool: known cells next to a vertical wall, i.e. whose 3×3 neighbourhood of
    known cells spans more than ``jump_mm`` in height (unknown cells ignored, since the wall
    face itself and the ground it hides are usually unknown)."""
    known = np.isfinite(z)
    if jump_mm <= 0 or not np.any(known):
        return np.zeros(z.shape, bool)
    hi = ndimage.maximum_filter(np.where(known, z, -np.inf), size=3, mode="nearest")
    lo = ndimage.minimum_filter(np.where(known, z, np.inf), size=3, mode="nearest")
    return known & (hi - lo > jump_mm)


def fill_holes(z: np.ndarray, fillable: np.ndarray, max_cells: int) -> np.ndarray:
    """Fill connected NaN regions of at most ``max_cells`` cells that lie inside the data
    (not touching the border) and are ``fillable``, by harmonic (Laplace) interpolation
    from their rim.

    Returns
    -------
    (rows, cols) bool : the filled cells (``z`` is filled in place).
    """
    holes = ~np.isfinite(z)
    lab, n = ndimage.label(holes)
    filled = np.zeros(z.shape, bool)
    if n == 0:
        return filled
    sizes = np.bincount(lab.ravel())
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    ok = sizes <= max_cells
    ok[0] = False
    ok[border] = False
    blocked = np.bincount(lab.ravel(), weights=(~fillable).ravel().astype(float), minlength=n + 1) > 0
    ok &= ~blocked
    target = ok[lab]
    if not np.any(target):
        return filled
    # Jacobi iterations of the Laplace equation, started from the nearest known heights
    work = _gap_free(z)
    kernel = np.array([[0, 0.25, 0], [0.25, 0, 0.25], [0, 0.25, 0]])
    size = int(np.sqrt(max(1, sizes[1:][ok[1:]].max())))
    for _ in range(max(20, 4 * size)):
        new = ndimage.convolve(work, kernel, mode="nearest")
        work = np.where(target, new, work)
    z[target] = work[target]
    filled[target] = True
    return filled


# --------------------------------------------------------------------------- sampling, products


def sample_dem(grid: DemGrid, z: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear height of the DEM at OSKM (x, y) (N,), mm; NaN where a neighbour is NaN or
    the point is outside the grid."""
    col = (np.asarray(x, float) - grid.x0) / grid.cell_mm
    row = (np.asarray(y, float) - grid.y0) / grid.cell_mm
    zz = np.pad(z.astype(float), 1, constant_values=np.nan)
    val, _ = bilinear_nan(zz, col + 1, row + 1)
    return val


def project_cells(grid: DemGrid, z: np.ndarray, cam: Camera, oskm_to_cam: Transform) -> np.ndarray:
    """(rows, cols, 2) pixel of every cell centre's surface point in a camera (NaN for NaN cells)."""
    X, Y = grid.centers()
    P = np.stack([X, Y, z], -1).reshape(-1, 3)
    uv = np.full((P.shape[0], 2), np.nan)
    ok = np.isfinite(P[:, 2])
    Pc = oskm_to_cam.apply(P[ok])
    front = Pc[:, 2] > 1e-6
    uv_ok = np.full((ok.sum(), 2), np.nan)
    uv_ok[front] = cam.project_cam(Pc[front])
    uv[ok] = uv_ok
    return uv.reshape(grid.rows, grid.cols, 2)


def orthoimage(grid: DemGrid, z: np.ndarray, img: np.ndarray, cam: Camera, oskm_to_cam: Transform) -> np.ndarray:
    """Orthoimage on the DEM grid: the image (H, W, [0, 1]) sampled bilinearly at each cell
    centre's projection; (rows, cols) float32 in [0, 1], NaN for NaN or unseen cells.
    Row 0 has the smallest Y (as the DEM)."""
    uv = project_cells(grid, z, cam, oskm_to_cam).astype(np.float32)
    H, W = img.shape
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    val = cv2.remap(np.asarray(img, np.float32), np.nan_to_num(uv[..., 0], nan=-1),
                    np.nan_to_num(uv[..., 1], nan=-1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(inside, val, np.nan).astype(np.float32)


def grid_mesh(grid: DemGrid, z: np.ndarray, gray: np.ndarray, max_jump_mm: float):
    """A triangle mesh of the DEM: a vertex at every known cell centre, two triangles per
    grid square whose corners are known (or one, when three are), none across a height
    jump larger than ``max_jump_mm`` (so the mesh is cropped to the data and has no skirt
    down occlusion edges); vertex colours from ``gray`` ((rows, cols), [0, 1]).

    Returns
    -------
    open3d.geometry.TriangleMesh (mm, OSKM), with vertex normals.
    """
    import open3d as o3d

    X, Y = grid.centers()
    known = np.isfinite(z)
    vid = -np.ones(grid.shape, np.int64)
    vid[known] = np.arange(int(known.sum()))
    V = np.stack([X[known], Y[known], z[known]], 1)
    g = np.nan_to_num(gray[known], nan=0.0)
    C = np.repeat(np.clip(g, 0, 1)[:, None], 3, 1)
    a, b = vid[:-1, :-1], vid[:-1, 1:]
    c, d = vid[1:, :-1], vid[1:, 1:]
    za, zb, zc, zd = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]

    def whole(i, j, k, zi, zj, zk) -> np.ndarray:
        """Triangle corners all known and within ``max_jump_mm`` of each other."""
        with np.errstate(invalid="ignore"):
            span = np.fmax(np.fmax(zi, zj), zk) - np.fmin(np.fmin(zi, zj), zk)
        return (i >= 0) & (j >= 0) & (k >= 0) & (span <= max_jump_mm)

    # a square (a b / c d) splits into (a, b, d) + (a, d, c); with a corner missing, the
    # triangle of the other three is kept when it is whole
    abd, adc = whole(a, b, d, za, zb, zd), whole(a, d, c, za, zd, zc)
    abc = (d < 0) & whole(a, b, c, za, zb, zc)
    bdc = (a < 0) & whole(b, d, c, zb, zd, zc)
    T = np.concatenate([np.stack([a[abd], b[abd], d[abd]], 1), np.stack([a[adc], d[adc], c[adc]], 1),
                        np.stack([a[abc], b[abc], c[abc]], 1),
                        np.stack([b[bdc], d[bdc], c[bdc]], 1)]).astype(np.int32)
    # all counter-clockwise seen from +Z (normals up): a = (x, y), b = (x+1, y), c = (x, y+1)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(T))
    mesh.vertex_colors = o3d.utility.Vector3dVector(C)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def finite_stats(values: np.ndarray) -> dict[str, float]:
    """mean, RMS, max |·|, and |·| percentiles 50/90/95/99 of the finite values (NaN when none)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": math.nan, "rms": math.nan, "max_abs": math.nan, "p50_abs": math.nan,
                "p90_abs": math.nan, "p95_abs": math.nan, "p99_abs": math.nan}
    a = np.abs(v)
    p = np.percentile(a, [50, 90, 95, 99])
    return {"n": int(v.size), "mean": float(v.mean()), "rms": float(np.sqrt(np.mean(v * v))),
            "max_abs": float(a.max()), "p50_abs": float(p[0]), "p90_abs": float(p[1]),
            "p95_abs": float(p[2]), "p99_abs": float(p[3])}


# --------------------------------------------------------------------------- the survey DEM


@dataclass(frozen=True)
class DemParams:
    """Settings of :func:`build_survey_dem` (defaults = the shipped values).

    Attributes
    ----------
    cell_mm : float
        Cell size of the default grid (when the manifest gives none), mm.
    min_depth_mm : float
        Nearest scene depth the coarse range search considers, mm.
    coarse_factor : int
        Downsampling of the coarse range search.
    outlier_voxel_mm, outlier_neighbors, outlier_std : float, int, float
        open3d statistical outlier removal on voxel means of the point cloud.
    jump_px : float
        Disparity jump (px) between neighbouring pixels treated as a depth discontinuity.
    bin_fallback_spread_mm : float
        A cell whose centre intersection fails keeps its robust point mean when the
        points spread less than this (mm) and there are at least ``bin_fallback_count``.
    seed_gap_mm : float
        A cell without points of its own keeps its centre intersection only within this
        height (mm) of the nearest cell's point mean that seeded it.
    spike_max_cells, spike_jump_mm : int, float
        Connected groups of at most ``spike_max_cells`` cells (neighbours connected when
        their heights differ by at most ``spike_jump_mm``) are spikes and become NaN.
    wall_jump_mm : float
        Cells whose 3×3 neighbourhood spans more than this (a vertical wall, e.g. the
        LAZMA box) get no height: at a wall the height at the centre flips between
        top and foot within the DEM's own X/Y uncertainty (~1 mm).
    fill_max_cells : int
        Largest hole (cells) filled by interpolation (flag 4); occluded holes stay NaN.
    occlusion_tol_mm : float
        Height margin of the line-of-sight test, mm (three times the typical height σ is
        added, so the surface's own noise does not count as an obstacle).
    shadow_ratio : float
        A pixel is in shadow when its smoothed intensity is below this fraction of the
        median intensity of the imaged surface.
    sigma_d_px : float
        Disparity precision used for σ (and the occlusion test's margin), px. The
        left–right spread understates it (it is quantized at 1/16 px, and with
        ``lr_scale`` > 1 it measures the coarse check pass instead); 0.15 px is what the
        DEM errors on the simulated bench and bench_small sessions correspond to (both).
    """

    cell_mm: float = 5.0
    min_depth_mm: float = 250.0
    coarse_factor: int = 4
    outlier_voxel_mm: float = 2.0
    outlier_neighbors: int = 16
    outlier_std: float = 3.0
    jump_px: float = 1.5
    bin_fallback_spread_mm: float = 2.0
    bin_fallback_count: int = 3
    bin_fallback_offset: float = 0.2
    seed_gap_mm: float = 25.0
    spike_max_cells: int = 12
    spike_jump_mm: float = 10.0
    wall_jump_mm: float = 30.0
    fill_max_cells: int = 25
    occlusion_tol_mm: float = 1.0
    shadow_ratio: float = 0.4
    sigma_d_px: float = 0.15


@dataclass
class SurveyDem:
    """The DEM and its products.

    Attributes
    ----------
    grid : DemGrid
    z : (rows, cols) float32
        Heights, mm, OSKM (NaN unknown).
    sigma : (rows, cols) float32
        Height σ, mm (NaN where z is NaN).
    flags : (rows, cols) uint8
        :data:`FLAG_SHADOW` | :data:`FLAG_OCCLUDED` | :data:`FLAG_FILLED`.
    stats : dict
        Figures of the run (counts, fractions, the disparity range, timings).
    rect : Rectification
    disparity : (H, W) float32
        The rectified left disparity used (px).
    """

    grid: DemGrid
    z: np.ndarray
    sigma: np.ndarray
    flags: np.ndarray
    stats: dict[str, Any]
    rect: Rectification
    disparity: np.ndarray



def shadow_mask(img: np.ndarray, coverage: np.ndarray, ratio: float, sigma_px: float = 3.0) -> np.ndarray:
    """(H, W) bool: pixels darker (smoothed) than ``ratio`` × the median of the imaged surface."""
    sm = cv2.GaussianBlur(np.asarray(img, np.float32), (0, 0), sigma_px)
    vals = sm[coverage & (sm > 0)]
    if vals.size == 0:
        return np.zeros(img.shape, bool)
    return coverage & (sm < ratio * float(np.median(vals)))


def voxel_outliers(P: np.ndarray, voxel_mm: float, neighbors: int, std_ratio: float) -> np.ndarray:
    """(N,) bool: points whose voxel mean open3d's statistical outlier removal rejects.

    The cloud is reduced to voxel means first (one point per ``voxel_mm`` cube) so that
    the open3d filter runs on a few hundred thousand points, not millions."""
    import open3d as o3d

    if len(P) < neighbors + 1:
        return np.zeros(len(P), bool)
    key = np.floor((P - P.min(0)) / voxel_mm).astype(np.int64)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    n = np.bincount(inv)
    means = np.stack([np.bincount(inv, weights=P[:, k]) for k in range(3)], 1) / n[:, None]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(means))
    _, kept = pc.remove_statistical_outlier(int(neighbors), float(std_ratio))
    bad = np.ones(len(uniq), bool)
    bad[np.asarray(kept, np.int64)] = False
    return bad[inv]


def scene_disparity_range(left: np.ndarray, right: np.ndarray, rect: Rectification, oskm_to_rect: Transform,
                          grid: DemGrid | None, params: DemParams, mp: MatchParams) -> tuple[int, int]:
    """The disparity search range (d_min, n_disp), px, measured on a coarse pass: the scene's
    disparities inside the DEM grid (with a 10 % margin) when one is given, else all.

    Parameters
    ----------
    left, right : (H, W) uint8
        Rectified images.
    rect : Rectification
    oskm_to_rect : Transform
    grid : DemGrid or None
    params : DemParams
        ``min_depth_mm`` bounds the search, ``coarse_factor`` the downsampling.
    mp : MatchParams
    """
    f = params.coarse_factor
    small = rect.scaled(f)
    rect_to_oskm = oskm_to_rect.inverse()

    def in_grid(coarse) -> np.ndarray:
        if grid is None:
            return np.ones(coarse.disparity.shape, bool)
        P = rect_to_oskm.apply(disparity_to_rect_points(small, coarse.disparity).reshape(-1, 3))
        x0, x1, y0, y1 = grid.bounds
        m = 0.1 * max(x1 - x0, y1 - y0)
        ok = (P[:, 0] > x0 - m) & (P[:, 0] < x1 + m) & (P[:, 1] > y0 - m) & (P[:, 1] < y1 + m)
        return ok.reshape(coarse.disparity.shape)

    d_min, n_disp, _ = disparity_search_range(left, right, rect.fb / params.min_depth_mm, f, mp, in_grid)
    return d_min, n_disp


def _oskm_points(rect: Rectification, disp: np.ndarray, rect_to_oskm: Transform
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every known rectified left pixel → (rows (N,), cols (N,), points (N, 3) mm OSKM)."""
    rows, cols = np.nonzero(np.isfinite(disp))
    Pr = disparity_to_rect_points(rect, disp[rows, cols], rows, cols)
    return rows, cols, rect_to_oskm.apply(Pr.astype(np.float64))


def _reject_outliers(grid: DemGrid, P: np.ndarray, rows: np.ndarray, cols: np.ndarray, disp: np.ndarray,
                     params: DemParams, mp: MatchParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """open3d statistical outlier removal on the points near the grid, then a second speckle
    pass on the disparity map (islands cut loose from wrong-match blobs).

    Returns
    -------
    disp : (H, W) float32 with the rejected pixels NaN
    keep : (N,) bool, points inside the grid and kept
    bad : (N,) bool, points rejected
    """
    x0, x1, y0, y1 = grid.bounds
    inside = (P[:, 0] >= x0) & (P[:, 0] < x1) & (P[:, 1] >= y0) & (P[:, 1] < y1)
    mg = 10 * grid.cell_mm     # the filter sees a margin, so the grid's edge is no cloud edge
    near = (P[:, 0] >= x0 - mg) & (P[:, 0] < x1 + mg) & (P[:, 1] >= y0 - mg) & (P[:, 1] < y1 + mg)
    bad = np.zeros(len(P), bool)
    bad[near] = voxel_outliers(P[near], params.outlier_voxel_mm, params.outlier_neighbors, params.outlier_std)
    disp = disp.copy()
    disp[rows[bad], cols[bad]] = np.nan
    before = np.isfinite(disp)
    disp = remove_speckles(disp, mp.speckle_window, mp.speckle_range_px)
    bad |= ~np.isfinite(disp[rows, cols]) & before[rows, cols]
    return disp, inside & ~bad, bad


@dataclass(frozen=True)
class CellHeights:
    """Heights found for the grid cells.

    Attributes
    ----------
    z : (rows, cols) float
        mm, OSKM (NaN unknown).
    dz_dd : (rows, cols) float
        The height's sensitivity to disparity, mm/px.
    point_mean : (rows, cols) bool
        Cells whose height is their points' robust mean (the centre intersection failed).
    walls : (rows, cols) bool
        Cells cleared as next to a vertical wall (not to be filled).
    counts : dict
        Cell counts by outcome.
    """

    z: np.ndarray
    dz_dd: np.ndarray
    point_mean: np.ndarray
    walls: np.ndarray
    counts: dict[str, int]


def _cell_heights(grid: DemGrid, cells: CellStats, disp: np.ndarray, rect: Rectification,
                  oskm_to_rect: Transform, params: DemParams) -> CellHeights:
    """Heights at the cell centres: the centre intersection (seeded by the cell's robust point
    mean, or the nearest cell's: far cells may be smaller than a pixel's footprint), checked
    against the points; else the point mean of a well-covered cell; spikes and wall cells
    removed."""
    X, Y = grid.centers()
    have = np.isfinite(cells.z)
    z0 = _gap_free(cells.z)
    ch = heights_at_centres(X.ravel(), Y.ravel(), z0.ravel(), disp, rect, oskm_to_rect, jump_px=params.jump_px)
    zc = ch.z.reshape(grid.shape)
    with np.errstate(invalid="ignore"):
        agree = np.where(have, np.abs(zc - cells.z) <= np.maximum(4 * cells.spread, 3.0),
                         np.abs(zc - z0) <= params.seed_gap_mm)
    centre_ok = np.isfinite(zc) & agree
    fallback = have & ~centre_ok & (cells.count >= params.bin_fallback_count) & \
        (cells.spread <= params.bin_fallback_spread_mm) & (cells.offset <= params.bin_fallback_offset)
    z = np.where(centre_ok, zc, np.where(fallback, cells.z, np.nan))
    spikes = remove_dem_speckles(z, params.spike_max_cells, params.spike_jump_mm)
    walls = wall_cells(z, params.wall_jump_mm)
    z[walls] = np.nan
    counts = {"cells_centre_intersection": int(centre_ok.sum()), "cells_point_mean": int(fallback.sum()),
              "cells_spikes": int(spikes.sum()), "cells_walls": int(walls.sum())}
    return CellHeights(z, ch.dz_dd.reshape(grid.shape), fallback & np.isfinite(z), walls, counts)


def _occluded_cells(grid: DemGrid, z: np.ndarray, surface: np.ndarray, dz_dd: np.ndarray, sigma_d: float,
                    rig: Rig, oskm_to_osk: Transform, tol_mm: float) -> np.ndarray:
    """(rows, cols) bool: unknown cells, in both cameras' view, that the surface hides from one
    camera. The line-of-sight margin is ``tol_mm`` plus three local height σ (the surface's
    own noise is no wall)."""
    in_view = np.ones(grid.shape, bool)
    for cam, o2c in ((rig.left, rig.osk_to_left), (rig.right, rig.osk_to_right)):
        uv = project_cells(grid, surface, cam, o2c @ oskm_to_osk)
        with np.errstate(invalid="ignore"):
            in_view &= (uv[..., 0] >= 0) & (uv[..., 0] <= cam.width - 1) & (uv[..., 1] >= 0) & \
                (uv[..., 1] <= cam.height - 1)
    unknown = ~np.isfinite(z) & in_view
    occluded = np.zeros(grid.shape, bool)
    if not np.any(unknown) or not np.any(np.isfinite(dz_dd)):
        return occluded
    cells = np.argwhere(unknown)
    tol = tol_mm + 3.0 * sigma_d * _gap_free(dz_dd)[unknown]
    hidden = np.zeros(len(cells), bool)
    for o2c in (rig.osk_to_left, rig.osk_to_right):
        hidden |= occluded_from(grid, surface, cells, camera_centre_oskm(o2c @ oskm_to_osk), tol)
    occluded[cells[hidden, 0], cells[hidden, 1]] = True
    return occluded


def _shadow_cells(grid: DemGrid, z: np.ndarray, shadow: np.ndarray, rect: Rectification,
                  oskm_to_rect: Transform) -> np.ndarray:
    """(rows, cols) bool: known cells whose centre projects into a shadow pixel of the
    rectified left image."""
    X, Y = grid.centers()
    known = np.isfinite(z)
    Pr = oskm_to_rect.apply(np.stack([X[known], Y[known], z[known]], 1))
    u = np.rint(rect.f_px * Pr[:, 0] / Pr[:, 2] + rect.cx).astype(np.int64)
    v = np.rint(rect.f_px * Pr[:, 1] / Pr[:, 2] + rect.cy).astype(np.int64)
    w, h = rect.size
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    hit = np.zeros(len(Pr), bool)
    hit[ok] = shadow[v[ok], u[ok]]
    out = np.zeros(grid.shape, bool)
    out[known] = hit
    return out


def _sigma_map(z: np.ndarray, dz_dd: np.ndarray, cells: CellStats, point_mean: np.ndarray, filled: np.ndarray,
               sigma_d: float) -> np.ndarray:
    """Per-cell height σ (mm): the disparity precision through the height's sensitivity
    (``dz/dd · σ_d``); a cell whose height is its points' mean adds their spread (σ²/n: the
    cell's relief enters that mean); filled cells get the typical σ combined with the local
    relief of their neighbourhood."""
    med = float(np.nanmedian(dz_dd)) if np.any(np.isfinite(dz_dd)) else 1.0
    sens = np.where(np.isfinite(dz_dd), dz_dd, med)
    spread_term = np.where(point_mean & (cells.count > 0),
                           np.nan_to_num(cells.spread) ** 2 / np.maximum(cells.count, 1), 0.0)
    sigma = np.where(np.isfinite(z), np.sqrt((sens * sigma_d) ** 2 + spread_term), np.nan)
    if np.any(filled):
        measured = np.isfinite(z) & ~filled
        base = float(np.nanmedian(sigma[measured])) if np.any(measured) else 1.0
        sigma[filled] = np.sqrt(base ** 2 + local_std_masked(z, measured, 5)[filled] ** 2)
    return sigma


def build_survey_dem(left_img: np.ndarray, right_img: np.ndarray, rig: Rig, osk_to_oskm: Transform,
                     grid: DemGrid | None, params: DemParams = DemParams(),
                     match_params: MatchParams | None = None) -> SurveyDem:
    """Rectify, match, triangulate to OSKM, filter, and grid the survey pair.

    Parameters
    ----------
    left_img, right_img : (H, W) float32 arrays
        Survey images, [0, 1].
    rig : pipeline.photogrammetry.rig.Rig
        The adjusted orientation.
    osk_to_oskm : Transform
        The arm registration.
    grid : DemGrid or None
        The DEM grid (``survey.dem``); None: the area both cameras see.
    params : DemParams
    match_params : MatchParams or None

    Returns
    -------
    SurveyDem
    """
    mp = match_params or MatchParams()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        t1 = time.perf_counter()
        timings[name] = round(t1 - t0, 3)
        t0 = t1

    rect = stereo_rectify(rig.left, rig.right, rig.left_to_right)
    L = rectify_image(np.asarray(left_img, np.float32), rect.maps_left)
    R = rectify_image(np.asarray(right_img, np.float32), rect.maps_right)
    cov_l = rectified_coverage(rect.maps_left, rig.left)
    cov_r = rectified_coverage(rect.maps_right, rig.right)
    Lm, Rm = to_uint8_image(L), to_uint8_image(R)
    oskm_to_osk = osk_to_oskm.inverse()
    oskm_to_rect = Transform(rect.R_left, np.zeros(3), "left", "rect") @ rig.osk_to_left @ oskm_to_osk
    lap("rectify")

    d_min, n_disp = scene_disparity_range(Lm, Rm, rect, oskm_to_rect, grid, params, mp)
    lap("range")
    m = match_stereo(Lm, Rm, d_min, n_disp, mp, L, R, cov_l, cov_r)
    disp = np.where(cov_l, m.disparity, np.nan).astype(np.float32)
    lap("match")

    rows, cols, P = _oskm_points(rect, disp, oskm_to_rect.inverse())
    if grid is None:
        if len(P) < 100:
            raise StageFailure("survey/left.png", "too few matched pixels to find the area both cameras see")
        grid = grid_from_points(P, params.cell_mm)
    lap("triangulate")
    disp, keep, bad = _reject_outliers(grid, P, rows, cols, disp, params, mp)
    lap("outliers")

    cells = bin_points(grid, P[keep])
    if not np.any(np.isfinite(cells.z)):
        raise StageFailure("survey/left.png", "no matched point falls inside the DEM grid")
    ch = _cell_heights(grid, cells, disp, rect, oskm_to_rect, params)
    z, dz_dd = ch.z, ch.dz_dd
    lap("heights")

    sigma_d = params.sigma_d_px
    flags = np.zeros(grid.shape, np.uint8)
    occluded = _occluded_cells(grid, z, _smooth_gap_free(z, 7), dz_dd, sigma_d, rig, oskm_to_osk,
                               params.occlusion_tol_mm)
    flags[occluded] |= FLAG_OCCLUDED
    filled = fill_holes(z, ~occluded & ~ch.walls, params.fill_max_cells)
    flags[filled] |= FLAG_FILLED
    lap("occlusion_fill")

    shadow = shadow_mask(L, cov_l, params.shadow_ratio)
    flags[_shadow_cells(grid, z, shadow, rect, oskm_to_rect)] |= FLAG_SHADOW
    sigma = _sigma_map(z, dz_dd, cells, ch.point_mean, filled, sigma_d)
    lap("flags_sigma")

    stats = {
        "d_min_px": d_min, "n_disp_px": n_disp, "lr_sigma_px": m.lr_sigma_px, "sigma_d_px": sigma_d,
        "rectified_size": list(rect.size), "matched_fraction": float(np.isfinite(m.disparity)[cov_l].mean()),
        "points_in_grid": int(keep.sum()), "outlier_points": int(bad.sum()),
        "cells": grid.rows * grid.cols, "cells_known": int(np.isfinite(z).sum()), **ch.counts,
        "cells_filled": int(filled.sum()), "cells_occluded": int((flags & FLAG_OCCLUDED > 0).sum()),
        "cells_shadow": int((flags & FLAG_SHADOW > 0).sum()),
        "known_fraction": float(np.isfinite(z).mean()), "timings_s": timings,
    }
    return SurveyDem(grid, z.astype(np.float32), sigma.astype(np.float32), flags, stats, rect, disp)


def local_std_masked(z: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """(rows, cols) standard deviation of ``z`` over the ``mask`` cells of each size×size window
    (0 where the window has none)."""
    w = mask.astype(float)
    zz = np.where(mask, z, 0.0)
    n = ndimage.uniform_filter(w, size, mode="nearest")
    m1 = ndimage.uniform_filter(zz, size, mode="nearest") / np.maximum(n, 1e-12)
    m2 = ndimage.uniform_filter(zz * zz, size, mode="nearest") / np.maximum(n, 1e-12)
    return np.where(n > 0, np.sqrt(np.maximum(m2 - m1 * m1, 0.0)), 0.0)


def _smooth_gap_free(z: np.ndarray, size: int) -> np.ndarray:
    """A gap-free surface for line-of-sight tests: known cells keep their height, unknown
    ones take the mean of the known cells in their size×size window (the nearest known
    cell's height where the window has none)."""
    known = np.isfinite(z)
    w = ndimage.uniform_filter(known.astype(float), size, mode="nearest")
    m = ndimage.uniform_filter(np.where(known, z, 0.0), size, mode="nearest") / np.maximum(w, 1e-12)
    near = _gap_free(z)
    return np.where(known, z, np.where(w > 1e-9, m, near))


def _gap_free(z: np.ndarray) -> np.ndarray:
    """A copy of ``z`` with every NaN cell set to its nearest known cell's height."""
    known = np.isfinite(z)
    if not np.any(known):
        return np.zeros_like(z)
    if np.all(known):
        return z.copy()
    _, (ri, ci) = ndimage.distance_transform_edt(~known, return_indices=True)
    return z[ri, ci]
