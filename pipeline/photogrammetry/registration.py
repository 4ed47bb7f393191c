"""Arm registration: the transform OSK → OSKM from the arm marks seen in the registration
poses (the paper's registration step).

Per pose the three marks are triangulated in OSK, PSKM → OSK is fitted to their design
positions (weighted Kabsch), and the GZU centre is carried into OSK. Paired with the GZU
centre that the pose's command puts in OSKM, the poses give OSK → OSKM by a weighted
Gauss–Newton adjustment of six transform parameters plus, where the poses determine them,
the radial kinematic error of the arm: it realizes the radius ``r·r_scale + dr_mm``
(SESSION_FORMAT.md, Frames: the azimuth and height zeros belong to OSKM, so only a radial
error remains).

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The registration of the arm: OSK → OSKM from three marks at the commanded poses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.common.distributions import chi2_ppf
from pipeline.common.errors import InputFileError
from pipeline.common.io import read_table_csv
from pipeline.photogrammetry.geometry import Transform, matrix_to_rotvec, triangulate_pixels, triangulate_rays
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.rig import REG_STATE_NAMES, Rig

# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class MarkObs:
    """One detected arm mark in one image: pixel centre (OpenCV convention) and its σ (px)."""

    x: float
    y: float
    sigma_px: float


def read_marks_csv(path: Path, rel: str) -> dict[str, MarkObs]:
    """Read a marks CSV (``mark,x,y,sigma_px``) → mark name → observation.

    Raises
    ------
    InputFileError
        Missing columns, non-numeric or non-positive values.
    """
    try:
        rows = read_table_csv(path)
    except FileNotFoundError:
        raise InputFileError(rel, "file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(rel, f"cannot read ({exc.__class__.__name__})") from None
    out: dict[str, MarkObs] = {}
    for n, row in enumerate(rows, start=2):
        try:
            name = row["mark"].strip()
            x, y, s = float(row["x"]), float(row["y"]), float(row["sigma_px"])
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputFileError(f"{rel}: line {n}", "expected columns mark,x,y,sigma_px with numbers") from None
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(s)) or s <= 0:
            raise InputFileError(f"{rel}: line {n}", f"bad values x={x} y={y} sigma_px={s}")
        out[name] = MarkObs(x, y, s)
    return out


@dataclass(frozen=True)
class PoseMarks:
    """The marks seen in one registration pose (``None`` side: no marks file)."""

    name: str
    command: Command
    left: dict[str, MarkObs] | None
    right: dict[str, MarkObs] | None


@dataclass(frozen=True)
class ArmDesign:
    """Design data of the arm (manifest ``manipulator``).

    Attributes
    ----------
    mark_names : tuple of str
    marks_pskm : (M, 3) array, mm, PSKM
    gzu_center_pskm : (3,) array, mm, PSKM
    """

    mark_names: tuple[str, ...]
    marks_pskm: np.ndarray
    gzu_center_pskm: np.ndarray


@dataclass(frozen=True)
class PoseGzu:
    """One pose's measurement of the GZU centre in OSK.

    Attributes
    ----------
    gzu_osk : (3,) array, mm, OSK
    cov : (3, 3) array, mm², from the mark detection σ
    marks_osk : (M, 3) array, mm, OSK
    fit_rms_mm : float
        RMS of the PSKM → OSK fit residuals at the marks.
    gap_px : (M,) array
        Ray gap of each mark, in pixels at the mark's depth (an epipolar residual).
    """

    gzu_osk: np.ndarray
    cov: np.ndarray
    marks_osk: np.ndarray
    fit_rms_mm: float
    gap_px: np.ndarray


# --------------------------------------------------------------------------- per pose


def pose_problem(pm: PoseMarks, design: ArmDesign, rig: Rig) -> str | None:
    """Why a pose cannot be used (missing marks file or mark, mark outside the image), or None."""
    for side, obs in (("left", pm.left), ("right", pm.right)):
        if obs is None:
            return f"no marks file for the {side} image"
        cam = rig.camera(side)
        for m in design.mark_names:
            if m not in obs:
                return f"mark {m} missing in the {side} image"
            o = obs[m]
            if not (-0.5 <= o.x <= cam.width - 0.5 and -0.5 <= o.y <= cam.height - 0.5):
                return f"mark {m} at ({o.x:.1f}, {o.y:.1f}) is outside the {side} image"
    return None


def pose_pixels(pm: PoseMarks, design: ArmDesign) -> tuple[np.ndarray, np.ndarray]:
    """Flattened pixel vector ``[xl, yl, xr, yr] × marks`` (4M,) and its σ (4M,)."""
    px, sg = [], []
    for m in design.mark_names:
        lo, ro = pm.left[m], pm.right[m]          # type: ignore[index]
        px += [lo.x, lo.y, ro.x, ro.y]
        sg += [lo.sigma_px, lo.sigma_px, ro.sigma_px, ro.sigma_px]
    return np.asarray(px), np.asarray(sg)


def triangulate_marks(pixels: np.ndarray, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate marks from the flattened pixel vector (4M,) → OSK points (M, 3), mm, and ray
    gaps (M,), mm."""
    p = np.asarray(pixels, float).reshape(-1, 4)
    return triangulate_pixels(p[:, :2], p[:, 2:], rig.left, rig.right, rig.osk_to_left, rig.osk_to_right)


