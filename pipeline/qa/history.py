"""Session history: has the camera rig or the arm changed since last time? (issue #16)

Every session re-estimates the rig, the arm's registration and its radial kinematic error,
each with a covariance (``orientation.json: rig_covariance``, ``registration.json``). This
module reads those records from several sessions' ``out/`` folders and, per parameter group,

* gives the value with its σ (a time series),
* tests whether two sessions differ beyond both covariances: ``d = x_b ⊖ x_a``,
  ``χ² = dᵀ (C_a + C_b)⁺ d`` with ``rank(C_a + C_b)`` degrees of freedom (the sessions'
  errors are independent: other images, other detections), flagged when its p-value is
  below the stated level,
* predicts what a flagged change does to a command: where the GZU would go at three
  working-area points if the older calibration were used with today's images.

Groups (their components and units):

``interior_left``, ``interior_right``
    fx, fy, cx, cy (px), k1, k2, p1, p2, k3 (unitless): a block of the rig-state covariance
    (the test-object positions and every other adjusted parameter marginalized out: the
    rig-state covariance is the full adjustment covariance propagated, Voronkov et al. 2018,
    DOI 10.21046/2070-7401-2018-15-6-180-187, eqs. for the bundle adjustment).
``relative_orientation``
    ``left_to_right``: small rotation (deg, ``R = exp([δ]×) R₀``, right-camera axes),
    translation (mm), and the baseline (mm; a function of the translation, so no extra
    degree of freedom).
``bsk_to_oskm``
    the cameras in the arm's frame, ``osk_to_oskm ∘ bsk_to_osk``: small rotation (deg, OSKM
    axes) and translation (mm). BSK→OSK and OSK→OSKM alone are not compared: the test object
    stands elsewhere in each session, which is no change of the rig. The covariance is
    propagated through the rig and the registration together (the registration is a function
    of the rig, :func:`pipeline.photogrammetry.propagation.chain_covariance`).
``kinematics``
    the arm's radial error ``r·r_scale + dr``: radial scale (``(r_scale − 1)`` in %) and
    ``dr`` (mm).
``dem_bias``
    mean of (dense DEM − manual point height) over the manual points (mm), σ = their
    standard deviation / √n; two sessions' biases are compared by Welch's t test (the σ are
    estimated from the points themselves, with n − 1 degrees of freedom each).

The functions are pure (records in, records out); :func:`load_record` reads one session.
"""
from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.common.distributions import chi2_sf, student_t_sf
from pipeline.common.errors import InputFileError, ManifestError
from pipeline.common.io import read_json
from pipeline.photogrammetry.geometry import Camera, Transform, bsk_from_cameras, matrix_to_rotvec, triangulate_pixels
from pipeline.photogrammetry.kinematics import apply_radial_error, command_to_oskm, invert_radial_error, oskm_to_command
from pipeline.photogrammetry.propagation import chain_covariance, chain_state
from pipeline.photogrammetry.rig import RIG_STATE_NAMES, Registration, Rig, load_registration, load_rig

__all__ = ["GROUPS", "GroupEstimate", "Calibration", "SessionRecord", "ChangeTest", "PairComparison",
           "DEFAULT_LEVEL", "parse_taken_at", "rig_groups", "rig_group_values", "load_record", "order_records",
           "group_difference",
           "change_test", "placement_change", "compare_pair", "history_summary", "working_points"]

DEFAULT_LEVEL = 0.01
"""Significance level of each group's change test (false-alarm probability per test)."""

GROUPS: dict[str, str] = {
    "interior_left": "interior orientation, left camera",
    "interior_right": "interior orientation, right camera",
    "relative_orientation": "relative orientation and baseline (left → right)",
    "bsk_to_oskm": "cameras in the arm's frame (BSK → OSKM)",
    "kinematics": "arm radial kinematic error",
    "dem_bias": "DEM bias against the manual points",
}
"""Group key → title, in report order."""

