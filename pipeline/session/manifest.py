"""The session model: ``session.yaml`` and the folder, validated against SESSION_FORMAT.md.

:func:`load_session` parses and checks the manifest (schema, values, paths) and the
files it points to (images, picks); every refusal is a :class:`ManifestError` or
:class:`InputFileError` naming the file or field. Image-quality findings that are not
refusals (saturated, blank, blurred) are returned as warnings.
"""

from __future__ import annotations

import csv
import datetime
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline import FORMAT
from pipeline.common.errors import InputFileError, ManifestError, SessionError
from pipeline.photogrammetry.geometry import Camera, Transform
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


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Pick:
    """One operator pick (``survey/picks.csv``): pixel pair, OpenCV convention."""

    id: str
    kind: str
    left: tuple[float, float]
    right: tuple[float, float]


@dataclass(frozen=True)
class DemPick:
    """A target picked on the DEM (``survey/dem_picks.csv``): OSKM X, Y (mm)."""

    id: str
    kind: str
    x_oskm: float
    y_oskm: float


@dataclass(frozen=True)
class Session:
    """A validated session folder.

    Attributes
    ----------
    root : Path
        The session folder.
    manifest : Manifest
        The parsed ``session.yaml``.
    warnings : list of str
        Image-quality findings (saturated, blank, blurred), one line each.
    """

    root: Path
    manifest: Manifest
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def id(self) -> str:
        return self.manifest.id

    def camera(self, side: str) -> Camera:
        """Nominal camera of ``left`` or ``right``."""
        return getattr(self.manifest.cameras, side).camera()

    def nominal_left_to_right(self) -> Transform:
        t = self.manifest.rig_nominal.left_to_right
        return Transform(np.asarray(t.R), np.asarray(t.t), "left", "right")

    def path(self, rel: str) -> Path:
        return self.root / rel

    @property
    def input_folders(self) -> tuple[str, ...]:
        """The folders of the session's inputs (SESSION_FORMAT.md, Layout); nothing else is read."""
        return INPUT_FOLDERS

    def calibration_images(self) -> dict[str, dict[str, str]]:
        """position → side → relative image path."""
        return {p: {s: f"calibration/{p}/{s}.png" for s in ("left", "right")}
                for p in self.manifest.calibration.positions}

    def registration_images(self) -> dict[str, dict[str, str]]:
        """pose name → side → relative image path."""
        return {p.name: {s: f"registration/{p.name}/{s}.png" for s in ("left", "right")}
                for p in self.manifest.registration.poses}

    def survey_images(self) -> dict[str, str]:
        return {s: f"survey/{s}.png" for s in ("left", "right")}

    def lazma_images(self) -> dict[str, str]:
        return {"reference": "lazma/reference_left.png", "control": "lazma/control_left.png"}

    def picks(self) -> list[Pick]:
        return read_picks(self.root, self.manifest.survey.picks, self.camera("left"), self.camera("right"))

    def dem_picks(self) -> list[DemPick]:
        rel = self.manifest.survey.dem_picks
        if rel is None:
            rel = "survey/dem_picks.csv"
            if not (self.root / rel).exists():
                return []
        return read_dem_picks(self.root, rel)


# --------------------------------------------------------------------------- loading


_UNION_TAGS = {"str", "datetime", "int", "float", "list", "dict", "bool", "none"}
"""Names pydantic adds to an error's location for the member of a union that was tried."""


def _loc(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if not str(p).startswith("function-after")]
    return ".".join(p for k, p in enumerate(parts) if not (k and p in _UNION_TAGS))


def _plain(msg: str) -> str:
    """A pydantic message without its internals: "Value error, " and "or instance of <Model>"."""
    msg = re.sub(r"^(Value|Assertion) error, ", "", msg)
    return re.sub(r" or instance of [A-Za-z_]+", "", msg)


