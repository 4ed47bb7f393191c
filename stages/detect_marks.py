"""Stage ``detect_marks``: dot centres of the test object and arm-mark centres in every
calibration and registration image (``pipeline.photogrammetry.marks``).

Three steps: (1) detect every calibration image with the nominal cameras; (2) refit
each camera's interior orientation and distortion from those dots (OpenCV's
calibrateCamera on the known 3D test object, one view per position) — only to model
the lens for the detector (predictions, undistortion before the perspective-bias
correction); (3) detect every image again with the refitted cameras. Steps (1) and (3) run
their images in a pool of processes (:mod:`pipeline.common.workers`), each image with a seed
of its own, so the outputs do not depend on the number of workers.

Outputs: ``marks/<image path>.csv`` (spec columns; dots for calibration images, arm
marks for registration images), ``overlays/marks/<image path>`` (downscaled PNG) and
``detections.json`` (per image: boards, dots per board, ArUco ids, arm marks, rejected
detections with reasons; the refitted cameras).
"""

from __future__ import annotations

import hashlib
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.artifacts import Detections, write_artifact
from pipeline.common.errors import InputFileError, SessionError
from pipeline.common.images import decode_image, full_scale
from pipeline.common.io import write_dots_csv, write_marks_csv, write_png
from pipeline.common.seeding import seed_opencv
from pipeline.common.workers import process_workers
from pipeline.engine.stage import StageContext, StageResult, dataclass_params, settings
from pipeline.photogrammetry.checks import enforce
from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.marks import (
    ArmMarkModel,
    BoardModel,
    DetectorParams,
    ImageDetection,
    MarkerHit,
    arm_mark_models,
    board_model,
    detect_image,
    find_markers,
    overlay,
)
from pipeline.photogrammetry.slot_checks import distinct_images, pixel_digest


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


def _image_summary(info: dict[str, str], det: ImageDetection, marks_rel: str, overlay_rel: str) -> dict[str, Any]:
    boards: dict[str, dict[str, Any]] = {}
    for name, bd in det.boards.items():
        n = 0 if bd.dots is None else len(bd.dots.ij)
        boards[name] = {
            "accepted": bool(bd.accepted), "n_dots": n if bd.accepted else 0, "n_measured": n,
            "marker_ids": bd.marker_ids, "reason": bd.reason or None,
            "median_sigma_px": float(np.median(bd.dots.sigma)) if bd.dots is not None and n else None,
            "homography": None if bd.H is None else bd.H.tolist(),
        }
    return {
        **info,
        "marks_csv": marks_rel, "overlay": overlay_rel,
        "aruco_ids": sorted({m["id"] for m in det.markers}),
        "markers": det.markers,
        "boards": boards,
        "n_dots": sum(int(b["n_dots"]) for b in boards.values()),
        "arm_marks": {k: {"id": m.id, "x": float(m.xy[0]), "y": float(m.xy[1]), "sigma_px": float(m.sigma),
                          "corners": m.corners.tolist(), "method": m.method} for k, m in det.marks.items()},
        "rejected": det.rejected,
    }


def _write_image(info: dict[str, str], det: ImageDetection, img: np.ndarray, marks_dir: Path, ov_dir: Path,
                 overlay_max_side: int) -> dict[str, Any]:
    """Write one image's marks CSV (dots for calibration images, arm marks for registration
    images, as the spec says) and overlay; return its detections.json entry."""
    rel = info["rel"]
    marks_rel = f"{rel}.csv"
    if info["kind"] == "calibration":
        rows = []
        for name, bd in det.boards.items():
            if bd.accepted and bd.dots is not None:
                for (i, j), (x, y), sg in zip(bd.dots.ij, bd.dots.xy, bd.dots.sigma):
                    rows.append((name, int(i), int(j), float(x), float(y), float(sg)))
        write_dots_csv(marks_dir / marks_rel, rows)
    else:
        write_marks_csv(marks_dir / marks_rel, [(k, float(v.xy[0]), float(v.xy[1]), float(v.sigma))
                                                for k, v in sorted(det.marks.items())])
    ov_rel = rel if rel.lower().endswith(".png") else f"{rel}.png"
    write_png(ov_dir / ov_rel, overlay(img, det, overlay_max_side))
    return _image_summary(info, det, marks_rel, ov_rel)


