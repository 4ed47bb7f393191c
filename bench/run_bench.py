"""``make bench``: every accuracy and speed figure the issues ask for, each beside its goal
and its baseline from the same run; printed and written to BENCHMARKS.md.

Sessions: ``bench`` at seeds 1..N (renders cached), ``hard``, ``bench_small``. Each is run
from scratch in a child process (wall time, peak memory), rerun with nothing changed, and
scored by ``python -m pipeline evaluate``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bench.sessions import WORK, prepare  # noqa: E402

PY = sys.executable


def sh(args: list[str], **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, **kw)


def machine() -> dict:
    cpu = "unknown"
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from pipeline.engine.runner import package_versions
    return {"cores": os.cpu_count(), "cpu": cpu, "python": platform.python_version(), "packages": package_versions()}


def timed_run(session: Path, *extra: str) -> dict:
    """Run the pipeline in a child process; wall time and the child's peak RSS."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    r = sh([PY, "bench/measure.py", "run", str(session), *extra])
    wall = time.perf_counter() - t0
    info = {"exit": r.returncode, "wall_s": wall, "stderr_tail": r.stderr.strip().splitlines()[-3:]}
    try:
        info.update(json.loads(r.stdout.strip().splitlines()[-1]))
    except (ValueError, IndexError):
        info["peak_rss_mb"] = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024
    return info


def _render(job: tuple[str, int | None]) -> tuple[str, float]:
    from simulator import ensure_session
    t0 = time.perf_counter()
    ensure_session(*job)
    name = Path(job[0]).stem if job[0].endswith(".yaml") else job[0]
    return f"{name}-s{job[1]}" if job[1] is not None else name, time.perf_counter() - t0


