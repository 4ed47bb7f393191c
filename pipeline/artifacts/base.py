"""The shared base of every artifact schema, and the paired read/write functions.

Extra-key policy (SESSION_FORMAT.md: output files "may carry more keys than this page names
(readers ignore what they don't know)"; free-form extensions start with ``x_``):

* **writing** (a model built by a stage, :meth:`ArtifactModel.build`, or validated without a
  context): a key the schema does not declare is refused unless it starts with ``x_``, so a
  writer cannot put into a file what the schema does not describe (a typo'd or undeclared
  key is a bug of the stage: :class:`pydantic.ValidationError`, exit 1);
* **reading** (:func:`read_artifact`, context ``{"read": True}``): unknown keys are kept in
  ``model_extra`` and otherwise ignored, so a file written by a newer pipeline (or another
  tool) still reads; a missing or mistyped declared key is an :class:`InputFileError`
  naming the file and the field (exit 2).

Every model is ``extra="allow"`` and the policy is enforced by one ``after`` validator, so
that it applies to nested records too (pydantic passes the validation context down).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar, Literal, Optional, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, model_validator

from pipeline import FORMAT
from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json, write_json

READ = {"read": True}

M = TypeVar("M", bound="ArtifactModel")


def to_plain(obj: Any) -> Any:
    """JSON-ready copy of stage data: numpy → Python, NaN/inf → None, tuples → lists."""
    if isinstance(obj, BaseModel):
        return obj
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


class Record(BaseModel):
    """A nested record of an artifact (same extra-key policy as the file itself)."""

    model_config = ConfigDict(extra="allow", populate_by_name=True, protected_namespaces=())

    @model_validator(mode="after")
    def _no_undeclared_keys(self, info: ValidationInfo) -> Any:
        if info.context and info.context.get("read"):
            return self
        bad = [k for k in (self.model_extra or {}) if not k.startswith("x_")]
        if bad:
            raise ValueError(f"{type(self).__name__}: undeclared keys {sorted(bad)} (declare them in "
                             f"pipeline/artifacts or prefix them x_)")
        return self


class CheckRec(Record):
    """One consistency check of a stage (issue 20): what the stage could predict from what came
    before it, against what its inputs show. Built by the pure functions of
    :mod:`pipeline.photogrammetry.checks`; every artifact lists its stage's checks under ``checks``.

    ``result``: ``pass``; ``warn`` (the run goes on, the stage adds a warning naming it);
    ``fail`` (the stage refuses the input: exit 2 naming ``files`` and the evidence);
    ``skipped`` (nothing to measure; ``evidence`` says why).
    """

    name: str
    """Dotted, stage first: ``align_lazma.control_position``."""
    compares: str
    """What is compared with what, in words."""
    measured: Optional[float]
    threshold: Optional[float]
    unit: str
    result: Literal["pass", "warn", "fail", "skipped"]
    sense: Literal["at_most", "at_least"] = "at_most"
    """``at_most``: the check passes when measured <= threshold; ``at_least``: measured >= threshold."""
    threshold_basis: str = ""
    """Where the threshold comes from (e.g. ``5 sigma of the predicted position``)."""
    evidence: str = ""
    """One sentence for the operator when the result is not pass (what it suggests)."""
    files: list[str] = Field(default_factory=list)
    """The input files the check is about (session-relative)."""


class ArtifactModel(Record):
    """An output JSON file: ``format: stereo-session/1`` and ``session_id`` first."""

    format: str = FORMAT
    session_id: Optional[str] = None
    checks: Optional[list[CheckRec]] = None
    """The producing stage's consistency checks (:class:`CheckRec`), when it runs any."""
    path: ClassVar[str] = ""
    """The file's path under ``out/`` (configs/pipeline.yaml), for error messages."""

    @classmethod
    def build(cls: type[M], data: dict[str, Any], session_id: str | None = None) -> M:
        """Validate stage data (numpy allowed) in write mode: undeclared keys are refused."""
        body = to_plain(dict(data))
        if session_id is not None:
            body["session_id"] = session_id
        return cls.model_validate(body)


def dump(model: BaseModel) -> dict[str, Any]:
    """The model as a JSON-ready dict (the keys that were set: an optional key the writer left out stays out)."""
    return model.model_dump(mode="python", by_alias=True, exclude_unset=True, warnings=False)


def write_artifact(path: Path, model: ArtifactModel) -> None:
    """Write an artifact atomically (temp file + rename; SESSION_FORMAT.md header first).

    The model is re-validated in write mode first, so an instance built with
    ``model_construct`` or mutated after validation cannot smuggle in undeclared keys."""
    data = dump(model)
    type(model).model_validate(data)
    sid = data.pop("session_id", None)
    data.pop("format", None)
    write_json(Path(path), data, sid)


def read_artifact(cls: type[M], path: Path, rel: str | None = None) -> M:
    """Read and check an artifact (read mode: unknown keys ignored).

    Raises
    ------
    InputFileError
        The file is missing, not JSON, has another ``format``, or a declared key is missing
        or of the wrong type (the message names the first offending field).
    """
    rel = rel or cls.path or Path(path).name
    data = read_json(Path(path), rel)
    if not isinstance(data, dict):
        raise InputFileError(rel, "not a JSON object")
    fmt = data.get("format", FORMAT)
    if fmt != FORMAT:
        raise InputFileError(f"{rel}: format", f"{fmt!r} is not {FORMAT!r}")
    try:
        return cls.model_validate(data, context=READ)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise InputFileError(f"{rel}: {loc}" if loc else rel, err["msg"]) from None


# --------------------------------------------------------------------------- shared records


class RigidTransform(Record):
    """``{"R": 3x3 row-major, "t": [x, y, z] mm}``: ``X_b = R @ X_a + t``."""

    R: list[list[float]]
    t: list[float]


class CommandRec(Record):
    """An arm command (SESSION_FORMAT.md): azimuth deg, radius mm, height mm."""

    az_deg: float
    r_mm: float
    h_mm: float


class NamedMatrix(Record):
    """A square matrix with its row/column names (covariance or correlation)."""

    names: list[str]
    matrix: list[list[Optional[float]]]
    units: Optional[str] = None


class Parameter(Record):
    """One adjusted parameter: value and σ (``unit`` when given)."""

    name: str
    value: Optional[float]
    sigma: Optional[float]
    unit: Optional[str] = None


Vec2 = list[float]
Vec3 = list[float]
Mat = list[list[Optional[float]]]
Num = Optional[float]

__all__ = ["ArtifactModel", "CheckRec", "Record", "RigidTransform", "CommandRec", "NamedMatrix", "Parameter", "Vec2",
           "Vec3", "Mat", "Num", "write_artifact", "read_artifact", "to_plain", "dump", "Field", "READ"]
