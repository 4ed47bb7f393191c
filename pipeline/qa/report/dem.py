"""Section of ``build_dem`` and ``build_manual_dem``: hillshade, σ map, flag map and the
dense − manual map; the grid, flag counts and the comparison folded."""

from __future__ import annotations

import numpy as np

from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Section, details, figure, fmt, kv, no_figure, raw_json, table
from pipeline.qa.report.inputs import Ctx

ARTS = ["dem", "dem_meta", "dem_sigma", "dem_flags", "ortho", "manual_dem", "dem_compare", "dem_diff",
        "placement_map"]


def section_dem(ctx: Ctx) -> Section:
    sec = Section("dem", "Digital elevation model", list(dict.fromkeys(ctx.producer(a) or "" for a in ARTS)))
    ctx.missing(sec, ARTS)
    dem = ctx.src.tif("dem")
    meta = ctx.src.artifact("dem_meta")
    comp = ctx.src.artifact("dem_compare")
    if dem is None or meta is None:
        if ctx.src.path("dem") is not None and meta is None:
            sec.problems.append("dem.tif exists but dem/dem.json is missing or unreadable: the grid is unknown")
        return sec
    if tuple(dem.shape) != tuple(meta.shape):
        sec.problems.append(f"dem.tif is {list(dem.shape)}, dem.json says {meta.shape}")
        return sec
    ext = meta.extent()
    fin = np.isfinite(dem)
    sig = ctx.src.tif("dem_sigma")
    flags = ctx.src.tif("dem_flags")
    pts = comp.dense_at_points if comp is not None else None
    sec.reading = (f"{100 * fin.mean():.1f} % of {dem.size} cells ({meta.cell_mm:g} mm) known"
                   + (f"; median height σ {fmt(float(np.nanmedian(sig)))} mm" if sig is not None and
                      np.isfinite(sig).any() else "")
                   + (f"; dense DEM at {pts.n} manual points: RMS {fmt(pts.rms)} mm, max |d| {fmt(pts.max_abs)} mm"
                      if pts is not None else "") + ".")
    panels = []
    why = []
    if fin.any():
        panels.append(("hillshade (light from the NW)", rp.hillshade(dem, meta.cell_mm),
                       {"cmap": "gray", "vmin": 0, "vmax": 1}))
    else:
        why.append("hillshade: the DEM has no known cell")
    if sig is not None and sig.shape == dem.shape and np.isfinite(sig).any():
        panels.append(("height σ", sig, {"cmap": "magma", "cbar": "σ_Z, mm",
                                         "vmax": float(np.nanpercentile(sig, 99))}))
    else:
        why.append("height σ: dem/dem_sigma.tif is missing or empty")
    bits = meta.flag_bits()
    if flags is not None and flags.shape == dem.shape:
        f = np.nan_to_num(flags, nan=0).astype(int)
        cat = np.zeros(f.shape)
        names = ["none"]
        for k, (b_, txt) in enumerate(sorted(bits.items()), start=1):
            cat[(f & b_) > 0] = k
            names.append(f"{txt.split(':')[0]} {100 * ((f & b_) > 0).mean():.1f} %")
        panels.append(("flags", cat, {"colors": ["#f2f2f2", "#404040", "#d95f02", "#1b9e77", "#7570b3"][: len(names)],
                                      "vmin": -0.5, "vmax": len(names) - 0.5, "cbar": "", "ticks": names}))
    else:
        why.append("flags: dem/dem_flags.tif is missing")
    diff = ctx.src.tif("dem_diff")
    if diff is not None and diff.shape == dem.shape and np.isfinite(diff).any():
        lim = float(np.nanpercentile(np.abs(diff), 99)) or 1.0
        panels.append(("dense − manual DEM", diff, {"cmap": "RdBu_r", "vmin": -lim, "vmax": lim,
                                                    "cbar": "dense − manual, mm"}))
    else:
        why.append("dense − manual: no cell is covered by both DEMs (dem/diff.tif)")
    pmap = ctx.src.tif("placement_map")
    req = ctx.manifest.requirements.target_error_mm if ctx.manifest is not None else None
    if pmap is not None and pmap.shape == dem.shape and np.isfinite(pmap).any():
        top = float(np.nanpercentile(pmap, 99))
        kw = {"cmap": "viridis", "vmin": float(np.nanmin(pmap)), "vmax": max(top, (req or 0) * 1.2),
              "cbar": "3σ placement radius, mm"}
        if req is not None:
            kw["contour"] = (float(req), f"{req:g} mm")
        ok = float(np.mean(pmap[np.isfinite(pmap)] <= req)) if req is not None else None
        panels.append(("placement 3σ" + (f" ({100 * ok:.1f} % ≤ {req:g} mm)" if ok is not None else ""),
                       pmap, kw))
    else:
        why.append("placement 3σ: dem/placement_3sigma.tif is missing or empty (stage map_placement)")
    if panels:
        sec.blocks.append(figure("DEM maps (OSKM, +Y up)", rp.dem_maps(panels, ext),
                                 "Hillshade: stripes or steps are matching artefacts. σ: predicted 1σ of each cell's "
                                 "height, mm. Flags: cast shadow, occluded from one camera, filled without a "
                                 "measurement. Dense − manual: mostly the interpolation between the few manual "
                                 "points, mm (red: dense higher). Placement 3σ: the predicted 3σ radius of a "
                                 "command to each cell's point (dem/placement_3sigma.tif), blank where the arm "
                                 "cannot reach or the height is unknown; the red line is the requirement."))
    for w in why:
        sec.blocks.append(no_figure(w.split(":")[0], w.split(": ", 1)[1]))
    folded = [kv("Grid", [("frame", meta.frame), ("cell, mm", meta.cell_mm), ("shape (rows, cols)", meta.shape),
                          ("X range, mm", [ext[0], ext[1]]), ("Y range, mm", [ext[2], ext[3]]),
                          ("Z min / max, mm", [float(np.nanmin(dem)), float(np.nanmax(dem))] if fin.any() else None),
                          ("method", meta.method)])]
    if flags is not None and flags.shape == dem.shape:
        f = np.nan_to_num(flags, nan=0).astype(int)
        folded.append(table("Flag counts", ["flag", "meaning", "cells", "share, %"],
                            [[b, txt.split(":")[0], int(((f & b) > 0).sum()), 100.0 * ((f & b) > 0).mean()]
                             for b, txt in sorted(bits.items())]))
    if comp is not None:
        rows = []
        for name, st in (("dense at manual points", comp.dense_at_points), ("dense − manual cells",
                                                                            comp.dense_minus_manual)):
            if st is not None:
                rows.append([name, st.n, st.mean, st.rms, st.p50_abs, st.p95_abs, st.max_abs])
        folded.append(table("Dense DEM vs the manual picks (mm)", ["comparison", "n", "mean", "RMS", "median |d|",
                                                                   "95 % |d|", "max |d|"], rows))
        folded.append(raw_json("dem/compare.json", lambda: comp.model_dump(exclude_unset=True),
                               path=ctx.src.path("dem_compare")))
    folded.append(raw_json("dem/dem.json", lambda: meta.model_dump(exclude_unset=True),
                               path=ctx.src.path("dem_meta")))
    sec.blocks.append(details("Grid, flag counts, comparison with the manual DEM, raw JSON", folded))
    return sec
