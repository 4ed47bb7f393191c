"""Targets: triangulation of operator picks into BSK, OSK and OSKM (the paper's eqs. 1–8),
their epipolar check, sub-pixel refinement along the epipolar line, the arm command by the
inverse cylindrical kinematics and its reachability.

The chain for a pick pair ``(uv_left, uv_right)``: the two pixels give two rays in OSK
through the oriented cameras (interior orientation, eqs. 1–3), their closest-approach
midpoint is the point in OSK (eqs. 4–6); BSK and OSKM follow by the rigid transforms
``bsk_to_osk`` and ``osk_to_oskm`` (eqs. 7–8).

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: Eqs. 1–8: interior orientation, the rays and their intersection, BSK/OSK/OSKM; the
   command from the inverse cylindrical kinematics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

from pipeline.photogrammetry.geometry import triangulate_pixels
from pipeline.photogrammetry.kinematics import (
    Command,
    apply_radial_error,
    command_to_oskm,
    invert_radial_error,
    oskm_to_command,
)
from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- triangulation


def triangulate_osk(uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig) -> tuple[np.ndarray, float]:
    """Pick pair → point (3,), mm, OSK, and the ray gap, mm (eqs. 1–6)."""
    X, gap = triangulate_pixels(np.reshape(uv_left, (1, 2)), np.reshape(uv_right, (1, 2)), rig.left, rig.right,
                                rig.osk_to_left, rig.osk_to_right)
    return X[0], float(gap[0])


def pick_to_oskm(rig: Rig, reg: Registration, meas: np.ndarray) -> np.ndarray:
    """Pixels ``[xl, yl, xr, yr]`` → point (3,), mm, OSKM (eqs. 1–8)."""
    X, _ = triangulate_osk(meas[:2], meas[2:4], rig)
    return reg.osk_to_oskm.apply(X)


def frames_of(X_osk: np.ndarray, rig: Rig, reg: Registration) -> dict[str, np.ndarray]:
    """A point in OSK expressed in BSK, OSK and OSKM (mm)."""
    return {"xyz_bsk": rig.bsk_to_osk.inverse().apply(X_osk), "xyz_osk": np.asarray(X_osk, float),
            "xyz_oskm": reg.osk_to_oskm.apply(X_osk)}


def epipolar_residual_px(uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig) -> float:
    """Signed distance (px, right image) of the right pick from the epipolar line of the left pick.

    Computed on undistorted normalized coordinates with ``E = [t]× R`` of ``left_to_right``,
    scaled by the right camera's focal length."""
    l2r = rig.left_to_right
    t = l2r.t
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ l2r.R
    xl = np.append(rig.left.undistort_normalized(np.reshape(uv_left, (1, 2)))[0], 1.0)
    xr = np.append(rig.right.undistort_normalized(np.reshape(uv_right, (1, 2)))[0], 1.0)
    line = E @ xl
    return float(xr @ line / math.hypot(line[0], line[1]) * math.sqrt(rig.right.fx * rig.right.fy))


# --------------------------------------------------------------------------- epipolar refinement


@dataclass(frozen=True)
class EpipolarCurve:
    """The epipolar curve of a left pixel in the right image, sampled by arc length.

    Attributes
    ----------
    s : (K,) array, px
        Arc length, zero at the curve point nearest the raw right pick.
    uv : (K, 2) array, px
        Right-image points.
    """

    s: np.ndarray
    uv: np.ndarray

    def at(self, s: float | np.ndarray) -> np.ndarray:
        """Point(s) at arc length ``s`` (px) → (2,) or (N, 2)."""
        s = np.asarray(s, float)
        return np.stack([np.interp(s, self.s, self.uv[:, 0]), np.interp(s, self.s, self.uv[:, 1])], axis=-1)

    def tangent(self, s: float) -> np.ndarray:
        """Unit tangent (2,) at ``s``."""
        d = self.at(s + 0.25) - self.at(s - 0.25)
        return d / np.linalg.norm(d)


