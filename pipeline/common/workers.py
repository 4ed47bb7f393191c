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

import ctypes
import multiprocessing
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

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


# --------------------------------------------------------------------------- BLAS threads

_BLAS_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                 ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
                 ("openblas_set_num_threads", "openblas_get_num_threads"))


def _openblas_handles() -> list[tuple[Any, Any]]:
    """(set, get) thread-count functions of every OpenBLAS this process has loaded (numpy's,
    scipy's, OpenCV's each bundle one); empty where /proc/self/maps is not available."""
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.split()[-1].lower()})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _BLAS_SYMBOLS:
            fset, fget = getattr(lib, set_name, None), getattr(lib, get_name, None)
            if fset is not None and fget is not None:
                fset.argtypes = [ctypes.c_int]
                out.append((fset, fget))
                break
    return out


@contextmanager
def blas_threads(n: int = 1) -> Iterator[None]:
    """Run the block with OpenBLAS limited to ``n`` threads, then restore the counts.

    For small dense problems (an adjustment's 3·10³ × 40 Jacobian, SVD'd at every trust-region
    step) a BLAS thread pool costs more than it gives: its threads spin waiting for work, and
    on a shared 2-core machine they wait for the core the other thread holds (15 SVDs: 0.15 s
    CPU with one thread, 5 s CPU and 18 s wall with two, measured under load). The results
    are the same to rounding."""
    handles = _openblas_handles()
    before = [int(get()) for _, get in handles]
    try:
        for fset, _ in handles:
            fset(int(n))
        yield
    finally:
        for (fset, _), k in zip(handles, before):
            fset(k)
