"""The per-cell height σ of the DEM (``dem/dem_sigma.tif``): a model from the measurement's physics.

A cell's height is where the vertical through its centre meets the surface measured by the
disparity map (:func:`pipeline.photogrammetry.dem.cells.heights_at_centres`). Its 1σ is

.. math::

    σ_h = \\sqrt{(s_h\\,σ_d)^2 + σ_{bin}^2}, \\qquad
    s_h = \\frac{ρ\\,z}{f\\,B}\\;\\frac{|\\mathbf n \\cdot \\hat{\\mathbf r}|}{n_z}

with the terms

- ``σ_d`` (px): the disparity's own precision at the pixel where the cell centre is seen,
  measured on the disparity map itself (:func:`disparity_sigma_map`): the local RMS of the
  disparity's departure from its smoothed surface. It follows whatever limits the match
  there (image noise, low contrast, blur, foreshortening on slopes, shadow), without any
  assumption on the texture.
- ``s_h`` (mm/px, :func:`height_per_disparity`): the height change of the cell for one pixel
  of disparity. A disparity error moves the measured point along the left camera's ray by
  ``ρ z / (f B)`` mm per px (``z = f B / d`` the depth along the optical axis, ``ρ`` the range
  from the camera, both mm; ``f`` px, ``B`` mm); a locally planar surface with unit normal
  ``n`` (OSKM, from the DEM's own gradient) shifted by ``δ`` along the unit ray ``r̂`` moves
  its height at a fixed (X, Y) by ``δ |n·r̂| / n_z``. On flat ground this is ``δ cos θ`` (θ
  the ray's zenith angle); on a face turned towards the camera ``|∇z|`` enters through
  ``n·r̂ / n_z = r̂_z − ∇z · r̂_xy``: the horizontal part of the point's displacement
  (the pixel footprint moving across the surface) times the slope.
- ``σ_bin`` (mm): a cell whose height is its points' robust mean (the centre intersection
  failed) adds the spread of those points and the slope times the distance of their centroid
  from the cell centre (:func:`measured_sigma`).

Filled cells (flag 4: interpolated across a hole) have no measurement of their own:
:func:`filled_sigma` combines the σ of the measured cells around them with the local relief
the interpolation may have missed (the scatter of the measured heights around about their
plane, :func:`plane_residual_std`).

The height sensitivity used before this model was the secant slope of the intersection's
residual, ``1 / |∂r/∂Z|``, which contains the bilinear gradient of the noisy disparity map
within one pixel and so varied by two orders of magnitude between neighbouring cells of the
same surface (on bench_small its correlation with the geometric ``s_h`` was 0.25): cells with a
small value got a σ of ~0.5 mm for errors of ~2 mm. It still serves the line-of-sight margin.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.photogrammetry.dem.cells import _gap_free, bilinear_nan, camera_centre_oskm, local_std_masked
from pipeline.photogrammetry.dem.grid import CellStats, DemGrid
from pipeline.photogrammetry.dem.rectify import Rectification
from pipeline.photogrammetry.geometry import Transform


def _masked_blur(a: np.ndarray, known: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian mean of ``a`` over the ``known`` pixels (normalized convolution), and the
    kernel weight of known pixels at each pixel ((H, W) each)."""
    w = known.astype(np.float32)
    ws = cv2.GaussianBlur(w, (0, 0), sigma_px)
    m = cv2.GaussianBlur(np.where(known, a, 0).astype(np.float32), (0, 0), sigma_px) / np.maximum(ws, 1e-6)
    return m, ws


