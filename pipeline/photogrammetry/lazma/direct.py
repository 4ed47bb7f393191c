"""The direct (intensity-based) alignment's parts: the volume the GZU can occupy, the change mask,
the coarse shift by masked NCC, ECC's affine start, per-patch Lucas–Kanade with gain and offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- GZU region




# --------------------------------------------------------------------------- direct (intensity-based) alignment
#
# The GZU need not carry distinctive corners: the image motion of whatever the GZU shows
# (texture, painted stripes, its edges and silhouette, shadows on it) is measured by
# intensity-based alignment of small patches over the changed region (masked NCC for the
# coarse shift, ECC for an affine start, then inverse-compositional Lucas–Kanade per patch,
# with the patch's structure tensor as its information, so edges count in the direction
# they constrain), and the motion is fitted in OSKM as a horizontal rigid motion with a
# height per point (see ``fit_motion``).


def gzu_volume_mask(shape: tuple[int, int], rig: Rig, reg: Registration, axis_xy: np.ndarray, radius_mm: float,
                    z_lo: float, z_hi: float, box: tuple[int, int, int, int]) -> np.ndarray:
    """(H, W) bool: pixels inside ``box`` whose left-camera ray passes within ``radius_mm``
    (horizontally) of the vertical axis at ``axis_xy`` (OSKM) between the heights ``z_lo`` and
    ``z_hi``: where the GZU can appear, whatever its shape inside that cylinder."""
    H, W = shape
    x0, y0, x1, y1 = box
    # the rays of a grid every ``step`` px (the volume's outline is smooth), each pixel
    # taking its nearest grid point's answer
    step = 4
    gx = np.arange(x0, x1 + step, step, dtype=float)
    gy = np.arange(y0, y1 + step, step, dtype=float)
    yy, xx = np.meshgrid(gy, gx, indexing="ij")
    uv = np.stack([xx.ravel(), yy.ravel()], 1)
    left_to_oskm = reg.osk_to_oskm @ rig.osk_to_left.inverse()
    d = rig.left.rays(uv) @ left_to_oskm.R.T
    c = left_to_oskm.t
    pa = c + ((z_hi - c[2]) / d[:, 2])[:, None] * d
    pb = c + ((z_lo - c[2]) / d[:, 2])[:, None] * d
    a, b = pa[:, :2] - axis_xy, pb[:, :2] - axis_xy
    ab = b - a
    s = np.clip(-np.sum(a * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(a + s[:, None] * ab, axis=1)
    inside = (dist <= radius_mm).reshape(yy.shape)
    iy = np.clip(np.rint((np.arange(y0, y1 + 1) - y0) / step).astype(int), 0, len(gy) - 1)
    ix = np.clip(np.rint((np.arange(x0, x1 + 1) - x0) / step).astype(int), 0, len(gx) - 1)
    out = np.zeros((H, W), bool)
    out[y0:y1 + 1, x0:x1 + 1] = inside[np.ix_(iy, ix)]
    return out


BACKGROUND_MIN_PX = 500
"""Fewest pixels outside the region for :func:`change_mask`'s ``background`` statistics."""


