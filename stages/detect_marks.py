"""Stage ``detect_marks``: dot centres of the test object and arm-mark centres in every
calibration and registration image (``pipeline.photogrammetry.marks``).

Three steps: (1) detect every calibration image with the nominal cameras; (2) refit
each camera's interior orientation and distortion from those dots (OpenCV's
calibrateCamera on the known 3D test object, one view per position) — only to model
the lens for the detector (predictions, undistortion before the perspective-bias
correction); (3) detect every image again with the refitted cameras. Steps (1) and (3) run
their images in a pool of processes (:mod:`pipeline.common.workers`), each image with a seed
of its own, so the outputs do not depend on the number of workers nor on the order the tasks
end in. There is no barrier between the steps: a camera is refitted as soon as its own
calibration images are looked at, and its images' last pass is submitted then, while the
other side's first looks still run (:class:`pipeline.photogrammetry.marks.tasks.TaskQueue`).

Outputs: ``marks/<image path>.csv`` (spec columns; dots for calibration images, arm
marks for registration images), ``overlays/marks/<image path, .jpg>`` (downscaled JPEG) and
``detections.json`` (per image: boards, dots per board, ArUco ids, arm marks, rejected
detections with reasons; the refitted cameras).
"""

from __future__ import annotations

import hashlib
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.artifacts import Detections, write_artifact
from pipeline.common.images import kept_decoded
from pipeline.common.seeding import seed_opencv
from pipeline.common.workers import process_workers
from pipeline.engine.stage import StageContext, StageResult, dataclass_params, settings
from pipeline.photogrammetry.checks import enforce
from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.marks import (
    BoardModel,
    DetectorParams,
    ImageDetection,
    arm_mark_models,
    board_model,
)
from pipeline.photogrammetry.marks import tasks as mt
from pipeline.photogrammetry.marks.tasks import ImageTask, TaskOutput, TaskSetup, gray, write_image

WORKER_MODULES = ["pipeline.photogrammetry.marks.tasks"]
"""What the worker processes import (numpy, OpenCV and the detector; ahead, in the fork server:
:mod:`pipeline.engine.warm`)."""


class Params(dataclass_params("DetectorSettings", DetectorParams)):  # type: ignore[misc]
    """Parameters of ``detect_marks``: the detector settings (the fields of
    :class:`pipeline.photogrammetry.marks.DetectorParams`, generated, documented there) and the
    camera prefit below."""

    prefit_cameras: bool = True
    """Refit each camera's interior orientation from the first detections and detect again."""
    prefit_k3: bool = False
    """Include k3 in that refit."""
    overlay_max_side: int = 1024
    """Longest side of the overlay images, px."""

    def detector(self) -> DetectorParams:
        return settings(DetectorParams, self)


def _images(ctx: StageContext) -> list[dict[str, str]]:
    out = []
    for pos, sides in ctx.session.calibration_images().items():
        for side, rel in sides.items():
            out.append({"rel": rel, "kind": "calibration", "position": pos, "side": side})
    for pose, sides in ctx.session.registration_images().items():
        for side, rel in sides.items():
            out.append({"rel": rel, "kind": "registration", "pose": pose, "side": side})
    return out