def fit_rigid(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Kabsch: R, t minimizing ``Σ w_i |R src_i + t − dst_i|²``.

    Parameters
    ----------
    src, dst : (N, 3) arrays, N ≥ 3 not collinear
    w : (N,) array of positive weights (default 1)

    Returns
    -------
    R : (3, 3) rotation
    t : (3,) translation
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def gzu_from_pixels(pixels: np.ndarray, sigmas: np.ndarray, rig: Rig, design: ArmDesign) -> np.ndarray:
    """GZU centres (B, 3), mm, OSK, from B flattened mark pixel vectors (B, 4M): triangulate,
    fit PSKM → OSK (weights 1/σ² of each mark), carry the GZU centre. One triangulation call
    for the whole batch."""
    P = np.atleast_2d(np.asarray(pixels, float))
    B = P.shape[0]
    X, _ = triangulate_marks(P.reshape(-1), rig)
    X = X.reshape(B, -1, 3)
    w = 1.0 / np.asarray(sigmas, float).reshape(-1, 4).mean(axis=1) ** 2
    out = np.empty((B, 3))
    for b in range(B):
        R, t = fit_rigid(design.marks_pskm, X[b], w)
        out[b] = R @ design.gzu_center_pskm + t
    return out


def measure_pose(pm: PoseMarks, design: ArmDesign, rig: Rig, with_cov: bool = True) -> PoseGzu:
    """Triangulate one pose's marks and carry the GZU centre into OSK, with its covariance
    propagated from the marks' pixel σ (central differences over the 4M pixel coordinates,
    evaluated in one batch); ``with_cov=False`` skips the covariance (zeros)."""
    px, sg = pose_pixels(pm, design)
    X, gap = triangulate_marks(px, rig)
    w = 1.0 / sg.reshape(-1, 4).mean(axis=1) ** 2
    R, t = fit_rigid(design.marks_pskm, X, w)
    fit_res = X - (design.marks_pskm @ R.T + t)
    g = R @ design.gzu_center_pskm + t
    cov = np.zeros((3, 3))
    if with_cov:
        h = 0.05
        E = h * np.eye(px.size)
        G = gzu_from_pixels(np.concatenate([px + E, px - E]), sg, rig, design)
        J = ((G[:px.size] - G[px.size:]) / (2 * h)).T
        cov = J @ np.diag(sg ** 2) @ J.T
    depth = np.linalg.norm(rig.osk_to_left.apply(X), axis=1)
    gap_px = gap / depth * rig.left.fx
    return PoseGzu(g, cov, X, float(np.sqrt(np.mean(np.sum(fit_res ** 2, axis=1)))), gap_px)


def gzu_of_poses(poses: Sequence[PoseMarks], design: ArmDesign, rig: Rig,
                 rays: dict[tuple[int, tuple[float, ...]], np.ndarray] | None = None) -> np.ndarray:
    """GZU centres (n, 3), mm, OSK, of several poses under one rig: :func:`measure_pose`'s
    ``gzu_osk`` (the same arithmetic: the marks triangulated as ``triangulate_pixels`` does, fitted
    with weights 1/σ², the GZU centre carried), every pose's marks triangulated in one call (the
    rig-Jacobian's 56 rig variants × the poses, issue 22). ``rays``: a cache of each camera's rays
    of these poses' pixels by interior orientation, shared by the calls of one set of poses (a
    perturbation of a camera's pose or of the other camera leaves a camera's rays as they are)."""
    pix = [pose_pixels(pm, design) for pm in poses]
    p = np.concatenate([q for q, _ in pix]).reshape(-1, 4)
    cache = {} if rays is None else rays
    d = []
    for side, cam, T, uv in ((0, rig.left, rig.osk_to_left, p[:, :2]), (1, rig.right, rig.osk_to_right, p[:, 2:])):
        key = (side, (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist.tolist()))
        if key not in cache:
            cache[key] = cam.rays(uv)
        d.append(cache[key] @ T.R)                  # camera → OSK: R^T d, as triangulate_pixels
    if rig.osk_to_left.src != rig.osk_to_right.src:
        raise ValueError("left and right transforms must start from the same frame")
    X, _ = triangulate_rays(rig.osk_to_left.src_origin_from_dst(), d[0], rig.osk_to_right.src_origin_from_dst(), d[1])
    X = X.reshape(len(poses), -1, 3)
    out = np.empty((len(poses), 3))
    for i, (_, sg) in enumerate(pix):
        R, t = fit_rigid(design.marks_pskm, X[i], 1.0 / sg.reshape(-1, 4).mean(axis=1) ** 2)
        out[i] = R @ design.gzu_center_pskm + t
    return out


def pose_inconsistency(pg: PoseGzu, max_fit_rms_mm: float, max_gap_px: float) -> str | None:
    """Why a measured pose is degenerate or inconsistent with the design mark geometry, or None."""
    if not np.all(np.isfinite(pg.gzu_osk)):
        return "degenerate: the marks do not triangulate"
    if pg.fit_rms_mm > max_fit_rms_mm:
        return (f"degenerate: the marks do not fit their design geometry "
                f"(RMS {pg.fit_rms_mm:.2f} mm > {max_fit_rms_mm:g} mm)")
    worst = float(np.max(pg.gap_px))
    if worst > max_gap_px:
        return f"left and right marks do not correspond (ray gap {worst:.2f} px > {max_gap_px:g} px)"
    return None


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vector (3,), rad → (3, 3): :func:`pipeline.photogrammetry.geometry.rotvec_to_matrix`'s
    values (scipy's route: the unit quaternion, with its series below 1e-3 rad, then its matrix;
    equal bit for bit on 1000 random vectors of 1e-9 to 1 rad) without building a scipy
    ``Rotation`` (a hundred times per marks test, in the solver's inner loop)."""
    v = np.asarray(v, float)
    th = float(np.sqrt(v @ v))
    if th <= 1e-3:
        th2 = th * th
        scale = 0.5 - th2 / 48 + th2 * th2 / 3840
    else:
        scale = np.sin(th / 2) / th
    x, y, z = scale * v
    w = np.cos(th / 2)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]])