def disparity_sigma_map(disp: np.ndarray, scale_px: float) -> np.ndarray:
    """The disparity's local precision σ_d, px, measured on the disparity map itself.

    ``r = d − G_s * d`` is the departure of each disparity from the Gaussian-smoothed
    disparity surface (scale ``s`` = ``scale_px``; a plane passes a symmetric smoothing
    unchanged, so ``r`` is the measurement's scatter, plus relief finer than ``s``); σ_d is the
    Gaussian-weighted RMS of ``r`` over the same scale, divided by ``√(1 − 2 w₀ + Σw²)`` =
    ``√(1 − 1 / (4π s²))``, the fraction of a white error's variance that the subtraction of
    its own smoothed value leaves (``w₀ = 1 / (2π s²)`` the kernel's centre weight,
    ``Σw² = 1 / (4π s²)``). Unknown pixels take no part (normalized convolution).

    Parameters
    ----------
    disp : (H, W) float32
        Rectified left disparity, px, NaN unknown.
    scale_px : float
        Smoothing and averaging scale ``s``, px. It must exceed the matcher's own window
        (over which the disparity errors are correlated: a smoother reference would follow
        them); :func:`pipeline.photogrammetry.dem.build_survey_dem` uses twice the
        sub-pixel refinement's Gaussian window.

    Returns
    -------
    (H, W) float32
        σ_d, px; NaN where no known pixel lies within the window (kernel weight < 1 %).
    """
    known = np.isfinite(disp)
    smooth, ws = _masked_blur(disp, known, scale_px)
    r = np.where(known, disp - smooth, 0.0).astype(np.float32)
    var, _ = _masked_blur(r * r, known, scale_px)
    white = 1.0 - 1.0 / (4.0 * np.pi * scale_px ** 2)
    return np.where(ws > 0.01, np.sqrt(np.maximum(var, 0.0) / white), np.nan).astype(np.float32)


