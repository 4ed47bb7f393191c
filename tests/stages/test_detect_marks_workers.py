"""detect_marks in a pool of processes: the same marks, byte for byte, as one process (the
images are independent and each is seeded on its own), and the worker count's rules."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.common import workers
from tests.conftest import run_cli, working_copy


def test_two_workers_write_the_marks_one_worker_writes(bench_small_session: Path):
    """bench_small detected by two worker processes: every marks CSV and detections.json's
    per-image entries equal to the run in one process."""
    one = working_copy(bench_small_session, "detect_one_worker")
    r = run_cli("run", str(one), "--only", "detect_marks", "--force", env={"LUNAPIPE_WORKERS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    two = working_copy(bench_small_session, "detect_two_workers")
    r = run_cli("run", str(two), "--only", "detect_marks", "--force", env={"LUNAPIPE_WORKERS": "2"})
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = sorted((one / "out" / "marks").rglob("*.csv")), sorted((two / "out" / "marks").rglob("*.csv"))
    assert len(a) == 18 and [p.relative_to(one / "out") for p in a] == [p.relative_to(two / "out") for p in b]
    for pa, pb in zip(a, b):
        assert pa.read_bytes() == pb.read_bytes(), pa
    import json
    da = json.loads((one / "out" / "detections.json").read_text())["images"]
    db = json.loads((two / "out" / "detections.json").read_text())["images"]
    assert da == db
    assert "2 worker(s)" in r.stderr
    for w in (one, two):
        shutil.rmtree(w / "out", ignore_errors=True)


def test_worker_count_rules(monkeypatch: pytest.MonkeyPatch):
    """LUNAPIPE_WORKERS wins; pytest-xdist's workers share the cores; never more than the tasks."""
    monkeypatch.setattr(workers, "_cores", lambda: 8)
    monkeypatch.delenv("LUNAPIPE_WORKERS", raising=False)
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert workers.worker_count() == 8
    assert workers.worker_count(3) == 3
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "2")
    assert workers.worker_count() == 4
    monkeypatch.setenv("LUNAPIPE_WORKERS", "1")
    assert workers.worker_count(18) == 1
    monkeypatch.setenv("LUNAPIPE_WORKERS", "3")
    assert workers.worker_count(18) == 3
    monkeypatch.setattr(workers, "_cores", lambda: 64)
    monkeypatch.delenv("LUNAPIPE_WORKERS")
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT")
    assert workers.worker_count(100) == workers.MAX_WORKERS


def _failing_initializer() -> None:
    raise SystemExit("this worker cannot start")


def test_a_pool_that_cannot_start_falls_back_to_this_process():
    """Worker processes that die at start (a __main__ they cannot import, say) are dropped; the
    images are detected in the stage's own process, and its errors keep their file and line."""
    import logging
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import numpy as np

    import pipeline.photogrammetry.marks.tasks as mt
    import stages.detect_marks as dm
    from pipeline.common.errors import InputFileError
    from pipeline.photogrammetry.geometry import Camera
    from pipeline.photogrammetry.marks import DetectorParams

    shared = dm.TaskSetup([], [], DetectorParams(), (64, 64), "/nonexistent/marks", "/nonexistent/ov", 64)
    cam = Camera(64, 64, 50.0, 50.0, 32.0, 32.0, np.zeros(5))
    task = dm.ImageTask({"rel": "calibration/a/left.png", "kind": "calibration", "side": "left"},
                    "/nonexistent/left.png", cam, True, 1, False)
    mp = multiprocessing.get_context("forkserver")
    pools = [ProcessPoolExecutor(2, mp_context=mp, initializer=_failing_initializer)]
    q = mt.TaskQueue(shared, pools, [], logging.getLogger("test"))
    q.submit(0, task)
    with pytest.raises(InputFileError) as err:
        for _key, _out, e in q.take():
            mt.raise_error(e)
    assert err.value.line() == "error: calibration/a/left.png: image is missing"
    assert pools[0] is None