# --------------------------------------------------------------------------- OSK → OSKM


@dataclass(frozen=True)
class RadialChoice:
    """Which radial kinematic terms are estimated, and why any is fixed."""

    r_scale: bool
    dr_mm: bool
    reasons: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class RegistrationFit:
    """Result of the OSK → OSKM adjustment.

    Attributes
    ----------
    osk_to_oskm : Transform
    r_scale, dr_mm : float
        Estimated (or fixed: 1, 0) radial kinematic error.
    choice : RadialChoice
    state_cov : (8, 8) array
        Covariance of :data:`REG_STATE_NAMES` from the GZU measurements (zero rows/columns
        for fixed terms), scaled by ``variance_factor``.
    residuals : (n, 3) array, mm, OSKM
        ``osk_to_oskm(gzu_osk) − realized GZU centre`` per pose.
    sigma0 : float
        √(weighted residual square sum / dof) (nan when dof = 0).
    dof : int
    variance_factor : float
        1, or sigma0² when the χ² test rejects the a-priori σ at 99 %.
    iterations : int
    fixed_cov : (8, 8) array
        "Consider" covariance of the fixed radial terms: their prior σ (the arm's error is
        not known to be zero, only not determined) and its effect on the estimated state
        through the adjustment (zero when the priors are zero).
    """

    osk_to_oskm: Transform
    r_scale: float
    dr_mm: float
    choice: RadialChoice
    state_cov: np.ndarray
    residuals: np.ndarray
    sigma0: float
    dof: int
    variance_factor: float
    iterations: int
    fixed_cov: np.ndarray = field(default_factory=lambda: np.zeros((8, 8)))