def epipolar_curve(uv_left: np.ndarray, uv_right: np.ndarray, rig: Rig, half_length_px: float,
                   samples: int = 401) -> EpipolarCurve:
    """Sample the epipolar curve of ``uv_left`` in the right image (with distortion) over
    ±``half_length_px`` around the foot of ``uv_right`` on it."""
    X0, _ = triangulate_osk(uv_left, uv_right, rig)
    c = rig.osk_to_left.src_origin_from_dst()
    d = rig.left.rays(np.reshape(uv_left, (1, 2)))[0] @ rig.osk_to_left.R
    depth0 = float((X0 - c) @ d)
    if not (depth0 > 0):
        depth0 = 1000.0
    proj = lambda z: rig.right.project(c + np.outer(z, d), rig.osk_to_right)  # noqa: E731
    h = 1e-3
    up, down = proj(np.array([depth0 * math.exp(h)]))[0], proj(np.array([depth0 * math.exp(-h)]))[0]
    rate = float(np.linalg.norm(up - down)) / (2 * h)
    a = min(2.0, 1.5 * half_length_px / max(rate, 1e-9))
    z = depth0 * np.exp(np.linspace(-a, a, samples))
    uv = proj(z)
    seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.argmin(np.linalg.norm(uv - np.asarray(uv_right, float), axis=1)))
    # foot point: project uv_right on the segment around k
    t = uv[min(k + 1, samples - 1)] - uv[max(k - 1, 0)]
    t = t / np.linalg.norm(t)
    s0 = s[k] + float((np.asarray(uv_right, float) - uv[k]) @ t)
    return EpipolarCurve(s - s0, uv)


@dataclass(frozen=True)
class Refinement:
    """Result of refining the right pick along the epipolar curve.

    Attributes
    ----------
    ok : bool
    reason : str or None
        Why the refinement failed.
    uv_right : (2,) array, px
        Refined right pick (on the epipolar curve); the raw one when not ok.
    shift_px : float
        Arc-length shift from the raw pick's foot point.
    sigma_px : float
        Matching σ along the curve.
    ncc : float
        Zero-mean normalized cross-correlation at the optimum.
    tangent : (2,) array
        Unit direction of the curve at the refined pick.
    affine : (2, 2) array
        Fitted local map of left-image offsets to right-image offsets (the surface's), i.e.
        how the matched right point follows a move of the left pick.
    """

    ok: bool
    reason: str | None
    uv_right: np.ndarray
    shift_px: float
    sigma_px: float
    ncc: float
    tangent: np.ndarray
    affine: np.ndarray = field(default_factory=lambda: np.eye(2))
    mismatch: bool = False
    """True when the failure says the two picks do not show the same thing (no correlation)."""
    model_sigma_px: float = 0.0
    """The part of ``sigma_px`` from the warp models' disagreement (:func:`model_disagreement_px`)."""


class _Spline:
    """Bicubic spline samples of an image crop around a point (coefficients computed once)."""

    def __init__(self, img: np.ndarray, centre: np.ndarray, half: int):
        H, W = img.shape
        self.x0 = int(max(0, math.floor(centre[0]) - half))
        self.y0 = int(max(0, math.floor(centre[1]) - half))
        x1, y1 = int(min(W, math.floor(centre[0]) + half + 1)), int(min(H, math.floor(centre[1]) + half + 1))
        self.coef = spline_filter(np.asarray(img[self.y0:y1, self.x0:x1], float), order=3, mode="mirror")

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Samples at pixel points (..., 2) (x, y, full-image coordinates)."""
        return map_coordinates(self.coef, [pts[..., 1].ravel() - self.y0, pts[..., 0].ravel() - self.x0], order=3,
                               mode="mirror", prefilter=False).reshape(pts.shape[:-1])


def _zncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ZNCC of a (P,) patch with each row of b (K, P)."""
    a = a - a.mean()
    b = b - b.mean(axis=1, keepdims=True)
    den = np.linalg.norm(a) * np.linalg.norm(b, axis=1)
    return np.where(den > 0, b @ a / np.where(den > 0, den, 1.0), 0.0)


def plane_affine(uv_left: np.ndarray, X0_osk: np.ndarray, normal_osk: np.ndarray, rig: Rig) -> np.ndarray:
    """(2, 2) local affine map of left-image offsets to right-image offsets induced by the plane
    through ``X0_osk`` with normal ``normal_osk`` (central differences of ±1 px)."""
    c = rig.osk_to_left.src_origin_from_dst()
    n = np.asarray(normal_osk, float)
    uv = np.asarray(uv_left, float) + np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]])
    d = rig.left.rays(uv) @ rig.osk_to_left.R
    lam = ((X0_osk - c) @ n) / (d @ n)
    q = rig.right.project(c + lam[:, None] * d, rig.osk_to_right)
    return np.stack([(q[0] - q[1]) / 2, (q[2] - q[3]) / 2], axis=1)


