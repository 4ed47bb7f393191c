"""The GZU's horizontal motion from points of known and of unknown height: the arm marks (their
heights known from the manifest) fix the motion's scale that one camera leaves free; every
other point then gets its own height along its ray, and the points whose height is the top
face's (within their σ) are held there.

Why: a point that moves with the GZU but lies below its top face (a bracket, the side face, a
shadow on the arm) and is taken to be on the top face biases the offset by the motion times
its height difference over its depth: 30 mm below the top, some 3 % of a 30 mm motion, about
1 mm, and a tolerance in mm on the residuals cannot see it, since such a point still moves
rigidly. Its height can be measured, though, once the motion is known at the scale the marks
give; the offset's bias left by a height error is then of the order of the marks' own
precision, whatever the motion (a larger motion resolves the heights better by as much as it
magnifies their errors).

The module also measures the alignment's internal consistency (``halves_systematic``): the
same model fitted to two halves of the points, whose difference beyond its own σ is an error
that the data show, and which the σ must hold.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.common.errors import StageFailure
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.rig import Registration, Rig

from .geometry import LazmaGeometry, _rot2, control_centre
from .heights import (
    _geometry,
    _move,
    _offset_jacobian,
    _Rays,
    _solve,
    _whiten,
    point_heights,
    rays_sub,
    top_cluster,
)

SURFACE_MARK, SURFACE_TOP, SURFACE_OWN = "mark", "top face", "own height"


@dataclass(frozen=True)
class AnchoredFit:
    """The motion fitted to points of known (the marks) and unknown height.

    Attributes
    ----------
    geometry : LazmaGeometry
    motion : (3,) array
        (θ rad, tx mm, ty mm) about the vertical through the control centre.
    heights_mm : (N,) array
        OSKM height of each point: a mark's known one, the top face's, or its own fitted one.
    height_sigma_mm : (N,) array
        σ of each non-mark point's height measured under the marks' motion (0 for marks).
    surface : (N,) array of str
        ``mark``, ``top face`` or ``own height``.
    used : (N,) bool array
        Points kept by the robust fit.
    cov_motion : (3, 3) array
    cov_offset_mm : (2, 2) array
        Of the offset, from the points' scatter (no systematic part).
    scale_points, scale_marks : float
        RMS whitened residual of the patches and of the marks (their information was divided
        by its square when larger than 1).
    pred_ctl : (N, 2) array, px
    model : str
    """

    geometry: LazmaGeometry
    motion: np.ndarray
    heights_mm: np.ndarray
    height_sigma_mm: np.ndarray
    surface: np.ndarray
    used: np.ndarray
    cov_motion: np.ndarray
    cov_offset_mm: np.ndarray
    scale_points: float
    scale_marks: float
    pred_ctl: np.ndarray
    model: str


def _motion_cov(J: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of the motion from the Jacobian (rows: residuals, columns: the motion,
    then one height per free point, each touching its own rows only): the Schur complement of
    the (diagonal) heights' block."""
    H = J.T @ J
    A, B = H[:3, :3], H[:3, 3:]
    d = np.maximum(np.diag(H)[3:], 1e-12)
    return np.linalg.pinv(A - (B / d) @ B.T)


def fit_fixed(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, z: np.ndarray, free: np.ndarray, rig: Rig,
              reg: Registration, control: Command, m0: np.ndarray, z_prior: float = 0.0,
              sz_prior: float = 300.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray,
                                                LazmaGeometry]:
    """Least squares for the motion (and the ``free`` heights, the others held at ``z``).

    Returns the motion (3,), the heights (N,), the offset (2,), its covariance (2, 2) (scaled by
    the residuals when their RMS exceeds 1), that RMS, the motion's covariance (3, 3) and the
    geometry."""
    rays = _Rays(uv_ref, rig, reg)
    L = _whiten(info)
    pivot = control_centre(control, reg)[:2]
    m, zz, r, res = _solve(rays, uv_ctl, L, pivot, np.asarray(m0, float), np.asarray(z, float), free, z_prior,
                           sz_prior, "linear", 1.0)
    dof = max(1, r.size - 3 - int(free.sum()))
    s2 = float(np.sum(r ** 2)) / dof
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    cov_m = _motion_cov(J) * max(1.0, s2)
    geom = _geometry(m, pivot, control, reg, rays, zz, uv_ctl)
    Jo = _offset_jacobian(m, pivot, control, reg, rays, zz, uv_ctl)
    return m, zz, geom.offset_mm, Jo @ cov_m @ Jo.T, math.sqrt(s2), cov_m, geom