def realized_gzu(commands: Sequence[Command], r_scale: float, dr_mm: float) -> np.ndarray:
    """GZU centres (n, 3), mm, OSKM, that the arm realizes: radius ``r·r_scale + dr_mm``."""
    az = np.radians([c.az_deg for c in commands])
    rr = np.asarray([c.r_mm for c in commands]) * r_scale + dr_mm
    return np.stack([rr * np.sin(az), rr * np.cos(az), [c.h_mm for c in commands]], axis=1)


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) → (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _jacobian(Rg: np.ndarray, commands: Sequence[Command]) -> np.ndarray:
    """d residual / d state (n, 3, 8) for the residual ``R g + t − realized(s, dr)``."""
    n = len(commands)
    az = np.radians([c.az_deg for c in commands])
    u = np.stack([np.sin(az), np.cos(az), np.zeros(n)], axis=1)
    r = np.asarray([c.r_mm for c in commands])
    J = np.zeros((n, 3, 8))
    J[:, :, 0:3] = -_skew(Rg)
    J[:, :, 3:6] = np.eye(3)
    J[:, :, 6] = -r[:, None] * u
    J[:, :, 7] = -u
    return J


def _weights(R: np.ndarray, cov_osk: np.ndarray, arm_sigma_mm: float) -> np.ndarray:
    """(n, 3, 3) inverse covariances of the residuals (GZU cov rotated into OSKM + arm σ)."""
    C = np.einsum("ij,njk,lk->nil", R, cov_osk, R) + arm_sigma_mm ** 2 * np.eye(3)
    return np.linalg.inv(C)


def _solve_scaled(N: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``N x = b`` with column scaling (least-squares: a singular direction gets the
    minimum-norm step, so a first adjustment with undetermined terms still converges)."""
    d = np.sqrt(np.clip(np.diag(N), 1e-300, None))
    return np.linalg.lstsq(N / np.outer(d, d), b / d, rcond=1e-12)[0] / d


def _inv_scaled(N: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a normal matrix with column scaling."""
    d = np.sqrt(np.clip(np.diag(N), 1e-300, None))
    return np.linalg.pinv(N / np.outer(d, d), rcond=1e-12) / np.outer(d, d)


def _free(choice: RadialChoice) -> np.ndarray:
    return np.array([True] * 6 + [choice.r_scale, choice.dr_mm])


def radial_sigmas_mm(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command],
                     choice: RadialChoice, R0: np.ndarray, arm_sigma_mm: float) -> dict[str, float]:
    """σ of the estimated radial terms expressed in mm of radius (``σ_s · max r``, ``σ_dr``) for
    a candidate choice; ``inf`` when the poses do not determine them (singular normal matrix)."""
    free = _free(choice)
    J = _jacobian(gzu_osk @ R0.T, commands)[:, :, free]
    W = _weights(R0, cov_osk, arm_sigma_mm)
    N = np.einsum("nip,nij,njq->pq", J, W, J)
    scale = np.sqrt(np.diag(N))
    Nn = N / np.outer(scale, scale)
    ev = np.linalg.eigvalsh(Nn)
    out: dict[str, float] = {}
    names = [n for n, f in zip(REG_STATE_NAMES, free) if f]
    if ev[0] < 1e-10 * ev[-1]:
        return {n: math.inf for n in names if n in ("r_scale", "dr_mm")}
    C = np.linalg.inv(N)
    rmax = max(abs(c.r_mm) for c in commands)
    for k, n in enumerate(names):
        if n == "r_scale":
            out[n] = float(np.sqrt(C[k, k]) * rmax)
        elif n == "dr_mm":
            out[n] = float(np.sqrt(C[k, k]))
    return out


def choose_radial_terms(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command],
                        want_r_scale: bool, want_dr: bool, max_sigma_mm: float,
                        arm_sigma_mm: float = 0.0) -> RadialChoice:
    """Estimate as many of (r_scale, dr_mm) as the poses determine.

    A term is estimated when configs ask for it and the poses determine it: the normal
    matrix is regular and its σ, in mm of radius, is at most ``max_sigma_mm``. Candidates
    are tried from the fullest (both) to none; with all poses at one radius only
    ``r·r_scale + dr`` is determined (dr is kept), with all poses at one azimuth dr is a
    translation (r_scale is kept).
    """
    R0, _ = fit_rigid(gzu_osk, realized_gzu(commands, 1.0, 0.0))
    reasons: dict[str, str] = {}
    if not want_r_scale:
        reasons["r_scale"] = "fixed by configs (register_arm.estimate_r_scale: false)"
    if not want_dr:
        reasons["dr_mm"] = "fixed by configs (register_arm.estimate_dr: false)"
    cands = [(s, d) for s, d in ((True, True), (False, True), (True, False))
             if (want_r_scale or not s) and (want_dr or not d)]
    rs = [c.r_mm for c in commands]
    azs = [c.az_deg for c in commands]
    span = f"poses span r {min(rs):.0f}–{max(rs):.0f} mm, az {min(azs):.0f}–{max(azs):.0f} deg"
    first_sig: dict[str, float] | None = None
    for s, d in cands:
        ch = RadialChoice(s, d)
        sig = radial_sigmas_mm(gzu_osk, cov_osk, commands, ch, R0, arm_sigma_mm)
        if first_sig is None:
            first_sig = sig
        if all(v <= max_sigma_mm for v in sig.values()):
            for name, est in (("r_scale", s), ("dr_mm", d)):
                if not est and name not in reasons:
                    v = first_sig.get(name, math.inf)
                    why = "singular" if not math.isfinite(v) else f"σ {v:.2f} mm > {max_sigma_mm:g} mm"
                    reasons[name] = f"not determined by the poses jointly with the transform ({why}; {span})"
            return RadialChoice(s, d, reasons)
    for name in ("r_scale", "dr_mm"):
        if name not in reasons:
            v = (first_sig or {}).get(name, math.inf)
            why = "singular" if not math.isfinite(v) else f"σ {v:.2f} mm > {max_sigma_mm:g} mm"
            reasons[name] = f"not determined by the poses ({why}; {span})"
    return RadialChoice(False, False, reasons)


