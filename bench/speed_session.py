"""One session's speed beside plain OpenCV on the same input, in the same run (issue 22).

``python bench/speed_session.py SESSION [--tree LABEL=DIR ...] [--out FILE]``

For every tree (a checkout of this project; default: this one) the session is copied to a fresh
folder (no ``out/``) and ``python -m pipeline run`` is started from that tree; then it is run
again with nothing changed. Measured: wall time, CPU time (the pipeline process and its threads,
plus the CPU time detect_marks' worker processes report), the pipeline process's peak RSS, and
each stage's seconds from ``out/run.json``. Then, on the same input and in the same process run,
plain OpenCV:

- ``floor``: read every image of the session, ``cv2.aruco.ArucoDetector.detectMarkers`` on every
  calibration and registration image, ``cv2.StereoSGBM`` (256 disparities, 3-way) on the
  rectified survey pair;
- ``per_image``: one image read + ``detectMarkers`` + ``cv2.SimpleBlobDetector`` (the blob detection
  of ``cv2.findCirclesGrid``), averaged over the calibration and registration images, beside
  detect_marks' seconds per image;
- ``sgbm``: ``cv2.StereoSGBM`` (256 disparities) on the rectified survey pair, beside build_dem.

The machine may be shared: compare the ratios, which are taken in one run. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _child_cpu() -> tuple[float, float]:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime, r.ru_maxrss / 1024


def run_tree(tree: Path, session: Path, work: Path, workers: str | None) -> dict:
    """The pipeline of ``tree`` on a fresh copy of ``session``: first run, then a rerun."""
    copy = work / f"{tree.name}-{session.name}"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("out"))
    env = dict(os.environ, PYTHONPATH=str(tree))
    if workers:
        env["LUNAPIPE_WORKERS"] = workers
    out: dict = {"tree": str(tree)}
    for label in ("first", "rerun"):
        c0, _ = _child_cpu()
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(copy)], cwd=tree, env=env,
                           capture_output=True, text=True)
        wall = time.perf_counter() - t0
        c1, rss = _child_cpu()
        if r.returncode not in (0, 3):
            raise SystemExit(f"error: {tree}: pipeline run failed:\n{r.stderr[-2000:]}")
        out[label] = {"wall_s": round(wall, 2), "cpu_s": round(c1 - c0, 2)}
        if label == "first":
            run = json.loads((copy / "out" / "run.json").read_text())
            out["stages_s"] = {k: v.get("seconds") for k, v in run["stages"].items()}
            det = json.loads((copy / "out" / "metrics" / "detect_marks.json").read_text()).get("details", {})
            workers_cpu = float(det.get("tasks_cpu_s", 0.0)) if int(det.get("workers", 1)) > 1 else 0.0
            out["first"]["detect_marks_worker_cpu_s"] = round(workers_cpu, 2)
            out["first"]["cpu_s"] = round(c1 - c0 + workers_cpu, 2)
            out["peak_rss_mb_max_child"] = round(rss, 1)
            out["detect_marks_workers"] = det.get("workers", 1)
    out["copy"] = str(copy)
    return out


def _images(session: Path) -> tuple[list[Path], list[Path]]:
    """(every image of the session, the calibration and registration images)."""
    marks = sorted((session / "calibration").rglob("*.png")) + sorted((session / "registration").rglob("*.png"))
    every = marks + sorted((session / "survey").glob("*.png")) + sorted((session / "lazma").glob("*.png"))
    return every, marks


def _aruco(dictionary: str) -> cv2.aruco.ArucoDetector:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters())


def _rectified_pair(run_copy: Path) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The survey pair rectified with the run's orientation (uint8), and build_dem's disparity range."""
    sys.path.insert(0, str(ROOT))
    from pipeline.common.images import read_gray
    from pipeline.photogrammetry.dem.dense import to_uint8_image
    from pipeline.photogrammetry.dem.rectify import rectify_image, stereo_rectify
    from pipeline.photogrammetry.rig import load_rig
    rig = load_rig(run_copy / "out" / "orientation.json")
    rect = stereo_rectify(rig.left, rig.right, rig.left_to_right)
    L = to_uint8_image(rectify_image(read_gray(run_copy / "survey" / "left.png"), rect.maps_left))
    R = to_uint8_image(rectify_image(read_gray(run_copy / "survey" / "right.png"), rect.maps_right))
    st = json.loads((run_copy / "out" / "dem" / "dem.json").read_text())["stats"]
    return L, R, int(st["d_min_px"]), int(st["n_disp_px"])