def parse_manifest(data: Any) -> Manifest:
    """Validate a manifest mapping; the first problem becomes a :class:`ManifestError`."""
    if data is None:
        raise ManifestError(MANIFEST, "empty manifest (expected a mapping with format: stereo-session/1, ...)")
    if not isinstance(data, dict):
        raise ManifestError(MANIFEST, f"the manifest must be a mapping, not a {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise ManifestError(f"{MANIFEST}: format", f"expected {FORMAT!r}, got {data.get('format')!r}")
    try:
        m = Manifest.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = _loc(err["loc"])
        msg = _plain(err["msg"])
        if err["type"] == "extra_forbidden":
            msg = "unknown key (extensions must start with x_)"
        raise ManifestError(f"{MANIFEST}: {where}" if where else MANIFEST, msg) from None
    _check_manifest_semantics(m)
    return m


def _check_manifest_semantics(m: Manifest) -> None:
    names = [b.name for b in m.test_object.boards]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ManifestError(f"{MANIFEST}: test_object.boards", f"duplicate board name {dup[0]!r}")
    poses = [p.name for p in m.registration.poses]
    dup = sorted({n for n in poses if poses.count(n) > 1})
    if dup:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"duplicate pose name {dup[0]!r}")
    if len(poses) < 3:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"at least 3 poses are needed, got {len(poses)}")
    named = [(f"registration.poses.{k}.name", n) for k, n in enumerate(poses)]
    named += [(f"calibration.positions.{k}", n) for k, n in enumerate(m.calibration.positions)]
    for where, name in named:       # each is a folder name (calibration/<position>/, registration/<pose>/)
        if not ID_RE.match(name) or set(name) == {"."}:
            raise ManifestError(f"{MANIFEST}: {where}", f"{name!r}: pose and position names are folder names: "
                                                        "[A-Za-z0-9._-]{1,64}, not . or ..")
    ids: dict[tuple[str, int], str] = {}
    for b in m.test_object.boards:
        for mk in b.aruco.markers:
            key = (b.aruco.dictionary, mk.id)
            if key in ids:
                raise ManifestError(f"{MANIFEST}: test_object.boards.{b.name}.aruco",
                                    f"duplicate ArUco id {mk.id} (also on {ids[key]})")
            ids[key] = f"board {b.name}"
    for name, am in m.manipulator.marks_pskm_mm.items():
        key = (m.manipulator.dictionary, am.id)
        if key in ids:
            raise ManifestError(f"{MANIFEST}: manipulator.marks_pskm_mm.{name}",
                                f"duplicate ArUco id {am.id} (also on {ids[key]})")
        ids[key] = f"mark {name}"
    import cv2  # local: only for the dictionary names
    for where, dname in [("manipulator.dictionary", m.manipulator.dictionary)] + [
            (f"test_object.boards.{b.name}.aruco.dictionary", b.aruco.dictionary) for b in m.test_object.boards]:
        if not hasattr(cv2.aruco, dname) or not dname.startswith("DICT_"):
            raise ManifestError(f"{MANIFEST}: {where}", f"unknown ArUco dictionary {dname!r}")
    for side in ("left", "right"):
        c = getattr(m.cameras, side)
        if not (0 <= c.cx < c.width and 0 <= c.cy < c.height):
            raise ManifestError(f"{MANIFEST}: cameras.{side}", "principal point outside the image")
    if (m.cameras.left.width, m.cameras.left.height) != (m.cameras.right.width, m.cameras.right.height):
        raise ManifestError(f"{MANIFEST}: cameras", "left and right image sizes differ")
    lim = m.manipulator.limits
    for k in ("az_deg", "r_mm", "h_mm"):
        lo, hi = getattr(lim, k)
        if hi < lo:
            raise ManifestError(f"{MANIFEST}: manipulator.limits.{k}", "limits must be [min, max]")
    if lim.r_mm[0] < 0:
        raise ManifestError(f"{MANIFEST}: manipulator.limits.r_mm", "a radius cannot be negative")
    if lim.az_deg[0] < -360 or lim.az_deg[1] > 360:
        raise ManifestError(f"{MANIFEST}: manipulator.limits.az_deg", "azimuth limits must lie in [-360, 360] degrees")
    distinct = {(p.az_deg, p.r_mm, p.h_mm) for p in m.registration.poses}
    if len(distinct) < 3:
        raise ManifestError(f"{MANIFEST}: registration.poses", f"only {len(distinct)} distinct commands among the "
                                                               "poses: registration needs at least 3")
    # every command in the manifest must be one the arm can execute
    commands: list[tuple[str, CommandSpec]] = [(f"registration.poses.{k}", p)
                                               for k, p in enumerate(m.registration.poses)]
    commands.append(("lazma.control_command", m.lazma.control_command))
    for where, c in commands:
        for k in ("az_deg", "r_mm", "h_mm"):
            lo, hi = getattr(lim, k)
            v = getattr(c, k)
            if not lo <= v <= hi:
                raise ManifestError(f"{MANIFEST}: {where}.{k}",
                                    f"{v:g} is outside manipulator.limits.{k} [{lo:g}, {hi:g}]")
    _check_ranges(m)
    roi = m.lazma.gzu_roi_px
    if roi is not None:
        w, h = m.cameras.left.width, m.cameras.left.height
        if not (0 <= roi[0] <= roi[2] < w and 0 <= roi[1] <= roi[3] < h):
            raise ManifestError(f"{MANIFEST}: lazma.gzu_roi_px", "must be [x0, y0, x1, y1] inside the image")