def _iterate(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command], free: np.ndarray,
             arm_sigma_mm: float, max_iter: int, R: np.ndarray, t: np.ndarray, s: float, dr: float
             ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """:func:`fit_osk_to_oskm`'s Gauss–Newton iteration from (R, t, s, dr): the state it stops at."""
    for _ in range(1, max_iter + 1):
        Rg = gzu_osk @ R.T
        res = Rg + t - realized_gzu(commands, s, dr)
        J = _jacobian(Rg, commands)[:, :, free]
        W = _weights(R, cov_osk, arm_sigma_mm)
        N = np.einsum("nip,nij,njq->pq", J, W, J)
        b = np.einsum("nip,nij,nj->p", J, W, res)
        dx = np.zeros(8)
        dx[free] = -_solve_scaled(N, b)
        R = _rotvec_matrix(dx[:3]) @ R
        t = t + dx[3:6]
        s += dx[6]
        dr += dx[7]
        if np.max(np.abs(dx[:3])) < 1e-12 and np.max(np.abs(dx[3:6])) < 1e-9 and abs(dx[6]) < 1e-12 \
                and abs(dx[7]) < 1e-9:
            break
    return R, t, s, dr


@dataclass(frozen=True)
class FitState:
    """The state of an OSK → OSKM fit alone (:func:`fit_state`)."""

    osk_to_oskm: Transform
    r_scale: float
    dr_mm: float