@dataclass(frozen=True)
class _Task:
    """One image to detect (and, in the last pass, to write), as sent to a worker.

    ``pixels`` (the decoded file, its own dtype) and ``hits`` (its ArUco markers) come from the
    first pass, so that no image is decoded or searched for markers twice; ``markers_only``
    (a first look at a registration image) decodes it, takes its digest and finds its markers;
    ``start`` (the first pass's detection of a calibration image) is where the second pass starts
    from (:func:`pipeline.photogrammetry.marks.detect_image`'s ``seed``)."""

    info: dict[str, str]
    path: str
    cam: Camera
    quick: bool
    seed: int
    write: bool
    pixels: np.ndarray | None = None
    hits: list[MarkerHit] | None = None
    markers_only: bool = False
    start: ImageDetection | None = None


@dataclass(frozen=True)
class _Shared:
    """What every task of one stage run shares (sent once to each worker)."""

    models: list[BoardModel]
    arms: list[ArmMarkModel]
    dp: DetectorParams
    size: tuple[int, int]            # (width, height) the manifest gives
    marks_dir: str
    ov_dir: str
    overlay_max_side: int


@dataclass
class _Out:
    """What a task gives back: the detection (None for ``markers_only``), the image's
    detections.json entry (when written), and, from a first look, the pixels' digest, the
    decoded pixels and the markers, for the next pass."""

    det: ImageDetection | None
    summary: dict[str, Any] | None
    digest: str | None
    pixels: np.ndarray | None
    hits: list[MarkerHit] | None


_SHARED: _Shared | None = None


def _init_worker(shared: _Shared) -> None:
    global _SHARED
    _SHARED = shared
    cv2.setNumThreads(1)             # one image per process: no threads fighting over the cores


def _image_seed(seed: int, rel: str, quick: bool) -> int:
    """A seed per image and pass (OpenCV's RANSAC), so a detection does not depend on which
    images ran before it in the same process, nor on the number of workers."""
    return int(hashlib.sha256(f"{seed}/{rel}/{int(quick)}".encode()).hexdigest()[:8], 16)


def _gray(raw: np.ndarray) -> np.ndarray:
    """Decoded pixels → float32 in [0, 1], as :func:`pipeline.common.images.read_gray` gives them."""
    return raw.astype(np.float32) / np.float32(full_scale(raw))


_Result = tuple[str, _Out | None, tuple[type, str, str] | None, float]


def _detect_task(task: _Task) -> _Result:
    """Decode (unless the pixels come with the task), detect and (``task.write``) write one
    image; errors come back as values (a SessionError does not survive pickling); the last
    item is the task's CPU time, s."""
    t0 = time.process_time()
    sh = _SHARED
    assert sh is not None
    rel = task.info["rel"]
    try:
        first = task.pixels is None
        raw = decode_image(Path(task.path), rel) if first else task.pixels
        assert raw is not None
        if raw.shape != (sh.size[1], sh.size[0]):
            raise InputFileError(rel, f"image is {raw.shape[1]}x{raw.shape[0]}, the manifest says "
                                      f"{sh.size[0]}x{sh.size[1]}")
        img = _gray(raw)
        digest = pixel_digest(img) if first else None
        hits = find_markers(img, sh.models, sh.arms) if task.hits is None else task.hits
        det = summary = None
        if not task.markers_only:
            seed_opencv(task.seed)
            det = detect_image(img, rel, task.cam, sh.models, sh.arms, sh.dp, quick=task.quick, hits=hits,
                               seed=task.start)
            if task.write:
                summary = _write_image(task.info, det, img, Path(sh.marks_dir), Path(sh.ov_dir), sh.overlay_max_side)
        keep = first and not task.write          # a later pass needs the pixels
        out = _Out(det, summary, digest, raw if keep else None, hits if keep else None)
    except SessionError as exc:
        return rel, None, (type(exc), exc.where, exc.what), time.process_time() - t0
    return rel, out, None, time.process_time() - t0


def _run_tasks(tasks: list[_Task], shared: _Shared, pools: list[Any], cpu: list[float], log: Any) -> list[_Out]:
    """The tasks' outputs in order: in the pool's processes (``pools[0]``), or here when there
    is none (``cpu`` collects each task's CPU time, s).

    A pool whose workers cannot start (they import the parent's ``__main__``: a script read
    from stdin has none) is dropped and the images are detected here."""
    results = None
    if pools[0] is not None:
        try:
            results = list(pools[0].map(_detect_task, tasks))
        except BrokenProcessPool as exc:
            log.warning("detect_marks: the worker processes failed (%s); detecting in this process", exc)
            pools[0].shutdown(cancel_futures=True)
            pools[0] = None
    if results is None:
        global _SHARED
        _SHARED = shared              # OpenCV keeps its threads here: this process runs the other stages
        results = [_detect_task(t) for t in tasks]
    out = []
    for _rel, res, err, seconds in results:
        cpu.append(seconds)
        if err is not None:
            cls, where, what = err
            raise cls(where, what)
        assert res is not None
        out.append(res)
    return out


