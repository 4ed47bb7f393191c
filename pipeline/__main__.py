"""``python -m pipeline``: see :mod:`pipeline.cli`."""

import os
import sys

# Small dense linear algebra (adjustments, SVDs) is slower with threaded BLAS on 2 cores
# under load; image work uses OpenCV's own threads. Set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS",):
    os.environ.setdefault(_var, "1")

from pipeline.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
