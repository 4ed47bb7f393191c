"""Plane homographies (board mm → undistorted normalized coordinates) and their Jacobians.
"""

from __future__ import annotations

import cv2
import numpy as np

# --------------------------------------------------------------------------- homographies


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography (3, 3) mapping src (N, 2) → dst (N, 2) (normalized DLT +
    OpenCV's LM refinement); None when degenerate."""
    if len(src) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    return H / H[2, 2]


def apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a homography to points (..., 2)."""
    p = np.asarray(p, float)
    q = p @ H[:, :2].T + H[:, 2]
    return q[..., :2] / q[..., 2:3]


def apply_h_batch(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-item homographies (D, 3, 3) applied to points (D, ..., 2)."""
    sh = p.shape
    pp = p.reshape(sh[0], -1, 2)
    u, v = pp[..., 0], pp[..., 1]
    h = H[:, :, :, None]
    w = h[:, 2, 0] * u + h[:, 2, 1] * v + h[:, 2, 2]
    out = np.empty(pp.shape)
    np.divide(h[:, 0, 0] * u + h[:, 0, 1] * v + h[:, 0, 2], w, out=out[..., 0])
    np.divide(h[:, 1, 0] * u + h[:, 1, 1] * v + h[:, 1, 2], w, out=out[..., 1])
    return out.reshape(sh)


def h_jacobian(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d apply_h / d p at points (N, 2) → (N, 2, 2)."""
    p = np.asarray(p, float).reshape(-1, 2)
    q = p @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    J = (H[None, :2, :2] * w[:, None, None] - q[:, :2, None] * H[None, 2:3, :2]) / (w ** 2)[:, None, None]
    return J




def h_jacobian_batch(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per-item homographies (D, 3, 3) differentiated at one point each (D, 2) → (D, 2, 2)
    (:func:`h_jacobian` of item d at point d, for all d at once)."""
    H = np.asarray(H, float)
    p = np.asarray(p, float).reshape(-1, 2)
    if len(p) == 0:
        return np.zeros((0, 2, 2))
    q = H[:, :, 0] * p[:, :1] + H[:, :, 1] * p[:, 1:2] + H[:, :, 2]                 # (D, 3)
    w = q[:, 2]
    J = (H[:, :2, :2] * w[:, None, None] - q[:, :2, None] * H[:, 2:3, :2]) / (w ** 2)[:, None, None]
    return J



def _normal_equations(b: np.ndarray, u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``JᵀWJ`` (E, 8, 8) of the 8 homography parameters (``h₃₃ = 1``) for rows
    ``Ju = [b, 0, −u b₁₂]``, ``Jv = [0, b, −v b₁₂]`` (``b`` (E, N, 3), ``u``, ``v``, ``w`` (E, N)),
    from four weighted moments of ``b bᵀ`` instead of one (2N × 8) product per item."""
    E = b.shape[0]
    outer = (b[..., :, None] * b[..., None, :]).reshape(E, -1, 9)                  # (E, N, 9)
    W4 = np.stack([w, w * u, w * v, w * (u * u + v * v)], -1)                     # (E, N, 4)
    S = np.matmul(W4.transpose(0, 2, 1), outer).reshape(E, 4, 3, 3)
    S0, Su, Sv, Sr = S[:, 0], S[:, 1], S[:, 2], S[:, 3]
    N = np.zeros((E, 8, 8))
    N[:, 0:3, 0:3] = S0
    N[:, 3:6, 3:6] = S0
    N[:, 0:3, 6:8] = -Su[:, :, :2]
    N[:, 3:6, 6:8] = -Sv[:, :, :2]
    N[:, 6:8, 0:3] = -Su[:, :2, :]
    N[:, 6:8, 3:6] = -Sv[:, :2, :]
    N[:, 6:8, 6:8] = Sr[:, :2, :2]
    return N


def _weighted_sums(b: np.ndarray, cu: np.ndarray, cv: np.ndarray, cr: np.ndarray) -> np.ndarray:
    """``[Σ cu b, Σ cv b, Σ cr b₁₂]`` (E, 8) over the points of each item (``b`` (E, N, 3))."""
    S = np.matmul(np.stack([cu, cv, cr], 1), b)                                    # (E, 3, 3)
    return np.concatenate([S[:, 0], S[:, 1], S[:, 2, :2]], 1)


def _solve_or_nan(N: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``N⁻¹ rhs`` for one (8, 8) system; NaN when ``N`` is singular."""
    try:
        return np.linalg.solve(N, rhs)
    except np.linalg.LinAlgError:
        return np.full(rhs.shape, np.nan)


def fit_homographies(src: np.ndarray, dst: np.ndarray, w: np.ndarray, refine_steps: int = 1) -> np.ndarray:
    """Least-squares homographies, many at once: item e maps its points ``src[e]`` → ``dst[e]``
    where ``w[e]`` is set (padding elsewhere), in a few batched numpy calls instead of one
    :func:`fit_homography` per item.

    The estimate is the one ``cv2.findHomography`` (method 0) converges to, the least squares
    of the reprojection error in ``dst``: a linear start (the DLT with ``h₃₃ = 1``, in
    coordinates normalized per item as OpenCV does), then Gauss–Newton steps on the
    reprojection error (OpenCV refines by Levenberg–Marquardt; each step here is kept only
    where it lowers the error). The normalization of ``src`` is a change of parameters and
    that of ``dst`` one scale per item, so neither moves the minimum.

    Parameters
    ----------
    src, dst : (E, N, 2) arrays (padded)
    w : (E, N) bool, the points of each item (at least 4 for a fit)
    refine_steps : int
        Gauss–Newton steps after the linear start.

    Returns
    -------
    (E, 3, 3) homographies scaled to ``H[2, 2] = 1``; NaN where an item is degenerate (fewer than
    4 points, all points at one coordinate, or no finite solution).
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    wf = np.asarray(w, bool).astype(float)
    E = src.shape[0]
    out = np.full((E, 3, 3), np.nan)
    if E == 0:
        return out
    n = wf.sum(1)
    nn = np.maximum(n, 1.0)[:, None]
    cM = np.einsum("en,enk->ek", wf, src) / nn                               # (E, 2) centroids
    cm = np.einsum("en,enk->ek", wf, dst) / nn
    sM = np.einsum("en,enk->ek", wf, np.abs(src - cM[:, None])) / nn         # mean |deviation|
    sm = np.einsum("en,enk->ek", wf, np.abs(dst - cm[:, None])).sum(1) / (2 * nn[:, 0])
    tiny = np.finfo(float).eps
    ok = (n >= 4) & np.all(sM > tiny, 1) & (sm > tiny)
    sM = np.where(ok[:, None], 1.0 / np.maximum(sM, tiny), 1.0)
    sm = np.where(ok, 1.0 / np.maximum(sm, tiny), 1.0)
    XY = (src - cM[:, None]) * sM[:, None]                                   # (E, N, 2)
    x = (dst[..., 0] - cm[:, None, 0]) * sm[:, None]
    y = (dst[..., 1] - cm[:, None, 1]) * sm[:, None]
    a = np.concatenate([XY, np.ones(XY.shape[:2] + (1,))], -1)              # (E, N, 3)
    eye8 = np.eye(8)

    def solve(N: np.ndarray, rhs: np.ndarray, use: np.ndarray) -> np.ndarray:
        use = use & np.all(np.isfinite(N), axis=(1, 2)) & np.all(np.isfinite(rhs), axis=1)
        N = np.where(use[:, None, None], N, eye8)
        rhs = np.where(use[:, None], rhs, 0.0)
        try:
            return np.linalg.solve(N, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:       # an exactly singular item (collinear points): NaN for it alone
            return np.stack([_solve_or_nan(Ni, ri) for Ni, ri in zip(N, rhs)])

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # linear start: x (h₆X + h₇Y + 1) = h₀X + h₁Y + h₂ (and y), least squares in h
        rhs = _weighted_sums(a, wf * x, wf * y, -wf * (x * x + y * y))
        h = solve(_normal_equations(a, x, y, wf), rhs, ok)

        def residual(h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            X, Y = XY[..., 0], XY[..., 1]
            iw = 1.0 / (h[:, 6:7] * X + h[:, 7:8] * Y + 1.0)
            u = (h[:, 0:1] * X + h[:, 1:2] * Y + h[:, 2:3]) * iw
            v = (h[:, 3:4] * X + h[:, 4:5] * Y + h[:, 5:6]) * iw
            return u, v, iw, np.sum(wf * ((u - x) ** 2 + (v - y) ** 2), 1)

        u, v, iw, cost = residual(h)
        for _ in range(refine_steps):
            b = a * iw[..., None]
            ru, rv = wf * (u - x), wf * (v - y)
            grad = _weighted_sums(b, ru, rv, -(u * ru + v * rv))
            hn = h - solve(_normal_equations(b, u, v, wf), grad, ok)
            un, vn, iwn, cn = residual(hn)
            better = ok & np.isfinite(cn) & (cn <= cost)
            h = np.where(better[:, None], hn, h)
            u, v, iw = (np.where(better[:, None], q1, q0) for q1, q0 in ((un, u), (vn, v), (iwn, iw)))
            cost = np.where(better, cn, cost)
        G = np.concatenate([h, np.ones((E, 1))], 1).reshape(E, 3, 3)
        # back to the input coordinates: H = Tdst⁻¹ G Tsrc
        Ts = np.zeros((E, 3, 3))
        Ts[:, 0, 0], Ts[:, 0, 2] = sM[:, 0], -cM[:, 0] * sM[:, 0]
        Ts[:, 1, 1], Ts[:, 1, 2] = sM[:, 1], -cM[:, 1] * sM[:, 1]
        Ts[:, 2, 2] = 1.0
        Tdi = np.zeros((E, 3, 3))
        Tdi[:, 0, 0] = Tdi[:, 1, 1] = 1.0 / sm
        Tdi[:, 0, 2], Tdi[:, 1, 2] = cm[:, 0], cm[:, 1]
        Tdi[:, 2, 2] = 1.0
        H = Tdi @ G @ Ts
        H = H / H[:, 2:3, 2:3]
    ok &= np.all(np.isfinite(H), axis=(1, 2))
    out[ok] = H[ok]
    return out