def prerender(jobs: list[tuple[str, int | None]], workers: int) -> dict[str, float]:
    """Render (or find cached) every session first, ``workers`` renders at a time.

    The renderer's shading is partly GIL-bound (about 1.3 of 2 cores busy), so two
    renders side by side finish sooner; the pipeline runs are timed afterwards, alone.
    Returns the seconds each render took (0 when cached), by label.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding open3d's threads
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as ex:
        return dict(ex.map(_render, jobs))


def session_figures(session: Path) -> dict:
    first = timed_run(session)
    rerun = timed_run(session)
    r = sh([PY, "-m", "pipeline", "evaluate", str(session)])
    ev = json.loads((session / "out" / "evaluation.json").read_text()) if r.returncode == 0 else {}
    rj = json.loads((session / "out" / "run.json").read_text())
    stages = {n: {"seconds": s.get("seconds"), "peak_rss_mb_so_far": s.get("peak_rss_mb_so_far")}
              for n, s in rj["stages"].items()}
    report = session / "out" / "report.html"
    centroid = script_json("bench/centroid_baseline.py", str(session)) if r.returncode == 0 else {}
    return {"first": first, "rerun": rerun, "evaluation": ev, "stages": stages, "centroid": centroid,
            "report_mb": report.stat().st_size / 2 ** 20 if report.exists() else None}


def batch_throughput(n_sessions: int) -> dict:
    src = prepare("bench_small", None)
    out = {}
    for workers in (1, 2):
        root = WORK / f"batch_w{workers}"
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True)
        for k in range(n_sessions):
            shutil.copytree(src, root / f"s{k}", ignore=shutil.ignore_patterns("out"))
        t0 = time.perf_counter()
        r = sh([PY, "-m", "pipeline", "batch", str(root), "--workers", str(workers), "--html",
                str(root / "summary.html")])
        wall = time.perf_counter() - t0
        out[workers] = {"exit": r.returncode, "wall_s": wall, "sessions_per_min": 60 * n_sessions / wall}
    return out


def script_json(path: str, *args: str) -> dict:
    if not (ROOT / path).exists():
        return {"missing": path}
    r = sh([PY, path, *args])
    return parse_json_output(r.stdout) or {"error": (r.stderr.strip().splitlines() or ["no output"])[-1]}


def parse_json_output(text: str) -> dict | None:
    """The JSON a benchmark script printed last: one line, or an indented block."""
    lines = text.strip().splitlines()
    for k in range(len(lines) - 1, -1, -1):
        if lines[k].startswith("{"):
            try:
                return json.loads("\n".join(lines[k:]))
            except ValueError:
                continue
    return None


# --------------------------------------------------------------------------- the page


def g(d: dict, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def fmt(v, nd=3) -> str:
    if v is None:
        return "missing"
    if isinstance(v, float):
        return f"{v:.{nd}g}" if abs(v) < 1e-3 or abs(v) >= 1e4 else f"{v:.{nd}f}"
    return str(v)


def render(fig: dict, cmd: str) -> str:
    m = fig["machine"]
    L = ["# Benchmarks", "", f"Produced by `{cmd}` on {fig['date']}: {m['cores']} cores, {m['cpu']}, "
         f"Python {m['python']}.", "",
         "Packages: " + ", ".join(f"{k} {v}" for k, v in m["packages"].items()), ""]
    sec = fig.get("sections_s", {})
    if sec:
        L += ["## This run", "", "| section | wall (s) |", "|---|---|"]
        L += [f"| {k} | {v:.0f} |" for k, v in sec.items()]
        L += ["", "Renders (s, 0 = cached): " + ", ".join(f"{k} {v:.0f}" for k, v in fig.get("render_s", {}).items()),
              ""]
    sessions = fig["sessions"]
    names = list(sessions)
    L += ["## Detection and orientation (evaluate against simulator truth)", "",
          "| figure | goal | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    rows = [
        ("dot centre error median (px)", "≤ 0.03", ("marks", "dot_err_px.median")),
        ("dot centre error p99 (px)", "≤ 0.10", ("marks", "dot_err_px.p99")),
        ("arm mark error median (px)", "", ("marks", "mark_err_px.median")),
        ("focal error left (px)", "≤ 0.2", ("orientation", "left.focal_err_px")),
        ("focal error right (px)", "≤ 0.2", ("orientation", "right.focal_err_px")),
        ("  cv2.stereoCalibrate, left (px)", "baseline", ("orientation", "opencv.left.focal_err_px")),
        ("  cv2.stereoCalibrate, right (px)", "baseline", ("orientation", "opencv.right.focal_err_px")),
        ("principal point error left (px)", "≤ 0.3", ("orientation", "left.pp_err_px")),
        ("principal point error right (px)", "≤ 0.3", ("orientation", "right.pp_err_px")),
        ("  cv2.stereoCalibrate, left (px)", "baseline", ("orientation", "opencv.left.pp_err_px")),
        ("  cv2.stereoCalibrate, right (px)", "baseline", ("orientation", "opencv.right.pp_err_px")),
        ("baseline error (mm)", "≤ 0.03", ("orientation", "baseline_err_mm")),
        ("  cv2.stereoCalibrate (mm)", "baseline", ("orientation", "opencv.baseline_err_mm")),
        ("relative rotation error (deg)", "≤ 0.005", ("orientation", "rel_rotation_err_deg")),
        ("  cv2.stereoCalibrate (deg)", "baseline", ("orientation", "opencv.rel_rotation_err_deg")),
        ("camera pose error in OSK (mm)", "≤ 0.2", ("orientation", "pose_err_mm")),
        ("normalized error RMS (orientation)", "[0.5, 2]", ("orientation", "normalized_rms")),
        ("normalized error max (orientation)", "≤ 4.5", ("orientation", "normalized_max")),
    ]
    for label, goal, path in rows:
        L.append(f"| {label} | {goal} | " + " | ".join(fmt(g(sessions[n], "evaluation", *path)) for n in names) + " |")
    L += ["", "### Beside cv2.stereoCalibrate, in the same run (`python bench/centroid_baseline.py SESSION`)", "",
          "Each cell: ours / cv2.stereoCalibrate on our dot centres / cv2.stereoCalibrate on plain "
          "grey-centroid centres (the issue's baseline; no bias correction).", "",
          "| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    trio = ("ours", "opencv_ours", "opencv_centroid")
    for label, key in [("focal error left (px)", "left.focal_err_px"), ("focal error right (px)", "right.focal_err_px"),
                       ("principal point error left (px)", "left.pp_err_px"),
                       ("principal point error right (px)", "right.pp_err_px"),
                       ("baseline error (mm)", "baseline_err_mm"), ("relative rotation error (deg)",
                                                                    "rel_rotation_err_deg"),
                       ("camera pose error (mm)", "pose_err_mm")]:
        L.append(f"| {label} | " + " | ".join(" / ".join(fmt(g(sessions[n], "centroid", f"{w}.{key}"),
                                                             4 if "deg" in key else 3)
                                                          for w in trio) for n in names) + " |")
    L.append("| dot centre error median / p99 (px), ours vs grey centroid | " + " | ".join(
        f"{fmt(g(sessions[n], 'centroid', 'ours.dot_err_px.median'))} / "
        f"{fmt(g(sessions[n], 'centroid', 'ours.dot_err_px.p99'))}"
        f" vs {fmt(g(sessions[n], 'centroid', 'centroid.dot_err_px.median'))} / "
        f"{fmt(g(sessions[n], 'centroid', 'centroid.dot_err_px.p99'))}" for n in names) + " |")
    L += ["", "## Registration, targets, commands, LAZMA", "",
          "| figure | goal (paper) | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    rows = [
        ("registration RMS over the working area (mm)", "", ("registration", "rms_mm")),
        ("target 3D error RMS (mm)", "≤ 3 (15)", ("targets", "err_mm.rms")),
        ("target 3D error max (mm)", "≤ 5 (15)", ("targets", "err_mm.max")),
        ("  unrefined picks, RMS (mm)", "baseline", ("targets", "raw_err_mm.rms")),
        ("command miss max, true kinematics (mm)", "≤ 5 (15)", ("targets", "command_miss_mm.max")),
        ("target normalized error RMS (picks and DEM picks)", "[0.5, 2]", ("targets", "normalized_rms")),
        ("  picks only / DEM picks only", "", ("targets", "normalized_rms.picks"), ("targets", "normalized_rms.dem")),
        ("target normalized error max", "≤ 4.5", ("targets", "normalized_max")),
        ("LAZMA miss, true kinematics (mm)", "≤ 0.5 at 2048², ≤ 1 at 1024² (4)", ("lazma", "miss_mm")),
        ("  SIFT method on the same images (mm)", "baseline", ("lazma", "miss_mm_sift")),
        ("LAZMA normalized error (miss/σ)", "RMS [0.5, 2], ≤ 4.5", ("lazma", "normalized")),
    ]
    for label, goal, *paths in rows:
        L.append(f"| {label} | {goal} | " + " | ".join(
            " / ".join(fmt(g(sessions[n], "evaluation", *path)) for path in paths) for n in names) + " |")
    L += ["", "## DEM", "", "| figure | goal | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for label, goal, path in [("DEM RMSE (mm)", "≤ 2", ("dem", "rmse_mm")),
                              ("DEM completeness", "≥ 0.95", ("dem", "completeness")),
                              ("DEM abs error p99 (mm)", "", ("dem", "abs_err_mm.p99"))]:
        L.append(f"| {label} | {goal} | " + " | ".join(fmt(g(sessions[n], "evaluation", *path)) for n in names) + " |")
    d = fig.get("dense", {})
    L += ["", "### Dense matcher: Middlebury 2014 Motorcycle (scikit-image) and 2048² speed", "",
          "```json", json.dumps(d, indent=1), "```"]
    L += ["", "## Speed and memory", "", "| figure | goal | " + " | ".join(names) + " |",
          "|---|---|" + "---|" * len(names)]
    L.append("| whole session, first run (s) | ≤ 90 (bench) | " + " | ".join(fmt(g(sessions[n], "first", "wall_s"),
                                                                                 1) for n in names) + " |")
    L.append("| rerun, nothing changed (s) | ≤ 2 | " + " | ".join(fmt(g(sessions[n], "rerun", "wall_s"),
                                                                      2) for n in names) + " |")
    L.append("| peak memory (MB) | ≤ 4096 | " + " | ".join(fmt(g(sessions[n], "first", "peak_rss_mb"),
                                                               0) for n in names) + " |")
    L.append("| report size (MB) | < 15 | " + " | ".join(fmt(sessions[n].get("report_mb")) for n in names) + " |")
    stage_names = list(next(iter(sessions.values()))["stages"]) if sessions else []
    for st in stage_names:
        L.append(f"| stage {st} (s) | | " + " | ".join(fmt(g(sessions[n], "stages", st, "seconds"),
                                                           1) for n in names) + " |")
    prof = fig.get("profile", {})
    if prof.get("stages"):
        L += ["", f"### Where the time goes ({prof['session']}: each stage rerun alone under cProfile, "
                  "`python bench/profile_session.py SESSION`)", "",
              "cProfile slows Python-heavy code, so the walls here exceed the table above; the shares "
              "say where a stage's time goes.", "",
              "| stage | wall (s) | library functions, with what they call (share of the stage) | "
              "functions with the most own time (share) |", "|---|---|---|---|"]
        for st, v in prof["stages"].items():
            inc = "; ".join(f"`{t['function']}` {100 * t['share']:.0f} %" for t in v.get("inclusive", [])[:4])
            top = "; ".join(f"`{t['function']}` {100 * t['share']:.0f} %" for t in v.get("top", [])[:4])
            L.append(f"| {st} | {fmt(v.get('wall_s'), 1)} | {inc} | {top} |")
    b = fig.get("batch", {})
    L += ["", "## Batch throughput (bench_small)", "", "| workers | sessions/min | wall (s) |", "|---|---|---|"]
    for w, v in b.items():
        L.append(f"| {w} | {fmt(v.get('sessions_per_min'))} | {fmt(v.get('wall_s'), 1)} |")
    rb = {k: v for k, v in fig.get("robustness", {}).items() if isinstance(v, dict)}
    if rb:
        cols = list(rb)
        L += ["", "## Robustness: sessions unlike bench_small (`python bench/robustness.py`)", "",
              "See the script's docstring for the variants (blur; 16-bit, dim and noisy; wide-angle lenses, "
              "other dot and marker sizes, low sun; another ArUco dictionary).", "",
              "| figure | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols),
              "| exit code | " + " | ".join(str(rb[c].get("exit")) for c in cols) + " |",
              "| warnings | " + " | ".join(str(rb[c].get("warnings")) for c in cols) + " |"]
        keys = list(dict.fromkeys(k for c in cols for k in rb[c].get("figures", {})))
        for k in keys:
            L.append(f"| {k} | " + " | ".join(fmt(rb[c].get("figures", {}).get(k)) for c in cols) + " |")
        for c in cols:
            if rb[c].get("error"):
                L.append(f"\n{c}: `{rb[c]['error']}`")
    L += render_history(fig.get("history", {}))
    mc = fig.get("montecarlo", {})
    L += ["", f"## Monte Carlo check of the propagated covariance ({fig.get('montecarlo_runs')} reruns, bench_small)",
          "", "```json", json.dumps(mc, indent=1), "```", ""]
    return "\n".join(L)


def render_history(h: dict) -> list[str]:
    """The session-history section (bench/history_bench.py)."""
    if not h:
        return []
    if "false_alarms" not in h:
        return ["", "## Session history change tests", "", f"`{json.dumps(h)}`"]
    lv = h.get("level")
    L = ["", f"## Session history change tests (`python bench/history_bench.py`, {h.get('n')} Monte Carlo reruns "
         f"of orient + register_arm on hist_a, level {lv})", "",
         f"False alarms over every pair of reruns (goal: within ×2 of the level, [{lv / 2:g}, {2 * lv:g}]), ± "
         "the jackknife standard error over the reruns; √mean(χ²/dof) is the variance-inflation factor that "
         "would make the test exact. Detection sizes on 600 of the pairs.", "",
         "| group | dof | pairs | false-alarm rate | at level 0.05 | √mean(χ²/dof) | within ×2 |",
         "|---|---|---|---|---|---|---|"]
    for grp, v in h["false_alarms"].items():
        L.append(f"| {grp} | {v['dof']} | {v['pairs']} | {fmt(v['rate'])} ± {fmt(v.get('rate_se'))} | "
                 f"{fmt(v['rate_at_0.05'])} ± {fmt(v.get('rate_at_0.05_se'))} | "
                 f"{fmt(v['inflation'])} | {'yes' if v['within_x2'] else 'NO'} |")
    db = h.get("dem_bias_false_alarms")
    if db:
        L.append(f"| dem_bias (Welch t; {db['pairs']} pairs of bootstrap resamples of hist_a's {db['points']} "
                 f"dense − manual differences) | 1 | {db['pairs']} | {fmt(db['rate'])} ± {fmt(db['rate_se'])} | | | "
                 f"{'yes' if db['within_x2'] else 'NO'} |")
    L += ["", "Smallest change flagged in its group in 95 % of the pairs:", "",
          "| change | group | smallest detected (95 %) |", "|---|---|---|"]
    for kind, v in h["detection"].items():
        L.append(f"| {kind} | {v['group']} | {fmt(v['smallest_detected_95'])} {v['unit']} |")
    L.append("| dem_bias (normal power, σ of hist_a) | dem_bias | "
             f"{fmt(h.get('dem_bias_smallest_detected_95_mm'))} mm |")
    ser = h.get("series")
    if ser:
        L += ["", f"Rendered series (bench/history_series.py), consecutive pairs; all as expected: "
              f"{'yes' if ser['all_ok'] else 'NO'}", "", "| pair | true change | flagged | GZU placement change, "
              "old calibration (mm, 3 points) |", "|---|---|---|---|"]
        for r in ser["pairs"]:
            L.append(f"| {r['a']} → {r['b']} | {', '.join(r['expected']) or 'none'} | "
                     f"{', '.join(r['flagged']) or 'none'} | {r['placement_all_mm'] or '—'} |")
    return L


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bench-seeds", type=int, default=3, help="how many bench sessions (seeds 1..N)")
    ap.add_argument("--no-hard", action="store_true")
    ap.add_argument("--batch-sessions", type=int, default=4)
    ap.add_argument("--mc-runs", type=int, default=100, help="Monte Carlo reruns of the adjustment chain")
    ap.add_argument("--history-runs", type=int, default=200, help="Monte Carlo reruns of the history bench")
    ap.add_argument("--render-workers", type=int, default=2, help="sessions rendered side by side")
    ap.add_argument("--robustness", action="store_true",
                    help="also run bench/robustness.py (sessions unlike bench_small; about 4 min more)")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    a = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    fig: dict = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "sessions": {}}
    plan = [("bench", k) for k in range(1, a.bench_seeds + 1)] + ([] if a.no_hard else [("hard", None)])
    t_all = time.perf_counter()
    sections: dict[str, float] = {}

    def section(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        sections[name] = time.perf_counter() - t0
        print(f"bench: {name}: {sections[name]:.1f} s", flush=True)
        return out

    from bench.robustness import VARIANTS
    extra = [(scene, None) for scene, _ in VARIANTS.values() if scene.endswith(".yaml")] if a.robustness else []
    fig["render_s"] = section("render", lambda: prerender(plan + [("bench_small", None)] + extra, a.render_workers))
    for name, seed in plan:
        label = f"{name}-s{seed}" if seed is not None else name
        fig["sessions"][label] = section(label, lambda n=name, s=seed: session_figures(prepare(n, s)))
        print(f"bench: {label}: {json.dumps(fig['sessions'][label]['first'])}", flush=True)
    if plan:
        first = f"{plan[0][0]}-s{plan[0][1]}" if plan[0][1] is not None else plan[0][0]
        fig["profile"] = section("profile", lambda: script_json("bench/profile_session.py", str(WORK / first)))
    fig["dense"] = section("dense", lambda: script_json("bench/dense_bench.py"))
    fig["montecarlo"] = section("montecarlo", lambda: script_json("bench/montecarlo.py", "bench_small", "--n",
                                                                   str(a.mc_runs)))
    fig["montecarlo_runs"] = a.mc_runs
    fig["history"] = section("history", lambda: script_json("bench/history_bench.py", "--n", str(a.history_runs)))
    fig["batch"] = section("batch", lambda: batch_throughput(a.batch_sessions))
    if a.robustness:
        fig["robustness"] = section("robustness", lambda: script_json("bench/robustness.py"))
    sections["total"] = time.perf_counter() - t_all
    fig["sections_s"] = sections
    cmd = "make bench" if len(sys.argv) == 1 else "python bench/run_bench.py " + " ".join(sys.argv[1:])
    text = render(fig, cmd)
    Path(a.out).write_text(text)
    (WORK / "figures.json").write_text(json.dumps(fig, indent=1, default=str))
    print(text)


if __name__ == "__main__":
    main()