def _timed(fn) -> tuple[float, float, object]:
    c0, t0 = time.process_time(), time.perf_counter()
    v = fn()
    return time.perf_counter() - t0, time.process_time() - c0, v


def opencv_baselines(session: Path, run_copy: Path) -> dict:
    """Plain OpenCV on the same input (see the module's docstring)."""
    every, marks = _images(session)
    det = _aruco("DICT_4X4_50")
    L, R, d_min, _ = _rectified_pair(run_copy)
    sgbm = cv2.StereoSGBM.create(minDisparity=d_min, numDisparities=256, blockSize=3, P1=8 * 9, P2=32 * 9,
                                 uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def floor() -> None:
        imgs = {p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in every}
        for p in marks:
            det.detectMarkers(imgs[p])
        sgbm.compute(L, R)

    bp = cv2.SimpleBlobDetector_Params()
    bp.filterByArea, bp.minArea, bp.maxArea = True, 20, 5000
    blobs = cv2.SimpleBlobDetector.create(bp)

    def per_image() -> None:
        for p in marks:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            det.detectMarkers(img)
            blobs.detect(img)

    fw, fc, _ = _timed(floor)
    pw, pc, _ = _timed(per_image)
    sw, sc, _ = _timed(lambda: sgbm.compute(L, R))
    n = len(marks)
    return {"floor": {"wall_s": round(fw, 3), "cpu_s": round(fc, 3), "images_read": len(every), "aruco_images": n},
            "per_image": {"wall_s": round(pw / n, 3), "cpu_s": round(pc / n, 3), "images": n},
            "sgbm": {"wall_s": round(sw, 3), "cpu_s": round(sc, 3), "pair": f"{L.shape[1]}x{L.shape[0]}",
                     "d_min_px": d_min, "n_disp_px": 256}}


def ratios(tree: dict, base: dict, n_images: int) -> dict:
    st = tree["stages_s"]
    return {"session_vs_floor": round(tree["first"]["wall_s"] / base["floor"]["wall_s"], 2),
            "detect_marks_per_image_vs_aruco_blobs":
                round(st["detect_marks"] / n_images / base["per_image"]["wall_s"], 2),
            "build_dem_vs_sgbm": round(st["build_dem"] / base["sgbm"]["wall_s"], 2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session", help="a session folder (copied; never run in place)")
    ap.add_argument("--tree", action="append", default=[], help="LABEL=DIR: a checkout to run (repeatable)")
    ap.add_argument("--workers", default=None, help="LUNAPIPE_WORKERS for the runs (default: the pipeline's)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the run copies (to evaluate them)")
    a = ap.parse_args()
    session = Path(a.session).resolve()
    trees = [t.split("=", 1) for t in a.tree] or [["this", str(ROOT)]]
    work = Path(tempfile.mkdtemp(prefix="speed_session_"))
    res: dict = {"session": session.name, "cores": os.cpu_count(), "load_average_1min_start": os.getloadavg()[0],
                 "runs": {}}
    for label, tree in trees:
        res["runs"][label] = run_tree(Path(tree).resolve(), session, work, a.workers)
    last = res["runs"][trees[-1][0]]
    base = opencv_baselines(session, Path(last["copy"]))
    res["opencv"] = base
    n_images = base["per_image"]["images"]
    for label, _ in trees:
        res["runs"][label]["ratios"] = ratios(res["runs"][label], base, n_images)
    res["load_average_1min_end"] = os.getloadavg()[0]
    text = json.dumps(res, indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
