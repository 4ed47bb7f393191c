"""render_report's wall and CPU, its worker processes included, in several trees in one call.

``python bench/report_speed.py SESSION [SESSION ...] --tree before=DIR --tree after=DIR [--repeat 3]``

Each tree gets a session copy of its own (``SESSION.<tree>``, copied once, ``out/`` included:
the session must have had a full run) and a long-lived driver process (the tree's
``.venv/bin/python``, the tree first on ``sys.path``) that reruns ``render_report`` alone
(``pipeline run COPY --only render_report --force``), as the engine does in a full run: the
fork server started ahead with the stage's worker modules. One warm-up run each (imports,
fork server), then ``--repeat`` rounds, the trees alternated run by run; the least of each
figure is printed:

* ``stage_s``: the stage's own wall (``out/run.json``), what a run waits for;
* ``call_s``: the whole ``pipeline run --only`` call;
* ``cpu_s``: this driver's CPU (every thread) during the call, plus the CPU of the report's
  worker processes (the fork server's reaped children, ``/proc/PID/stat`` cutime + cstime);
* ``worker_cpu_s``: the workers' part of it;
* ``stage_cpu_s``: the CPU (every thread) of the stage's ``run`` alone, without the engine's work
  around it in the call (its run record, input hashes, package versions).

``--profile DIR``: instead, one run per tree under cProfile: the stage's thread, and each section
in the thread that draws it (a wrapper of ``pipeline.qa.report._build`` installed in the fork
server, for trees whose report draws in worker processes, and in the driver); stats files
``DIR/<session>-<tree>/{parent,worker}-<pid>*.prof``, each section's wall and thread CPU in
``sections.jsonl``, the top functions printed.
``--keep``: the report of each tree's last run is copied to ``SESSION.<tree>.html``.
``--sections``: every section drawn in the stage's own thread (``LUNAPIPE_WORKERS=1``: no worker
process, no thread pool), each one's CPU (``time.thread_time``) given, the least of the runs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import textwrap
from pathlib import Path

CHILD = textwrap.dedent(r"""
    import cProfile, json, os, sys, time
    tree, session, prof_dir, hook_dir, per_section = sys.argv[1:6]
    if per_section:
        os.environ["LUNAPIPE_WORKERS"] = "1"     # every section in the stage's own thread, one after another
    sys.path.insert(0, tree)
    os.chdir(tree)
    import multiprocessing
    from multiprocessing import forkserver
    from pipeline.engine.warm import worker_modules
    mods = list(worker_modules("stages.render_report"))
    if prof_dir:
        sys.path.insert(0, hook_dir)
        os.environ["REPORT_PROF_DIR"] = prof_dir
        os.environ["PYTHONPATH"] = os.pathsep.join([hook_dir] + [p for p in [os.environ.get("PYTHONPATH")] if p])
        mods.append("_report_prof_hook")
    multiprocessing.get_context("forkserver").set_forkserver_preload(mods)
    forkserver.ensure_running()          # the engine's warm server (a running one keeps its modules)
    from pipeline.cli import main as cli
    import stages.render_report, pipeline.qa.report    # imported ahead in a full run (ctx.idle)
    if prof_dir:
        import _report_prof_hook     # the sections drawn in this process's threads are profiled too
    secs = {}
    if per_section:
        _orig_build = pipeline.qa.report._build

        def _timed(fn, ctx):
            c0 = time.thread_time()
            try:
                return _orig_build(fn, ctx)
            finally:
                secs[fn.__name__] = round(time.thread_time() - c0, 3)

        pipeline.qa.report._build = _timed
    stage_cpu = [0.0]
    _orig_run = stages.render_report.run

    def _run_timed(ctx):
        c0 = time.process_time()
        try:
            return _orig_run(ctx)
        finally:
            stage_cpu[0] = time.process_time() - c0

    stages.render_report.run = _run_timed         # the stage's own CPU, without the engine's around it
    tick = os.sysconf("SC_CLK_TCK")

    def reaped() -> float:
        pid = forkserver._forkserver._forkserver_pid
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[13]) + int(f[14])) / tick

    for line in sys.stdin:
        prof = cProfile.Profile() if prof_dir and line.strip() == "profile" else None
        k0, c0, t0 = reaped(), time.process_time(), time.perf_counter()
        if prof:
            prof.enable()
        code = cli(["run", session, "--only", "render_report", "--force"])
        if prof:
            prof.disable()
            prof.dump_stats(os.path.join(prof_dir, f"parent-{os.getpid()}.prof"))
        t1, c1 = time.perf_counter(), time.process_time()
        time.sleep(0.5)                  # the workers end (_stop joins them) and are reaped
        k1 = reaped()
        rec = json.load(open(os.path.join(session, "out", "run.json")))["stages"]["render_report"]
        print(json.dumps({"exit": code, "stage_s": rec["seconds"], "call_s": t1 - t0, "stage_cpu_s": stage_cpu[0],
                          "cpu_s": (c1 - c0) + (k1 - k0), "worker_cpu_s": k1 - k0, "sections": dict(secs)}),
              flush=True)
