"""Run ``python -m pipeline ARGS`` in this process and print its peak RSS as JSON (last line)."""

import json
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.cli import main  # noqa: E402

t0 = time.perf_counter()
code = main(sys.argv[1:])
print(json.dumps({"exit": code, "inner_s": time.perf_counter() - t0,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
sys.exit(code)
