"""Batch runs over many sessions on Dask (``python -m pipeline batch DIR...``).

Each session runs in its own ``python -m pipeline run`` process (launched by a Dask task),
so one session's failure, even a crash, is recorded and the others finish. A
``LocalCluster`` is started unless a scheduler address is given.

With ``--scheduler ADDR`` the tasks run on whatever workers that scheduler has (``dask
scheduler``; ``dask worker ADDR`` on any machine whose Python has this project installed,
``make setup``). What the engine needs from such a cluster:

* every worker sees each session folder at the **same absolute path** as the machine that
  starts the batch (a shared filesystem: NFS, SMB, Lustre...); the task names the session
  by its absolute path. A worker that cannot see it reports that session at once (exit 2,
  ``error: <session>: session folder not visible on worker <host>``), it never waits;
* outputs are written by the worker into ``<session>/out/`` on that shared filesystem, and
  the summary page is written by the machine that started the batch (it reads every ``out/``);
* a worker that dies mid-session (killed, machine lost) takes its child run with it
  (Linux: the child gets SIGTERM when the worker process dies); Dask gives the task to
  another worker, whose run resumes from the last finished stage (the engine's cache and
  atomic commits make a killed run safe to repeat). A session whose workers keep dying is
  reported as ``lost`` after Dask's ``distributed.scheduler.allowed-failures`` attempts;
  when no worker is left for ``worker_wait`` seconds the remaining sessions are reported
  ``lost`` too. Nothing waits without a bound except a session's own run, which
  ``session_timeout`` bounds when given.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.common.errors import SessionError
from pipeline.engine.config import PROJECT_ROOT

MANIFEST_NAME = "session.yaml"
EXIT_LOST = 4           # BatchResult.exit_code of a session no worker could finish (not a process exit code)


@dataclass(frozen=True)
class BatchResult:
    """One session's outcome."""

    session: str
    exit_code: int
    seconds: float
    error: str          # the one-line error for exit 2, the last stderr line for a bug, "" when fine
    worker: str = ""    # host:pid of the worker that ran it ("" when none did)

    @property
    def status(self) -> str:
        return {0: "ok", 2: "invalid", 3: "qa-failed", EXIT_LOST: "lost"}.get(self.exit_code, "bug")


def find_sessions(dirs: list[Path]) -> list[Path]:
    """Session folders (those holding ``session.yaml``) given or found below the given folders
    (two levels deep), in sorted order, without duplicates."""
    found: list[Path] = []
    for d in dirs:
        if (d / MANIFEST_NAME).exists():
            found.append(d)
            continue
        if not d.is_dir():
            raise SessionError(str(d), "not a session folder nor a folder of sessions")
        hits = sorted({p.parent for p in list(d.glob("*/session.yaml")) + list(d.glob("*/*/session.yaml"))})
        if not hits:
            raise SessionError(str(d), "no session.yaml found in it or below it")
        found.extend(hits)
    out, seen = [], set()
    for p in found:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            out.append(p)
    return out


def _prctl() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()       # looked up in the parent: the child only calls it (no dlopen after fork)


