"""build_dem and map_placement beside plain ``cv2.StereoSGBM`` on the same rectified pair, in one process (issue 22).

``PYTHONPATH=TREE python bench/dem_speed.py RUN_COPY [--repeats N]``

``RUN_COPY`` is a session that has been run (its ``out/`` holds ``orientation.json``,
``registration.json``, ``dem/`` and ``targets.json``); nothing is written there (the stages write
into a temporary folder). The stages are those of the checkout on ``PYTHONPATH`` (to compare two
checkouts, run it once with each). Each repeat times, in this order and in this process: plain
``cv2.StereoSGBM`` (256 disparities, 3-way, as ``bench/speed_session.py``'s ``sgbm``) on the pair
rectified with the run's orientation, the stage ``build_dem``, then ``map_placement``; CPU seconds
(every thread of the process) and wall seconds. The machine may be shared: the ratios to SGBM are
taken per repeat, and their medians and least values ("best", each figure's own least) printed,
with the process's peak RSS. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import logging
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

sys.path.append(str(Path(__file__).resolve().parent.parent))   # after PYTHONPATH: the checkout given there wins


def _timed(fn) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_copy", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    import stages.build_dem as bd
    import stages.map_placement as mpl
    from pipeline.common.images import read_gray
    from pipeline.engine.stage import StageContext
    from pipeline.photogrammetry.rig import load_rig
    from pipeline.session.manifest import load_session
    try:
        from pipeline.photogrammetry.dem.dense import rectify_image, stereo_rectify, to_uint8_image
    except ImportError:      # a checkout from before the DEM package
        from pipeline.photogrammetry.dense import rectify_image, stereo_rectify, to_uint8_image  # type: ignore
    S = a.run_copy.resolve()
    out = S / "out"
    session = load_session(S)
    rig = load_rig(out / "orientation.json")
    rect = stereo_rectify(rig.left, rig.right, rig.left_to_right)
    L = to_uint8_image(rectify_image(read_gray(S / "survey/left.png"), rect.maps_left))
    R = to_uint8_image(rectify_image(read_gray(S / "survey/right.png"), rect.maps_right))
    d_min = int(json.loads((out / "dem/dem.json").read_text())["stats"]["d_min_px"])
    sgbm = cv2.StereoSGBM.create(minDisparity=d_min, numDisparities=256, blockSize=3, P1=8 * 9, P2=32 * 9,
                                 uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    log = logging.getLogger("dem_speed")
    rows = []
    with tempfile.TemporaryDirectory(prefix="dem_speed_") as tmp:
        t = Path(tmp)
        dem_out = {k: t / v for k, v in {"dem": "dem/dem.tif", "dem_meta": "dem/dem.json",
                                         "dem_sigma": "dem/dem_sigma.tif", "dem_flags": "dem/dem_flags.tif",
                                         "mesh": "dem/mesh.ply", "ortho": "dem/ortho.png",
                                         "ortho_world": "dem/ortho.pgw"}.items()}
        (t / "dem").mkdir()
        dem_in = {"session:survey/left.png": S / "survey/left.png", "session:survey/right.png": S / "survey/right.png",
                  "session:survey": S / "survey", "orientation": out / "orientation.json",
                  "registration": out / "registration.json"}
        pm_in = {"orientation": out / "orientation.json", "registration": out / "registration.json",
                 "dem": out / "dem/dem.tif", "dem_meta": out / "dem/dem.json", "dem_sigma": out / "dem/dem_sigma.tif",
                 "targets": out / "targets.json"}
        dem_ctx = StageContext("build_dem", session, dem_in, dem_out, bd.Params(), 1234, log)
        pm_ctx = StageContext("map_placement", session, pm_in, {"placement_map": t / "pm.tif"}, mpl.Params(), 1234, log)
        for _ in range(a.repeats):
            sc, sw = _timed(lambda: sgbm.compute(L, R))
            dc, dw = _timed(lambda: bd.run(dem_ctx))
            pc, pw = _timed(lambda: mpl.run(pm_ctx))
            rows.append({"sgbm_cpu_s": sc, "sgbm_wall_s": sw, "build_dem_cpu_s": dc, "build_dem_wall_s": dw,
                         "map_placement_cpu_s": pc, "map_placement_wall_s": pw,
                         "build_dem_vs_sgbm_cpu": dc / sc, "build_dem_vs_sgbm_wall": dw / sw})
    med = {k: round(statistics.median(r[k] for r in rows), 3) for k in rows[0]}
    best = {k: round(min(r[k] for r in rows), 3) for k in rows[0]}
    print(json.dumps({"session": S.name, "pair": f"{L.shape[1]}x{L.shape[0]}", "repeats": a.repeats, "median": med,
                      "best": best,
                      "runs": [{k: round(v, 3) for k, v in r.items()} for r in rows],
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}, indent=1))


if __name__ == "__main__":
    main()