def prefit_camera(nominal: Camera, dets: list[tuple[str, ImageDetection]], models: dict[str, BoardModel],
                  boards: dict[str, Any], fit_k3: bool) -> tuple[Camera, dict[str, Any]]:
    """Interior orientation + distortion of one camera from its calibration detections
    (cv2.calibrateCamera, one non-planar view per position, nominal camera as the guess).

    Returns the camera (the nominal one when the fit is not better) and a summary."""
    obj, img = [], []
    for _, det in dets:
        X, x = [], []
        for name, bd in det.boards.items():
            if not bd.accepted or bd.dots is None:
                continue
            m = models[name]
            uv = boards[name].dots.first_mm + m.pitch_mm * bd.dots.ij
            X.append(boards[name].board_to_object(uv))
            x.append(bd.dots.xy)
        if X and sum(len(a) for a in X) >= 12:
            obj.append(np.concatenate(X).astype(np.float32))
            img.append(np.concatenate(x).astype(np.float32))
    if not obj:
        return nominal, {"used": False, "reason": "no calibration detections"}
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (0 if fit_k3 else cv2.CALIB_FIX_K3)
    try:
        rms, K, D, _, _ = cv2.calibrateCamera(obj, img, nominal.size, nominal.K.copy(),
                                              nominal.dist.reshape(1, 5).copy(),
                                              flags=flags)
    except cv2.error as exc:
        return nominal, {"used": False, "reason": f"calibrateCamera failed ({str(exc).splitlines()[0][:80]})"}
    cam = Camera(nominal.width, nominal.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(D).ravel()[:5])
    # sanity: a wild solution (focal off by > 20 %, principal point outside the image) is not used
    if (not np.isfinite(rms) or abs(cam.fx / nominal.fx - 1) > 0.2 or abs(cam.fy / nominal.fy - 1) > 0.2
            or not (0 <= cam.cx < cam.width and 0 <= cam.cy < cam.height)):
        return nominal, {"used": False, "reason": f"implausible prefit (rms {rms:.3g} px)", "rms_px": float(rms)}
    return cam, {"used": True, "rms_px": float(rms), "views": len(obj), "camera": cam.to_json()}


def _idle(ctx: StageContext, lent: list[float]) -> Callable[[], bool]:
    """While the workers detect: import the slot checks (scipy's optimizers, half a
    second) that the first looks' digests go to, then lend the time to the engine
    (``ctx.idle``); ``lent`` collects the CPU seconds of each piece."""
    def idle() -> bool:
        t0 = time.process_time()
        try:
            if "pipeline.photogrammetry.slot_checks" not in sys.modules:
                import pipeline.photogrammetry.slot_checks  # noqa: F401
                return True
            return ctx.idle()
        finally:
            lent.append(time.process_time() - t0)
    return idle


def _image_seed(seed: int, rel: str, quick: bool) -> int:
    """A seed per image and pass (OpenCV's RANSAC), so a detection does not depend on which
    images ran before it in the same process, nor on the number of workers."""
    return int(hashlib.sha256(f"{seed}/{rel}/{int(quick)}".encode()).hexdigest()[:8], 16)


