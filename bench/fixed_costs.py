"""A run's fixed costs, tree beside tree (issue 22): the import CPU, the start-up, detect_marks.

``python bench/fixed_costs.py SESSION --tree LABEL=DIR [--tree ...] [--rounds N] [--json FILE]``

Per round and per tree, interleaved (a shared machine's load falls on every tree alike):

- ``import_cpu_s``: the CPU seconds (user + system, the process and its threads) of
  ``python -c "import <the engine, every stage module of configs/pipeline.yaml, the detector's
  worker module>"`` minus those of ``python -c pass``: what a whole run imports into the
  engine's process;
- a first run (``python -m pipeline run``) on a fresh copy of SESSION (no ``out/``):
  ``startup_s``, the wall time from the start of the process until its log says
  ``[detect_marks] running``; ``detect_marks_s`` (``out/run.json``); ``wall_s``; ``cpu_s``, the
  CPU of the process tree (its worker processes and the fork server included, from
  ``RUSAGE_CHILDREN``); and detect_marks' own figures (``metrics/detect_marks.json``: its
  tasks' CPU, this process's CPU during the stage, the part of it lent to imports).

``--startups N``: N more start-ups per tree, interleaved, each run stopped (its process group
killed) as soon as its log says ``[detect_marks] running`` (a second each: enough samples
for the least to mean something on a shared machine).

Prints one JSON object: per tree every round's figures and, per figure, the least and the median
(the least is the figure of the least loaded moment).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cpu_of(cmd: list[str], cwd: Path, env: dict[str, str]) -> float:
    c0 = _children_cpu()
    subprocess.run(cmd, cwd=cwd, env=env, check=True, capture_output=True)
    return _children_cpu() - c0


def import_cpu(tree: Path) -> float:
    """CPU seconds of importing what a run imports into the engine's process (beyond ``pass``)."""
    stages = yaml.safe_load((tree / "configs" / "pipeline.yaml").read_text())["stages"]
    mods = ["pipeline.engine.runner", *(s["module"] for s in stages.values()), "pipeline.photogrammetry.marks.tasks"]
    env = dict(os.environ, PYTHONPATH=str(tree), OPENBLAS_NUM_THREADS="1")
    py = str(tree / ".venv" / "bin" / "python")
    base = _cpu_of([py, "-c", "pass"], tree, env)
    return _cpu_of([py, "-c", "import " + ", ".join(mods)], tree, env) - base


def first_run(tree: Path, session: Path, work: Path) -> dict:
    copy = work / f"{tree.name}-{session.name}"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("out"))
    env = dict(os.environ, PYTHONPATH=str(tree))
    py = str(tree / ".venv" / "bin" / "python")
    c0 = _children_cpu()
    t0 = time.perf_counter()
    p = subprocess.Popen([py, "-m", "pipeline", "run", str(copy)], cwd=tree, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    startup = None
    assert p.stderr is not None
    for line in p.stderr:
        if startup is None and line.startswith("[detect_marks] running"):
            startup = time.perf_counter() - t0
    code = p.wait()
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - c0
    out: dict = {"exit": code, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                 "startup_s": None if startup is None else round(startup, 3)}
    run = json.loads((copy / "out" / "run.json").read_text())
    out["detect_marks_s"] = run["stages"]["detect_marks"]["seconds"]
    d = json.loads((copy / "out" / "metrics" / "detect_marks.json").read_text())["details"]
    for k in ("tasks_cpu_s", "process_cpu_s", "lent_cpu_s", "workers"):
        out[f"detect_marks.{k}"] = d.get(k)
    shutil.rmtree(copy)
    return out


def startup_only(tree: Path, session: Path, work: Path) -> float | None:
    """Seconds from the start of ``python -m pipeline run`` on a fresh copy until its log says
    ``[detect_marks] running``; the run is stopped then (its process group killed)."""
    copy = work / f"{tree.name}-{session.name}-startup"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("out"))
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.perf_counter()
    p = subprocess.Popen([str(tree / ".venv" / "bin" / "python"), "-m", "pipeline", "run", str(copy)], cwd=tree,
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    seen = None
    assert p.stderr is not None
    for line in p.stderr:
        if line.startswith("[detect_marks] running"):
            seen = time.perf_counter() - t0
            break
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    p.stderr.close()
    shutil.rmtree(copy, ignore_errors=True)
    return None if seen is None else round(seen, 3)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--tree", action="append", default=[], help="LABEL=DIR (repeatable; default: this checkout)")
    ap.add_argument("--rounds", type=int, default=3, help="whole first runs per tree (0: none)")
    ap.add_argument("--startups", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    trees = dict(t.split("=", 1) for t in a.tree) or {"this": str(ROOT)}
    res: dict = {"session": str(a.session), "rounds": a.rounds,
                 "trees": {k: {"tree": v, "runs": []} for k, v in trees.items()}}
    with tempfile.TemporaryDirectory(prefix="fixed_costs_") as tmp:
        for _ in range(a.rounds):
            for label, tree in trees.items():
                r = {"import_cpu_s": round(import_cpu(Path(tree)), 3), **first_run(Path(tree), a.session, Path(tmp))}
                res["trees"][label]["runs"].append(r)
                print(label, json.dumps(r), file=sys.stderr)
        for _ in range(a.startups):
            for label, tree in trees.items():
                res["trees"][label].setdefault("startups_s", []).append(startup_only(Path(tree), a.session, Path(tmp)))
    for t in res["trees"].values():
        keys = [k for k in (t["runs"] or [{}])[0] if isinstance(t["runs"][0][k], (int, float)) and k != "exit"]
        t["least"] = {k: min(r[k] for r in t["runs"] if r[k] is not None) for k in keys}
        t["median"] = {k: round(statistics.median(r[k] for r in t["runs"] if r[k] is not None), 3) for k in keys}
        ups = [x for x in t.get("startups_s", []) if x is not None]
        if ups:
            t["startups_least_s"], t["startups_median_s"] = min(ups), round(statistics.median(ups), 3)
    text = json.dumps(res, indent=1)
    if a.json:
        a.json.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