def _die_with_parent() -> None:    # pragma: no cover (runs in the child, between fork and exec)
    """Linux: the child gets SIGTERM when the worker that started it dies."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)      # PR_SET_PDEATHSIG


def run_one(session: str, extra: tuple[str, ...] = (), timeout: float | None = None) -> BatchResult:
    """Run the pipeline on one session in a child process (the Dask task, on a worker).

    Parameters
    ----------
    session : str
        Absolute path of the session folder, as the worker sees it.
    extra : tuple of str
        More ``pipeline run`` arguments (``--preset``, ``--force``, ``--config``).
    timeout : float, optional
        Seconds after which the run is stopped and reported (exit 2).
    """
    where = f"{socket.gethostname()}:{os.getpid()}"
    t0 = time.perf_counter()
    if not (Path(session) / MANIFEST_NAME).is_file():
        what = "no session.yaml in it" if Path(session).is_dir() else "session folder not visible"
        return BatchResult(session, 2, 0.0, f"error: {session}: {what} on worker {where} (batch runs need every "
                                            "worker to see the sessions at the same path: a shared filesystem)", where)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PROJECT_ROOT) + os.pathsep + env.get("PYTHONPATH", "")  # for a checkout not installed
    env.setdefault("LUNAPIPE_WORKERS", "1")    # the batch runs sessions side by side: one core each
    popen: dict[str, Any] = {"preexec_fn": _die_with_parent} if _PRCTL is not None else {}
    try:
        r = subprocess.run([sys.executable, "-m", "pipeline", "run", session, *extra], cwd=PROJECT_ROOT,
                           env=env, capture_output=True, text=True, timeout=timeout, **popen)
    except subprocess.TimeoutExpired:
        return BatchResult(session, 2, time.perf_counter() - t0,
                           f"error: {session}: stopped after the session timeout of {timeout:g} s", where)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    err = ""
    if r.returncode != 0 and lines:
        err = lines[-1]
    return BatchResult(session, r.returncode, time.perf_counter() - t0, err, where)


def _table(results: list[BatchResult]) -> str:
    w = max([len("session")] + [len(r.session) for r in results])
    ww = max([len("worker")] + [len(r.worker) for r in results])
    lines = [f"{'session':<{w}}  {'status':<9}  {'time_s':>7}  {'worker':<{ww}}  error"]
    for r in results:
        lines.append(f"{r.session:<{w}}  {r.status:<9}  {r.seconds:7.1f}  {r.worker or '-':<{ww}}  {r.error}")
    ok = sum(r.exit_code == 0 for r in results)
    lines.append(f"{ok} passed, {len(results) - ok} failed")
    return "\n".join(lines)


def _connect(scheduler: str, connect_timeout: float, worker_wait: float) -> Any:
    from dask.distributed import Client
    try:
        client = Client(scheduler, timeout=f"{connect_timeout}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SessionError(f"--scheduler {scheduler}", f"cannot connect to the Dask scheduler within "
                                                       f"{connect_timeout:g} s ({exc.__class__.__name__})") from None
    try:
        client.wait_for_workers(1, timeout=worker_wait)
    except (TimeoutError, OSError):
        client.close()
        raise SessionError(f"--scheduler {scheduler}", f"no Dask worker joined the scheduler within {worker_wait:g} s "
                                                       "(start one: dask worker ADDR)") from None
    return client


def _collect(client: Any, futures: dict[Any, str], worker_wait: float) -> dict[str, BatchResult]:
    """Results by session as tasks finish; a task that failed (its workers kept dying, or a
    worker could not run it) and the tasks left when no worker remains are reported."""
    from distributed.scheduler import KilledWorker

    done: dict[str, BatchResult] = {}
    pending = set(futures)
    alone_since: float | None = None
    while pending:
        for f in [f for f in pending if f.done()]:
            pending.discard(f)
            s = futures[f]
            if f.status == "finished":
                done[s] = f.result()
                continue
            exc = f.exception() if f.status == "error" else None
            if isinstance(exc, KilledWorker):
                why, code = (f"lost: the workers running it died (Dask gave up after its allowed failures: "
                             f"{exc})", EXIT_LOST)
            elif exc is not None:
                why, code = (f"the worker could not run the task: {exc.__class__.__name__}: {exc} "
                             "(is the project installed there? make setup)", 1)
            else:
                why, code = f"lost: task {f.status}", EXIT_LOST
            done[s] = BatchResult(s, code, 0.0, " ".join(why.split()))
        if not pending:
            break
        time.sleep(0.5)
        if client.scheduler_info().get("workers"):
            alone_since = None
            continue
        alone_since = alone_since or time.monotonic()
        if time.monotonic() - alone_since > worker_wait:
            for f in pending:
                done[futures[f]] = BatchResult(futures[f], EXIT_LOST, 0.0,
                                               f"lost: no Dask worker left for {worker_wait:g} s")
                f.cancel()
            break
    return done


def run_batch(dirs: list[Path], workers: int = 2, scheduler: str | None = None, html: Path | None = None,
              preset: str | None = None, force: bool = False, config: Path | None = None,
              session_timeout: float | None = None, worker_wait: float = 60.0,
              connect_timeout: float = 30.0) -> int:
    """Run every session found; print a summary table; write the summary page.

    Parameters
    ----------
    dirs : list of Path
        Session folders, or folders holding session folders.
    workers : int
        Parallel sessions of the local cluster (ignored with ``scheduler``).
    scheduler : str, optional
        Address of a running ``dask scheduler`` (its workers must see the sessions at the
        same absolute paths).
    session_timeout : float, optional
        Seconds after which one session's run is stopped and reported.
    worker_wait : float
        Seconds to wait for a first worker, and after the last worker left, before the
        remaining sessions are reported ``lost``.

    Returns
    -------
    int
        0 when every session succeeded, 2 when any was invalid or failed a stage (or a QA
        verdict under ``--strict``), 1 when any hit a bug or was lost.
    """
    from dask.distributed import Client, LocalCluster

    sessions = [p.resolve() for p in find_sessions(dirs)]     # workers get absolute paths
    extra = tuple((["--preset", preset] if preset else []) + (["--force"] if force else [])
                  + (["--config", str(config.resolve())] if config else []))
    t0 = time.perf_counter()
    cluster = None
    if scheduler:
        client = _connect(scheduler, connect_timeout, worker_wait)
    else:
        # tasks only wait on child processes: threads are enough, one per worker slot
        cluster = LocalCluster(n_workers=1, threads_per_worker=max(1, workers), processes=False,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = {client.submit(run_one, str(s), extra, session_timeout, key=f"session-{k}-{s.name}", pure=False):
                   str(s) for k, s in enumerate(sessions)}
        by_session = _collect(client, futures, worker_wait)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    results = [by_session[str(s)] for s in sessions]
    wall = time.perf_counter() - t0
    print(_table(results))
    print(f"{len(results)} sessions in {wall:.1f} s ({60 * len(results) / max(wall, 1e-9):.2f} sessions/min, "
          f"{'scheduler ' + scheduler if scheduler else f'{workers} workers'})")
    out_dirs = [Path(r.session) / "out" for r in results]
    try:
        from pipeline.qa.summary import write_summary
        page = write_summary(out_dirs, html or Path("batch_summary.html"))
        print(f"summary: {page}")
    except Exception as exc:  # the table above already holds the results
        print(f"summary page not written: {exc!r}", file=sys.stderr)
    if any(r.exit_code not in (0, 2, 3) for r in results):
        return 1
    return 2 if any(r.exit_code != 0 for r in results) else 0
