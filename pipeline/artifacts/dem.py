"""``dem/dem.json`` (stage ``build_dem``) and ``dem/compare.json`` (stage ``build_manual_dem``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from pipeline.artifacts.base import ArtifactModel, Mat, Num, Record, Vec2, Vec3
from pipeline.common.errors import InputFileError
from pipeline.common.io import memory_origin, read_grid_tif, row_axis_of


class Grid(Record):
    """The DEM grid as ``dem.json`` holds it: OSKM X, Y of the centre of the file's first cell
    (row 0, column 0), cell size, [rows, cols], and the files' row order ``row_axis``: ``"-y"``
    north-up (row 0 the largest Y; what the pipeline writes), ``"+y"`` or absent the version-1
    order (row 0 the smallest Y). Columns run along +X.

    Code works on rasters in memory order (row 0 the smallest Y): :meth:`memory` is this grid
    in that order, and :func:`read_dem_raster` reads any raster of the grid in it."""

    origin_mm: Vec2
    cell_mm: float
    shape: list[int]
    frame: str = "oskm"
    row_axis: Optional[Literal["-y", "+y"]] = None

    def memory(self) -> Grid:
        """The same cells with ``origin_mm`` the centre of the smallest-Y cell, rows along +Y."""
        ax = row_axis_of(self)
        o = memory_origin((self.origin_mm[0], self.origin_mm[1]), self.cell_mm, self.shape[0], ax)
        return Grid(origin_mm=[o[0], o[1]], cell_mm=self.cell_mm, shape=list(self.shape), frame=self.frame,
                    row_axis="+y")

    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the cell edges, mm (x0 < x1, y0 < y1)."""
        m = self.memory()
        h = self.cell_mm / 2
        return (m.origin_mm[0] - h, m.origin_mm[0] + (self.shape[1] - 1) * self.cell_mm + h,
                m.origin_mm[1] - h, m.origin_mm[1] + (self.shape[0] - 1) * self.cell_mm + h)


def as_grid(meta: Grid | Mapping[str, Any]) -> Grid:
    """A ``dem.json``-like grid (record or mapping: ``dem.json``, the truth's ``dem_truth.json``)
    as a :class:`Grid` record, in the file's terms."""
    if isinstance(meta, Grid):
        return Grid(origin_mm=list(meta.origin_mm), cell_mm=meta.cell_mm, shape=list(meta.shape),
                    frame=meta.frame, row_axis=meta.row_axis)
    return Grid(origin_mm=[float(v) for v in meta["origin_mm"]], cell_mm=float(meta["cell_mm"]),
                shape=[int(v) for v in meta["shape"]], frame=str(meta.get("frame", "oskm")),
                row_axis=meta.get("row_axis"))


def read_dem_raster(path: Path, meta: Grid | Mapping[str, Any], rel: str | None = None,
                    keep_dtype: bool = False) -> np.ndarray:
    """Any raster on a DEM grid (``dem.tif``, ``dem_sigma.tif``, ``dem_flags.tif``,
    ``manual_dem.tif``, ``diff.tif``, ``placement_3sigma.tif``, the truth's ``dem_truth*.tif``)
    in memory order: row 0 the smallest OSKM Y, whatever order the file is in.

    The one reader every consumer uses (stages, report, explorer, evaluation, bench).

    Parameters
    ----------
    path : Path
    meta : Grid or mapping
        The grid's ``dem.json`` (or ``dem_truth.json``): its ``row_axis`` gives the file's order.
    rel : str, optional
        The file's name in error messages.
    keep_dtype : bool
        Keep the stored dtype (uint8 flags); otherwise float32.

    Raises
    ------
    InputFileError
        Unreadable file, a shape other than the grid's, or georeferencing contradicting ``row_axis``.
    """
    name = rel or Path(path).name
    try:
        g = as_grid(meta)
        ax = row_axis_of(g)
    except (ValueError, KeyError, TypeError, IndexError) as exc:   # pydantic's ValidationError is a ValueError
        raise InputFileError(name, f"its grid: {exc}") from None
    a = read_grid_tif(Path(path), ax, name, keep_dtype)
    if list(a.shape) != list(g.shape):
        raise InputFileError(name, f"shape {list(a.shape)} differs from dem.json's {list(g.shape)}")
    return a