_CAM_LABELS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_CAM_UNITS = ("px", "px", "px", "px", "", "", "", "", "")
_POSE_LABELS = ("rx", "ry", "rz", "tx", "ty", "tz")
_POSE_UNITS = ("deg", "deg", "deg", "mm", "mm", "mm")


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class GroupEstimate:
    """One parameter group of one session.

    Attributes
    ----------
    group : str
        Key of :data:`GROUPS`.
    labels, units : tuple of str
        Component names and units (``deg``, ``mm``, ``px``, ``%``, ``""`` unitless).
    value : (K,) array
        Values in those units. For rotations: the rotation vector of the estimate (deg),
        for display only; differences use ``rotation`` (see :func:`group_difference`).
    cov : (K, K) array
        Covariance in those units² (rotations: of the small rotation ``δ``, deg²).
    rotation : (3, 3) array or None
        The estimated rotation of a pose group (``value[:3]`` ≈ its rotation vector).
    derived : int
        How many trailing components are functions of the others (the baseline of the
        relative orientation): shown and reported, left out of the χ² (they add no degree of
        freedom, and linearized at two sessions' estimates they would add a spurious one).
    """

    group: str
    labels: tuple[str, ...]
    units: tuple[str, ...]
    value: np.ndarray
    cov: np.ndarray
    rotation: np.ndarray | None = None
    derived: int = 0
    fixed: tuple[bool, ...] = ()
    """Per component: held at a prior value in this session rather than estimated (the arm's
    radial terms when the poses do not determine them); such a component is not compared."""
    sample_dof: float = 0.0
    """Degrees of freedom of the variance when it is estimated from this session's own scatter
    (the DEM bias: its points' standard error, ``n − 1``); 0 when the covariance is propagated.
    A one-component test of two such estimates is Welch's t test (:func:`change_test`)."""

    @property
    def sigma(self) -> np.ndarray:
        """(K,) standard deviations (units of ``value``)."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))


@dataclass(frozen=True)
class Calibration:
    """What a command needs from a session: cameras, rig, arm frame and radial error.

    Attributes
    ----------
    left, right : Camera
    left_to_right : Transform
    bsk_to_oskm : Transform
        The cameras in the arm's frame.
    r_scale, dr_mm : float
        Radial error, the arm realizes ``r·r_scale + dr_mm`` (mm).
    dem_bias_mm : float or None
        Mean dense-DEM minus manual-point height (mm).
    """

    left: Camera
    right: Camera
    left_to_right: Transform
    bsk_to_oskm: Transform
    r_scale: float
    dr_mm: float
    dem_bias_mm: float | None = None

    def oskm_to_left(self) -> Transform:
        """``oskm_to_left`` through BSK (BSK is fixed to the left camera and the baseline)."""
        return (self.bsk_to_oskm @ bsk_from_cameras(self.left_to_right)).inverse()

    def oskm_to_right(self) -> Transform:
        """``oskm_to_right = left_to_right ∘ oskm_to_left``."""
        return self.left_to_right @ self.oskm_to_left()


@dataclass(frozen=True)
class SessionRecord:
    """One session's calibration records.

    Attributes
    ----------
    path : str
        The session folder.
    session_id : str
    taken_at : datetime or None
        When the images were taken (``session.yaml: taken_at``), timezone-aware.
    groups : dict of str → GroupEstimate
        The groups this session has (``dem_bias`` is missing without ``dem/compare.json``).
    calibration : Calibration
    work_points : (3, 3) array
        Three representative working-area points (OSKM, mm), :func:`working_points`.
    """

    path: str
    session_id: str
    taken_at: dt.datetime | None
    groups: dict[str, GroupEstimate]
    calibration: Calibration
    work_points: np.ndarray


@dataclass(frozen=True)
class ChangeTest:
    """A χ² test of one group between two sessions.

    Attributes
    ----------
    group : str
    diff : (K,) array
        ``b ⊖ a`` in the group's units.
    sigma : (K,) array
        σ of each component of ``diff`` (from ``C_a + C_b``, inflated).
    chi2, dof, p_value : float, int, float
        ``dᵀ C⁺ d``, ``rank(C)``, ``P(χ²_dof > chi2)``.
    flagged : bool
        ``p_value < level``.
    top : int
        Index of the component with the largest ``|diff| / sigma``.
    line : str
        One line: what changed most, by how much, in physical units.
    """

    group: str
    labels: tuple[str, ...]
    units: tuple[str, ...]
    diff: np.ndarray
    sigma: np.ndarray
    chi2: float
    dof: int
    p_value: float
    level: float
    flagged: bool
    top: int
    line: str


@dataclass(frozen=True)
class PairComparison:
    """Every group's test between an older session ``a`` and a newer ``b``, and what the
    flagged changes do to a command.

    Attributes
    ----------
    a, b : str
        Session ids.
    kind : str
        ``consecutive`` or ``reference``.
    tests : dict of str → ChangeTest
    placement_mm : dict of str → (3, 3) array
        Per flagged group (and ``all`` when anything is flagged): the GZU placement change
        (OSKM dx, dy, dz, mm) at the three working points if ``a``'s values of that group
        (``all``: ``a``'s whole calibration) were used with ``b``'s images.
    """

    a: str
    b: str
    kind: str
    tests: dict[str, ChangeTest]
    placement_mm: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def flagged(self) -> list[str]:
        return [g for g, t in self.tests.items() if t.flagged]


# --------------------------------------------------------------------------- reading


def parse_taken_at(value: Any, where: str = "session.yaml: taken_at") -> dt.datetime | None:
    """An ISO 8601 time with a time zone (a string, or the datetime YAML made of it).

    Raises
    ------
    ManifestError
        Not ISO 8601, or without a time zone (``where`` names the field).
    """
    if value is None:
        return None
    if isinstance(value, dt.datetime):
        t = value
    elif isinstance(value, str):
        try:
            t = dt.datetime.fromisoformat(value.strip().replace("Z", "+00:00").replace("z", "+00:00"))
        except ValueError:
            raise ManifestError(where, f"{value!r} is not an ISO 8601 time") from None
    else:
        raise ManifestError(where, f"{value!r} is not an ISO 8601 time")
    if t.tzinfo is None or t.utcoffset() is None:
        raise ManifestError(where, f"{value!r} has no time zone")
    return t


def _deg(v: np.ndarray) -> np.ndarray:
    return np.degrees(np.asarray(v, float))


def _small_rotation_deg(R: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """δ (deg) with ``R = exp([δ]×) R0``."""
    return _deg(matrix_to_rotvec(R @ R0.T))


def _pose_group(group: str, T: Transform, cov6: np.ndarray) -> GroupEstimate:
    return GroupEstimate(group, _POSE_LABELS, _POSE_UNITS, np.concatenate([_deg(T.rotvec()), T.t]), cov6,
                         rotation=T.R.copy())


def _bsk_to_oskm(rig: Rig, reg: Registration) -> Transform:
    return reg.osk_to_oskm @ rig.bsk_to_osk


def _pose_vector(T: Transform, R0: np.ndarray) -> np.ndarray:
    return np.concatenate([_small_rotation_deg(T.R, R0), T.t])


def _interior(cam: Camera) -> np.ndarray:
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:5]])


def _chain_vector(rig: Rig, reg: Registration, l2r_R0: np.ndarray, b2o_R0: np.ndarray) -> np.ndarray:
    """(15,): left_to_right δ (deg), t (mm), baseline (mm); bsk_to_oskm δ (deg), t (mm); r_scale, dr (mm)."""
    l2r = rig.left_to_right
    return np.concatenate([_pose_vector(l2r, l2r_R0), [np.linalg.norm(l2r.t)],
                           _pose_vector(_bsk_to_oskm(rig, reg), b2o_R0), [reg.r_scale, reg.dr_mm]])


_KIN_SCALE = np.diag([100.0, 1.0])
"""(r_scale, dr_mm) → (radial scale in %, dr in mm)."""


def rig_group_values(rig: Rig, reg: Registration, covs: dict[str, np.ndarray] | None = None
                     ) -> dict[str, GroupEstimate]:
    """The rig and arm groups of one session from its estimates, with the covariances
    ``covs`` (group → (K, K); zeros when not given). See :func:`rig_groups`."""
    covs = covs or {}
    out: dict[str, GroupEstimate] = {}
    for side in ("left", "right"):
        g = f"interior_{side}"
        out[g] = GroupEstimate(g, _CAM_LABELS, _CAM_UNITS, _interior(rig.camera(side)),
                               covs.get(g, np.zeros((9, 9))))
    l2r, b2o = rig.left_to_right, _bsk_to_oskm(rig, reg)
    out["relative_orientation"] = GroupEstimate(
        "relative_orientation", _POSE_LABELS + ("baseline",), _POSE_UNITS + ("mm",),
        np.concatenate([_deg(l2r.rotvec()), l2r.t, [np.linalg.norm(l2r.t)]]),
        covs.get("relative_orientation", np.zeros((7, 7))), rotation=l2r.R.copy(), derived=1)
    out["bsk_to_oskm"] = _pose_group("bsk_to_oskm", b2o, covs.get("bsk_to_oskm", np.zeros((6, 6))))
    est = ((reg.raw or {}).get("kinematic_error") or {}).get("estimated") or {}
    out["kinematics"] = GroupEstimate("kinematics", ("radial_scale", "dr"), ("%", "mm"),
                                      np.array([(reg.r_scale - 1.0) * 100.0, reg.dr_mm]),
                                      covs.get("kinematics", np.zeros((2, 2))),
                                      fixed=(not est.get("r_scale", True), not est.get("dr_mm", True)))
    return out


def rig_groups(rig: Rig, reg: Registration) -> dict[str, GroupEstimate]:
    """The rig and arm groups of one session, with covariances propagated from
    ``rig_covariance`` and the registration (see module docstring): the interior blocks of
    the rig-state covariance, the rest through
    :func:`pipeline.photogrammetry.propagation.chain_covariance` (rig and registration
    perturbed together, ``δreg = G δrig`` plus the arm-mark noise).

    Raises
    ------
    InputFileError
        ``orientation.json`` has no ``rig_covariance`` (the history needs it).
    """
    state = chain_state(rig, reg)
    if state.rig_cov is None:
        raise InputFileError("orientation.json: rig_covariance", "missing (rerun orient)")
    C = state.rig_cov
    n = len(_CAM_LABELS) + len(_POSE_LABELS)
    if RIG_STATE_NAMES[0] != "left.fx" or RIG_STATE_NAMES[n] != "right.fx":
        raise InputFileError("orientation.json: rig_covariance", "unexpected rig-state layout")
    covs = {f"interior_{side}": C[k * n:k * n + 9, k * n:k * n + 9].copy() for k, side in enumerate(("left", "right"))}
    l2r_R0, b2o_R0 = rig.left_to_right.R, _bsk_to_oskm(rig, reg).R
    _, cc = chain_covariance(lambda r, g, _m: _chain_vector(r, g, l2r_R0, b2o_R0), rig, reg, np.zeros(0),
                             np.zeros((0, 0)), state)
    cov = cc.chain
    # the baseline is |t|: its row is u·C_t (u = t/|t|) exactly, so it adds no degree of freedom
    ro = cov[0:7, 0:7].copy()
    t = rig.left_to_right.t
    J = np.zeros((7, 6))
    J[:6, :6] = np.eye(6)
    J[6, 3:6] = t / np.linalg.norm(t)
    covs["relative_orientation"] = J @ ro[:6, :6] @ J.T
    covs["bsk_to_oskm"] = cov[7:13, 7:13].copy()
    covs["kinematics"] = _KIN_SCALE @ cov[13:15, 13:15] @ _KIN_SCALE
    return rig_group_values(rig, reg, covs)


def dem_bias_group(compare: dict[str, Any]) -> GroupEstimate | None:
    """The DEM bias from ``dem/compare.json`` (``dense_at_points.points``); None with < 3 points."""
    pts = (compare.get("dense_at_points") or {}).get("points") or {}
    d = np.array([float(p["dense_minus_point_mm"]) for p in pts.values()
                  if p.get("dense_minus_point_mm") is not None and math.isfinite(float(p["dense_minus_point_mm"]))])
    if d.size < 3:
        return None
    s = float(np.std(d, ddof=1) / math.sqrt(d.size))
    return GroupEstimate("dem_bias", ("bias",), ("mm",), np.array([float(np.mean(d))]), np.array([[s * s]]),
                         sample_dof=float(d.size - 1))


def working_points(manifest: dict[str, Any], compare: dict[str, Any] | None) -> np.ndarray:
    """Three representative working-area points (3, 3), OSKM mm: the near-left quarter point,
    the centre and the far-right quarter point of the survey's DEM window, at the median
    height of the manual points (−750 mm when there are none)."""
    dem = ((manifest.get("survey") or {}).get("dem") or {})
    x0, x1 = dem.get("x_mm", [-500.0, 500.0])
    y0, y1 = dem.get("y_mm", [400.0, 1200.0])
    z = -750.0
    pts = ((compare or {}).get("dense_at_points") or {}).get("points") or {}
    zs = [float(p["xyz_oskm"][2]) for p in pts.values() if "xyz_oskm" in p]
    if zs:
        z = float(np.median(zs))
    fr = ((0.25, 0.25), (0.5, 0.5), (0.75, 0.75))
    return np.array([[x0 + a * (x1 - x0), y0 + b * (y1 - y0), z] for a, b in fr])


def _read_manifest_raw(root: Path) -> dict[str, Any]:
    p = root / "session.yaml"
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError:
        raise ManifestError(str(p), "manifest is missing or unreadable") from None
    except yaml.YAMLError:
        raise ManifestError(str(p), "not valid YAML") from None
    if not isinstance(data, dict):
        raise ManifestError(str(p), "not a mapping")
    return data


def load_record(session: Path | str) -> SessionRecord:
    """Read one session's calibration records (``session.yaml``, ``out/orientation.json``,
    ``out/registration.json``, ``out/dem/compare.json`` when present).

    Raises
    ------
    ManifestError
        Unreadable manifest or malformed ``taken_at``.
    InputFileError
        A missing or malformed output (the session was not run through ``register_arm``).
    """
    root = Path(session)
    man = _read_manifest_raw(root)
    taken = parse_taken_at(man.get("taken_at"), f"{root / 'session.yaml'}: taken_at")
    out = root / "out"
    for rel in ("orientation.json", "registration.json"):
        if not (out / rel).is_file():
            raise InputFileError(str(out / rel), "missing (run the session through register_arm first)")
    rig = load_rig(out / "orientation.json", "orientation.json")
    reg = load_registration(out / "registration.json", "registration.json")
    groups = rig_groups(rig, reg)
    compare = read_json(out / "dem" / "compare.json", "dem/compare.json") if (out / "dem" / "compare.json").is_file() \
        else None
    bias = dem_bias_group(compare) if compare else None
    if bias is not None:
        groups["dem_bias"] = bias
    cal = Calibration(rig.left, rig.right, rig.left_to_right, _bsk_to_oskm(rig, reg), reg.r_scale, reg.dr_mm,
                      None if bias is None else float(bias.value[0]))
    return SessionRecord(str(root), str(man.get("id", root.name)), taken, groups, cal, working_points(man, compare))


def order_records(records: Sequence[SessionRecord]) -> list[SessionRecord]:
    """Sessions by ``taken_at`` when every one has it, else in the order given (stable)."""
    recs = list(records)
    if recs and all(r.taken_at is not None for r in recs):
        return sorted(recs, key=lambda r: r.taken_at)  # type: ignore[arg-type, return-value]
    return recs


# --------------------------------------------------------------------------- tests


def group_difference(a: GroupEstimate, b: GroupEstimate) -> np.ndarray:
    """``b ⊖ a`` (K,): component differences, rotations as the small rotation
    ``log(R_b R_aᵀ)`` (deg), so that it matches the covariances' ``δ``."""
    d = np.asarray(b.value, float) - np.asarray(a.value, float)
    if a.rotation is not None and b.rotation is not None:
        d[:3] = _small_rotation_deg(b.rotation, a.rotation)
    return d


