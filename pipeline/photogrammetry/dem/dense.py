"""Rectification and dense stereo matching.

The survey pair is rectified with the adjusted orientation (both cameras turned to a
common orientation whose X axis is the baseline, one focal length, one principal
point), matched densely with OpenCV's semi-global matcher in both directions, and
the left disparity is kept where the two directions agree (the left–right check).
Disagreements are classified as occlusions (the right view sees something nearer
at the matched place) or mismatches. Disparities carry SGBM's sub-pixel (parabola)
refinement; isolated speckles are removed.

Conventions: pixels in the OpenCV convention (origin at the centre of the top-left
pixel); rectified disparity ``d = x_left - x_right`` (px, > 0 for points in front);
the rectified left frame ``rect`` has the left camera centre as origin, X along the
baseline, and ``X_rect = R_left @ X_left``.

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The working area's dense stereo model, from which the DEM is built.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.dem.rectify import Rectification

INVALID = np.float32(np.nan)


# --------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class MatchParams:
    """Semi-global matching settings (OpenCV SGBM, 3-way).

    Attributes
    ----------
    block_size : int
        Matched block size, px (odd).
    p1, p2 : float
        Smoothness penalties per block pixel (OpenCV uses ``p · block_size²``).
    uniqueness : int
        Margin (%) by which the best cost must beat the second best.
    lr_tol_px : float
        Left–right agreement bound, px.
    speckle_window : int
        Largest connected blob (px) that is removed as a speckle (0: off).
    speckle_range_px : float
        Disparity step that separates blobs, px.
    refine_iterations : int
        Gauss–Newton iterations of the image-based sub-pixel refinement
        (:func:`refine_subpixel`; 0: keep SGBM's parabola interpolation only).
    refine_sigma_px : float
        Gaussian window of the refinement, px.
    min_texture : float
        Pixels whose local intensity standard deviation (over the block, [0, 1] units)
        is below this are left unknown: a blank area (black sky, saturated patches)
        matches anywhere.
    lr_scale : int
        The right-reference pass of the left–right check runs at 1/``lr_scale``
        resolution (1: full; 2: a quarter of the pixels, for speed on large images; the
        agreement bound widens by ``lr_scale − 1`` px).
    """

    block_size: int = 3
    p1: float = 8.0
    p2: float = 32.0
    uniqueness: int = 10
    lr_tol_px: float = 1.0
    speckle_window: int = 100
    speckle_range_px: float = 2.0
    refine_iterations: int = 2
    refine_sigma_px: float = 2.0
    min_texture: float = 0.0015
    lr_scale: int = 1


def to_uint8_image(img: np.ndarray) -> np.ndarray:
    """[0, 1] float (or uint8) image → uint8 for the matcher."""
    if img.dtype == np.uint8:
        return img
    return np.clip(np.asarray(img, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


TONE_MISMATCH_MAX = 0.05
"""Largest :func:`tone_mismatch` left as it is (measured: 0.001–0.015 on pairs rendered alike,
with noise, JPEG artefacts, a blot on one lens, a tele lens; 0.47 with the right camera at
0.55 gain and gamma 1.3, where the matched fraction of the DEM fell from 0.98 to 0.32)."""


TONE_SAMPLES = 1 << 19
"""Pixels (every k-th valid one) a :func:`tone_curve`'s quantiles are taken from: their error is
below 1e-3 of the range (against 0.05, :data:`TONE_MISMATCH_MAX`), where all 4.5 million pixels
of a 2048² pair took 0.29 s (``np.quantile`` at 1024 levels; 0.06 s on the sample)."""


def _quantiles(values: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``np.quantile`` of every k-th of ``values`` (at most about :data:`TONE_SAMPLES` of them) at
    ``q``. (len(q),) float64. The sample is sorted first: the same order statistics, so the same
    values, but ``np.quantile``'s partition at a thousand levels of an unsorted sample took 36 ms
    of a 2048² pair's 2^19, sort and quantiles of the sorted one 11 ms."""
    return np.quantile(np.sort(values[::max(1, values.size // TONE_SAMPLES)]), q)


def tone_curve(img: np.ndarray, ref: np.ndarray, img_valid: np.ndarray, ref_valid: np.ndarray,
               levels: int = 1024) -> tuple[np.ndarray, np.ndarray] | None:
    """The monotone tone curve that gives ``img``'s valid pixels the brightness distribution of
    ``ref``'s (histogram specification), as knots ``(x, y)``; None when either has fewer than
    ``levels`` valid pixels.

    Parameters
    ----------
    img, ref : (H, W) float32 arrays
        Rectified images, [0, 1] (the right and the left one of the pair).
    img_valid, ref_valid : (H, W) bool arrays
        Where each has data (inside its original image).
    levels : int
        Quantiles the curve is made of.
    """
    a, b = img[img_valid], ref[ref_valid]
    if a.size < levels or b.size < levels:
        return None
    q = np.linspace(0.0, 1.0, levels)
    src, dst = _quantiles(a, q), _quantiles(b, q)
    src, first = np.unique(src, return_index=True)     # flat stretches (clipped ends): one knot each
    return src, dst[first]


def tone_mismatch(curve: tuple[np.ndarray, np.ndarray] | None) -> float:
    """How far a :func:`tone_curve` is from the identity: the median |y − x| over its knots
    between the 5th and 95th percentile of ``ref``, over that range (0: the cameras' brightness
    scales agree; NaN without a curve)."""
    if curve is None:
        return float("nan")
    x, y = curve
    lo, hi = np.quantile(y, [0.05, 0.95])
    mid = (y >= lo) & (y <= hi)
    return float(np.median(np.abs(y[mid] - x[mid])) / max(hi - lo, 1e-6))


def match_brightness(img: np.ndarray, curve: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``img`` mapped through a :func:`tone_curve`: two cameras of one pair that differ in gain,
    offset or gamma then look alike to a matcher whose cost compares intensities. (H, W) float32."""
    return np.interp(img, *curve).astype(np.float32)


def _sgbm(left: np.ndarray, right: np.ndarray, d_min: int, n_disp: int, p: MatchParams) -> np.ndarray:
    """One SGBM pass, left image as reference, (H, W) int16 disparity ×16 (< d_min·16: invalid).

    The pair is padded on the left by ``n_disp`` columns (replicated border) so that the
    columns ``d_min ≤ x < d_min + n_disp`` get a disparity too (OpenCV leaves that band
    invalid; columns left of ``d_min`` have no match in the right image at all)."""
    pad = n_disp
    lp = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    rp = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    bs = p.block_size
    cn = 1 if left.ndim == 2 else left.shape[2]
    sgbm = cv2.StereoSGBM.create(minDisparity=d_min, numDisparities=n_disp, blockSize=bs,
                                 P1=int(p.p1 * cn * bs * bs), P2=int(p.p2 * cn * bs * bs),
                                 disp12MaxDiff=-1, uniquenessRatio=p.uniqueness,
                                 speckleWindowSize=0, speckleRange=0, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    return sgbm.compute(lp, rp)[:, pad:]


@dataclass(frozen=True)
class DisparityBands:
    """Row bands of the rectified pair, each searched over its own disparity range.

    The scene's disparity changes mostly from row to row (the ground recedes up the image), so a
    band of rows spans a fraction of the whole pair's range: SGBM's cost is proportional to the
    disparities searched, and per band it searches only those.

    Attributes
    ----------
    starts : (n + 1,) tuple of int
        Band ``i`` holds rows ``starts[i] ≤ y < starts[i + 1]`` (``starts[0] = 0``, the last the
        image height; of :meth:`within`, the rows of the bands kept).
    d_min, n_disp : (n,) tuple of int
        Each band's search range, px (``n_disp`` a multiple of 16).
    """

    starts: tuple[int, ...]
    d_min: tuple[int, ...]
    n_disp: tuple[int, ...]

    @staticmethod
    def whole(height: int, d_min: int, n_disp: int) -> DisparityBands:
        """One band: the whole pair over one range."""
        return DisparityBands((0, int(height)), (int(d_min),), (int(16 * np.ceil(n_disp / 16)),))

    def __len__(self) -> int:
        return len(self.d_min)

    def row_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """Each row's search range: (H,) int d_min, (H,) int d_min + n_disp."""
        reps = np.diff(self.starts)
        lo = np.repeat(np.asarray(self.d_min, np.int64), reps)
        return lo, lo + np.repeat(np.asarray(self.n_disp, np.int64), reps)

    def within(self, r0: int, r1: int) -> DisparityBands:
        """The bands that hold a row ``r0 ≤ y < r1`` (their own rows and ranges; ``starts[0]`` then
        the first one's first row)."""
        i = [k for k in range(len(self)) if self.starts[k + 1] > r0 and self.starts[k] < r1] or [0]
        a, b = i[0], i[-1] + 1
        return DisparityBands(self.starts[a:b + 1], self.d_min[a:b], self.n_disp[a:b])

    def disparities_searched(self) -> int:
        """Σ over the bands of rows × disparities: the SGBM work, against ``H × n_disp`` for one band."""
        return int(np.sum(np.diff(self.starts) * np.asarray(self.n_disp)))


def band_ranges(coarse_disp: np.ndarray, factor: int, height: int, d_min: int, n_disp: int,
                band_rows: int = 256, reach_rows: int = 64, percentiles: tuple[float, float] = (0.5, 99.5),
                margin: float = 0.08, min_values: int = 50, fallback_disp: np.ndarray | None = None
                ) -> DisparityBands:
    """Per-band search ranges from a coarse disparity map, inside the pair's range.

    Parameters
    ----------
    coarse_disp : (h, w) float
        Disparities of the coarse pass, full-resolution px, NaN where unknown or not wanted (e.g.
        outside the DEM grid).
    factor : int
        Downsampling of the coarse pass (coarse row ``i`` covers full rows ``i·factor …``).
    height : int
        Rows of the full-resolution pair.
    d_min, n_disp : int
        The pair's range (:func:`disparity_search_range`); no band searches beyond it.
    band_rows : int
        Rows per band (rounded to a multiple of 16); 0 or ≥ ``height``: one band.
    reach_rows : int
        A band's range covers the coarse disparities up to this many rows above and below it too.
    percentiles, margin : as :func:`disparity_search_range`
        Robust bounds of each band's coarse disparities, widened by ``margin`` of their span plus
        two coarse pixels each side.
    min_values : int
        A band with fewer coarse disparities takes those of ``fallback_disp`` (same shape; e.g. all
        the coarse pass found, where the grid leaves out the band), and with as few of those too
        the pair's range.
    fallback_disp : (h, w) float or None
    """
    n_disp = int(16 * np.ceil(n_disp / 16))
    if band_rows <= 0 or band_rows >= height:
        return DisparityBands.whole(height, d_min, n_disp)
    step = max(16, int(16 * round(band_rows / 16)))
    starts = list(range(0, height, step))
    if height - starts[-1] < step // 2 and len(starts) > 1:
        starts.pop()                       # a short last band joins the one above it
    starts.append(height)
    lows, counts = [], []
    top = d_min + n_disp
    for r0, r1 in zip(starts[:-1], starts[1:]):
        c0 = max(0, (r0 - reach_rows) // factor)
        c1 = min(coarse_disp.shape[0], -(-(r1 + reach_rows) // factor))
        v = coarse_disp[c0:c1]
        v = v[np.isfinite(v)]
        if v.size < min_values and fallback_disp is not None:
            v = fallback_disp[c0:c1]
            v = v[np.isfinite(v)]
        if v.size < min_values:
            lows.append(d_min)
            counts.append(n_disp)
            continue
        lo, hi = np.percentile(v, percentiles)
        span = hi - lo
        lo = max(float(d_min), lo - margin * span - 2 * factor)
        hi = min(float(top), hi + margin * span + 2 * factor)
        b_min = int(np.floor(lo))
        b_n = int(16 * np.ceil(max(hi - b_min, 16) / 16))
        if b_min + b_n > top:              # rounding up past the pair's range: shift down into it
            b_min = max(d_min, top - b_n)
        lows.append(b_min)
        counts.append(b_n)
    return DisparityBands(tuple(starts), tuple(lows), tuple(counts))


def _banded(fn: Callable[[int, int, int, int], np.ndarray], bands: DisparityBands, height: int, above: int,
            below: int, scale: int = 1) -> np.ndarray:
    """Run ``fn(r0, r1, d_min, n_disp) -> (r1 - r0, W) float32`` over each band, the band widened by
    ``above``/``below`` rows (SGBM's top-down path and its block need the rows around), the widened
    rows cut off again; the bands on threads (OpenCV releases the GIL). ``scale``: rows and
    disparities at 1/scale (the bands' rows then rounded to it)."""
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.common.workers import worker_count

    def one(i: int) -> tuple[int, np.ndarray]:
        r0, r1 = bands.starts[i] // scale, min(height, -(-bands.starts[i + 1] // scale))
        w0, w1 = max(0, r0 - above), min(height, r1 + below)
        out = fn(w0, w1, bands.d_min[i], bands.n_disp[i])
        return r0, out[r0 - w0:r1 - w0]

    if len(bands) == 1:
        return one(0)[1]
    # the costliest bands first (rows × disparities), so that no thread is left with a long one at
    # the end; each band is matched alone, so the order changes nothing in the result
    cost = np.diff(bands.starts) * np.asarray(bands.n_disp)
    order = sorted(range(len(bands)), key=lambda i: -int(cost[i]))
    with ThreadPoolExecutor(max_workers=worker_count(len(bands))) as pool:
        parts = dict(zip(order, pool.map(one, order)))
    return np.concatenate([parts[i][1] for i in range(len(bands))], axis=0)


def plain_sgbm(left: np.ndarray, right: np.ndarray, d_min: int, n_disp: int, block_size: int = 3) -> np.ndarray:
    """Reference: plain ``cv2.StereoSGBM`` (3-way, OpenCV's own LR check and speckle filter),
    float32 disparity (px), NaN where invalid. Used by the benchmark as the baseline."""
    bs = block_size
    cn = 1 if left.ndim == 2 else left.shape[2]
    sgbm = cv2.StereoSGBM.create(minDisparity=d_min, numDisparities=n_disp, blockSize=bs,
                                 P1=8 * cn * bs * bs, P2=32 * cn * bs * bs, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = sgbm.compute(left, right)
    return np.where(raw >= d_min * 16, raw.astype(np.float32) / 16.0, INVALID).astype(np.float32)


def _to_float(raw: np.ndarray, d_min: int) -> np.ndarray:
    return np.where(raw >= d_min * 16, raw.astype(np.float32) * np.float32(1 / 16), INVALID).astype(np.float32)


def local_std(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """(H, W) Gaussian-weighted local standard deviation of an image."""
    I = np.asarray(img, np.float32)
    mu = cv2.GaussianBlur(I, (0, 0), sigma_px)
    var = cv2.GaussianBlur(I * I, (0, 0), sigma_px) - mu * mu
    return np.sqrt(np.maximum(var, 0))


def remove_speckles(disp: np.ndarray, window: int, range_px: float) -> np.ndarray:
    """NaN out connected blobs smaller than ``window`` px (neighbours differing by ≤ ``range_px``)."""
    if window <= 0:
        return disp
    fixed = np.where(np.isfinite(disp), np.rint(disp * 16), -16).astype(np.int16)
    cv2.filterSpeckles(fixed, -16, int(window), int(round(range_px * 16)))
    return np.where(fixed >= 0, disp, INVALID).astype(np.float32)


@dataclass(frozen=True)
class StereoMatch:
    """Dense left-reference disparity after the left–right check.

    Attributes
    ----------
    disparity : (H, W) float32
        px; NaN where unknown.
    occluded : (H, W) bool
        The left–right check failed because the right view sees a nearer surface there
        (the point is hidden from the right camera).
    outside : (H, W) bool
        The matched position falls outside the right image.
    lr_sigma_px : float
        Robust spread of the left–right disparity difference, px (a disparity precision
        estimate: σ_d ≈ this / √2).
    d_min, n_disp : int
        The searched range (px).
    """

    disparity: np.ndarray
    occluded: np.ndarray
    outside: np.ndarray
    lr_sigma_px: float
    d_min: int
    n_disp: int


def left_right_check(disp_left: np.ndarray, disp_right: np.ndarray, tol_px: float,
                     right_valid: np.ndarray | None = None, x0: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Keep left disparities that the right view confirms.

    Parameters
    ----------
    disp_left : (H, W) float32
        Left-reference disparity (px, NaN invalid): left pixel x matches right x − d.
    disp_right : (H, W_r) float32
        Right-reference disparity (px, NaN invalid): right pixel x matches left x + d.
    tol_px : float
        Agreement bound, px.
    right_valid : (H, W_r) bool or None
        Where the right image has data; matches landing elsewhere are outside.
    x0 : int
        Column of the whole rectified image that ``disp_left``'s first column is (a crop of the
        left columns ``x0 … x0 + W − 1``; the right maps span the whole width ``W_r``).

    Returns
    -------
    keep : (H, W) bool
    occluded : (H, W) bool
        Failed, and the right disparity at the matched place exceeds the left one by more
        than ``tol_px`` (a nearer surface hides the point from the right camera).
    outside : (H, W) bool
        The matched place is outside the right image.
    diff : (H, W) float32
        ``disp_left − disp_right(x − disp_left)`` (NaN where undefined).
    """
    H, W = disp_left.shape
    xr = np.arange(x0, x0 + W, dtype=np.float32)[None, :] - np.nan_to_num(disp_left, nan=-1e6)
    xi = np.rint(xr).astype(np.int64)
    inside = (xi >= 0) & (xi < disp_right.shape[1])
    # each row's matched column gathered along the row (clipped into the image; the rest masked)
    xc = np.clip(xi, 0, disp_right.shape[1] - 1)
    if right_valid is not None:
        inside &= np.take_along_axis(right_valid, xc, axis=1)
    matched = np.where(inside, np.take_along_axis(disp_right, xc, axis=1), np.float32(np.nan)).astype(np.float32)
    diff = disp_left - matched
    have = np.isfinite(disp_left)
    keep = have & (np.abs(diff) <= tol_px)
    occluded = have & inside & ~keep & (~np.isfinite(matched) | (diff < -tol_px))
    outside = have & ~inside
    return keep, occluded, outside, diff.astype(np.float32)


def refine_subpixel(left: np.ndarray, right: np.ndarray, disp: np.ndarray, iterations: int = 2,
                    sigma_px: float = 2.0, max_step_px: float = 0.5, x0: int = 0,
                    threads: int | None = None) -> np.ndarray:
    """Sub-pixel refinement of a disparity map by windowed Gauss–Newton (1-D Lucas–Kanade).

    SGBM's parabola interpolation of the aggregated cost locks disparities towards whole
    pixels (errors up to ±0.2 px that depend on the fractional part, hence bands on a
    sloping surface). Here each disparity is moved to minimise, over a Gaussian window
    (``sigma_px``), the squared difference between the left image and the right image
    resampled (bicubic) at ``x − d``, after removing the window means of both (so a
    brightness offset between the cameras does not bias it).

    Parameters
    ----------
    left : (H, W) float32
        Rectified left image, [0, 1].
    right : (H, W_r) float32
        Rectified right image, [0, 1], the same rows.
    disp : (H, W) float32
        Disparity, px (NaN: unknown, left unknown).
    iterations : int
    sigma_px : float
    max_step_px : float
        Bound on each update, px.
    x0 : int
        Column of ``right`` that ``left``'s first column is (``left`` and ``disp`` a crop of the
        columns ``x0 … x0 + W − 1``).
    threads : int or None
        Strips of rows refined on this many threads, each with the rows its windows reach around it
        (the Gaussian's radius times ``iterations``), so every row is refined as in one piece (the
        same values); None: :func:`pipeline.common.workers.worker_count`.

    Returns
    -------
    (H, W) float32 refined disparity (NaN where ``disp`` is NaN).
    """
    if iterations <= 0:
        return disp
    from pipeline.common.workers import worker_count

    H = disp.shape[0]
    n = worker_count(2) if threads is None else max(1, int(threads))
    reach = (int(round(8 * sigma_px + 1)) | 1) // 2 * int(iterations) + 2     # OpenCV's float kernel radius
    if n > 1 and H >= 4 * reach * n:
        from concurrent.futures import ThreadPoolExecutor

        out = np.empty(disp.shape, np.float32)
        edges = np.linspace(0, H, n + 1).astype(int)

        def strip(i: int) -> None:
            r0, r1 = int(edges[i]), int(edges[i + 1])
            a0, a1 = max(0, r0 - reach), min(H, r1 + reach)
            out[r0:r1] = _refine(left[a0:a1], right[a0:a1], disp[a0:a1], iterations, sigma_px, max_step_px,
                                 x0)[r0 - a0:r1 - a0]

        with ThreadPoolExecutor(n) as ex:
            list(ex.map(strip, range(n)))
        return out
    return _refine(left, right, disp, iterations, sigma_px, max_step_px, x0)


def _refine(left: np.ndarray, right: np.ndarray, disp: np.ndarray, iterations: int, sigma_px: float,
            max_step_px: float, x0: int) -> np.ndarray:
    """:func:`refine_subpixel` of one piece of rows."""
    H, W = disp.shape
    L = np.asarray(left, np.float32)
    R = np.asarray(right, np.float32)
    gx = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=3) * np.float32(1 / 8)
    xs = np.broadcast_to(np.arange(x0, x0 + W, dtype=np.float32)[None, :], (H, W))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W)))
    valid = np.isfinite(disp)
    v = valid.astype(np.float32)
    d = np.where(valid, disp, 0).astype(np.float32)

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (0, 0), sigma_px)

    wsum = blur(v) + np.float32(1e-6)
    for _ in range(iterations):
        mx = xs - d
        Rw = cv2.remap(R, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        G = cv2.remap(gx, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        e = (L - Rw) * v
        Gv = G * v
        me = blur(e) / wsum
        mG = blur(Gv) / wsum
        num = blur(Gv * e) - mG * me * wsum
        den = blur(Gv * G) - mG * mG * wsum
        step = np.where(den > 1e-9, -num / np.maximum(den, 1e-12), 0.0)
        d = d + np.clip(step, -max_step_px, max_step_px).astype(np.float32) * v
    return np.where(valid, d, INVALID).astype(np.float32)


BAND_ROWS_ABOVE = 32
"""Rows above a band that its SGBM pass sees too (the top-down path settles over them)."""
BAND_ROWS_BELOW = 8
"""Rows below a band that its SGBM pass sees too (the block and the prefilter reach into them)."""


def left_disparity(left: np.ndarray, right: np.ndarray, bands: DisparityBands, params: MatchParams) -> np.ndarray:
    """Left-reference SGBM disparity (px, NaN invalid) over each band's range."""
    H = left.shape[0]

    def band(r0: int, r1: int, lo: int, nd: int) -> np.ndarray:
        return _to_float(_sgbm(left[r0:r1], right[r0:r1], lo, nd, params), lo)

    return _banded(band, bands, H, BAND_ROWS_ABOVE, BAND_ROWS_BELOW)


def right_disparity(left: np.ndarray, right: np.ndarray, d_min: int | DisparityBands, n_disp: int,
                    params: MatchParams) -> np.ndarray:
    """Right-reference disparity (px, NaN invalid; right pixel x matches left x + d) by the
    same SGBM on the mirrored pair, at 1/``params.lr_scale`` resolution (then upsampled:
    it only checks the left disparities). ``d_min`` a :class:`DisparityBands`: each band over its
    own range (``n_disp`` then unused)."""
    k = int(params.lr_scale)
    H, W = left.shape[:2]
    bands = d_min if isinstance(d_min, DisparityBands) else DisparityBands.whole(H, d_min, n_disp)
    if k > 1:
        size = (int(np.ceil(W / k)), int(np.ceil(H / k)))
        left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
    lm, rm = np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1])

    def band(r0: int, r1: int, b_min: int, b_n: int) -> np.ndarray:
        lo = b_min // k
        nd = int(16 * np.ceil((b_min + b_n - lo * k) / k / 16))
        return _to_float(_sgbm(lm[r0:r1], rm[r0:r1], lo, nd, params), lo)

    dr = _banded(band, bands, lm.shape[0], -(-BAND_ROWS_ABOVE // k), -(-BAND_ROWS_BELOW // k), k)[:, ::-1]
    r0, r1 = bands.starts[0], bands.starts[-1]
    if k > 1:     # nearest upsampling of the whole pair's rows, for the bands' rows only
        up = cv2.resize(np.arange(lm.shape[0], dtype=np.float32)[:, None], (1, H), interpolation=cv2.INTER_NEAREST)
        src = up[r0:r1, 0].astype(np.int64) - r0 // k
        dr = cv2.resize(dr * np.float32(k), (W, dr.shape[0]), interpolation=cv2.INTER_NEAREST)[src]
    return dr


def match_stereo(left: np.ndarray, right: np.ndarray, d_min: int, n_disp: int,
                 params: MatchParams = MatchParams(), left_f: np.ndarray | None = None,
                 right_f: np.ndarray | None = None, left_valid: np.ndarray | None = None,
                 right_valid: np.ndarray | None = None, supported: np.ndarray | None = None,
                 bands: DisparityBands | None = None, cols: tuple[int, int] | None = None) -> StereoMatch:
    """Dense matching with a left–right check and sub-pixel refinement.

    Parameters
    ----------
    left, right : (H, W) uint8 arrays
        Rectified images (as matched by SGBM).
    left_f, right_f : (H, W) float32 arrays or None
        The same images at full precision ([0, 1]) for the sub-pixel refinement
        (``left / 255`` when None).
    left_valid, right_valid : (H, W) bool arrays or None
        Where each rectified image has data (inside the original image); a match that
        lands outside ``right_valid`` counts as outside the right image. Both are eroded
        by the block size, since a block straddling the edge matches the black border.
    supported : (H, W) bool array or None
        Left pixels whose matching window carries a signal above the image noise
        (:func:`pipeline.photogrammetry.dem.texture.signal_significance`); the others are left
        unknown (before the speckle filter and the refinement). None: no such test.
    d_min : int
        Smallest disparity searched, px (≥ 0).
    n_disp : int
        Number of disparities searched (multiple of 16).
    params : MatchParams
    bands : DisparityBands or None
        Row bands searched each over its own range inside ``d_min … d_min + n_disp``
        (:func:`band_ranges`); None: the whole pair over that range. Bands of some rows only
        (:meth:`DisparityBands.within`): SGBM matches each with the rows around it from the
        whole images, everything after it runs on the bands' rows (the other inputs cropped to
        them), and the result holds those rows only (``starts[0] … starts[-1] − 1``).
    cols : (c0, c1) or None
        After SGBM (over the whole width), the left columns ``c0 … c1 − 1`` only: the left–right
        check, the texture test, the speckle filter and the refinement run on them (the right
        image and disparities whole, where those columns match), and the result holds those
        columns only. None: every column.

    Returns
    -------
    StereoMatch
    """
    n_disp = int(16 * np.ceil(n_disp / 16))
    bands = bands or DisparityBands.whole(left.shape[0], d_min, n_disp)
    rows = slice(bands.starts[0], bands.starts[-1])      # after SGBM, the bands' rows only
    crop = bands.starts[0] > 0 or bands.starts[-1] < left.shape[0]
    c0, c1 = (0, left.shape[1]) if cols is None else (max(0, int(cols[0])), min(left.shape[1], int(cols[1])))
    kernel = np.ones((params.block_size + 2,) * 2, np.uint8)

    def texture_mask() -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The left image's float rows and columns kept, where they carry texture (local std, inside the
        image, ``supported``), and the eroded ``right_valid``: SGBM's result is not needed for them."""
        lw = (left[rows] if crop else left)[:, c0:c1]
        lf_w = lw.astype(np.float32) / 255 if left_f is None else (left_f[rows] if crop else left_f)[:, c0:c1]
        tex = local_std(lf_w, max(1.0, params.block_size / 2)) >= params.min_texture
        if left_valid is not None:
            tex &= cv2.erode((left_valid[rows] if crop else left_valid)[:, c0:c1].astype(np.uint8), kernel) > 0
        if supported is not None:
            tex &= (supported[rows] if crop else supported)[:, c0:c1]
        rv_w = None if right_valid is None else \
            cv2.erode((right_valid[rows] if crop else right_valid).astype(np.uint8), kernel) > 0
        return lf_w, tex, rv_w

    # the right-reference pass on a thread beside the left one's bands (OpenCV releases the GIL), then
    # the texture mask on it: the cores stay busy while the last left bands finish
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.common.workers import worker_count

    if worker_count(2) > 1:
        with ThreadPoolExecutor(1) as ex:
            right_pass = ex.submit(right_disparity, left, right, bands, n_disp, params)
            masks = ex.submit(texture_mask)
            dl = left_disparity(left, right, bands, params)
            dr = right_pass.result()
            lf, textured, rv = masks.result()
    else:
        dl = left_disparity(left, right, bands, params)
        dr = right_disparity(left, right, bands, n_disp, params)
        lf, textured, rv = texture_mask()
    if crop:
        right_f, right = (None if right_f is None else right_f[rows]), right[rows]
    rf = right.astype(np.float32) / 255 if right_f is None else right_f      # the right image whole
    if (c0, c1) != (0, dl.shape[1]):                    # and the left columns c0 … c1 − 1 only
        dl = dl[:, c0:c1]
    keep, occluded, outside, diff = left_right_check(dl, dr, params.lr_tol_px + (params.lr_scale - 1), rv, c0)
    # a best match on the edge of the searched range is no match: the real one may lie beyond it
    lo, hi = (r[:, None] for r in bands.row_ranges())
    in_range = (dl > lo + 1) & (dl < hi - 2)
    disp = np.where(keep & textured & in_range, dl, INVALID).astype(np.float32)
    disp = remove_speckles(disp, params.speckle_window, params.speckle_range_px)
    if params.refine_iterations > 0:
        disp = refine_subpixel(lf, rf, disp, params.refine_iterations, params.refine_sigma_px, x0=c0)
    d = diff[keep]
    sigma = float(1.4826 * np.median(np.abs(d - np.median(d)))) if d.size else float("nan")
    return StereoMatch(disp, occluded & ~np.isfinite(disp), outside, sigma, int(d_min), n_disp)


PREPASS_MIN_DISP = 64
"""A coarse range pass (:func:`disparity_search_range`) over more disparities than this is
preceded by its pre-pass at half its resolution."""
PREPASS_PERCENTILES = (0.05, 99.95)
"""The pre-pass's bounds of the disparities it found (all of them, not only the DEM grid's)."""
PREPASS_MARGIN = 0.25
"""The pre-pass's range widened by this fraction of its span and four of its pixels each side."""


def _prepass_range(ls: np.ndarray, rs: np.ndarray, n_disp: int, params: MatchParams) -> tuple[int, int]:
    """The disparities ``(d_min, n_disp)`` (pixels of ``ls``; ``n_disp`` a multiple of 16) that a
    pass at half the resolution of ``ls``/``rs`` over ``0 … n_disp`` finds: their
    :data:`PREPASS_PERCENTILES`, widened by :data:`PREPASS_MARGIN` of the span and four of its
    pixels (eight of ``ls``'s) each side, inside ``0 … n_disp``; the whole ``0 … n_disp`` when it
    finds fewer than 50."""
    h, w = ls.shape[0] // 2, ls.shape[1] // 2
    nd = int(16 * np.ceil(min(n_disp / 2, w - 16) / 16))
    pre = match_stereo(cv2.resize(ls, (w, h), interpolation=cv2.INTER_AREA),
                       cv2.resize(rs, (w, h), interpolation=cv2.INTER_AREA), 0, max(16, nd), params)
    vals = pre.disparity[np.isfinite(pre.disparity)]
    if vals.size < 50:
        return 0, n_disp
    lo, hi = np.percentile(vals, PREPASS_PERCENTILES) * 2
    span = hi - lo
    lo = max(0, int(np.floor(lo - PREPASS_MARGIN * span - 8)))
    hi = min(float(n_disp), hi + PREPASS_MARGIN * span + 8)
    return lo, max(16, int(16 * np.ceil((hi - lo) / 16)))


def disparity_search_range(left: np.ndarray, right: np.ndarray, d_max_px: float, factor: int = 4,
                           params: MatchParams = MatchParams(),
                           mask_fn: Callable[[StereoMatch], np.ndarray] | None = None,
                           percentiles: tuple[float, float] = (0.5, 99.5), margin: float = 0.08,
                           prepass: bool = False) -> tuple[int, int, StereoMatch]:
    """Measure the scene's disparity range on a coarse (1/``factor``) pass.

    Parameters
    ----------
    left, right : (H, W) uint8
        Rectified images.
    d_max_px : float
        Largest disparity that could occur (full resolution), px.
    factor : int
        Downsampling of the coarse pass.
    mask_fn : callable or None
        ``mask_fn(coarse_match) -> (h, w) bool`` selecting the coarse pixels whose range
        matters (e.g. those inside the DEM grid); all valid ones when None.
    percentiles : (float, float)
        Robust bounds of the kept disparities.
    margin : float
        Relative widening of the range.
    prepass : bool
        When the coarse pass would search more than :data:`PREPASS_MIN_DISP` disparities, it
        searches only the range of every disparity a pass at half its resolution finds
        (:func:`_prepass_range`), which costs an eighth of it per disparity.

    Returns
    -------
    d_min, n_disp : int
        Full-resolution search range (``n_disp`` a multiple of 16).
    coarse : StereoMatch
        The coarse match (disparities in coarse pixels).
    """
    h, w = left.shape[0] // factor, left.shape[1] // factor
    ls = cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA)
    rs = cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA)
    nd = int(16 * np.ceil(min(d_max_px / factor, w - 16) / 16))
    lo_c, nd_c = 0, max(16, nd)
    if prepass and nd_c > PREPASS_MIN_DISP:
        lo_c, nd_c = _prepass_range(ls, rs, nd_c, params)
    coarse = match_stereo(ls, rs, lo_c, nd_c, params)
    sel = np.isfinite(coarse.disparity)
    if mask_fn is not None:
        sel &= mask_fn(coarse)
    vals = coarse.disparity[sel]
    if vals.size < 50:
        return 0, max(16, nd * factor), coarse
    lo, hi = np.percentile(vals, percentiles) * factor
    span = hi - lo
    lo = max(0.0, lo - margin * span - 2 * factor)
    hi = hi + margin * span + 2 * factor
    d_min = int(np.floor(lo))
    n_disp = int(16 * np.ceil((hi - d_min) / 16))
    return d_min, n_disp, coarse


# --------------------------------------------------------------------------- filling (dense output)


def fill_disparity(disp: np.ndarray, guide: np.ndarray, radius: int = 5) -> np.ndarray:
    """A full-density disparity map: holes take the farther (smaller) of the nearest valid
    disparities to their left and right on the same row (holes are mostly occlusions,
    which belong to the background), then an image-guided weighted median smooths the
    filled values; measured pixels keep their value.

    Parameters
    ----------
    disp : (H, W) float32
        px, NaN unknown.
    guide : (H, W) uint8
        The reference image (edges of the median follow its edges).
    radius : int
        Weighted-median radius, px.

    Returns
    -------
    (H, W) float32, NaN only on rows without any measurement.
    """
    H, W = disp.shape
    have = np.isfinite(disp)
    cols = np.arange(W)[None, :]
    left_idx = np.maximum.accumulate(np.where(have, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(have, cols, W)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(H)[:, None]
    lv = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, W - 1)], np.inf)
    rv = np.where(right_idx < W, disp[rows, np.clip(right_idx, 0, W - 1)], np.inf)
    filled = np.minimum(lv, rv)
    filled = np.where(np.isfinite(filled), filled, np.nan).astype(np.float32)
    filled = np.where(have, disp, filled)
    smooth = cv2.ximgproc.weightedMedianFilter(guide, np.nan_to_num(filled, nan=0.0).astype(np.float32), radius)
    out = np.where(have, disp, smooth).astype(np.float32)
    out[~np.isfinite(filled)] = np.nan
    return out


# --------------------------------------------------------------------------- triangulation


def disparity_to_rect_points(rect: Rectification, disp: np.ndarray, rows: np.ndarray | None = None,
                             cols: np.ndarray | None = None) -> np.ndarray:
    """Rectified disparity → points in the rectified left frame.

    ``Z = f B / d``, ``X = (x − cx) Z / f``, ``Y = (y − cy) Z / f``.

    Parameters
    ----------
    rect : Rectification
    disp : (N,) or (H, W) float array
        Disparity, px (NaN gives NaN points).
    rows, cols : (N,) arrays or None
        Pixel coordinates of ``disp`` when it is a flat list; the full grid otherwise.

    Returns
    -------
    (N, 3) or (H, W, 3) float32, mm, frame ``rect``.
    """
    disp = np.asarray(disp, np.float32)
    if rows is None:
        H, W = disp.shape
        rows, cols = np.mgrid[0:H, 0:W].astype(np.float32)
    Z = np.float32(rect.fb) / np.where(disp > 0, disp, np.nan).astype(np.float32)
    X = (np.asarray(cols, np.float32) - np.float32(rect.cx)) * Z / np.float32(rect.f_px)
    Y = (np.asarray(rows, np.float32) - np.float32(rect.cy)) * Z / np.float32(rect.f_px)
    return np.stack([X, Y, Z], axis=-1)


def depth_sigma_mm(rect: Rectification, disp: np.ndarray, sigma_d_px: float) -> np.ndarray:
    """Depth precision ``σ_Z = Z² σ_d / (f B)`` (mm) for disparities (px)."""
    Z = rect.fb / np.asarray(disp, float)
    return Z * Z * sigma_d_px / rect.fb
