"""The marks' χ² test of a registration pose (register_arm's per-pose check): the arm's pose
PSKM → OSK adjusted to the pixels of its design marks in both images, weighted by their
covariance (detection σ plus the orientation's uncertainty projected into the pixels), and the
weighted residual square sum tested against χ²(4M − 6) (:class:`MarksTest`). Split from
:mod:`pipeline.photogrammetry.registration`, which measures the poses and fits OSK → OSKM.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares

from pipeline.common.distributions import chi2_median, chi2_ppf, chi2_sf
from pipeline.photogrammetry.adjustment import exp_jacobian, pixel_derivatives
from pipeline.photogrammetry.registration import (
    ArmDesign,
    PoseGzu,
    PoseMarks,
    _rotvec_matrix,
    fit_rigid,
    pose_pixels,
)
from pipeline.photogrammetry.rig import Rig, perturb_rig, rig_state_covariance


@dataclass(frozen=True)
class MarksTest:
    """χ² test of one pose's marks against the design geometry, in units of their σ.

    The arm's pose PSKM → OSK is adjusted to the 4M pixel coordinates of the M design marks
    in both images (the rig as oriented), weighted by the inverse of their covariance: the
    detection σ of each mark plus the orientation's uncertainty projected into the pixels
    (``orientation.json: rig_covariance``, when there is one). With ``dof = 4M − 6`` the
    weighted residual square sum ``chi2`` follows χ²(dof) when the marks and their σ are right:
    shape and epipolar disagreements in one figure, in σ rather than mm.

    Attributes
    ----------
    chi2 : float
        Weighted residual square sum (σ units squared).
    dof : int
    p_value : float
        ``P(χ²(dof) > chi2)``.
    worst_mark : str
        The mark whose removal lowers ``chi2`` most (the suspect when the test fails).
    worst_drop : float
        That lowering (σ units squared; the other marks then fit with ``chi2 − worst_drop``).
    residual_px : dict
        Mark name → (xl, yl, xr, yr) residual of the adjustment with every mark, px.
    """

    chi2: float
    dof: int
    p_value: float
    worst_mark: str
    worst_drop: float
    residual_px: dict[str, tuple[float, float, float, float]]


def _project_marks(X: np.ndarray, rig: Rig) -> np.ndarray:
    """Flattened pixels ``[xl, yl, xr, yr] × marks`` (4M,) of OSK points (M, 3)."""
    return np.concatenate([rig.left.project(X, rig.osk_to_left), rig.right.project(X, rig.osk_to_right)], 1).reshape(-1)


def _adjust_marks(marks_pskm: np.ndarray, px: np.ndarray, cov: np.ndarray, rig: Rig, R0: np.ndarray,
                  t0: np.ndarray) -> tuple[float, np.ndarray]:
    """Generalized least-squares PSKM → OSK pose to the marks' pixels (4M,) with covariance
    (4M, 4M), from (R0, t0): (χ², residuals (4M,) px).

    The solver's Jacobian is analytic (:func:`_marks_jacobian`): with scipy's forward differences it
    took 65 residual calls per adjustment and half of register_arm's time (issue 22)."""
    L = np.linalg.cholesky(cov)

    def marks(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        M = marks_pskm @ (_rotvec_matrix(x[:3]) @ R0).T
        return M + t0 + x[3:], M

    def resid(x: np.ndarray) -> np.ndarray:
        return solve_triangular(L, _project_marks(marks(x)[0], rig) - px, lower=True)

    def jac(x: np.ndarray) -> np.ndarray:
        X, M = marks(x)
        return solve_triangular(L, _marks_jacobian(X, M, x[:3], rig), lower=True)

    r0 = resid(np.zeros(6))
    if not np.all(np.isfinite(r0)):            # a mark behind a camera: no test, the pose is degenerate
        return math.inf, np.full(px.shape, np.nan)
    x = _gauss_newton(resid, jac, np.zeros(6), r0)
    if x is None:                # not converging as Gauss–Newton: Levenberg–Marquardt's damped steps
        x = least_squares(resid, np.zeros(6), jac=jac, method="lm", x_scale=np.r_[np.full(3, 1e-3), np.ones(3)]).x
    r = resid(x)
    return float(r @ r), L @ r


def _gauss_newton(resid: Callable[[np.ndarray], np.ndarray], jac: Callable[[np.ndarray], np.ndarray],
                  x: np.ndarray, r: np.ndarray, max_iter: int = 12) -> np.ndarray | None:
    """Undamped Gauss–Newton on a pose (rotation vector rad, translation mm) from ``x`` (residuals
    ``r`` there) until the step is below 1e-13 rad and 1e-10 mm; None when a step does not lower
    the cost or it does not converge in ``max_iter`` steps. From the marks' rigid fit it
    converges in 3–4 steps to the minimum scipy's Levenberg–Marquardt (with its ftol 1e-8)
    reached in 10 residual and 5 Jacobian calls (issue 22)."""
    cost = float(r @ r)
    for _ in range(max_iter):
        dx = np.linalg.lstsq(jac(x), -r, rcond=None)[0]      # (two marks leave a rotation free)
        x = x + dx
        r = resid(x)
        new = float(r @ r)
        if not math.isfinite(new) or new > cost * (1 + 1e-9) + 1e-300:
            return None
        cost = new
        if np.max(np.abs(dx[:3])) < 1e-13 and np.max(np.abs(dx[3:])) < 1e-10:
            return x
    return None


def _marks_jacobian(X: np.ndarray, M: np.ndarray, w: np.ndarray, rig: Rig) -> np.ndarray:
    """d :func:`_project_marks` / d (rotation vector w (3), translation (3)) (4M, 6) of the marks
    ``X = exp([w]×) R0 m + t0 + t`` (OSK, (M, 3); ``M`` the rotated design marks ``exp([w]×) R0 m``)."""
    a = exp_jacobian(w)
    dX = np.empty((len(X), 3, 6))
    dX[:, :, :3] = np.cross(a.T[None, :, :], M[:, None, :]).transpose(0, 2, 1)     # a_i × M
    dX[:, :, 3:] = np.eye(3)
    out = np.empty((len(X), 4, 6))
    for k, (cam, T) in enumerate(((rig.left, rig.osk_to_left), (rig.right, rig.osk_to_right))):
        A, _ = pixel_derivatives(T.apply(X), cam)
        out[:, 2 * k:2 * k + 2] = A @ (T.R @ dX)
    return out.reshape(-1, 6)


def rig_secants(rig: Rig, steps: np.ndarray) -> list[tuple[Rig, Rig] | None]:
    """The rig moved by ``±steps[k]`` along each rig-state component k (None where the step is
    not positive): the end points of the ±σ secants, the same for every pose (built once)."""
    out: list[tuple[Rig, Rig] | None] = []
    for k, h in enumerate(np.asarray(steps, float)):
        if h <= 0:
            out.append(None)
            continue
        d = np.zeros(len(steps))
        d[k] = h
        out.append((perturb_rig(rig, d), perturb_rig(rig, -d)))
    return out


def _rig_pixel_covariance(X: np.ndarray, rig: Rig, rig_cov: np.ndarray,
                          secants: list[tuple[Rig, Rig] | None] | None = None) -> np.ndarray:
    """(4M, 4M) covariance of the projected marks (OSK points X (M, 3)) from the rig state's
    covariance (30, 30): ``J C Jᵀ``, J by ±1σ secants of each rig-state component
    (``secants``: :func:`rig_secants` of ``sigma_steps(rig_cov)``, when the caller has them)."""
    steps = np.sqrt(np.clip(np.diag(rig_cov), 0.0, None))
    if secants is None:
        secants = rig_secants(rig, steps)
    J = np.zeros((4 * len(X), len(steps)))
    for k, (h, ends) in enumerate(zip(steps, secants)):
        if ends is None:
            continue
        J[:, k] = (_project_marks(X, ends[0]) - _project_marks(X, ends[1])) / (2 * h)
    return J @ rig_cov @ J.T


def marks_test(pm: PoseMarks, design: ArmDesign, rig: Rig, pg: PoseGzu,
               secants: list[tuple[Rig, Rig] | None] | None = None) -> MarksTest:
    """:class:`MarksTest` of a measured pose (``pg`` from :func:`measure_pose` gives the start;
    ``secants``: the rig's ±1σ variants, :func:`rig_secants`, shared by the poses)."""
    return marks_tests([(pm, pg)], design, rig, secants)[0]


def marks_tests(measured: Sequence[tuple[PoseMarks, PoseGzu]], design: ArmDesign, rig: Rig,
                secants: list[tuple[Rig, Rig] | None] | None = None) -> list[MarksTest]:
    """:func:`marks_test` of several poses, the rig's part of their pixel covariance projected
    for all of them at once (one projection per rig variant, not one per pose and variant)."""
    rig_cov = rig_state_covariance(rig)
    starts = [fit_rigid(design.marks_pskm, pg.marks_osk) for _, pg in measured]
    rig_part: list[np.ndarray | None] = [None] * len(measured)
    if rig_cov is not None and measured:
        X = np.concatenate([design.marks_pskm @ R0.T + t0 for R0, t0 in starts])
        C = _rig_pixel_covariance(X, rig, rig_cov, secants)
        n = 4 * len(design.mark_names)
        rig_part = [C[n * i:n * (i + 1), n * i:n * (i + 1)] for i in range(len(measured))]
    return [_marks_test(pm, design, rig, R0, t0, part) for (pm, _), (R0, t0), part in zip(measured, starts, rig_part)]


def _marks_test(pm: PoseMarks, design: ArmDesign, rig: Rig, R0: np.ndarray, t0: np.ndarray,
                rig_part: np.ndarray | None) -> MarksTest:
    """:func:`marks_test` from the pose's start (R0, t0) and the rig's part of its marks' pixel
    covariance (None without a rig covariance)."""
    px, sg = pose_pixels(pm, design)
    cov = np.diag(sg ** 2)
    if rig_part is not None:
        cov = cov + rig_part
    c2, r = _adjust_marks(design.marks_pskm, px, cov, rig, R0, t0)
    M = len(design.mark_names)
    dof = 4 * M - 6
    drops = {}
    for k, name in enumerate(design.mark_names):
        keep = np.ones(M, bool)
        keep[k] = False
        sel = np.repeat(keep, 4)
        c2k, _ = _adjust_marks(design.marks_pskm[keep], px[sel], cov[np.ix_(sel, sel)], rig, R0, t0)
        drops[name] = c2 - c2k
    worst = max(drops, key=lambda n: drops[n])
    res = {n: (float(r[4 * k]), float(r[4 * k + 1]), float(r[4 * k + 2]), float(r[4 * k + 3]))
           for k, n in enumerate(design.mark_names)}
    return MarksTest(c2, dof, chi2_sf(c2, dof), worst, float(drops[worst]), res)


def marks_scale(tests: Sequence[MarksTest]) -> float:
    """Robust variance factor of the marks' σ over a session's poses: the median χ² over the
    median of χ²(dof), at least 1.

    The design geometry of another arm, or a detector whose σ is optimistic in some world,
    lifts every pose's χ² alike; one misdetected mark lifts one pose's. Scaling the bound by
    the median keeps the test on the pose that stands out (a single bad pose of six does not
    move the median much)."""
    ok = [t for t in tests if t.dof > 0 and math.isfinite(t.chi2)]
    if not ok:
        return 1.0
    return max(1.0, float(np.median([t.chi2 / chi2_median(t.dof) for t in ok])))


def marks_rejection(mt: MarksTest, level: float, scale: float = 1.0) -> str | None:
    """Why a pose's marks fail :class:`MarksTest` at ``level`` (e.g. 0.9999) with the bound
    scaled by ``scale`` (:func:`marks_scale`), naming the suspect mark, or None."""
    bound = scale * chi2_ppf(level, mt.dof) if mt.dof > 0 else math.inf
    if mt.chi2 <= bound:
        return None
    scaled = f", × {scale:.2f} the session's median" if scale > 1 else ""
    return (f"the marks disagree with their design geometry beyond their σ (χ² {mt.chi2:.1f} > {bound:.1f}: "
            f"{mt.dof} dof, level {level:g}{scaled}); mark {mt.worst_mark} is the suspect "
            f"(without it χ² {mt.chi2 - mt.worst_drop:.1f})")
