"""The orientation of the stereo rig from the test object with its slot checks (the paper's
joint adjustment, issue 20's "each image is what the manifest says"): what stage ``orient``
calls between reading the dots and writing ``orientation.json``.

PnP per calibration image from the nominal cameras (each image's dots must fit one pose:
``slot_checks.calibration_pnp``), each position's own stereo pose against the nominal rig (left
and right not swapped: ``slot_checks.stereo_vs_nominal``), the combined start, the joint
adjustment (:func:`pipeline.photogrammetry.adjustment.adjust`), then the rig must explain every
image together (``slot_checks.dot_fit``: no image of another position or session) and each
image's fit is compared with the others' (``slot_checks.image_fit``, warnings).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts.base import CheckRec
from pipeline.common.errors import StageFailure

from .adjustment import CAMERA_PARAMS, Adjustment, Flags, Observations, adjust
from .adjustment_start import PnpPose, initial_solution
from .checks import enforce
from .geometry import Camera, Transform
from .slot_checks import calibration_pnp, dot_fit, image_fit, image_rms, stereo_row, stereo_vs_nominal

__all__ = ["OrientOptions", "orient_rig", "stereo_rows"]


@dataclass(frozen=True)
class OrientOptions:
    """The adjustment's switches and the checks' levels (stage ``orient``'s parameters of the
    same names, where each is described)."""

    intrinsics: tuple[str, ...] = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
    fit_baseline: bool = True
    loss: str = "soft_l1"
    loss_scale: float = 3.0
    reject_k: float = 5.0
    swap_angle_deg: float = 30.0
    rel_rotation_deg: float = 15.0
    max_pnp_rms_px: float = 25.0
    dot_fit_k: float = 10.0
    dot_fit_warn_k: float = 4.0
    image_fit_warn_k: float = 3.0
    sigma_model: str = "scaled"


def orient_rig(obs: Observations, positions: Sequence[str], reference: str, nominal: Mapping[str, Camera],
               nominal_left_to_right: Transform, opts: OrientOptions, log: Callable[[str], None] | None = None
               ) -> tuple[Adjustment, dict[tuple[str, str], PnpPose], list[CheckRec]]:
    """PnP per image from the nominal cameras, the slot checks, then the joint adjustment.

    Parameters
    ----------
    obs : Observations
        The dot centres of every calibration image (px) with their σ and board coordinates (mm).
    positions : sequence of str
        The calibration positions, in the manifest's order.
    reference : str
        ``calibration.reference_position`` (its test-object frame is OSK).
    nominal : mapping side → Camera
        The manifest's nominal cameras (``left``, ``right``).
    nominal_left_to_right : Transform
        The manifest's nominal rig (left camera → right camera, mm).
    opts : OrientOptions
    log : callable, optional
        Progress lines of the adjustment.

    Returns
    -------
    Adjustment, dict (position, side) → PnpPose, list of CheckRec
        The adjustment, the PnP poses, the checks (PnP fit per image, stereo pose per position
        against the nominal rig, dot fit, residual RMS per image after the adjustment).

    Raises
    ------
    InputFileError
        Naming the images when a check fails (not what the manifest says: left and right swapped,
        an image of another position or session).
    StageFailure
        The start cannot be made or the adjustment diverges.
    """
    poses, checks = calibration_pnp(obs, positions, nominal, opts.max_pnp_rms_px)
    enforce(checks)
    for pos in positions:
        checks += enforce(stereo_vs_nominal(pos, poses[(pos, "left")].image, poses[(pos, "right")].image,
                                            poses[(pos, "left")].position_to_cam,
                                            poses[(pos, "right")].position_to_cam, nominal_left_to_right,
                                            opts.swap_angle_deg, opts.rel_rotation_deg))
    try:
        init = initial_solution(poses, nominal["left"], nominal["right"], list(positions), reference)
    except ValueError as exc:
        raise StageFailure("calibration/", str(exc)) from None
    flags = Flags(tuple(c for c in CAMERA_PARAMS if c in opts.intrinsics), opts.fit_baseline)
    adj = adjust(init, obs, positions, reference, flags, loss=opts.loss, loss_scale=opts.loss_scale,
                 reject_k=opts.reject_k, sigma_model=opts.sigma_model, log=log)
    if not np.isfinite(adj.sigma0):
        raise StageFailure("calibration/", "the adjustment diverged")
    rms = image_rms(adj.residuals_px, obs.image_index, len(obs.images))
    fits = image_fit(obs.images, rms, opts.image_fit_warn_k)
    checks += enforce([dot_fit(obs.images, rms, float(np.median(obs.sigma)), opts.dot_fit_k, opts.dot_fit_warn_k)])
    checks += fits
    return adj, poses, checks


def stereo_rows(adj: Adjustment, poses: Mapping[tuple[str, str], PnpPose], positions: Sequence[str],
                nominal_left_to_right: Transform) -> list[dict]:
    """Per position: its own PnP stereo pose against the nominal rig and the adjusted one (the
    report's table; ``slot_checks.stereo_row``)."""
    return [stereo_row(p, poses[(p, "left")].position_to_cam, poses[(p, "right")].position_to_cam,
                       nominal_left_to_right, adj.solution.left_to_right) for p in positions]