def change_mask(ref: np.ndarray, ctl: np.ndarray, region: np.ndarray, grow_px: int,
                with_noise: bool = True, background: bool = False) -> tuple[np.ndarray, float]:
    """(H, W) bool: what changed between the images inside ``region`` (the arm moved, the
    window and the spacecraft did not), grown by ``grow_px`` so that the GZU's edges and
    the texture next to them are inside; and the image noise σ (robust, of the difference;
    nan when not ``with_noise``).

    A pixel changed where the two (blurred) images differ by more than their difference's median
    and 6 robust σ of it. Those are measured over the window around ``region`` (most of it is
    static), or, with ``background``, over its pixels outside ``region`` alone, the reference first
    put on the control's tone there (quantile mapping): for a region the moving GZU fills, or a
    reference taken at another exposure, where every pixel of the window differs."""
    out = np.zeros(region.shape, bool)
    if not region.any():
        return out, 0.0
    x0, y0, x1, y1 = _bbox(region)
    H, W = region.shape
    g = 8 + int(grow_px)
    X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(W - 1, x1 + g), min(H - 1, y1 + g)
    sub = (slice(Y0, Y1 + 1), slice(X0, X1 + 1))
    reg = region[sub]
    r = np.asarray(ref[sub], np.float32)
    a = cv2.GaussianBlur(r, (0, 0), 1.5)
    b = cv2.GaussianBlur(np.asarray(ctl[sub], np.float32), (0, 0), 1.5)
    outside = background and int((~reg).sum()) >= BACKGROUND_MIN_PX
    static = ~reg if outside else np.ones_like(reg)
    if outside:
        q = np.linspace(1.0, 99.0, 50)
        a = np.interp(a, np.percentile(a[static], q), np.percentile(b[static], q)).astype(np.float32)
    d = np.abs(a - b)
    med = float(np.median(d[static]))
    noise_d = 1.4826 * float(np.median(np.abs(d[static] - med)))
    thr = max(6.0 * noise_d + med, 0.02)
    m = ((d > thr) & reg).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    k = 2 * int(grow_px) + 1
    m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    noise = float("nan")
    if with_noise:
        hp = r - cv2.GaussianBlur(r, (0, 0), 1.0)
        noise = 1.4826 * float(np.median(np.abs(hp[reg])))
    out[sub] = (m > 0) & reg
    return out, noise


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Inclusive box (x0, y0, x1, y1) of the mask's pixels (from its rows' and columns' any: no
    index of every pixel); ValueError when the mask is empty, as ``min`` of no pixels."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError("empty mask: no bounding box")
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def _dog(img: np.ndarray, s1: float, s2: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), s1) - cv2.GaussianBlur(img, (0, 0), s2)


def coarse_shift(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, max_shift_px: float) -> tuple[np.ndarray, float]:
    """Whole-pixel image shift (2,) ref → ctl of the masked reference region, by normalized
    cross-correlation of band-passed images (masked template matching over ± ``max_shift_px``,
    on images reduced so that the search is about ± 24 px); and the correlation peak."""
    k = max(1, int(round(max_shift_px / 24.0)))
    r = np.asarray(ref, np.float32)
    c = np.asarray(ctl, np.float32)
    if k > 1:
        r = cv2.resize(r, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA)
        c = cv2.resize(c, None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.float32), None, fx=1 / k, fy=1 / k, interpolation=cv2.INTER_AREA) > 0.5
    else:
        m = mask
    r, c = _dog(r, 1.0, 4.0), _dog(c, 1.0, 4.0)
    x0, y0, x1, y1 = _bbox(m)
    S = int(math.ceil(max_shift_px / k)) + 1
    templ = np.ascontiguousarray(r[y0:y1 + 1, x0:x1 + 1])
    tmask = np.ascontiguousarray(m[y0:y1 + 1, x0:x1 + 1].astype(np.float32))
    pad = cv2.copyMakeBorder(c, S, S, S, S, cv2.BORDER_REFLECT)
    search = np.ascontiguousarray(pad[y0:y1 + 1 + 2 * S, x0:x1 + 1 + 2 * S])
    res = cv2.matchTemplate(search, templ, cv2.TM_CCORR_NORMED, mask=tmask)
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    yy, xx = np.mgrid[0:res.shape[0], 0:res.shape[1]]
    res[(xx - S) ** 2 + (yy - S) ** 2 > (max_shift_px / k + 1) ** 2] = -1.0
    iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
    return np.array([(ix - S) * k, (iy - S) * k], float), float(res[iy, ix])


