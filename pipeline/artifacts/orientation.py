"""``orientation.json`` (stage ``orient``): interior and exterior orientation of the rig.

Spec fields (SESSION_FORMAT.md, out/): ``cameras.left/right`` (``fx, fy, cx, cy, dist``),
``left_to_right``, ``bsk_to_osk``, ``osk_to_left``, ``osk_to_right``, ``<position>_to_osk``
per position (declared as extra keys matching ``*_to_osk``), ``baseline_mm``,
``parameters``, ``rms_px``, ``n_observations``, ``n_rejected``.
"""

from __future__ import annotations

from typing import Any, Optional

from pydantic import ValidationInfo, model_validator

from pipeline.artifacts.base import ArtifactModel, NamedMatrix, Num, Parameter, Record, RigidTransform


class CameraRec(Record):
    """OpenCV pinhole camera: px, distortion ``k1, k2, p1, p2, k3``."""

    width: Optional[int] = None
    height: Optional[int] = None
    fx: float
    fy: float
    cx: float
    cy: float
    dist: list[float]


class Cameras(Record):
    left: CameraRec
    right: CameraRec


class PerImage(Record):
    image: str
    n: int
    n_rejected: int = 0
    rms_px: Num = None


class Orientation(ArtifactModel):
    """``orientation.json``; the ``<position>_to_osk`` transforms are the extra keys ending in
    ``_to_osk`` (one per calibration position), checked as transforms."""

    path = "orientation.json"
    cameras: Cameras
    image_size: Optional[list[int]] = None
    left_to_right: RigidTransform
    left_to_bsk: Optional[RigidTransform] = None
    bsk_to_osk: RigidTransform
    osk_to_left: RigidTransform
    osk_to_right: RigidTransform
    reference_position: Optional[str] = None
    baseline_mm: float
    parameters: list[Parameter]
    covariance: Optional[NamedMatrix] = None
    correlations: Optional[NamedMatrix] = None
    rig_covariance: Optional[NamedMatrix] = None
    sigma0: Num = None
    rms_px: Num
    n_observations: int
    n_rejected: int
    per_image: list[PerImage] = []
    rejected: list[dict[str, Any]] = []
    initial: Optional[dict[str, Any]] = None
    x_variance_model: Optional[dict[str, Any]] = None
    x_opencv_crosscheck: Optional[dict[str, Any]] = None

    @model_validator(mode="before")
    @classmethod
    def _positions(cls, data: Any, info: ValidationInfo) -> Any:
        """``<position>_to_osk`` keys are part of the schema: checked as transforms."""
        if isinstance(data, dict):
            for k, v in data.items():
                if k.endswith("_to_osk") and k != "bsk_to_osk":
                    RigidTransform.model_validate(v, context=info.context)
        return data

    @model_validator(mode="after")
    def _no_undeclared_keys(self, info: ValidationInfo) -> Any:
        if info.context and info.context.get("read"):
            return self
        bad = [k for k in (self.model_extra or {}) if not (k.startswith("x_") or k.endswith("_to_osk"))]
        if bad:
            raise ValueError(f"Orientation: undeclared keys {sorted(bad)}")
        return self

    def position_to_osk(self) -> dict[str, RigidTransform]:
        """``{position: <position>_to_osk}`` for every calibration position in the file."""
        return {k[: -len("_to_osk")]: RigidTransform.model_validate(v, context={"read": True})
                for k, v in (self.model_extra or {}).items() if k.endswith("_to_osk")}