def _fmt_value(v: float, unit: str) -> str:
    if unit in ("px", "mm", "%"):
        return f"{v:+.3f} {unit}"
    if unit == "deg":
        return f"{v:+.4f}°"
    return f"{v:+.2e}"


def welch_dof(a: GroupEstimate, b: GroupEstimate) -> float:
    """Welch–Satterthwaite degrees of freedom of ``var_a + var_b`` for a one-component group
    whose variances both come from the sessions' own scatter (``sample_dof`` > 0); ``inf`` when
    either is a propagated covariance (then the χ² test applies as it is)."""
    if not (a.sample_dof > 0 and b.sample_dof > 0):
        return math.inf
    va, vb = float(np.asarray(a.cov)[0, 0]), float(np.asarray(b.cov)[0, 0])
    den = va * va / a.sample_dof + vb * vb / b.sample_dof
    return (va + vb) ** 2 / den if den > 0 else math.inf


def change_test(a: GroupEstimate, b: GroupEstimate, level: float = DEFAULT_LEVEL,
                inflation: float = 1.0) -> ChangeTest:
    """χ² test of ``b ⊖ a`` against ``inflation² (C_a + C_b)``.

    The degrees of freedom are the rank of the combined covariance (parameters fixed in both
    sessions add none; ``derived`` components such as the baseline, and components ``fixed``
    at a prior in either session, are left out); the
    pseudo-inverse is taken on the correlation matrix, so components of any unit weigh alike.
    A one-component group whose variances are both estimated from the sessions' own scatter
    (``sample_dof``: the DEM bias) is tested with Welch's t (:func:`welch_dof`): with few
    points the normal test would flag an unchanged bias far more often than ``level``.

    Parameters
    ----------
    a, b : GroupEstimate
        The older and the newer session's estimates of one group.
    level : float
        Significance level (probability of flagging an unchanged group).
    inflation : float
        Variance-inflation factor on σ (1: the covariances as written).
    """
    d = group_difference(a, b)
    C = (np.asarray(a.cov, float) + np.asarray(b.cov, float)) * inflation ** 2
    s = np.sqrt(np.clip(np.diag(C), 0.0, None))
    live = s > 0
    tested = live.copy()
    if a.derived:
        tested[len(tested) - a.derived:] = False
    fixed = np.zeros(len(d), bool)
    for e in (a, b):
        if e.fixed:
            fixed |= np.asarray(e.fixed, bool)
    tested &= ~fixed
    live &= ~fixed
    dof, x2 = 0, 0.0
    if tested.any():
        sl = s[tested]
        R = C[np.ix_(tested, tested)] / np.outer(sl, sl)
        w, V = np.linalg.eigh(R)
        keep = w > 1e-9 * max(float(w.max()), 1e-300)
        z = V[:, keep].T @ (d[tested] / sl)
        x2 = float(np.sum(z * z / w[keep]))
        dof = int(keep.sum())
    p = chi2_sf(x2, dof) if dof else 1.0
    nu = welch_dof(a, b) if dof == 1 else math.inf
    if math.isfinite(nu):
        p = 2.0 * student_t_sf(math.sqrt(x2), nu)
    score = np.where(live, np.abs(d) / np.where(live, s, 1.0), 0.0)
    top = int(np.argmax(score))
    flagged = dof > 0 and p < level
    line = (f"{GROUPS.get(a.group, a.group)}: {'CHANGED' if flagged else 'no significant change'}; largest "
            f"{a.labels[top]} {_fmt_value(float(d[top]), a.units[top])} ({score[top]:.1f} σ); "
            f"χ² = {x2:.1f}, {dof} dof, p = {p:.2g}" + (f" (Welch t, {nu:.0f} dof)" if math.isfinite(nu) else ""))
    if fixed.any():
        names = ", ".join(a.labels[k] for k in np.nonzero(fixed)[0])
        line += f"; {names} held fixed (not determined) in a session: not compared"
    return ChangeTest(a.group, a.labels, a.units, d, s, x2, dof, p, level, flagged, top, line)


