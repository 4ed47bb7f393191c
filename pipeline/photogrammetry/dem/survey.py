"""The digital elevation model: a regular OSKM X/Y grid of heights, built from a dense
rectified disparity map, and its products (σ map, flags, mesh, orthoimage).

Grid convention in memory (:class:`DemGrid`): ``(x0, y0)`` is the OSKM (X, Y) of the centre of
cell [0, 0]; columns run along +X, rows along +Y (row 0 has the smallest Y); heights are OSKM Z
in mm, NaN where unknown. The files are north-up (SESSION_FORMAT.md, ``dem/dem.json``
``row_axis: "-y"``); :meth:`DemGrid.to_json`/:meth:`~DemGrid.from_json` and
:func:`pipeline.common.io.write_geotiff`/:func:`pipeline.artifacts.read_dem_raster` convert.

Heights are taken at the cell centres (the paper: heights at the cell centres by
bilinear interpolation): for each cell centre the vertical line through it is
intersected with the measured surface, i.e. the height Z is found at which the point
(X, Y, Z) projects into the rectified left image where the bilinearly interpolated
disparity equals the point's own disparity. The per-cell robust mean of the
triangulated points seeds and checks that search.

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The DEM on a regular OSKM grid, heights at the cell centres; the manual DEM from the
   operator's picks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np

from pipeline.common.errors import StageFailure
from pipeline.common.workers import worker_count
from pipeline.photogrammetry.dem.cells import (
    CentreHeights,
    _gap_free,
    _smooth_gap_free,
    bilinear_nan,
    camera_centre_oskm,
    fill_holes,
    heights_at_centres,
    local_std_masked,
    occluded_from,
    remove_dem_speckles,
    wall_cells,
)
from pipeline.photogrammetry.dem.dense import (
    TONE_MISMATCH_MAX,
    DisparityBands,
    MatchParams,
    band_ranges,
    disparity_search_range,
    disparity_to_rect_points,
    match_brightness,
    match_stereo,
    remove_speckles,
    to_uint8_image,
    tone_curve,
    tone_mismatch,
)
from pipeline.photogrammetry.dem.grid import (
    FLAG_FILLED,
    FLAG_MEANINGS,
    FLAG_OCCLUDED,
    FLAG_SHADOW,
    CellStats,
    DemGrid,
    bin_points,
    grid_from_points,
)
from pipeline.photogrammetry.dem.outliers import disparity_plane_outliers, step_edge_pixels, voxel_outliers
from pipeline.photogrammetry.dem.params import DemParams
from pipeline.photogrammetry.dem.products import finite_stats, grid_mesh, orthoimage, project_cells, sample_dem
from pipeline.photogrammetry.dem.rectify import Rectification, rectified_coverage, rectify_image, stereo_rectify
from pipeline.photogrammetry.dem.sigma import (
    disparity_sigma_map,
    filled_sigma,
    height_per_disparity,
    measured_sigma,
    sample_at_cells,
    slope_standard_error,
    surface_gradient,
)
from pipeline.photogrammetry.dem.texture import (
    EpipolarTexture,
    NoiseModel,
    disparity_bound,
    signal_significance,
    survey_noise,
    survey_texture,
)
from pipeline.photogrammetry.geometry import Transform
from pipeline.photogrammetry.rig import Rig

T = TypeVar("T")

# --------------------------------------------------------------------------- the survey DEM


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
    d_min, n_disp, _, _, _ = scene_disparity_bands(left, right, rect, oskm_to_rect, grid, params, mp)
    return d_min, n_disp


def scene_disparity_bands(left: np.ndarray, right: np.ndarray, rect: Rectification, oskm_to_rect: Transform,
                          grid: DemGrid | None, params: DemParams, mp: MatchParams
                          ) -> tuple[int, int, DisparityBands, tuple[int, int], tuple[int, int]]:
    """:func:`scene_disparity_range` and, from the same coarse pass, the rectified rows to match
    ``(r0, r1)``, the left columns processed after SGBM ``(c0, c1)`` (:func:`grid_cols`; every column
    without a grid) and their row bands of ``params.band_rows`` rows: the bands of the whole pair that
    hold a row seeing the DEM grid when one is given (:func:`grid_rows`), else all, each searched
    over the range of the coarse disparities in and near it
    (:func:`pipeline.photogrammetry.dem.dense.band_ranges`; inside the DEM grid, with its 10 %
    margin, when one is given)."""
    f = params.coarse_factor
    small = rect.scaled(f)
    rect_to_oskm = oskm_to_rect.inverse()
    masks: list[np.ndarray] = []
    tight: list[np.ndarray] = []

    def in_grid(coarse) -> np.ndarray:
        if grid is None:
            ok = np.ones(coarse.disparity.shape, bool)
            tight.append(ok)
        else:
            P = rect_to_oskm.apply(disparity_to_rect_points(small, coarse.disparity).reshape(-1, 3))
            x0, x1, y0, y1 = grid.bounds

            def within(m: float) -> np.ndarray:
                return ((P[:, 0] > x0 - m) & (P[:, 0] < x1 + m) & (P[:, 1] > y0 - m) & (P[:, 1] < y1 + m)
                        ).reshape(coarse.disparity.shape)

            ok = within(0.1 * max(x1 - x0, y1 - y0))
            tight.append(within(ROWS_MARGIN_CELLS * grid.cell_mm))
        masks.append(ok)
        return ok

    d_min, n_disp, coarse = disparity_search_range(left, right, rect.fb / params.min_depth_mm, f, mp, in_grid,
                                                   prepass=True)
    wanted = masks[0] & np.isfinite(coarse.disparity)
    H = left.shape[0]
    bands = band_ranges(np.where(wanted, coarse.disparity * f, np.nan), f, H, d_min, n_disp,
                        params.band_rows, fallback_disp=coarse.disparity * f)
    cols = (0, left.shape[1])
    if grid is not None:     # the whole bands that hold the rows seeing the grid: each as it is matched alone
        bands = bands.within(*grid_rows(tight[0] & wanted, f, H, params.grid_rows_margin_px))
        cols = grid_cols(tight[0] & wanted, f, left.shape[1], params.grid_cols_margin_px)
    return d_min, n_disp, bands, (bands.starts[0], bands.starts[-1]), cols


ROWS_MARGIN_CELLS = 4
"""The rows matched (:func:`grid_rows`) are those of the coarse points within this many cells of the
DEM grid (their own error at 1/4 scale is a few mm), widened by ``DemParams.grid_rows_margin_px``."""


def grid_rows(wanted: np.ndarray, factor: int, height: int, margin_px: int) -> tuple[int, int]:
    """The full-resolution rows ``r0 … r1 − 1`` that span the coarse rows holding a ``wanted``
    pixel ((h, w) bool, coarse pass at 1/``factor``), widened by ``margin_px`` each side; ``r0`` a
    multiple of ``factor`` (so that the crop's coarse rows are whole). Every row (``0, height``)
    when nothing is wanted or ``margin_px`` is negative."""
    rows = np.nonzero(np.any(wanted, axis=1))[0]
    if margin_px < 0 or rows.size == 0:
        return 0, height
    r0 = max(0, int(rows[0]) * factor - int(margin_px)) // factor * factor
    r1 = min(height, (int(rows[-1]) + 1) * factor + int(margin_px))
    return r0, r1


def grid_cols(wanted: np.ndarray, factor: int, width: int, margin_px: int) -> tuple[int, int]:
    """The full-resolution columns ``c0 … c1 − 1`` that span the coarse columns holding a
    ``wanted`` pixel ((h, w) bool, coarse pass at 1/``factor``), widened by ``margin_px`` each
    side (:func:`grid_rows` across). Every column (``0, width``) when nothing is wanted or
    ``margin_px`` is negative."""
    return grid_rows(np.asarray(wanted).T, factor, width, margin_px)


def _oskm_points(rect: Rectification, disp: np.ndarray, rect_to_oskm: Transform
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every known rectified left pixel → (rows (N,), cols (N,), points (N, 3) mm OSKM)."""
    rows, cols = np.nonzero(np.isfinite(disp))
    Pr = disparity_to_rect_points(rect, disp[rows, cols], rows, cols)
    return rows, cols, apply_by_columns(rect_to_oskm, Pr)


def apply_by_columns(T: Transform, X: np.ndarray) -> np.ndarray:
    """``T.apply(X)`` for many points (N, 3) (float64 out; the same values to rounding), one output
    column at a time: numpy's matrix product of an (N, 3) by a 3 × 3 matrix takes 3–4 times as
    long (0.3 s CPU for the 1.8 M points of the 2048² bench pair)."""
    X = np.asarray(X)
    out = np.empty((len(X), 3), np.float64)
    for k in range(3):
        col = out[:, k]
        np.multiply(X[:, 0], T.R[k, 0], out=col)
        col += X[:, 1] * T.R[k, 1]
        col += X[:, 2] * T.R[k, 2]
        col += T.t[k]
    return out


def pixel_footprint_mm(rect: Rectification, disp: np.ndarray) -> np.ndarray:
    """Ground sample distance across the line of sight, ``Z / f = B / d`` (mm per px), of
    disparities ``disp`` (px)."""
    return rect.baseline_mm / np.asarray(disp, float)


def pixel_outliers(disp: np.ndarray, params: DemParams) -> tuple[np.ndarray | None, np.ndarray]:
    """The disparity map's own outlier masks ((H, W) bool each): the local-plane test's
    (:func:`pipeline.photogrammetry.dem.outliers.disparity_plane_outliers`; None unless
    ``params.outlier_test`` is ``"plane"``) and the near sides of depth steps
    (:func:`pipeline.photogrammetry.dem.outliers.step_edge_pixels`), the latter on a thread beside
    the former when there are two workers (both judge the same map: the same masks)."""
    def plane() -> np.ndarray | None:
        if params.outlier_test != "plane":
            return None
        return disparity_plane_outliers(disp, params.outlier_window_px, params.outlier_k, params.outlier_floor_px)

    def edges() -> np.ndarray:
        return step_edge_pixels(disp, params.step_margin_px, params.step_px, params.step_reach_px)

    if worker_count(2) > 1:
        with ThreadPoolExecutor(1) as ex:
            edge = ex.submit(edges)
            return plane(), edge.result()
    return plane(), edges()


def _reject_outliers(grid: DemGrid, P: np.ndarray, rows: np.ndarray, cols: np.ndarray, disp: np.ndarray,
                     rect: Rectification, params: DemParams, mp: MatchParams,
                     masks: tuple[np.ndarray | None, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """The outlier test of :class:`DemParams` (``outlier_test``: the local-plane test on the
    disparity map, or open3d's statistical outlier removal on the points near the grid with its
    voxel edge in pixel footprints), the near sides of depth steps, then a second speckle
    pass on the disparity map (islands cut loose from wrong-match blobs). ``masks``: the
    :func:`pixel_outliers` of ``disp`` when already computed (beside the points' triangulation).

    Returns
    -------
    disp : (H, W) float32 with the rejected pixels NaN
    keep : (N,) bool, points inside the grid and kept
    bad : (N,) bool, points rejected
    voxel_mm : float, the voxel edge used (NaN for the plane test)
    edge : (N,) bool, points rejected as on the near side of a depth step
    """
    x0, x1, y0, y1 = grid.bounds
    inside = (P[:, 0] >= x0) & (P[:, 0] < x1) & (P[:, 1] >= y0) & (P[:, 1] < y1)
    bad = np.zeros(len(P), bool)
    voxel = float("nan")
    plane_bad, edge_px = masks if masks is not None else pixel_outliers(disp, params)
    if plane_bad is not None:
        bad = plane_bad[rows, cols]
    else:
        mg = 10 * grid.cell_mm     # the filter sees a margin, so the grid's edge is no cloud edge
        near = (P[:, 0] >= x0 - mg) & (P[:, 0] < x1 + mg) & (P[:, 1] >= y0 - mg) & (P[:, 1] < y1 + mg)
        if np.any(near):
            voxel = params.outlier_voxel_px * float(np.median(pixel_footprint_mm(rect, disp[rows[near], cols[near]])))
            bad[near] = voxel_outliers(P[near], voxel, params.outlier_neighbors, params.outlier_std)
    edge = edge_px[rows, cols]
    bad |= edge
    disp = disp.copy()
    disp[rows[bad], cols[bad]] = np.nan
    before = np.isfinite(disp)
    disp = remove_speckles(disp, mp.speckle_window, mp.speckle_range_px)
    bad |= ~np.isfinite(disp[rows, cols]) & before[rows, cols]
    return disp, inside & ~bad, bad, voxel, edge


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


@dataclass(frozen=True)
class MeasuredSigmaParts:
    """What the σ map (:func:`_sigma_map`) takes from the measured cells only (those that have a
    height before the holes are filled): it does not wait for the occlusion test and the fill.

    Attributes
    ----------
    zm : (rows, cols) float
        The measured heights, mm (NaN elsewhere).
    gx, gy : (rows, cols) float
        Their surface gradient (:func:`surface_gradient`).
    s_h : (rows, cols) float
        Height per pixel of disparity, mm/px (:func:`height_per_disparity`).
    sd : (rows, cols) float
        The disparity's σ at the cells, px (:func:`disparity_precision` sampled there).
    scatter, bound : (rows, cols) float or None
        The measured scatter and the texture's bound at the cells (None without a bound).
    """

    zm: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    s_h: np.ndarray
    sd: np.ndarray
    scatter: np.ndarray | None
    bound: np.ndarray | None


def _measured_sigma_parts(grid: DemGrid, z_measured: np.ndarray, disp: np.ndarray, rect: Rectification,
                          oskm_to_rect: Transform, scale_px: float, texture_sigma_px: np.ndarray | None = None,
                          sd_measured: np.ndarray | None = None) -> MeasuredSigmaParts:
    """:class:`MeasuredSigmaParts` of the heights ``z_measured`` (the cells measured, NaN the others:
    the heights before the fill); the arguments as :func:`_sigma_map`'s."""
    zm = np.where(np.isfinite(z_measured), z_measured, np.nan)
    gx, gy = surface_gradient(zm, grid.cell_mm)
    s_h = height_per_disparity(grid, zm, gx, gy, rect, oskm_to_rect, slope_standard_error(zm, grid.cell_mm))
    if sd_measured is None:
        sd_measured = disparity_sigma_map(disp, scale_px)
    sd = sample_at_cells(grid, zm, disparity_precision(sd_measured, texture_sigma_px), rect, oskm_to_rect)
    scatter = bound = None
    if texture_sigma_px is not None:
        scatter = sample_at_cells(grid, zm, sd_measured, rect, oskm_to_rect)
        bound = sample_at_cells(grid, zm, np.where(np.isfinite(texture_sigma_px), texture_sigma_px, np.nan),
                                rect, oskm_to_rect)
    return MeasuredSigmaParts(zm, gx, gy, s_h, sd, scatter, bound)


def _sigma_map(grid: DemGrid, z: np.ndarray, cells: CellStats, point_mean: np.ndarray, filled: np.ndarray,
               disp: np.ndarray, rect: Rectification, oskm_to_rect: Transform, scale_px: float,
               texture_sigma_px: np.ndarray | None = None, sd_measured: np.ndarray | None = None,
               parts: MeasuredSigmaParts | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """Per-cell height σ (mm) by the model of :mod:`pipeline.photogrammetry.dem.sigma`: the
    disparity's local precision (measured on the disparity map at the scale ``scale_px``, and at
    least the precision that the image's texture and noise allow, ``texture_sigma_px``:
    :func:`disparity_precision`) through
    the height's geometric sensitivity to disparity (range, depth, baseline, the ray against
    the DEM's own surface normal), the standard error of the point mean where that is the
    height (their spread, and the slope times their centroid's distance from the centre), and for
    filled cells the σ and relief of the measured cells around them. ``sd_measured``: the
    :func:`disparity_sigma_map` of ``disp`` at ``scale_px`` when already computed (on another thread).
    ``parts``: :func:`_measured_sigma_parts` of the measured cells when already computed (beside the
    occlusion test and the fill; ``texture_sigma_px`` and ``sd_measured`` then unused): the same σ.

    Returns
    -------
    sigma : (rows, cols) float, mm (NaN where z is NaN)
    stats : dict, the medians of σ_d (px) and of the sensitivity (mm/px) over the measured cells; with a
        texture bound also its median there (px) and how many cells it sets the σ of
    """
    known = np.isfinite(z)
    measured = known & ~filled
    if parts is None:
        parts = _measured_sigma_parts(grid, np.where(measured, z, np.nan), disp, rect, oskm_to_rect, scale_px,
                                      texture_sigma_px, sd_measured)
    gx, gy, s_h, sd = parts.gx, parts.gy, parts.s_h, parts.sd
    sigma = measured_sigma(s_h, sd, cells, point_mean, np.hypot(gx, gy), grid.cell_mm)
    own = measured & np.isfinite(sigma)
    if np.any(known & ~own):
        sigma = np.where(known & ~own, filled_sigma(z, sigma, own), sigma)
    sigma = np.where(known, sigma, np.nan)
    stats = {"sigma_d_px_median": float(np.median(sd[own])) if np.any(own) else float("nan"),
             "height_per_disparity_mm_median": float(np.median(s_h[own])) if np.any(own) else float("nan"),
             "sigma_scale_px": float(scale_px)}
    if parts.bound is not None and parts.scatter is not None and np.any(own):
        scatter, bound = parts.scatter[own], parts.bound[own]
        stats["sigma_d_texture_bound_px_median"] = float(np.nanmedian(bound)) if np.any(np.isfinite(bound)) \
            else float("nan")
        with np.errstate(invalid="ignore"):
            stats["cells_sigma_from_texture_bound"] = int(np.sum(bound > scatter))
    return sigma, stats


def disparity_precision(measured_px: np.ndarray, texture_px: np.ndarray | None) -> np.ndarray:
    """(H, W) the disparity's σ, px: the scatter measured on the disparity map
    (:func:`disparity_sigma_map`), but never below the precision the matching window's texture
    allows against the image noise (:func:`pipeline.photogrammetry.dem.texture.disparity_bound`, a
    Cramér–Rao bound: no estimate from that window is more precise). Where the matcher fills a
    plain area by its smoothness penalties the fill is smooth and the measured scatter small; the
    bound then is what is honest. Where the texture is strong the bound is far below the scatter
    (at bench_small's measured cells a median 0.075 px against 0.18 px; on
    ``bench/scenes/lowtex10_small.yaml``, the terrain's albedo contrast at a tenth, 0.38 against
    0.44: the RMS of err/σ over the cells both cameras see falls from 1.36 to 1.29, and to 0.97
    with the slopes' uncertainty in :func:`height_per_disparity`). NaN in ``measured_px`` stays NaN;
    a non-finite bound is ignored."""
    if texture_px is None:
        return measured_px
    bound = np.where(np.isfinite(texture_px), texture_px, np.nan).astype(np.float32)
    return np.where(np.isfinite(measured_px), np.fmax(measured_px, bound), np.nan).astype(np.float32)


def refinement_window_px(mp: MatchParams) -> float:
    """The matcher's own window, px: the sub-pixel refinement's Gaussian σ, or half the SGBM block
    without refinement (at least 1)."""
    own = mp.refine_sigma_px if mp.refine_iterations > 0 else mp.block_size / 2
    return max(float(own), 1.0)


def sigma_scale_px(mp: MatchParams) -> float:
    """The scale (px) at which the disparity's precision is measured (:func:`disparity_sigma_map`):
    twice the matcher's own window (:func:`refinement_window_px`), over which its errors are
    correlated, so that the smoothed reference surface does not follow them."""
    return 2.0 * refinement_window_px(mp)


def texture_support(tex: EpipolarTexture, mp: MatchParams, min_z: float | None) -> np.ndarray:
    """(H, W) bool: rectified left pixels whose disparity the image texture can carry.

    Two tests (:func:`pipeline.photogrammetry.dem.texture.signal_significance`): the neighbourhood
    over which the DEM measures the disparity's scatter (:func:`sigma_scale_px`) carries an
    epipolar signal significant at ``min_z``; and the refinement's own window
    (:func:`refinement_window_px`) holds more gradient energy than its noise alone would (``z > 0``
    there; else the refinement's step is noise and its bound, :func:`disparity_bound`, infinite).
    The first alone would keep pixels whose own window is blank beside a textured edge (on the
    LAZMA box's plain top, along its edges: 11–26 of 285 cells on bench_small, wide_lowsun and
    dict5x5, 1.0–2.3 mm low on average); with the second none is kept. ``min_z`` None (or
    ``-inf``): every pixel.
    """
    if min_z is None or min_z == float("-inf"):
        return np.ones(tex.g.shape, bool)
    return (signal_significance(tex, sigma_scale_px(mp)) >= min_z) & \
        (signal_significance(tex, refinement_window_px(mp)) > 0)


def _start(pool: ThreadPoolExecutor | None, fn: Callable[..., T], *args: Any) -> Future[T]:
    """``fn(*args)`` on ``pool``'s thread, or at once in this one when there is no pool (an exception
    then kept in the future too: either way it is raised where the result is asked for)."""
    if pool is not None:
        return pool.submit(fn, *args)
    done: Future[T] = Future()
    try:
        done.set_result(fn(*args))
    except Exception as exc:     # noqa: BLE001 — re-raised by done.result(), as a pool's future does
        done.set_exception(exc)
    return done


def _survey_texture(noise: Future[tuple[NoiseModel, NoiseModel]], left_img: np.ndarray, right_img: np.ndarray,
                    L: np.ndarray, rect: Rectification) -> tuple[EpipolarTexture, dict[str, float]]:
    """:func:`survey_texture` with the noise models of ``noise`` (a future: its failure raised here)."""
    return survey_texture(left_img, right_img, L, rect, noise.result())


def _texture_bound(texture: Future[tuple[EpipolarTexture, dict[str, float]]], valid: np.ndarray, window_px: float
                   ) -> tuple[np.ndarray, dict[str, float]]:
    """:func:`texture_bound` of the epipolar texture ``texture`` (a future: its failure raised here):
    :func:`disparity_bound` over the ``valid`` pixels, and the noise models' figures."""
    tex, stats = texture.result()
    return disparity_bound(tex, valid, window_px), stats


def _measured_parts(grid: DemGrid, z_measured: np.ndarray, disp: np.ndarray, rect: Rectification,
                    oskm_to_rect: Transform, scale_px: float,
                    texture: Future[tuple[np.ndarray, dict[str, float]]], scatter: Future[np.ndarray]
                    ) -> MeasuredSigmaParts:
    """:func:`_measured_sigma_parts` with the texture's bound of ``texture`` and the scatter map of
    ``scatter`` (futures: their failures raised here)."""
    return _measured_sigma_parts(grid, z_measured, disp, rect, oskm_to_rect, scale_px, texture.result()[0],
                                 scatter.result())


def build_survey_dem(left_img: np.ndarray, right_img: np.ndarray, rig: Rig, osk_to_oskm: Transform,
                     grid: DemGrid | None, params: DemParams = DemParams(),
                     match_params: MatchParams | None = None, parallel_texture: bool = True,
                     rect: Rectification | None = None) -> SurveyDem:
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
    parallel_texture : bool
        Run the work that the matching and the heights do not wait for on a second thread: the
        raw images' noise models and the shadow mask beside the range pass, the image texture and
        its bound on the disparity beside the outlier test, the disparity's scatter map (the σ map's
        :func:`disparity_sigma_map`) beside the heights and the occlusion test (the same result;
        with one worker, :func:`pipeline.common.workers.worker_count`, in this thread).
    rect : Rectification or None
        The rig's rectification (:func:`pipeline.photogrammetry.dem.rectify.stereo_rectify` of
        ``rig``, maps included), computed when None.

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

    # the work nothing waits for at once on a second thread (OpenCV and numpy release the GIL); a
    # failure there (an image without unclipped pixels for its noise) is raised where the result is
    # used, so the refusals come in the order they did
    pool = ThreadPoolExecutor(max_workers=1) if parallel_texture and worker_count(2) > 1 else None
    try:
        return _build_survey_dem(left_img, right_img, rig, osk_to_oskm, grid, params, mp, rect, pool, timings, lap)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


def _build_survey_dem(left_img: np.ndarray, right_img: np.ndarray, rig: Rig, osk_to_oskm: Transform,
                      grid: DemGrid | None, params: DemParams, mp: MatchParams, rect: Rectification | None,
                      pool: ThreadPoolExecutor | None, timings: dict[str, float],
                      lap: Callable[[str], None]) -> SurveyDem:
    """:func:`build_survey_dem`'s body, ``pool`` its second thread (None: all in this one)."""
    noise = _start(pool, survey_noise, left_img, right_img)
    rect = rect if rect is not None else stereo_rectify(rig.left, rig.right, rig.left_to_right)
    L = rectify_image(np.asarray(left_img, np.float32), rect.maps_left)
    R = rectify_image(np.asarray(right_img, np.float32), rect.maps_right)
    cov_l = rectified_coverage(rect.maps_left, rig.left)
    cov_r = rectified_coverage(rect.maps_right, rig.right)
    # the shadows against the median of the whole imaged surface (cut to the rows and columns that
    # see the grid below)
    shadow_full = _start(pool, shadow_mask, L, cov_l, params.shadow_ratio)
    # the matcher and the refinement compare intensities: a right camera whose brightness scale
    # is not the left one's is put on it (the noise models keep the images as taken)
    curve = tone_curve(R, L, cov_r, cov_l)
    tone = tone_mismatch(curve)
    if curve is not None and tone > TONE_MISMATCH_MAX:
        R = match_brightness(R, curve)
    Lm, Rm = to_uint8_image(L), to_uint8_image(R)
    oskm_to_osk = osk_to_oskm.inverse()
    oskm_to_rect = Transform(rect.R_left, np.zeros(3), "left", "rect") @ rig.osk_to_left @ oskm_to_osk
    lap("rectify")

    d_min, n_disp, bands, (r0, r1), (c0, c1) = scene_disparity_bands(Lm, Rm, rect, oskm_to_rect, grid, params, mp)
    win = (slice(r0, r1), slice(c0, c1))
    full_rect, full_shape, n_coverage = rect, L.shape, int(cov_l.sum())
    lap("range")
    # the rectified left image's epipolar texture (for the σ map's bound) on the second thread
    # beside the matching; with the texture test it is needed before (in this thread, as before)
    early: Future[tuple[EpipolarTexture, dict[str, float]]] = \
        _start(pool if params.min_signal_z is None else None, _survey_texture, noise, left_img, right_img, L[win],
               rect.window(r0, r1, c0, c1))
    supported = np.ones(L.shape, bool)
    if params.min_signal_z is not None:
        supported[win] = texture_support(early.result()[0], mp, params.min_signal_z)
    # SGBM on the bands of those rows with the rows around them (as when matched alone); the rest
    # on those rows and left columns only (match_stereo crops its inputs to them)
    m = match_stereo(Lm, Rm, d_min, n_disp, mp, L, R, cov_l, cov_r, supported, bands, (c0, c1))
    rect = rect.window(r0, r1, c0, c1)
    L, cov_l = L[win], cov_l[win]
    disp = np.where(cov_l, m.disparity, np.nan).astype(np.float32)
    lap("match")
    # the texture's bound on the disparity on the second thread beside the outlier test, the heights
    # and the occlusion test (it needs only the matched pixels)
    texture = _start(pool, _texture_bound, early, np.isfinite(m.disparity), refinement_window_px(mp))
    lap("texture")

    # the disparity map's outlier tests on threads beside the points' triangulation (both read disp)
    side = ThreadPoolExecutor(max_workers=1) if worker_count(2) > 1 else None
    try:
        masks = _start(side, pixel_outliers, disp, params)
        rows, cols, P = _oskm_points(rect, disp, oskm_to_rect.inverse())
        given = grid is not None
        if grid is None:
            if len(P) < 100:
                raise StageFailure("survey/left.png", "too few matched pixels to find the area both cameras see")
            grid = grid_from_points(P, params.cell_mm)
        lap("triangulate")
        pixel_masks = masks.result()
    finally:
        if side is not None:
            side.shutdown(wait=False)     # idle once the masks are in (or a refusal: not waited for)
    disp, keep, bad, voxel_mm, edge = _reject_outliers(grid, P, rows, cols, disp, rect, params, mp, pixel_masks)
    # the disparity map is final: its scatter map for the σ on the second thread beside the heights
    scatter = _start(pool, disparity_sigma_map, disp, sigma_scale_px(mp))
    lap("outliers")

    cells = bin_points(grid, P[keep])
    if not np.any(np.isfinite(cells.z)):
        lo, hi = (np.percentile(P[:, :2], 2, axis=0), np.percentile(P[:, :2], 98, axis=0)) \
            if len(P) >= 100 else (None, None)
        x0, y0 = grid.x0 - grid.cell_mm / 2, grid.y0 - grid.cell_mm / 2
        x1, y1 = x0 + grid.cols * grid.cell_mm, y0 + grid.rows * grid.cell_mm
        if given and lo is not None and hi is not None and (x1 < lo[0] or x0 > hi[0] or y1 < lo[1] or y0 > hi[1]):
            # the manifest's grid lies apart from what the cameras see (rather than nothing matching)
            raise StageFailure("session.yaml: survey.dem", f"no matched point falls inside the grid X [{x0:.0f}, "
                                                           f"{x1:.0f}] Y [{y0:.0f}, {y1:.0f}] mm (OSKM); the survey "
                                                           f"pair's points lie in X [{lo[0]:.0f}, {hi[0]:.0f}] Y "
                                                           f"[{lo[1]:.0f}, {hi[1]:.0f}] mm")
        raise StageFailure("survey/left.png", "no matched point falls inside the DEM grid")
    ch = _cell_heights(grid, cells, disp, rect, oskm_to_rect, params)
    z, dz_dd = ch.z, ch.dz_dd
    lap("heights")

    # what the σ map takes from the measured cells (the heights before the fill: ``z`` is filled in
    # place, so a copy) on the second thread beside the occlusion test and the fill, after the
    # texture's bound and the scatter map there (the same thread, in that order)
    sigma_parts = _start(pool, _measured_parts, grid, z.copy(), disp, rect, oskm_to_rect, sigma_scale_px(mp),
                         texture, scatter)
    sigma_d = params.sigma_d_px
    flags = np.zeros(grid.shape, np.uint8)
    occluded = _occluded_cells(grid, z, _smooth_gap_free(z, 7), dz_dd, sigma_d, rig, oskm_to_osk,
                               params.occlusion_tol_mm)
    flags[occluded] |= FLAG_OCCLUDED
    filled = fill_holes(z, ~occluded & ~ch.walls, params.fill_max_cells)
    flags[filled] |= FLAG_FILLED
    lap("occlusion_fill")

    flags[_shadow_cells(grid, z, shadow_full.result()[win], rect, oskm_to_rect)] |= FLAG_SHADOW
    _, noise_stats = texture.result()
    sigma, sigma_stats = _sigma_map(grid, z, cells, ch.point_mean, filled, disp, rect, oskm_to_rect,
                                    sigma_scale_px(mp), parts=sigma_parts.result())
    lap("flags_sigma")

    stats = {
        "d_min_px": d_min, "n_disp_px": n_disp, "disparity_bands": len(bands),
        "sgbm_work_fraction": round(bands.disparities_searched() / (full_rect.size[1] * n_disp), 4),
        "lr_sigma_px": m.lr_sigma_px, "sigma_d_px": sigma_d, "rectified_size": list(full_rect.size),
        "right_tone_mismatch": round(tone, 4), "right_tone_matched": bool(tone > TONE_MISMATCH_MAX),
        "matched_rows": [r0, r1], "processed_cols": [c0, c1],
        "matched_fraction": float(np.isfinite(m.disparity)[cov_l].sum() / max(n_coverage, 1)),
        "texture_refused_fraction": float((~supported[win])[cov_l].mean()), **noise_stats,
        "points_in_grid": int(keep.sum()), "outlier_points": int(bad.sum()),
        "step_edge_points": int(edge.sum()),
        "outlier_voxel_mm": voxel_mm,
        "cells": grid.rows * grid.cols, "cells_known": int(np.isfinite(z).sum()), **ch.counts,
        "cells_filled": int(filled.sum()), "cells_occluded": int((flags & FLAG_OCCLUDED > 0).sum()),
        "cells_shadow": int((flags & FLAG_SHADOW > 0).sum()),
        "known_fraction": float(np.isfinite(z).mean()), **sigma_stats, "timings_s": timings,
    }
    disp_full = np.full(full_shape, np.nan, np.float32)
    disp_full[win] = disp
    return SurveyDem(grid, z.astype(np.float32), sigma.astype(np.float32), flags, stats, full_rect, disp_full)


__all__ = [
    "CellHeights",
    "CellStats",
    "CentreHeights",
    "DemGrid",
    "DemParams",
    "FLAG_FILLED",
    "FLAG_MEANINGS",
    "FLAG_OCCLUDED",
    "FLAG_SHADOW",
    "SurveyDem",
    "bilinear_nan",
    "bin_points",
    "build_survey_dem",
    "camera_centre_oskm",
    "disparity_plane_outliers",
    "fill_holes",
    "finite_stats",
    "grid_from_points",
    "grid_mesh",
    "heights_at_centres",
    "local_std_masked",
    "occluded_from",
    "orthoimage",
    "pixel_footprint_mm",
    "project_cells",
    "remove_dem_speckles",
    "sample_dem",
    "scene_disparity_range",
    "shadow_mask",
    "voxel_outliers",
    "wall_cells",
]
