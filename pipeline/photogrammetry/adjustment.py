"""The joint bundle adjustment of the stereo rig on the test object (the paper's orientation).

Unknowns (the paper's 23 + scale + self-calibration), in this order:

* relative orientation in BSK: 2 angles of the left camera (``left.phi``, ``left.kappa``:
  ``left_to_bsk.R = R_y(phi) @ R_z(kappa)``, which keeps the left optical axis in the
  BSK XZ plane as the BSK definition demands) and 3 of the right camera
  (``right.rx, ry, rz``: ``right_to_bsk.R = exp([δ]×) @ R0``);
* ``baseline_mm``: the right camera centre sits at ``(baseline, 0, 0)`` in BSK (the scale
  comes from the known dot pitch of the test object);
* ``bsk_to_osk``: 3 rotation increments (``exp([δ]×) @ R0``) and 3 translations (mm);
* each non-reference position ``<pos>_to_osk``: 3 + 3 likewise;
* per camera (switchable) ``fx, fy, cx, cy, k1, k2, p1, p2, k3``.

Observation model (collinearity, the paper's projection equations): a dot at board
``(u, v)`` → test-object frame of its position → OSK → BSK → camera → OpenCV pinhole +
Brown distortion → pixel. Residuals are normalized by the detection σ of each
observation; the a-posteriori variance factor σ0² rescales the covariance
``σ0² (JᵀJ)⁻¹``.

Rotation increments are re-centred at the solution before the covariance is taken, so
σ of a rotation is that of a small left-multiplied rotation about the estimate.

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The joint relative and exterior orientation from the test object at three positions
   (23 parameters, the baseline, self-calibration).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.optimize
import scipy.sparse

from pipeline.photogrammetry.geometry import Camera, Transform, matrix_to_rotvec
from pipeline.photogrammetry.variance_model import additive_variance, variance_components

CAMERA_PARAMS: tuple[str, ...] = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
SIDES: tuple[str, ...] = ("left", "right")


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Observations:
    """Image measurements of known object points.

    Attributes
    ----------
    xy : (N, 2) array, px
        Measured image positions (OpenCV pixel convention).
    sigma : (N,) array, px
        A-priori σ of each coordinate.
    X : (N, 3) array, mm
        The point in its position's test-object frame.
    position : (N,) int array
        Index into ``positions``.
    side : (N,) int array
        0 = left, 1 = right.
    label : tuple of str
        One label per observation (for rejection reasons), e.g. ``floor(3,4)``.
    images : tuple of str
        Per (position, side) the image path, index ``2·position + side``.
    """

    xy: np.ndarray
    sigma: np.ndarray
    X: np.ndarray
    position: np.ndarray
    side: np.ndarray
    label: tuple[str, ...]
    images: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def image_index(self) -> np.ndarray:
        """(N,) int: ``2·position + side``."""
        return 2 * self.position + self.side

    def subset(self, keep: np.ndarray) -> Observations:
        keep = np.asarray(keep, bool)
        return Observations(self.xy[keep], self.sigma[keep], self.X[keep], self.position[keep],
                            self.side[keep], tuple(l for l, k in zip(self.label, keep) if k), self.images)


@dataclass(frozen=True)
class RigSolution:
    """A rig in the adjustment's terms (all transforms in mm)."""

    left: Camera
    right: Camera
    left_to_bsk: Transform
    right_to_bsk: Transform
    bsk_to_osk: Transform
    positions_to_osk: dict[str, Transform]

    @property
    def baseline_mm(self) -> float:
        return float(self.right_to_bsk.t[0])

    @property
    def osk_to_left(self) -> Transform:
        return (self.bsk_to_osk @ self.left_to_bsk).inverse()

    @property
    def osk_to_right(self) -> Transform:
        return (self.bsk_to_osk @ self.right_to_bsk).inverse()

    @property
    def left_to_right(self) -> Transform:
        return self.right_to_bsk.inverse() @ self.left_to_bsk

    def camera(self, side: str) -> Camera:
        return self.left if side == "left" else self.right

    def osk_to(self, side: str) -> Transform:
        return self.osk_to_left if side == "left" else self.osk_to_right


@dataclass(frozen=True)
class Flags:
    """Which parameters are adjusted.

    Attributes
    ----------
    intrinsics : tuple of str
        Per-camera interior parameters adjusted (subset of :data:`CAMERA_PARAMS`).
    baseline : bool
        Adjust the baseline length (else it stays at its initial value).
    """

    intrinsics: tuple[str, ...] = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
    baseline: bool = True