def _dictionary_size(name: str) -> int:
    import cv2
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


RADIAL_FACTOR = (0.2, 5.0)
"""Bounds of the radial distortion factor 1 + k1 r² + k2 r⁴ + k3 r⁶ inside the image: beyond
them a nominal camera is not a lens (a coefficient in other units, a typo)."""


def _check_radial(c: CameraSpec, where: str) -> None:
    """The nominal radial distortion over the image (out to its farthest corner): the factor
    stays within :data:`RADIAL_FACTOR` and the distorted radius grows with the radius (a model
    that folds over inside the image maps two image points onto one).

    Raises
    ------
    ManifestError
        Naming ``where`` (``cameras.<side>.dist``).
    """
    d = list(c.dist) + [0.0] * (5 - len(c.dist))
    k1, k2, k3 = d[0], d[1], d[4]
    corners = [((x - c.cx) / c.fx, (y - c.cy) / c.fy) for x in (-0.5, c.width - 0.5) for y in (-0.5, c.height - 0.5)]
    r_max = max(math.hypot(*p) for p in corners)
    r = np.linspace(0.0, r_max, 256)
    factor = 1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6
    slope = 1 + 3 * k1 * r ** 2 + 5 * k2 * r ** 4 + 7 * k3 * r ** 6     # d(r·factor)/dr
    lo, hi = RADIAL_FACTOR
    bad = (factor < lo) | (factor > hi)
    if bad.any():
        i = int(np.argmax(bad))
        raise ManifestError(where, f"radial distortion factor {factor[i]:.3g} at normalized radius {r[i]:.2f} "
                                   f"(the image reaches {r_max:.2f}): outside [{lo:g}, {hi:g}], not a lens "
                                   "(coefficients in other units?)")
    if (slope <= 0).any():
        i = int(np.argmax(slope <= 0))
        raise ManifestError(where, f"the radial distortion folds over at normalized radius {r[i]:.2f} inside the "
                                   f"image (which reaches {r_max:.2f}): the model is not invertible there")


