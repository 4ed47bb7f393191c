"""Typed artifacts: one pydantic schema per output JSON, with paired read/write functions.

Writers build a model (:meth:`ArtifactModel.build`, numpy allowed) and call
:func:`write_artifact`; readers call ``read_<artifact>(path)``. The extra-key policy is in
:mod:`pipeline.artifacts.base`. This package imports only :mod:`pipeline.common` and
pydantic, so photogrammetry, stages, QA, engine and bench can all use it.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from pipeline.artifacts.base import (
    ArtifactModel,
    CheckRec,
    CommandRec,
    NamedMatrix,
    Parameter,
    Record,
    RigidTransform,
    read_artifact,
    to_plain,
    write_artifact,
)
from pipeline.artifacts.dem import DemCompare, DemMeta, Grid, as_grid, pick_sigma_floor_mm, read_dem_raster
from pipeline.artifacts.detections import Detections
from pipeline.artifacts.evaluation import Evaluation
from pipeline.artifacts.lazma import Lazma
from pipeline.artifacts.metrics import MetricsSummary, RunState, StageMetrics
from pipeline.artifacts.orientation import Orientation
from pipeline.artifacts.registration import Registration
from pipeline.artifacts.targets import Target, Targets, overall_verdict, target_verdict


def _reader(cls):
    def read(path: Path | str, rel: str | None = None):
        return read_artifact(cls, Path(path), rel)
    read.__name__ = f"read_{cls.__name__.lower()}"
    read.__doc__ = f"Read and check ``{cls.path}`` (:class:`{cls.__name__}`); InputFileError when malformed."
    return read


read_orientation = _reader(Orientation)
read_registration = _reader(Registration)
read_targets = _reader(Targets)
read_lazma = _reader(Lazma)
read_dem_meta = _reader(DemMeta)
read_dem_compare = _reader(DemCompare)
read_detections = _reader(Detections)
read_stage_metrics = _reader(StageMetrics)
read_metrics_summary = _reader(MetricsSummary)
read_run_state = _reader(RunState)
read_evaluation = _reader(Evaluation)

#: Artifact name (configs/pipeline.yaml) → schema, for the JSON artifacts.
SCHEMAS: dict[str, type[ArtifactModel]] = {
    "detections": Detections, "orientation": Orientation, "registration": Registration,
    "dem_meta": DemMeta, "dem_compare": DemCompare, "targets": Targets, "lazma": Lazma,
}

__all__ = ["ArtifactModel", "CheckRec", "Record", "RigidTransform", "CommandRec", "NamedMatrix", "Parameter",
           "read_artifact", "write_artifact", "to_plain", "DemCompare", "DemMeta", "Grid", "as_grid",
           "pick_sigma_floor_mm", "read_dem_raster",
           "Detections", "Evaluation",
           "Lazma",
           "MetricsSummary", "RunState", "StageMetrics", "Orientation", "Registration", "Target", "Targets",
           "overall_verdict", "target_verdict", "SCHEMAS", "partial"] + [n for n in dir() if n.startswith("read_")]


_BY_NAME: dict[str, type[ArtifactModel]] = {
    "orientation.json": Orientation, "registration.json": Registration, "targets.json": Targets,
    "lazma.json": Lazma, "dem.json": DemMeta, "compare.json": DemCompare, "detections.json": Detections,
    "evaluation.json": Evaluation, "metrics.json": MetricsSummary, "run.json": RunState,
}


def read_checked(path: Path | str) -> dict:
    """An artifact read through the schema its file name names, as a plain dict (the keys
    the file set, checked): for scripts (bench/) that keep dict logic."""
    from pipeline.artifacts.base import dump

    p = Path(path)
    return dump(read_artifact(_BY_NAME[p.name], p))