def residual_correlation_factor(res: np.ndarray, max_rho: float = 0.9) -> float:
    """Variance inflation of a least-squares fit whose residuals are correlated between
    neighbouring pixels: ``(1 + ρx)/(1 − ρx) · (1 + ρy)/(1 − ρy)``, ρ the lag-1 correlations of
    the (H, W) residual field along its rows and columns (a first-order autoregressive field's
    loss of independent samples; 1 for white residuals, negative ρ counted as 0, ρ at most
    ``max_rho``).

    The fit's σ from ``res @ res / (n − p)`` assumes every pixel's residual independent; on a
    rendered or real image the noise, the texture the warp leaves unmodelled and the lens blur
    are correlated over a few pixels, and the σ is then too small by about this factor's root
    (low-texture picks: errors 2.4–3.4 times the uninflated σ, bench/trust_runs.py)."""
    res = np.asarray(res, float)
    res = res - res.mean()

    def rho(a: np.ndarray, b: np.ndarray) -> float:
        den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
        return float(np.clip((a * b).sum() / den, 0.0, max_rho)) if den > 0 else 0.0

    rx, ry = rho(res[:, :-1], res[:, 1:]), rho(res[:-1, :], res[1:, :])
    return (1 + rx) / (1 - rx) * (1 + ry) / (1 - ry)


@dataclass(frozen=True)
class _Fit:
    """One Gauss–Newton fit of the match along the curve (see :func:`refine_right_pick`)."""

    s: float
    sigma: float
    """σ of s from the fit's residuals (correlation-inflated), without the floor, px."""
    uv: np.ndarray
    tangent: np.ndarray
    affine: np.ndarray
    ncc: float


def _fit_along_curve(L: np.ndarray, off: np.ndarray, sample_r: _Spline, curve: EpipolarCurve, A: np.ndarray,
                     s: float, r: int, search_px: float, second_order: bool) -> _Fit | None:
    """Gauss–Newton on ``L ≈ a·R(c(s) + M·o [+ ½ oᵀ H o · t]) + b`` from arc length ``s`` and warp
    ``A`` (``off``: the (P, 2) patch offsets of radius ``r``); None when it diverges."""
    M = A.copy()
    Hq = np.zeros(3)
    # quadratic shape terms ½(h0·ox² + 2·h1·ox·oy + h2·oy²) along the tangent
    Q = np.stack([0.5 * off[:, 0] ** 2, off[:, 0] * off[:, 1], 0.5 * off[:, 1] ** 2], axis=1)

    def model(s: float, M: np.ndarray, Hq: np.ndarray):
        c = curve.at(s)
        t = curve.tangent(s)
        pts = c + off @ M.T + np.outer(Q @ Hq, t)
        Rv = sample_r(pts)
        gx = sample_r(pts + [0.5, 0]) - sample_r(pts - [0.5, 0])
        gy = sample_r(pts + [0, 0.5]) - sample_r(pts - [0, 0.5])
        return c, t, Rv, gx, gy

    def jacobian(t, Rv, gx, gy, a):
        gt = a * (gx * t[0] + gy * t[1])
        cols = [gt, a * gx * off[:, 0], a * gx * off[:, 1], a * gy * off[:, 0], a * gy * off[:, 1]]
        if second_order:
            cols += [gt * Q[:, 0], gt * Q[:, 1], gt * Q[:, 2]]
        return np.stack(cols + [Rv, np.ones_like(Rv)], axis=1)

    nq = 3 if second_order else 0
    c, t, Rv, gx, gy = model(s, M, Hq)
    a, b = np.linalg.lstsq(np.stack([Rv, np.ones_like(Rv)], axis=1), L, rcond=None)[0]
    for _ in range(20):
        res = L - (a * Rv + b)
        J = jacobian(t, Rv, gx, gy, a)
        dx = np.linalg.lstsq(J, res, rcond=None)[0]
        s += dx[0]
        M = M + dx[1:5].reshape(2, 2)
        if second_order:
            Hq = Hq + dx[5:8]
        a += dx[5 + nq]
        b += dx[6 + nq]
        if abs(s) > search_px + 1 or not (0.5 < abs(np.linalg.det(M)) < 2.0) or \
                float(np.max(np.abs(Q @ Hq))) > 0.5 * r:
            return None
        c, t, Rv, gx, gy = model(s, M, Hq)
        if abs(dx[0]) < 1e-4:
            break
    res = L - (a * Rv + b)
    J = jacobian(t, Rv, gx, gy, a)
    cov = np.linalg.pinv(J.T @ J) * float(res @ res) / max(1, len(res) - J.shape[1])
    cov *= residual_correlation_factor(res.reshape(2 * r + 1, 2 * r + 1))
    return _Fit(float(s), math.sqrt(max(cov[0, 0], 0.0)), c, t, M, float(_zncc(L, Rv[None, :])[0]))


