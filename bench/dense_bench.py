"""Dense-matcher and DEM benchmark: prints one JSON line of figures (the last line).

1. Middlebury 2014 Motorcycle (``skimage.data.stereo_motorcycle()``, 741×500, ground-truth
   disparity): the project's matcher (``pipeline.photogrammetry.dem.dense.match_stereo``: SGBM 3-way both ways,
   left–right check, speckle filter, sub-pixel refinement; then ``fill_disparity`` for a
   full-density map) beside plain ``cv2.StereoSGBM`` (3-way, OpenCV's own LR check and
   speckle filter) in the same run, same disparity range (0–64), same grayscale input.
   bad-1 / bad-2 are over all ground-truth pixels with a missing estimate counted as bad;
   the average error is over the pixels each method estimates.
2. Speed on the 2048² ``bench`` survey pair, rectified: ``cv2.StereoSGBM`` (3-way) alone vs
   our matcher (build_dem's settings) with its left–right check and refinement, and with a
   full-resolution check pass, same range, best of 3, interleaved.
3. The whole ``build_dem`` stage on ``bench`` (child process: wall time, peak memory) on the
   true orientation (written from truth/ like the tests do, so the DEM figure is apart from
   the orientation's), scored by ``pipeline.qa.evaluate.score_dem``.

Usage: ``python bench/dense_bench.py [--session NAME] [--skip-stage]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.photogrammetry.dem.dense import (  # noqa: E402
    MatchParams,
    fill_disparity,
    match_stereo,
    plain_sgbm,
    to_uint8_image,
)
from pipeline.photogrammetry.dem.rectify import rectified_coverage, rectify_image, stereo_rectify  # noqa: E402


def motorcycle() -> dict:
    import skimage.data

    lft, rgt, gt = skimage.data.stereo_motorcycle()
    L, R = cv2.cvtColor(lft, cv2.COLOR_RGB2GRAY), cv2.cvtColor(rgt, cv2.COLOR_RGB2GRAY)
    valid = np.isfinite(gt)

    def score(d: np.ndarray, seconds: float) -> dict:
        have = np.isfinite(d) & valid
        err = np.abs(np.nan_to_num(d, nan=1e9) - np.nan_to_num(gt))
        return {"bad1": round(1 - float(np.sum(have & (err <= 1)) / valid.sum()), 4),
                "bad2": round(1 - float(np.sum(have & (err <= 2)) / valid.sum()), 4),
                "avg_err_px": round(float(err[have].mean()), 4),
                "missing": round(1 - float(have.sum() / valid.sum()), 4),
                "time_s": round(seconds, 4)}

    out = {"image": f"{L.shape[1]}x{L.shape[0]}", "gt_pixels": int(valid.sum()), "disparity_range": [0, 64]}
    best: dict[str, tuple[float, np.ndarray]] = {}
    for _ in range(3):
        runs: dict[str, tuple[float, np.ndarray]] = {}
        t = time.perf_counter()
        runs["plain"] = (0.0, plain_sgbm(L, R, 0, 64))
        runs["plain"] = (time.perf_counter() - t, runs["plain"][1])
        for name, mp in (("full", MatchParams()), ("half", MatchParams(lr_scale=2))):
            t = time.perf_counter()
            m = match_stereo(L, R, 0, 64, mp)
            tm = time.perf_counter() - t
            t = time.perf_counter()
            f = fill_disparity(m.disparity, L)
            runs[f"ours_{name}_lr"] = (tm, m.disparity)
            runs[f"ours_{name}"] = (tm + time.perf_counter() - t, f)
        for k, (sec, d) in runs.items():
            if k not in best or sec < best[k][0]:
                best[k] = (sec, d)
    out["cv2_sgbm_3way"] = score(best["plain"][1], best["plain"][0])
    out["ours_filled"] = score(best["ours_full"][1], best["ours_full"][0])
    out["ours_lr_checked_unfilled"] = score(best["ours_full_lr"][1], best["ours_full_lr"][0])
    out["ours_filled_halfres_check"] = score(best["ours_half"][1], best["ours_half"][0])
    out["note"] = ("ours: SGBM 3-way both ways + LR check + speckle filter + sub-pixel refinement; _filled is "
                   "the dense-output mode (holes filled from the background side + weighted median); the DEM "
                   "uses the unfilled checked map and leaves holes NaN; _halfres_check runs the right pass at "
                   "half resolution as build_dem does on large images")
    return out


def _true_rig(session: Path):
    from pipeline.photogrammetry.geometry import Camera, Transform
    from pipeline.photogrammetry.rig import Rig
    t = json.loads((session / "truth" / "truth.json").read_text())
    cam = lambda s: Camera.from_json(t["cameras"][s])  # noqa: E731
    return (Rig(cam("left"), cam("right"), Transform.from_json(t["osk_to_left"], "osk", "left"),
                Transform.from_json(t["osk_to_right"], "osk", "right"),
                Transform.from_json(t["bsk_to_osk"], "bsk", "osk")), t)


def speed(session: Path) -> dict:
    from pipeline.common.images import read_gray
    rig, truth = _true_rig(session)
    rect = stereo_rectify(rig.left, rig.right, rig.left_to_right)
    L = rectify_image(read_gray(session / "survey/left.png"), rect.maps_left)
    R = rectify_image(read_gray(session / "survey/right.png"), rect.maps_right)
    L8, R8 = to_uint8_image(L), to_uint8_image(R)
    cl, cr = rectified_coverage(rect.maps_left, rig.left), rectified_coverage(rect.maps_right, rig.right)
    from pipeline.photogrammetry.dem import DemGrid, DemParams, scene_disparity_range
    from pipeline.photogrammetry.geometry import Transform
    from pipeline.session.manifest import load_session
    from stages.build_dem import Params, match_params
    mp = match_params(Params())
    spec = load_session(session).manifest.survey.dem
    grid = None if spec is None else DemGrid.from_extent(tuple(spec.x_mm), tuple(spec.y_mm), spec.cell_mm)
    o2m = Transform.from_json(truth["osk_to_oskm"], "osk", "oskm")
    oskm_to_rect = Transform(rect.R_left, np.zeros(3), "left", "rect") @ rig.osk_to_left @ o2m.inverse()
    d_min, n_disp = scene_disparity_range(L8, R8, rect, oskm_to_rect, grid, DemParams(), mp)
    times: dict[str, list[float]] = {"plain": [], "ours": [], "ours_fullres_check": []}
    for _ in range(3):
        t = time.perf_counter()
        plain_sgbm(L8, R8, d_min, n_disp)
        times["plain"].append(time.perf_counter() - t)
        t = time.perf_counter()
        match_stereo(L8, R8, d_min, n_disp, mp, L, R, cl, cr)
        times["ours"].append(time.perf_counter() - t)
        t = time.perf_counter()
        match_stereo(L8, R8, d_min, n_disp, MatchParams(), L, R, cl, cr)
        times["ours_fullres_check"].append(time.perf_counter() - t)
    p, o, o1 = min(times["plain"]), min(times["ours"]), min(times["ours_fullres_check"])
    return {"pair": f"{L.shape[1]}x{L.shape[0]} rectified (bench survey, {rig.left.width}x{rig.left.height} raw)",
            "d_min_px": d_min, "n_disp_px": n_disp, "cv2_sgbm_3way_s": round(p, 3),
            "ours_s": round(o, 3), "ratio": round(o / p, 3), "goal_ratio": 2.5,
            "ours_fullres_check_s": round(o1, 3), "ratio_fullres_check": round(o1 / p, 3),
            "ours_settings": "build_dem defaults: SGBM 3-way left pass + right pass at 1/2 resolution, LR check, "
                             "speckle filter, 2 sub-pixel refinement iterations",
            "load_average_1min": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}


def stage_child(session: Path, work: Path) -> None:
    """Run build_dem once in this process (true geometry) and print timing + peak RSS."""
    import logging

    import stages.build_dem as build_dem
    from pipeline.qa.evaluate import score_dem
    from pipeline.session.manifest import load_session
    from tests.stages.test_build_dem import make_ctx, write_true_geometry

    s = load_session(session)
    geom = write_true_geometry(session, work / "geometry")
    t = time.perf_counter()
    res = build_dem.run(make_ctx(s, geom, work / "out"))
    wall = time.perf_counter() - t
    logging.shutdown()
    sc = score_dem(work / "out", session / "truth")
    print(json.dumps({"stage_s": round(wall, 2),
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                      "timings_s": res.details["timings_s"], "known_fraction": res.metrics["known_fraction"],
                      "dem_rmse_mm_true_geometry": sc.get("rmse_mm"),
                      "dem_completeness_true_geometry": sc.get("completeness"),
                      "dem_abs_err_p99_mm": sc.get("abs_err_mm.p99"), "cells_scored": sc.get("cells_scored"),
                      "dem_sigma_normalized_rms": sc.get("normalized_rms"),
                      "dem_frac_over_3sigma": sc.get("frac_over_3sigma")}))


def stage(session: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        r = subprocess.run([sys.executable, __file__, "--stage-child", str(session), tmp], cwd=ROOT, env=env,
                           capture_output=True, text=True)
    try:
        d = json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": (r.stderr.strip().splitlines() or ["no output"])[-1]}
    d["goal_stage_s"], d["goal_peak_rss_mb"] = 20, 4096
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--session", default="bench", help="scene name for the 2048² figures")
    ap.add_argument("--skip-stage", action="store_true")
    ap.add_argument("--stage-child", nargs=2, metavar=("SESSION", "WORK"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.stage_child:
        stage_child(Path(a.stage_child[0]), Path(a.stage_child[1]))
        return
    cv2.setRNGSeed(0)
    fig: dict = {"motorcycle": motorcycle()}
    try:
        from simulator import ensure_session
        session = Path(ensure_session(a.session))
    except Exception as exc:  # the simulator is optional for the Middlebury figures
        fig["speed"] = {"error": f"no {a.session} session: {exc}"}
    else:
        fig["speed"] = speed(session)
        if not a.skip_stage:
            fig["build_dem"] = stage(session)
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