def _check_ranges(m: Manifest) -> None:
    """Ranges the schema's types do not carry: sizes, geometry and ids that a later stage
    would otherwise trip over (each refusal names the field)."""
    for side in ("left", "right"):
        c = getattr(m.cameras, side)
        where = f"{MANIFEST}: cameras.{side}"
        if c.width > MAX_CAMERA_SIDE or c.height > MAX_CAMERA_SIDE:
            raise ManifestError(f"{where}.width", f"{c.width}x{c.height} exceeds {MAX_CAMERA_SIDE} pixels a side")
        for k in ("fx", "fy"):
            f = getattr(c, k)
            if not 0.01 * max(c.width, c.height) <= f <= 100 * max(c.width, c.height):
                raise ManifestError(f"{where}.{k}", f"{f:g} px is not a focal length for a {c.width}x{c.height} "
                                                    "image (0.01 to 100 times its larger side)")
        if any(abs(d) > 1e4 for d in c.dist):
            raise ManifestError(f"{where}.dist", "distortion coefficient beyond ±1e4")
        _check_radial(c, f"{where}.dist")
    t = np.asarray(m.rig_nominal.left_to_right.t, float)
    if not 1.0 <= math.hypot(*t) <= 1e5:
        raise ManifestError(f"{MANIFEST}: rig_nominal.left_to_right.t",
                            f"baseline {math.hypot(*t):g} mm: must be between 1 mm and 100 m")
    for b in m.test_object.boards:
        where = f"{MANIFEST}: test_object.boards.{b.name}"
        d = b.dots
        if d.count[0] * d.count[1] > 100_000:
            raise ManifestError(f"{where}.dots.count", f"{d.count[0]}x{d.count[1]} dots: more than 100000")
        if d.diameter_mm >= d.pitch_mm:
            raise ManifestError(f"{where}.dots.diameter_mm", f"{d.diameter_mm:g} mm dots would touch at a "
                                                             f"{d.pitch_mm:g} mm pitch")
        last = [d.first_mm[i] + d.pitch_mm * (d.count[i] - 1) for i in (0, 1)]
        r = d.diameter_mm / 2
        if min(d.first_mm) - r < -1e-6 or any(last[i] + r > b.size_mm[i] + 1e-6 for i in (0, 1)):
            raise ManifestError(f"{where}.dots", f"the dot grid ({d.first_mm} + {d.pitch_mm:g} mm × {d.count}) "
                                                 f"does not fit on the {b.size_mm} mm board")
        if min(b.size_mm) <= 0:
            raise ManifestError(f"{where}.size_mm", "board sides must be positive")
        n_ids = _dictionary_size(b.aruco.dictionary) if b.aruco.dictionary.startswith("DICT_") else 0
        for j, mk in enumerate(b.aruco.markers):
            if mk.id >= n_ids:
                raise ManifestError(f"{where}.aruco.markers.{j}.id",
                                    f"id {mk.id} is not in {b.aruco.dictionary} (ids 0..{n_ids - 1})")
            h = mk.size_mm / 2
            if not (h - 1e-6 <= mk.center_mm[0] <= b.size_mm[0] - h + 1e-6
                    and h - 1e-6 <= mk.center_mm[1] <= b.size_mm[1] - h + 1e-6):
                raise ManifestError(f"{where}.aruco.markers.{j}.center_mm",
                                    f"marker {mk.id} ({mk.size_mm:g} mm) does not fit on the {b.size_mm} mm board")
    n_ids = _dictionary_size(m.manipulator.dictionary)
    for name, am in m.manipulator.marks_pskm_mm.items():
        where = f"{MANIFEST}: manipulator.marks_pskm_mm.{name}"
        if am.id >= n_ids:
            raise ManifestError(f"{where}.id",
                                f"id {am.id} is not in {m.manipulator.dictionary} (ids 0..{n_ids - 1})")
        nv, up = np.asarray(am.normal, dtype=np.float64), np.asarray(am.up, dtype=np.float64)
        for k, v in (("normal", nv), ("up", up)):
            if np.linalg.norm(v) < 1e-9:
                raise ManifestError(f"{where}.{k}", "zero vector")
        if np.linalg.norm(np.cross(nv / float(np.linalg.norm(nv)), up / float(np.linalg.norm(up)))) < 0.1:
            raise ManifestError(f"{where}.up", "parallel to the normal: the mark's orientation is undefined")
    pskm = [(f"marks_pskm_mm.{name}.center", am.center) for name, am in m.manipulator.marks_pskm_mm.items()]
    pskm += [(k, getattr(m.manipulator, k)) for k in ("gzu_center_pskm_mm", "gzu_top_pskm_mm")]
    for where, point in pskm:
        if max(abs(x) for x in point) > MAX_PSKM_MM:
            raise ManifestError(f"{MANIFEST}: manipulator.{where}", f"{list(point)} mm: a point on the arm's last "
                                                                   f"link beyond ±{MAX_PSKM_MM / 1000:g} m of PSKM")
    centres = np.asarray([mk.center for mk in m.manipulator.marks_pskm_mm.values()], float)
    if np.linalg.matrix_rank(centres[1:] - centres[0], tol=1.0) < 2:
        raise ManifestError(f"{MANIFEST}: manipulator.marks_pskm_mm",
                            "the mark centres are (nearly) collinear: three marks must span a plane")
    g = m.survey.dem
    if g is not None:
        cells = ((g.x_mm[1] - g.x_mm[0]) / g.cell_mm) * ((g.y_mm[1] - g.y_mm[0]) / g.cell_mm)
        if cells > MAX_DEM_CELLS:
            raise ManifestError(f"{MANIFEST}: survey.dem", f"{cells:.3g} cells of {g.cell_mm:g} mm: more than "
                                                           f"{MAX_DEM_CELLS}")
        if max(abs(v) for v in (*g.x_mm, *g.y_mm)) > 1e5:
            raise ManifestError(f"{MANIFEST}: survey.dem", "grid bounds beyond ±100 m")
        rows = max(1, round((g.y_mm[1] - g.y_mm[0]) / g.cell_mm))     # as DemGrid.from_extent tiles it
        cols = max(1, round((g.x_mm[1] - g.x_mm[0]) / g.cell_mm))
        if min(rows, cols) < MIN_DEM_SIDE:
            raise ManifestError(f"{MANIFEST}: survey.dem", f"{rows}x{cols} cells of {g.cell_mm:g} mm: a DEM needs "
                                                           f"at least {MIN_DEM_SIDE} cells along X and along Y")