def fit_state(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command], start: RegistrationFit,
              arm_sigma_mm: float = 0.0) -> FitState:
    """The state :func:`fit_osk_to_oskm` reaches (``start``'s choice of radial terms), started at
    ``start`` (a fit of nearby data: the same solution, the iteration stops on steps below 1e-12 rad
    and 1e-9 mm, in fewer steps) and without the covariance, χ² and consider terms a fit also computes: what the rig
    Jacobian's 56 refits need (issue 22)."""
    R, t, s, dr = _iterate(np.asarray(gzu_osk, float), cov_osk, commands, _free(start.choice), arm_sigma_mm, 30,
                           start.osk_to_oskm.R, start.osk_to_oskm.t, start.r_scale, start.dr_mm)
    return FitState(Transform(R, t, "osk", "oskm"), float(s), float(dr))


def fit_osk_to_oskm(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command],
                    choice: RadialChoice, arm_sigma_mm: float = 0.0, max_iter: int = 30,
                    chi2_level: float = 0.99, prior_sigma: Mapping[str, float] | None = None) -> RegistrationFit:
    """Weighted Gauss–Newton adjustment of OSK → OSKM (and the chosen radial terms).

    Parameters
    ----------
    gzu_osk : (n, 3) array, mm, OSK
        GZU centres measured in the poses (n ≥ 3).
    cov_osk : (n, 3, 3) array, mm²
    commands : n commands of the poses
    choice : which radial terms are free
    arm_sigma_mm : float
        Random error of the arm's realization per axis (added to the weights).
    prior_sigma : mapping ``r_scale`` / ``dr_mm`` → σ, optional
        Prior σ of a radial term when it is fixed, for the consider covariance
        (``RegistrationFit.fixed_cov``).

    Returns
    -------
    RegistrationFit
    """
    gzu_osk = np.asarray(gzu_osk, float)
    free = _free(choice)
    R, t = fit_rigid(gzu_osk, realized_gzu(commands, 1.0, 0.0))
    s, dr = 1.0, 0.0
    it = 0
    R, t, s, dr = _iterate(gzu_osk, cov_osk, commands, free, arm_sigma_mm, max_iter, R, t, s, dr)
    Rg = gzu_osk @ R.T
    res = Rg + t - realized_gzu(commands, s, dr)
    J = _jacobian(Rg, commands)[:, :, free]
    W = _weights(R, cov_osk, arm_sigma_mm)
    N = np.einsum("nip,nij,njq->pq", J, W, J)
    dof = 3 * len(commands) - int(free.sum())
    wss = float(np.einsum("ni,nij,nj->", res, W, res))
    sigma0 = math.sqrt(wss / dof) if dof > 0 else math.nan
    vf = 1.0
    if dof > 0 and wss > chi2_ppf(chi2_level, dof):
        vf = sigma0 ** 2
    C = np.zeros((8, 8))
    Ninv = _inv_scaled(N)
    C[np.ix_(free, free)] = Ninv * vf
    F = _consider(Ninv, _jacobian(Rg, commands), W, free, prior_sigma or {})
    return RegistrationFit(Transform(R, t, "osk", "oskm"), float(s), float(dr), choice, C, res,
                           sigma0, dof, vf, it, F)


