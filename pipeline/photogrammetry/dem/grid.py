"""The DEM grid (SESSION_FORMAT.md, ``dem/dem.json``), its flags, and the binning of points into cells.
"""


from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.common.io import ROW_AXIS_NORTH_UP, file_origin, memory_origin, row_axis_of

FLAG_SHADOW = 1
FLAG_OCCLUDED = 2
FLAG_FILLED = 4
FLAG_MEANINGS = {
    str(FLAG_SHADOW): "shadow: the cell centre lies in a cast shadow in the texture image; height estimated "
                      "from the shadowed texture where it allowed",
    str(FLAG_OCCLUDED): "occluded: the cell is hidden from one camera (height NaN unless measured)",
    str(FLAG_FILLED): "filled: no measurement at the cell centre; height interpolated from neighbouring cells",
}


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class DemGrid:
    """A regular OSKM X/Y grid.

    Attributes
    ----------
    x0, y0 : float
        OSKM X, Y of the centre of cell [0, 0] in memory order (the smallest-Y cell), mm; the
        files are north-up (:meth:`to_json`).
    cell_mm : float
        Cell size, mm.
    rows, cols : int
        Number of cells along Y, X.
    """

    x0: float
    y0: float
    cell_mm: float
    rows: int
    cols: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def xs(self) -> np.ndarray:
        """(cols,) OSKM X of the cell centres, mm."""
        return self.x0 + self.cell_mm * np.arange(self.cols)

    @property
    def ys(self) -> np.ndarray:
        """(rows,) OSKM Y of the cell centres, mm."""
        return self.y0 + self.cell_mm * np.arange(self.rows)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cells' outer edges, mm."""
        h = self.cell_mm / 2
        return (self.x0 - h, self.x0 + self.cell_mm * (self.cols - 1) + h,
                self.y0 - h, self.y0 + self.cell_mm * (self.rows - 1) + h)

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) OSKM X and Y of every cell centre, mm."""
        return np.meshgrid(self.xs, self.ys)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell (row, col) containing OSKM points (N,), and whether they are inside the grid."""
        c = np.floor((np.asarray(x) - self.x0) / self.cell_mm + 0.5).astype(np.int64)
        r = np.floor((np.asarray(y) - self.y0) / self.cell_mm + 0.5).astype(np.int64)
        inside = (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return r, c, inside

    def to_json(self) -> dict[str, Any]:
        """The ``dem.json`` grid keys of the north-up files the pipeline writes: ``origin_mm`` the
        centre of the file's first cell (the largest-Y row), ``row_axis`` ``"-y"``."""
        o = file_origin((self.x0, self.y0), self.cell_mm, self.rows, ROW_AXIS_NORTH_UP)
        return {"origin_mm": [o[0], o[1]], "cell_mm": self.cell_mm, "shape": [self.rows, self.cols],
                "frame": "oskm", "row_axis": ROW_AXIS_NORTH_UP}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> DemGrid:
        """The grid of a ``dem.json`` of either row order (``row_axis``; absent: version 1, ``"+y"``)."""
        rows = int(d["shape"][0])
        x0, y0 = memory_origin((float(d["origin_mm"][0]), float(d["origin_mm"][1])), float(d["cell_mm"]), rows,
                               row_axis_of(dict(d)))
        return cls(x0, y0, float(d["cell_mm"]), rows, int(d["shape"][1]))

    @classmethod
    def from_extent(cls, x_mm: tuple[float, float], y_mm: tuple[float, float], cell_mm: float) -> DemGrid:
        """Cells tiling the box ``[x0, x1] × [y0, y1]`` (centres half a cell inside)."""
        cols = max(1, int(round((x_mm[1] - x_mm[0]) / cell_mm)))
        rows = max(1, int(round((y_mm[1] - y_mm[0]) / cell_mm)))
        return cls(x_mm[0] + cell_mm / 2, y_mm[0] + cell_mm / 2, float(cell_mm), rows, cols)


def grid_from_points(P: np.ndarray, cell_mm: float, percentiles: tuple[float, float] = (2.0, 98.0),
                     max_cells: int = 1000) -> DemGrid:
    """The default grid: the X/Y extent of the points both cameras see (robust percentiles),
    snapped to whole cells, at most ``max_cells`` cells along each axis (centred cut).

    Parameters
    ----------
    P : (N, 3) array
        Triangulated points, mm, OSKM.
    cell_mm : float
    percentiles : (float, float)
    max_cells : int
    """
    lo = np.percentile(P[:, :2], percentiles[0], axis=0)
    hi = np.percentile(P[:, :2], percentiles[1], axis=0)
    lo = np.floor(lo / cell_mm) * cell_mm
    hi = np.ceil(hi / cell_mm) * cell_mm
    span = np.minimum(hi - lo, max_cells * cell_mm)
    mid = np.round((lo + hi) / 2 / cell_mm) * cell_mm
    lo, hi = mid - np.round(span / 2 / cell_mm) * cell_mm, mid + np.round(span / 2 / cell_mm) * cell_mm
    return DemGrid.from_extent((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), cell_mm)


# --------------------------------------------------------------------------- binning


@dataclass(frozen=True)
class CellStats:
    """Per-cell robust statistics of the triangulated points.

    Attributes
    ----------
    z : (rows, cols) float
        Trimmed mean height, mm (NaN: no point).
    spread : (rows, cols) float
        Standard deviation of the kept heights, mm.
    count : (rows, cols) int
        Number of kept points.
    offset : (rows, cols) float
        Distance from the cell centre to the kept points' X/Y centroid, in cells.
    """

    z: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    offset: np.ndarray


def bin_points(grid: DemGrid, P: np.ndarray, clip_sigma: float = 2.5, floor_mm: float = 0.5) -> CellStats:
    """Robust per-cell mean: mean and σ, then the mean of the points within
    ``clip_sigma·σ + floor_mm`` of it.

    Parameters
    ----------
    grid : DemGrid
    P : (N, 3) array
        Points, mm, OSKM.
    """
    r, c, inside = grid.cell_index(P[:, 0], P[:, 1])
    idx = (r * grid.cols + c)[inside]
    z = P[inside, 2].astype(float)
    n_cells = grid.rows * grid.cols

    def moments(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = np.bincount(idx, weights=w, minlength=n_cells)
        s1 = np.bincount(idx, weights=w * z, minlength=n_cells)
        s2 = np.bincount(idx, weights=w * z * z, minlength=n_cells)
        with np.errstate(invalid="ignore", divide="ignore"):
            m = s1 / n
            v = np.maximum(s2 / n - m * m, 0.0)
        return n, m, np.sqrt(v)

    n, m, s = moments(np.ones_like(z))
    keep = np.abs(z - m[idx]) <= clip_sigma * s[idx] + floor_mm
    w = keep.astype(float)
    n, m, s = moments(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.bincount(idx, weights=w * P[inside, 0], minlength=n_cells) / n
        cy = np.bincount(idx, weights=w * P[inside, 1], minlength=n_cells) / n
    X, Y = grid.centers()
    off = np.hypot(cx - X.ravel(), cy - Y.ravel()) / grid.cell_mm
    m[n == 0] = np.nan
    s[n == 0] = np.nan
    return CellStats(m.reshape(grid.shape), s.reshape(grid.shape), n.astype(np.int64).reshape(grid.shape),
                     off.reshape(grid.shape))
