"""``dem/dem.json`` (stage ``build_dem``) and ``dem/compare.json`` (stage ``build_manual_dem``)."""

from __future__ import annotations

from typing import Any, Optional

from pipeline.artifacts.base import ArtifactModel, Mat, Num, Record, Vec2, Vec3


class Grid(Record):
    """The DEM grid: OSKM X, Y of the centre of cell [0, 0], cell size, [rows, cols];
    columns along +X, rows along +Y (row 0 has the smallest Y)."""

    origin_mm: Vec2
    cell_mm: float
    shape: list[int]
    frame: str = "oskm"

    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the cell edges, mm."""
        h = self.cell_mm / 2
        return (self.origin_mm[0] - h, self.origin_mm[0] + (self.shape[1] - 1) * self.cell_mm + h,
                self.origin_mm[1] - h, self.origin_mm[1] + (self.shape[0] - 1) * self.cell_mm + h)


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
    disparity, mm/px) of the σ model (:mod:`pipeline.photogrammetry.dem_sigma`)."""
    ortho: Optional[dict[str, Any]] = None
    mesh: Optional[dict[str, Any]] = None
    grid_source: Optional[str] = None
    method: Optional[str] = None
    stats: Optional[dict[str, Any]] = None

    def grid(self) -> Grid:
        return Grid(origin_mm=self.origin_mm, cell_mm=self.cell_mm, shape=self.shape, frame=self.frame)

    def flag_bits(self) -> dict[int, str]:
        bits = (self.flags or {}).get("bits") or {}
        return {int(k): str(v) for k, v in bits.items()}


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
