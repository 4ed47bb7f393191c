"""Where a session's run leaves a core idle: busy cores and running stages, per time step (issue 22).

``python bench/cpu_timeline.py SESSION [--tree DIR] [--step 0.25] [--json FILE]``

Runs ``python -m pipeline run`` (from ``--tree``, default this checkout) on a fresh copy of
SESSION and samples, every 20 ms, the CPU time of the whole process tree (the pipeline process,
its threads and its worker processes, read from ``/proc/<pid>/stat``) and the stages the log
says are running. Prints one line per step: the cores busy in it (CPU seconds / step seconds,
0–N) as a bar, and the stages running. The sum shows how far the run is from its CPU bound:
``wall`` against ``cpu / cores``.

The figure is the run's own CPU, not the machine's: other load does not count in it, but slows
the run (compare runs of one call only).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TICK = os.sysconf("SC_CLK_TCK")
EVENT = re.compile(r"^\[(\w+)\] (running|done|failed|skipped|cached|up to date)")


def _children(pid: int) -> list[int]:
    out = [pid]
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [c for k in f.read().split() for c in _children(int(k))]
    except OSError:
        pass
    return out


def tree_cpu(pid: int, seen: dict[int, float]) -> float:
    """CPU seconds of ``pid`` and its descendants; ``seen`` keeps the last figure of processes
    that ended (their time is then still counted)."""
    for p in _children(pid):
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            seen[p] = (int(fields[11]) + int(fields[12])) / TICK
        except (OSError, IndexError, ValueError):
            pass
    return sum(seen.values())


def timeline(tree: Path, session: Path, work: Path, step: float) -> dict:
    """One run's samples and stage events."""
    copy = work / session.name
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("out"))
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONUNBUFFERED="1")
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "pipeline", "run", str(copy)], cwd=tree, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    events: list[tuple[float, str, str]] = []

    def read() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            m = EVENT.match(line)
            if m:
                events.append((time.perf_counter() - t0, m.group(1), m.group(2)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: dict[int, float] = {}
    samples = [(0.0, 0.0)]
    while p.poll() is None:
        time.sleep(0.02)
        samples.append((time.perf_counter() - t0, tree_cpu(p.pid, seen)))
    reader.join()
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "cpu_s": samples[-1][1], "exit": p.returncode, "samples": samples,
            "events": events, "step_s": step}


def steps(run: dict) -> list[tuple[float, float, list[str]]]:
    """Per step: start (s), cores busy, stages running."""
    step, samples, events = run["step_s"], run["samples"], run["events"]
    out = []
    t, i = 0.0, 0
    while t < run["wall_s"]:
        while i + 1 < len(samples) and samples[i + 1][0] <= t:
            i += 1
        j = i
        while j + 1 < len(samples) and samples[j][0] < t + step:
            j += 1
        dt = max(samples[j][0] - samples[i][0], 1e-9)
        busy = (samples[j][1] - samples[i][1]) / dt
        running = set()
        for at, name, what in events:
            if at > t + step:
                break
            if what == "running":
                running.add(name)
            elif at <= t:
                running.discard(name)
        out.append((t, busy, sorted(running)))
        t += step
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--tree", type=Path, default=ROOT)
    ap.add_argument("--step", type=float, default=0.25)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="cpu_timeline-") as tmp:
        run = timeline(a.tree.resolve(), a.session.resolve(), Path(tmp), a.step)
    for t, busy, running in steps(run):
        bar = "#" * round(busy * 10)
        print(f"{t:6.2f} {busy:4.2f} {bar:<{10 * cores}} {' '.join(running)}")
    print(f"wall {run['wall_s']:.2f} s, cpu {run['cpu_s']:.2f} s (bound {run['cpu_s'] / cores:.2f} s on "
          f"{cores} cores), exit {run['exit']}")
    if a.json:
        a.json.write_text(json.dumps(run))


if __name__ == "__main__":
    main()