def model_disagreement_px(fit: _Fit, other: _Fit | None) -> float:
    """The part of two fits' disagreement about s that their noise does not explain (px):
    ``sqrt(max(0, Δs² − |σ₁² − σ₂²|))``, 0 without the second fit.

    Two estimates of s from the same patch, one of them with fewer shape parameters (the
    affine warp inside the second-order one), differ under the noise alone by about
    ``sqrt(σ_big² − σ_small²)`` (the difference of nested least-squares estimates; Hausman's
    test); a larger difference is a model error the residuals do not show: the quadratic
    terms fitting texture or noise instead of the surface's curvature on a small patch, or
    the curvature biasing the affine fit. One patch cannot tell which, so the difference
    beyond the noise is counted in the σ of the pick."""
    if other is None:
        return 0.0
    d2 = (fit.s - other.s) ** 2 - abs(fit.sigma ** 2 - other.sigma ** 2)
    return math.sqrt(max(0.0, d2))


def refine_right_pick(img_left: np.ndarray, img_right: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray,
                      rig: Rig, patch_radius_px: int, search_px: float, min_ncc: float,
                      sigma_floor_px: float, normal_osk: np.ndarray | None = None,
                      second_order: bool = True) -> Refinement:
    """Refine the right pick to sub-pixel by image matching along the epipolar curve; the
    left pick stays fixed.

    A (2R+1)² patch around the left pick is compared (ZNCC) with right-image patches centred
    on the epipolar curve every 0.5 px over ±``search_px``, warped by the local affine map of
    the surface (the plane through the raw point with normal ``normal_osk``, e.g. OSKM +Z;
    identity when None) so that the two views' different foreshortening does not bias the
    match. The best is refined by Gauss–Newton on ``L ≈ a·R(c(s) + (A + D)·o) + b`` (arc
    length s along the curve, affine correction D, gain a, offset b; bicubic sampling), whose
    residual gives the matching σ of s.

    With ``second_order`` the warp also has a quadratic term along the epipolar tangent,
    ``½ oᵀ H o · t`` (H symmetric, 3 parameters; the second-order shape function of digital
    image correlation): on a curved surface the disparity is not affine over the patch, and a
    plane fitted to it is offset at the centre by ``½ tr(H Σ_o)`` (Σ_o the patch's second
    moments), a bias that grows with the square of the patch size and that the residual σ
    does not show. The quadratic term removes that bias to second order, at the cost of a
    larger (and then honest) σ of s.

    The pick is the second-order fit's; the affine fit is made beside it, and their
    disagreement beyond what the noise explains (:func:`model_disagreement_px`) is added to
    the σ in quadrature: on a 15 px patch the three quadratic terms can fit the texture as
    well as the curvature, and the fit's own σ then misses errors of 3–7 σ (574 refined picks
    of 13 rendered sessions against truth, ``bench/trust_picks.py --true-rig``: error / σ RMS
    1.29 and 15 beyond 3 σ with the fit's σ, 0.85 and 2 with this one; gzu_sectors_small T01:
    0.42 px off, σ 0.10 px before, 0.30 px now).
    """
    uv_left = np.asarray(uv_left, float)
    uv_right = np.asarray(uv_right, float)
    r = int(patch_radius_px)
    g = np.arange(-r, r + 1, dtype=float)
    off = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    def fail(why: str, mismatch: bool = False) -> Refinement:
        return Refinement(False, why, uv_right, 0.0, math.nan, math.nan, np.array([1.0, 0.0]), np.eye(2), mismatch)

    for img, uv, side in ((img_left, uv_left, "left"), (img_right, uv_right, "right")):
        m = 1.5 * r + search_px + 2
        if not (m <= uv[0] <= img.shape[1] - 1 - m and m <= uv[1] <= img.shape[0] - 1 - m):
            return fail(f"{side} pick too close to the image border for a {2 * r + 1} px patch")
    curve = epipolar_curve(uv_left, uv_right, rig, search_px + 2)
    A = np.eye(2)
    if normal_osk is not None:
        X0, _ = triangulate_osk(uv_left, uv_right, rig)
        A = plane_affine(uv_left, X0, normal_osk, rig)
        if not (np.all(np.isfinite(A)) and 0.5 < abs(np.linalg.det(A)) < 2.0):
            A = np.eye(2)
    half = int(math.ceil(1.5 * r + search_px + 8))
    sample_l, sample_r = _Spline(img_left, uv_left, half), _Spline(img_right, uv_right, half)
    L = sample_l(uv_left + off)
    if L.std() < 1e-4:
        return fail("no texture around the left pick")
    ss = np.arange(-search_px, search_px + 1e-9, 0.5)
    centres = curve.at(ss)
    woff = off @ A.T
    Rk = sample_r(centres[:, None, :] + woff[None, :, :])
    score = _zncc(L, Rk)
    k = int(np.argmax(score))
    if k == 0 or k == len(ss) - 1:
        return fail(f"no correlation peak within ±{search_px:g} px along the epipolar line", True)
    if score[k] < min_ncc:
        return fail(f"correlation {score[k]:.2f} below {min_ncc:g}", True)
    y0, y1, y2 = score[k - 1], score[k], score[k + 1]
    den = y0 - 2 * y1 + y2
    s = ss[k] + (0.5 * 0.5 * (y0 - y2) / den if den < 0 else 0.0)
    fit = _fit_along_curve(L, off, sample_r, curve, A, s, r, search_px, second_order)
    if fit is None:
        return fail("sub-pixel fit diverged")
    other = _fit_along_curve(L, off, sample_r, curve, A, s, r, search_px, False) if second_order else None
    model = model_disagreement_px(fit, other)
    sig = math.sqrt(fit.sigma ** 2 + model ** 2 + sigma_floor_px ** 2)
    if fit.ncc < min_ncc:
        return fail(f"correlation {fit.ncc:.2f} below {min_ncc:g} after the sub-pixel fit", True)
    return Refinement(True, None, fit.uv, fit.s, sig, fit.ncc, fit.tangent, fit.affine, model_sigma_px=model)