def run(ctx: StageContext) -> StageResult:
    """Detect the test-object dots and the arm marks in every calibration and registration image.

    The images are independent: they are detected in a pool of processes
    (:func:`pipeline.common.workers.process_workers`; ``LUNAPIPE_WORKERS=1`` runs them here), each
    with its own seed, so the outputs are the same whatever the number of workers."""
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
    shared = _Shared(list(models.values()), list(arms), dp, (nominal["left"].width, nominal["left"].height),
                     str(marks_dir), str(ov_dir), p.overlay_max_side)

    calib = [i for i in images if i["kind"] == "calibration"]
    regis = [i for i in images if i["kind"] == "registration"]

    def task(info: dict[str, str], cam: Camera, quick: bool, write: bool, first: _Out | None = None,
             markers_only: bool = False) -> _Task:
        return _Task(info, str(s.path(info["rel"])), cam, quick, _image_seed(ctx.seed, info["rel"], quick), write,
                     None if first is None else first.pixels, None if first is None else first.hits, markers_only,
                     None if first is None else first.det)

    n_workers = process_workers(len(calib) + len(regis))
    pools: list[Any] = [None]
    if n_workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # not fork: a lock another thread of this process holds (OpenCV's, a BLAS pool's) would
        # stay locked in the child for ever; the fork server imports this module once and forks
        # the workers from it
        mp = multiprocessing.get_context("forkserver")
        mp.set_forkserver_preload([__name__])
        pools[0] = ProcessPoolExecutor(n_workers, mp_context=mp, initializer=_init_worker, initargs=(shared,))
    summary: dict[str, Any] = {}
    cpu: list[float] = []
    try:
        # (1) every image decoded once: the calibration images detected with the nominal
        # cameras, the registration images' markers found; each image's pixel digest
        ctx.log.info("detect_marks: %d calibration images, %d worker(s)", len(calib), n_workers)
        first = _run_tasks([task(i, nominal[i["side"]], p.prefit_cameras, not p.prefit_cameras) for i in calib]
                           + [task(i, nominal[i["side"]], False, False, markers_only=True) for i in regis],
                           shared, pools, cpu, ctx.log)
        looks = {info["rel"]: out for info, out in zip(calib + regis, first)}
        # every image in its own slot (no copy in two slots), before anything is written from
        # the refitted cameras
        checks = enforce([distinct_images({rel: str(o.digest) for rel, o in looks.items()}, "detect_marks")])
        for info in calib:
            out = looks[info["rel"]]
            assert out.det is not None
            dets[info["rel"]] = out.det
            if out.summary is not None:
                summary[info["rel"]] = out.summary
        # (2) camera prefit (the lens model for the detector only)
        cams = dict(nominal)
        prefit: dict[str, Any] = {}
        for side in ("left", "right"):
            sd = [(i["rel"], dets[i["rel"]]) for i in calib if i["side"] == side]
            if p.prefit_cameras:
                cams[side], prefit[side] = prefit_camera(nominal[side], sd, models, boards, p.prefit_k3)
                if not prefit[side]["used"]:
                    warnings.append(f"detect_marks: {side} camera prefit not used: {prefit[side]['reason']}")
            else:
                prefit[side] = {"used": False, "reason": "disabled"}
        # (3) every image again with the refitted cameras (a calibration image whose camera is
        # unchanged keeps its first detection), from the pixels and markers of (1); outputs
        # image by image
        again = [i for i in calib if i["rel"] not in summary and cams[i["side"]] is not nominal[i["side"]]]
        keep = [i for i in calib if i["rel"] not in summary and i not in again]
        ctx.log.info("detect_marks: %d calibration images again, %d registration images",
                     len(again), len(regis))
        todo = again + regis
        for info, out in zip(todo, _run_tasks([task(i, cams[i["side"]], False, True, looks[i["rel"]]) for i in todo],
                                              shared, pools, cpu, ctx.log)):
            assert out.det is not None and out.summary is not None
            dets[info["rel"]] = out.det
            summary[info["rel"]] = out.summary
        for info in keep:        # the first pass stands: its image is written here
            raw = looks[info["rel"]].pixels
            assert raw is not None
            summary[info["rel"]] = _write_image(info, dets[info["rel"]], _gray(raw), marks_dir, ov_dir,
                                                p.overlay_max_side)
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
               "tasks": len(cpu)}
    return StageResult(metrics=metrics, details=details, warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("detect_marks")