def safe_path(root: Path, rel: str, field_name: str | None = None) -> Path:
    """Resolve a path of the session; it must be relative and stay inside the session (symlinks too).

    Parameters
    ----------
    root : Path
        The session folder.
    rel : str
        The path, relative to ``root``.
    field_name : str, optional
        The manifest field that gave the path (its refusals name ``session.yaml: <field>``);
        None for a path of the layout (``calibration/<position>/left.png``): its refusals name the path.

    Raises
    ------
    ManifestError, InputFileError
        An absolute path, ``..``, a backslash, or a symlink that leaves the session folder.
    """
    def refuse(what: str) -> SessionError:
        return ManifestError(f"{MANIFEST}: {field_name}", what) if field_name else InputFileError(rel, what)

    if not isinstance(rel, str) or not rel:
        raise refuse("path must be a non-empty string")
    p = Path(rel)
    if p.is_absolute() or rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel):
        raise refuse(f"path {rel!r} is absolute")
    if ".." in p.parts:
        raise refuse(f"path {rel!r} leaves the session folder")
    if "\\" in rel:
        raise refuse(f"path {rel!r} has a backslash: paths are separated by /")
    full = root / p
    real_root = root.resolve()
    if full.exists() or full.is_symlink():
        real = full.resolve()
        if real != real_root and real_root not in real.parents:
            raise refuse(f"path {rel!r} leaves the session folder (symlink)" if field_name else
                         "a symlink (or a folder on its path) that leaves the session folder")
    return full


class _ManifestLoader(yaml.SafeLoader):
    """PyYAML's safe loader without the implicit timestamp type: ``taken_at`` (and any other
    date-like value) stays the text the operator wrote, so the schema checks it as text."""


_ManifestLoader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}


def _node_key(node: yaml.Node) -> str:
    return str(node.value) if isinstance(node, yaml.ScalarNode) else f"<{node.id} key>"