def refined_pick_covariance(sigma_left_px: float, match: Refinement) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) covariances of ``[xl, yl, xr, yr]`` for a refined pick: the click part and the
    matching part.

    The left pick carries the click σ; the right pick follows it through the fitted local
    affine map of the surface (matching the same surface point); the matching adds its σ
    along the epipolar tangent."""
    B = np.vstack([np.eye(2), match.affine])
    C = sigma_left_px ** 2 * B @ B.T
    M = np.zeros((4, 4))
    M[2:, 2:] = match.sigma_px ** 2 * np.outer(match.tangent, match.tangent)
    return C, M


# --------------------------------------------------------------------------- commands


def command_for_point(xyz_oskm: np.ndarray, reg: Registration) -> Command:
    """The command that puts the GZU centre on ``xyz_oskm``: inverse cylindrical kinematics,
    then the estimated radial error compensated (the arm realizes ``r·r_scale + dr``)."""
    return invert_radial_error(oskm_to_command(xyz_oskm), reg.r_scale, reg.dr_mm)


def realized_point(cmd: Command, r_scale: float, dr_mm: float) -> np.ndarray:
    """Where the arm puts the GZU centre (3,), mm, OSKM, for ``cmd`` under the radial error."""
    return command_to_oskm(apply_radial_error(cmd, r_scale, dr_mm))


def placement_point(xyz_oskm: np.ndarray, reg: Registration, r_scale0: float, dr0_mm: float) -> np.ndarray:
    """The GZU placement (3,), mm, OSKM, that the command computed from ``xyz_oskm`` and
    ``reg``'s radial terms produces on an arm whose radial error is ``(r_scale0, dr0_mm)``.

    Propagating its covariance over the chain state gives the predicted placement error
    (target error and kinematic error together)."""
    return realized_point(command_for_point(xyz_oskm, reg), r_scale0, dr0_mm)


def reachability(cmd: Command, limits) -> tuple[bool, str | None]:
    """Whether a command lies inside the arm's limits (manifest ``manipulator.limits``),
    with the reason when not."""
    out = []
    for name, v, unit in (("az_deg", cmd.az_deg, "deg"), ("r_mm", cmd.r_mm, "mm"), ("h_mm", cmd.h_mm, "mm")):
        lo, hi = getattr(limits, name)
        if not (lo <= v <= hi):
            out.append(f"{name.split('_')[0]} {v:.1f} {unit} outside [{lo:g}, {hi:g}]")
    return (not out), ("; ".join(out) if out else None)


# --------------------------------------------------------------------------- DEM picks


@dataclass(frozen=True)
class DemGridInfo:
    """``dem.json``: OSKM X, Y of the centre of cell [0, 0], the cell size, the shape."""

    origin_mm: tuple[float, float]
    cell_mm: float
    shape: tuple[int, int]


def _bilinear(dem: np.ndarray, info: DemGridInfo, x: float, y: float) -> float | None:
    """Bilinear DEM value at OSKM (x, y) (as :func:`dem_height`, without the spread); None when
    the point is outside the DEM or one of its four cells is unknown."""
    fc = (x - info.origin_mm[0]) / info.cell_mm
    fr = (y - info.origin_mm[1]) / info.cell_mm
    rows, cols = dem.shape
    if not (0 <= fc <= cols - 1 and 0 <= fr <= rows - 1):
        return None
    c0, r0 = min(int(fc), cols - 2), min(int(fr), rows - 2)
    u, v = fc - c0, fr - r0
    q = dem[r0:r0 + 2, c0:c0 + 2].astype(float)
    if not np.all(np.isfinite(q)):
        return None
    return float(q[0, 0] * (1 - u) * (1 - v) + q[0, 1] * u * (1 - v) + q[1, 0] * (1 - u) * v + q[1, 1] * u * v)


def dem_height(dem: np.ndarray, info: DemGridInfo, x: float, y: float) -> tuple[float, float] | str:
    """Bilinear DEM height at OSKM (x, y) and the spread (mm) of the 4×4 neighbourhood of the
    nearest cell (one cell before it, two after, per axis) about a fitted plane; a reason string
    when the point is outside the DEM or its cells are unknown.

    ``dem`` in memory order: columns along +X, rows along +Y (the files are north-up; their
    reader, ``pipeline.artifacts.read_dem_raster``, returns this order)."""
    fc = (x - info.origin_mm[0]) / info.cell_mm
    fr = (y - info.origin_mm[1]) / info.cell_mm
    rows, cols = dem.shape
    if not (0 <= fc <= cols - 1 and 0 <= fr <= rows - 1):
        return f"({x:.1f}, {y:.1f}) mm is outside the DEM"
    c0, r0 = min(int(fc), cols - 2), min(int(fr), rows - 2)
    u, v = fc - c0, fr - r0
    q = dem[r0:r0 + 2, c0:c0 + 2].astype(float)
    if not np.all(np.isfinite(q)):
        return f"the DEM has no height at ({x:.1f}, {y:.1f}) mm"
    z = (q[0, 0] * (1 - u) * (1 - v) + q[0, 1] * u * (1 - v) + q[1, 0] * (1 - u) * v + q[1, 1] * u * v)
    # the spread's window is anchored at the nearest cell, so it is the same over the whole area of
    # a raster pixel (what a GIS samples there: dem/placement_3sigma.tif at the point)
    rn, cn = min(int(np.floor(fr + 0.5)), rows - 2), min(int(np.floor(fc + 0.5)), cols - 2)
    nb = dem[max(rn - 1, 0):rn + 3, max(cn - 1, 0):cn + 3].astype(float)
    rr, cc = np.nonzero(np.isfinite(nb))
    spread = 0.0
    if rr.size >= 4:
        A = np.stack([rr, cc, np.ones_like(rr)], axis=1).astype(float)
        zz = nb[rr, cc]
        res = zz - A @ np.linalg.lstsq(A, zz, rcond=None)[0]
        spread = float(np.sqrt(np.sum(res ** 2) / max(1, rr.size - 3)))
    return float(z), spread


def nearest_cell_centre(info: DemGridInfo, x: float, y: float) -> tuple[float, float]:
    """OSKM (x, y) of the centre of the DEM cell whose pixel holds (x, y), mm (clipped to the grid).

    A DEM pick's uncertainty terms (its σ from ``dem_sigma``, the slope, the terrain spread) are
    those of this cell: the same values ``dem/placement_3sigma.tif`` holds in that pixel, so a
    GIS sampling the map at a target reads the target's own predicted radius."""
    rows, cols = info.shape
    c = min(max(int(np.floor((x - info.origin_mm[0]) / info.cell_mm + 0.5)), 0), cols - 1)
    r = min(max(int(np.floor((y - info.origin_mm[1]) / info.cell_mm + 0.5)), 0), rows - 1)
    return info.origin_mm[0] + c * info.cell_mm, info.origin_mm[1] + r * info.cell_mm


