"""``targets.json`` (stage ``compute_targets``): sampling targets, their covariance, command
and reachability; and the coarse placement grid the report's target explorer reads."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import ArtifactModel, CommandRec, Mat, Num, Record, Vec2, Vec3


class Refinement(Record):
    ok: bool
    reason: Optional[str] = None
    shift_px: Num = None
    sigma_px: Num = None
    ncc: Num = None


class TargetCore(Record):
    """What both the refined result and the unrefined one (``raw``) hold."""

    xyz_bsk: Optional[Vec3] = None
    xyz_osk: Optional[Vec3] = None
    xyz_oskm: Optional[Vec3] = None
    cov_oskm: Optional[Mat] = None
    sigma_mm: Num = None
    cov_parts_oskm: Optional[dict[str, Mat]] = None
    command: Optional[CommandRec] = None
    reachable: Optional[bool] = None
    reason: Optional[str] = None
    placement_cov_oskm: Optional[Mat] = None
    placement_sigma_mm: Num = None
    placement_radius_3sigma_mm: Num = None
    """3·sqrt(trace(placement_cov_oskm)), mm: the predicted 3σ radius of the GZU placement;
    the ``target`` verdict compares it with ``requirements.target_error_mm``."""
    ray_gap_mm: Num = None
    pick_left: Optional[Vec2] = None
    pick_right: Optional[Vec2] = None


class Target(TargetCore):
    """One target (``source`` ``picks`` or ``dem``)."""

    source: str
    reachable: bool
    epipolar_residual_px: Num = None
    refinement: Optional[Refinement] = None
    refined: Optional[bool] = None
    flagged: Optional[str] = None
    x_oskm_picked: Num = None
    y_oskm_picked: Num = None
    dem_sigma_mm: Num = None
    verdict: Optional[str] = None
    """``pass`` / ``fail`` / ``unreachable`` (:func:`target_verdict`), written by compute_targets."""
    raw: Optional[TargetCore] = None


class KinematicCompensation(Record):
    """The radial terms the commands compensate: command r = (hypot(x, y) − dr_mm) / r_scale."""

    r_scale: float
    dr_mm: float


class PlacementGrid(Record):
    """Predicted placement of a DEM pick on a coarse OSKM grid (what a ``dem_picks.csv`` row
    at a node would get): nodes at ``origin_mm + step_mm·(col, row)`` (X along columns, Y
    along rows); ``null`` where the DEM has no height."""

    origin_mm: Vec2
    step_mm: float
    shape: list[int]
    radius_3sigma_mm: Mat
    sigma_z_mm: Mat
    chain_var_z_mm2: Optional[Mat] = None
    """Rig + registration part of the height variance at the node, mm²."""
    chain_trace_mm2: Optional[Mat] = None
    """Rig + registration part of the placement covariance's trace at the node, mm²; a
    point's radius is ``3·sqrt(chain_trace + s²)`` with its own height σ ``s``."""
    sigma_floor_mm: Num = None
    """The DEM's ``pick_sigma_floor_mm`` (``dem.json``): ``s = max(floor, terrain spread, DEM σ)``."""


class Targets(ArtifactModel):
    """``targets.json``."""

    path = "targets.json"
    targets: dict[str, Target]
    pick_sigma_px: Num = None
    kinematic_compensation: Optional[KinematicCompensation] = None
    placement_grid: Optional[PlacementGrid] = None
    requirement_mm: Num = None
    dem_sigma_floor_mm: Num = None
    """The least height σ (mm) a DEM pick got: the DEM's ``pick_sigma_floor_mm`` (``dem.json``, build_dem's
    parameter; the placement map ``dem/placement_3sigma.tif`` reads the same); None without a DEM."""


def target_verdict(t: Target, bound_mm: float) -> str:
    """The per-target verdict the ``target`` verdict is made of: ``pass`` when the target is
    reachable and its predicted 3σ placement radius is within ``bound_mm``; ``fail`` when
    reachable and outside or unknown; ``unreachable`` otherwise (not part of the verdict)."""
    if not t.reachable:
        return "unreachable"
    r = t.placement_radius_3sigma_mm
    return "pass" if r is not None and r <= bound_mm else "fail"


def overall_verdict(tg: dict[str, Target], bound_mm: float) -> str:
    """The stage's ``target`` verdict: pass when there is a reachable target and every
    reachable one passes (:func:`target_verdict`)."""
    v = [target_verdict(t, bound_mm) for t in tg.values()]
    reach = [x for x in v if x != "unreachable"]
    return "pass" if reach and all(x == "pass" for x in reach) else "fail"


__all__ = ["Targets", "Target", "TargetCore", "Refinement", "KinematicCompensation", "PlacementGrid",
           "target_verdict", "overall_verdict", "Any"]
