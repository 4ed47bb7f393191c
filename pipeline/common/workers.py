"""How many processes or threads a stage may use for work that is independent (images, strips).

One place decides, so that the stages neither idle a core nor oversubscribe the machine:

- ``LUNAPIPE_WORKERS`` (an integer ≥ 1) wins when set: ``1`` runs everything in the stage's own
  thread, as before;
- under pytest-xdist (``PYTEST_XDIST_WORKER_COUNT``) the cores are shared between its workers;
- inside a daemonic process (a multiprocessing or Dask worker) no child process may be started,
  so :func:`process_workers` is 1 there;
- else the cores this process may run on (``os.sched_getaffinity``), at most :data:`MAX_WORKERS`.

The count never enters a stage's cache key: the outputs do not depend on it (the stages that
use it seed every task on its own).
"""

from __future__ import annotations

import multiprocessing
import os

MAX_WORKERS = 8
"""Most workers used however many cores there are (the stages have 18-30 independent tasks)."""


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):      # not on Linux
        return os.cpu_count() or 1


def worker_count(tasks: int | None = None) -> int:
    """Workers for ``tasks`` independent tasks (threads or processes), ≥ 1.

    Parameters
    ----------
    tasks : int, optional
        How many tasks there are (no more workers than tasks).
    """
    env = os.environ.get("LUNAPIPE_WORKERS", "").strip()
    if env:
        try:
            n = max(1, int(env))
        except ValueError:
            n = 1
    else:
        n = _cores()
        shared = os.environ.get("PYTEST_XDIST_WORKER_COUNT", "").strip()
        if shared.isdigit() and int(shared) > 0:
            n = max(1, n // int(shared))
        n = min(n, MAX_WORKERS)
    if tasks is not None:
        n = min(n, max(1, int(tasks)))
    return max(1, n)


def process_workers(tasks: int | None = None) -> int:
    """Like :func:`worker_count`, but 1 where this process may not start children (daemonic)."""
    if multiprocessing.current_process().daemon:
        return 1
    return worker_count(tasks)