def _with_group(cal: Calibration, old: Calibration, group: str) -> Calibration:
    """``cal`` with one group's values taken from ``old`` (``all``: ``old`` itself)."""
    if group == "all":
        return old
    if group == "interior_left":
        return replace(cal, left=old.left)
    if group == "interior_right":
        return replace(cal, right=old.right)
    if group == "relative_orientation":
        return replace(cal, left_to_right=old.left_to_right)
    if group == "bsk_to_oskm":
        return replace(cal, bsk_to_oskm=old.bsk_to_oskm)
    if group == "kinematics":
        return replace(cal, r_scale=old.r_scale, dr_mm=old.dr_mm)
    if group == "dem_bias":
        return replace(cal, dem_bias_mm=old.dem_bias_mm)
    raise ValueError(f"unknown group {group!r}")


def placement_change(today: Calibration, used: Calibration, points: np.ndarray) -> np.ndarray:
    """GZU placement change (N, 3), OSKM mm, when ``used`` stands in for ``today``'s calibration.

    Each working point (N, 3), OSKM mm, is imaged with today's cameras; the pixel pair is
    triangulated with ``used``, turned into a command with ``used``'s radial error, and the arm
    realizes that command with today's radial error. With a DEM bias in both, the height of
    a target taken from the DEM moves by the bias change as well (a bias ``used`` believes
    in but today's DEM no longer has).
    """
    P = np.atleast_2d(np.asarray(points, float))
    o2l, o2r = today.oskm_to_left(), today.oskm_to_right()
    uvl = today.left.project(P, o2l)
    uvr = today.right.project(P, o2r)
    Q, _ = triangulate_pixels(uvl, uvr, used.left, used.right, used.oskm_to_left(), used.oskm_to_right())
    if today.dem_bias_mm is not None and used.dem_bias_mm is not None:
        Q = Q + np.array([0.0, 0.0, today.dem_bias_mm - used.dem_bias_mm])
    out = np.zeros_like(P)
    for k, q in enumerate(Q):
        cmd = invert_radial_error(oskm_to_command(q), used.r_scale, used.dr_mm)
        out[k] = command_to_oskm(apply_radial_error(cmd, today.r_scale, today.dr_mm)) - P[k]
    return out


