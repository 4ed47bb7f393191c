"""Sub-pixel dot centres: rays cast in the board plane, edge points by the area rule, conics fitted
in the rectified plane (the pole–polar correction), and each centre's σ.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera

from .homography import apply_h_batch, fit_homographies, h_jacobian_batch
from .models import BoardModel, DetectorParams, DotSet
from .stats import nanmedian_rows, nanpercentile_rows

# --------------------------------------------------------------------------- dot refinement


@dataclass(frozen=True)
class RaySamples:
    """Image samples along board-plane rays, for D dots × K rays × M samples."""

    px: np.ndarray          # (D, K, M, 2) sample positions, px
    values: np.ndarray      # (D, K, M)
    rho: np.ndarray         # (D, K, M) board-plane radius of each sample, mm
    valid: np.ndarray       # (D, K) the ray stays on the board, off the markers, inside the image


def ray_count(radius_px: float, p: DetectorParams) -> int:
    return int(np.clip(round(2 * np.pi * radius_px * p.rays_per_px / 4) * 4, p.min_rays, p.max_rays))


def sample_rays(img: np.ndarray, cam: Camera, model: BoardModel, centers_uv: np.ndarray, Hs: np.ndarray,
                n_rays: int, p: DetectorParams) -> RaySamples:
    """Sample the image along K board-plane rays around each dot centre.

    Parameters
    ----------
    img : (H, W) float32 image
    cam : Camera used to distort the board rays into the image
    model : BoardModel
    centers_uv : (D, 2) board-plane centres the rays start from, mm
    Hs : (D, 3, 3) local homographies board mm → normalized coordinates
    n_rays : int
    p : DetectorParams
    """
    D = len(centers_uv)
    theta = 2 * np.pi * (np.arange(n_rays) + 0.5) / n_rays
    dirs = np.stack([np.cos(theta), np.sin(theta)], 1)                       # (K, 2)
    # local scale px per mm along each ray direction, from the homography and the camera
    Jh = h_jacobian_batch(Hs, centers_uv)                                     # (D, 2, 2)
    Jpx = Jh * np.array([cam.fx, cam.fy])[None, :, None]
    scale = np.linalg.norm(np.matmul(Jpx[:, None], dirs[None, :, :, None])[..., 0], axis=-1)   # (D, K) px/mm
    r_px = model.radius_mm * np.sqrt(np.abs(np.linalg.det(Jpx)))             # (D,)
    w_px = np.clip(p.edge_window * r_px, p.edge_window_min_px, p.edge_window_max_px)
    M = int(np.ceil(2 * float(w_px.max(initial=p.edge_window_min_px)) / p.sample_step_px)) + 1
    t = np.linspace(-1.0, 1.0, M)
    w_mm = w_px[:, None] / scale                                             # (D, K)
    w_mm = np.minimum(w_mm, 0.8 * model.radius_mm)
    rho = model.radius_mm + w_mm[:, :, None] * t[None, None, :]              # (D, K, M)
    uv = centers_uv[:, None, None, :] + rho[..., None] * dirs[None, :, None, :]
    xn = apply_h_batch(Hs, uv)
    px = cam.normalized_to_pixels(xn)
    h, w = img.shape
    inside = np.all((px[..., 0] >= 1) & (px[..., 0] <= w - 2) & (px[..., 1] >= 1) & (px[..., 1] <= h - 2), axis=-1)
    lo, hi = -model.margin_mm, model.size_mm + model.margin_mm
    ends = uv[:, :, [0, -1]]              # a ray is a segment in the board plane, the board a rectangle
    on_board = np.all((ends[..., 0] >= lo) & (ends[..., 0] <= hi[0]) & (ends[..., 1] >= lo) & (ends[..., 1] <= hi[1]),
                      axis=-1)
    off_marker = np.ones((D, n_rays), bool)
    margin = w_mm.max(axis=1) if D else np.zeros(0)                          # (D,)
    reach = np.max(np.abs(rho), axis=(1, 2)) if D else np.zeros(0)            # (D,) farthest sample, mm
    for mid, corners in model.marker_corners.items():
        c = corners.mean(0)
        e1 = (corners[1] - corners[0]) / np.linalg.norm(corners[1] - corners[0])
        e2 = np.array([-e1[1], e1[0]])
        half = model.marker_size[mid] / 2
        # only the dots whose rays can reach the marker's (widened) square are tested
        near = np.flatnonzero(np.linalg.norm(centers_uv - c, axis=1)
                              <= np.sqrt(2.0) * (half + margin) + reach + 1e-6)
        if len(near) == 0:
            continue
        d = uv[near] - c
        a = np.abs(d @ e1)
        b = np.abs(d @ e2)
        mg = margin[near][:, None, None]
        off_marker[near] &= ~np.any((a <= half + mg) & (b <= half + mg), axis=-1)
    mx = px[..., 0].reshape(D * n_rays, M).astype(np.float32)
    my = px[..., 1].reshape(D * n_rays, M).astype(np.float32)
    vals = cv2.remap(np.ascontiguousarray(img, np.float32), mx, my, cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REPLICATE).reshape(D, n_rays, M)
    return RaySamples(px, vals.astype(float), rho, inside & on_board & off_marker)


def edge_points(rs: RaySamples, smooth: bool = True, level_tol: float = 0.15
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel edge along each ray by the area rule (dark dot inside, bright outside).

    For levels ``I_in`` (window start) and ``I_out`` (window end), the edge radius is
    ``ρ_a + ∫ (I_out − I(ρ)) / (I_out − I_in) dρ``: exact for a blurred step whose blur is
    symmetric, with no threshold and no derivative.

    With ``smooth`` (rays around a dot), the levels are smoothed over the dot's rays and rays
    whose level is off the dot's median by more than ``level_tol`` of the contrast are not
    usable (see :func:`_smooth_levels`).

    Returns
    -------
    xy : (D, K, 2) edge points, px (NaN where not usable)
    rho : (D, K) their board-plane radius, mm
    contrast : (D, K) Weber contrast ``(I_out − I_in) / I_out``
    asymmetry : (D, K) RMS of ``q(ρe + d) + q(ρe − d) − 1`` over the window (q the profile
        normalized to 1 inside, 0 outside): 0 for a blurred step with symmetric blur, large
        when a shadow edge, an occluder or a neighbour's edge falls into the window
    """
    D, K, M = rs.values.shape
    n_end = max(2, M // 8)
    I_in = rs.values[..., :n_end].mean(-1)
    I_out = rs.values[..., -n_end:].mean(-1)
    off = np.zeros(I_in.shape, bool)
    if smooth:      # rays around a dot: levels vary smoothly with the ray angle
        tol = level_tol * np.abs(nanmedian_rows(np.where(rs.valid, I_out - I_in, np.nan), keepdims=True))
        tol = np.nan_to_num(tol, nan=np.inf)
        I_in, off_in = _smooth_levels(I_in, rs.valid, tol)
        I_out, off_out = _smooth_levels(I_out, rs.valid, tol)
        off = off_in | off_out
    contrast = I_out - I_in
    safe = np.where(np.abs(contrast) > 1e-9, contrast, np.nan)
    q = (I_out[..., None] - rs.values) / safe[..., None]        # 1 inside → 0 outside
    drho = np.diff(rs.rho, axis=-1)
    area = np.sum(0.5 * (q[..., 1:] + q[..., :-1]) * drho, axis=-1)
    rho_e = rs.rho[..., 0] + area
    # fractional sample index of the edge, then its pixel position along the (curved) ray
    m = (rho_e - rs.rho[..., 0]) / (rs.rho[..., -1] - rs.rho[..., 0]) * (M - 1)
    ok = rs.valid & ~off & np.isfinite(m) & (m >= n_end) & (m <= M - 1 - n_end)
    m = np.clip(np.nan_to_num(m, nan=0.0), 0, M - 1.000001)
    m0 = np.floor(m).astype(int)
    f = (m - m0)[..., None]
    # the samples m0 and m0 + 1 of each ray (what take_along_axis gives, by one flat index)
    at = (np.arange(D * K).reshape(D, K) * M + m0).ravel()
    px_rows = rs.px.reshape(D * K * M, 2)
    p0 = px_rows[at].reshape(D, K, 2)
    p1 = px_rows[at + 1].reshape(D, K, 2)
    xy = p0 * (1 - f) + p1 * f
    xy[~ok] = np.nan
    # Weber contrast (relative to the local background level): invariant to shading, so a
    # board half in shadow is measured like its sunlit half
    rel = contrast / np.maximum(np.abs(I_out), 1e-6)
    asym = _asymmetry(np.nan_to_num(q), m, M)
    return xy, np.where(ok, rho_e, np.nan), np.where(ok, rel, np.nan), np.where(ok, asym, np.nan)


def _smooth_levels(level: np.ndarray, valid: np.ndarray, tol: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Per dot, the ray levels (D, K) replaced by their fit ``a + b cos θ + c sin θ``
    (θ the ray angle): illumination varies smoothly across a dot, while a level taken from
    one ray's window end carries that pixel's noise into the edge position.

    Rays whose own level is off the dot's median level by more than ``tol`` (an occluder or
    a shadow edge in front of the edge) are flagged and left out of the fit. Returns the
    levels and the flags (D, K). Dots with fewer than 8 usable rays keep their levels.
    """
    D, K = level.shape
    th = 2 * np.pi * (np.arange(K) + 0.5) / K
    B = np.stack([np.ones(K), np.cos(th), np.sin(th)], 1)               # (K, 3)
    good = valid & np.isfinite(level)
    med = nanmedian_rows(np.where(good, level, np.nan), keepdims=True)
    off = good & (np.abs(level - np.nan_to_num(med)) > tol)
    w = (good & ~off).astype(float)
    y = np.nan_to_num(level)
    Bw = B[None] * w[..., None]                                          # (D, K, 3)
    N = np.matmul(Bw.transpose(0, 2, 1), B[None]) + 1e-9 * np.eye(3)
    c = np.linalg.solve(N, np.matmul(Bw.transpose(0, 2, 1), y[..., None]))[..., 0]
    fit = c @ B.T                                                        # (D, K)
    enough = (w.sum(1) >= 8)[:, None]
    return np.where(enough, fit, level), off


def _asymmetry(q: np.ndarray, m: np.ndarray, M: int) -> np.ndarray:
    """(D, K) point-symmetry defect of normalized profiles (D, K, M) about the fractional
    sample index m (D, K), over whole-sample offsets that stay inside the window."""
    J = np.arange(1, M // 2)
    up = m[..., None] + J
    dn = m[..., None] - J
    use = (up <= M - 1) & (dn >= 0)

    # take_along_axis(q, i, -1) as one flat index into q (the same values, a third of the calls)
    flat = q.reshape(-1)
    base = (np.arange(q.shape[0] * q.shape[1]) * M).reshape(q.shape[0], q.shape[1], 1)

    def interp(idx: np.ndarray) -> np.ndarray:
        i = np.clip(idx, 0, M - 1.000001)
        i0 = np.floor(i).astype(int)
        f = i - i0
        a = flat[base + i0]
        b = flat[base + np.minimum(i0 + 1, M - 1)]
        return a * (1 - f) + b * f

    d = np.where(use, interp(up) + interp(dn) - 1.0, 0.0)
    n = np.maximum(use.sum(-1), 1)
    return np.sqrt(np.sum(d * d, -1) / n)


@dataclass(frozen=True)
class ConicFit:
    """Batched conic fits in the board plane (one per dot)."""

    center_uv: np.ndarray    # (D, 2) mm
    axes: np.ndarray         # (D, 2) semi-axes, mm (NaN when not an ellipse)
    used: np.ndarray         # (D, K) bool
    residual: np.ndarray     # (D, K) geometric residual, mm


def fit_conics(uv: np.ndarray, valid: np.ndarray, center0: np.ndarray, radius: float,
               rounds: int = 3, trim_k: float = 3.5) -> ConicFit:
    """Fit ``A x² + B xy + C y² + D x + E y + F = 0`` (A + C = 2) to edge points per dot,
    then a circle to the points the conic keeps.

    Coordinates are centred at ``center0`` and scaled by ``radius`` (a unit circle
    ideally). Points beyond ``trim_k`` robust σ of the conic's geometric residual are
    trimmed and the fit repeated. The conic gives the shape (``axes``, for the check against
    the board model), the circle the centre and the residuals.

    Parameters
    ----------
    uv : (D, K, 2) edge points on the board plane, mm (NaN allowed)
    valid : (D, K) bool
    center0 : (D, 2) mm
    radius : float, mm
    """
    x = (uv[..., 0] - center0[:, None, 0]) / radius
    y = (uv[..., 1] - center0[:, None, 1]) / radius
    used = valid & np.isfinite(x) & np.isfinite(y)
    x = np.where(used, x, 0.0)
    y = np.where(used, y, 0.0)
    A_ = np.stack([x * x - y * y, x * y, x, y, np.ones_like(x)], -1)     # (D, K, 5)
    b_ = -2.0 * y * y
    coef = np.zeros(x.shape[:1] + (5,))
    res = np.zeros_like(x)
    for rnd in range(rounds + 1):
        w = used.astype(float)
        Aw = A_ * w[..., None]
        N = np.matmul(Aw.transpose(0, 2, 1), A_) + 1e-12 * np.eye(5)
        rhs = np.matmul(Aw.transpose(0, 2, 1), b_[..., None])[..., 0]
        coef = np.linalg.solve(N, rhs[..., None])[..., 0]
        A, B, Dd, E, F = coef.T
        C = 2.0 - A
        Q = A[:, None] * x * x + B[:, None] * x * y + C[:, None] * y * y + Dd[:, None] * x + E[:, None] * y + F[:, None]
        gx = 2 * A[:, None] * x + B[:, None] * y + Dd[:, None]
        gy = B[:, None] * x + 2 * C[:, None] * y + E[:, None]
        res = Q / np.maximum(np.hypot(gx, gy), 1e-9)
        if rnd == rounds:
            break
        r_in = np.where(used, np.abs(res), np.nan)
        s = 1.4826 * nanmedian_rows(np.where(used, r_in, np.nan))
        s = np.maximum(np.nan_to_num(s, nan=1.0), 1e-4)
        used = used & (np.abs(res) <= trim_k * s[:, None])
    A, B, Dd, E, F = coef.T
    C = 2.0 - A
    M2 = np.stack([np.stack([2 * A, B], -1), np.stack([B, 2 * C], -1)], -2)    # (D, 2, 2)
    det = np.linalg.det(M2)
    ok = det > 1e-9
    ctr = np.full((len(A), 2), np.nan)
    ctr[ok] = np.linalg.solve(M2[ok], -np.stack([Dd, E], -1)[ok][..., None])[..., 0]
    # semi-axes: at the centre the conic is [x y] S [x y]ᵀ = −F' with S = [[A, B/2], [B/2, C]]
    Fc = np.full(len(A), np.nan)
    Fc[ok] = (A * ctr[:, 0] ** 2 + B * ctr[:, 0] * ctr[:, 1] + C * ctr[:, 1] ** 2
              + Dd * ctr[:, 0] + E * ctr[:, 1] + F)[ok]
    S = np.stack([np.stack([A, B / 2], -1), np.stack([B / 2, C], -1)], -2)
    ev = np.linalg.eigvalsh(S)
    with np.errstate(invalid="ignore", divide="ignore"):
        axes = np.sqrt(-Fc[:, None] / ev) * radius
    # the centre from a circle fitted to the kept points (Kåsa, linear): in the rectified
    # plane the edge is a circle, and three parameters are far better conditioned than five
    # when part of the edge is missing
    w = used.astype(float)
    Ac = np.stack([x, y, np.ones_like(x)], -1)
    bc = -(x * x + y * y)
    Aw = Ac * w[..., None]
    Nc = np.matmul(Aw.transpose(0, 2, 1), Ac) + 1e-12 * np.eye(3)
    cc = np.linalg.solve(Nc, np.matmul(Aw.transpose(0, 2, 1), bc[..., None]))[..., 0]
    ctr_c = -0.5 * cc[:, :2]
    r_c = np.sqrt(np.maximum(np.sum(ctr_c ** 2, 1) - cc[:, 2], 0.0))
    res_c = np.hypot(x - ctr_c[:, :1], y - ctr_c[:, 1:2]) - r_c[:, None]
    ctr = np.where(np.isfinite(ctr).all(1, keepdims=True), ctr_c, np.nan)
    center = center0 + ctr * radius
    return ConicFit(center, np.sort(axes, axis=1), used, np.where(used, res_c, res) * radius)


def local_homographies(model: BoardModel, idx: np.ndarray, found_ij: np.ndarray, found_uv: np.ndarray,
                       found_xn: np.ndarray, fallback: np.ndarray, reach: int = 2,
                       exclude_self: bool = False) -> np.ndarray:
    """Homography (board mm → normalized) per requested dot from its found grid neighbours.

    All the dots' fits at once (:func:`~.homography.fit_homographies`, the least squares
    ``cv2.findHomography`` converges to), not one OpenCV call per dot.

    Parameters
    ----------
    idx : (D,) indices into ``model.ij`` of the dots that need one
    found_ij, found_uv, found_xn : (F, 2) the measured dots: indices, board mm, normalized coords
    fallback : (3, 3) homography used when fewer than 6 neighbours are found (or they span one
        grid row or column only)
    reach : int
        Grid (Chebyshev) radius of the neighbourhood; doubled once when too few are found.
    exclude_self : bool
        Leave the dot itself out (for the leave-one-out check).
    """
    out = np.repeat(fallback[None], len(idx), axis=0)
    if len(idx) == 0 or len(found_ij) == 0:
        return out
    found_ij = np.asarray(found_ij)
    found_uv = np.asarray(found_uv, float)
    found_xn = np.asarray(found_xn, float)
    # (D, F) Chebyshev grid distances, once for all the requested dots
    dist = np.max(np.abs(found_ij[None, :, :] - model.ij[np.asarray(idx, int)][:, None, :]), axis=2)
    todo = np.ones(len(idx), bool)
    big = np.iinfo(np.int64).max
    for r in (reach, 2 * reach):
        sel = (dist <= r) & todo[:, None]
        if exclude_self:
            sel &= dist > 0
        cnt = sel.sum(1)
        span = np.ones(len(idx), bool)
        for c in (0, 1):
            lo = np.where(sel, found_ij[None, :, c], big).min(1)
            hi = np.where(sel, found_ij[None, :, c], -big).max(1)
            span &= lo < hi
        rows = np.flatnonzero(todo & (cnt >= 6) & span)
        if len(rows) == 0:
            continue
        # each row's neighbours packed to the left of a (R, P) index array
        r_nz, c_nz = np.nonzero(sel[rows])
        start = np.concatenate([[0], np.cumsum(cnt[rows])[:-1]])
        pos = np.arange(len(r_nz)) - start[r_nz]
        nb = np.zeros((len(rows), int(cnt[rows].max())), int)
        use = np.zeros(nb.shape, bool)
        nb[r_nz, pos] = c_nz
        use[r_nz, pos] = True
        H = fit_homographies(found_uv[nb], found_xn[nb], use)
        good = np.all(np.isfinite(H), axis=(1, 2))
        out[rows[good]] = H[good]
        todo[rows[good]] = False
    return out


def measure_dots(img: np.ndarray, cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray,
                 centers_uv: np.ndarray, n_rays: int, p: DetectorParams, median_contrast: float | None
                 ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Refine the dots ``idx`` (indices into model.ij) from rays around ``centers_uv``.

    Returns the measured set, an accept mask (D,) and a reason per rejected dot ("" when kept).
    """
    rs = sample_rays(img, cam, model, centers_uv, Hs, n_rays, p)
    xy_e, _, contrast, asym = edge_points(rs, level_tol=p.level_tol)
    med = np.nanmedian(contrast) if median_contrast is None else median_contrast
    if not np.isfinite(med) or med <= 0:
        med = np.inf
    good_ray = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med) & _symmetric(asym, p)
    xy_e = np.where(good_ray[..., None], xy_e, np.nan)
    return _fit_from_edges(cam, model, idx, Hs, xy_e, p, np.where(good_ray, contrast, np.nan), rs.valid)