def _consider(Ninv: np.ndarray, J: np.ndarray, W: np.ndarray, free: np.ndarray,
              prior_sigma: Mapping[str, float]) -> np.ndarray:
    """(8, 8) consider covariance of fixed terms with prior σ: a fixed term off by δp moves
    the estimate by ``S δp``, ``S = −N⁻¹ J_freeᵀ W J_fixed``."""
    F = np.zeros((8, 8))
    fixed = ~free
    P = np.diag([prior_sigma.get(REG_STATE_NAMES[k], 0.0) ** 2 for k in np.nonzero(fixed)[0]])
    if not np.any(P):
        return F
    Jf, Jc = J[:, :, free], J[:, :, fixed]
    S = -Ninv @ np.einsum("nip,nij,njq->pq", Jf, W, Jc)
    fi, ci = np.nonzero(free)[0], np.nonzero(fixed)[0]
    F[np.ix_(fi, fi)] = S @ P @ S.T
    F[np.ix_(fi, ci)] = S @ P
    F[np.ix_(ci, fi)] = P @ S.T
    F[np.ix_(ci, ci)] = P
    return F


def state_difference(a: RegistrationFit | FitState, b: RegistrationFit | FitState) -> np.ndarray:
    """(8,) registration-state increment taking ``b`` to ``a`` (see :data:`REG_STATE_NAMES`)."""
    d = np.zeros(8)
    d[:3] = matrix_to_rotvec(a.osk_to_oskm.R @ b.osk_to_oskm.R.T)
    d[3:6] = a.osk_to_oskm.t - b.osk_to_oskm.t
    d[6] = a.r_scale - b.r_scale
    d[7] = a.dr_mm - b.dr_mm
    return d


def design_from_manifest(manip) -> ArmDesign:
    """:class:`ArmDesign` from the manifest's ``manipulator`` block."""
    names = tuple(sorted(manip.marks_pskm_mm))
    return ArmDesign(names, np.asarray([manip.marks_pskm_mm[n].center for n in names], float),
                     np.asarray(manip.gzu_center_pskm_mm, float))


def load_pose_marks(marks_dir: Path, poses: Sequence, images: Mapping[str, Mapping[str, str]],
                    csv_of: Mapping[str, str] | None = None) -> list[PoseMarks]:
    """Read the marks CSVs of every registration pose from the marks folder.

    Parameters
    ----------
    marks_dir : Path
        The ``marks`` artifact folder.
    poses : the manifest's registration poses
    images : pose → side → relative image path (``Session.registration_images()``)
    csv_of : image path → CSV path inside the marks folder (``detections.json``); default
        ``<image path>.csv`` (SESSION_FORMAT.md)
    """
    out = []
    for p in poses:
        sides: dict[str, dict[str, MarkObs] | None] = {}
        for side in ("left", "right"):
            img = images[p.name][side]
            rel = (csv_of or {}).get(img, img + ".csv")
            path = marks_dir / rel
            sides[side] = read_marks_csv(path, f"marks/{rel}") if path.is_file() else None
        out.append(PoseMarks(p.name, Command(p.az_deg, p.r_mm, p.h_mm), sides["left"], sides["right"]))
    return out


@dataclass(frozen=True)
class FitOptions:
    """How the OSK → OSKM fit treats the radial terms (stage ``register_arm``'s parameters of the
    same names, where each is described)."""

    estimate_r_scale: bool = True
    estimate_dr: bool = True
    max_radial_sigma_mm: float = 5.0
    arm_sigma_mm: float = 0.0
    r_scale_prior_sigma: float = 0.003
    dr_prior_sigma_mm: float = 3.0