def dem_slope(dem: np.ndarray, info: DemGridInfo, x: float, y: float) -> np.ndarray:
    """(2,) DEM slope (dz/dx, dz/dy) at OSKM (x, y) by central differences over one cell; zero
    where a neighbour has no height."""
    h = info.cell_mm / 2
    v = [_bilinear(dem, info, x + dx, y + dy) for dx, dy in ((h, 0), (-h, 0), (0, h), (0, -h))]
    z = [q for q in v if q is not None]
    if len(z) < 4:
        return np.zeros(2)
    return np.array([(z[0] - z[1]) / (2 * h), (z[2] - z[3]) / (2 * h)])


def dem_pick_chain(x: np.ndarray, X_osk: np.ndarray, rig: Rig, reg: Registration, slope: np.ndarray,
                   s0: float, dr0: float):
    """``f(rig, reg, [δz])`` → ``[z, placement (3)]`` of a DEM pick at OSKM ``x`` (3,).

    The DEM's surface point there was triangulated from the pixel pair it projects to; under
    another rig and registration that pair lands at ``P``, so the height read at the fixed
    (x, y) moves by ``δP_z − slope · δP_xy``. The DEM's own error ``δz`` adds to it. The
    placement (the command for the point, realized under the radial error ``s0, dr0``) shares
    the registration with the height, so both come from one propagation."""
    m = np.concatenate([rig.left.project(X_osk[None], rig.osk_to_left)[0],
                        rig.right.project(X_osk[None], rig.osk_to_right)[0]])
    P0 = pick_to_oskm(rig, reg, m)

    def f(r: Rig, g: Registration, dz: np.ndarray) -> np.ndarray:
        dP = pick_to_oskm(r, g, m) - P0
        ze = x[2] + dz[0] + dP[2] - float(slope @ dP[:2])
        return np.concatenate([[ze], placement_point(np.array([x[0], x[1], ze]), g, s0, dr0)])

    return f