def compare_pair(a: SessionRecord, b: SessionRecord, kind: str = "consecutive", level: float = DEFAULT_LEVEL,
                 inflation: float = 1.0) -> PairComparison:
    """Test every group both sessions have; placement changes of the flagged ones at ``b``'s
    working points (``a``'s calibration with ``b``'s images)."""
    tests = {g: change_test(a.groups[g], b.groups[g], level, inflation) for g in GROUPS
             if g in a.groups and g in b.groups}
    place: dict[str, np.ndarray] = {}
    flagged = [g for g, t in tests.items() if t.flagged]
    for g in flagged:
        place[g] = placement_change(b.calibration, _with_group(b.calibration, a.calibration, g), b.work_points)
    if flagged:
        place["all"] = placement_change(b.calibration, a.calibration, b.work_points)
    return PairComparison(a.session_id, b.session_id, kind, tests, place)


# --------------------------------------------------------------------------- summary


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def _pair_json(pc: PairComparison) -> dict[str, Any]:
    return {
        "a": pc.a, "b": pc.b, "kind": pc.kind, "flagged": pc.flagged,
        "tests": {g: {"chi2": _num(t.chi2), "dof": t.dof, "p_value": _num(t.p_value), "flagged": t.flagged,
                      "largest": {"component": t.labels[t.top], "change": _num(t.diff[t.top]),
                                  "unit": t.units[t.top], "sigma": _num(t.sigma[t.top])},
                      "diff": dict(zip(t.labels, (_num(v) for v in t.diff))), "line": t.line}
                  for g, t in pc.tests.items()},
        "placement_change_mm": {g: {"dxyz": np.round(v, 4).tolist(),
                                    "norm": np.round(np.linalg.norm(v, axis=1), 4).tolist()}
                                for g, v in pc.placement_mm.items()},
    }


