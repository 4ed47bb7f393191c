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
    mem = meta.grid().memory()              # the arrays' order: row 0 the smallest Y, origin its centre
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
    bound = tg.requirement_mm if tg.requirement_mm is not None else ctx.manifest.requirements.target_error_mm
    pmap = ctx.src.tif("placement_map")
    if pmap is not None and pmap.shape != dem.shape:
        pmap = None
    if pmap is not None:
        bg = requirement_contour(bg, pmap, float(bound), k)
    lim = ctx.manifest.manipulator.limits
    kin = tg.kinematic_compensation
    pg = tg.placement_grid
    data: dict[str, Any] = {
        "grid": {"x0": mem.origin_mm[0], "y0": mem.origin_mm[1], "cell": meta.cell_mm, "rows": rows, "cols": cols},
        "z": f32(dem),
        "sz": f32(sig) if sig is not None and sig.shape == dem.shape else None,
        "kin": {"r_scale": kin.r_scale, "dr_mm": kin.dr_mm} if kin is not None else {"r_scale": 1.0, "dr_mm": 0.0},
        "kin_source": "targets.json: kinematic_compensation" if kin is not None else "none (r_scale 1, dr 0)",
        "limits": {"az_deg": list(lim.az_deg), "r_mm": list(lim.r_mm), "h_mm": list(lim.h_mm)},
        "bound": bound,
        "pg": None,
        "pm": f32(pmap) if pmap is not None else None,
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


def requirement_contour(bg: np.ndarray, pmap: np.ndarray, bound_mm: float, k: int) -> np.ndarray:
    """The explorer's background (BGR, already flipped to +Y up and scaled by ``k``) with the line
    around the cells of ``dem/placement_3sigma.tif`` within the requirement drawn in cyan."""
    ok = np.nan_to_num(pmap, nan=np.inf) <= bound_mm
    m = cv2.flip(ok.astype(np.uint8) * 255, 0)
    if k > 1:
        m = cv2.resize(m, (m.shape[1] * k, m.shape[0] * k), interpolation=cv2.INTER_NEAREST)
    out = cv2.cvtColor(bg, cv2.COLOR_GRAY2BGR) if bg.ndim == 2 else bg.copy()
    contours, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (255, 255, 0), max(1, k // 2))
    return out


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
                       f"{spacing}."
                       + (f" Cyan line: where dem/placement_3sigma.tif (the same prediction at every cell centre) "
                          f"is within the requirement, {ex['data']['bound']:g} mm; the readout gives its value at "
                          "the nearest cell." if ex["data"]["pm"] is not None else "")}
