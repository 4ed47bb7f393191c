"""The session model: ``session.yaml`` and the folder, validated against SESSION_FORMAT.md.

:func:`load_session` parses and checks the manifest (schema, values, paths) and the
files it points to (images, picks); every refusal is a :class:`ManifestError` or
:class:`InputFileError` naming the file or field. Image-quality findings that are not
refusals (saturated, blank, blurred) are returned as warnings.

The schema is :mod:`pipeline.session.models`, the checks beyond it
:mod:`pipeline.session.checks`, the safe reading of paths, YAML and picks
:mod:`pipeline.session.files`; their public names are importable from here as before.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from pipeline import FORMAT
from pipeline.common.errors import InputFileError, ManifestError
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.session.checks import RADIAL_FACTOR, check_manifest
from pipeline.session.files import (
    DEM_PICKS_HEADER,
    PICK_KINDS,
    PICKS_HEADER,
    DemPick,
    Pick,
    read_dem_picks,
    read_picks,
    safe_path,
    yaml_load_strict,
)
from pipeline.session.models import (
    ID_RE,
    INPUT_FOLDERS,
    MANIFEST,
    MAX_CAMERA_SIDE,
    MAX_CSV_BYTES,
    MAX_CSV_ROWS,
    MAX_DEM_CELLS,
    MAX_DESCRIPTION,
    MAX_MANIFEST_BYTES,
    MAX_PSKM_MM,
    MAX_YAML_NODES,
    MIN_DEM_SIDE,
    ArmMark,
    Aruco,
    Board,
    CalibrationSpec,
    Cameras,
    CameraSpec,
    CommandSpec,
    DemGrid,
    Dots,
    LazmaSpec,
    Limits,
    Manifest,
    Manipulator,
    MarkerSpec,
    PoseSpec,
    RegistrationSpec,
    Requirements,
    RigNominal,
    SurveySpec,
    TestObject,
    TransformSpec,
    parse_taken_at,
)

__all__ = [
    "Session", "load_session", "load_manifest", "parse_manifest",
    # re-exported (pipeline.session.models, .checks, .files)
    "ID_RE", "INPUT_FOLDERS", "MANIFEST", "MAX_CAMERA_SIDE", "MAX_CSV_BYTES", "MAX_CSV_ROWS", "MAX_DEM_CELLS",
    "MAX_DESCRIPTION", "MAX_MANIFEST_BYTES", "MAX_PSKM_MM", "MAX_YAML_NODES", "MIN_DEM_SIDE", "RADIAL_FACTOR",
    "Aruco", "ArmMark", "Board", "CalibrationSpec", "Cameras", "CameraSpec", "CommandSpec", "DemGrid", "Dots",
    "LazmaSpec", "Limits", "Manifest", "Manipulator", "MarkerSpec", "PoseSpec", "RegistrationSpec",
    "Requirements", "RigNominal", "SurveySpec", "TestObject", "TransformSpec", "parse_taken_at",
    "DEM_PICKS_HEADER", "PICK_KINDS", "PICKS_HEADER", "DemPick", "Pick", "read_dem_picks", "read_picks",
    "safe_path", "yaml_load_strict",
]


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
    check_manifest(m)
    return m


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


def open_session(root: Path | str) -> Session:
    """A session folder's manifest and paths validated, its images not yet read
    (:func:`checked_session` checks them; :func:`load_session` does both).

    Raises
    ------
    ManifestError, InputFileError
        The first problem found, naming the file or field.
    """
    root = Path(root)
    m = load_manifest(root)
    s = Session(root, m)
    for rel in session_image_paths(s):
        safe_path(root, rel)
    safe_path(root, m.survey.picks, "survey.picks")
    if m.survey.dem_picks is not None:
        safe_path(root, m.survey.dem_picks, "survey.dem_picks")
    return s


def session_image_paths(s: Session) -> list[str]:
    """Every image the manifest names, session-relative, in the manifest's order (calibration,
    registration, survey, lazma); an image named twice is listed twice."""
    rels: list[str] = []
    for sides in s.calibration_images().values():
        rels += list(sides.values())
    for sides in s.registration_images().values():
        rels += list(sides.values())
    return rels + list(s.survey_images().values()) + list(s.lazma_images().values())


def checked_session(s: Session, check_images: bool = True,
                    known_images: Callable[[str], list[str] | None] | None = None, keep: bool = False) -> Session:
    """:func:`open_session`'s session with its images decoded and checked (in the manifest's
    order: the first refusal is the first broken image) and its picks checked.

    ``known_images(rel)`` may return the findings of an earlier check of the same image
    version (the engine's record), which then is not decoded again. ``keep``: keep the pixels
    of the images decoded here for this process's later reads
    (:func:`pipeline.common.images.keep_decoded`).

    Raises
    ------
    InputFileError
        The first problem found, naming the file.
    """
    root, m = s.root, s.manifest
    warnings: list[str] = []
    if check_images:
        from pipeline.common.images import check_image  # local import keeps the schema light
        size = (m.cameras.left.width, m.cameras.left.height)
        for rel in session_image_paths(s):
            known = known_images(rel) if known_images is not None else None
            # an image already checked in this exact version keeps its findings
            warnings += known if known is not None else check_image(root, rel, size, keep=keep)
    targets = {p.id for p in s.picks() if p.kind == "target"}
    for dp in s.dem_picks():          # one target id, one target (targets.json is keyed by id)
        if dp.id in targets:
            raise InputFileError(m.survey.dem_picks or "survey/dem_picks.csv",
                                 f"id {dp.id!r} is also a target in {m.survey.picks}")
    return Session(root, m, tuple(warnings))


def load_session(root: Path | str, check_images: bool = True,
                 known_images: Callable[[str], list[str] | None] | None = None) -> Session:
    """Load and validate a session folder (manifest, paths, images, picks):
    :func:`open_session` then :func:`checked_session`.

    Raises
    ------
    ManifestError, InputFileError
        The first problem found, naming the file or field.
    """
    return checked_session(open_session(root), check_images, known_images)