# --------------------------------------------------------------------------- parametrization


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation vector (3,), rad → (3, 3) (Rodrigues; series near zero)."""
    w = np.asarray(w, float)
    th2 = float(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th2 < 1e-12:
        return np.eye(3) + K + 0.5 * K @ K
    th = np.sqrt(th2)
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th2 * K @ K


def left_rotation(phi: float, kappa: float) -> np.ndarray:
    """``left_to_bsk.R = R_y(phi) @ R_z(kappa)`` (rad): the left optical axis stays in BSK XZ."""
    cp, sp, ck, sk = np.cos(phi), np.sin(phi), np.cos(kappa), np.sin(kappa)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[ck, -sk, 0.0], [sk, ck, 0.0], [0.0, 0.0, 1.0]])
    return Ry @ Rz


def left_angles(R_left_to_bsk: np.ndarray) -> tuple[float, float]:
    """Inverse of :func:`left_rotation` (rad); the Y component of the optical axis is dropped."""
    z = R_left_to_bsk[:, 2]
    phi = float(np.arctan2(z[0], z[2]))
    Rz = left_rotation(phi, 0.0).T @ R_left_to_bsk
    kappa = float(np.arctan2(Rz[1, 0], Rz[0, 0]))
    return phi, kappa


@dataclass(frozen=True)
class Layout:
    """The parameter vector: names, and where each block sits.

    Rotations of the right camera, BSK→OSK and the positions are increments about the
    reference rotations ``R0`` held here.
    """

    names: tuple[str, ...]
    positions: tuple[str, ...]
    reference: str
    flags: Flags
    R0_right: np.ndarray
    R0_bsk: np.ndarray
    R0_pos: dict[str, np.ndarray]
    fixed_baseline: float
    fixed_cameras: tuple[Camera, Camera]
    index: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "index", {n: k for k, n in enumerate(self.names)})

    def block(self, prefix: str) -> list[int]:
        """Indices of the parameters whose names start with ``prefix`` (cached)."""
        cache = self.__dict__.setdefault("_blocks", {})
        if prefix not in cache:
            cache[prefix] = [k for n, k in self.index.items() if n.startswith(prefix)]
        return cache[prefix]


def make_layout(init: RigSolution, positions: Sequence[str], reference: str, flags: Flags) -> Layout:
    """The parameter layout with rotation increments centred at ``init``."""
    names = ["left.phi", "left.kappa", "right.rx", "right.ry", "right.rz"]
    if flags.baseline:
        names.append("baseline_mm")
    names += [f"bsk_to_osk.{c}" for c in ("rx", "ry", "rz", "tx", "ty", "tz")]
    others = [p for p in positions if p != reference]
    for p in others:
        names += [f"{p}_to_osk.{c}" for c in ("rx", "ry", "rz", "tx", "ty", "tz")]
    for side in SIDES:
        names += [f"{side}.{c}" for c in CAMERA_PARAMS if c in flags.intrinsics]
    return Layout(tuple(names), tuple(positions), reference, flags, init.right_to_bsk.R.copy(),
                  init.bsk_to_osk.R.copy(), {p: init.positions_to_osk[p].R.copy() for p in others},
                  init.baseline_mm, (init.left, init.right))


def pack(sol: RigSolution, lay: Layout) -> np.ndarray:
    """Parameter vector (P,) of a solution (rotation increments relative to the layout's R0)."""
    x = np.zeros(len(lay.names))
    ix = lay.index
    phi, kappa = left_angles(sol.left_to_bsk.R)
    x[ix["left.phi"]], x[ix["left.kappa"]] = phi, kappa
    x[[ix["right.rx"], ix["right.ry"], ix["right.rz"]]] = matrix_to_rotvec(sol.right_to_bsk.R @ lay.R0_right.T)
    if lay.flags.baseline:
        x[ix["baseline_mm"]] = sol.baseline_mm
    x[lay.block("bsk_to_osk.r")] = matrix_to_rotvec(sol.bsk_to_osk.R @ lay.R0_bsk.T)
    x[lay.block("bsk_to_osk.t")] = sol.bsk_to_osk.t
    for p, R0 in lay.R0_pos.items():
        T = sol.positions_to_osk[p]
        x[lay.block(f"{p}_to_osk.r")] = matrix_to_rotvec(T.R @ R0.T)
        x[lay.block(f"{p}_to_osk.t")] = T.t
    for side, cam in zip(SIDES, (sol.left, sol.right)):
        vals = _camera_vector(cam)
        for c, v in zip(CAMERA_PARAMS, vals):
            if c in lay.flags.intrinsics:
                x[ix[f"{side}.{c}"]] = v
    return x


def _camera_vector(cam: Camera) -> np.ndarray:
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist])


