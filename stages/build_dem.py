"""Stage ``build_dem``: the dense DEM of the working area from the survey pair.

Reads ``survey/left.png``, ``survey/right.png``, ``orientation.json`` and
``registration.json``. Rectifies the pair with the adjusted orientation, matches it
densely (SGBM both ways, left–right check, sub-pixel refinement), triangulates every
matched pixel to BSK → OSK → OSKM, drops outliers (pixels inconsistent with the local plane of
their neighbours in the disparity map, and the near side of depth steps), and finds the height at
every cell centre of a regular OSKM X/Y grid (the paper: heights at the cell centres by
bilinear interpolation; NaN where there is no data). The grid is ``survey.dem`` when the
manifest gives it, else the area both cameras see (5 mm cells).

Writes ``dem/dem.tif`` (float32 OSKM Z, mm; every raster a north-up GeoTIFF on the grid, OSKM mm),
``dem/dem.json`` (grid, flag meanings,
figures), ``dem/dem_sigma.tif`` (height σ, mm), ``dem/dem_flags.tif`` (uint8 bits:
1 shadow-estimated, 2 occluded from one camera, 4 interpolated), ``dem/mesh.ply`` (grid
triangulation with vertex colours from the texture camera, open3d-readable) and
``dem/ortho.png`` (8-bit gray on the DEM grid, north-up as the GeoTIFFs, unknown cells 0) with its
world file ``dem/ortho.pgw``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal, TypeVar

import numpy as np
import rasterio.crs  # noqa: F401 — write_geotiff's (it imports it lazily): here, the engine imports it with this
import rasterio.io  # noqa: F401   module ahead, in detect_marks' wait, not beside align_lazma (0.11 s CPU)
from pydantic import Field

from pipeline.artifacts import CheckRec, DemMeta, write_artifact
from pipeline.common.errors import InputFileError, StageFailure
from pipeline.common.images import read_gray, to_uint8
from pipeline.common.io import write_geotiff, write_grid_png, write_mesh_ply, write_world_file
from pipeline.common.seeding import seed_opencv
from pipeline.common.workers import worker_count
from pipeline.engine.stage import StageContext, StageResult, dataclass_params, settings
from pipeline.photogrammetry.checks import enforce, warnings_of
from pipeline.photogrammetry.dem import FLAG_MEANINGS, DemGrid, DemParams, build_survey_dem, grid_mesh, orthoimage
from pipeline.photogrammetry.dem.dense import MatchParams
from pipeline.photogrammetry.dem.rectify import stereo_rectify, with_maps
from pipeline.photogrammetry.rig import Registration, Rig, load_registration, load_rig
from pipeline.photogrammetry.survey_checks import PairParams, check_picks, check_survey_pair
from pipeline.session.manifest import Session

LEFT, RIGHT = "survey/left.png", "survey/right.png"
T = TypeVar("T")


class Params(dataclass_params("DemSettings", MatchParams, DemParams, defaults={"lr_scale": 2})):  # type: ignore[misc]
    """Parameters of ``build_dem``: every field of :class:`pipeline.photogrammetry.dem.dense.MatchParams` and
    :class:`pipeline.photogrammetry.dem.DemParams` (same names, types and defaults, documented there), and
    the stage's own below.

    One default differs from the library's: ``lr_scale = 2``, the right-reference pass of the
    left–right check at half resolution (it costs an eighth of a full pass; on bench and
    bench_small the DEM is the same).
    """

    texture: Literal["left", "right"] = "left"
    """Camera whose image textures the mesh and the orthoimage."""
    mesh_max_jump_mm: float = 20.0
    """No mesh triangle spans a larger height difference, mm."""
    max_cells: int = 4_000_000
    """Refuse grids with more cells than this (a manifest typo would exhaust memory)."""
    coarsen: int = Field(default=1, ge=1, le=16)
    """Cells this many times larger than the grid's (``survey.dem.cell_mm`` or ``cell_mm``), for a
    quick look (preset ``fast``)."""
    pair_check: bool = True
    """Check the survey pair against the rig before matching it densely
    (:mod:`pipeline.photogrammetry.survey_checks`): a copy, a swapped pair, an image of another
    session or noise is refused."""
    pick_sigma_px: float = 0.3
    """σ of an operator pick, px per coordinate (as ``compute_targets.pick_sigma_px``): the picks
    check's σ of a pick's height."""
    pick_sigma_floor_mm: float = 0.3
    """Smallest height σ given to a pick on this DEM, mm, written in ``dem.json``: ``compute_targets``
    (a ``survey/dem_picks.csv`` row) and ``map_placement`` (every cell) read it from there, so the two
    agree and neither waits for the other. The DEM's own σ (``dem_sigma.tif``) and the terrain's
    spread about a plane over the 4×4 cells around the pick are used when larger; the orientation
    and registration add their part on top."""
    picks_k_sigma: float = 3.0
    """A pick disagrees with the DEM beyond this many combined σ (pick ⊕ DEM)."""
    picks_refuse_fraction: float = 0.5
    """The DEM is refused when more than this fraction of the picks disagree with it."""


def preflight(session: Session, params: Params) -> None:
    """What can be refused before any stage runs (``python -m pipeline validate``): the DEM grid
    of ``survey.dem`` against ``max_cells`` and the spike filter (:func:`_grid`)."""
    _grid(session, params)


def _grid(session: Session, params: Params) -> DemGrid | None:
    spec = session.manifest.survey.dem
    if spec is None:
        return None
    g = DemGrid.from_extent((spec.x_mm[0], spec.x_mm[1]), (spec.y_mm[0], spec.y_mm[1]),
                            spec.cell_mm * params.coarsen)
    if g.rows * g.cols > params.max_cells:
        raise StageFailure("session.yaml: survey.dem", f"{g.rows}x{g.cols} cells exceed {params.max_cells}")
    if g.rows * g.cols <= params.spike_max_cells:     # measured: a 3x3 grid of 5 mm cells on bench_small
        raise StageFailure("session.yaml: survey.dem",   # ends with no cell, a 4x4 one is whole
                           f"{g.rows}x{g.cols} cells: the spike filter removes a group of at most "
                           f"spike_max_cells ({params.spike_max_cells}) cells, i.e. this whole grid; "
                           f"the grid needs more than {params.spike_max_cells} cells")
    return g


def match_params(params: Params) -> MatchParams:
    """The matcher settings of these stage parameters."""
    return settings(MatchParams, params)


def run(ctx: StageContext) -> StageResult:
    """Build the dense DEM, its σ and flags, the mesh and the orthoimage."""
    seed_opencv(ctx.seed)
    params: Params = ctx.params
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    # the pair check runs on a thread beside the matching (OpenCV and numpy release the GIL); its
    # verdict is enforced first, so a refused pair is refused as before whatever the matching made of it.
    # The same thread decodes the right image while this one decodes the left (a left image that
    # cannot be read is named first, as before)
    pool = ThreadPoolExecutor(max_workers=1) if worker_count(2) > 1 else None
    try:
        return _run(ctx, params, rig, reg, pool)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


def _now(fn: Callable[..., T], *args: Any) -> Future[T]:
    """``fn(*args)`` at once in this thread, as a done future (an exception kept in it and raised by
    ``result()``, as a pool's future does)."""
    done: Future[T] = Future()
    try:
        done.set_result(fn(*args))
    except Exception as exc:     # noqa: BLE001 — re-raised by done.result()
        done.set_exception(exc)
    return done


def _run(ctx: StageContext, params: Params, rig: Rig, reg: Registration, pool: ThreadPoolExecutor | None
         ) -> StageResult:
    """:func:`run`'s body, ``pool`` its second thread (None: all in this one)."""
    right_read = pool.submit(read_gray, ctx.inputs[f"session:{RIGHT}"], RIGHT) if pool is not None else None
    left = read_gray(ctx.inputs[f"session:{LEFT}"], LEFT)
    right = right_read.result() if right_read is not None else read_gray(ctx.inputs[f"session:{RIGHT}"], RIGHT)
    for rel, img, cam in ((LEFT, left, rig.left), (RIGHT, right, rig.right)):
        if img.shape != (cam.height, cam.width):
            raise InputFileError(rel, f"image is {img.shape[1]}x{img.shape[0]}, the orientation's camera is "
                                      f"{cam.width}x{cam.height}")
    grid = _grid(ctx.session, params)
    mp = match_params(params)
    dp = settings(DemParams, params)
    checks: list[CheckRec] = []
    # the pair check needs the rectified geometry only: it starts before the remap maps are made
    geometry = stereo_rectify(rig.left, rig.right, rig.left_to_right, maps=False)
    pair = None
    if params.pair_check:
        if pool is None:
            checks += enforce(check_survey_pair(left, right, rig, dp.min_depth_mm, PairParams(), geometry))
        else:
            pair = pool.submit(check_survey_pair, left, right, rig, dp.min_depth_mm, PairParams(), geometry)
    rect = with_maps(geometry, rig.left, rig.right)      # once, for the matching
    dp = dataclasses.replace(dp, cell_mm=dp.cell_mm * params.coarsen)
    ctx.log.info("build_dem: checking the survey pair against the rig and matching it")
    try:
        dem = build_survey_dem(left, right, rig, reg.osk_to_oskm, grid, dp, mp, rect=rect)
    finally:
        if pair is not None:
            checks += enforce(pair.result())
    if dem.stats["cells_known"] == 0:
        raise StageFailure(LEFT, "no DEM cell could be measured (no texture matched inside the grid)")
    g = dem.grid
    picks = [p for p in ctx.session.picks() if p.kind in ("manual", "target")]
    uv_l, uv_r = (np.array([getattr(p, s) for p in picks], float).reshape(-1, 2) for s in ("left", "right"))
    # the picks check on the second thread beside the orthoimage and the mesh (all three only read the
    # DEM); its verdict is enforced before anything is written, as before
    picks_check = (pool.submit if pool is not None else _now)(
        check_picks, [p.id for p in picks], uv_l, uv_r, rig, reg.osk_to_oskm, g, dem.z, dem.sigma,
        params.pick_sigma_px, params.picks_k_sigma, params.picks_refuse_fraction)
    try:
        tex_img, tex_cam, tex_pose = (left, rig.left, rig.osk_to_left) if params.texture == "left" else \
            (right, rig.right, rig.osk_to_right)
        oskm_to_cam = tex_pose @ reg.osk_to_oskm.inverse()
        ortho = orthoimage(g, dem.z, tex_img, tex_cam, oskm_to_cam)
        mesh = grid_mesh(g, dem.z, ortho, params.mesh_max_jump_mm)
    finally:
        checks += enforce(picks_check.result())

    out = ctx.outputs
    at = ((g.x0, g.y0), g.cell_mm)       # GeoTIFFs on the grid, OSKM mm (dem.json says the same)

    def geotiffs() -> None:
        write_geotiff(out["dem"], dem.z, *at, description="height, OSKM Z (mm); NaN unknown")
        write_geotiff(out["dem_sigma"], dem.sigma, *at, description="1-sigma height uncertainty (mm)")
        write_geotiff(out["dem_flags"], dem.flags.astype(np.uint8), *at, nodata=None, units="",
                      description="flag bits: 1 shadow-estimated, 2 occluded from one camera, 4 interpolated")

    # the GeoTIFFs on the second thread beside the mesh, the orthoimage and its world file (other files)
    tiffs = (pool.submit if pool is not None else _now)(geotiffs)
    try:
        if "ortho_world" in out:
            write_world_file(out["ortho_world"], *at, g.rows)
        write_mesh_ply(out["mesh"], mesh)
        write_grid_png(out["ortho"], np.where(np.isfinite(ortho), to_uint8(np.nan_to_num(ortho)), 0))
    finally:
        tiffs.result()

    z = dem.z[np.isfinite(dem.z)]
    s = dem.sigma[np.isfinite(dem.sigma)]
    st = dem.stats
    meta = {
        **g.to_json(),
        "units": "mm",
        "nan_means": "unknown (no measurement, or occluded from one camera)",
        "flags": {"file": "dem_flags.tif", "bits": FLAG_MEANINGS},
        "sigma": {"file": "dem_sigma.tif", "meaning": "1-sigma height uncertainty per cell, mm: the disparity's "
                  "local precision (measured on the disparity map, at least the precision the image's "
                  "texture allows against its noise) times the height change per pixel of "
                  "disparity (range, depth, baseline, the ray against the DEM's surface normal and the "
                  "slope's uncertainty), plus the "
                  "standard error of the point mean where that is the height; filled cells: the sigma and "
                  "relief of the measured cells around them",
                  "sigma_d_px_median": st.get("sigma_d_px_median"),
                  "height_per_disparity_mm_median": st.get("height_per_disparity_mm_median")},
        "pick_sigma_floor_mm": params.pick_sigma_floor_mm,
        "ortho": {"file": "ortho.png", "rows": "north-up: row 0 = largest Y, as dem.tif", "unknown": 0,
                  "world_file": "ortho.pgw (pixel sizes, the y one negative, and the centre of the first "
                                "pixel, OSKM mm)",
                  "texture": params.texture},
        "mesh": {"file": "mesh.ply", "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
                 "texture": params.texture},
        "grid_source": "survey.dem" if grid is not None else "area both cameras see",
        "method": "rectify (adjusted orientation) → SGBM 3-way both ways + left-right check; pixels whose "
                  "neighbourhood carries no epipolar signal above the image noise left unknown → sub-pixel "
                  "refinement → BSK/OSK/OSKM points → outliers: local-plane test in disparity space, near "
                  "side of depth steps → height at each "
                  "cell centre by intersecting its vertical with the bilinearly interpolated disparity surface",
        # timings go to the metrics only: an artifact's bytes must not change between
        # identical runs, or every stage downstream of it would rerun
        "stats": {k: v for k, v in st.items() if k != "timings_s"},
        "checks": checks,
    }
    write_artifact(out["dem_meta"], DemMeta.build(meta, ctx.session.id))

    n = g.rows * g.cols
    metrics = {
        "cells": float(n), "known_fraction": st["known_fraction"],
        "filled_fraction": st["cells_filled"] / n, "occluded_fraction": st["cells_occluded"] / n,
        "shadow_fraction": st["cells_shadow"] / n,
        "z_min_mm": float(z.min()), "z_max_mm": float(z.max()),
        "sigma_median_mm": float(np.median(s)) if s.size else float("nan"),
        "sigma_p95_mm": float(np.percentile(s, 95)) if s.size else float("nan"),
        "lr_sigma_px": float(st["lr_sigma_px"]), "matched_fraction": st["matched_fraction"],
        "n_disp_px": float(st["n_disp_px"]),
    }
    warnings = warnings_of(checks)
    if st["known_fraction"] < 0.5:
        warnings.append(f"dem: only {100 * st['known_fraction']:.0f} % of the grid cells have a height")
    details = {"timings_s": st["timings_s"], "grid": g.to_json(), "stats": st}
    return StageResult(metrics=metrics, details=details, warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("build_dem")
