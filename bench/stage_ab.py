"""Stages of two trees side by side, interleaved: each stage's own time (its ``run()``: wall and
its thread's CPU) and the whole ``run --only STAGE --force`` call's (wall and the process's CPU,
the engine's part included), the least of every run after the first of each process (which also
imports).

``python bench/stage_ab.py --tree before=/work/wt/before11:SESSION_A --tree after=.:SESSION_B
--stages orient,register_arm --rounds 3 [--repeat 3]``

Each round runs every tree once, in turn (a fresh process per tree and round: ``--worker``), so a
loaded machine weighs on both alike; each session needs a full run first (its inputs), made by
its own tree. Prints one line per stage and tree, and the ratios after / before.
"""
from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path


def worker(root: Path, session: str, stages: list[str], repeat: int) -> dict:
    sys.path.insert(0, str(root))
    from pipeline.cli import main as cli
    from pipeline.engine.config import load_pipeline

    cfg = load_pipeline(root / "configs" / "pipeline.yaml")
    out = {}
    for st in stages:
        mod = importlib.import_module(cfg.stages[st].module)
        orig, rec, tot = mod.run, [], []

        def run(ctx, orig=orig, rec=rec):
            c0, t0 = time.thread_time(), time.perf_counter()
            try:
                return orig(ctx)
            finally:
                rec.append((time.perf_counter() - t0, time.thread_time() - c0))

        mod.run = run
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            if cli(["run", session, "--only", st, "--force"]) != 0:
                raise SystemExit(f"error: {st} failed on {session}")
            tot.append((time.perf_counter() - t0, time.process_time() - c0))
        mod.run = orig
        later = slice(1, None) if repeat > 1 else slice(None)
        out[st] = {"run_wall": min(r[0] for r in rec[later]), "run_cpu": min(r[1] for r in rec[later]),
                   "call_wall": min(t[0] for t in tot[later]), "call_cpu": min(t[1] for t in tot[later])}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", action="append", required=True, help="NAME=TREE:SESSION")
    ap.add_argument("--stages", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each stage per process")
    ap.add_argument("--worker", nargs=2, metavar=("TREE", "SESSION"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    stages = [s for s in a.stages.split(",") if s]
    if a.worker:
        print(json.dumps(worker(Path(a.worker[0]).resolve(), a.worker[1], stages, a.repeat)))
        return
    trees = []
    for t in a.tree:
        name, rest = t.split("=", 1)
        tree, session = rest.rsplit(":", 1)
        trees.append((name, Path(tree).resolve(), session))
    best: dict[tuple[str, str], dict[str, float]] = {}
    for _ in range(a.rounds):
        for name, tree, session in trees:
            py = tree / ".venv" / "bin" / "python"
            res = subprocess.run([str(py), str(Path(__file__).resolve()), "--tree", a.tree[0], "--stages", a.stages,
                                  "--repeat", str(a.repeat), "--worker", str(tree), session],
                                 capture_output=True, text=True, check=True, cwd=tree)
            for st, v in json.loads(res.stdout.strip().splitlines()[-1]).items():
                b = best.setdefault((st, name), {})
                for k, x in v.items():
                    b[k] = min(b.get(k, 1e9), x)
    keys = ("run_wall", "run_cpu", "call_wall", "call_cpu")
    for st in stages:
        for name, _, _ in trees:
            v = best[(st, name)]
            print(f"{st:16s} {name:8s} " + " ".join(f"{k} {v[k]:.3f}" for k in keys))
        if len(trees) == 2:
            b0, b1 = best[(st, trees[0][0])], best[(st, trees[1][0])]
            print(f"{st:16s} ratio    " + " ".join(f"{k} {b1[k] / b0[k]:.2f}" for k in keys))


if __name__ == "__main__":
    main()
