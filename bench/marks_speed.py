"""detect_marks alone, before/after trees interleaved, beside plain OpenCV on the same images (issue 22).

``python bench/marks_speed.py SESSION --tree LABEL=DIR [--tree LABEL=DIR ...] [--repeat N]``

The session is copied once per tree (no ``out/``) and run there once in full (every input of
the stage exists); then, ``N`` rounds, each tree in turn, ``python -m pipeline run COPY --only
detect_marks --force`` from that tree (its own ``.venv`` when it has one), and in the same round
plain OpenCV on the stage's images: ``cv2.imread`` + ``cv2.aruco.ArucoDetector.detectMarkers`` +
``cv2.SimpleBlobDetector`` per calibration and registration image (as ``bench/speed_session.py``'s
``per_image``). Per run: the stage's wall (``run.json``), the CPU of the pipeline process
(``parent_cpu_s``: all its threads, the engine's start and checks included), of the thread that
runs the stage (``stage_thread_cpu_s``: the prefit, the writes, the imports it lends its wait to)
and of the worker tasks (``tasks_cpu_s``); ``cpu_s`` = stage thread + tasks, and
``idle_wall_est_s`` = tasks' CPU / 2 + the stage thread's CPU (the stage on an idle 2-core
machine, the thread's work taken as serial). The least of the rounds is given for each figure; ratios are
per image against the OpenCV figures of the same rounds. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

DRIVER = r"""
import json, sys, time
from pathlib import Path
from pipeline.cli import main
import stages.detect_marks as sd
orig, thread_cpu = sd.run, [0.0]
def run(ctx):
    t = time.thread_time()
    try:
        return orig(ctx)
    finally:
        thread_cpu[0] = time.thread_time() - t
sd.run = run
c0 = time.process_time()
code = main(["run", sys.argv[1], "--only", "detect_marks", "--force"])
cpu = time.process_time() - c0
out = Path(sys.argv[1]) / "out"
rec = json.loads((out / "run.json").read_text())["stages"]["detect_marks"]
det = json.loads((out / "metrics" / "detect_marks.json").read_text())["details"]
print("RESULT " + json.dumps({"exit": code, "wall_s": rec["seconds"], "parent_cpu_s": cpu,
                             "stage_thread_cpu_s": thread_cpu[0],
                             "tasks_cpu_s": det["tasks_cpu_s"] if int(det.get("workers", 1)) > 1 else 0.0,
                             "workers": det.get("workers", 1)}))
"""


def _python(tree: Path) -> str:
    py = tree / ".venv" / "bin" / "python"
    return str(py) if py.exists() else sys.executable


def _stage(tree: Path, copy: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([_python(tree), "-c", DRIVER, str(copy)], cwd=tree, env=env, capture_output=True, text=True)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode != 0 or not line:
        raise SystemExit(f"error: {tree}: detect_marks failed:\n{r.stderr[-2000:]}")
    return json.loads(line[-1][len("RESULT "):])


def _opencv(images: list[Path]) -> dict:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    det = cv2.aruco.ArucoDetector(d, cv2.aruco.DetectorParameters())
    bp = cv2.SimpleBlobDetector_Params()
    bp.filterByArea, bp.minArea, bp.maxArea = True, 20, 5000
    blobs = cv2.SimpleBlobDetector.create(bp)
    c0, t0 = time.process_time(), time.perf_counter()
    for p in images:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        det.detectMarkers(img)
        blobs.detect(img)
    n = len(images)
    return {"wall_s": (time.perf_counter() - t0) / n, "cpu_s": (time.process_time() - c0) / n}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("--tree", action="append", required=True, help="LABEL=DIR (repeatable)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None, help="where the copies go (default: a temporary folder)")
    a = ap.parse_args()
    session = Path(a.session).resolve()
    trees = [(lbl, Path(t).resolve()) for lbl, t in (x.split("=", 1) for x in a.tree)]
    work = a.work or Path(tempfile.mkdtemp(prefix="marks_speed_"))
    images = sorted((session / "calibration").rglob("*.png")) + sorted((session / "registration").rglob("*.png"))
    copies = {}
    for lbl, tree in trees:
        copy = work / f"{lbl}-{session.name}"
        if copy.exists():
            shutil.rmtree(copy)
        shutil.copytree(session, copy, ignore=shutil.ignore_patterns("out"))
        r = subprocess.run([_python(tree), "-m", "pipeline", "run", str(copy)], cwd=tree,
                           env=dict(os.environ, PYTHONPATH=str(tree)), capture_output=True, text=True)
        if r.returncode not in (0, 3):
            raise SystemExit(f"error: {tree}: the first run failed:\n{r.stderr[-2000:]}")
        copies[lbl] = copy
    runs: dict[str, list[dict]] = {lbl: [] for lbl, _ in trees}
    ocv: list[dict] = []
    for _ in range(a.repeat):
        for lbl, tree in trees:
            runs[lbl].append(_stage(tree, copies[lbl]))
        ocv.append(_opencv(images))
    n = len(images)
    base = {k: min(o[k] for o in ocv) for k in ("wall_s", "cpu_s")}
    res: dict = {"session": session.name, "images": n, "repeat": a.repeat, "load_average_1min": os.getloadavg()[0],
                 "opencv_per_image": {k: round(v, 4) for k, v in base.items()}, "trees": {}}
    for lbl, _ in trees:
        rr = runs[lbl]
        best = {k: min(r[k] for r in rr) for k in ("wall_s", "parent_cpu_s", "stage_thread_cpu_s", "tasks_cpu_s")}
        cpu = min(r["stage_thread_cpu_s"] + r["tasks_cpu_s"] for r in rr)
        idle = min(r["tasks_cpu_s"] / 2 + r["stage_thread_cpu_s"] for r in rr)
        res["trees"][lbl] = {
            **{k: round(v, 3) for k, v in best.items()}, "cpu_s": round(cpu, 3), "idle_wall_est_s": round(idle, 3),
            "per_image_wall_vs_opencv": round(best["wall_s"] / n / base["wall_s"], 2),
            "per_image_cpu_vs_opencv": round(cpu / n / base["cpu_s"], 2),
            "each": [{k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()} for r in rr],
            "copy": str(copies[lbl])}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