def ecc_affine(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, shift: np.ndarray,
               max_shift_px: float) -> np.ndarray | None:
    """Affine image motion (2, 3) ref → ctl (``ctl(A [x, 1]) ≈ ref(x)``) of the masked region by
    ``cv2.findTransformECC`` from ``shift``; None when ECC does not converge."""
    x0, y0, x1, y1 = _bbox(mask)
    H, W = ref.shape
    g = int(math.ceil(max_shift_px)) + 8
    X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(W - 1, x1 + g), min(H - 1, y1 + g)
    t = np.ascontiguousarray(ref[Y0:Y1 + 1, X0:X1 + 1], np.float32)
    i = np.ascontiguousarray(ctl[Y0:Y1 + 1, X0:X1 + 1], np.float32)
    tm = np.ascontiguousarray(mask[Y0:Y1 + 1, X0:X1 + 1].astype(np.uint8))
    # crop coordinates (the same crop of both images): x_i = A x_t + b  with  X = x + origin
    w = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32)
    try:
        _, w = cv2.findTransformECC(t, i, w, cv2.MOTION_AFFINE,
                                    (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5), tm, 5)
    except cv2.error:
        return None
    A = w[:, :2].astype(float)
    o = np.array([X0, Y0], float)
    b = w[:, 2].astype(float) + o - A @ o
    return np.column_stack([A, b])


