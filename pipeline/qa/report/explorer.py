"""The target explorer: the data the inline script (``reports/explorer.js``) needs, taken
from the artifacts and nothing else.

* the DEM heights (``dem/dem.tif``, float32, read in memory order: row 0 = smallest Y) at full
  resolution, so that
  the script's bilinear height equals :func:`pipeline.photogrammetry.targets.dem_height`;
* the DEM's own σ (``dem/dem_sigma.tif``), same grid;
* the predicted 3σ placement radius and height σ of a DEM pick on the coarse grid
  ``targets.json: placement_grid`` (written by ``compute_targets``; its spacing is shown);
* the radial terms the commands compensate (``targets.json: kinematic_compensation``) and
  the arm's limits (the manifest), so that the script computes ``(az, r, h)`` and the
  reachability as :func:`pipeline.photogrammetry.targets.command_for_point` and
  :func:`~pipeline.photogrammetry.targets.reachability` do: ``az = atan2(x, y)``,
  ``r = (hypot(x, y) − dr_mm) / r_scale``, ``h = z``.

The arrays travel as base64 little-endian float32 inside a ``<script type="application/json">``.
"""

from __future__ import annotations

import base64
from typing import Any

import cv2
import numpy as np

from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Block
from pipeline.qa.report.inputs import Ctx


def f32(a: np.ndarray) -> str:
    """base64 of a little-endian float32 array, row-major (NaN kept)."""
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


def explorer_data(ctx: Ctx, tg: Any) -> dict[str, Any] | None:
    dem = ctx.src.tif("dem")
    meta = ctx.src.artifact("dem_meta")
    if dem is None or meta is None or tuple(dem.shape) != tuple(meta.shape):
        return None
    rows, cols = dem.shape
    sig = ctx.src.tif("dem_sigma")
    ortho = ctx.src.grid_image("ortho")
    if ortho is not None:
        bg = rp.as_uint8(ortho)
    else:
        shade = rp.hillshade(dem, meta.cell_mm)
        bg = (np.nan_to_num(shade, nan=0.85) * 255).astype(np.uint8)
    bg = cv2.flip(bg, 0)                       # row 0 (smallest Y) at the bottom: +Y up on the screen
    k = max(1, int(round(720 / max(bg.shape[1], 1))))
    if k > 1:
        bg = cv2.resize(bg, (bg.shape[1] * k, bg.shape[0] * k), interpolation=cv2.INTER_NEAREST)
    lim = ctx.manifest.manipulator.limits
    kin = tg.kinematic_compensation
    pg = tg.placement_grid
    data: dict[str, Any] = {
        "grid": {"x0": meta.origin_mm[0], "y0": meta.origin_mm[1], "cell": meta.cell_mm, "rows": rows, "cols": cols},
        "z": f32(dem),
        "sz": f32(sig) if sig is not None and sig.shape == dem.shape else None,
        "kin": {"r_scale": kin.r_scale, "dr_mm": kin.dr_mm} if kin is not None else {"r_scale": 1.0, "dr_mm": 0.0},
        "kin_source": "targets.json: kinematic_compensation" if kin is not None else "none (r_scale 1, dr 0)",
        "limits": {"az_deg": list(lim.az_deg), "r_mm": list(lim.r_mm), "h_mm": list(lim.h_mm)},
        "bound": tg.requirement_mm if tg.requirement_mm is not None else ctx.manifest.requirements.target_error_mm,
        "pg": None,
        "targets": [{"id": tid, "x": t.xyz_oskm[0], "y": t.xyz_oskm[1], "verdict": t.verdict or ""}
                    for tid, t in tg.targets.items() if t.xyz_oskm is not None],
    }
    if pg is not None:
        r3 = np.asarray([[np.nan if v is None else v for v in r] for r in pg.radius_3sigma_mm], float)
        szg = np.asarray([[np.nan if v is None else v for v in r] for r in pg.sigma_z_mm], float)
        def grid(m: Any) -> np.ndarray:
            return np.asarray([[np.nan if v is None else v for v in r] for r in m], float)

        data["pg"] = {"x0": pg.origin_mm[0], "y0": pg.origin_mm[1], "step": pg.step_mm, "rows": pg.shape[0],
                      "cols": pg.shape[1], "r3": f32(r3), "sz": f32(szg),
                      "vz": f32(grid(pg.chain_var_z_mm2)) if pg.chain_var_z_mm2 is not None else None,
                      "tr": f32(grid(pg.chain_trace_mm2)) if pg.chain_trace_mm2 is not None else None,
                      "floor": pg.sigma_floor_mm}
    return {"data": data, "image": rp.image_uri(bg, 10_000, ctx.opts.jpeg_quality)}


def explorer_block(ctx: Ctx, tg: Any) -> Block | None:
    ex = explorer_data(ctx, tg)
    if ex is None:
        return None
    pg = ex["data"]["pg"]
    spacing = (f"height σ and 3σ placement radius as compute_targets would give a DEM pick there: the pick's own "
               f"height σ (max of the σ floor, the terrain's spread, dem_sigma.tif) at the point, the orientation "
               f"and registration part interpolated on targets.json's placement grid ({pg['step']:g} mm nodes)"
               if pg else "targets.json has no placement grid: no predicted σ")
    return {"kind": "explorer", "title": "Target explorer", "image": ex["image"], "data": ex["data"],
            "caption": "Point at the orthoimage (OSKM, +Y up) to read the point; click to hold it and get its "
                       "dem_picks.csv line (x, y rounded to 0.01 mm; the command is computed from the rounded "
                       f"values). Height: the DEM, bilinear; command: compensates {ex['data']['kin_source']}; "
                       f"{spacing}."}