def history_summary(records: Sequence[SessionRecord], reference: str | None = None, level: float = DEFAULT_LEVEL,
                    inflation: float = 1.0) -> tuple[dict[str, Any], list[PairComparison]]:
    """The JSON summary of a history and its comparisons.

    Parameters
    ----------
    records : the sessions, oldest first (see :func:`order_records`)
    reference : session id to compare every other session with (default: the first)
    level, inflation : see :func:`change_test`

    Raises
    ------
    ManifestError
        ``reference`` is none of the sessions' ids, or two sessions have one id.
    """
    recs = list(records)
    ids = [r.session_id for r in recs]
    for k, i in enumerate(ids):
        if i in ids[:k]:
            raise ManifestError(f"{recs[k].path}: id", f"session id {i!r} is also that of {recs[ids.index(i)].path}")
    ref_id = reference if reference is not None else (ids[0] if ids else None)
    if ref_id is not None and ref_id not in ids:
        raise ManifestError("--reference", f"{ref_id!r} is none of the sessions ({', '.join(ids)})")
    pairs = [compare_pair(recs[k], recs[k + 1], "consecutive", level, inflation) for k in range(len(recs) - 1)]
    if ref_id is not None:
        ref = recs[ids.index(ref_id)]
        for r in recs:
            if r.session_id == ref_id:
                continue
            a, b = (ref, r) if ids.index(ref_id) < ids.index(r.session_id) else (r, ref)
            pairs.append(compare_pair(a, b, "reference", level, inflation))
    series = {g: [{"session": r.session_id, "taken_at": r.taken_at.isoformat() if r.taken_at else None,
                   "value": dict(zip(e.labels, (_num(v) for v in e.value))),
                   "sigma": dict(zip(e.labels, (_num(v) for v in e.sigma)))}
                  for r in recs if (e := r.groups.get(g)) is not None] for g in GROUPS}
    summary = {
        "format": "stereo-history/1",
        "level": level, "variance_inflation": inflation,
        "ordered_by": "taken_at" if recs and all(r.taken_at for r in recs) else "given",
        "reference": ref_id,
        "sessions": [{"id": r.session_id, "path": r.path, "taken_at": r.taken_at.isoformat() if r.taken_at else None,
                      "work_points_oskm_mm": np.round(r.work_points, 2).tolist()} for r in recs],
        "groups": {g: {"title": t} for g, t in GROUPS.items()},
        "series": series,
        "pairs": [_pair_json(p) for p in pairs],
    }
    return summary, pairs
