"""The stages' worker processes made ready before the first stage runs (issue 22: start-up).

A stage that detects or draws in worker processes (``multiprocessing``'s fork server) declares
the modules its workers need in a top-level literal of its module::

    WORKER_MODULES = ["pipeline.photogrammetry.marks.tasks"]

:func:`start_worker_server` starts the fork server at once, with the declared modules of the
stages that are about to run imported in it (``multiprocessing.set_forkserver_preload``), so
that the server imports them on the other core while this process imports its own modules and
checks the images; every worker forked from it later (detect_marks' pool, the report's) starts
with them already imported. The list is read from the source (no stage module is imported for
it: importing them is most of the start-up's time).

Nothing changes in any output: the workers run the same code; only when they start differs.
"""

from __future__ import annotations

import ast
import multiprocessing
import os
from collections.abc import Iterable
from multiprocessing import forkserver

from pipeline.common.workers import process_workers
from pipeline.engine.hashing import module_source, parsed

WORKER_MODULES = "WORKER_MODULES"
"""The name of a stage module's top-level literal list of its workers' modules."""


def worker_modules(module: str) -> tuple[str, ...]:
    """The modules a stage module's worker processes need (its top-level literal
    ``WORKER_MODULES = [...]``), read from its source; () when it declares none or is not a
    project module."""
    path = module_source(module)
    if path is None:
        return ()
    st = os.stat(path)
    tree = parsed(str(path), st.st_mtime_ns, st.st_size)
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == WORKER_MODULES
                                                for t in node.targets):
            value = ast.literal_eval(node.value)
            return tuple(str(x) for x in value)
    return ()


def start_worker_server(modules: Iterable[str]) -> bool:
    """Start the fork server now, with ``modules`` imported in it (in this order), unless this
    process may not start worker processes (:func:`pipeline.common.workers.process_workers`
    < 2: the stages then work in their own process) or no module is asked for.

    Returns True when the server was asked to start (it starts in the background: this call
    does not wait for its imports). A server already running keeps the modules it has.
    """
    wanted = list(dict.fromkeys(modules))
    if not wanted or process_workers(2) < 2:
        return False
    multiprocessing.get_context("forkserver").set_forkserver_preload(wanted)
    forkserver.ensure_running()
    return True
