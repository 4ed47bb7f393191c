"""Detection of one image as a task for a pool of worker processes (``detect_marks``): decode the
file, take its pixel digest, find its markers, detect its dots and arm marks, write its marks CSV
and overlay.

This module imports only what a worker needs (numpy, OpenCV, this package and
:mod:`pipeline.common`; no scipy, no pydantic), so that the fork server that starts the workers
is ready in a fraction of the stage's time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.common.errors import InputFileError, SessionError
from pipeline.common.images import decode_image, full_scale, pixel_digest
from pipeline.common.io import write_dots_csv, write_marks_csv
from pipeline.common.seeding import seed_opencv
from pipeline.photogrammetry.geometry import Camera

from .aruco import MarkerHit
from .image import detect_image, find_markers
from .models import ArmMarkModel, BoardModel, DetectorParams, ImageDetection
from .overlay import overlay, overlay_name, write_overlay

__all__ = ["ImageTask", "TaskOutput", "TaskQueue", "TaskSetup", "detect_task", "gray", "image_summary",
           "init_worker", "raise_error", "write_image"]


def image_summary(info: dict[str, str], det: ImageDetection, marks_rel: str, overlay_rel: str) -> dict[str, Any]:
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


def write_image(info: dict[str, str], det: ImageDetection, img: np.ndarray, marks_dir: Path, ov_dir: Path,
                overlay_max_side: int, raw: np.ndarray | None = None) -> dict[str, Any]:
    """Write one image's marks CSV (dots for calibration images, arm marks for registration
    images, as the spec says) and overlay; return its detections.json entry. ``raw``: the
    decoded file, whose pixels the overlay takes when it is 8-bit."""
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
    ov_rel = overlay_name(rel)
    write_overlay(ov_dir / ov_rel, overlay(img, det, overlay_max_side, _u8(raw)))
    return image_summary(info, det, marks_rel, ov_rel)


@dataclass(frozen=True)
class ImageTask:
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
class TaskSetup:
    """What every task of one stage run shares (sent once to each worker)."""

    models: list[BoardModel]
    arms: list[ArmMarkModel]
    dp: DetectorParams
    size: tuple[int, int]            # (width, height) the manifest gives
    marks_dir: str
    ov_dir: str
    overlay_max_side: int


@dataclass
class TaskOutput:
    """What a task gives back: the detection (None for ``markers_only``), the image's
    detections.json entry (when written), and, from a first look, the pixels' digest, the
    decoded pixels and the markers, for the next pass."""

    det: ImageDetection | None
    summary: dict[str, Any] | None
    digest: str | None
    pixels: np.ndarray | None
    hits: list[MarkerHit] | None


_SETUP: TaskSetup | None = None


def init_worker(shared: TaskSetup) -> None:
    global _SETUP
    _SETUP = shared
    cv2.setNumThreads(1)             # one image per process: no threads fighting over the cores


def gray(raw: np.ndarray) -> np.ndarray:
    """Decoded pixels → float32 in [0, 1], as :func:`pipeline.common.images.read_gray` gives them."""
    return raw.astype(np.float32) / np.float32(full_scale(raw))


def _u8(raw: np.ndarray | None) -> np.ndarray | None:
    """The decoded file when it is 8-bit: exactly the image that ``gray(raw) · 255`` rounds to."""
    return raw if raw is not None and raw.dtype == np.uint8 else None


TaskResult = tuple[str, TaskOutput | None, tuple[type, str, str] | None, float]


def detect_task(task: ImageTask) -> TaskResult:
    """Decode (unless the pixels come with the task), detect and (``task.write``) write one
    image; errors come back as values (a SessionError does not survive pickling); the last
    item is the task's CPU time, s."""
    t0 = time.process_time()
    sh = _SETUP
    assert sh is not None
    rel = task.info["rel"]
    try:
        first = task.hits is None        # a first look (its pixels may come with it: the engine's check decoded them)
        raw = decode_image(Path(task.path), rel) if task.pixels is None else task.pixels
        assert raw is not None
        if raw.shape != (sh.size[1], sh.size[0]):
            raise InputFileError(rel, f"image is {raw.shape[1]}x{raw.shape[0]}, the manifest says "
                                      f"{sh.size[0]}x{sh.size[1]}")
        img = gray(raw)
        digest = pixel_digest(img) if first else None
        hits = find_markers(img, sh.models, sh.arms, _u8(raw)) if task.hits is None else task.hits
        det = summary = None
        if not task.markers_only:
            seed_opencv(task.seed)
            det = detect_image(img, rel, task.cam, sh.models, sh.arms, sh.dp, quick=task.quick, hits=hits,
                               seed=task.start)
            if task.write:
                summary = write_image(task.info, det, img, Path(sh.marks_dir), Path(sh.ov_dir), sh.overlay_max_side,
                                      raw)
        keep = first and not task.write          # a later pass needs the pixels
        out = TaskOutput(det, summary, digest, raw if keep else None, hits if keep else None)
    except SessionError as exc:
        return rel, None, (type(exc), exc.where, exc.what), time.process_time() - t0
    return rel, out, None, time.process_time() - t0


