"""Where the dense DEM loses cells, and why: ``build_dem`` on rendered sessions with the true
orientation and registration (as ``bench/dem_sigma.py``), scored by
:func:`pipeline.qa.evaluate.score_dem`, and every scored cell without a height put down to the step
that lost it:

* ``no_points``: no matched pixel triangulates into the cell (a matching gap);
* ``outlier_all_rejected``: it had points, but the outlier tests (the plane or voxel test, the
  near side of depth steps, the speckle pass after them) rejected all of them;
* ``centre_refused``: it kept points, but the centre intersection failed or disagreed with them
  and the point mean was not good enough for the fallback (spikes included);
* ``wall``: cleared by the wall rule.

Also the same counts over the scored cells seen at low incidence (``lost_low_incidence_by_reason``:
the true surface normal within ``LOW_INCIDENCE_DEG`` of the rays to both cameras' centres), where
a cell should seldom be lost, the fraction of the points inside the grid that the outlier tests
reject, and their time. Prints one JSON line per session. The former filter is
``--param outlier_test='"voxel"' --param step_margin_px=0``.

Usage: ``python bench/dem_completeness.py SESSION_FOLDER... [--param outlier_test='"voxel"']``
(rendered session folders, e.g. under ``$STEREO_CACHE``; nothing is rendered here).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import stages.build_dem as build_dem  # noqa: E402
from pipeline.artifacts import read_dem_raster  # noqa: E402
from pipeline.common.io import read_json  # noqa: E402
from pipeline.photogrammetry.dem import survey as dem_mod  # noqa: E402
from pipeline.photogrammetry.dem.grid import DemGrid  # noqa: E402
from pipeline.qa import evaluate  # noqa: E402
from pipeline.session.manifest import load_session  # noqa: E402
from tests.stages.test_build_dem import make_ctx, write_true_geometry  # noqa: E402

KEYS = ("rmse_mm", "completeness", "completeness_all_cells", "completeness_in_shadow", "normalized_rms",
        "frac_over_3sigma",
        "abs_err_mm.p99", "abs_err_mm.max", "cells_scored")
LOW_INCIDENCE_DEG = 40.0
"""Cells whose true surface faces both cameras within this angle (degrees) are seen at low incidence."""


def _capture() -> dict[str, Any]:
    """Wrap the DEM's outlier and height steps so that their inputs and outputs are kept."""
    seen: dict[str, Any] = {}
    reject, heights = dem_mod._reject_outliers, dem_mod._cell_heights

    def reject_wrapped(grid, P, rows, cols, disp, *a, **k):
        t = time.perf_counter()
        out = reject(grid, P, rows, cols, disp, *a, **k)
        seen.update(grid=grid, P=P, bad=out[2], disp_in=disp, disp_out=out[0], rows=rows, cols=cols,
                    outlier_s=time.perf_counter() - t)
        return out

    def heights_wrapped(grid, cells, *a, **k):
        out = heights(grid, cells, *a, **k)
        seen.update(cells=cells, ch=out)
        return out

    dem_mod._reject_outliers = reject_wrapped
    dem_mod._cell_heights = heights_wrapped
    seen["restore"] = lambda: (setattr(dem_mod, "_reject_outliers", reject),
                               setattr(dem_mod, "_cell_heights", heights))
    return seen


def _cell_counts(grid: DemGrid, P: np.ndarray) -> np.ndarray:
    r, c, inside = grid.cell_index(P[:, 0], P[:, 1])
    n = np.bincount((r * grid.cols + c)[inside], minlength=grid.rows * grid.cols)
    return n.reshape(grid.shape)


def score(session: Path, out_keep: Path | None = None, npz: Path | None = None,
          params: dict[str, Any] | None = None) -> dict:
    """build_dem on ``session`` with its true geometry (stage parameters ``params`` over the
    defaults); the score and the lost cells by reason."""
    seen = _capture()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp) if out_keep is None else out_keep
            geom = write_true_geometry(session, work / "geometry")
            t0 = time.perf_counter()
            res = build_dem.run(make_ctx(load_session(session), geom, work / "out", build_dem.Params(**(params or {}))))
            seconds = time.perf_counter() - t0
            truth = read_json(session / "truth" / "truth.json")
            sc = evaluate.score_dem(work / "out", session / "truth", truth)
            dmeta = read_json(work / "out" / "dem" / "dem.json")
            z = read_dem_raster(work / "out" / "dem" / "dem.tif", dmeta)
            mask = _scored_mask(work / "out", session / "truth", truth)
            incidence = _incidence_deg(work / "out", session / "truth", truth)
            sigma = read_dem_raster(work / "out" / "dem" / "dem_sigma.tif", dmeta)
            z_true = _truth_at_cells(work / "out", session / "truth")
    finally:
        seen["restore"]()
    grid, P, bad = seen["grid"], seen["P"], seen["bad"]
    raw = _cell_counts(grid, P)
    kept = _cell_counts(grid, P[~bad])
    ch = seen["ch"]
    lost = mask & ~np.isfinite(z)
    reasons = {
        "no_points": lost & (raw == 0),
        "outlier_all_rejected": lost & (raw > 0) & (kept == 0),
        "centre_refused": lost & (kept > 0) & ~ch.walls,
        "wall": lost & ch.walls,
    }
    if npz is not None:
        np.savez_compressed(npz, z=z, z_true=z_true, sigma=sigma, incidence=incidence, mask=mask, raw=raw,
                            kept=kept, walls=ch.walls, zc=ch.z,
                            cz=seen["cells"].z, spread=seen["cells"].spread, count=seen["cells"].count,
                            **{f"lost_{k}": v for k, v in reasons.items()})
    low = mask & (incidence <= LOW_INCIDENCE_DEG)
    x0, x1, y0, y1 = grid.bounds
    near = (P[:, 0] >= x0) & (P[:, 0] < x1) & (P[:, 1] >= y0) & (P[:, 1] < y1)
    return {"session": session.name, **{k: sc.get(k) for k in KEYS},
            "build_dem_s": round(seconds, 1), "outlier_s": round(seen["outlier_s"], 2),
            "timings_s": res.details["timings_s"],
            "rejected_fraction_in_grid": float(bad[near].mean()),
            "lost_cells": int(lost.sum()), "lost_by_reason": {k: int(v.sum()) for k, v in reasons.items()},
            "lost_partly_rejected": int((lost & (kept > 0) & (kept < raw)).sum()),
            "cells_scored_low_incidence": int(low.sum()),
            "lost_low_incidence_by_reason": {k: int((v & low).sum()) for k, v in reasons.items()}}


