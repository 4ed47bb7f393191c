"""``detections.json`` (stage ``detect_marks``): per image, the boards and arm marks found,
the detections refused and why."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import ArtifactModel, Mat, Num, Record


class BoardDetection(Record):
    accepted: bool
    n_dots: int
    n_measured: int = 0
    marker_ids: list[int] = []
    reason: Optional[str] = None
    median_sigma_px: Num = None
    homography: Optional[Mat] = None


class ArmMark(Record):
    id: int
    x: float
    y: float
    sigma_px: Num = None
    corners: Optional[Mat] = None
    method: Optional[str] = None


class Rejected(Record):
    """A detection refused: ``kind`` (dot, marker, mark …), where, and the reason."""

    kind: Optional[str] = None
    reason: str = ""
    board: Optional[str] = None
    i: Optional[int] = None
    j: Optional[int] = None
    mark: Optional[str] = None
    id: Optional[int] = None
    x: Num = None
    y: Num = None
    detail: Optional[Any] = None


class ImageDetections(Record):
    rel: str
    kind: str
    """``calibration`` or ``registration``."""
    side: str
    position: Optional[str] = None
    pose: Optional[str] = None
    marks_csv: Optional[str] = None
    overlay: Optional[str] = None
    """Path of the overlay image under ``overlays/marks/``."""
    aruco_ids: list[int] = []
    markers: list[dict[str, Any]] = []
    boards: dict[str, BoardDetection] = {}
    n_dots: int = 0
    arm_marks: dict[str, ArmMark] = {}
    rejected: list[Rejected] = []


class Detections(ArtifactModel):
    """``detections.json``."""

    path = "detections.json"
    images: dict[str, ImageDetections]
    cameras_used: Optional[dict[str, Any]] = None
    camera_prefit: Optional[dict[str, Any]] = None
    boards: list[str] = []
    arm_marks: list[str] = []
    n_images: Optional[int] = None
