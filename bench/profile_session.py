"""Where the time of a pipeline run goes: each stage rerun alone under cProfile.

``python bench/profile_session.py SESSION [--top N]`` runs the whole pipeline once (so every
input exists), then reruns each stage with ``--only STAGE --force`` under :mod:`cProfile`,
and prints one JSON object: per stage its wall time and the functions with the most own
time (native OpenCV / open3d / numpy calls included), as shares of the stage.
Stages run in one process here; each is profiled in the engine's thread that runs it. ``--cpu``: no profiler,
each stage's wall and CPU seconds (all threads of this process; what a shared machine inflates
least); ``--repeat N``: N runs each, the least given (the first run in a process also imports);
``--stages a,b``: only these. A session that already has ``out/run.json`` is not rerun first.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # as python -m pipeline does, before numpy is imported
sys.path.insert(0, str(ROOT))

from pipeline.cli import main as cli  # noqa: E402
from pipeline.engine.config import load_pipeline  # noqa: E402


def _label(func: tuple[str, int, str]) -> str:
    path, line, name = func
    if path == "~":
        return name.strip("<>")  # a builtin or extension call, e.g. "method 'detectMarkers' of ..."
    p = Path(path)
    try:
        rel = p.relative_to(ROOT)
    except ValueError:
        parts = p.parts
        rel = Path(*parts[parts.index("site-packages") + 1:]) if "site-packages" in parts else Path(p.name)
    return f"{rel}:{line}({name})"


def stage_cpu(session: Path, stage: str, repeat: int = 1) -> dict:
    """Rerun ``stage`` alone ``repeat`` times (no profiler): its wall and CPU seconds (this
    process, all threads; CPU is what a loaded machine inflates least), each run's and the
    least (the first run in a process also imports the stage's modules)."""
    runs = []
    for _ in range(max(1, repeat)):
        c0, t0 = time.process_time(), time.perf_counter()
        code = cli(["run", str(session), "--only", stage, "--force"])
        runs.append((code, round(time.perf_counter() - t0, 3), round(time.process_time() - c0, 3)))
    return {"exit": max(r[0] for r in runs), "wall_s": min(r[1] for r in runs), "cpu_s": min(r[2] for r in runs),
            "cpu_s_each": [r[2] for r in runs]}


def profile_stage(session: Path, stage: str, top: int) -> dict:
    """Rerun ``stage`` alone under cProfile; its wall time and top functions by own time.

    The engine runs a stage in a thread of its own, so the profiler is switched on in that
    thread, around the stage module's ``run`` (a profiler of the calling thread sees only the
    wait). ``cpu_s`` is that thread's CPU time (not OpenCV's worker threads')."""
    import importlib

    from pipeline.engine.config import load_pipeline as _load

    mod = importlib.import_module(_load(ROOT / "configs" / "pipeline.yaml").stages[stage].module)
    prof, orig, cpu = cProfile.Profile(), mod.run, [0.0]

    def run(ctx):
        c0 = time.thread_time()
        prof.enable()
        try:
            return orig(ctx)
        finally:
            prof.disable()
            cpu[0] = time.thread_time() - c0

    mod.run = run
    t0 = time.perf_counter()
    try:
        code = cli(["run", str(session), "--only", stage, "--force"])
    finally:
        mod.run = orig
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof)
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]  # (cc, nc, tt, ct, callers)
    # the project's own functions by time spent inside them and what they call, below the
    # stage's run() (the engine, the CLI and run() itself are left out)
    ours = [(f, v) for f, v in st.stats.items()
            if f[0].startswith(str(ROOT / "pipeline")) and not f[0].endswith(("engine.py", "cli.py", "stage.py"))]
    inner = sorted(ours, key=lambda kv: kv[1][3], reverse=True)[:top]
    return {"exit": code, "wall_s": round(wall, 3), "cpu_s": round(cpu[0], 3),
            "top": [{"function": _label(f), "calls": v[1], "own_s": round(v[2], 3),
                     "share": round(v[2] / wall, 3)} for f, v in rows],
            "inclusive": [{"function": _label(f), "calls": v[1], "cum_s": round(v[3], 3),
                           "share": round(v[3] / wall, 3)} for f, v in inner]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("--top", type=int, default=6)
    ap.add_argument("--cpu", action="store_true", help="no profiler: each stage's wall and CPU seconds only")
    ap.add_argument("--stages", default="", help="comma-separated stages (default: all)")
    ap.add_argument("--repeat", type=int, default=1, help="with --cpu: runs per stage (the least is given)")
    a = ap.parse_args()
    session = Path(a.session)
    if not (session / "out" / "run.json").is_file() and cli(["run", str(session)]) not in (0, 3):
        raise SystemExit(f"error: {session}: the pipeline run failed")
    stages = [s for s in a.stages.split(",") if s] or list(load_pipeline(ROOT / "configs" / "pipeline.yaml").stages)
    one = (lambda s: stage_cpu(session, s, a.repeat)) if a.cpu else (lambda s: profile_stage(session, s, a.top))
    out = {"session": session.name, "stages": {s: one(s) for s in stages}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
