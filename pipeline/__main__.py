"""``python -m pipeline``: see :mod:`pipeline.cli`."""

import os
import sys

# Small dense linear algebra (adjustments, SVDs) is slower with threaded BLAS on 2 cores
# under load; image work uses OpenCV's own threads. Set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS",):
    os.environ.setdefault(_var, "1")

from pipeline.cli import main  # noqa: E402


def _exit(code: int) -> None:
    """Exit with ``code`` once the exit handlers have run (multiprocessing's: its children
    joined, its semaphores released; logging's flush), without the interpreter's teardown of
    every imported module: after a run (scipy, open3d, matplotlib imported) that takes longer
    than some stages (0.6 s on an idle machine, 2 s on a loaded one; BENCHMARKS.md, issue 22)
    and does nothing a later run needs (every output is written and renamed into place)."""
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    _exit(main())       # (argparse's SystemExit, an internal error's traceback: the usual exit)
