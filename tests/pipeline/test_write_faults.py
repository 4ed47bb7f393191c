"""Faults while writing, never silent (issue 20): every checked writer of
``pipeline.common.io`` on a full file system (a small tmpfs; the tests run as root) and under a
file-size limit (``RLIMIT_FSIZE``, the OS's own EFBIG), and whole runs whose ``--out`` fills
up: exit 2 with ``error: <path>: <the OS's words>``, earlier stages intact, no partial file."""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.errors import OutputError
from pipeline.common.io import (
    atomic_write_bytes,
    atomic_write_text,
    write_dots_csv,
    write_float_tif,
    write_geotiff,
    write_json,
    write_mesh_ply,
    write_png,
)
from tests.conftest import ROOT, working_copy

NOSPACE = os.strerror(28)       # "No space left on device"
TOOBIG = os.strerror(27)        # "File too large"


@pytest.fixture
def tiny_fs(tmp_path: Path):
    """A 256 KB tmpfs, mounted for the test and unmounted after it (skipped when mounting is not permitted)."""
    yield from _mount(tmp_path / "tiny", "256k")


def _mount(d: Path, size: str):
    d.mkdir(parents=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def _fill(d: Path, leave: int) -> None:
    """Fill the file system of ``d`` until ``leave`` bytes are free."""
    st = os.statvfs(d)
    free = st.f_bavail * st.f_frsize
    with open(d / "filler", "wb") as fh:
        fh.write(b"\0" * max(free - leave, 0))


def _leftovers(d: Path) -> list[str]:
    return sorted(p.relative_to(d).as_posix() for p in d.rglob("*")
                  if ".tmp" in p.name or p.name.startswith(".staging") or p.name == ".journal.json")


WRITERS = {
    "bytes": lambda p: atomic_write_bytes(p, b"x" * 400_000),
    "text": lambda p: atomic_write_text(p, "y" * 400_000),
    "json": lambda p: write_json(p, {"a": list(range(100_000))}, "s"),
    "dots csv": lambda p: write_dots_csv(p, [("floor", i, i, 1.0 * i, 2.0 * i, 0.01) for i in range(20_000)]),
    "png": lambda p: write_png(p, np.random.default_rng(0).integers(0, 255, (600, 600), dtype=np.uint8)),
    "float tif": lambda p: write_float_tif(p, np.random.default_rng(1).normal(size=(300, 300))),
    "geotiff": lambda p: write_geotiff(p, np.random.default_rng(2).normal(size=(300, 300)), (0.0, 0.0), 5.0),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_full_disk_is_an_output_error_and_leaves_the_old_file(tiny_fs: Path, kind: str):
    """On a full tmpfs every writer raises OutputError naming the path with the OS's words; the
    file that was there stays as it was and no temporary file is left."""
    target = tiny_fs / "sub" / f"out.{kind.replace(' ', '_')}"
    target.parent.mkdir()
    target.write_bytes(b"the earlier version")
    with pytest.raises(OutputError) as ei:
        WRITERS[kind](target)
    assert ei.value.where == str(target) and ei.value.what == NOSPACE
    assert target.read_bytes() == b"the earlier version"
    assert _leftovers(tiny_fs) == []


def test_mesh_on_a_full_disk(tiny_fs: Path):
    """open3d's PLY writer (which gives no reason itself) on a full tmpfs: OutputError with the OS's words."""
    import open3d as o3d
    g = np.stack(np.meshgrid(np.arange(120.0), np.arange(120.0)), -1).reshape(-1, 2)
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.c_[g, np.zeros(len(g))])
    tri = [[i * 120 + j, i * 120 + j + 1, (i + 1) * 120 + j] for i in range(119) for j in range(119)]
    mesh.triangles = o3d.utility.Vector3iVector(np.asarray(tri, np.int32))
    with pytest.raises(OutputError) as ei:
        write_mesh_ply(tiny_fs / "mesh.ply", mesh)
    assert ei.value.what == NOSPACE and not (tiny_fs / "mesh.ply").exists()
    assert _leftovers(tiny_fs) == []


def test_file_size_limit_is_the_os_words(tmp_path: Path):
    """The error injected by the kernel itself (RLIMIT_FSIZE → EFBIG) in a child process: the
    writer's OutputError carries "File too large" and the target is not created."""
    code = ("import sys; from pathlib import Path; from pipeline.common.io import write_png; import numpy as np\n"
            "from pipeline.common.errors import OutputError\n"
            "try:\n"
            "    write_png(Path(sys.argv[1]), np.random.default_rng(0).integers(0, 255, (400, 400), dtype=np.uint8))\n"
            "except OutputError as e:\n"
            "    print(e.line())\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "o.png")], capture_output=True, text=True,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, 50_000)), cwd=ROOT)
    assert r.stdout.strip() == f"error: {tmp_path / 'o.png'}: {TOOBIG}", r.stderr
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- whole runs


def _cli(*args: str, fsize: int | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    pre = (lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))) if fsize else None
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1800, preexec_fn=pre)


