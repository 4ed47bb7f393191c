"""``batch --scheduler ADDR`` on a real Dask cluster: a ``dask scheduler`` and two ``dask
worker`` processes started from another folder with the project's venv only (no
PYTHONPATH), on 127.0.0.1. Every wait is bounded."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from pipeline.batch import run_one
from tests.conftest import ROOT, write_minimal_session
from tests.test_packaging import _clean_env

VENV = ROOT / ".venv" / "bin"
pytestmark = pytest.mark.skipif(not (VENV / "lunapipe").exists() or not (VENV / "dask").exists(),
                                reason="no .venv with the project installed: run `make setup` (make test does)")


def _wait_for(pred, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.2)


class Cluster:
    """A scheduler and workers as separate processes (each its own process group)."""

    def __init__(self, where: Path):
        self.where = where
        self.file = where / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []

    def _start(self, *args: str, name: str) -> subprocess.Popen:
        log = self.where / f"{name}.log"
        self.logs.append(log)
        p = subprocess.Popen([str(VENV / "dask"), *args], cwd=self.where, env=_clean_env(),
                             stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def scheduler(self) -> str:
        self._start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                    "--scheduler-file", str(self.file), name="scheduler")
        _wait_for(lambda: self.file.exists() and self.file.stat().st_size > 0, 60, "the scheduler file")
        return json.loads(self.file.read_text())["address"]

    def worker(self, name: str) -> subprocess.Popen:
        return self._start("worker", "--scheduler-file", str(self.file), "--nthreads", "1", "--no-nanny",
                           "--no-dashboard", "--name", name, "--host", "127.0.0.1",
                           "--local-directory", str(self.where / name), name=name)

    def n_workers(self) -> int:
        from distributed import Client
        with Client(scheduler_file=str(self.file), timeout="10s") as c:
            return len(c.scheduler_info()["workers"])

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)

    def tail(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in self.logs if p.exists())


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    where = tmp_path_factory.mktemp("dask_elsewhere")
    c = Cluster(where)
    try:
        c.address = c.scheduler()
        yield c
    finally:
        c.stop()


@pytest.fixture
def two_workers(cluster):
    """Two live ``dask worker`` processes (started, or started again after a kill)."""
    live = [p for p in cluster.procs[1:] if p.poll() is None]
    for _ in range(2 - len(live)):
        cluster.worker(f"w{len(cluster.procs)}")
    _wait_for(lambda: cluster.n_workers() == 2, 120, "two workers")
    return cluster


def _lunapipe(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([str(VENV / "lunapipe"), *args], cwd=cwd, env=_clean_env(), capture_output=True,
                          text=True, timeout=timeout)


def _rows(stdout: str) -> dict[str, str]:
    return {ln.split()[0]: ln for ln in stdout.splitlines() if ln.startswith("/")}


def test_no_worker_is_a_clear_error_not_a_hang(cluster, minimal_session, tmp_path):
    """Before any worker has joined: exit 2 within the wait, naming the scheduler."""
    t0 = time.monotonic()
    r = _lunapipe("batch", str(minimal_session), "--scheduler", cluster.address, "--worker-wait", "3", cwd=tmp_path,
                  timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip().splitlines()[-1] == (f"error: --scheduler {cluster.address}: no Dask worker joined the "
                                                 "scheduler within 3 s (start one: dask worker ADDR)")
    assert time.monotonic() - t0 < 90


def test_batch_on_the_cluster(two_workers, sample_run: Path, tmp_path):
    """A valid bench_small session (its earlier out/ kept: cached stages) and an invalid
    one, on two workers started from another folder: both outcomes in the table."""
    cluster = two_workers
    good, bad = tmp_path / "good", tmp_path / "bad"
    shutil.copytree(sample_run.parent, good, symlinks=True)
    shutil.copytree(sample_run.parent, bad, symlinks=True, ignore=shutil.ignore_patterns("out"))
    (bad / "registration" / "pose_02" / "left.png").write_bytes(b"\xff\xd8\xff\xe0 not a png")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = _lunapipe("batch", str(good), str(bad), "--scheduler", cluster.address, "--html",
                  str(tmp_path / "summary.html"), cwd=elsewhere, timeout=900)
    assert r.returncode == 2, r.stdout + r.stderr + cluster.tail()
    rows = _rows(r.stdout)
    assert " ok " in rows[str(good)], r.stdout
    assert " invalid " in rows[str(bad)]
    assert rows[str(bad)].rstrip().endswith(
        "error: registration/pose_02/left.png: not a PNG file (JPEG data under a .png name)")
    assert "1 passed, 1 failed" in r.stdout
    assert (good / "out" / "report.html").exists() and not (bad / "out").exists()
    assert (tmp_path / "summary.html").exists()
    # both rows name the worker that ran them (host:pid of a dask worker, not this process)
    assert all(f":{os.getpid()} " not in row for row in rows.values())


TOY = {"version": 1, "artifacts": {"slow": "slow/"},
       "stages": {"slow": {"module": "tests.toy_stages.stamp", "inputs": ["session:calibration"],
                           "outputs": ["slow"], "params": {"files": 16, "sleep_s": 0.5}}}}


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def _children(ppid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == ppid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def test_a_worker_killed_mid_batch_loses_no_session(two_workers, tmp_path):
    """Two 8 s sessions, one per worker; one worker is killed (SIGKILL) while both run: its
    session is run again on the other worker, both finish."""
    cluster = two_workers
    cfg = tmp_path / "toy.yaml"
    cfg.write_text(yaml.safe_dump(TOY))
    s1 = write_minimal_session(tmp_path / "s1")
    s2 = write_minimal_session(tmp_path / "s2")
    batch = subprocess.Popen([str(VENV / "lunapipe"), "batch", str(s1), str(s2), "--scheduler", cluster.address,
                              "--config", str(cfg), "--html", str(tmp_path / "summary.html")],
                             cwd=tmp_path, env=_clean_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        staged = [s / "out" / ".staging" / "slow" / "slow" for s in (s1, s2)]
        _wait_for(lambda: all(p.is_dir() and any(p.iterdir()) for p in staged), 120, "both sessions running")
        victim = next(p for p in cluster.procs[1:] if p.poll() is None)
        runs = _children(victim.pid)
        assert runs, "the worker runs its session in a child process"
        os.kill(victim.pid, signal.SIGKILL)          # the worker alone, not its process group
        victim.wait(timeout=30)
        # its child run dies with it (it would otherwise hold the session's lock until done)
        # (within 4 s: the session still has about 7 s of work)
        _wait_for(lambda: not any(Path(f"/proc/{pid}").exists() and _state(pid) != "Z" for pid in runs), 4,
                  "the killed worker's child run to end")
        out, err = batch.communicate(timeout=300)
    finally:
        if batch.poll() is None:
            batch.kill()
            batch.wait(timeout=30)
    assert batch.returncode == 0, out + err + cluster.tail()
    rows = _rows(out)
    assert " ok " in rows[str(s1)] and " ok " in rows[str(s2)], out
    assert "2 passed, 0 failed" in out
    for s in (s1, s2):
        assert len(list((s / "out" / "slow").glob("part*.txt"))) == 16
        assert not any((s / "out" / ".staging").rglob("*.txt"))


def test_a_folder_the_worker_cannot_see(tmp_path):
    """What runs on the worker reports an unseen session at once, naming the worker."""
    r = run_one(str(tmp_path / "not-mounted-here"))
    assert r.exit_code == 2 and r.status == "invalid" and r.seconds == 0.0
    assert r.error.startswith(f"error: {tmp_path / 'not-mounted-here'}: session folder not visible on worker ")
    assert "shared filesystem" in r.error