class TaskQueue:
    """Tasks submitted as they become ready and taken back as they end (``detect_marks`` has no
    barrier between its passes: an image's second pass is submitted as soon as its camera is
    refitted, while other images are still in their first look).

    The tasks run in the pool's processes (``pools[0]``), or here when there is none: then each
    runs when it is taken, in the order submitted. A pool whose workers cannot start (they
    import the parent's ``__main__``: a script read from stdin has none) is dropped, and the
    tasks not taken yet run here. ``cpu`` collects each task's CPU time, s; ``kinds`` (the
    key's first item → CPU s) the same per kind of task; ``late_s`` is the longest a task that
    ended in the pool waited to be taken (this thread busy with ``idle``'s work, say)."""

    def __init__(self, shared: TaskSetup, pools: list[Any], cpu: list[float], log: Any, lend_depth: int = 0) -> None:
        self.shared, self.pools, self.cpu, self.log, self.lend_depth = shared, pools, cpu, log, lend_depth
        self.kinds: dict[str, float] = {}
        self.late_s = self.last_late_s = 0.0     # longest (last) a task's end waited to be taken, s
        self._ended: dict[Any, float] = {}
        self._tasks: dict[Any, ImageTask] = {}
        self._futures: dict[Any, Future] = {}
        self._pending: list[Any] = []            # submitted, not taken yet, in the order submitted

    def __len__(self) -> int:
        return len(self._pending)

    def submit(self, key: Any, task: ImageTask) -> None:
        self._tasks[key] = task
        self._pending.append(key)
        if self.pools[0] is not None:
            try:
                fut = self.pools[0].submit(detect_task, task)
                fut.add_done_callback(lambda _f, k=key: self._ended.__setitem__(k, time.perf_counter()))
                self._futures[key] = fut
            except BrokenProcessPool as exc:
                self._drop(exc)

    def _drop(self, exc: BaseException) -> None:
        self.log.warning("detect_marks: the worker processes failed (%s); detecting in this process", exc)
        self.pools[0].shutdown(cancel_futures=True)
        self.pools[0] = None
        self._futures.clear()

    def take(self, idle: Callable[[], bool] | None = None) -> list[tuple[Any, TaskOutput | None, Any]]:
        """The tasks that ended since the last call, at least one (none when nothing is
        pending): (key, output or None, error or None; see :func:`raise_error`).

        While the pool's processes work and more than ``lend_depth`` tasks are unfinished, this
        thread calls ``idle`` (the caller's other work, one piece a call; a piece can take half
        a second, during which no task is taken nor submitted: with the queue that deep the
        workers do not run dry meanwhile, and the stage's tail is not delayed); otherwise, and
        once it has nothing to do, it just waits."""
        if not self._pending:
            return []
        while self.pools[0] is not None:
            done = [k for k in self._pending if self._futures[k].done()]
            if done:
                try:
                    got = [(k, self._futures[k].result()) for k in done]
                except BrokenProcessPool as exc:
                    self._drop(exc)
                    break
                return [self._taken(k, res) for k, res in got]
            running = [self._futures[k] for k in self._pending]
            lend = idle is not None and len(running) > self.lend_depth
            if not lend or not idle():       # type: ignore[misc]
                wait(running, timeout=0.1 if lend else None, return_when=FIRST_COMPLETED)
        global _SETUP
        _SETUP = self.shared         # OpenCV keeps its threads here: this process runs the other stages
        k = self._pending[0]
        return [self._taken(k, detect_task(self._tasks[k]))]

    def _taken(self, key: Any, res: TaskResult) -> tuple[Any, TaskOutput | None, Any]:
        self._pending.remove(key)
        self._tasks.pop(key, None)
        self._futures.pop(key, None)
        if key in self._ended:
            self.last_late_s = time.perf_counter() - self._ended.pop(key)
            self.late_s = max(self.late_s, self.last_late_s)
        _rel, out, err, seconds = res
        self.cpu.append(seconds)
        kind = str(key[0]) if isinstance(key, tuple) else ""
        self.kinds[kind] = self.kinds.get(kind, 0.0) + seconds
        return key, out, err


def raise_error(err: tuple[type, str, str] | None) -> None:
    """Raise a task's error (as :func:`detect_task` gives it back), if any."""
    if err is not None:
        cls, where, what = err
        raise cls(where, what)