def surface_gradient(z: np.ndarray, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(∂z/∂x, ∂z/∂y) of the DEM by central differences (unknown neighbours replaced by the
    nearest known height, so a cell next to a hole takes a one-sided difference), then
    averaged over 3×3 cells (the single-cell noise would otherwise tilt the normal).

    Parameters
    ----------
    z : (rows, cols) float
        Heights, mm, OSKM (NaN unknown).
    cell_mm : float

    Returns
    -------
    gx, gy : (rows, cols) float
        Slopes along OSKM X (columns) and Y (rows), mm/mm.
    """
    zf = _gap_free(np.asarray(z, float))
    gy, gx = np.gradient(zf, float(cell_mm))
    k = np.ones((3, 3), np.float32) / 9.0
    return (cv2.filter2D(gx.astype(np.float32), -1, k, borderType=cv2.BORDER_REPLICATE).astype(float),
            cv2.filter2D(gy.astype(np.float32), -1, k, borderType=cv2.BORDER_REPLICATE).astype(float))


def slope_standard_error(z: np.ndarray, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """How well :func:`surface_gradient` knows the slope: the standard deviation of the nine central
    differences it averages, over 3 (the standard error of their mean were they independent; the
    differences two cells apart share a height with opposite signs, so the true error of the mean
    is about 20 % smaller on white height noise). It grows with the heights' noise and with the
    steps that the nearest-height fill of holes leaves, and with real curvature.

    Parameters
    ----------
    z : (rows, cols) float
        Heights, mm, OSKM (NaN unknown).
    cell_mm : float

    Returns
    -------
    se_x, se_y : (rows, cols) float
        mm/mm, along OSKM X (columns) and Y (rows).
    """
    zf = _gap_free(np.asarray(z, float))
    gy, gx = np.gradient(zf, float(cell_mm))
    return (local_std_masked(gx, np.ones(gx.shape, bool), 3) / 3.0,
            local_std_masked(gy, np.ones(gy.shape, bool), 3) / 3.0)


def height_per_disparity(grid: DemGrid, z: np.ndarray, gx: np.ndarray, gy: np.ndarray, rect: Rectification,
                         oskm_to_rect: Transform, slope_se: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> np.ndarray:
    """``s_h = ρ z_r / (f B) · |n·r̂| / n_z``: the height change of each cell for one pixel of
    disparity error (mm/px), see the module docstring.

    With ``slope_se`` the tilt ``T = n·r̂ / n_z = r̂_z − gx r̂_x − gy r̂_y`` is taken as uncertain as
    the slope it is made of, and its RMS ``√(T² + se_x² r̂_x² + se_y² r̂_y²)`` is used: on a noisy or
    sparse DEM the estimated slope can make the ray graze the surface (``T ≈ 0``: a height that no
    disparity error moves) where the true surface is met at a fair angle. On the noisy DEM of a dim
    low-texture session (``bench/scenes/lowtex10_flat16.yaml``, the texture test off) the 16 cells
    beyond 10σ had ``s_h`` of 0.05–1.3 mm/px (12 of them below 0.5) against a median of 7.6; with the
    slopes' standard error the RMS of err/σ over its cells both cameras see fell from 1.85 to 0.98
    (``bench/dem_texture.py``), on ``bench/scenes/lowtex10_small.yaml`` from 1.29 to 0.97, on bench_small
    from 0.959 to 0.954.

    Parameters
    ----------
    grid : DemGrid
    z : (rows, cols) float
        Heights, mm, OSKM (NaN: no value).
    gx, gy : (rows, cols) float
        Surface slopes along OSKM X and Y (:func:`surface_gradient`).
    rect : Rectification
        ``f_px`` and ``baseline_mm``.
    oskm_to_rect : Transform
        OSKM → rectified left camera frame (its origin is the left camera centre).
    slope_se : (se_x, se_y) of (rows, cols) float, or None
        The slopes' standard errors (:func:`slope_standard_error`); None: the slopes are exact.

    Returns
    -------
    (rows, cols) float
        mm/px; NaN where z is NaN or the cell is behind the camera.
    """
    X, Y = grid.centers()
    P = np.stack([X, Y, z], -1).reshape(-1, 3)
    ok = np.isfinite(P[:, 2])
    out = np.full(len(P), np.nan)
    Pr = oskm_to_rect.apply(P[ok])
    depth = Pr[:, 2]
    rng = np.linalg.norm(Pr, axis=1)
    ray = P[ok] - camera_centre_oskm(oskm_to_rect)[None, :]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    # n ∝ (−gx, −gy, 1): n·r̂ / n_z = r̂_z − gx r̂_x − gy r̂_y
    tilt = np.abs(ray[:, 2] - gx.ravel()[ok] * ray[:, 0] - gy.ravel()[ok] * ray[:, 1])
    if slope_se is not None:
        tilt = np.sqrt(tilt ** 2 + (slope_se[0].ravel()[ok] * ray[:, 0]) ** 2
                       + (slope_se[1].ravel()[ok] * ray[:, 1]) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        along_ray = rng * depth / rect.fb                       # mm along the ray per px
        out[ok] = np.where(depth > 0, along_ray * tilt, np.nan)
    return out.reshape(grid.shape)


def sample_at_cells(grid: DemGrid, z: np.ndarray, img: np.ndarray, rect: Rectification,
                    oskm_to_rect: Transform) -> np.ndarray:
    """A rectified-left image (e.g. :func:`disparity_sigma_map`) sampled bilinearly where each
    cell's surface point (X, Y, z) projects; (rows, cols) float, NaN where z is NaN, the point
    projects outside, or a neighbouring pixel is NaN."""
    X, Y = grid.centers()
    P = np.stack([X, Y, z], -1).reshape(-1, 3)
    ok = np.isfinite(P[:, 2])
    out = np.full(len(P), np.nan)
    Pr = oskm_to_rect.apply(P[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        u = rect.f_px * Pr[:, 0] / Pr[:, 2] + rect.cx
        v = rect.f_px * Pr[:, 1] / Pr[:, 2] + rect.cy
    out[ok], _ = bilinear_nan(np.asarray(img, float), u, v)
    return out.reshape(grid.shape)


def measured_sigma(s_h: np.ndarray, sigma_d: np.ndarray, cells: CellStats, point_mean: np.ndarray,
                   slope: np.ndarray, cell_mm: float) -> np.ndarray:
    """σ_h of measured cells, mm: ``√((s_h σ_d)² + σ_bin²)``, where ``σ_bin`` is 0 for a centre
    intersection and, for a cell whose height is its points' mean, ``σ_bin² = spread² + (|∇z| ·
    offset · cell)²``: the spread of the points' heights (noise and the relief in the cell; not
    divided by √n: the cell spans about one matching window, so its points' errors are correlated
    and their mean is no more precise than one of them) and the slope times the horizontal distance
    between the points' centroid and the cell centre (the mean is the height of the centroid).

    Parameters
    ----------
    s_h : (rows, cols) float
        Height per disparity, mm/px (:func:`height_per_disparity`).
    sigma_d : (rows, cols) float
        Disparity σ at the cells, px (:func:`disparity_sigma_map`, :func:`sample_at_cells`).
    cells : CellStats
        The binned points: ``spread`` (mm), ``offset`` (cells).
    point_mean : (rows, cols) bool
        Cells whose height is the points' robust mean.
    slope : (rows, cols) float
        ``|∇z|`` (mm/mm, :func:`surface_gradient`).
    cell_mm : float

    Returns
    -------
    (rows, cols) float, mm (NaN where s_h or σ_d is NaN)
    """
    pm = point_mean & (cells.count > 0)
    bin_var = np.where(pm, np.nan_to_num(cells.spread) ** 2
                       + (np.nan_to_num(slope) * np.nan_to_num(cells.offset) * cell_mm) ** 2, 0.0)
    return np.sqrt((s_h * sigma_d) ** 2 + bin_var)


def plane_residual_std(z: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """(rows, cols) RMS residual of the ``mask`` cells' heights about the least-squares plane
    through them in each ``window``×``window`` neighbourhood (``√(RSS / (n − 3))``, mm): the relief
    a smooth interpolation misses (a plane it reproduces exactly, so the slope does not count).
    Where the window has fewer than 6 such cells, or they lie on one line, their plain standard
    deviation; 0 where none.

    Parameters
    ----------
    z : (rows, cols) float
        Heights, mm.
    mask : (rows, cols) bool
        Cells taking part (finite z).
    window : int
        Neighbourhood, cells (odd).
    """
    rows, cols = z.shape
    w = mask.astype(float)
    zc = np.where(mask, z - (float(np.median(z[mask])) if np.any(mask) else 0.0), 0.0)
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    x -= cols / 2
    y -= rows / 2

    def box(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_64F, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)

    n, sx, sy = box(w), box(w * x), box(w * y)
    sxx, sxy, syy = box(w * x * x), box(w * x * y), box(w * y * y)
    sz, sxz, syz, szz = box(zc), box(zc * x), box(zc * y), box(zc * zc)
    A = np.stack([np.stack([n, sx, sy], -1), np.stack([sx, sxx, sxy], -1), np.stack([sy, sxy, syy], -1)], -2)
    b = np.stack([sz, sxz, syz], -1)
    with np.errstate(divide="ignore", invalid="ignore"):     # the cells' spread about their centroid
        cxx, cyy, cxy = (sxx - sx * sx / n, syy - sy * sy / n, sxy - sx * sy / n)
    spread = cxx * cyy - cxy * cxy
    # a plane needs cells off one line: collinear cells (a one-cell-wide strip) make A singular
    fit = (n >= 6) & (spread > 1e-6 * np.square(cxx + cyy))
    rss = np.zeros(z.shape)
    if np.any(fit):
        beta = np.linalg.solve(A[fit], b[fit][..., None])[..., 0]
        rss[fit] = szz[fit] - np.sum(beta * b[fit], -1)
    out = np.sqrt(np.maximum(rss, 0.0) / np.maximum(n - 3, 1.0))
    return np.where(fit, out, local_std_masked(z, mask, window))


def filled_sigma(z: np.ndarray, sigma: np.ndarray, measured: np.ndarray, window: int = 5) -> np.ndarray:
    """σ of cells without a measurement of their own (interpolated or unknown σ), mm: the RMS σ
    of the measured cells in the ``window``×``window`` neighbourhood (the median σ of all
    measured cells where none is near) combined with the relief the interpolation may have
    missed (:func:`plane_residual_std` of the measured heights around).

    Parameters
    ----------
    z, sigma : (rows, cols) float
        Heights and σ, mm (σ used where ``measured``).
    measured : (rows, cols) bool
        Cells with their own measurement and a finite σ.
    window : int
        Neighbourhood, cells.

    Returns
    -------
    (rows, cols) float, mm, for every cell.
    """
    base_all = float(np.median(sigma[measured])) if np.any(measured) else 1.0
    w = measured.astype(np.float32)
    k = np.ones((window, window), np.float32)
    n = cv2.filter2D(w, -1, k, borderType=cv2.BORDER_CONSTANT)
    s2 = cv2.filter2D(np.where(measured, sigma, 0.0).astype(np.float32) ** 2, -1, k, borderType=cv2.BORDER_CONSTANT)
    base = np.where(n > 0.5, np.sqrt(s2 / np.maximum(n, 1e-6)), base_all)
    return np.sqrt(base ** 2 + plane_residual_std(z, measured, window) ** 2)


__all__ = ["disparity_sigma_map", "filled_sigma", "height_per_disparity", "measured_sigma", "plane_residual_std",
           "sample_at_cells", "slope_standard_error", "surface_gradient"]