def fit_anchored(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, z_known: np.ndarray, rig: Rig,
                 reg: Registration, control: Command, z_top: float, m0: np.ndarray, top_tol_mm: float = 3.0,
                 top_k: float = 2.5, min_top: int = 3) -> AnchoredFit:
    """Fit the motion to points of which some (``z_known`` finite: the marks) have known heights.

    1. The motion from the known-height points alone (at least two).
    2. Every other point's height along its ray under that motion, with its σ (its own and
       the motion's, propagated).
    3. The points whose height is the top face's within ``max(top_k σ, top_tol_mm)`` are held
       at ``z_top``; the rest keep a free height of their own.
    4. All points together: robust (soft-L1), outliers (> 3 robust σ) out, then plain least
       squares with each group's information scaled by its own residual RMS (when > 1).

    Raises
    ------
    StageFailure
        Fewer than two known-height points.
    """
    N = len(uv_ref)
    known = np.isfinite(z_known)
    if known.sum() < 2:
        raise StageFailure("lazma", f"{int(known.sum())} arm marks seen in both LAZMA images (< 2)")
    pivot = control_centre(control, reg)[:2]
    rays = _Rays(uv_ref, rig, reg)
    zk = np.where(known, z_known, z_top)
    none = np.zeros(N, bool)
    # 1. the marks alone
    sub = rays_sub(rays, known)
    Lk = _whiten(info[known])
    m_a, _, rk, res_a = _solve(sub, uv_ctl[known], Lk, pivot, m0, zk[known], none[known], 0.0, 1.0, "linear", 1.0)
    s2k = float(np.sum(rk ** 2)) / max(1, rk.size - 3)
    Ja = res_a.jac.toarray() if hasattr(res_a.jac, "toarray") else np.asarray(res_a.jac)
    cov_a = _motion_cov(Ja) * max(1.0, s2k)
    # 2. heights of the others under the marks' motion, σ with the motion's part
    unk = ~known
    ru = rays_sub(rays, unk)
    zh, sz = point_heights(ru, uv_ctl[unk], info[unk], m_a, pivot, np.full(int(unk.sum()), z_top))
    G = np.zeros((int(unk.sum()), 3))
    for j, h in enumerate((1e-4, 0.05, 0.05)):
        dm = np.zeros(3)
        dm[j] = h
        G[:, j] = (point_heights(ru, uv_ctl[unk], info[unk], m_a + dm, pivot, zh, iters=2)[0] - zh) / h
    sz_tot = np.sqrt(sz ** 2 + np.einsum("ni,ij,nj->n", G, cov_a, G))
    z_all = zk.copy()
    z_all[unk] = zh
    hs = np.zeros(N)
    hs[unk] = sz_tot
    top = unk & (np.abs(z_all - z_top) <= np.maximum(top_k * hs, top_tol_mm))
    if top.sum() < min_top:
        top[:] = False
    z_all[top] = z_top
    free = unk & ~top
    # 4. all together, robust, then plain on the inliers with each group's scale
    L = _whiten(info)
    m = m_a
    zmid = float(z_top)
    for _ in range(2):
        e = uv_ctl - rays.project(_move(rays.lift(z_all), m, pivot))
        s = 1.4826 * float(np.median(np.abs(np.einsum("nji,nj->ni", L, e)[unk]))) + 1e-9
        m, z_all, r, _ = _solve(rays, uv_ctl, L, pivot, m, z_all, free, zmid, 300.0, "soft_l1", 2.0 * s)
    s = 1.4826 * float(np.median(np.abs(r[unk]))) + 1e-9
    used = known | (np.sqrt(np.sum(r ** 2, axis=1) / 2) <= 3.0 * s)
    s_p = math.sqrt(float(np.sum(r[used & unk] ** 2)) / max(1, 2 * int((used & unk).sum()) - int(free[used].sum())))
    s_m = math.sqrt(max(s2k, 0.0))
    w = np.where(known, 1.0 / max(1.0, s_m), 1.0 / max(1.0, s_p))
    Lw = L * w[:, None, None]
    keep = used
    m, zk2, r, res = _solve(rays_sub(rays, keep), uv_ctl[keep], Lw[keep], pivot, m, z_all[keep], free[keep], zmid,
                            300.0, "linear", 1.0)
    z_all = z_all.copy()
    z_all[keep] = zk2
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    cov_m = _motion_cov(J)
    geom = _geometry(m, pivot, control, reg, rays, z_all, uv_ctl)
    Jo = _offset_jacobian(m, pivot, control, reg, rays, z_all, uv_ctl)
    surface = np.where(known, SURFACE_MARK, np.where(top, SURFACE_TOP, SURFACE_OWN))
    pred = rays.project(_move(rays.lift(z_all), m, pivot))
    model = ("arm marks at their known heights; GZU points on the top face held there "
             f"({int((top & keep).sum())}), the others at their own heights ({int((free & keep).sum())})")
    return AnchoredFit(geom, m, z_all, hs, surface, keep, cov_m, Jo @ cov_m @ Jo.T, s_p, s_m, pred, model)


