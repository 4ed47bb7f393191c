"""The arm's cylindrical kinematics in OSKM (SESSION_FORMAT.md, Frames).

Command ``(az_deg, r_mm, h_mm)`` puts the GZU centre at the OSKM point
``(r·sin az, r·cos az, h)``; azimuth is positive from +Y towards +X, i.e. a rotation
by −az about +Z.

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The manipulator's command (azimuth, radius, height) and its frames OSKM and PSKM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.photogrammetry.geometry import Transform, rot_z_deg


@dataclass(frozen=True)
class Command:
    """An arm command: azimuth (deg), radius (mm), height (mm)."""

    az_deg: float
    r_mm: float
    h_mm: float

    def to_json(self) -> dict[str, float]:
        return {"az_deg": float(self.az_deg), "r_mm": float(self.r_mm), "h_mm": float(self.h_mm)}


def command_to_oskm(cmd: Command) -> np.ndarray:
    """GZU centre (3,), mm, OSKM, of a command under nominal kinematics."""
    a = np.radians(cmd.az_deg)
    return np.array([cmd.r_mm * np.sin(a), cmd.r_mm * np.cos(a), cmd.h_mm])


def oskm_to_command(xyz: np.ndarray) -> Command:
    """Inverse kinematics: the command whose nominal GZU centre is ``xyz`` (3,), mm, OSKM."""
    x, y, z = (float(v) for v in np.asarray(xyz, float).reshape(3))
    return Command(float(np.degrees(np.arctan2(x, y))), float(np.hypot(x, y)), z)


def design_pskm_to_oskm(cmd: Command, gzu_center_pskm: np.ndarray) -> Transform:
    """The PSKM design pose for a command: rotated about Z by −az (so +Y is radial),
    placed so that ``gzu_center_pskm`` lands on the commanded GZU point."""
    R = rot_z_deg(-cmd.az_deg)
    t = command_to_oskm(cmd) - R @ np.asarray(gzu_center_pskm, float)
    return Transform(R, t, "pskm", "oskm")


def apply_radial_error(cmd: Command, r_scale: float, dr_mm: float) -> Command:
    """The command the arm actually realizes under a radial error ``r·r_scale + dr``."""
    return Command(cmd.az_deg, cmd.r_mm * r_scale + dr_mm, cmd.h_mm)


def invert_radial_error(cmd: Command, r_scale: float, dr_mm: float) -> Command:
    """The command to send so that the arm realizes ``cmd`` under ``r·r_scale + dr``."""
    return Command(cmd.az_deg, (cmd.r_mm - dr_mm) / r_scale, cmd.h_mm)
