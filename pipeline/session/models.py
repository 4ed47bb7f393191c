"""The manifest's schema (``session.yaml``, SESSION_FORMAT.md): strict pydantic models, one per
block, and the limits the loader applies. :func:`pipeline.session.manifest.load_session` is the
entry point; these models are what it returns in ``Session.manifest``."""

from __future__ import annotations

import datetime
import math
import re
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.kinematics import Command

MANIFEST = "session.yaml"
INPUT_FOLDERS = ("calibration", "registration", "survey", "lazma")
ID_RE = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
MAX_MANIFEST_BYTES = 1_000_000      # a manifest is a few kB
MAX_YAML_NODES = 200_000            # nodes after expanding aliases (refuses "billion laughs")
MAX_DESCRIPTION = 20_000
MAX_CAMERA_SIDE = 16384             # pixels; the images' header limit is pipeline.common.images.MAX_PIXELS
MIN_DEM_SIDE = 2                    # survey.dem: cells along X and Y (slopes need two)
MAX_DEM_CELLS = 50_000_000          # survey.dem: a typo must not exhaust memory (build_dem has a stricter max_cells)
MAX_PSKM_MM = 10_000.0             # marks and GZU on the arm's last link: within 10 m of PSKM
MAX_CSV_BYTES = 20_000_000
MAX_CSV_ROWS = 100_000

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Model(BaseModel):
    """Strict: no type coercion, no NaN/inf, unknown keys refused unless they start with ``x_``."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _drop_extensions(cls, data: Any) -> Any:
        if isinstance(data, dict):
            return {k: v for k, v in data.items()
                    if not (isinstance(k, str) and k.startswith("x_") and k not in cls.model_fields)}
        return data


# --------------------------------------------------------------------------- schema


class CameraSpec(_Model):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    dist: Annotated[list[float], Field(min_length=4, max_length=5)] = [0.0] * 5

    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy, np.asarray(self.dist))


class Cameras(_Model):
    left: CameraSpec
    right: CameraSpec


class TransformSpec(_Model):
    R: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    t: Vec3

    @model_validator(mode="after")
    def _rotation(self) -> TransformSpec:
        R = np.asarray(self.R, float)
        if np.abs(R).max() > 1 + 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise ValueError("R is not a rotation matrix (orthonormal, det +1, tolerance 1e-6)")
        return self


class RigNominal(_Model):
    left_to_right: TransformSpec


class Dots(_Model):
    pitch_mm: float = Field(gt=0)
    first_mm: Vec2
    count: Annotated[list[int], Field(min_length=2, max_length=2)]
    diameter_mm: float = Field(gt=0)

    @field_validator("count")
    @classmethod
    def _positive(cls, v: list[int]) -> list[int]:
        if min(v) < 1:
            raise ValueError("dot counts must be >= 1")
        return v


class MarkerSpec(_Model):
    id: int = Field(ge=0)
    center_mm: Vec2
    size_mm: float = Field(gt=0)
    rotation_deg: float = 0.0


class Aruco(_Model):
    dictionary: str
    markers: list[MarkerSpec]


class Board(_Model):
    name: str = Field(min_length=1)
    origin_mm: Vec3
    u_axis: Vec3
    v_axis: Vec3
    size_mm: Vec2
    dots: Dots
    aruco: Aruco

    @model_validator(mode="after")
    def _orthonormal(self) -> Board:
        u, v = np.asarray(self.u_axis), np.asarray(self.v_axis)
        if abs(math.hypot(*u) - 1) > 1e-6 or abs(math.hypot(*v) - 1) > 1e-6 or abs(u @ v) > 1e-6:
            raise ValueError("u_axis and v_axis must be orthonormal (tolerance 1e-6)")
        return self

    def dot_grid_mm(self) -> np.ndarray:
        """(count_v, count_u, 2) board (u, v) of every dot, mm; index [j, i]."""
        i = np.arange(self.dots.count[0])
        j = np.arange(self.dots.count[1])
        uu = self.dots.first_mm[0] + self.dots.pitch_mm * i
        vv = self.dots.first_mm[1] + self.dots.pitch_mm * j
        U, V = np.meshgrid(uu, vv)
        return np.stack([U, V], axis=-1)

    def board_to_object(self, uv: np.ndarray) -> np.ndarray:
        """Board plane coordinates (N, 2), mm → test-object frame (N, 3), mm."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        return (np.asarray(self.origin_mm) + uv[:, :1] * np.asarray(self.u_axis)
                + uv[:, 1:2] * np.asarray(self.v_axis))

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the printed side (u × v), test-object frame."""
        return np.cross(self.u_axis, self.v_axis)


class TestObject(_Model):
    boards: Annotated[list[Board], Field(min_length=1)]


class ArmMark(_Model):
    id: int = Field(ge=0)
    center: Vec3
    normal: Vec3
    up: Vec3
    size_mm: float = Field(gt=0)


class Limits(_Model):
    az_deg: Vec2
    r_mm: Vec2
    h_mm: Vec2


class Manipulator(_Model):
    marks_pskm_mm: dict[str, ArmMark]
    dictionary: str
    gzu_center_pskm_mm: Vec3
    gzu_top_pskm_mm: Vec3
    limits: Limits

    @field_validator("marks_pskm_mm")
    @classmethod
    def _three(cls, v: dict[str, ArmMark]) -> dict[str, ArmMark]:
        if len(v) < 3:
            raise ValueError("at least three marks are needed")
        return v


class CalibrationSpec(_Model):
    positions: Annotated[list[str], Field(min_length=1)]
    reference_position: str

    @model_validator(mode="after")
    def _ref(self) -> CalibrationSpec:
        if self.reference_position not in self.positions:
            raise ValueError(f"reference_position {self.reference_position!r} is not in positions")
        if len(set(self.positions)) != len(self.positions):
            raise ValueError("duplicate position names")
        return self


class CommandSpec(_Model):
    az_deg: float
    r_mm: float
    h_mm: float

    def command(self) -> Command:
        return Command(self.az_deg, self.r_mm, self.h_mm)


class PoseSpec(CommandSpec):
    name: str = Field(min_length=1)


class RegistrationSpec(_Model):
    poses: list[PoseSpec]


class DemGrid(_Model):
    x_mm: Vec2
    y_mm: Vec2
    cell_mm: float = Field(default=5.0, gt=0)

    @model_validator(mode="after")
    def _order(self) -> DemGrid:
        if self.x_mm[1] <= self.x_mm[0] or self.y_mm[1] <= self.y_mm[0]:
            raise ValueError("grid bounds must be increasing [min, max]")
        return self


class SurveySpec(_Model):
    picks: str = "survey/picks.csv"
    dem: Optional[DemGrid] = None
    dem_picks: Optional[str] = None


class LazmaSpec(_Model):
    control_command: CommandSpec
    gzu_roi_px: Optional[Annotated[list[int], Field(min_length=4, max_length=4)]] = None


class Requirements(_Model):
    target_error_mm: float = Field(default=15.0, gt=0)
    lazma_error_mm: float = Field(default=4.0, gt=0)


class Manifest(_Model):
    format: Literal["stereo-session/1"]
    id: str
    description: str = Field(default="", max_length=MAX_DESCRIPTION)
    taken_at: Union[str, datetime.datetime, None] = None
    """When the session's images were taken: ISO 8601 with a time zone; pipeline.qa.history
    orders by it (the manifest loader keeps YAML timestamps as the text written)."""
    cameras: Cameras
    rig_nominal: RigNominal
    test_object: TestObject
    manipulator: Manipulator
    calibration: CalibrationSpec
    registration: RegistrationSpec
    survey: SurveySpec = SurveySpec()
    lazma: LazmaSpec
    requirements: Requirements = Requirements()

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        if not ID_RE.match(v):
            raise ValueError("id must match [A-Za-z0-9._-]{1,64}")
        return v

    @field_validator("taken_at")
    @classmethod
    def _taken_at(cls, v: Union[str, datetime.datetime, None]) -> Union[str, datetime.datetime, None]:
        if isinstance(v, datetime.datetime):
            if v.tzinfo is None:
                raise ValueError(f"{v.isoformat()!r} has no time zone")
        elif v is not None:
            parse_taken_at(v)
        return v


def parse_taken_at(text: str) -> datetime.datetime:
    """``taken_at`` as an aware datetime (ISO 8601 date and time with a time zone).

    Raises
    ------
    ValueError
        Not ISO 8601, no time, or no time zone.
    """
    t = text.strip()
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?([Zz]|[+-]\d{2}:?\d{2})", t):
        raise ValueError(f"{text!r} is not an ISO 8601 date and time with a time zone "
                         "(e.g. 2026-12-17T09:30:00Z or 2026-12-17T12:30:00+03:00)")
    frac = re.search(r"\.(\d+)", t)
    if frac and len(frac.group(1)) > 6:          # Python keeps microseconds
        t = t.replace(frac.group(0), "." + frac.group(1)[:6])
    try:
        when = datetime.datetime.fromisoformat(t.replace("z", "Z"))
    except ValueError as exc:
        raise ValueError(f"{text!r}: {exc}") from None
    if when.tzinfo is None:
        raise ValueError(f"{text!r} has no time zone")
    return when