def dem_picks_chain(x: np.ndarray, X_osk: np.ndarray, rig: Rig, reg: Registration, slope: np.ndarray,
                    s0: float, dr0: float):
    """:func:`dem_pick_chain` of n DEM picks at once: ``f(rig, reg, δz (n,))`` → (4n,), per pick
    ``[z, placement (3)]`` (OSKM ``x`` (n, 3), OSK ``X_osk`` (n, 3), slopes (n, 2)). The picks'
    pixel pairs are triangulated in one call; each pick's outputs are its own function's, so
    one propagation gives every pick's own covariance (its block) with the rig and the
    registration perturbed once for all (issue 22)."""
    x, X_osk, slope = np.atleast_2d(x), np.atleast_2d(X_osk), np.atleast_2d(slope)
    m = np.hstack([rig.left.project(X_osk, rig.osk_to_left), rig.right.project(X_osk, rig.osk_to_right)])

    def many(r: Rig, g: Registration) -> np.ndarray:
        X, _ = triangulate_pixels(m[:, :2], m[:, 2:], r.left, r.right, r.osk_to_left, r.osk_to_right)
        return g.osk_to_oskm.apply(X)

    P0 = many(rig, reg)

    def f(r: Rig, g: Registration, dz: np.ndarray) -> np.ndarray:
        dP = many(r, g) - P0
        out: list[np.ndarray] = []
        for i in range(len(x)):
            ze = x[i, 2] + dz[i] + dP[i, 2] - float(slope[i] @ dP[i, :2])
            out += [np.array([ze]), placement_point(np.array([x[i, 0], x[i, 1], ze]), g, s0, dr0)]
        return np.concatenate(out)

    return f


# --------------------------------------------------------------------------- placement grid


@dataclass(frozen=True)
class PlacementGridResult:
    """Predicted DEM-pick placement on a coarse grid (see :func:`placement_grid`).

    Attributes
    ----------
    origin_mm : (2,) OSKM X, Y of node [0, 0], mm
    step_mm : float
        Node spacing along X and Y, mm.
    radius_3sigma_mm : (rows, cols) array
        3·sqrt(trace(placement covariance)), mm; NaN where the DEM has no height.
    sigma_z_mm : (rows, cols) array
        σ of the height a DEM pick gets there (DEM σ, terrain spread and the chain), mm.
    chain_var_z_mm2, chain_trace_mm2 : (rows, cols) arrays
        The rig + registration part alone: variance of the height, trace of the placement
        covariance, mm². Smooth over the area, so a viewer interpolates them and adds the
        pick's own height variance ``s²`` (``s = max(floor, spread, DEM σ)`` at the point):
        ``σ_z² = chain_var_z + s²``, ``radius_3σ = 3·sqrt(chain_trace + s²)``.
    """

    origin_mm: tuple[float, float]
    step_mm: float
    radius_3sigma_mm: np.ndarray
    sigma_z_mm: np.ndarray
    chain_var_z_mm2: np.ndarray
    chain_trace_mm2: np.ndarray