def test_task_queue_takes_tasks_as_they_end_and_takes_more_submitted_meanwhile(tmp_path: Path):
    """TaskQueue (detect_marks' passes without a barrier): tasks submitted while others run are
    taken too, each once, with its own error and CPU time; in a pool and in this process alike."""
    import logging
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import numpy as np

    import pipeline.photogrammetry.marks.tasks as mt
    from pipeline.common.errors import InputFileError
    from pipeline.photogrammetry.geometry import Camera
    from pipeline.photogrammetry.marks import DetectorParams

    shared = mt.TaskSetup([], [], DetectorParams(), (64, 64), str(tmp_path / "marks"), str(tmp_path / "ov"), 64)
    cam = Camera(64, 64, 50.0, 50.0, 32.0, 32.0, np.zeros(5))

    def task(name: str) -> mt.ImageTask:
        return mt.ImageTask({"rel": f"calibration/{name}/left.png", "kind": "calibration", "side": "left"},
                            str(tmp_path / f"{name}.png"), cam, True, 1, False)

    mp = multiprocessing.get_context("forkserver")
    for pools in ([ProcessPoolExecutor(2, mp_context=mp, initializer=mt.init_worker, initargs=(shared,))], [None]):
        cpu: list[float] = []
        q = mt.TaskQueue(shared, pools, cpu, logging.getLogger("test"), lend_depth=1)
        for n in ("a", "b", "c"):
            q.submit(("first", n), task(n))
        got: dict[tuple[str, str], object] = {}
        while len(q):
            for key, out, err in q.take(lambda: False):
                assert key not in got and out is None and err is not None
                got[key] = err
                if key[0] == "first":          # a second task per image, submitted as its first ends
                    q.submit(("second", key[1]), task(key[1]))
        assert sorted(got) == sorted((k, n) for k in ("first", "second") for n in "abc")
        for (_, n), err in got.items():
            with pytest.raises(InputFileError) as exc:
                mt.raise_error(err)       # type: ignore[arg-type]
            assert exc.value.line() == f"error: calibration/{n}/left.png: image is missing"
        assert len(cpu) == 6 and set(q.kinds) == {"first", "second"}
        if pools[0] is not None:
            pools[0].shutdown()


class _LifoPool:
    """A stand-in for detect_marks' process pool: one thread that runs the task submitted last
    first, so that some images' last passes end before other images' first looks (an order a
    busy machine can give the real pool). Records which pass each task was, in the order run."""

    order: list[int] = []

    def __init__(self, n: int, mp_context: object = None, initializer: object = None, initargs: tuple = ()):
        import threading

        self._todo: list[tuple[object, object, tuple]] = []
        self._cv = threading.Condition()
        self._stop = False
        self._init = (initializer, initargs)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def submit(self, fn, *args):  # type: ignore[no-untyped-def]
        from concurrent.futures import Future

        fut: Future = Future()
        with self._cv:
            self._todo.append((fut, fn, args))
            self._cv.notify()
        return fut

    def _run(self) -> None:
        init, initargs = self._init
        if callable(init):
            init(*initargs)
        while True:
            with self._cv:
                while not self._todo and not self._stop:
                    self._cv.wait()
                if not self._todo:
                    return
                fut, fn, args = self._todo.pop()
            if fut.set_running_or_notify_cancel():  # type: ignore[attr-defined]
                _LifoPool.order.append(1 if args[0].hits is None else 2)
                try:
                    fut.set_result(fn(*args))  # type: ignore[attr-defined, operator]
                except BaseException as exc:  # noqa: BLE001 - handed to the future
                    fut.set_exception(exc)  # type: ignore[attr-defined]

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        with self._cv:
            if cancel_futures:
                for fut, _, _ in self._todo:
                    fut.cancel()  # type: ignore[attr-defined]
                self._todo.clear()
            self._stop = True
            self._cv.notify()
        if wait:
            self._thread.join()


def test_last_passes_ending_before_first_looks_give_the_same_marks(bench_small_session: Path,
                                                                   monkeypatch: pytest.MonkeyPatch):
    """No barrier between the passes: with tasks ending in an order where some images' last
    passes end before other images' first looks, every marks CSV and detections.json's
    per-image entries equal a run in one process."""
    import concurrent.futures
    import json

    from pipeline.cli import main

    # (its own copy: the two-workers test removes its out/ when it ends, on another test worker maybe)
    one = working_copy(bench_small_session, "detect_one_worker_lifo")
    r = run_cli("run", str(one), "--only", "detect_marks", "--force", env={"LUNAPIPE_WORKERS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    lifo = working_copy(bench_small_session, "detect_lifo")
    import cv2

    _LifoPool.order = []
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _LifoPool)
    monkeypatch.setenv("LUNAPIPE_WORKERS", "2")
    threads = cv2.getNumThreads()        # (the stand-in's thread runs the workers' initializer here)
    try:
        assert main(["run", str(lifo), "--until", "detect_marks", "--force"]) in (0, None)
    finally:
        cv2.setNumThreads(threads)
    order = _LifoPool.order
    assert len(order) == 36 and order.count(1) == 18
    assert order.index(2) < len(order) - 1 - order[::-1].index(1)      # a last pass ran before a first look
    a, b = sorted((one / "out" / "marks").rglob("*.csv")), sorted((lifo / "out" / "marks").rglob("*.csv"))
    assert len(a) == 18 and [p.relative_to(one / "out") for p in a] == [p.relative_to(lifo / "out") for p in b]
    for pa, pb in zip(a, b):
        assert pa.read_bytes() == pb.read_bytes(), pa
    da = json.loads((one / "out" / "detections.json").read_text())["images"]
    db = json.loads((lifo / "out" / "detections.json").read_text())["images"]
    assert da == db
    for w in (one, lifo):
        shutil.rmtree(w / "out", ignore_errors=True)
