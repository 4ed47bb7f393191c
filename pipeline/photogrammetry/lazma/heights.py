"""The horizontal rigid motion fitted in OSKM from the patches' image motions, RANSAC keeping the
points that move as the top face does (or, as an option, with per-point heights along the rays
anchored by the top face).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.common.errors import StageFailure
from pipeline.photogrammetry.kinematics import (
    Command,
)
from pipeline.photogrammetry.rig import Registration, Rig

# --------------------------------------------------------------------------- GZU region
from .geometry import LazmaGeometry, _rot2, control_centre, fit_rigid_2d, lazma_geometry

# --------------------------------------------------------------------------- OSKM motion with per-point heights
#
# The GZU moves horizontally between the images: a rotation θ about the vertical and a
# horizontal translation, the same height. A reference pixel is a point on its ray at some
# height z; the motion carries it to a point that projects onto the control pixel. One camera
# fixes the motion only up to a scale about the camera centre (points farther along their
# rays moving more), so the heights need one anchor: the GZU's top face, at the height of
# ``gzu_top_pskm_mm`` under the command. The points on it are found as the highest dense
# cluster of the points' heights (height order and ratios do not depend on the scale); they
# are held at the top-face height, every other point (side faces, the stem, shadows on the
# ground) gets its own height.


class _Rays:
    """The left camera's rays of fixed reference pixels in OSKM, and projection back."""

    def __init__(self, uv: np.ndarray, rig: Rig, reg: Registration):
        left_to_oskm = reg.osk_to_oskm @ rig.osk_to_left.inverse()
        self.d = rig.left.rays(np.asarray(uv, float).reshape(-1, 2)) @ left_to_oskm.R.T
        self.c = left_to_oskm.t
        self.cam = rig.left
        self.oskm_to_left = left_to_oskm.inverse()

    def lift(self, z: np.ndarray) -> np.ndarray:
        """Points (N, 3), OSKM, where the rays reach the heights ``z`` (N,)."""
        return self.c + ((np.asarray(z, float) - self.c[2]) / self.d[:, 2])[:, None] * self.d

    def project(self, X: np.ndarray) -> np.ndarray:
        return self.cam.project(X, self.oskm_to_left)


