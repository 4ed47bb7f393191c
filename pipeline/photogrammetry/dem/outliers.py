"""Outlier rejection of the dense DEM's points: a local-plane consistency test in disparity space
(the default), and the former statistical test on the point cloud (open3d).

Why disparity space: a plane in the scene is a plane in the rectified disparity map (for a
rectified pinhole pair ``d = f B / z`` and ``1 / z`` is affine in the pixel coordinates on a
plane), and the map samples every surface on the same pixel lattice whatever its tilt. A surface
seen at a grazing angle is sparse in 3-D (its points lie several mm apart along the slope), so
the neighbour-distance statistics of open3d's statistical outlier removal take its points for
outliers (on bench_small it rejected every point of 224 scored cells, 0.6 % of the DEM, most of
them on faces seen at 65–85° from their normal); in the disparity map the same face is an
ordinary, if steep, plane. A pixel is rejected when its disparity departs from the least-squares
plane of its neighbours by more than ``k`` times the standard deviation that departure should
have: the neighbours' own scatter about the plane (the disparity's local precision, plus relief
finer than the window) and the plane's prediction error at the pixel. Where the window straddles
a depth edge the scatter is large and nothing is rejected (edges are the left–right check's and
the speckle filter's business).

Neither test sees the one blunder left at a wall's top edge (:func:`step_edge_pixels`): behind a
wall the ground is hidden from one camera, the left–right check leaves a hole in the disparity
map there, and the matcher carries the wall top's disparity a pixel or two into the hole's edge
(foreground fattening). Those pixels continue the top face smoothly, so they pass the plane test,
and triangulated they put the top's height on cells over the wall's foot (gzu_checker_small cell
(8, 10): 164 mm off at a 165 mm step; gzu_stem_small: 13 cells 50–213 mm off). The pixels on the
near side of every depth step are dropped.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from pipeline.common.workers import worker_count

__all__ = ["disparity_plane_outliers", "step_edge_pixels", "plane_residuals", "voxel_outliers"]


def _window_sum(a: np.ndarray, kx: np.ndarray, ky: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """``Σ ky[Δv] kx[Δu] a[v + Δv, u + Δu]`` over the window (``dtype``, zero outside the image)."""
    return cv2.sepFilter2D(a, cv2.CV_32F if dtype == np.float32 else cv2.CV_64F, kx, ky,
                           borderType=cv2.BORDER_CONSTANT)


def plane_residuals(disp: np.ndarray, use: np.ndarray, window: int, min_neighbors: int = 8
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out local-plane residuals of a disparity map.

    For every known pixel the plane ``d ≈ a + b Δu + c Δv`` is fitted by least squares to the
    ``use`` pixels of the ``window`` × ``window`` square around it, the pixel itself excluded, and
    the pixel's disparity is compared with the plane's value ``a`` at it. The normal equations'
    sums are separable window filters of the pixel offsets (``Δu``, ``Δv``, their squares and
    product), so the fit costs a dozen filters of the image.

    Parameters
    ----------
    disp : (H, W) float32
        Rectified disparity, px, NaN unknown.
    use : (H, W) bool
        Pixels that take part in the fits (known and not yet rejected).
    window : int
        Odd side of the square, px.
    min_neighbors : int
        Fewer usable neighbours: no test (NaN).

    Returns
    -------
    r : (H, W) float64
        ``d − a``, px; NaN where unknown or not testable.
    s : (H, W) float64
        The standard deviation ``r`` should have: ``σ √(1 + (AᵀA)⁻¹₀₀)``, ``σ`` the neighbours'
        RMS about their plane (``n − 3`` degrees of freedom), ``A`` the design matrix, px; NaN
        likewise.
    """
    known = np.isfinite(disp)
    h = window // 2
    # the design's sums (window counts and moments of the pixel offsets) and their cofactors are
    # integers; below 2^24 (windows up to 11 px) they are exact in float32 (half the memory traffic
    # of float64, the same values); the disparities' sums in float64
    moment = window * 2 * sum(k * k for k in range(1, h + 1))        # the largest Σ Δu²
    design: type[np.floating] = np.float32 if moment * moment < 2 ** 24 else np.float64
    w = (use & known).astype(design)
    d = np.where(known, disp, 0.0).astype(np.float64)
    one = np.ones(2 * h + 1, design)
    lin = np.arange(-h, h + 1).astype(design)
    sq = lin * lin
    wd = w * d
    # the pixel's own term is left out: at Δu = Δv = 0 only the sums of 1, d and d² have one
    n = _window_sum(w, one, one, design) - w
    a, b = _window_sum(w, lin, one, design), _window_sum(w, one, lin, design)
    p, t, q = _window_sum(w, sq, one, design), _window_sum(w, one, sq, design), _window_sum(w, lin, lin, design)
    g0 = _window_sum(wd, one, one) - wd
    g1, g2 = _window_sum(wd, lin, one), _window_sum(wd, one, lin)
    sdd = _window_sum(wd * d, one, one) - wd * d
    # normal equations [[n, a, b], [a, p, q], [b, q, t]] θ = g; their symmetric inverse by cofactors
    c00, c01, c02 = p * t - q * q, b * q - a * t, a * q - p * b
    c11, c12, c22 = n * t - b * b, a * b - n * q, n * p - a * a
    n = n.astype(np.float64)
    det = n * c00 + a.astype(np.float64) * c01 + b.astype(np.float64) * c02
    test = known & (n >= max(min_neighbors, 4)) & (det > 1e-9 * np.maximum(n, 1.0) ** 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_det = np.where(test, 1.0 / det, np.nan)
        plane = (c00 * g0 + c01 * g1 + c02 * g2) * inv_det
        fit = (c00 * g0 * g0 + c11 * g1 * g1 + c22 * g2 * g2
               + 2 * (c01 * g0 * g1 + c02 * g0 * g2 + c12 * g1 * g2)) * inv_det
        # the neighbours' residual sum of squares about their plane: Σd² − gᵀA⁻¹g
        sigma = np.sqrt(np.maximum(sdd - fit, 0.0) / np.maximum(n - 3.0, 1.0))
        r = d - plane
        s = sigma * np.sqrt(1.0 + np.maximum(c00 * inv_det, 0.0))
    return r, s


def disparity_plane_outliers(disp: np.ndarray, window: int = 9, k: float = 5.0, floor_px: float = 0.05,
                             iterations: int = 2, tile: int = 128, threads: int | None = None) -> np.ndarray:
    """(H, W) bool: known pixels whose disparity is inconsistent with the local plane of their
    neighbours, ``|r| > k √(s² + floor²)`` (:func:`plane_residuals`).

    The test is iterated: pixels rejected by one pass take no part in the next pass's fits (a
    cluster of outliers does not hide itself by inflating its neighbours' scatter), and the
    pixels near them are judged again against the cleaner planes (only the ``tile``² blocks
    that hold a newly rejected pixel are recomputed, with a margin of one window). The first
    pass runs on strips of ``4·tile`` rows with the same margin (the same result, with the
    memory of a strip: at 2048² the whole image's sums took about 0.8 GB); with several threads the
    strips are as much narrower, so that those running at once hold the memory of one.

    Parameters
    ----------
    disp : (H, W) float32
        Rectified disparity, px, NaN unknown.
    window : int
        Odd side of the neighbourhood, px.
    k : float
        Rejection threshold in standard deviations.
    floor_px : float
        Smallest standard deviation, px (the sub-pixel refinement's own resolution: a perfectly
        smooth neighbourhood does not make a pixel's quantization an outlier).
    iterations : int
        Passes.
    tile : int
        Block size of the later passes, px.
    threads : int or None
        Threads of the first pass (its strips are independent); None:
        :func:`pipeline.common.workers.worker_count`.
    """
    known = np.isfinite(disp)

    def judge(d: np.ndarray, use: np.ndarray) -> np.ndarray:
        r, s = plane_residuals(d, use, window)
        with np.errstate(invalid="ignore"):
            return np.isfinite(d) & (np.abs(r) > k * np.sqrt(s * s + floor_px * floor_px))

    H, W = disp.shape
    m = 2 * window
    bad = np.zeros(disp.shape, bool)
    n_threads = worker_count(H // tile) if threads is None else max(1, int(threads))
    strip = max(tile, 4 * tile // n_threads)    # n strips at a time hold the memory of one

    def first_pass(i0: int) -> None:     # the first pass in strips of rows: a dozen float64 sums
        a0, a1 = max(i0 - m, 0), min(i0 + strip + m, H)     # of the strip only, not of the image
        bad[i0:i0 + strip] = judge(disp[a0:a1], known[a0:a1])[i0 - a0:i0 - a0 + strip]

    starts = list(range(0, H, strip))
    if n_threads > 1:    # the strips are independent; OpenCV's filters and numpy's array ops release the GIL
        with ThreadPoolExecutor(n_threads) as ex:
            list(ex.map(first_pass, starts))
    else:
        for i0 in starts:
            first_pass(i0)
    new = bad.copy()
    for _ in range(max(int(iterations), 1) - 1):
        if not np.any(new):
            break
        now = bad.copy()
        for i0 in range(0, H, tile):
            for j0 in range(0, W, tile):
                if not np.any(new[max(i0 - window, 0):i0 + tile + window, max(j0 - window, 0):j0 + tile + window]):
                    continue
                a0, b0 = max(i0 - m, 0), max(j0 - m, 0)
                blk = (slice(a0, min(i0 + tile + m, H)), slice(b0, min(j0 + tile + m, W)))
                res = judge(disp[blk], known[blk] & ~bad[blk])
                now[i0:i0 + tile, j0:j0 + tile] = res[i0 - a0:i0 - a0 + tile, j0 - b0:j0 - b0 + tile]
        new = now & ~bad
        bad = now
    return bad


def _row_gap_near_side(disp: np.ndarray, known: np.ndarray, margin_px: int, step_px: float) -> np.ndarray:
    """(H, W) bool: the first ``margin_px`` known pixels on the near side of every gap of unknown
    pixels along a row (however wide: an occlusion gap is as wide as the disparity step) whose
    two sides differ by more than ``step_px``."""
    out = np.zeros(disp.shape, bool)
    dk = np.diff(known.astype(np.int8), axis=1)     # −1: known → unknown after column j; +1: unknown → known
    r, c = np.nonzero(dk)
    t = dk[r, c]
    # events are in row-major order and alternate within a row: a −1 followed by a +1 in the same
    # row is a gap with a known pixel on either side (left at c, right at c' + 1)
    i = np.nonzero((t[:-1] == -1) & (t[1:] == 1) & (r[:-1] == r[1:]))[0]
    row, left, right = r[i], c[i], c[i + 1] + 1
    dl, dr = disp[row, left], disp[row, right]
    near_right, near_left = dr - dl > step_px, dl - dr > step_px
    W = disp.shape[1]
    for k in range(int(margin_px)):
        out[row[near_right], np.minimum(right[near_right] + k, W - 1)] = True
        out[row[near_left], np.maximum(left[near_left] - k, 0)] = True
    return out & known


def step_edge_pixels(disp: np.ndarray, margin_px: int, step_px: float, reach_px: int = 8,
                     min_hole_px: int = 200) -> np.ndarray:
    """(H, W) bool: known pixels on the near side of a depth step, within ``margin_px`` of it.

    A step is a known pixel within ``margin_px`` whose disparity is more than ``step_px``
    smaller; across a hole of the map (a connected unknown region of at least ``min_hole_px``
    pixels: the left–right check's rejections behind a wall, a strip the matcher gave up on),
    one within ``reach_px``; across a gap along a row (an occlusion: as wide as the step), the
    known pixel on its other side. The matcher carries the near surface's
    disparity a pixel or two across the step (foreground fattening, along the rows and across
    them), and those pixels continue the near surface smoothly, so no plane test sees them.
    Holes between equal disparities (a textureless spot, the unmatched dark of a cast shadow on
    the ground) keep their edges.

    Parameters
    ----------
    disp : (H, W) float32
        Rectified disparity, px, NaN unknown.
    margin_px : int
        Width of the marked band, px (0: none).
    step_px : float
        Smallest disparity drop that makes a step, px (above the drop of the steepest surface
        over ``reach_px``).
    reach_px : int
        How far across a hole the far side is looked for, px.
    min_hole_px : int
        Smaller holes are looked across only within ``margin_px``.
    """
    known = np.isfinite(disp)
    if margin_px <= 0 or not np.any(known):
        return np.zeros(disp.shape, bool)
    far = np.where(known, disp, np.inf).astype(np.float32)

    def lowest_within(r: int) -> np.ndarray:
        return cv2.erode(far, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))

    with np.errstate(invalid="ignore"):
        out = known & (disp - lowest_within(int(margin_px)) > step_px)
        n, labels, stats, _ = cv2.connectedComponentsWithStats((~known).astype(np.uint8), connectivity=8)
        big = stats[:, cv2.CC_STAT_AREA] >= min_hole_px
        big[0] = False                               # label 0: the known pixels
        near_hole = cv2.dilate(big[labels].astype(np.uint8), np.ones((3, 3), np.uint8),
                               iterations=int(margin_px)) > 0
        out |= known & near_hole & (disp - lowest_within(int(reach_px)) > step_px)
    return out | _row_gap_near_side(disp, known, margin_px, step_px)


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