def _symmetric(asym: np.ndarray, p: DetectorParams) -> np.ndarray:
    """Rays whose profile is a clean symmetric step: asymmetry within ``ray_asym_k`` times
    the lower quartile of the dot's rays (its noise level: noise raises all of a dot's rays
    alike, a shadow edge or an occluder only some), or below ``ray_asym_floor`` (a fraction
    of the contrast)."""
    ref = np.nan_to_num(nanpercentile_rows(asym, 25, keepdims=True), nan=0.0)
    return np.isfinite(asym) & (asym <= np.maximum(p.ray_asym_k * ref, p.ray_asym_floor))


def _largest_gap_deg(used: np.ndarray) -> np.ndarray:
    """(D,) the longest circular run of unused rays (D, K), in degrees of the ray fan."""
    D, K = used.shape
    if K == 0:
        return np.zeros(D)
    # the longest run of False in the ray fan taken twice (a run through ray 0 is whole there):
    # at each unused ray, its distance to the last used ray before it
    u = np.concatenate([used, used], axis=1)
    pos = np.arange(2 * K)
    last = np.maximum.accumulate(np.where(u, pos, -1), axis=1)
    best = np.where(u, 0, pos - last).max(axis=1)
    return np.minimum(best, K) * 360.0 / K


def _fit_from_edges(cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray, xy_e: np.ndarray,
                    p: DetectorParams, contrast: np.ndarray, expected: np.ndarray
                    ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Edge points (D, K, 2) px → centre per dot (the board-plane conic, mapped forward).

    ``expected`` (D, K) marks the rays the board's layout allows (off the markers, on the
    board, inside the image): completeness is judged on those only."""
    D, K = xy_e.shape[:2]
    xn = cam.undistort_normalized(xy_e)
    Hinv = np.linalg.inv(Hs)
    uv = apply_h_batch(Hinv, np.nan_to_num(xn, nan=0.0))
    valid = np.all(np.isfinite(xn), axis=-1)
    uv[~valid] = np.nan
    c0 = model.uv[idx]
    fit = fit_conics(uv, valid, c0, model.radius_mm)
    ctr_xn = apply_h_batch(Hs, np.nan_to_num(fit.center_uv, nan=0.0)[:, None, :])[:, 0]
    xy = cam.normalized_to_pixels(ctr_xn)
    # σ of the centre from the edge residuals in px (local scale along each ray)
    Jh = h_jacobian_batch(Hs, np.where(np.all(np.isfinite(fit.center_uv), axis=1, keepdims=True),
                                       fit.center_uv, c0))
    Jpx = Jh * np.array([cam.fx, cam.fy])[None, :, None]
    px_per_mm = np.sqrt(np.abs(np.linalg.det(Jpx)))
    n_used = fit.used.sum(1)
    rr = np.where(fit.used, fit.residual, np.nan) * px_per_mm[:, None]
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(rr ** 2, axis=1))
        sigma = np.maximum(rms * np.sqrt(2.0 / np.maximum(n_used, 1)), p.sigma_floor_px)
    ratio = fit.axes / model.radius_mm
    r_px = model.radius_mm * px_per_mm
    gap = _largest_gap_deg(fit.used | ~expected)
    n_expected = expected.sum(1)
    # the checks in order, all dots at once; a reason is written for the dots that fail only
    small = r_px < p.min_radius_px
    cut = n_expected < 0.5 * K
    few = n_used < p.min_ray_fraction * n_expected
    gapped = gap > p.max_gap_deg
    no_fit = ~(np.all(np.isfinite(xy), axis=1) & np.all(np.isfinite(ratio), axis=1))
    with np.errstate(invalid="ignore"):
        off = np.any(np.abs(ratio - 1) > p.radius_tol, axis=1)
    ok = ~(small | cut | few | gapped | no_fit | off)
    reasons = [""] * D
    for d in np.flatnonzero(~ok):
        if small[d]:
            why = f"dot too small in the image ({r_px[d]:.1f} px radius)"
        elif cut[d]:
            why = f"edge too close to a marker, the board's edge or the image border ({n_expected[d]}/{K} rays)"
        elif few[d]:
            why = (f"edge incomplete (partly occluded or low contrast): {n_used[d]} of {n_expected[d]} "
                   f"edge points")
        elif gapped[d]:
            why = f"edge incomplete (partly occluded): a {gap[d]:.0f} deg stretch of its edge is missing"
        elif no_fit[d]:
            why = "no ellipse fits the edge points"
        else:
            why = (f"ellipse disagrees with the board model: radii {ratio[d][0]:.3f}, {ratio[d][1]:.3f} "
                   f"of the design radius")
        reasons[d] = why
    ds = DotSet(model.ij[idx].copy(), xy, sigma, xy_e, ratio, n_used, nanmedian_rows(contrast)
                if D else np.zeros(0))
    return ds, ok, reasons