""")

HOOK = textwrap.dedent(r"""
    # imported in the fork server: every report worker profiles each section it draws (in the
    # thread that draws it: cProfile sees one thread) and notes its wall and thread CPU
    import cProfile, json, os, time
    import pipeline.qa.report as _r
    _orig = _r._build

    def _build(fn, ctx):
        prof = cProfile.Profile()
        t0, c0 = time.perf_counter(), time.thread_time()
        prof.enable()
        try:
            return _orig(fn, ctx)
        finally:
            prof.disable()
            d = os.environ["REPORT_PROF_DIR"]
            prof.dump_stats(os.path.join(d, f"worker-{os.getpid()}-{fn.__name__}.prof"))
            with open(os.path.join(d, "sections.jsonl"), "a") as fh:
                fh.write(json.dumps({"section": fn.__name__, "pid": os.getpid(), "wall_s": time.perf_counter() - t0,
                                     "thread_cpu_s": time.thread_time() - c0}) + "\n")

    _r._build = _build
""")



def _driver(tree: Path, session: Path, prof_dir: str, hook_dir: str, per_section: bool) -> subprocess.Popen:
    py = tree / ".venv" / "bin" / "python"
    return subprocess.Popen([str(py), "-c", CHILD, str(tree), str(session), prof_dir, hook_dir,
                             "1" if per_section else ""],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=str(tree),
                            stderr=subprocess.DEVNULL)


def _ask(p: subprocess.Popen, what: str = "go") -> dict:
    assert p.stdin is not None and p.stdout is not None
    p.stdin.write(what + "\n")
    p.stdin.flush()
    line = p.stdout.readline()
    if not line:
        raise SystemExit("error: a driver process ended (see its tree's render_report)")
    return json.loads(line)


def _copy(session: Path, name: str) -> Path:
    dst = session.with_name(f"{session.name}.{name}")
    if not dst.exists():
        shutil.copytree(session, dst, symlinks=True)
    return dst


def _top(files: list[Path], n: int = 25, by: int = 3) -> list[str]:
    """The ``n`` functions with the most cumulative (``by=3``) or own (``by=2``) time over ``files``."""
    import pstats

    if not files:
        return []
    st = pstats.Stats(*[str(f) for f in files])
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][by], reverse=True)[:n]
    return [f"{v[3]:7.3f} cum {v[2]:7.3f} own {v[1]:6d}x  {Path(f[0]).name}:{f[1]}({f[2]})" for f, v in rows]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("sessions", nargs="+")
    ap.add_argument("--tree", action="append", required=True, help="name=DIR")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", default="", help="DIR: cProfile stats of one run per tree there")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--sections", action="store_true",
                    help="one thread, no worker process (LUNAPIPE_WORKERS=1): each section's CPU (its thread's)")
    a = ap.parse_args()
    trees = dict(t.split("=", 1) for t in a.tree)
    hook_dir = ""
    if a.profile:
        Path(a.profile).mkdir(parents=True, exist_ok=True)
        hook_dir = str(Path(a.profile).resolve() / "hook")
        Path(hook_dir).mkdir(exist_ok=True)
        (Path(hook_dir) / "_report_prof_hook.py").write_text(HOOK)
    out: dict = {}
    for s in a.sessions:
        session = Path(s).resolve()
        drivers = {}
        for name, tree in trees.items():
            pd = ""
            if a.profile:
                pd = str(Path(a.profile).resolve() / f"{session.name}-{name}")
                Path(pd).mkdir(exist_ok=True)
            drivers[name] = _driver(Path(tree).resolve(), _copy(session, name), pd, hook_dir, a.sections)
        runs: dict[str, list[dict]] = {n: [] for n in trees}
        for p in drivers.values():
            _ask(p)                                  # warm-up: imports, the fork server's
        if a.profile:
            for name, p in drivers.items():
                for f in (Path(a.profile).resolve() / f"{session.name}-{name}").glob("*"):
                    f.unlink()                       # the warm-up's
                runs[name].append(_ask(p, "profile"))
        else:
            for _ in range(a.repeat):
                for name, p in drivers.items():
                    runs[name].append(_ask(p))
        for p in drivers.values():
            assert p.stdin is not None
            p.stdin.close()
            p.wait()
        res = {}
        for name, rr in runs.items():
            res[name] = {k: round(min(r[k] for r in rr), 3) for k in ("stage_s", "call_s", "cpu_s", "worker_cpu_s",
                                                                       "stage_cpu_s")}
            res[name]["stage_cpu_s_each"] = [round(r["stage_cpu_s"], 3) for r in rr]
            res[name]["stage_s_each"] = [round(r["stage_s"], 3) for r in rr]
            res[name]["cpu_s_each"] = [round(r["cpu_s"], 3) for r in rr]
            res[name]["exit"] = max(r["exit"] for r in rr)
            if a.sections:
                res[name]["section_cpu_s"] = {k: min(r["sections"][k] for r in rr) for k in rr[0]["sections"]}
            if a.keep:
                shutil.copy(session.with_name(f"{session.name}.{name}") / "out" / "report.html",
                            session.with_name(f"{session.name}.{name}.html"))
            if a.profile:
                pd = Path(a.profile).resolve() / f"{session.name}-{name}"
                res[name]["parent_top"] = _top(sorted(pd.glob("parent-*.prof")))
                res[name]["workers_top"] = _top(sorted(pd.glob("worker-*.prof")), 45)
                res[name]["workers_own"] = _top(sorted(pd.glob("worker-*.prof")), 30, by=2)
                sl = pd / "sections.jsonl"
                res[name]["sections"] = [json.loads(x) for x in sl.read_text().splitlines()] if sl.exists() else []
        out[session.name] = res
    print(json.dumps(out, indent=1, ensure_ascii=False))


if __name__ == "__main__":
    main()
