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

``--parts``: instead, where build_dem's time goes: the stage is run ``--repeats`` times (after one
run that imports) with its parts' functions wrapped (:data:`PARTS`), and for the repeat of least
CPU each part's CPU seconds (the process's, all threads: meaningful per part with ``--serial``) and
wall seconds (inclusive, summed over calls) and the threads it ran on (``main``/``side``).
``--serial``: one worker (``LUNAPIPE_WORKERS=1``) and one OpenCV thread, so every part's CPU is its
own; without it the stage runs as in a session and the walls show what runs beside what.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # as python -m pipeline does, before numpy is imported

import cv2  # noqa: E402

sys.path.append(str(Path(__file__).resolve().parent.parent))   # after PYTHONPATH: the checkout given there wins


def _timed(fn) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - t0


PARTS: dict[str, tuple[str, ...]] = {
    "rectify, tone curve, 8-bit": ("stereo_rectify", "with_maps", "rectify_image", "rectified_coverage",
                                   "tone_curve", "to_uint8_image"),
    "range pass (1/4)": ("scene_disparity_bands",),
    "pair check": ("check_survey_pair",),
    "SGBM left pass (bands)": ("left_disparity",),
    "SGBM right pass (1/2)": ("right_disparity",),
    "LR check": ("left_right_check",),
    "sub-pixel refinement": ("refine_subpixel",),
    "speckles (both passes)": ("remove_speckles",),
    "plane test": ("disparity_plane_outliers",),
    "depth-step test": ("step_edge_pixels",),
    "shadow mask": ("shadow_mask",),
    "texture (noise models, local std, bound)": ("texture_bound", "estimate_noise", "local_std"),
    "points to OSKM": ("_oskm_points",),
    "gridding (bins, heights, occlusion, fill, shadow cells)": ("bin_points", "_cell_heights", "_occluded_cells",
                                                                 "fill_holes", "_shadow_cells"),
    "sigma maps": ("_sigma_map", "_measured_sigma_parts", "disparity_sigma_map"),
    "picks check": ("check_picks",),
    "ortho": ("orthoimage",),
    "mesh (numpy)": ("grid_mesh",),
    "GeoTIFF, PLY, PNG, JSON writing": ("write_geotiff", "write_mesh_ply", "write_grid_png", "write_artifact"),
}
"""build_dem's parts (``--parts``) by the functions they are: a call counts where no caller of it in
its thread is one of these (a part inside another counts once, in the outer one), and the matcher's
calls during the range pass are the range pass's."""


def _wrap_parts(log: dict[str, list]) -> None:
    """Wrap every function of :data:`PARTS` where the DEM modules and the stage call it, recording
    ``log[part] = [cpu_s, wall_s, calls, threads]`` for the calls that count (:data:`PARTS`)."""
    import functools
    import threading

    import pipeline.photogrammetry.dem.dense as dn
    import pipeline.photogrammetry.dem.survey as sv
    import pipeline.photogrammetry.dem.texture as tx
    import stages.build_dem as bd

    part_of = {f: part for part, fns in PARTS.items() for f in fns}
    matcher = {"left_disparity", "right_disparity", "left_right_check", "refine_subpixel", "remove_speckles",
               "local_std"}
    tls = threading.local()
    in_range_pass = [0]     # the range pass's matcher calls its own right pass on another thread

    def wrap(mod, name: str) -> None:
        f = getattr(mod, name, None)
        if f is None or getattr(f, "_part", False):
            return

        @functools.wraps(f)
        def g(*a, **k):
            outer = getattr(tls, "depth", 0)
            counts = outer == 0 and not (name in matcher and in_range_pass[0])
            tls.depth = outer + 1
            in_range_pass[0] += name == "scene_disparity_bands"
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                tls.depth = outer
                in_range_pass[0] -= name == "scene_disparity_bands"
                if counts:
                    r = log.setdefault(part_of[name], [0.0, 0.0, 0, set()])
                    r[0] += time.process_time() - c0
                    r[1] += time.perf_counter() - t0
                    r[2] += 1
                    r[3].add("main" if threading.current_thread() is threading.main_thread() else "side")

        g._part = True      # type: ignore[attr-defined]
        setattr(mod, name, g)

    for name in part_of:
        for mod in (bd, sv, dn, tx):
            wrap(mod, name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_copy", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--parts", action="store_true", help="where build_dem's time goes (see the module docstring)")
    ap.add_argument("--serial", action="store_true", help="with --parts: one worker, one OpenCV thread")
    a = ap.parse_args()
    if a.parts and a.serial:
        import os

        os.environ["LUNAPIPE_WORKERS"] = "1"
        cv2.setNumThreads(1)
    parts_log: dict[str, list] = {}
    if a.parts:
        _wrap_parts(parts_log)
    import stages.build_dem as bd
    import stages.map_placement as mpl
    from pipeline.common.images import read_gray
    from pipeline.engine.stage import StageContext
    from pipeline.photogrammetry.rig import load_rig
    from pipeline.session.manifest import load_session
    try:
        from pipeline.photogrammetry.dem.dense import to_uint8_image
        from pipeline.photogrammetry.dem.rectify import rectify_image, stereo_rectify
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
        if a.parts:
            bd.run(dem_ctx)          # imports
            runs = []
            for _ in range(a.repeats):
                parts_log.clear()
                c, w = _timed(lambda: bd.run(dem_ctx))
                runs.append((c, w, {k: [round(v[0], 3), round(v[1], 3), v[2], ",".join(sorted(v[3]))]
                                    for k, v in parts_log.items()}))
            c, w, parts = min(runs, key=lambda r: r[0])
            print(json.dumps({"session": S.name, "pair": f"{L.shape[1]}x{L.shape[0]}", "serial": a.serial,
                              "build_dem_cpu_s": round(c, 3), "build_dem_wall_s": round(w, 3),
                              "parts_cpu_wall_calls_threads": {k: parts[k] for k in PARTS if k in parts},
                              "rest_cpu_s": round(c - sum(v[0] for v in parts.values()), 3) if a.serial else None,
                              "runs_cpu_wall_s": [[round(r[0], 3), round(r[1], 3)] for r in runs]}))
            return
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