@dataclass(frozen=True)
class PatchFlow:
    """Image motion of small reference patches into the control image.

    Attributes
    ----------
    uv_ref, uv_ctl : (N, 2) arrays, px
        Patch centres in the reference image and where they went in the control image.
    info : (N, 2, 2) array, px⁻²
        Information of ``uv_ctl`` (structure tensor / residual intensity variance): an edge
        constrains the motion across it only.
    n_candidates : int
        Patches tried (textured and inside the mask).
    n_static : int
        Patches dropped because they match better where they are (static background).
    init : (2, 3) array
        The affine start (ECC, else the coarse shift).
    method : str
    """

    uv_ref: np.ndarray
    uv_ctl: np.ndarray
    info: np.ndarray
    n_candidates: int
    n_static: int
    init: np.ndarray
    method: str


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at float coordinates (N, P) (border replicated)."""
    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def _ic_lk(R: np.ndarray, C: np.ndarray, cx: np.ndarray, cy: np.ndarray, ox: np.ndarray, oy: np.ndarray,
           d: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-compositional Lucas–Kanade of translating patches with gain and offset
    (zero-mean, variance-matched), all patches at once.

    Returns the displacements (N, 2), the structure tensors (N, 2, 2), the residual intensity
    RMS (N,) and the residual RMS of the static hypothesis (d = 0) (N,)."""
    gx = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(R, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    X = cx[:, None] + ox[None, :]
    Y = cy[:, None] + oy[None, :]
    T = _sample(R, X, Y).astype(np.float64)
    Gx = _sample(gx, X, Y).astype(np.float64)
    Gy = _sample(gy, X, Y).astype(np.float64)
    Tz = T - T.mean(axis=1, keepdims=True)
    Hm = np.stack([np.stack([np.sum(Gx * Gx, 1), np.sum(Gx * Gy, 1)], -1),
                   np.stack([np.sum(Gx * Gy, 1), np.sum(Gy * Gy, 1)], -1)], 1)
    lam = 1e-2 * np.trace(Hm, axis1=1, axis2=2)[:, None, None] * np.eye(2) + 1e-9 * np.eye(2)
    Hinv = np.linalg.inv(Hm + lam)
    sT = np.sqrt(np.sum(Tz * Tz, 1)) + 1e-12
    d = d.astype(np.float64).copy()

    def resid(dd: np.ndarray) -> np.ndarray:
        Iw = _sample(C, X + dd[:, :1], Y + dd[:, 1:]).astype(np.float64)
        Iz = Iw - Iw.mean(axis=1, keepdims=True)
        return Iz * (sT / (np.sqrt(np.sum(Iz * Iz, 1)) + 1e-12))[:, None] - Tz

    for _ in range(iters):
        e = resid(d)
        b = np.stack([np.sum(Gx * e, 1), np.sum(Gy * e, 1)], -1)
        step = np.einsum("nij,nj->ni", Hinv, b)
        d -= step
        if float(np.max(np.abs(step))) < 1e-3:
            break
    P = ox.size
    rms = np.sqrt(np.sum(resid(d) ** 2, 1) / (P - 4))
    rms0 = np.sqrt(np.sum(resid(np.zeros_like(d)) ** 2, 1) / (P - 4))
    return d, Hm, rms, rms0


def patch_flow(ref: np.ndarray, ctl: np.ndarray, mask: np.ndarray, init: np.ndarray, patch_px: int,
               noise: float, max_dev_px: float, min_contrast: float = 4.0, floor_px: float = 0.05) -> PatchFlow:
    """Patch motion over the mask: a grid of ``patch_px`` patches (no overlap), each started at
    the affine ``init`` and aligned by IC Lucas–Kanade (a coarse pass on blurred images, then a
    fine one). A patch is kept when it has structure (largest eigenvalue of its structure
    tensor ≥ ``min_contrast``² × noise² × patch pixels), it converged within ``max_dev_px``
    of the start, its residual is not an outlier, and it matches better moved than in place
    (else it is the static background: the LAZMA box, the bezel, the spacecraft)."""
    H, W = ref.shape
    half = patch_px // 2
    x0, y0, x1, y1 = _bbox(mask)
    gxs = np.arange(x0 + half, x1 - half + 1, patch_px)
    gys = np.arange(y0 + half, y1 - half + 1, patch_px)
    cx, cy = (a.ravel().astype(float) for a in np.meshgrid(gxs, gys))
    inside = (cx >= half + 2) & (cx < W - half - 2) & (cy >= half + 2) & (cy < H - half - 2)
    cx, cy = cx[inside], cy[inside]
    frac = cv2.boxFilter(mask.astype(np.float32), -1, (patch_px, patch_px))[cy.astype(int), cx.astype(int)]
    keep = frac >= 0.5
    cx, cy = cx[keep], cy[keep]
    oy, ox = (a.ravel().astype(float) for a in np.mgrid[-half:half + 1, -half:half + 1])
    R = np.asarray(ref, np.float32)
    C = np.asarray(ctl, np.float32)
    d0 = np.stack([init[0, 0] * cx + init[0, 1] * cy + init[0, 2] - cx,
                   init[1, 0] * cx + init[1, 1] * cy + init[1, 2] - cy], -1)
    # structure test on the unblurred reference
    _, Hm, _, _ = _ic_lk(R, C, cx, cy, ox, oy, d0, iters=0)
    lmax = np.linalg.eigvalsh(Hm)[:, 1]
    textured = lmax >= (min_contrast * max(noise, 1e-4)) ** 2 * ox.size
    cx, cy, d0 = cx[textured], cy[textured], d0[textured]
    n_cand = int(cx.size)
    if n_cand == 0:
        return PatchFlow(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), 0, 0, init, "direct")
    s_coarse = max(1.5, patch_px / 8.0)
    d, _, _, _ = _ic_lk(cv2.GaussianBlur(R, (0, 0), s_coarse), cv2.GaussianBlur(C, (0, 0), s_coarse), cx, cy,
                        ox, oy, d0)
    d, Hm, rms, rms0 = _ic_lk(R, C, cx, cy, ox, oy, d)
    ok = np.all(np.isfinite(d), axis=1) & (np.linalg.norm(d - d0, axis=1) <= max_dev_px)
    ok &= (cx + d[:, 0] >= half) & (cx + d[:, 0] < W - half) & (cy + d[:, 1] >= half) & (cy + d[:, 1] < H - half)
    med = float(np.median(rms[ok])) if ok.any() else 0.0
    ok &= rms <= 3.0 * med + 1e-6
    moved = np.linalg.norm(d, axis=1) > 0.5
    static = moved & (rms0 <= 1.2 * rms)
    ok &= ~static
    var = np.maximum(rms, 0.25 * med + 1e-6) ** 2
    cov = np.linalg.inv(Hm + 1e-9 * np.trace(Hm, axis1=1, axis2=2)[:, None, None] * np.eye(2)) * var[:, None, None]
    info = np.linalg.inv(cov + floor_px ** 2 * np.eye(2))
    uv_r = np.stack([cx, cy], -1)
    return PatchFlow(uv_r[ok], (uv_r + d)[ok], info[ok], n_cand, int(np.sum(static)), init, "direct")


