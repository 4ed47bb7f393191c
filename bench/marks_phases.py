"""Where detect_marks' worker CPU goes: each task kind and step, in this process (OpenCV on one
thread, as in a worker), no profiler (issue 22).

``python bench/marks_phases.py SESSION [N] [--tree DIR]`` (``DIR``: the checkout to measure,
default this one; the session needs a full run first) reruns ``detect_marks`` alone N times
(default 2) with ``LUNAPIPE_WORKERS=1`` and prints one JSON object: per task kind
(``cali_quick``: a calibration image's first look; ``regi_markers``: a registration image's first
look; ``cali_full`` / ``regi_full``: the pass with the refitted cameras, which writes) its CPU
seconds in total and in decode, digest, gray, ArUco (``find_markers``), detection and writing
(CSV + overlay), the least of the N runs.
"""
from __future__ import annotations

import collections
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if "--tree" in sys.argv:                # before the project's imports: they come from that tree
    _i = sys.argv.index("--tree")
    ROOT = Path(sys.argv[_i + 1]).resolve()
    del sys.argv[_i:_i + 2]
sys.path.insert(0, str(ROOT))
os.environ["LUNAPIPE_WORKERS"] = "1"

import cv2  # noqa: E402

from pipeline.cli import main as cli  # noqa: E402
from pipeline.photogrammetry.marks import tasks as mt  # noqa: E402

T: dict[str, float] = collections.defaultdict(float)
KIND = [""]


def _wrap(name: str, label: str) -> None:
    f = getattr(mt, name)

    def g(*a, **k):
        t = time.process_time()
        try:
            return f(*a, **k)
        finally:
            T[f"{KIND[0]}.{label}"] += time.process_time() - t
    setattr(mt, name, g)


for _name, _label in [("decode_image", "decode"), ("pixel_digest", "digest"), ("gray", "gray"),
                      ("find_markers", "aruco"), ("detect_image", "detect"), ("write_image", "write")]:
    _wrap(_name, _label)
_task = mt.detect_task


def _timed_task(task):
    cv2.setNumThreads(1)
    KIND[0] = f"{task.info['kind'][:4]}_{'markers' if task.markers_only else 'quick' if task.quick else 'full'}"
    t = time.process_time()
    try:
        return _task(task)
    finally:
        T[f"{KIND[0]}.TOTAL"] += time.process_time() - t


mt.detect_task = _timed_task


def main() -> None:
    session = sys.argv[1]
    best: dict[str, float] | None = None
    for _ in range(int(sys.argv[2]) if len(sys.argv) > 2 else 2):
        T.clear()
        cli(["run", session, "--only", "detect_marks", "--force"])
        cur = dict(T)
        best = cur if best is None else {k: min(v, best.get(k, v)) for k, v in cur.items()}
    print(json.dumps({k: round(v, 3) for k, v in sorted((best or {}).items())}))


if __name__ == "__main__":
    main()
