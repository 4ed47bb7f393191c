"""Stage ``build_manual_dem``: the operator's manual DEM and its comparison with the dense DEM.

Reads ``survey/picks.csv`` (the ``manual`` rows), ``orientation.json``,
``registration.json`` and the dense DEM (``dem/dem.tif`` + ``dem/dem.json``). Each manual
pick pair is triangulated (BSK → OSK → OSKM) and the points are interpolated linearly
(over their Delaunay triangulation) onto the dense DEM's grid; NaN outside their convex
hull. Writes ``dem/manual_dem.tif`` and ``dem/compare.json``:

* ``dense_at_points``: the dense DEM sampled (bilinearly) at each manual point's X, Y minus
  the point's height: mean, RMS, max, percentiles. This measures the dense DEM.
* ``dense_minus_manual``: dense − manual over the cells both cover, with the same figures
  and a coarse difference map. This mostly measures the linear interpolation between a
  few dozen points (the manual surface cuts every rock and crater between them), and the
  file says so.
"""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import DemCompare, read_dem_raster, write_artifact
from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json, write_geotiff
from pipeline.common.seeding import seed_opencv
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.dem import DemGrid, finite_stats, sample_dem
from pipeline.photogrammetry.geometry import triangulate_pixels
from pipeline.photogrammetry.rig import load_registration, load_rig


class Params(StageParams):
    """Parameters of ``build_manual_dem``."""

    max_ray_gap_mm: float = 5.0
    """A manual pick whose two rays pass farther apart than this (mm) is a bad pick: left out."""
    min_points: int = 3
    """Fewest manual points that make a manual DEM (a triangle)."""
    diff_map_max_side: int = 64
    """The coarse difference map in compare.json has at most this many cells per side."""


def manual_points(ctx: StageContext, params: Params, warnings: list[str]) -> tuple[list[str], np.ndarray]:
    """Ids and OSKM points (N, 3), mm, of the usable ``manual`` picks."""
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    picks = [p for p in ctx.session.picks() if p.kind == "manual"]
    if not picks:
        return [], np.zeros((0, 3))
    uv_l = np.array([p.left for p in picks], float)
    uv_r = np.array([p.right for p in picks], float)
    X_osk, gap = triangulate_pixels(uv_l, uv_r, rig.left, rig.right, rig.osk_to_left, rig.osk_to_right)
    X = reg.osk_to_oskm.apply(X_osk)
    ok = np.isfinite(X).all(1) & (gap <= params.max_ray_gap_mm)
    for p, g in zip(picks, gap):
        if not g <= params.max_ray_gap_mm:
            warnings.append(f"survey/picks.csv: manual pick {p.id}: rays {g:.1f} mm apart (> "
                            f"{params.max_ray_gap_mm} mm), left out")
    return [p.id for p, k in zip(picks, ok) if k], X[ok]


