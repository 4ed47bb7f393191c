"""Typed views of the orientation and registration outputs, read back from their files.

Downstream stages (registration, targets, DEM, LAZMA) read ``orientation.json`` and
``registration.json`` through these records only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.common.errors import InputFileError
from pipeline.artifacts import read_orientation, read_registration
from pipeline.artifacts.base import dump
from pipeline.photogrammetry.geometry import Camera, Transform


@dataclass(frozen=True)
class Rig:
    """The oriented stereo rig.

    Attributes
    ----------
    left, right : Camera
        Adjusted interior orientation.
    osk_to_left, osk_to_right : Transform
        Exterior orientation in the reference frame OSK.
    bsk_to_osk : Transform
        The basis frame in OSK.
    param_names : list of str
        Names of the adjusted parameters (``orientation.json: parameters``).
    covariance : (P, P) array or None
        Their covariance (units of ``parameters``), when written.
    """

    left: Camera
    right: Camera
    osk_to_left: Transform
    osk_to_right: Transform
    bsk_to_osk: Transform
    param_names: tuple[str, ...] = ()
    covariance: np.ndarray | None = None
    raw: dict[str, Any] | None = None

    @property
    def left_to_right(self) -> Transform:
        return self.osk_to_right @ self.osk_to_left.inverse()

    def camera(self, side: str) -> Camera:
        return self.left if side == "left" else self.right

    def osk_to(self, side: str) -> Transform:
        return self.osk_to_left if side == "left" else self.osk_to_right


def load_rig(path: Path, rel: str = "orientation.json") -> Rig:
    """The rig of ``orientation.json`` (read and checked by :func:`pipeline.artifacts.read_orientation`)."""
    o = read_orientation(path, rel)
    d = dump(o)
    try:
        def cam(side: str) -> Camera:
            c = dump(getattr(o.cameras, side))
            if c.get("width") is None and o.image_size:
                c["width"], c["height"] = o.image_size
            return Camera.from_json(c)
        return Rig(
            left=cam("left"), right=cam("right"),
            osk_to_left=Transform.from_json(d["osk_to_left"], "osk", "left", f"{rel}: osk_to_left"),
            osk_to_right=Transform.from_json(d["osk_to_right"], "osk", "right", f"{rel}: osk_to_right"),
            bsk_to_osk=Transform.from_json(d["bsk_to_osk"], "bsk", "osk", f"{rel}: bsk_to_osk"),
            param_names=tuple(p.name for p in o.parameters),
            covariance=None if o.covariance is None else np.asarray(o.covariance.matrix, float),
            raw=d,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(rel, f"malformed orientation ({exc})") from None


@dataclass(frozen=True)
class Registration:
    """The arm registration.

    Attributes
    ----------
    osk_to_oskm : Transform
    r_scale, dr_mm : float
        Estimated radial kinematic error (the arm realizes ``r·r_scale + dr_mm``); 1 and 0
        when fixed.
    covariance : (P, P) array or None
        Covariance of ``param_names`` (rotation vector in rad, translation in mm, then
        r_scale, dr_mm when estimated).
    """

    osk_to_oskm: Transform
    r_scale: float = 1.0
    dr_mm: float = 0.0
    param_names: tuple[str, ...] = ()
    covariance: np.ndarray | None = None
    raw: dict[str, Any] | None = None


def load_registration(path: Path, rel: str = "registration.json") -> Registration:
    """The registration of ``registration.json`` (:func:`pipeline.artifacts.read_registration`)."""
    g = read_registration(path, rel)
    d = dump(g)
    try:
        return Registration(
            osk_to_oskm=Transform.from_json(d["osk_to_oskm"], "osk", "oskm", f"{rel}: osk_to_oskm"),
            r_scale=float(g.kinematic_error.r_scale), dr_mm=float(g.kinematic_error.dr_mm),
            param_names=tuple(g.covariance.names) if g.covariance else (),
            covariance=None if g.covariance is None else np.asarray(g.covariance.matrix, float),
            raw=d,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(rel, f"malformed registration ({exc})") from None


# --------------------------------------------------------------------------- perturbations
# A standard "rig state" lets every downstream stage propagate the orientation covariance
# without knowing how `orient` parametrizes its adjustment: orient writes
# `rig_covariance: {names: RIG_STATE_NAMES, matrix: 30x30}` into orientation.json.

_CAM_STATE = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_POSE_STATE = ("rx", "ry", "rz", "tx", "ty", "tz")
RIG_STATE_NAMES: tuple[str, ...] = tuple(
    f"{side}.{n}" for side in ("left", "right") for n in _CAM_STATE + _POSE_STATE)
"""Rig state: per camera its interior orientation (px; distortion unitless), then a small
rotation δ (rad; ``R = exp([δ]×) @ R0`` of ``osk_to_<side>``) and a translation increment
(mm, added to ``t`` of ``osk_to_<side>``)."""

REG_STATE_NAMES: tuple[str, ...] = ("rx", "ry", "rz", "tx", "ty", "tz", "r_scale", "dr_mm")
"""Registration state: small rotation δ (rad; ``R = exp([δ]×) @ R0`` of ``osk_to_oskm``),
translation increment (mm), then the radial kinematic error terms."""


def _perturb_camera(cam: Camera, d: np.ndarray) -> Camera:
    return cam.with_params(fx=cam.fx + d[0], fy=cam.fy + d[1], cx=cam.cx + d[2], cy=cam.cy + d[3],
                           dist=cam.dist + d[4:9])


def _perturb_pose(T: Transform, d: np.ndarray) -> Transform:
    from pipeline.photogrammetry.geometry import rotvec_to_matrix
    return Transform(rotvec_to_matrix(d[:3]) @ T.R, T.t + d[3:6], T.src, T.dst)


def perturb_rig(rig: Rig, delta: np.ndarray) -> Rig:
    """The rig moved by a (30,) rig-state increment (see :data:`RIG_STATE_NAMES`).

    ``bsk_to_osk`` is recomputed from the perturbed cameras (BSK follows the cameras)."""
    from pipeline.photogrammetry.geometry import bsk_from_cameras
    delta = np.asarray(delta, float)
    n = len(_CAM_STATE) + len(_POSE_STATE)
    dl, dr = delta[:n], delta[n:]
    left, right = _perturb_camera(rig.left, dl), _perturb_camera(rig.right, dr)
    o2l = _perturb_pose(rig.osk_to_left, dl[len(_CAM_STATE):])
    o2r = _perturb_pose(rig.osk_to_right, dr[len(_CAM_STATE):])
    l2b = bsk_from_cameras(o2r @ o2l.inverse())
    bsk_to_osk = o2l.inverse() @ l2b.inverse()
    return Rig(left, right, o2l, o2r, bsk_to_osk, rig.param_names, rig.covariance, rig.raw)


def _state_covariance(raw: dict | None, where: str, key: str, names: tuple[str, ...]) -> np.ndarray | None:
    """A state covariance ``{names, matrix}`` stored under ``raw[key]``; None when absent.

    Its names must be ``names`` in that order (else :class:`InputFileError` at ``where: key``).
    """
    if raw is None or key not in raw:
        return None
    rc = raw[key]
    if tuple(rc["names"]) != names:
        raise InputFileError(f"{where}: {key}", f"names differ from the expected {len(names)} state names")
    return np.asarray(rc["matrix"], float)


def rig_state_covariance(rig: Rig) -> np.ndarray | None:
    """The (30, 30) rig-state covariance from ``orientation.json: rig_covariance``."""
    return _state_covariance(rig.raw, "orientation.json", "rig_covariance", RIG_STATE_NAMES)


def perturb_registration(reg: Registration, delta: np.ndarray) -> Registration:
    """The registration moved by a (8,) increment (see :data:`REG_STATE_NAMES`)."""
    delta = np.asarray(delta, float)
    return Registration(_perturb_pose(reg.osk_to_oskm, delta[:6]), reg.r_scale + delta[6],
                        reg.dr_mm + delta[7], reg.param_names, reg.covariance, reg.raw)


def registration_state_covariance(reg: Registration) -> np.ndarray | None:
    """The (8, 8) covariance from ``registration.json: state_covariance``."""
    return _state_covariance(reg.raw, "registration.json", "state_covariance", REG_STATE_NAMES)