def _check_yaml_tree(root: yaml.Node) -> None:
    """Refuse duplicate mapping keys (naming the key's path and lines), recursive aliases,
    and documents whose alias expansion exceeds :data:`MAX_YAML_NODES` nodes."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()

    def walk(node: yaml.Node, path: str) -> int:
        if id(node) in sizes:
            return sizes[id(node)]
        if id(node) in on_path:
            raise ManifestError(f"{MANIFEST}: {path or '<document>'}", "recursive YAML alias")
        on_path.add(id(node))
        n = 1
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for k, v in node.value:
                key = _node_key(k)
                if key != "<<" and key in seen:
                    raise ManifestError(f"{MANIFEST}: {path + '.' if path else ''}{key}",
                                        f"duplicate key (lines {seen[key]} and {k.start_mark.line + 1}); "
                                        "YAML would silently keep the last value")
                seen[key] = k.start_mark.line + 1
                n += walk(k, path) + walk(v, f"{path + '.' if path else ''}{key}")
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                n += walk(v, f"{path}.{i}" if path else str(i))
        on_path.discard(id(node))
        if n > MAX_YAML_NODES:
            raise ManifestError(f"{MANIFEST}: {path or '<document>'}",
                                f"more than {MAX_YAML_NODES} YAML nodes once aliases are expanded")
        sizes[id(node)] = n
        return n

    walk(root, "")


def yaml_load_strict(text: str) -> Any:
    """Parse one YAML document as :func:`yaml.safe_load` does, after refusing duplicate keys,
    recursive aliases and alias bombs (:func:`_check_yaml_tree`); timestamps stay text.

    Raises
    ------
    ManifestError
        Those refusals; ``yaml.YAMLError`` for YAML syntax errors.
    """
    loader = _ManifestLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_yaml_tree(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def load_manifest(root: Path) -> Manifest:
    """Read and validate ``<root>/session.yaml``."""
    mpath = root / MANIFEST
    if not root.is_dir():
        raise ManifestError(str(root), "not a folder: a session is a folder (with session.yaml)"
                            if root.exists() else "session folder does not exist")
    if not mpath.is_file():
        raise ManifestError(MANIFEST, "manifest is missing" if not mpath.exists() else "not a file")
    real_root = root.resolve()
    if real_root not in mpath.resolve().parents:
        raise ManifestError(MANIFEST, "a symlink to a file outside the session folder (nothing outside it is read)")
    try:
        if mpath.stat().st_size > MAX_MANIFEST_BYTES:
            raise ManifestError(MANIFEST, f"{mpath.stat().st_size} bytes: larger than {MAX_MANIFEST_BYTES} bytes")
        text = mpath.read_text(encoding="utf-8")
        data = yaml_load_strict(text)
    except UnicodeDecodeError as exc:
        raise ManifestError(MANIFEST, f"not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})") \
            from None
    except OSError as exc:
        raise ManifestError(MANIFEST, f"cannot read the manifest ({exc.strerror or exc.__class__.__name__})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None)
        raise ManifestError(MANIFEST, f"not valid YAML{where}{f': {problem}' if problem else ''}") from None
    except RecursionError:
        raise ManifestError(MANIFEST, "YAML nested too deeply") from None
    return parse_manifest(data)


def load_session(root: Path | str, check_images: bool = True,
                 known_images: Callable[[str], list[str] | None] | None = None) -> Session:
    """Load and validate a session folder (manifest, paths, images, picks).

    ``known_images(rel)`` may return the findings of an earlier check of the same image
    version (the engine's record), which then is not decoded again.

    Raises
    ------
    ManifestError, InputFileError
        The first problem found, naming the file or field.
    """
    root = Path(root)
    m = load_manifest(root)
    s = Session(root, m)
    rels: list[str] = []
    for sides in s.calibration_images().values():
        rels += list(sides.values())
    for sides in s.registration_images().values():
        rels += list(sides.values())
    rels += list(s.survey_images().values()) + list(s.lazma_images().values())
    for rel in rels:
        safe_path(root, rel)
    safe_path(root, m.survey.picks, "survey.picks")
    if m.survey.dem_picks is not None:
        safe_path(root, m.survey.dem_picks, "survey.dem_picks")
    warnings: list[str] = []
    if check_images:
        from pipeline.common.images import check_image  # local import keeps the schema light
        size = (m.cameras.left.width, m.cameras.left.height)
        for rel in rels:
            known = known_images(rel) if known_images is not None else None
            # an image already checked in this exact version keeps its findings
            warnings += known if known is not None else check_image(root, rel, size)
    targets = {p.id for p in s.picks() if p.kind == "target"}
    for dp in s.dem_picks():          # one target id, one target (targets.json is keyed by id)
        if dp.id in targets:
            raise InputFileError(m.survey.dem_picks or "survey/dem_picks.csv",
                                 f"id {dp.id!r} is also a target in {m.survey.picks}")
    return Session(root, m, tuple(warnings))


# --------------------------------------------------------------------------- picks


PICKS_HEADER = ["id", "kind", "x_left", "y_left", "x_right", "y_right"]
DEM_PICKS_HEADER = ["id", "kind", "x_oskm", "y_oskm"]
PICK_KINDS = ("target", "manual")


def _read_csv(root: Path, rel: str, header: list[str]) -> list[dict[str, str]]:
    path = safe_path(root, rel)
    if not path.is_file():
        raise InputFileError(rel, "a folder, not a CSV file" if path.is_dir() else "file is missing")
    try:
        if path.stat().st_size > MAX_CSV_BYTES:
            raise InputFileError(rel, f"larger than {MAX_CSV_BYTES} bytes")
        with open(path, newline="", encoding="utf-8-sig") as fh:     # a spreadsheet's BOM is fine
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise InputFileError(rel, f"not UTF-8 text (a byte {exc.object[exc.start]:#04x})") from None
    except (OSError, csv.Error) as exc:
        raise InputFileError(rel, f"cannot read ({exc.__class__.__name__}: {exc})") from None
    if not rows:
        raise InputFileError(rel, "empty file (expected header " + ",".join(header) + ")")
    head = [h.strip() for h in rows[0]]
    core = [h for h in head if not h.startswith("x_") or h in header]
    if core != header:
        raise InputFileError(rel, f"bad header {','.join(head)!r}; expected {','.join(header)!r}")
    if len(rows) > MAX_CSV_ROWS + 1:
        raise InputFileError(rel, f"{len(rows) - 1} rows: more than {MAX_CSV_ROWS}")
    out = []
    seen: set[str] = set()
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(head):
            raise InputFileError(f"{rel}: line {n}", f"expected {len(head)} fields, got {len(row)}")
        rec = {h: c.strip() for h, c in zip(head, row)}
        if not rec["id"] or not ID_RE.match(rec["id"]):
            raise InputFileError(f"{rel}: line {n}", f"bad id {rec['id']!r}")
        if rec["id"] in seen:
            raise InputFileError(f"{rel}: line {n}", f"duplicate id {rec['id']!r}")
        seen.add(rec["id"])
        if rec["kind"] not in PICK_KINDS:
            raise InputFileError(f"{rel}: line {n}", f"kind must be one of {PICK_KINDS}, got {rec['kind']!r}")
        rec["_line"] = str(n)
        out.append(rec)
    return out


def _num(rec: dict[str, str], key: str, rel: str) -> float:
    try:
        v = float(rec[key])
    except ValueError:
        raise InputFileError(f"{rel}: line {rec['_line']}: {key}", f"not a number: {rec[key]!r}") from None
    if not math.isfinite(v):
        raise InputFileError(f"{rel}: line {rec['_line']}: {key}", "NaN or infinite")
    return v


def read_picks(root: Path, rel: str, cam_left: Camera, cam_right: Camera) -> list[Pick]:
    """Read ``survey/picks.csv``; coordinates must be numbers inside the image."""
    out = []
    for rec in _read_csv(root, rel, PICKS_HEADER):
        vals = {k: _num(rec, k, rel) for k in PICKS_HEADER[2:]}
        for side, cam in (("left", cam_left), ("right", cam_right)):
            x, y = vals[f"x_{side}"], vals[f"y_{side}"]
            if not (-0.5 <= x <= cam.width - 0.5 and -0.5 <= y <= cam.height - 0.5):
                raise InputFileError(f"{rel}: line {rec['_line']}",
                                     f"{side} coordinate ({x}, {y}) is outside the {cam.width}x{cam.height} image")
        out.append(Pick(rec["id"], rec["kind"], (vals["x_left"], vals["y_left"]),
                        (vals["x_right"], vals["y_right"])))
    return out


def read_dem_picks(root: Path, rel: str) -> list[DemPick]:
    """Read ``survey/dem_picks.csv`` (OSKM X, Y in mm)."""
    out = []
    for rec in _read_csv(root, rel, DEM_PICKS_HEADER):
        x, y = _num(rec, "x_oskm", rel), _num(rec, "y_oskm", rel)
        if max(abs(x), abs(y)) > 1e5:
            raise InputFileError(f"{rel}: line {rec['_line']}", f"({x:g}, {y:g}) mm is beyond ±100 m of OSKM")
        out.append(DemPick(rec["id"], rec["kind"], x, y))
    return out