def interpolate_points(grid: DemGrid, P: np.ndarray) -> np.ndarray:
    """Linear interpolation of points (N, 3) (OSKM, mm) at the grid's cell centres over
    their Delaunay triangulation; (rows, cols) float32, NaN outside the convex hull."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    X, Y = grid.centers()
    try:
        f = LinearNDInterpolator(P[:, :2], P[:, 2], fill_value=np.nan)
    except (QhullError, ValueError):
        return np.full(grid.shape, np.nan, np.float32)      # collinear or duplicate points
    return f(X, Y).astype(np.float32)


def coarse_map(diff: np.ndarray, max_side: int) -> tuple[list[list[float | None]], int]:
    """Block means (NaN-aware) of a map, at most ``max_side`` blocks per side; (rows of values
    with None for empty blocks, block size in cells)."""
    rows, cols = diff.shape
    b = max(1, int(np.ceil(max(rows, cols) / max_side)))
    R, C = int(np.ceil(rows / b)), int(np.ceil(cols / b))
    pad = np.full((R * b, C * b), np.nan)
    pad[:rows, :cols] = diff
    blocks = pad.reshape(R, b, C, b)
    n = np.isfinite(blocks).sum((1, 3))
    s = np.nansum(blocks, (1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.where(n > 0, s / n, np.nan)
    return [[None if not np.isfinite(v) else round(float(v), 3) for v in row] for row in m], b


def run(ctx: StageContext) -> StageResult:
    """Triangulate the manual picks, grid them, and compare with the dense DEM."""
    seed_opencv(ctx.seed)
    params: Params = ctx.params
    warnings: list[str] = []
    meta = read_json(ctx.inputs["dem_meta"], "dem/dem.json")
    try:
        grid = DemGrid.from_json(meta)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputFileError("dem/dem.json", f"malformed DEM grid ({exc})") from None
    try:
        dense = read_dem_raster(ctx.inputs["dem"], meta, "dem/dem.tif")
    except (KeyError, TypeError, ValueError, IndexError) as exc:   # InputFileError passes through
        raise InputFileError("dem/dem.json", f"malformed DEM grid ({exc})") from None
    ids, P = manual_points(ctx, params, warnings)
    if len(P) >= params.min_points:
        manual = interpolate_points(grid, P)
    else:
        manual = np.full(grid.shape, np.nan, np.float32)
        warnings.append(f"survey/picks.csv: {len(P)} usable manual picks (< {params.min_points}): "
                        "the manual DEM is empty")
    if len(P) >= params.min_points and not np.any(np.isfinite(manual)):
        warnings.append("survey/picks.csv: the manual points are collinear or outside the DEM grid: "
                        "the manual DEM is empty")

    # 1. the dense DEM at the manual points: this measures the dense DEM
    at = sample_dem(grid, dense, P[:, 0], P[:, 1]) if len(P) else np.zeros(0)
    d_pts = at - P[:, 2] if len(P) else np.zeros(0)
    per_point = {i: {"xyz_oskm": P[k].tolist(), "dense_z_mm": at[k], "dense_minus_point_mm": d_pts[k]}
                 for k, i in enumerate(ids)}
    # 2. dense − manual over the cells both cover: this mostly measures the interpolation
    diff = dense.astype(float) - manual.astype(float)
    both = np.isfinite(diff)
    cmap, block = coarse_map(np.where(both, diff, np.nan), params.diff_map_max_side)

    s_pts = finite_stats(d_pts)
    s_cells = finite_stats(diff[both])
    compare = {
        "grid": grid.to_json(),
        "n_manual_points": len(P),
        "dense_at_points": {
            **s_pts, "n_missing": int(np.sum(~np.isfinite(d_pts))),
            "meaning": "dense DEM (bilinear at the manual point's OSKM X, Y) minus the manual point's height, "
                       "mm: a check of the dense DEM at independently measured points",
            "points": per_point,
        },
        "dense_minus_manual": {
            **s_cells, "cells_compared": int(both.sum()),
            "meaning": "dense DEM minus the manual DEM (linear interpolation between the manual points) over "
                       "the cells both cover, mm. It mostly measures the interpolation between the few manual "
                       "points, which cuts through every rock and crater between them, not the dense DEM",
            "coarse_map": {"block_cells": block, "values_mm": cmap,
                           "rows": "row 0 = smallest Y (dem.tif is north-up: its row 0 is the largest Y); "
                                   "each value the mean over block_cells^2 cells"},
        },
    }
    for k in ("mean", "rms", "max_abs", "p50_abs", "p90_abs", "p95_abs", "p99_abs"):
        compare[f"points_{k}_mm"] = s_pts[k]
        compare[f"cells_{k}_mm"] = s_cells[k]
    origin, cell = (grid.x0, grid.y0), grid.cell_mm     # GeoTIFFs on the dense DEM's grid, OSKM mm
    write_geotiff(ctx.outputs["manual_dem"], manual, origin, cell,
                  description="manual DEM height, OSKM Z (mm); NaN unknown")
    if "dem_diff" in ctx.outputs:
        write_geotiff(ctx.outputs["dem_diff"], np.where(both, diff, np.nan), origin, cell,
                      description="dense DEM minus manual DEM (mm); NaN where either is unknown")
    write_artifact(ctx.outputs["dem_compare"], DemCompare.build(compare, ctx.session.id))
    metrics = {"n_manual_points": float(len(P)), "points_rms_mm": s_pts["rms"], "points_mean_mm": s_pts["mean"],
               "points_max_abs_mm": s_pts["max_abs"], "cells_rms_mm": s_cells["rms"],
               "cells_mean_mm": s_cells["mean"], "cells_compared": float(both.sum())}
    return StageResult(metrics=metrics, details={"dense_at_points": s_pts, "dense_minus_manual": s_cells},
                       warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("build_manual_dem")