def placement_grid(dem: np.ndarray, info: DemGridInfo, sig_img: np.ndarray | None, rig: Rig, reg: Registration,
                   state, s0: float, dr0: float, sigma_floor_mm: float, nodes: int = 24) -> PlacementGridResult:
    """The σ a ``dem_picks.csv`` row would get, on a coarse grid of nodes over the DEM
    (:func:`dem_pick_placement` at every node; NaN where the DEM has no height).

    Parameters
    ----------
    nodes : int
        Nodes along the DEM's longer side; the spacing is a whole number of DEM cells.
    """
    rows, cols = dem.shape
    k = max(1, int(math.ceil(max(rows, cols) / max(nodes, 2))))
    rr, cc = np.arange(0, rows, k), np.arange(0, cols, k)
    gx, gy = np.meshgrid(info.origin_mm[0] + cc * info.cell_mm, info.origin_mm[1] + rr * info.cell_mm)
    r3, sz, vz, tr = dem_pick_placement(np.stack([gx.ravel(), gy.ravel()], 1), dem, info, sig_img, rig, reg,
                                        state, s0, dr0, sigma_floor_mm)
    return PlacementGridResult((info.origin_mm[0], info.origin_mm[1]), k * info.cell_mm,
                               r3.reshape(gx.shape), sz.reshape(gx.shape), vz.reshape(gx.shape),
                               tr.reshape(gx.shape))


def dem_pick_placement(xy: np.ndarray, dem: np.ndarray, info: DemGridInfo, sig_img: np.ndarray | None, rig: Rig,
                       reg: Registration, state, s0: float, dr0: float,
                       sigma_floor_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted 3σ placement radius and height σ (mm) of DEM picks at OSKM ``xy`` (N, 2),
    and the rig + registration parts alone (height variance, placement trace, mm²).

    The model of a DEM pick in ``compute_targets`` (:func:`dem_pick_chain`: the DEM point's
    height moves with the rig and registration, its own σ adds, the placement is the command
    realized under the radial error), propagated for all points at once: the diagonal of the
    chain covariance of the stacked outputs
    (:func:`~pipeline.photogrammetry.placement_map.chain_parts`, the map's propagation; the
    heights, spreads, σ and slopes by the map's array functions). The DEM's own error enters
    only the height (``d z / d δz = 1``, ``d placement / d δz = (0, 0, 1)``), so its part is
    added in closed form. NaN where the DEM has no height.
    """
    from pipeline.photogrammetry.placement_map import bilinear_many, chain_parts, slope_many, spread_many

    xy = np.asarray(xy, float).reshape(-1, 2)
    out_r = np.full(len(xy), np.nan)
    out_z = np.full(len(xy), np.nan)
    out_vz = np.full(len(xy), np.nan)
    out_tr = np.full(len(xy), np.nan)
    # dem_height, nearest_cell_centre, _bilinear and dem_slope at every point at once (the map's
    # array versions of them, the same values)
    z = bilinear_many(dem, info, xy[:, 0], xy[:, 1])
    where = np.flatnonzero(np.isfinite(z))
    if not where.size:
        return out_r, out_z, out_vz, out_tr
    x, y = xy[where, 0], xy[where, 1]
    rows, cols = info.shape
    xc = info.origin_mm[0] + np.clip(np.floor((x - info.origin_mm[0]) / info.cell_mm + 0.5), 0, cols - 1) * info.cell_mm
    yc = info.origin_mm[1] + np.clip(np.floor((y - info.origin_mm[1]) / info.cell_mm + 0.5), 0, rows - 1) * info.cell_mm
    sz = np.maximum(sigma_floor_mm, spread_many(dem, info, x, y))
    if sig_img is not None:
        sv = bilinear_many(sig_img, info, xc, yc)          # the pick's cell's, as compute_targets
        sz = np.where(np.isfinite(sv), np.maximum(sz, sv), sz)
    P = np.stack([x, y, z[where]], 1)
    slope = slope_many(dem, info, xc, yc)
    # the rig + registration variance of the height and the placement trace at every point: the
    # diagonal of the chain covariance of the stacked outputs (z, placement xyz) — the map's
    # propagation (each camera's rays undistorted once per interior orientation), what
    # chain_covariance's (4n, 4n) matrix over triangulate_pixels gave to 2e-6 (issue 22)
    vz, tr = chain_parts(P, slope, rig, reg, state, s0, dr0)
    s2 = np.square(sz)
    out_r[where] = 3.0 * np.sqrt(np.maximum(0.0, tr + s2))
    out_z[where] = np.sqrt(np.maximum(0.0, vz + s2))
    out_vz[where] = vz
    out_tr[where] = tr
    return out_r, out_z, out_vz, out_tr
