"""``registration.json`` (stage ``register_arm``): OSK → OSKM, its σ, per-pose GZU residuals,
and the estimated radial kinematic error."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import (
    ArtifactModel,
    CommandRec,
    Mat,
    NamedMatrix,
    Num,
    Parameter,
    Record,
    RigidTransform,
    Vec3,
)


class KinematicError(Record):
    """The arm realizes ``r·r_scale + dr_mm`` (radial terms; 1 and 0 when fixed)."""

    r_scale: float = 1.0
    dr_mm: float = 0.0
    sigma_r_scale: Num = None
    sigma_dr_mm: Num = None
    estimated: dict[str, bool] = {}
    reason: dict[str, str] = {}


class Residual(Record):
    xyz: Vec3
    norm: float


class PoseRec(Record):
    """One registration pose: the command, the measured GZU centre and its residual (mm)."""

    name: str
    command: CommandRec
    used: bool = True
    reason: Optional[str] = None
    gzu_oskm_commanded: Optional[Vec3] = None
    gzu_osk: Optional[Vec3] = None
    gzu_osk_cov: Optional[Mat] = None
    gzu_oskm_realized: Optional[Vec3] = None
    residual_mm: Optional[Residual] = None
    marks_fit_rms_mm: Num = None
    marks_gap_px: Optional[list[Optional[float]]] = None
    marks_chi2: Num = None
    """χ² of the pose's marks against the design geometry in units of their σ (``marks_chi2_dof`` dof)."""
    marks_chi2_dof: Optional[int] = None
    marks_suspect: Optional[str] = None
    """The mark whose removal lowers ``marks_chi2`` most."""


class Jacobian(Record):
    rows: list[str]
    cols: list[str]
    matrix: Mat


class Registration(ArtifactModel):
    """``registration.json``."""

    path = "registration.json"
    osk_to_oskm: RigidTransform
    parameters: list[Parameter] = []
    covariance: Optional[NamedMatrix] = None
    state_covariance: Optional[NamedMatrix] = None
    state_covariance_marks: Optional[NamedMatrix] = None
    state_covariance_fixed: Optional[NamedMatrix] = None
    kinematic_error: KinematicError = KinematicError()
    poses: list[PoseRec] = []
    rms_mm: Num = None
    sigma0: Num = None
    dof: Optional[int] = None
    variance_factor: Num = None
    n_poses_used: Optional[int] = None
    rig_jacobian: Optional[Jacobian] = None
    dropped: Optional[dict[str, Any]] = None