def halves_systematic(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, z: np.ndarray, free: np.ndarray,
                      anchor: np.ndarray, rig: Rig, reg: Registration, control: Command, m0: np.ndarray,
                      min_points: int = 4) -> tuple[float, list[dict]]:
    """The alignment's internal consistency: the same model (heights ``z`` held, ``free`` ones
    fitted) on two halves of the points (split at the median along each principal axis of
    their reference positions; the ``anchor`` points, the marks, in both halves), each
    half's offset against the other's.

    Returns the systematic σ (mm, per axis) that their differences show beyond their own
    σ (``sqrt(max(0, |Δ|² − tr C_Δ) / 8)``: half the difference, over two axes; the larger
    of the two splits) and one record per split."""
    pts = ~anchor
    uv = uv_ref[pts]
    out: list[dict] = []
    worst = 0.0
    if pts.sum() < 2 * min_points:
        return 0.0, out
    c = uv - uv.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    idx = np.nonzero(pts)[0]
    for k, axis in enumerate(vt[:2]):
        t = c @ axis
        lo = np.zeros(len(uv_ref), bool)
        hi = np.zeros(len(uv_ref), bool)
        lo[idx[t <= np.median(t)]] = True
        hi[idx[t > np.median(t)]] = True
        res = []
        for part in (lo, hi):
            sel = part | anchor
            if part.sum() < min_points:
                break
            _, _, off, cov, _, _, _ = fit_fixed(uv_ref[sel], uv_ctl[sel], info[sel], z[sel], free[sel], rig, reg,
                                                control, m0)
            res.append((off, cov))
        if len(res) < 2:
            continue
        d = res[0][0] - res[1][0]
        C = res[0][1] + res[1][1]
        sys = math.sqrt(max(0.0, float(d @ d) - float(np.trace(C))) / 8.0)
        worst = max(worst, sys)
        out.append({"split": "major axis" if k == 0 else "minor axis", "difference_mm": d,
                    "sigma_difference_mm": math.sqrt(float(np.trace(C))), "systematic_mm": sys})
    return worst, out


