"""Shared fixtures: a minimal valid session (tiny images, for validation and engine tests),
rendered simulator sessions (cached between runs), and a full pipeline run on bench_small."""

from __future__ import annotations

import copy
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.common.io import file_lock

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable

MIN_SIZE = 64


def _board(name, origin, u, v, ids):
    return {"name": name, "origin_mm": origin, "u_axis": u, "v_axis": v, "size_mm": [450, 350],
            "dots": {"pitch_mm": 50, "first_mm": [25, 25], "count": [9, 7], "diameter_mm": 16},
            "aruco": {"dictionary": "DICT_4X4_50",
                      "markers": [{"id": i, "center_mm": [50 + 100 * k, 50], "size_mm": 30, "rotation_deg": 0}
                                  for k, i in enumerate(ids)]}}


def minimal_manifest(size: int = MIN_SIZE) -> dict:
    """A manifest that follows SESSION_FORMAT.md, for images of ``size``²."""
    cam = {"width": size, "height": size, "fx": size * 0.7, "fy": size * 0.7, "cx": (size - 1) / 2,
           "cy": (size - 1) / 2, "dist": [0, 0, 0, 0, 0]}
    return {
        "format": "stereo-session/1", "id": "minimal-0001", "description": "minimal test session",
        "cameras": {"left": dict(cam), "right": dict(cam)},
        "rig_nominal": {"left_to_right": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [-200.0, 0, 0]}},
        "test_object": {"boards": [
            _board("floor", [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1]),
            _board("back", [0, 350, 0], [1, 0, 0], [0, 0, 1], [2, 3]),
            _board("side", [0, 0, 0], [0, 1, 0], [0, 0, 1], [4, 5]),
        ]},
        "manipulator": {
            "marks_pskm_mm": {f"M{k + 1}": {"id": 40 + k, "center": [30.0 * k, 0, 100 + 40 * (k == 2)],
                                             "normal": [0, -1, 0], "up": [0, 0, 1], "size_mm": 36} for k in range(3)},
            "dictionary": "DICT_4X4_50", "gzu_center_pskm_mm": [0, 0, 0], "gzu_top_pskm_mm": [0, 0, 60],
            "limits": {"az_deg": [-120, 120], "r_mm": [250, 1100], "h_mm": [-900, -100]}},
        "calibration": {"positions": ["to_left", "to_center", "to_right"], "reference_position": "to_center"},
        "registration": {"poses": [{"name": f"pose_{k:02d}", "az_deg": -30.0 + 15 * k, "r_mm": 600.0 + 50 * k,
                                    "h_mm": -500.0} for k in range(1, 6)]},
        "survey": {"picks": "survey/picks.csv"},
        "lazma": {"control_command": {"az_deg": 92.0, "r_mm": 400.0, "h_mm": -250.0}},
        "requirements": {"target_error_mm": 15, "lazma_error_mm": 4},
    }


def _texture(seed: int, size: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 1.0)
    return np.clip((img - img.mean()) * 1.5 + 128, 0, 255).astype(np.uint8)


def write_minimal_session(root: Path, manifest: dict | None = None, size: int = MIN_SIZE) -> Path:
    """Write a small valid session folder (textured noise images) and return it."""
    m = manifest or minimal_manifest(size)
    root.mkdir(parents=True, exist_ok=True)
    (root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    rels = [f"calibration/{p}/{s}.png" for p in m["calibration"]["positions"] for s in ("left", "right")]
    rels += [f"registration/{p['name']}/{s}.png" for p in m["registration"]["poses"] for s in ("left", "right")]
    rels += ["survey/left.png", "survey/right.png", "lazma/reference_left.png", "lazma/control_left.png"]
    for k, rel in enumerate(rels):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), _texture(k, size))
    (root / "survey" / "picks.csv").write_text(
        "id,kind,x_left,y_left,x_right,y_right\nT1,target,30.5,31.0,20.25,31.0\nM1,manual,10,12,5,12\n")
    return root


@pytest.fixture
def minimal_session(tmp_path: Path) -> Path:
    """A fresh minimal valid session in a temporary folder."""
    return write_minimal_session(tmp_path / "minimal")


@pytest.fixture
def manifest_factory():
    """A deep copy of the minimal manifest, to break in tests."""
    return lambda: copy.deepcopy(minimal_manifest())