class DemMeta(Grid, ArtifactModel):
    """``dem/dem.json``."""

    path = "dem/dem.json"
    units: Optional[str] = None
    nan_means: Optional[str] = None
    flags: Optional[dict[str, Any]] = None
    """``{file, bits: {bit value: meaning}}``."""
    sigma: Optional[dict[str, Any]] = None
    """``{file, meaning}`` and, optionally, ``sigma_d_px_median`` (the median disparity σ at the
    measured cells, px) and ``height_per_disparity_mm_median`` (the median height change per px of
    disparity, mm/px) of the σ model (:mod:`pipeline.photogrammetry.dem.sigma`)."""
    pick_sigma_floor_mm: Optional[float] = None
    """The least height σ of a pick on this DEM, mm (build_dem's ``pick_sigma_floor_mm``): a DEM
    pick's height σ is ``max(floor, terrain spread, dem_sigma)`` in ``compute_targets`` and
    ``map_placement`` alike."""
    ortho: Optional[dict[str, Any]] = None
    mesh: Optional[dict[str, Any]] = None
    grid_source: Optional[str] = None
    method: Optional[str] = None
    stats: Optional[dict[str, Any]] = None

    def grid(self) -> Grid:
        """The grid in the file's terms (``row_axis`` as written); ``.memory()`` for memory order."""
        return Grid(origin_mm=self.origin_mm, cell_mm=self.cell_mm, shape=self.shape, frame=self.frame,
                    row_axis=self.row_axis)

    def flag_bits(self) -> dict[int, str]:
        bits = (self.flags or {}).get("bits") or {}
        return {int(k): str(v) for k, v in bits.items()}


def pick_sigma_floor_mm(meta: Mapping[str, Any], rel: str = "dem/dem.json") -> float:
    """``dem.json``'s :attr:`DemMeta.pick_sigma_floor_mm` (mm), checked: a σ ≥ 0.

    Raises
    ------
    InputFileError
        The field is missing (a ``dem.json`` of an older build_dem) or not a finite σ ≥ 0.
    """
    v = meta.get("pick_sigma_floor_mm")
    if v is None:
        raise InputFileError(rel, "no pick_sigma_floor_mm (written by an older build_dem): run build_dem again")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise InputFileError(rel, f"pick_sigma_floor_mm {v!r} is not a height σ ≥ 0 (mm)")
    return float(v)


class PointDiff(Record):
    xyz_oskm: Vec3
    dense_z_mm: Num = None
    dense_minus_point_mm: Num = None


class DiffStats(Record):
    """Statistics of a difference, mm (``n`` values)."""

    n: int
    mean: Num = None
    rms: Num = None
    max_abs: Num = None
    p50_abs: Num = None
    p90_abs: Num = None
    p95_abs: Num = None
    p99_abs: Num = None
    meaning: Optional[str] = None


class AtPoints(DiffStats):
    n_missing: int = 0
    points: dict[str, PointDiff] = {}


class CoarseMap(Record):
    block_cells: int
    values_mm: Mat
    rows: Optional[str] = None


class AtCells(DiffStats):
    cells_compared: int = 0
    coarse_map: Optional[CoarseMap] = None


class DemCompare(ArtifactModel):
    """``dem/compare.json``: the dense DEM against the manual points and the manual DEM."""

    path = "dem/compare.json"
    grid: Optional[Grid] = None
    n_manual_points: int
    dense_at_points: Optional[AtPoints] = None
    dense_minus_manual: Optional[AtCells] = None
    points_mean_mm: Num = None
    cells_mean_mm: Num = None
    points_rms_mm: Num = None
    cells_rms_mm: Num = None
    points_max_abs_mm: Num = None
    cells_max_abs_mm: Num = None
    points_p50_abs_mm: Num = None
    cells_p50_abs_mm: Num = None
    points_p90_abs_mm: Num = None
    cells_p90_abs_mm: Num = None
    points_p95_abs_mm: Num = None
    cells_p95_abs_mm: Num = None
    points_p99_abs_mm: Num = None
    cells_p99_abs_mm: Num = None
    note: Optional[str] = None