def unpack(x: np.ndarray, lay: Layout) -> RigSolution:
    """The solution for a parameter vector (P,)."""
    ix = lay.index
    L = left_rotation(x[ix["left.phi"]], x[ix["left.kappa"]])
    Rr = _rodrigues(x[[ix["right.rx"], ix["right.ry"], ix["right.rz"]]]) @ lay.R0_right
    b = x[ix["baseline_mm"]] if lay.flags.baseline else lay.fixed_baseline
    l2b = Transform(L, np.zeros(3), "left", "bsk")
    r2b = Transform(Rr, np.array([b, 0.0, 0.0]), "right", "bsk")
    b2o = Transform(_rodrigues(x[lay.block("bsk_to_osk.r")]) @ lay.R0_bsk, x[lay.block("bsk_to_osk.t")],
                    "bsk", "osk")
    pos = {lay.reference: Transform.identity(lay.reference, "osk")}
    for p, R0 in lay.R0_pos.items():
        pos[p] = Transform(_rodrigues(x[lay.block(f"{p}_to_osk.r")]) @ R0, x[lay.block(f"{p}_to_osk.t")],
                           p, "osk")
    cams = []
    for side, cam in zip(SIDES, lay.fixed_cameras):
        vals = _camera_vector(cam)
        for k, c in enumerate(CAMERA_PARAMS):
            if c in lay.flags.intrinsics:
                vals[k] = x[ix[f"{side}.{c}"]]
        cams.append(cam.with_params(fx=vals[0], fy=vals[1], cx=vals[2], cy=vals[3], dist=vals[4:9]))
    return RigSolution(cams[0], cams[1], l2b, r2b, b2o, pos)


# --------------------------------------------------------------------------- projection


def project_group(sol: RigSolution, X: np.ndarray, position: str, side: int) -> np.ndarray:
    """Pixels (N, 2) of object points (N, 3), mm, of one position seen by one camera."""
    T = sol.positions_to_osk[position]
    cam_to_bsk = sol.left_to_bsk if side == 0 else sol.right_to_bsk
    # position → OSK → BSK → camera, composed into one rigid map
    R = cam_to_bsk.R.T @ sol.bsk_to_osk.R.T @ T.R
    t = cam_to_bsk.R.T @ (sol.bsk_to_osk.R.T @ (T.t - sol.bsk_to_osk.t) - cam_to_bsk.t)
    Xc = X @ R.T + t
    return sol.camera(SIDES[side]).project_cam(Xc)


