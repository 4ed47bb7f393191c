"""What the report reads: typed artifacts (:mod:`pipeline.artifacts`), rasters, images, the
engine's records, and which stage made what (from the pipeline definition)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from pipeline.artifacts import (
    SCHEMAS,
    ArtifactModel,
    Evaluation,
    RunState,
    StageMetrics,
    read_artifact,
    read_dem_raster,
)
from pipeline.common.errors import InputFileError
from pipeline.common.io import file_rows, row_axis_of
from pipeline.engine.config import PipelineDef, load_pipeline

M = TypeVar("M", bound=ArtifactModel)


@dataclass(frozen=True)
class ReportOptions:
    """Size knobs of the page (see ``stages.render_report.Params``)."""

    max_image_px: int = 900
    jpeg_quality: int = 80
    max_overlays: int = 64
    thumb_px: int = 240


class Sources:
    """Read access to the report's inputs (artifact name → path); records every problem.

    JSON artifacts are read with their schema (``SCHEMAS``); an unreadable or malformed one
    is a problem shown on the page, and the section that needs it says so."""

    def __init__(self, inputs: Mapping[str, Path]):
        self.inputs = dict(inputs)
        self.problems: list[str] = []
        self._cache: dict[str, Any] = {}

    def path(self, name: str) -> Path | None:
        p = self.inputs.get(name)
        return Path(p) if p is not None and Path(p).exists() else None

    def _read(self, key: str, cls: type[M], p: Path | None, rel: str) -> M | None:
        if key in self._cache:
            return self._cache[key]
        out = None
        if p is not None:
            try:
                out = read_artifact(cls, p, rel)
            except Exception as exc:   # shown on the page, never raised: the report is always written
                self.problems.append(f"{getattr(exc, 'where', rel)}: {getattr(exc, 'what', exc)}")
        self._cache[key] = out
        return out

    def artifact(self, name: str) -> Any:
        """The typed artifact ``name`` (configs/pipeline.yaml), or None when absent/unreadable."""
        cls = SCHEMAS[name]
        return self._read(name, cls, self.path(name), cls.path)

    def evaluation(self) -> Evaluation | None:
        return self._read("evaluation", Evaluation, self.path("evaluation"), "evaluation.json")

    def run_state(self) -> RunState | None:
        return self._read("run", RunState, self.path("run"), "state.json")

    def _grid(self) -> Any:
        """The DEM grid (``dem.json``) the rasters of ``dem/`` are on, None when it is unreadable."""
        return self.artifact("dem_meta")

    def _kept(self, key: str, read: Any) -> Any:
        """``read()``, once per key (the DEM and target sections and the explorer read the same
        rasters and images); arrays kept read-only, so that no section changes another's."""
        if key not in self._cache:
            out = read()
            if isinstance(out, np.ndarray):
                out.flags.writeable = False
            self._cache[key] = out
        return self._cache[key]

    def tif(self, name: str) -> np.ndarray | None:
        """A raster on the DEM grid in memory order (row 0 the smallest Y; :func:`read_dem_raster`),
        or None when it, or the ``dem.json`` that says its row order, is absent or unreadable
        (read once)."""
        return self._kept(f"tif:{name}", lambda: self._tif(name))

    def _tif(self, name: str) -> np.ndarray | None:
        p, grid = self.path(name), self._grid()
        if p is None or grid is None:
            return None
        try:
            return read_dem_raster(p, grid, f"dem/{p.name}")
        except InputFileError as exc:
            self.problems.append(exc.line().removeprefix("error: "))
            return None
        except Exception as exc:   # shown on the page, never raised: the report is always written
            self.problems.append(f"{p.name}: cannot read TIFF ({exc.__class__.__name__})")
            return None

    def grid_image(self, name: str) -> np.ndarray | None:
        """An image on the DEM grid (``ortho``) in memory order, like :meth:`tif` (read once)."""
        return self._kept(f"grid_image:{name}", lambda: self._grid_image(name))

    def _grid_image(self, name: str) -> np.ndarray | None:
        img, grid = self.image(self.path(name)), self._grid()
        if img is None or grid is None:
            return None
        try:
            return np.ascontiguousarray(file_rows(img, row_axis_of(grid)))
        except ValueError as exc:
            self.problems.append(f"dem/dem.json: {exc}")
            return None

    def image(self, p: Path | None) -> np.ndarray | None:
        img, problem = decode_image(p)
        if problem:
            self.problems.append(problem)
        return img

    @cached_property
    def metrics(self) -> dict[str, StageMetrics]:
        """``metrics/<stage>.json`` by stage name."""
        folder = self.path("metrics")
        out: dict[str, StageMetrics] = {}
        if folder is None or not folder.is_dir():
            return out
        for f in sorted(folder.glob("*.json")):
            m = self._read(f"metrics/{f.name}", StageMetrics, f, f"metrics/{f.name}")
            if m is not None:
                out[m.stage] = m
        return out


_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))


def _jpeg_side(p: Path) -> int | None:
    """The larger side of a JPEG file from its header (PIL reads no pixels), or None."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(p) as im:
            return max(im.size) if im.format == "JPEG" else None
    except (OSError, UnidentifiedImageError):
        return None


def decode_image(p: Path | None, min_side: int | None = None) -> tuple[np.ndarray | None, str | None]:
    """An image file as read (alpha dropped), or None and, when the file exists but does not
    decode, the problem to list (safe in any thread: it records nothing itself).

    ``min_side``: the image is wanted only at that size (a thumbnail): a JPEG is decoded at the
    largest of 1/8, 1/4, 1/2 of its size whose larger side still holds ``min_side`` (libjpeg's
    scaled decoding: a 1024² overlay for a 240 px thumbnail in about a tenth of the full decode's
    time), as colour."""
    if p is None or not p.is_file():
        return None, None
    side = _jpeg_side(p) if min_side is not None and p.suffix.lower() in (".jpg", ".jpeg") else None
    flag = next((f for r, f in _REDUCED if side is not None and min_side is not None and side // r >= min_side),
                cv2.IMREAD_UNCHANGED)
    img = cv2.imread(str(p), flag)
    if img is None:
        return None, f"{p.name}: cannot decode image"
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return img, None


@dataclass
class Ctx:
    """Everything a section builder may use."""

    src: Sources
    run: RunState
    manifest: Any
    session_root: Path | None
    opts: ReportOptions
    pipe: PipelineDef
    session_warnings: list[str] = field(default_factory=list)

    @property
    def metrics(self) -> dict[str, StageMetrics]:
        return {k: v for k, v in self.src.metrics.items() if k != "render_report"}

    def producer(self, artifact: str) -> str | None:
        """The stage that writes ``artifact`` (the pipeline definition)."""
        try:
            return self.pipe.producer(artifact)
        except KeyError:
            return None

    def stage_line(self, stage: str | None) -> str:
        if stage is None:
            return "no stage writes it"
        st = self.run.stages.get(stage)
        if st is None:
            return f"{stage}: no record in this run"
        return f"{stage}: {st.status}" + (f" ({st.reason})" if st.reason else "")

    def missing(self, sec: Any, names: list[str]) -> list[str]:
        """Artifacts of ``names`` that are absent, noted on the section with their producer's status."""
        absent = [n for n in names if self.src.path(n) is None]
        for n in absent:
            sec.missing.append(f"{self.pipe.artifacts.get(n, n)} — {self.stage_line(self.producer(n))}")
        return absent


def load_pipe() -> PipelineDef:
    return load_pipeline()