def _move(P: np.ndarray, m: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Horizontal rigid motion ``m = (θ rad, tx, ty)`` about the vertical through ``pivot`` (2,)."""
    R = _rot2(float(m[0]))
    Q = P.copy()
    Q[:, :2] = (P[:, :2] - pivot) @ R.T + pivot + m[1:3]
    return Q


@dataclass(frozen=True)
class MotionFit:
    """The GZU's horizontal rigid motion (reference → control) in OSKM from point matches.

    Attributes
    ----------
    geometry : LazmaGeometry
        θ, τ (``Q = R(θ) P + τ`` about the OSKM origin), the centres and the offset.
    heights_mm : (N,) array
        OSKM height of each point (the top-face height for the top-face points).
    top : (N,) bool array
        Points held on the top face.
    used : (N,) bool array
        Points kept by the robust fit.
    cov_motion : (3, 3) array
        Covariance of (θ rad, tx mm, ty mm) about the pivot, scaled by the residuals.
    cov_offset_mm : (2, 2) array
        Covariance of the offset from the matching (``cov_motion`` carried through).
    scale : float
        Residual RMS in units of the points' own σ (the factor applied to their covariances).
    pred_ctl : (N, 2) array, px
        Where the fitted motion puts each point in the control image.
    model : str
        ``per-point heights, top face held at gzu_top`` or ``top-face plane`` (all points
        at the top-face height).
    """

    geometry: LazmaGeometry
    heights_mm: np.ndarray
    top: np.ndarray
    used: np.ndarray
    cov_motion: np.ndarray
    cov_offset_mm: np.ndarray
    scale: float
    pred_ctl: np.ndarray
    model: str


def _whiten(info: np.ndarray) -> np.ndarray:
    """Cholesky factors L (N, 2, 2) with ``info = L Lᵀ`` (regularized)."""
    tr = np.trace(info, axis1=1, axis2=2)[:, None, None]
    return np.linalg.cholesky(info + 1e-9 * tr * np.eye(2) + 1e-12 * np.eye(2))


def _solve(rays: _Rays, uv_ctl: np.ndarray, L: np.ndarray, pivot: np.ndarray, m0: np.ndarray, z0: np.ndarray,
           free: np.ndarray, z_prior: float, sz_prior: float, loss: str, f_scale: float):
    """Least squares for the motion and the free heights; the others stay at ``z0``.

    With free heights the Jacobian is scipy's sparse forward differences ('2-point', the
    columns grouped by their sparsity: one group per motion parameter, one for all the heights,
    each of which touches its own point's rows and prior only), made here directly
    (:func:`_forward_jacobian`: the same steps, the same evaluations, the same matrix) without
    scipy's generic grouping and sparse indexing, which took most of the fit's time."""
    from scipy.optimize import least_squares
    N = len(z0)
    idx = np.nonzero(free)[0]
    k = idx.size

    def unpack(x):
        z = z0.copy()
        z[idx] = x[3:]
        return x[:3], z

    last: list[np.ndarray] = []     # the last point evaluated and its residuals (the Jacobian's base)

    def fun(x):
        m, z = unpack(x)
        e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
        r = np.einsum("nji,nj->ni", L, e).ravel()
        f = np.concatenate([r, (x[3:] - z_prior) / sz_prior])
        last[:] = [np.array(x, float), f]
        return f

    def base(x):
        """The residuals at ``x``: the last evaluation's when it was there (the solver asks for the
        Jacobian where it has just evaluated the residuals), else evaluated."""
        return last[1].copy() if last and np.array_equal(last[0], x) else fun(x)

    x0 = np.concatenate([m0, z0[idx]])
    jac = _forward_jacobian(fun, N, idx, base) if k else "2-point"
    res = least_squares(fun, x0, jac=jac, method="trf", loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=200)
    m, z = unpack(res.x)
    r = res.fun[:2 * N].reshape(N, 2)
    return m, z, r, res


def _forward_jacobian(fun, n_points: int, idx: np.ndarray, base=None):
    """The sparse forward-difference Jacobian of ``fun`` (residuals: two per point, then one prior per
    free height; parameters: the motion (3), then the free heights of the points ``idx``), as
    ``scipy.optimize.least_squares`` makes it with ``jac_sparsity`` and ``jac='2-point'``: step
    ``√eps · sign(x) · max(1, |x|)``; the motion's columns one at a time over the points' rows,
    the heights' all at once (each on its point's two rows and its prior's row); a CSR array.
    ``base(x)``: ``fun(x)`` when already known (default: evaluated)."""
    from scipy.sparse import csr_array
    k = idx.size
    N2 = 2 * n_points
    # the matrix's layout, canonical CSR (columns ascending in each row): a point's two rows hold
    # the motion's three columns, then its height's when it is free; a prior's row its height's
    col_of = np.full(n_points, -1)
    col_of[idx] = 3 + np.arange(k)
    zcol = np.repeat(col_of, 2)                                    # (2N,) the height column of each row
    has_z = zcol >= 0
    cols_pt = np.column_stack([np.zeros(N2, int), np.ones(N2, int), np.full(N2, 2), zcol])
    keep = np.column_stack([np.ones((N2, 3), bool), has_z])
    indices = np.concatenate([cols_pt[keep], 3 + np.arange(k)])
    indptr = np.concatenate([[0], np.cumsum(np.concatenate([3 + has_z.astype(int), np.ones(k, int)]))])
    z_rows = np.concatenate([np.nonzero(has_z)[0], N2 + np.arange(k)])     # the heights' rows, in that order
    shape = (N2 + k, 3 + k)
    eps = np.finfo(np.float64).eps ** 0.5

    def jac(x: np.ndarray):
        x = np.asarray(x, float)
        f0 = fun(x) if base is None else base(x)
        h = eps * ((x >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(x))
        vals = np.zeros((N2, 4))
        for c in range(3):
            e = np.zeros(x.size, bool)
            e[c] = True
            xe = x + h * e
            vals[:, c] = (fun(xe) - f0)[:N2] / (xe - x)[c]
        e = np.zeros(x.size, bool)
        e[3:] = True
        xe = x + h * e
        dz = (fun(xe) - f0)[z_rows] / (xe - x)[np.concatenate([zcol[has_z], 3 + np.arange(k)])]
        n_pt = int(has_z.sum())
        vals[has_z, 3] = dz[:n_pt]
        return csr_array((np.concatenate([vals[keep], dz[n_pt:]]), indices, indptr), shape=shape)

    return jac


def point_heights(rays: _Rays, uv_ctl: np.ndarray, info: np.ndarray, m: np.ndarray, pivot: np.ndarray,
                  z0: np.ndarray, iters: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Each point's height (N,) under the motion ``m``, by Gauss–Newton along its ray, and its
    σ (N,) in units of the points' σ (multiply by the residual scale)."""
    z = np.asarray(z0, float).copy()
    a = np.ones_like(z)
    for _ in range(iters):
        u0 = rays.project(_move(rays.lift(z), m, pivot))
        uz = rays.project(_move(rays.lift(z + 1.0), m, pivot)) - u0
        a = np.einsum("ni,nij,nj->n", uz, info, uz)
        b = np.einsum("ni,nij,nj->n", uz, info, uv_ctl - u0)
        z = z + np.clip(b / np.maximum(a, 1e-12), -200, 200)
    return z, 1.0 / np.sqrt(np.maximum(a, 1e-12))