def _scored_mask(out: Path, truth_dir: Path, truth: dict) -> np.ndarray:
    """The cells over which :func:`pipeline.qa.evaluate.score_dem` counts completeness."""
    g = DemGrid.from_json(read_json(out / "dem" / "dem.json"))
    tz, tmeta = evaluate.read_truth_dem(truth_dir)
    XX, YY = g.centers()
    zt = evaluate._bilinear(tz, tmeta, XX, YY)
    h = g.cell_mm / 2
    subs = np.stack([evaluate._bilinear(tz, tmeta, XX + dx, YY + dy) for dx in (-h, 0, h) for dy in (-h, 0, h)])
    with np.errstate(invalid="ignore"):
        wall = (np.nanmax(subs, 0) - np.nanmin(subs, 0)) > evaluate.WALL_MM
    mask = np.isfinite(zt) & ~wall
    seen, lit = evaluate._seen_and_lit(tz, tmeta, XX, YY, zt, truth)
    for extra in ("dem_truth_valid.tif", "dem_truth_lit.tif"):
        if (truth_dir / extra).exists():
            v = evaluate._bilinear(read_dem_raster(truth_dir / extra, tmeta["file_grid"]), tmeta, XX, YY)
            mask &= np.nan_to_num(v) > 0.5
    if seen is not None and lit is not None:
        mask &= seen & lit
    return mask


def _truth_at_cells(out: Path, truth_dir: Path) -> np.ndarray:
    """(rows, cols) the true height at the DEM cell centres, mm OSKM (NaN off the truth)."""
    g = DemGrid.from_json(read_json(out / "dem" / "dem.json"))
    XX, YY = g.centers()
    tz, tmeta = evaluate.read_truth_dem(truth_dir)
    return evaluate._bilinear(tz, tmeta, XX, YY)


def _incidence_deg(out: Path, truth_dir: Path, truth: dict) -> np.ndarray:
    """(rows, cols) the larger over the two cameras of the angle (degrees) between the true surface
    normal at each DEM cell centre and the ray from its true surface point to the camera centre
    (NaN off the truth)."""
    g = DemGrid.from_json(read_json(out / "dem" / "dem.json"))
    tz, tmeta = evaluate.read_truth_dem(truth_dir)
    tz = tz.astype(float)
    XX, YY = g.centers()
    gy, gx = np.gradient(tz, float(tmeta["cell_mm"]))
    n = np.stack([evaluate._bilinear(-gx, tmeta, XX, YY), evaluate._bilinear(-gy, tmeta, XX, YY),
                  np.ones(XX.shape)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    P = np.stack([XX, YY, evaluate._bilinear(tz, tmeta, XX, YY)], -1)
    angle = np.zeros(XX.shape)
    for side in ("left", "right"):
        ray = np.asarray(truth[f"{side}_to_oskm"]["t"], float) - P
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        angle = np.maximum(angle, np.degrees(np.arccos(np.clip((ray * n).sum(-1), -1.0, 1.0))))
    return angle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--keep", type=Path, help="keep the outputs in this folder (one session only)")
    ap.add_argument("--npz", type=Path, help="save the cell maps (heights, true heights, σ, incidence, lost by "
                    "reason, counts) here (one session only)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=JSON",
                    help="a build_dem parameter, e.g. outlier_test='\"voxel\"' (repeatable)")
    a = ap.parse_args()
    params = {k: json.loads(v) for k, v in (p.split("=", 1) for p in a.param)}
    for s in a.sessions:
        print(json.dumps({**score(s, a.keep, a.npz, params), "params": params}), flush=True)


if __name__ == "__main__":
    main()