def fit_poses(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command],
              opts: FitOptions) -> tuple[RadialChoice, RegistrationFit]:
    """The OSK → OSKM fit with the radial terms the poses determine: a first adjustment with the
    terms asked for gives the variance factor (1 unless the χ² test rejects the detection σ), the
    terms are chosen on the σ the residuals support (:func:`choose_radial_terms`), then the fit
    with the fixed terms' priors as consider parameters.

    Parameters
    ----------
    gzu_osk : (P, 3) GZU centres from the marks, OSK, mm
    cov_osk : (P, 3, 3) their covariances, mm²
    commands : the P poses' commands (deg, mm)
    opts : FitOptions
    """
    first = fit_osk_to_oskm(gzu_osk, cov_osk, commands, RadialChoice(opts.estimate_r_scale, opts.estimate_dr),
                            opts.arm_sigma_mm)
    choice = choose_radial_terms(gzu_osk, cov_osk * first.variance_factor, commands, opts.estimate_r_scale,
                                 opts.estimate_dr, opts.max_radial_sigma_mm, opts.arm_sigma_mm)
    return choice, fit_osk_to_oskm(gzu_osk, cov_osk, commands, choice, opts.arm_sigma_mm,
                                   prior_sigma={"r_scale": opts.r_scale_prior_sigma, "dr_mm": opts.dr_prior_sigma_mm})


@dataclass(frozen=True)
class PosesFit:
    """:func:`fit_setting_aside`'s result: the poses kept (indices into the given ones), the radial
    terms chosen and the fit of the kept poses, and the pose set aside as ``(index, sigma0 with
    it, sigma0 without it)`` or None."""

    kept: list[int]
    choice: RadialChoice
    fit: RegistrationFit
    set_aside: tuple[int, float, float] | None


def fit_setting_aside(gzu_osk: np.ndarray, cov_osk: np.ndarray, commands: Sequence[Command], opts: FitOptions,
                      refused: Callable[[RegistrationFit], bool], bound: Callable[[int], float],
                      min_poses: int = 3) -> PosesFit:
    """:func:`fit_poses`, and when its fit would be ``refused`` (its sigma0), the same without the one
    pose whose GZU alone does not follow its command (:func:`odd_pose_out`; a command mistyped for
    that pose), if there is exactly one such pose.

    Parameters
    ----------
    gzu_osk, cov_osk, commands, opts : as :func:`fit_poses`
    refused : whether a fit is refused (``register_arm.fit_sigma0`` fails)
    bound : sigma0's acceptable level for a fit of ``dof`` degrees of freedom
    min_poses : fewest poses to keep
    """
    n = len(commands)
    choice, fit = fit_poses(gzu_osk, cov_osk, commands, opts)
    if not refused(fit):
        return PosesFit(list(range(n)), choice, fit, None)

    fits: dict[tuple[int, ...], tuple[RadialChoice, RegistrationFit]] = {}

    def without(keep: list[int]) -> RegistrationFit:
        fits[tuple(keep)] = fit_poses(gzu_osk[keep], cov_osk[keep], [commands[j] for j in keep], opts)
        return fits[tuple(keep)][1]

    odd = odd_pose_out(n, without, bound, min_poses)
    if odd is None:
        return PosesFit(list(range(n)), choice, fit, None)
    keep = [j for j in range(n) if j != odd[0]]
    return PosesFit(keep, *fits[tuple(keep)], (odd[0], float(fit.sigma0), odd[1]))


def odd_pose_out(n: int, fit_without: Callable[[list[int]], RegistrationFit], bound: Callable[[int], float],
                 min_poses: int = 3) -> tuple[int, float] | None:
    """The one pose whose GZU centre alone does not follow its command (a command mistyped for that
    pose): the pose without which the fit's sigma0 is within ``bound(dof)`` while without any other
    pose it is not; None when no pose, or more than one, does that (or too few poses would remain).

    Parameters
    ----------
    n : the number of poses fitted
    fit_without : the fit (:func:`fit_osk_to_oskm`, its radial terms chosen again) of the poses
        whose indices it is given
    bound : sigma0's acceptable level for a fit of ``dof`` degrees of freedom
    min_poses : fewest poses to keep

    Returns
    -------
    (index, sigma0 without it) or None
    """
    if n - 1 < min_poses:
        return None
    ok = []
    for i in range(n):
        f = fit_without([j for j in range(n) if j != i])
        if f.dof > 0 and np.isfinite(f.sigma0) and f.sigma0 <= bound(f.dof):
            ok.append((i, float(f.sigma0)))
    return ok[0] if len(ok) == 1 else None