def _groups(obs: Observations) -> list[tuple[int, int, np.ndarray]]:
    """(position index, side, observation indices) per image with observations."""
    out = []
    img = obs.image_index
    for k in np.unique(img):
        out.append((int(k // 2), int(k % 2), np.flatnonzero(img == k)))
    return out


def _group_params(lay: Layout, position: str, side: int) -> list[int]:
    """Indices of the parameters one image's residuals depend on (the Jacobian's sparsity)."""
    s = SIDES[side]
    idx = lay.block("bsk_to_osk.") + lay.block(f"{s}.")
    if side == 1 and lay.flags.baseline:
        idx += lay.block("baseline_mm")
    if position != lay.reference:
        idx += lay.block(f"{position}_to_osk.")
    return sorted(set(idx))


def residuals(x: np.ndarray, lay: Layout, obs: Observations) -> np.ndarray:
    """Normalized residuals (2N,): (projection − measurement)/σ, x then y per observation."""
    sol = unpack(x, lay)
    r = np.empty((len(obs), 2))
    for p, s, idx in _groups(obs):
        r[idx] = project_group(sol, obs.X[idx], lay.positions[p], s) - obs.xy[idx]
    return (r / obs.sigma[:, None]).ravel()


def _skew3(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_jacobian(w: np.ndarray) -> np.ndarray:
    """The left Jacobian of :func:`_rodrigues` (3, 3): ``d exp([w]×) = [J dw]× exp([w]×)``
    (series near zero, where :func:`_rodrigues` takes its series too)."""
    w = np.asarray(w, float)
    th2 = float(w @ w)
    K = _skew3(w)
    if th2 < 1e-12:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    th = np.sqrt(th2)
    return np.eye(3) + (1 - np.cos(th)) / th2 * K + (th - np.sin(th)) / (th2 * th) * K @ K


def pixel_derivatives(Xc: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :meth:`Camera.project_cam` at points Xc (N, 3): d pixel / d Xc (N, 2, 3) and
    d pixel / d (fx, fy, cx, cy, k1, k2, p1, p2, k3) (N, 2, 9)."""
    k1, k2, p1, p2, k3 = cam.dist
    iz = 1.0 / Xc[:, 2]
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    cross = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y          # d xd / d y = d yd / d x
    dxx = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    dyy = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    A = np.empty((len(Xc), 2, 3))
    A[:, 0, 0] = cam.fx * dxx * iz
    A[:, 0, 1] = cam.fx * cross * iz
    A[:, 0, 2] = -cam.fx * (dxx * x + cross * y) * iz
    A[:, 1, 0] = cam.fy * cross * iz
    A[:, 1, 1] = cam.fy * dyy * iz
    A[:, 1, 2] = -cam.fy * (cross * x + dyy * y) * iz
    B = np.zeros((len(Xc), 2, 9))
    B[:, 0, 0], B[:, 1, 1], B[:, 0, 2], B[:, 1, 3] = xd, yd, 1.0, 1.0
    r4 = r2 * r2
    for c, f in ((4, r2), (5, r4), (8, r4 * r2)):
        B[:, 0, c], B[:, 1, c] = cam.fx * x * f, cam.fy * y * f
    B[:, 0, 6], B[:, 1, 6] = cam.fx * 2 * x * y, cam.fy * (r2 + 2 * y * y)
    B[:, 0, 7], B[:, 1, 7] = cam.fx * (r2 + 2 * x * x), cam.fy * 2 * x * y
    return A, B


def jacobian(x: np.ndarray, lay: Layout, obs: Observations) -> scipy.sparse.csr_matrix:
    """Jacobian (2N, P) of :func:`residuals`, as a sparse matrix (:func:`_dense_jacobian`'s)."""
    return scipy.sparse.csr_matrix(_dense_jacobian(x, lay, obs))


def _dense_jacobian(x: np.ndarray, lay: Layout, obs: Observations) -> np.ndarray:
    """Jacobian (2N, P) of :func:`residuals`, analytic: per image, the chain position → OSK → BSK →
    camera → pixel differentiated in closed form (rotation increments through the left Jacobian of
    the exponential map, :func:`exp_jacobian`; the Brown model's derivatives,
    :func:`pixel_derivatives`). The central differences it replaced (each parameter moved by
    :func:`_steps`) agree to 1e-8 of each column's scale, and took 11 ms a call on bench_small
    against 1 ms (issue 22); the problem is small (≈ 2·10³ × 40), where the exact trust-region
    solver converges in a few iterations and the iterative one does not."""
    sol = unpack(x, lay)
    ix = lay.index
    J = np.zeros((2 * len(obs), len(x)))
    Rb, tb = sol.bsk_to_osk.R, sol.bsk_to_osk.t
    Jb = exp_jacobian(x[lay.block("bsk_to_osk.r")])
    cols_b_r, cols_b_t = lay.block("bsk_to_osk.r"), lay.block("bsk_to_osk.t")
    phi, kappa = x[ix["left.phi"]], x[ix["left.kappa"]]
    cp, sp, ck, sk = np.cos(phi), np.sin(phi), np.cos(kappa), np.sin(kappa)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[ck, -sk, 0.0], [sk, ck, 0.0], [0.0, 0.0, 1.0]])
    dRy = np.array([[-sp, 0.0, cp], [0.0, 0.0, 0.0], [-cp, 0.0, -sp]])
    dRz = np.array([[-sk, -ck, 0.0], [ck, -sk, 0.0], [0.0, 0.0, 0.0]])
    right_r = [ix["right.rx"], ix["right.ry"], ix["right.rz"]]
    Jr = exp_jacobian(x[right_r])
    J3 = J.reshape(len(obs), 2, len(x))
    for p, s, idx in _groups(obs):
        position = lay.positions[p]
        T = sol.positions_to_osk[position]
        cam_to_bsk = sol.left_to_bsk if s == 0 else sol.right_to_bsk
        Rc, tc = cam_to_bsk.R, cam_to_bsk.t
        RX = obs.X[idx] @ T.R.T
        V = RX + T.t - tb                    # OSK, relative to the BSK origin
        W = V @ Rb - tc                      # BSK, relative to the camera centre
        Xc = W @ Rc                          # camera
        A, B = pixel_derivatives(Xc, sol.camera(SIDES[s]))
        RbRc = Rb @ Rc
        # d Xc / d parameter (rows of points) = source @ M, or a constant row, per pose parameter
        cols: list[int] = []
        lin: dict[str, list[np.ndarray]] = {"W": [], "V": [], "RX": []}
        lin_cols: dict[str, list[int]] = {"W": [], "V": [], "RX": []}
        const: list[np.ndarray] = []
        const_cols: list[int] = []
        if s == 0:
            lin["W"] += [dRy @ Rz, Ry @ dRz]
            lin_cols["W"] += [ix["left.phi"], ix["left.kappa"]]
        else:
            lin["W"] += [_skew3(Jr[:, i]) @ Rc for i in range(3)]          # (W × a) Rc
            lin_cols["W"] += right_r
            if lay.flags.baseline:
                const.append(-Rc[0])
                const_cols.append(ix["baseline_mm"])
        lin["V"] += [_skew3(Jb[:, i]) @ RbRc for i in range(3)]               # (V × a) Rb Rc
        lin_cols["V"] += cols_b_r
        const += [-RbRc[j] for j in range(3)]
        const_cols += cols_b_t
        if position != lay.reference:
            Jp = exp_jacobian(x[lay.block(f"{position}_to_osk.r")])
            lin["RX"] += [-_skew3(Jp[:, i]) @ RbRc for i in range(3)]        # (a × RX) Rb Rc
            lin_cols["RX"] += lay.block(f"{position}_to_osk.r")
            const += [RbRc[j] for j in range(3)]
            const_cols += lay.block(f"{position}_to_osk.t")
        src = {"W": W, "V": V, "RX": RX}
        parts = []
        for key, Ms in lin.items():
            if Ms:
                parts.append((src[key] @ np.hstack(Ms)).reshape(len(idx), len(Ms), 3))
                cols += lin_cols[key]
        if const:
            parts.append(np.broadcast_to(np.asarray(const), (len(idx), len(const), 3)))
            cols += const_cols
        dXc = np.concatenate(parts, axis=1)                                   # (n, K, 3)
        G = np.zeros((len(idx), 2, len(x)))
        G[:, :, cols] = np.matmul(A, dXc.transpose(0, 2, 1))                  # (n, 2, K)
        side = SIDES[s]
        ks = [c_i for c_i, c in enumerate(CAMERA_PARAMS) if c in lay.flags.intrinsics]
        G[:, :, [ix[f"{side}.{CAMERA_PARAMS[c]}"] for c in ks]] = B[:, :, ks]
        J3[idx] = G / obs.sigma[idx][:, None, None]
    return J


def _steps(x: np.ndarray, lay: Layout) -> np.ndarray:
    """Finite-difference steps: 1e-7 rad for angles, 1e-5 mm, 1e-4 px, 1e-7 for distortion."""
    h = np.empty(len(x))
    for k, n in enumerate(lay.names):
        leaf = n.split(".")[-1]
        if leaf in ("phi", "kappa", "rx", "ry", "rz"):
            h[k] = 1e-7
        elif leaf in ("fx", "fy", "cx", "cy"):
            h[k] = 1e-4
        elif leaf in ("k1", "k2", "p1", "p2", "k3"):
            h[k] = 1e-7
        else:
            h[k] = 1e-5
    return h


# --------------------------------------------------------------------------- solving


@dataclass(frozen=True)
class Rejection:
    """An observation dropped by the adjustment, with the reason."""

    image: str
    label: str
    residual_px: float
    reason: str


@dataclass(frozen=True)
class Adjustment:
    """The result of :func:`adjust`.

    Attributes
    ----------
    solution : RigSolution
    layout : Layout
        Centred at the solution (rotation increments 0).
    x : (P,) array
        Parameter vector at the solution in ``layout``.
    covariance : (P, P) array
        ``σ0² (JᵀJ)⁻¹``, units of the parameters (rad, mm, px).
    sigma0 : float
        A-posteriori standard deviation of unit weight.
    inliers : (N,) bool
        Observations kept.
    residuals_px : (N, 2) array
        Projection − measurement at the solution, px, for every observation.
    rejections : list of Rejection
    iterations : int
        Function evaluations over all passes.
    tau_px : float
        The additive variance component (px) added to the detection σ.
    sigma_scale : float
        The factor a of the detection variances (``a·σ_i² + τ²``; 1 for the additive model).
    """

    solution: RigSolution
    layout: Layout
    x: np.ndarray
    covariance: np.ndarray
    sigma0: float
    inliers: np.ndarray
    residuals_px: np.ndarray
    rejections: list[Rejection]
    iterations: int
    tau_px: float = 0.0
    sigma_scale: float = 1.0

    @property
    def sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    def correlations(self) -> np.ndarray:
        s = self.sigmas
        s = np.where(s > 0, s, 1.0)
        return self.covariance / np.outer(s, s)


def _solve(x0: np.ndarray, lay: Layout, obs: Observations, loss: str, f_scale: float,
           max_nfev: int) -> scipy.optimize.OptimizeResult:
    return scipy.optimize.least_squares(
        residuals, x0, jac=_dense_jacobian, args=(lay, obs), method="trf", loss=loss, f_scale=f_scale,
        x_scale="jac", tr_solver="exact", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev)


def robust_scale(r: np.ndarray) -> float:
    """1.4826·median |r| (a robust σ of normalized residuals), floored at 1e-9."""
    return max(1.4826 * float(np.median(np.abs(r))), 1e-9)


def adjust(init: RigSolution, obs: Observations, positions: Sequence[str], reference: str, flags: Flags,
           loss: str = "soft_l1", loss_scale: float = 3.0, reject_k: float = 5.0, max_rounds: int = 4,
           max_nfev: int = 200, variance_component: bool = True, sigma_model: str = "scaled",
           log: Callable[[str], None] | None = None) -> Adjustment:
    """Joint adjustment: robust LM, then rejection of > ``reject_k``·σ outliers and re-solve.

    Parameters
    ----------
    init : RigSolution
        Starting values (PnP-based, see :func:`initial_solution`).
    obs : Observations
    positions, reference : the calibration positions and the reference one (OSK).
    flags : Flags
    loss : str
        scipy robust loss for the robust passes (``soft_l1``, ``huber``, ``cauchy``, ``linear``).
    loss_scale : float
        Its scale in robust σ of the normalized residuals.
    reject_k : float
        Rejection bound in σ (σ0·σ_i) on the 2-D residual norm, per observation.
    max_rounds : int
        Rejection rounds.
    variance_component : bool
        Re-weight with ``σ_i² + τ²``, τ (px) estimated so that σ0 = 1: a detector's σ from
        its own fit residuals misses errors its model cannot see (sampling, aliasing), and
        weighting by it alone over-trusts the dots with the smallest fit residuals.
    sigma_model : str
        With ``variance_component``: ``additive`` (σ_i² + τ², τ from σ0 = 1) or ``scaled``
        (a·σ_i² + τ², a and τ by maximum likelihood on the residuals, see
        :func:`~pipeline.photogrammetry.variance_model.variance_components`: the data say how
        much of the detector's σ carries information).

    Returns
    -------
    Adjustment
    """
    lay = make_layout(init, positions, reference, flags)
    x = pack(init, lay)
    obs0 = obs
    keep = np.ones(len(obs), bool)
    nfev = 0
    # robust passes: the scale follows the residuals as they shrink
    for _ in range(3):
        sub = obs.subset(keep)
        s = robust_scale(residuals(x, lay, sub))
        res = _solve(x, lay, sub, loss, loss_scale * s, max_nfev)
        x, nfev = res.x, nfev + res.nfev
        if log:
            log(f"robust pass: scale {s:.3g}, cost {res.cost:.6g}, nfev {res.nfev}")
        if robust_scale(res.fun) > 0.7 * s:
            break
    tau, a = 0.0, 1.0
    if sigma_model not in ("additive", "scaled"):
        raise ValueError(f"unknown sigma_model {sigma_model!r}")

    def reweight(x: np.ndarray, keep: np.ndarray) -> tuple[Observations, float, float]:
        """Variance components on ``keep``: σ_i² + τ² with τ such that σ0 = 1 (additive), or
        a·σ_i² + τ² by maximum likelihood (scaled). Returns (observations, τ, a)."""
        px = residuals(x, lay, obs).reshape(-1, 2) * obs.sigma[:, None]
        if sigma_model == "scaled":
            a, t = variance_components(px[keep], obs0.sigma[keep], len(x))
        else:
            a, t = 1.0, additive_variance(px[keep], obs0.sigma[keep], len(x))
        return replace(obs0, sigma=np.sqrt(a * obs0.sigma ** 2 + t * t)), t, a

    if variance_component:
        # first on the residuals the robust passes leave below 5 robust σ
        r = residuals(x, lay, obs).reshape(-1, 2)
        core = np.hypot(r[:, 0], r[:, 1]) <= 5 * robust_scale(r.ravel())
        obs, tau, a = reweight(x, core)
    rej: dict[int, Rejection] = {}
    for _ in range(max_rounds):
        sub = obs.subset(keep)
        res = _solve(x, lay, sub, "linear", 1.0, max_nfev)
        x, nfev = res.x, nfev + res.nfev
        if variance_component:
            obs, tau, a = reweight(x, keep)
        r = residuals(x, lay, obs).reshape(-1, 2)
        n_p = len(x)
        dof = max(2 * int(keep.sum()) - n_p, 1)
        s0 = float(np.sqrt(np.sum(r[keep] ** 2) / dof))
        norm = np.hypot(r[:, 0], r[:, 1])
        # a 2-D normal residual norm has a Rayleigh law: P(|r| > k σ) = exp(−k²/2)
        bad = keep & (norm > reject_k * s0)
        if log:
            log(f"linear pass: sigma0 {s0:.3g}, tau {tau:.3g} px, a {a:.3g}, {int(bad.sum())} new outliers")
        if not np.any(bad):
            break
        px = r * obs.sigma[:, None]
        for k in np.flatnonzero(bad):
            rej[int(k)] = Rejection(obs.images[obs.image_index[k]], obs.label[k], float(np.hypot(*px[k])),
                                    f"residual {np.hypot(*px[k]):.3f} px > {reject_k:g}σ "
                                    f"(σ = {s0 * obs.sigma[k]:.3f} px)")
        keep &= ~bad
    if variance_component:
        res = _solve(x, lay, obs.subset(keep), "linear", 1.0, max_nfev)
        x, nfev = res.x, nfev + res.nfev
    sol = unpack(x, lay)
    # re-centre the rotation increments at the solution and take the covariance there
    lay = make_layout(sol, positions, reference, flags)
    x = pack(sol, lay)
    sub = obs.subset(keep)
    J = jacobian(x, lay, sub).toarray()
    r_in = residuals(x, lay, sub)
    dof = max(r_in.size - len(x), 1)
    s0 = float(np.sqrt(np.sum(r_in ** 2) / dof))
    cov = s0 ** 2 * _inverse_normal(J)
    r_all = residuals(x, lay, obs).reshape(-1, 2) * obs.sigma[:, None]
    return Adjustment(sol, lay, x, cov, s0, keep, r_all, [rej[k] for k in sorted(rej)], nfev, tau, a)


def _inverse_normal(J: np.ndarray) -> np.ndarray:
    """(JᵀJ)⁻¹ via SVD of the column-scaled J (well conditioned for mixed units)."""
    scale = np.linalg.norm(J, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    U, s, Vt = np.linalg.svd(J / scale, full_matrices=False)
    tol = s.max() * 1e-12
    inv = (Vt.T / np.where(s > tol, s ** 2, np.inf)) @ Vt
    return inv / np.outer(scale, scale)


# --------------------------------------------------------------------------- initial values


def rig_state_function(lay: Layout, x: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """g(x') → (30,) rig state (pipeline.photogrammetry.rig.RIG_STATE_NAMES) of x' relative to x.

    Per camera: fx, fy, cx, cy, k1, k2, p1, p2, k3 (absolute values), then the small
    rotation δ with ``R' = exp([δ]×) R`` of ``osk_to_<side>`` (rad) and ``t' − t`` (mm).
    """
    ref = unpack(x, lay)
    refs = {s: ref.osk_to(s) for s in SIDES}

    def g(xp: np.ndarray) -> np.ndarray:
        sol = unpack(xp, lay)
        out = []
        for s in SIDES:
            T = sol.osk_to(s)
            out += list(_camera_vector(sol.camera(s)))
            out += list(_small_rotvec(T.R @ refs[s].R.T))
            out += list(T.t - refs[s].t)
        return np.asarray(out)

    return g


def _small_rotvec(R: np.ndarray) -> np.ndarray:
    """:func:`~pipeline.photogrammetry.geometry.matrix_to_rotvec` of a rotation within 0.1 rad of
    the identity (the rig state's increments about the reference; scipy's for others) in closed
    form: ``(R − Rᵀ)/2 = sin θ/θ [w]×`` (scipy's ``Rotation`` took most of ``rig_covariance``)."""
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = float(np.sqrt(v @ v))
    if s > 0.1 or np.trace(R) < 1.0:
        return matrix_to_rotvec(R)
    if s < 1e-8:
        return v                        # θ/sin θ − 1 < 2e-17
    return v * (np.arcsin(s) / s)


def rig_covariance(adj: Adjustment) -> np.ndarray:
    """(30, 30) covariance of the rig state (see :func:`rig_state_function`).

    Its Jacobian by central differences where a parameter moves a camera's pose in OSK (the
    rig's rotations, the baseline, BSK → OSK); the columns of the other parameters are known
    exactly: an interior parameter is its own rig-state component (1), a position's pose moves
    no camera (0). The differences gave those to 1e-9 in 3× the time (issue 22)."""
    lay, x = adj.layout, adj.x
    g = rig_state_function(lay, x)
    g0 = g(x)
    steps = _steps(x, lay)
    state_of = {f"{side}.{c}": 15 * k + j for k, side in enumerate(SIDES) for j, c in enumerate(CAMERA_PARAMS)}
    G = np.zeros((g0.size, x.size))
    for k, n in enumerate(lay.names):
        if n in state_of:
            G[state_of[n], k] = 1.0
        elif n.split(".")[0].endswith("_to_osk") and not n.startswith("bsk_to_osk."):
            continue
        else:
            xp, xm = x.copy(), x.copy()
            xp[k] += steps[k]
            xm[k] -= steps[k]
            G[:, k] = (g(xp) - g(xm)) / (2 * steps[k])
    return G @ adj.covariance @ G.T


# --------------------------------------------------------------------------- reporting


ANGLE_LEAVES = ("phi", "kappa", "rx", "ry", "rz")


def reporting_scale(names: Sequence[str]) -> np.ndarray:
    """Per parameter: factor from adjustment units (rad) to reporting units (deg)."""
    return np.array([np.degrees(1.0) if n.split(".")[-1] in ANGLE_LEAVES else 1.0 for n in names])


def parameter_table(adj: Adjustment) -> list[dict[str, object]]:
    """``[{name, value, sigma, unit}]`` in the spec's units (deg, mm, px).

    Rotation parameters: ``value`` is the component of the absolute rotation vector
    (deg) of that rotation (``right_to_bsk``, ``bsk_to_osk``, ``<pos>_to_osk``); ``sigma``
    is that of the small rotation left-multiplied at the estimate (deg)."""
    lay, sol = adj.layout, adj.solution
    absolute: dict[str, np.ndarray] = {"right": matrix_to_rotvec(sol.right_to_bsk.R),
                                       "bsk_to_osk": matrix_to_rotvec(sol.bsk_to_osk.R)}
    for p, T in sol.positions_to_osk.items():
        absolute[f"{p}_to_osk"] = matrix_to_rotvec(T.R)
    scale = reporting_scale(lay.names)
    out = []
    for k, n in enumerate(lay.names):
        head, leaf = n.rsplit(".", 1) if "." in n else ("", n)
        v = float(adj.x[k])
        if leaf in ("rx", "ry", "rz") and head in absolute:
            v = float(absolute[head]["xyz".index(leaf[1])])
        unit = ("deg" if leaf in ANGLE_LEAVES else "mm" if leaf in ("tx", "ty", "tz") or n == "baseline_mm"
                else "px" if leaf in ("fx", "fy", "cx", "cy") else "1")
        out.append({"name": n, "value": v * scale[k], "sigma": float(adj.sigmas[k] * scale[k]), "unit": unit})
    return out


def reporting_covariance(adj: Adjustment) -> np.ndarray:
    s = reporting_scale(adj.layout.names)
    return adj.covariance * np.outer(s, s)