def run(ctx: StageContext) -> StageResult:
    """Detect the test-object dots and the arm marks in every calibration and registration image.

    The images are independent: they are detected in a pool of processes
    (:func:`pipeline.common.workers.process_workers`; ``LUNAPIPE_WORKERS=1`` runs them here), each
    with its own seed, so the outputs are the same whatever the number of workers."""
    cpu0 = time.process_time()
    seed_opencv(ctx.seed)
    s = ctx.session
    m = s.manifest
    p: Params = ctx.params
    dp = p.detector()
    boards = {b.name: b for b in m.test_object.boards}
    models = {b.name: board_model(b) for b in m.test_object.boards}
    arms = arm_mark_models(m.manipulator)
    arm_by_name = {a.name: a for a in arms}
    images = _images(ctx)
    nominal = {side: s.camera(side) for side in ("left", "right")}
    warnings: list[str] = []
    dets: dict[str, ImageDetection] = {}
    marks_dir: Path = ctx.outputs["marks"]
    ov_dir: Path = ctx.outputs["marks_overlays"]
    shared = TaskSetup(list(models.values()), list(arms), dp, (nominal["left"].width, nominal["left"].height),
                       str(marks_dir), str(ov_dir), p.overlay_max_side)

    calib = [i for i in images if i["kind"] == "calibration"]
    regis = [i for i in images if i["kind"] == "registration"]

    def task(info: dict[str, str], cam: Camera, quick: bool, write: bool, first: TaskOutput | None = None,
             markers_only: bool = False) -> ImageTask:
        path = s.path(info["rel"])       # (a first pass sends the pixels the engine's check kept, if any)
        return ImageTask(info, str(path), cam, quick, _image_seed(ctx.seed, info["rel"], quick),
                         write, kept_decoded(path) if first is None else first.pixels,
                         None if first is None else first.hits, markers_only, None if first is None else first.det)

    n_workers = process_workers(len(calib) + len(regis))
    pools: list[Any] = [None]
    if n_workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # not fork: a lock another thread of this process holds (OpenCV's, a BLAS pool's) would
        # stay locked in the child for ever; the fork server imports this module once and forks
        # the workers from it
        mp = multiprocessing.get_context("forkserver")
        mp.set_forkserver_preload(WORKER_MODULES)     # (a server the engine started has them already)
        pools[0] = ProcessPoolExecutor(n_workers, mp_context=mp, initializer=mt.init_worker, initargs=(shared,))
    summary: dict[str, Any] = {}
    cpu: list[float] = []
    queue = mt.TaskQueue(shared, pools, cpu, ctx.log, lend_depth=2 * n_workers)
    lent: list[float] = []
    idle = _idle(ctx, lent)
    cams = dict(nominal)
    prefit: dict[str, Any] = {}
    try:
        # (1) every image decoded once: the calibration images (the heaviest tasks, each side's
        # first) detected with the nominal cameras, the registration images' markers found;
        # each image's pixel digest
        ctx.log.info("detect_marks: %d calibration images, %d worker(s)", len(calib), n_workers)
        for i in sorted(calib, key=lambda i: i["side"] != "left"):
            queue.submit(("cali_quick" if p.prefit_cameras else "cali_full", i["rel"], 1),
                         task(i, nominal[i["side"]], p.prefit_cameras, not p.prefit_cameras))
        for i in regis:
            queue.submit(("regi_markers", i["rel"], 1), task(i, nominal[i["side"]], False, False, markers_only=True))
        looks: dict[str, TaskOutput] = {}
        errors: dict[str, Any] = {}
        again_rels: list[str] = []
        side_of = {i["rel"]: i["side"] for i in calib + regis}
        ready: set[str] = set()            # the sides whose camera for the last pass is known
        sent: set[str] = set()             # the images whose last pass is submitted

        def side_ready(side: str) -> None:
            """(2) the camera prefit of one side (the lens model for the detector only), as soon
            as its calibration images are all looked at; then its images' last pass."""
            sd = [(i["rel"], looks[i["rel"]].det) for i in calib if i["side"] == side]
            if p.prefit_cameras:
                cams[side], prefit[side] = prefit_camera(nominal[side], sd, models, boards,  # type: ignore[arg-type]
                                                         p.prefit_k3)
            else:
                prefit[side] = {"used": False, "reason": "disabled"}
            ready.add(side)
            send()

        def send() -> None:
            """(3) the last pass of every image looked at whose side's camera is known (a
            calibration image whose camera is unchanged keeps its first detection), from the
            pixels and markers of (1); outputs image by image."""
            for i in calib + regis:
                rel = i["rel"]
                if rel in sent or rel not in looks or i["side"] not in ready:
                    continue
                sent.add(rel)
                if i["kind"] == "calibration":
                    if looks[rel].summary is not None or cams[i["side"]] is nominal[i["side"]]:
                        continue
                    again_rels.append(rel)
                queue.submit(("cali_full" if i["kind"] == "calibration" else "regi_full", rel, 2),
                             task(i, cams[i["side"]], False, True, looks[rel]))

        last: dict[str, Any] = {}          # the last passes' (output, error) by image
        n_first = len(calib) + len(regis)
        while len(looks) + len(errors) < n_first:
            for (_kind, rel, pass_no), out, err in queue.take(idle):
                if pass_no == 2:             # a last pass that ended before every first look did
                    last[rel] = (out, err)
                    continue
                if err is not None:
                    errors[rel] = err
                    continue
                assert out is not None
                looks[rel] = out
                if errors:
                    continue             # the stage fails once every first look has ended
                side = side_of[rel]
                if side not in ready and all(i["rel"] in looks for i in calib if i["side"] == side):
                    side_ready(side)
                elif side in ready:
                    send()
        for i in calib + regis:          # the first error in the images' order
            mt.raise_error(errors.get(i["rel"]))
        # every image in its own slot (no copy in two slots)
        from pipeline.photogrammetry.slot_checks import distinct_images  # (imported in _idle, beside the workers)

        checks = enforce([distinct_images({i["rel"]: str(looks[i["rel"]].digest) for i in calib + regis},
                                          "detect_marks")])
        for info in calib:
            out = looks[info["rel"]]
            assert out.det is not None
            dets[info["rel"]] = out.det
            if out.summary is not None:
                summary[info["rel"]] = out.summary
        for side in ("left", "right"):
            if side not in ready:         # a side without calibration images
                side_ready(side)
            if not prefit[side].get("used") and prefit[side]["reason"] != "disabled":
                warnings.append(f"detect_marks: {side} camera prefit not used: {prefit[side]['reason']}")
        ctx.log.info("detect_marks: %d calibration images again, %d registration images",
                     len(again_rels), len(regis))
        while len(queue):
            for (_kind, rel, _pass), out, err in queue.take(idle):
                last[rel] = (out, err)
        for rel in [i["rel"] for i in calib if i["rel"] in again_rels] + [i["rel"] for i in regis]:   # (in order)
            out, err = last[rel]
            mt.raise_error(err)
            assert out is not None and out.det is not None and out.summary is not None
            dets[rel] = out.det
            summary[rel] = out.summary
        for info in calib:               # the first pass stands: its image is written here
            if info["rel"] in summary:
                continue
            raw = looks[info["rel"]].pixels
            assert raw is not None
            summary[info["rel"]] = write_image(info, dets[info["rel"]], gray(raw), marks_dir, ov_dir,
                                               p.overlay_max_side, raw)
        looks.clear()
    finally:
        if pools[0] is not None:
            pools[0].shutdown(cancel_futures=True)
    summary = {i["rel"]: summary[i["rel"]] for i in calib + regis}
    write_artifact(ctx.outputs["detections"], Detections.build({
        "images": summary,
        "cameras_used": {k: v.to_json() for k, v in cams.items()},
        "camera_prefit": prefit,
        "boards": sorted(models),
        "arm_marks": sorted(arm_by_name),
        "checks": checks,
    }, s.id))
    # figures
    cal_counts = [summary[i["rel"]]["n_dots"] for i in calib]
    sig = [float(x) for i in calib for b in dets[i["rel"]].boards.values() if b.accepted and b.dots is not None
           for x in b.dots.sigma]
    n_marks = [len(dets[i["rel"]].marks) for i in regis]
    metrics = {
        "n_images": float(len(images)),
        "dots_total": float(sum(cal_counts)),
        "dots_per_calibration_image_min": float(min(cal_counts)) if cal_counts else 0.0,
        "dot_sigma_median_px": float(np.median(sig)) if sig else float("nan"),
        "rejected_total": float(sum(len(d.rejected) for d in dets.values())),
        "arm_marks_found": float(sum(n_marks)),
        "arm_marks_expected": float(len(regis) * len(arms)),
    }
    for side in ("left", "right"):
        if prefit[side].get("used"):
            metrics[f"prefit_rms_px.{side}"] = prefit[side]["rms_px"]
    for i in calib:
        for name, bd in dets[i["rel"]].boards.items():
            if not bd.accepted:
                warnings.append(f"{i['rel']}: board {name} rejected: {bd.reason}")
    for i in regis:
        missing = sorted(set(arm_by_name) - set(dets[i["rel"]].marks))
        if missing:
            warnings.append(f"{i['rel']}: arm marks not found: {', '.join(missing)}")
    details = {"per_image": {rel: {"n_dots": v["n_dots"], "boards": {b: v["boards"][b]["n_dots"] for b in v["boards"]},
                                   "aruco_ids": v["aruco_ids"], "arm_marks": sorted(v["arm_marks"]),
                                   "n_rejected": len(v["rejected"])} for rel, v in summary.items()},
               "camera_prefit": prefit,
               "workers": n_workers if pools[0] is not None else 1, "tasks_cpu_s": round(sum(cpu), 3),
               "tasks": len(cpu), "tasks_cpu_s_by_kind": {k: round(v, 3) for k, v in sorted(queue.kinds.items())},
               # this process: its CPU during the stage (threads included) and the part lent
               "process_cpu_s": round(time.process_time() - cpu0, 3), "lent_cpu_s": round(sum(lent), 3),
               "lent_max_s": round(max(lent, default=0.0), 3), "task_late_max_s": round(queue.late_s, 3),
               "task_late_last_s": round(queue.last_late_s, 3)}
    return StageResult(metrics=metrics, details=details, warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("detect_marks")