def higher_face_systematic(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, z_top: float, m: np.ndarray,
                           scale: float, offset_mm: np.ndarray, cov_offset_mm: np.ndarray, rig: Rig,
                           reg: Registration, control: Command, min_points: int = 6, top_tol_mm: float = 3.0,
                           top_k: float = 2.5, max_height_sigma_mm: float = 40.0,
                           above_mm: float = 60.0) -> tuple[float, dict | None]:
    """The systematic σ (mm, per axis) of a fit that held every point on the top face (no point
    of known height: no arm marks), from the one hypothesis the data leaves open: that the
    points it followed are not on the top face but below it (a side face, a bevel), and the
    top face is a dense cluster of points **above** the held height.

    One camera fixes the motion only up to a scale about the camera centre: the points' height
    ratios do not depend on it. Under the fit's motion ``m`` (θ rad, tx, ty mm) each of the
    points (N, 2) px ``uv_ref`` → ``uv_ctl`` (information (N, 2, 2); ``scale`` the fit's
    residual scale) gets a height along its ray (``point_heights``); the highest dense cluster
    (``top_cluster``) between ``z_top`` + max(``top_k`` σ, ``top_tol_mm``) and ``z_top`` +
    ``above_mm`` with at least ``min_points`` points is the alternative top face. Those points
    alone held at ``z_top`` give the alternative offset; its difference from ``offset_mm`` (2,)
    (covariance (2, 2) ``cov_offset_mm``) beyond their σ is the systematic part, as for two
    methods (``method_systematic``: either hypothesis as likely).

    Returns the σ (0 without such a cluster) and a record (None without one): the cluster's
    height above the held top face, its point count, the alternative offset, the difference."""
    N = len(uv_ref)
    if N < min_points:
        return 0.0, None
    rays = _Rays(uv_ref, rig, reg)
    pivot = control_centre(control, reg)[:2]
    zh, sz = point_heights(rays, uv_ctl, info, np.asarray(m, float), pivot, np.full(N, float(z_top)))
    sz = sz * max(float(scale), 1.0)
    ok = np.isfinite(zh) & (sz <= max_height_sigma_mm)
    up = ok & (zh - z_top > np.maximum(top_k * sz, top_tol_mm)) & (zh <= z_top + above_mm)
    if up.sum() < min_points:
        return 0.0, None
    zc = top_cluster(zh[up], sz[up], float(z_top), float(z_top) + above_mm)
    if zc is None:
        return 0.0, None
    k = up & (np.abs(zh - zc) <= np.maximum(top_k * sz, top_tol_mm))
    if k.sum() < min_points:
        return 0.0, None
    _, _, off, cov, rms, _, _ = fit_fixed(uv_ref[k], uv_ctl[k], info[k], np.full(int(k.sum()), float(z_top)),
                                          np.zeros(int(k.sum()), bool), rig, reg, control, m)
    dist, sysm = method_systematic(np.asarray(offset_mm, float), np.asarray(cov_offset_mm, float), off, cov)
    d = np.asarray(offset_mm, float) - off
    return sysm, {"height_above_top_mm": float(zc - z_top), "n_points": int(k.sum()), "offset_oskm_mm": off,
                  "difference_mm": d, "distance_sigma": dist, "systematic_mm": sysm, "residual_scale": rms}


def method_systematic(a: np.ndarray, ca: np.ndarray, b: np.ndarray, cb: np.ndarray) -> tuple[float, float]:
    """Two methods' offsets (2,) and covariances (2, 2): their distance in σ of the difference,
    and the systematic σ (mm, per axis) that the difference's excess over its σ,
    ``|u|² = max(0, |Δ|² − tr C_Δ)``, puts on ``a`` (the result) when ``b`` is a method beside
    it: one of the two is off by ``u``, either as likely, so ``a``'s mean square error is
    ``|u|² / 2``, ``|u|² / 4`` per axis."""
    d = np.asarray(a, float) - np.asarray(b, float)
    C = np.asarray(ca, float) + np.asarray(cb, float)
    dist = math.sqrt(max(float(d @ np.linalg.solve(C, d)), 0.0))
    return dist, math.sqrt(max(0.0, float(d @ d) - float(np.trace(C))) / 4.0)


