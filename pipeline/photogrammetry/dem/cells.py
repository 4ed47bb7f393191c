"""Per-cell heights of the DEM: heights at the cell centres from the disparity map, occlusion by
the surface itself, speckles, walls and hole filling.
"""


from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from pipeline.photogrammetry.dem.grid import DemGrid
from pipeline.photogrammetry.dem.rectify import Rectification
from pipeline.photogrammetry.geometry import Transform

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
    pixel are refused (NaN): no ridge or spike is made across occlusion edges. An unknown pixel
    is no step, but unknown pixels gather where the matcher fails (a plain surface, the edges of
    occlusions and shadows) and the disparities beside them are the least reliable: taking such
    samples from their known neighbours (when these carry half the bilinear weight; commit
    7a256c1) added 8–56 cells on each of seven small bench sessions (completeness +0.0002 to
    +0.0015), 3.3–6.6 mm RMS against truth, on dict5x5 4 of its 19 beyond 3σ and the maximum
    error 12.05 → 14.26 mm (``bench/dem_completeness.py --npz``, both runs' maps compared).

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