def top_cluster(z: np.ndarray, sz: np.ndarray, lo: float, hi: float, min_share: float = 0.25) -> float | None:
    """The highest dense cluster of heights in [lo, hi]: the highest peak of their kernel
    density (each point a Gaussian of its σ, at least 1.5 mm) reaching ``min_share`` of the
    density's maximum; None without points there."""
    k = (z >= lo) & (z <= hi)
    if k.sum() < 3:
        return None
    zz, ss = z[k], np.maximum(sz[k], 1.5)
    grid = np.arange(lo, hi + 0.25, 0.25)
    dens = np.sum(np.exp(-0.5 * ((grid[:, None] - zz[None]) / ss[None]) ** 2) / ss[None], axis=1)
    peak = (dens >= np.roll(dens, 1)) & (dens >= np.roll(dens, -1)) & (dens >= min_share * dens.max())
    peak[[0, -1]] = False
    if not peak.any():
        return float(grid[int(np.argmax(dens))])
    return float(grid[np.nonzero(peak)[0][-1]])


def consensus_top_plane(rays: _Rays, uv_ctl: np.ndarray, info: np.ndarray, pivot: np.ndarray, m0: np.ndarray,
                        z_top: float, chi2_max: float = 16.0, n_hyp: int = 600, seed: int = 0) -> np.ndarray:
    """RANSAC for the points that move as the top-face plane does: hypotheses from three
    points each (the prediction linearized about ``m0``, weighted by the points' information),
    scored by the number of points within ``chi2_max`` (Mahalanobis², their own σ). What is
    not on the top face (side faces, the stem above, shadows that the arm casts and that do
    not move rigidly with it, the static background at an occlusion edge) falls out.
    Returns the consensus (N,) bool."""
    N = len(uv_ctl)
    z = np.full(N, float(z_top))
    u0 = rays.project(_move(rays.lift(z), m0, pivot))
    J = np.zeros((N, 2, 3))
    for j, h in enumerate((1e-4, 0.05, 0.05)):
        dm = np.zeros(3)
        dm[j] = h
        J[:, :, j] = (rays.project(_move(rays.lift(z), m0 + dm, pivot)) - u0) / h
    e0 = uv_ctl - u0
    A = np.einsum("nki,nkl,nlj->nij", J, info, J)          # (N, 3, 3)
    b = np.einsum("nki,nkl,nl->ni", J, info, e0)           # (N, 3)
    rng = np.random.default_rng(seed)
    best, best_n, best_cost = np.ones(N, bool), -1, np.inf
    for _ in range(max(1, n_hyp // 100)):
        idx = np.stack([rng.choice(N, 3, replace=False) for _ in range(100)])
        Ah = A[idx].sum(axis=1) + 1e-9 * np.eye(3)
        bh = b[idx].sum(axis=1)
        dm = np.linalg.solve(Ah, bh[..., None])[..., 0]   # (100, 3)
        r = e0[None] - np.einsum("nij,hj->hni", J, dm)     # (100, N, 2)
        c2 = np.einsum("hni,nij,hnj->hn", r, info, r)
        inl = c2 <= chi2_max
        n = inl.sum(axis=1)
        cost = np.sum(np.minimum(c2, chi2_max), axis=1)
        k = int(np.lexsort((cost, -n))[0])
        if n[k] > best_n or (n[k] == best_n and cost[k] < best_cost):
            best, best_n, best_cost = inl[k], int(n[k]), float(cost[k])
    return best


def fit_motion(uv_ref: np.ndarray, uv_ctl: np.ndarray, info: np.ndarray, rig: Rig, reg: Registration,
               control: Command, z_top: float, z_bottom: float, heights: bool = False, min_top: int = 6,
               max_height_sigma_mm: float = 40.0, top_tol_mm: float = 3.0,
               init_ctl: np.ndarray | None = None, block_px: float = 0.0, systematic_mm: float = 0.0) -> MotionFit:
    """Fit the GZU's horizontal rigid motion reference → control to point matches (see the
    section comment): first with every point on the top-face plane, then (``heights``) with
    the top-face points found as the highest dense height cluster between ``z_bottom`` − 60
    and ``z_top`` + 60 mm held there and a height per other point, repeated until the
    top-face set is stable. The points that move as the top face does are found by RANSAC
    (``consensus_top_plane``), the fit is robust (soft-L1) and then plain least squares on the
    inliers; the covariance is scaled by its residuals (cluster-robust over ``block_px``
    blocks when larger), and the offset's gets a systematic part of ``systematic_mm`` per
    axis that more points do not reduce (shading that changes as the GZU turns, shadows the
    arm casts on itself, occlusion edges, points a little off the top face).

    Raises
    ------
    StageFailure
        Fewer than 6 points, or the fit does not converge.
    """
    N = len(uv_ref)
    if N < 6:
        raise StageFailure("lazma", f"GZU not visible enough to align: {N} usable GZU points (< 6)")
    rays = _Rays(uv_ref, rig, reg)
    L = _whiten(info)
    pivot = control_centre(control, reg)[:2]
    zmid, zpr = 0.5 * (z_top + z_bottom), 300.0
    all_fixed = np.zeros(N, bool)

    def robust(m0, z0, free):
        m, z = m0, z0
        for _ in range(3):
            e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
            s = 1.4826 * float(np.median(np.abs(np.einsum("nji,nj->ni", L, e)))) + 1e-9
            m, z, r, _ = _solve(rays, uv_ctl, L, pivot, m, z, free, zmid, zpr, "soft_l1", 2.0 * s)
        s = 1.4826 * float(np.median(np.abs(r))) + 1e-9
        used = np.sqrt(np.sum(r ** 2, axis=1) / 2) <= 3.0 * s
        return m, z, used

    z = np.full(N, float(z_top))
    g0 = lazma_geometry(uv_ref, uv_ctl if init_ctl is None else init_ctl, rig, reg, control, z_top, reject_k=3.0)
    R0 = _rot2(g0.theta_rad)
    m0 = np.array([g0.theta_rad, *(g0.tau_mm - pivot + R0 @ pivot)])
    cons = consensus_top_plane(rays, uv_ctl, info, pivot, m0, z_top)
    if cons.sum() < 6:
        raise StageFailure("lazma", f"GZU not visible enough to align: {int(cons.sum())} of {N} GZU points move "
                                    "consistently with its top face (< 6)")
    sub = rays_sub(rays, cons)
    m, _, r, _ = _solve(sub, uv_ctl[cons], L[cons], pivot, m0, z[cons], np.zeros(int(cons.sum()), bool), 0.0, 1.0,
                        "soft_l1", 3.0)
    e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
    c2 = np.einsum("ni,nij,nj->n", e, info, e)
    s2 = float(np.median(c2[cons])) / 1.386 + 1e-12       # median of χ²(2) is 1.386
    used = c2 <= max(16.0, 11.8 * s2)                      # 99.7 % of χ²(2), scaled
    top = np.ones(N, bool)
    model = "top-face plane"
    if heights:
        # every height free (the scale held only by a weak prior): the matching noise, and the
        # heights up to the scale
        mf, zf, used_f = robust(m, z, ~all_fixed)
        s_free = _scale(rays, uv_ctl, L, mf, pivot, zf, used_f)
        m_cur, z_cur, used_cur = mf, zf, used_f
        for it in range(4):
            zh, sz = point_heights(rays, uv_ctl, info, m_cur, pivot, z_cur)
            sz = sz * s_free
            obs = used_cur & (sz <= max_height_sigma_mm)
            zc = top_cluster(zh[obs], sz[obs], z_bottom - 60.0, z_top + 60.0) if it == 0 else float(z_top)
            if zc is None:
                break
            new_top = obs & (np.abs(zh - zc) <= np.maximum(2.5 * sz, top_tol_mm))
            if new_top.sum() < min_top:
                break
            if it > 0 and np.array_equal(new_top, top):
                break
            top = new_top
            z0 = np.where(top, z_top, zh)
            m, z, used = robust(m_cur, z0, ~top)
            m_cur, z_cur, used_cur = m, z, used
            model = "per-point heights, top face held at gzu_top"
    # final: plain least squares on the inliers
    free = ~top
    keep = used
    m, zk, r, res = _solve(rays_sub(rays, keep), uv_ctl[keep], L[keep], pivot, m, z[keep], free[keep], zmid, zpr,
                           "linear", 1.0)
    z = z.copy()
    z[keep] = zk
    n_res = 2 * int(keep.sum())
    n_par = 3 + int(free[keep].sum())
    dof = max(1, n_res - n_par)
    s2 = float(np.sum(r ** 2)) / dof
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    Hinv = np.linalg.pinv(J.T @ J)
    cov_m = (Hinv * s2)[:3, :3]
    if block_px > 0:
        # errors of neighbouring points are correlated (a shadow edge, an occlusion edge, the
        # texture's rendering): the cluster-robust (sandwich) covariance over blocks of
        # ``block_px``, kept when larger
        nk = int(keep.sum())
        g = np.floor(uv_ref[keep] / block_px).astype(int)
        _, lab = np.unique(g[:, 0] * 100003 + g[:, 1], return_inverse=True)
        G = int(lab.max()) + 1
        Jr = J[:2 * nk] * r.ravel()[:, None]
        S = np.zeros((G, J.shape[1]))
        np.add.at(S, np.repeat(lab, 2), Jr)
        if G > 3:
            cov_s = (Hinv @ (S.T @ S) @ Hinv)[:3, :3] * G / (G - 1)
            if np.trace(cov_s) > np.trace(cov_m):
                cov_m = cov_s
    geom = _geometry(m, pivot, control, reg, rays, z, uv_ctl)
    Jo = _offset_jacobian(m, pivot, control, reg, rays, z, uv_ctl)
    pred = rays.project(_move(rays.lift(z), m, pivot))
    cov_off = Jo @ cov_m @ Jo.T + systematic_mm ** 2 * np.eye(2)
    return MotionFit(geom, z, top, keep, cov_m, cov_off, math.sqrt(s2), pred, model)


def rays_sub(rays: _Rays, k: np.ndarray) -> _Rays:
    """The rays of a subset of the points."""
    out = object.__new__(_Rays)
    out.d, out.c, out.cam, out.oskm_to_left = rays.d[k], rays.c, rays.cam, rays.oskm_to_left
    return out


def _scale(rays, uv_ctl, L, m, pivot, z, used) -> float:
    e = uv_ctl - rays.project(_move(rays.lift(z), m, pivot))
    r = np.einsum("nji,nj->ni", L, e)[used]
    return math.sqrt(float(np.sum(r ** 2)) / max(1, 2 * len(r) - 3))


def _offset_jacobian(m: np.ndarray, pivot: np.ndarray, control: Command, reg: Registration, rays: _Rays,
                     z: np.ndarray, uv_ctl: np.ndarray) -> np.ndarray:
    """(2, 3) derivative of the offset (mm) by the motion's three parameters ``m``, by central differences."""
    Jo = np.zeros((2, 3))
    for j, h in enumerate((1e-5, 1e-3, 1e-3)):
        dm = np.zeros(3)
        dm[j] = h
        Jo[:, j] = (_geometry(m + dm, pivot, control, reg, rays, z, uv_ctl).offset_mm -
                    _geometry(m - dm, pivot, control, reg, rays, z, uv_ctl).offset_mm) / (2 * h)
    return Jo


def _geometry(m: np.ndarray, pivot: np.ndarray, control: Command, reg: Registration, rays: _Rays, z: np.ndarray,
              uv_ctl: np.ndarray) -> LazmaGeometry:
    th = float(m[0])
    R = _rot2(th)
    tau = pivot - R @ pivot + m[1:3]
    c = control_centre(control, reg)[:2]
    c_ref = R.T @ (c - tau)
    n = len(z)
    return LazmaGeometry(th, tau, c, c_ref, c - c_ref, np.zeros((n, 2)), np.ones(n, bool))


def geometry_at_heights(uv_ref: np.ndarray, uv_ctl: np.ndarray, z: np.ndarray, rig: Rig, reg: Registration,
                        control: Command) -> LazmaGeometry:
    """The motion from matches whose heights are known: both pixels lifted onto their point's
    height (the motion keeps heights), a 2-D rigid fit between them (closed form). For the
    propagation of the chain's covariance (rig, registration) at fixed matches and heights."""
    P = _Rays(uv_ref, rig, reg).lift(z)[:, :2]
    Q = _Rays(uv_ctl, rig, reg).lift(z)[:, :2]
    th, tau = fit_rigid_2d(P, Q)
    res = Q - (P @ _rot2(th).T + tau)
    c = control_centre(control, reg)[:2]
    c_ref = _rot2(th).T @ (c - tau)
    return LazmaGeometry(th, tau, c, c_ref, c - c_ref, res, np.ones(len(z), bool))


