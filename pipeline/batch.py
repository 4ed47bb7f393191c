"""Batch runs over many sessions on Dask (``python -m pipeline batch DIR...``).

Each session runs in its own ``python -m pipeline run`` process (launched by a Dask task),
so one session's failure, even a crash, is recorded and the others finish. A
``LocalCluster`` is started unless a scheduler address is given.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.engine.config import PROJECT_ROOT
from pipeline.common.errors import SessionError


@dataclass(frozen=True)
class BatchResult:
    """One session's outcome."""

    session: str
    exit_code: int
    seconds: float
    error: str          # the one-line error for exit 2, the last stderr line for a bug, "" when fine

    @property
    def status(self) -> str:
        return {0: "ok", 2: "invalid", 3: "qa-failed"}.get(self.exit_code, "bug")


def find_sessions(dirs: list[Path]) -> list[Path]:
    """Session folders (those holding ``session.yaml``) given or found below the given folders
    (two levels deep), in sorted order, without duplicates."""
    found: list[Path] = []
    for d in dirs:
        if (d / "session.yaml").exists():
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


def run_one(session: str, extra: tuple[str, ...] = ()) -> BatchResult:
    """Run the pipeline on one session in a child process (the Dask task)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PROJECT_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", session, *extra], cwd=PROJECT_ROOT,
                       env=env, capture_output=True, text=True)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    err = ""
    if r.returncode != 0 and lines:
        err = lines[-1]
    return BatchResult(session, r.returncode, time.perf_counter() - t0, err)


def _table(results: list[BatchResult]) -> str:
    w = max([len("session")] + [len(r.session) for r in results])
    lines = [f"{'session':<{w}}  {'status':<9}  {'time_s':>7}  error"]
    for r in results:
        lines.append(f"{r.session:<{w}}  {r.status:<9}  {r.seconds:7.1f}  {r.error}")
    ok = sum(r.exit_code == 0 for r in results)
    lines.append(f"{ok} passed, {len(results) - ok} failed")
    return "\n".join(lines)


def run_batch(dirs: list[Path], workers: int = 2, scheduler: str | None = None, html: Path | None = None,
              preset: str | None = None, force: bool = False) -> int:
    """Run every session found; print a summary table; write the summary page.

    Returns
    -------
    int
        0 when every session succeeded, 2 when any was invalid or failed a stage (or a QA
        verdict under ``--strict``), 1 when any hit a bug.
    """
    from dask.distributed import Client, LocalCluster

    sessions = find_sessions(dirs)
    extra = tuple((["--preset", preset] if preset else []) + (["--force"] if force else []))
    t0 = time.perf_counter()
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        # tasks only wait on child processes: threads are enough, one per worker slot
        cluster = LocalCluster(n_workers=1, threads_per_worker=max(1, workers), processes=False,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = [client.submit(run_one, str(s), extra, key=f"session-{k}-{s.name}", pure=False)
                   for k, s in enumerate(sessions)]
        results = client.gather(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    wall = time.perf_counter() - t0
    print(_table(results))
    print(f"{len(results)} sessions in {wall:.1f} s ({60 * len(results) / max(wall, 1e-9):.2f} sessions/min, "
          f"{workers} workers)")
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