def _tree(d: Path) -> dict[str, str]:
    return {p.relative_to(d).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_run_with_a_file_size_limit_exits_2_naming_the_path(bench_small_session: Path, tmp_path: Path):
    """A run whose writes hit the file-size limit in detect_marks (its overlays): exit 2, the
    last line ``error: <the overlay's path>: File too large``, no traceback, nothing committed,
    no partial file (before the fix: libpng errors, "done", exit 0)."""
    work = tmp_path / "s"
    shutil.copytree(bench_small_session, work, ignore=shutil.ignore_patterns("out", "truth"))
    r = _cli("run", str(work), "--until", "detect_marks", fsize=60_000)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "libpng" not in r.stderr
    assert last.startswith(f"error: {work / 'out'}") and last.endswith(f": {TOOBIG}"), last
    out = work / "out"
    assert not (out / "detections.json").exists() and not (out / "marks").exists()
    assert _leftovers(out) == []


def test_full_disk_mid_run_keeps_the_earlier_stages(oriented: Path, tmp_path: Path):
    """``--out`` on a tmpfs holding a finished detect_marks and orient, with 4 KB left: the next
    stage (register_arm) cannot write, so exit 2 with ``error: <path>: No space left on device``,
    detect_marks' and orient's outputs byte for byte as they were, nothing of register_arm, no
    temporary or staging file, no traceback."""
    work = working_copy(oriented, "write_faults_oriented")
    gen = _mount(tmp_path / "fs", "64m")          # the overlays alone are 32 MB
    fs = next(gen)
    try:
        out = fs / "out"
        # ``oriented`` may be a full run (it shares sample_run's copy): register_arm's own outputs
        # are left out, so that the stage runs again here and meets the full disk
        shutil.copytree(oriented / "out", out, ignore=shutil.ignore_patterns(".lock", "report.html",
                                                                            "registration.json", "register_arm.json"))
        before = _tree(out)
        assert "orientation.json" in before
        _fill(fs, 4096)
        r = _cli("run", str(work), "--out", str(out), "--until", "register_arm")
        last = r.stderr.strip().splitlines()[-1]
        assert r.returncode == 2, r.stderr[-3000:]
        assert "Traceback" not in r.stderr
        assert last.startswith(f"error: {out}") and last.endswith(f": {NOSPACE}"), last
        after = _tree(out)
        kept = {k: v for k, v in before.items() if k not in ("run.json", "metrics.json")}
        assert {k: after.get(k) for k in kept} == kept
        assert not (out / "registration.json").exists()
        assert _leftovers(out) == []
        json.loads((out / "run.json").read_text())      # whole (the old one, or the new one if it fit)
    finally:
        next(gen, None)


# --------------------------------------------------------------------------- the engine (toy stages)


def test_stage_warnings_count_in_metrics(minimal_session: Path, tmp_path: Path):
    """``warnings.count`` counts every warning of the run: the session's and each stage's (here
    3 of make_b and 2 of make_d), also when those stages are skipped on a rerun."""
    from tests.pipeline.test_engine import _config, _run
    cfg = _config(tmp_path, make_b={"warn": 3}, make_d={"warn": 2})
    for _ in range(2):
        o = _run(minimal_session, cfg)
        assert o.exit_code == 0
        m = json.loads((minimal_session / "out" / "metrics.json").read_text())
        session_w = json.loads((minimal_session / "out" / "run.json").read_text())["warnings"]
        assert m["warnings.count"] == 5 + len(session_w)


def test_a_stage_writing_on_a_full_disk_is_exit_2(minimal_session: Path, tiny_fs: Path, tmp_path: Path, capsys,
                                                  monkeypatch):
    """A stage's own unchecked write (the toy's ``write_text``) on a full ``--out``: the runner
    turns ENOSPC into ``error: <path>: No space left on device`` (exit 2, not a traceback), the
    stages before it stay committed whole and nothing partial is left. One stage at a time: beside
    make_b, make_d (earlier in the pipeline's order) could meet the full disk first, writing
    run.json, and be the failure named (a race seen when the file ran after test_session.py)."""
    from pipeline.cli import main
    monkeypatch.setenv("LUNAPIPE_WORKERS", "1")
    from tests.pipeline.test_engine import _config
    cfg = _config(tmp_path, make_b={"files": 40})      # 40 files of 16 kB: more than the tmpfs holds
    out = tiny_fs / "out"
    code = main(["run", str(minimal_session), "--config", str(cfg), "--out", str(out)])
    assert code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == f"error: {out}: {NOSPACE}"              # a write(2) error names no file: the folder
    assert len((out / "a.txt").read_text()) == 16          # make_a, committed before, whole
    assert not (out / "b").exists()
    assert _leftovers(out) == []
