"""Sum the per-test CPU log of a suite run (``SUITE_CPU_LOG=prefix make test``, tests/conftest.py).

``python scripts/suite_cpu.py PREFIX [--top 10]`` prints, per worker, the tests' CPU and wall
seconds and their count, the files by CPU seconds, and the slowest tests by wall seconds
(README's table).
"""
from __future__ import annotations

import argparse
import glob
import sys
from collections import defaultdict


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("prefix")
    ap.add_argument("--top", type=int, default=10)
    a = ap.parse_args(argv)
    rows = []
    for path in sorted(glob.glob(f"{a.prefix}.*.tsv")):
        worker = path[len(a.prefix) + 1:-4]
        for line in open(path):
            node, cpu, wall = line.rstrip("\n").split("\t")
            rows.append((worker, node, float(cpu), float(wall)))
    if not rows:
        print(f"no {a.prefix}.*.tsv", file=sys.stderr)
        return 2
    per_worker: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0])
    per_file: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0])
    for w, node, cpu, wall in rows:
        for d, k in ((per_worker, w), (per_file, node.split("::")[0])):
            d[k][0] += cpu
            d[k][1] += wall
            d[k][2] += 1
    print("worker  cpu_s  wall_s  tests")
    for w, (c, wl, n) in sorted(per_worker.items()):
        print(f"{w}  {c:.1f}  {wl:.1f}  {n}")
    print(f"total  {sum(r[2] for r in rows):.1f}  {sum(r[3] for r in rows):.1f}  {len(rows)}")
    print(f"\nfiles by CPU s (top {a.top})")
    for f, (c, wl, n) in sorted(per_file.items(), key=lambda kv: -kv[1][0])[:a.top]:
        print(f"{c:7.1f} {wl:7.1f} {n:4d}  {f}")
    print(f"\ntests by wall s (top {a.top})")
    for _w, node, cpu, wall in sorted(rows, key=lambda r: -r[3])[:a.top]:
        print(f"{wall:7.1f} {cpu:7.1f}  {node}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
