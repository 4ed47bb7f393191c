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
    with pytest.raises(InputFileError) as err:
        dm.run_tasks([task], shared, pools, [], logging.getLogger("test"))
    assert err.value.line() == "error: calibration/a/left.png: image is missing"
    assert pools[0] is None