def refit_geometry(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, z: np.ndarray, free: np.ndarray,
                   rig: Rig, reg: Registration, control: Command, m: np.ndarray,
                   z_prior: float = 0.0, sz_prior: float = 300.0) -> Callable[[Rig, Registration], LazmaGeometry]:
    """The fit's motion as a function of the rig and registration, at fixed measurements: for
    the chain's propagation (``placement_covariance``) of the estimator as it is.

    The points (N, 2) px ``uv_ref`` → ``uv_ctl`` with their information (N, 2, 2), heights ``z``
    (N,) mm OSKM (the marks' known ones and the top face's held, the ``free`` ones fitted: their
    values at the estimate), motion ``m`` (θ rad, tx, ty mm; the fit's). Through another rig or
    registration the points' rays move; the fit then finds another motion **and other free
    heights**: the marks (heights known in OSKM from the command) and the top-face points fix
    the motion's scale again. Holding the free heights at their fitted values instead (as
    ``geometry_at_heights`` does) lets the many points of their own height act as points of
    known height, which they are not. The returned function takes one Gauss–Newton step from
    the estimate (the perturbations are small: the residuals are linear in them over 1 σ).
    """
    zz = np.asarray(z, float)
    idx = np.nonzero(free)[0]
    L = _whiten(info)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zv = zz.copy()
        zv[idx] = x[3:]
        return x[:3], zv

    def resid(x: np.ndarray, rays: _Rays, pivot: np.ndarray) -> np.ndarray:
        mm, zv = unpack(x)
        e = uv_ctl - rays.project(_move(rays.lift(zv), mm, pivot))
        return np.concatenate([np.einsum("nji,nj->ni", L, e).ravel(), (x[3:] - z_prior) / sz_prior])

    rays0 = _Rays(uv_ref, rig, reg)
    piv0 = control_centre(control, reg)[:2]
    x0 = np.concatenate([np.asarray(m, float), zz[idx]])
    r0 = resid(x0, rays0, piv0)
    steps = np.concatenate([[1e-6, 1e-3, 1e-3], np.full(idx.size, 1e-2)])
    J = np.zeros((r0.size, x0.size))
    for j, h in enumerate(steps[:3]):
        e = np.zeros_like(x0)
        e[j] = h
        J[:, j] = (resid(x0 + e, rays0, piv0) - resid(x0 - e, rays0, piv0)) / (2 * h)
    if idx.size:
        # the free heights' columns all at once: each height moves its own point's two residuals and
        # its prior only, so one central difference of all of them together gives every column
        # (the same values as one at a time: the other rows' differences are exactly 0 there)
        e = np.zeros_like(x0)
        e[3:] = steps[3:]
        dz = (resid(x0 + e, rays0, piv0) - resid(x0 - e, rays0, piv0)) / (2 * steps[3:][0])
        n2 = 2 * len(zz)
        cols = 3 + np.arange(idx.size)
        J[2 * idx, cols] = dz[2 * idx]
        J[2 * idx + 1, cols] = dz[2 * idx + 1]
        J[n2 + np.arange(idx.size), cols] = dz[n2:]
    P = np.linalg.pinv(J)

    def geometry(r: Rig, g: Registration) -> LazmaGeometry:
        rays = _Rays(uv_ref, r, g)
        piv = control_centre(control, g)[:2]
        # the same physical motion about the other pivot, then the step that the moved rays ask for
        R = _rot2(float(x0[0]))
        x = x0.copy()
        x[1:3] = x0[1:3] + (piv0 - piv) - R @ (piv0 - piv)
        x = x - P @ (resid(x, rays, piv) - r0)
        mm, zv = unpack(x)
        return _geometry(mm, piv, control, g, rays, zv, uv_ctl)

    return geometry


def combination_systematic(a: np.ndarray, ca: np.ndarray, b: np.ndarray, cb: np.ndarray, c: np.ndarray) -> float:
    """The systematic σ (mm, per axis) that two parts of one fit (offsets (2,), covariances
    (2, 2): the marks alone and the GZU's points alone) leave in the fit of both together
    (offset ``c`` (2,)), when they differ beyond their σ.

    Their difference shows that one of them is off, not which one. If ``b`` is the one off,
    the joint fit is off by ``c − a``; if ``a`` is, by ``c − b``; taking either as likely, its
    mean square error is ``(|c − a|² + |c − b|²) / 2``, of which the part beyond the noise is
    the difference's excess share ``max(0, |Δ|² − tr C_Δ) / |Δ|²``. (The whole difference, as
    the previous model took it, bounds that error; it is no σ of it.)"""
    d = np.asarray(a, float) - np.asarray(b, float)
    n2 = float(d @ d)
    ex2 = max(0.0, n2 - float(np.trace(np.asarray(ca, float) + np.asarray(cb, float))))
    if ex2 <= 0.0 or n2 <= 0.0:
        return 0.0
    cc = np.asarray(c, float)
    e2 = (float(np.sum((cc - np.asarray(a, float)) ** 2)) + float(np.sum((cc - np.asarray(b, float)) ** 2))) / 2.0
    e2 *= ex2 / n2
    return math.sqrt(e2 / 2.0)