def run_cli(*args: str, cwd: Path = ROOT, env: dict | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    """``python -m pipeline ARGS`` in a subprocess (text output)."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT)
    e.update(env or {})
    return subprocess.run([PY, "-m", "pipeline", *args], cwd=cwd, env=e, capture_output=True, text=True,
                          timeout=timeout)


# --------------------------------------------------------------------------- rendered sessions


LOCKS = ROOT / ".cache" / "locks"
"""Lock files: the test workers (``pytest -n``) render a scene and make a working copy in turn."""


TRUTH_ONLY_SCENES = ROOT / ".cache" / "truth_only_scenes"
"""Scene files written by :func:`rendered` with ``truth_only``."""


def rendered(scene: str, truth_only: bool = False) -> Path:
    """A rendered scene (``simulator.ensure_session``), rendered by one test worker at a time:
    the others wait and take it from the render cache.

    ``truth_only``: the scene (a path) rendered without its calibration and registration images
    (``calibration_images`` / ``registration_images`` false: their truth, marks and poses, is
    written), for the tests that feed the stages from truth (``test_register_arm.feed``,
    ``test_build_dem.write_true_geometry``) and read only the survey and LAZMA images; such a
    session loads with ``load_session(root, check_images=False)``. Every other file is the same,
    byte for byte, as the full render's (tests/simulator/test_series_ground.py)."""
    from simulator import ensure_session
    stem = Path(scene).stem
    if truth_only:
        data = yaml.safe_load(Path(scene).read_text())
        data.update(calibration_images=False, registration_images=False)
        text = yaml.safe_dump(data, sort_keys=False)
        with file_lock(LOCKS / f"scene-{stem}-truth_only.lock"):
            p = TRUTH_ONLY_SCENES / f"{stem}.yaml"
            if not p.is_file() or p.read_text() != text:
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_text(text)
        scene, stem = str(p), f"{stem}-truth_only"
    with file_lock(LOCKS / f"render-{stem}.lock"):
        return Path(ensure_session(scene))


@pytest.fixture(scope="session")
def bench_small_session() -> Path:
    """The rendered bench_small session (cached under .cache/sessions between test runs)."""
    return rendered("bench_small")


def working_copy(src: Path, label: str) -> Path:
    """A copy of a rendered session under .cache/test_runs/<label> (its out/ kept between
    test runs, so the engine's cache applies; made again when the render changed). Test
    workers make it in turn; the engine itself locks a session's out/ while it runs."""
    work = ROOT / ".cache" / "test_runs" / label
    with file_lock(LOCKS / f"copy-{label}.lock"):
        if work.exists() and (work / "session.yaml").read_bytes() != (src / "session.yaml").read_bytes():
            shutil.rmtree(work)
        if not work.exists():
            shutil.copytree(src, work, ignore=shutil.ignore_patterns("out"))
    return work


@pytest.fixture(scope="session")
def oriented(bench_small_session: Path) -> Path:
    """A copy of bench_small run through detect_marks and orient (engine-cached between runs).
    The same working copy as :func:`sample_run`: whichever runs first, the other reuses its
    detect_marks and orient (the engine's cache), so bench_small is detected once per suite."""
    work = working_copy(bench_small_session, "bench_small")
    r = run_cli("run", str(work), "--until", "orient")
    assert r.returncode == 0, r.stderr[-3000:]
    return work


@pytest.fixture(scope="session")
def sample_run(bench_small_session: Path) -> Path:
    """out/ of a full pipeline run on a copy of bench_small (cached by the engine between
    test runs in .cache/test_runs/bench_small/out)."""
    work = working_copy(bench_small_session, "bench_small")
    r = run_cli("run", str(work))
    assert r.returncode == 0, r.stderr[-3000:]
    r = run_cli("evaluate", str(work))
    assert r.returncode == 0, r.stderr[-3000:]
    return work / "out"


# --------------------------------------------------------------------------- CPU seconds per test

CPU_LOG = os.environ.get("SUITE_CPU_LOG")
"""If set, a file prefix: each test worker appends ``nodeid<TAB>cpu_s<TAB>wall_s`` per test to
``$SUITE_CPU_LOG.<worker>.tsv`` (CPU: user + system of the worker's threads and of the
subprocesses it waited for, set-up and tear-down included, so a shared fixture counts in the
first test that asks for it). ``scripts/suite_cpu.py`` sums them (BENCHMARKS.md "Test suite")."""


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not CPU_LOG:
        yield
        return
    import time
    t0, w0 = os.times(), time.perf_counter()
    yield
    t1, w1 = os.times(), time.perf_counter()
    cpu = sum(b - a for a, b in zip(t0[:4], t1[:4]))
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(f"{CPU_LOG}.{worker}.tsv", "a") as f:
        f.write(f"{item.nodeid}\t{cpu:.2f}\t{w1 - w0:.2f}\n")


# --------------------------------------------------------------------------- order

LONG_FILES = ("tests/pipeline/test_history.py", "tests/stages/test_align_lazma.py",
              "tests/stages/test_align_lazma_marks.py", "tests/stages/test_build_dem_lowtexture.py",
              "tests/stages/test_build_dem_checks.py", "tests/stages/test_orient.py",
              "tests/stages/test_slot_refusals.py", "tests/stages/test_align_lazma_checks.py",
              "tests/pipeline/test_adjustment.py", "tests/stages/test_build_dem.py",
              "tests/pipeline/test_marks_sigma.py", "tests/pipeline/test_artifacts.py",
              "tests/stages/test_render_report.py")
"""The files that take longest from a fresh clone, longest first (CPU s measured at commit
79635d6, BENCHMARKS.md "Test suite"): the history series (five renders and five runs), the
LAZMA variants (three renders), the low-texture render, orient's bad-input runs, the
adjustment's Monte Carlo, build_dem's GZU render, the mark-σ Monte Carlo, the full run on
bench_small (issue 20's and 21's files, not measured at 79635d6, placed by their renders: the
sectors GZUs, a second bench_small seed, the low-texture 512² scene). Collected first, then the other files, those with more tests first; with
``pytest -n 2 --dist loadfile --no-loadscope-reorder`` (``make test``) each worker takes the
next file when it is done with one (longest first keeps the two workers' ends close)."""

RENDER_HEAVY = LONG_FILES[:5]
"""The files that render sessions of their own (kept for callers of the old name)."""


def pytest_collection_modifyitems(session, config, items):
    """Order the files: :data:`LONG_FILES` first, in their order, then the others by their
    number of tests, most first (the order within a file is kept)."""
    def rel(item) -> str:
        return Path(str(item.fspath)).resolve().relative_to(ROOT).as_posix()
    count: dict[str, int] = {}
    for it in items:
        count[rel(it)] = count.get(rel(it), 0) + 1

    def rank(item) -> tuple[int, int, str]:
        r = rel(item)
        return (LONG_FILES.index(r), 0, r) if r in LONG_FILES else (len(LONG_FILES), -count[r], r)
    items.sort(key=rank)
