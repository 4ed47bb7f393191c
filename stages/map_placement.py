"""Stage ``map_placement``: the placement-accuracy map ``dem/placement_3sigma.tif``.

Reads ``orientation.json``, ``registration.json`` (with the radial terms the commands compensate)
and the DEM (``dem/dem.tif``, ``dem/dem.json`` with the least height σ of a pick on it,
``pick_sigma_floor_mm``, ``dem/dem_sigma.tif``): not ``targets.json``, so it runs beside
``compute_targets``, from the same inputs with the same model. At every DEM cell centre
it predicts the 3σ placement radius (mm) of a command to that point, with the model
``compute_targets`` uses for a ``survey/dem_picks.csv`` row there
(:mod:`pipeline.photogrammetry.placement_map`): rig, registration and kinematic terms, the
pick's height σ from ``dem_sigma``. NaN where the DEM gives no height or the arm cannot reach.
Written as a north-up GeoTIFF on the DEM grid like every raster of ``dem/``: a GIS overlays it
on the DEM, with the requirement (``requirements.target_error_mm``) as a contour.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import ValidationError

from pipeline.artifacts import as_grid, pick_sigma_floor_mm, read_dem_raster
from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json, write_geotiff
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.placement_map import placement_map
from pipeline.photogrammetry.propagation import chain_state
from pipeline.photogrammetry.rig import load_registration, load_rig
from pipeline.photogrammetry.targets import DemGridInfo


class Params(StageParams):
    """Parameters of ``map_placement`` (none: the model's are ``compute_targets``')."""


def run(ctx: StageContext) -> StageResult:
    """Predict the 3σ placement radius at every DEM cell and write it on the DEM grid."""
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    meta = read_json(ctx.inputs["dem_meta"], "dem/dem.json")
    floor = pick_sigma_floor_mm(meta)
    try:
        g = as_grid(meta).memory()
    except (KeyError, TypeError, ValueError, IndexError, ValidationError) as exc:
        raise InputFileError("dem/dem.json", f"malformed DEM grid ({exc})") from None
    dem = read_dem_raster(ctx.inputs["dem"], meta, "dem/dem.tif")
    sig = read_dem_raster(ctx.inputs["dem_sigma"], meta, "dem/dem_sigma.tif") if "dem_sigma" in ctx.inputs else None
    info = DemGridInfo((g.origin_mm[0], g.origin_mm[1]), g.cell_mm, (g.shape[0], g.shape[1]))
    t0, c0 = time.perf_counter(), time.process_time()
    pm = placement_map(dem, info, sig, rig, reg, chain_state(rig, reg), reg.r_scale, reg.dr_mm,
                       floor, ctx.session.manifest.manipulator.limits)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    req = ctx.session.manifest.requirements.target_error_mm
    write_geotiff(ctx.outputs["placement_map"], pm.radius_3sigma_mm, (info.origin_mm[0], info.origin_mm[1]),
                  info.cell_mm, description=f"predicted 3-sigma placement radius of a command to the point (mm); "
                                            f"NaN unknown height or out of reach; requirement {req:g} mm")
    r = pm.radius_3sigma_mm[np.isfinite(pm.radius_3sigma_mm)]
    known = int(np.isfinite(dem).sum())
    metrics = {"cells": float(dem.size), "cells_mapped": float(r.size),
               "reachable_fraction_of_known": float(pm.reachable.sum() / max(known, 1)),
               "within_requirement_fraction": float((r <= req).sum() / max(r.size, 1)),
               "map_seconds": round(seconds, 3), "map_cpu_seconds": round(cpu, 3)}
    if r.size:
        metrics.update(radius_3sigma_min_mm=float(r.min()), radius_3sigma_median_mm=float(np.median(r)),
                       radius_3sigma_max_mm=float(r.max()))
    return StageResult(metrics=metrics, details={"requirement_mm": req})


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("map_placement")
