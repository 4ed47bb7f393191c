"""Adversarial sweep: broken copies of a rendered session, the way another renderer or a
careless operator would make them, through ``python -m pipeline validate`` and ``run``.

``python bench/bad_inputs.py [--cases REGEX] [--groups G1,G2,...] [--table FILE] [--json FILE]``

Takes ``bench_small`` (``simulator.ensure_session``; set ``STEREO_CACHE`` for the shared render
cache), runs the pipeline on one copy of it once (``.cache/bad_inputs/_good``), then for every
case makes a fresh copy (without ``truth/``) with that good ``out/`` in it, breaks one thing and
runs ``validate`` and ``run`` on it in subprocesses. Per case it records:

* the exit codes and the last stderr line of both commands, and whether a traceback appeared;
* whether the last line is ``error: <where>: <what>`` naming the expected file or field;
* whether ``out/`` kept the earlier outputs: every file of the good run is still there and
  unchanged, except the outputs of the stages that ran successfully in this run (and
  ``run.json``, ``metrics.json``, ``report.html``, which every run rewrites);
* whether a partial file was left: staging or temporary files, an unapplied commit journal,
  empty files, JSON that does not parse, PNGs that do not end whole;
* whether anything outside ``out/`` was written;
* for a case whose input the design sets aside (exit 0 with a warning naming it): the run scored
  against the session's truth (``evaluate``, truth copied in last), every target within the
  manifest's ``target_error_mm``, the LAZMA offset within ``lazma_error_mm``, and no command
  beyond its own stated 3σ.

The contract (SESSION_FORMAT.md, "Command line and exit codes"): exit 2 with one line
``error: <file or field>: <what is wrong>`` and no traceback for an invalid session or a
stage that cannot succeed; exit 1 only for a bug. Each case says what it expects (``ok``:
valid but unusual input that must succeed; ``refuse``: exit 2; ``either``: exit 0 or 2, e.g.
an image the detector may or may not cope with) and whether ``validate`` should already
refuse it (``upfront``). A case's verdict lists every way it missed; an empty list is a pass.

Prints a markdown table (case → expected → validate and run exit codes → message → problems)
and writes the JSON of every case (``--json``, default ``.cache/bad_inputs/results.json``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bad_input_breakers import Case  # noqa: E402
from bad_input_cases import cases  # noqa: E402

from pipeline.common.images import _png_is_complete  # noqa: E402  (the reader's own check of a whole PNG)

WORK = ROOT / ".cache" / "bad_inputs"
PY = sys.executable
ALWAYS_REWRITTEN = {"run.json", "metrics.json", "report.html", "metrics/render_report.json", ".lock"}
"""Files every run rewrites (the report is written after a failure too, by the contract)."""
ERROR_LINE = re.compile(r"^error: (?P<where>.+?): (?P<what>.+)$")


# --------------------------------------------------------------------------- running


def _tree(root: Path, skip_out: str | None = None) -> dict[str, str]:
    """Relative path → sha256 of every file under root (symlinks: 'link:<target>')."""
    out: dict[str, str] = {}
    if not root.is_dir():
        return out
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if skip_out and (rel == skip_out or rel.startswith(skip_out + "/")):
            continue
        if p.is_symlink():
            out[rel] = f"link:{os.readlink(p)}"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _stage_outputs() -> dict[str, list[str]]:
    """Stage → the out/ paths (files, or folders ending in /) it writes, plus its metrics file."""
    from pipeline.engine.config import load_pipeline
    pipe = load_pipeline()
    return {n: [pipe.artifacts[a] for a in s.outputs] + [f"metrics/{n}.json"] for n, s in pipe.stages.items()}


def _owner(rel: str, outputs: dict[str, list[str]]) -> str | None:
    for stage, paths in outputs.items():
        for p in paths:
            if rel == p or (p.endswith("/") and rel.startswith(p)):
                return stage
    return None


def _partial(out: Path) -> list[str]:
    """Files in out/ a finished run must not leave: staging, temporary, journal, empty, unparsable."""
    bad = []
    if not out.is_dir():
        return bad
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if rel.startswith((".staging", ".trash")) or ".tmp" in p.name or rel == ".journal.json":
            bad.append(rel)
            continue
        if not p.is_file() or rel == ".lock":
            continue
        data = p.read_bytes()
        if not data:
            bad.append(f"{rel} (empty)")
        elif p.suffix == ".json":
            try:
                json.loads(data)
            except ValueError:
                bad.append(f"{rel} (bad JSON)")
        elif p.suffix == ".png" and not _png_is_complete(data):
            bad.append(f"{rel} (incomplete PNG)")
    return bad


def _run(args: list[str], timeout: float = 3600) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        r = subprocess.run([PY, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        code, err = r.returncode, r.stderr
    except subprocess.TimeoutExpired as exc:
        code, err = -9, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    return {"code": code, "last": lines[-1] if lines else "", "traceback": "Traceback" in err,
            "seconds": round(time.perf_counter() - t0, 1),
            "warnings": [ln.strip() for ln in lines if "warning:" in ln][:40]}


def good_run(base: Path) -> Path:
    """A copy of the session run once (engine-cached between sweeps): the earlier outputs."""
    good = WORK / "_good"
    if good.exists() and (good / "session.yaml").read_bytes() != (base / "session.yaml").read_bytes():
        shutil.rmtree(good)
    if not good.exists():
        shutil.copytree(base, good, ignore=shutil.ignore_patterns("out", "truth"))
    r = _run(["run", str(good)])
    if r["code"] != 0:
        raise SystemExit(f"the good run failed: {r}")
    return good


def run_case(case: Case, base: Path, good: Path, outputs: dict[str, list[str]]) -> dict[str, Any]:
    root = WORK / "cases" / re.sub(r"[^A-Za-z0-9_.-]+", "_", case.name).strip("_")
    if root.is_dir() and not root.is_symlink():
        shutil.rmtree(root)
    elif root.exists() or root.is_symlink():
        root.unlink()
    shutil.copytree(base, root, ignore=shutil.ignore_patterns("out", "truth"))
    shutil.copytree(good / "out", root / "out", ignore=shutil.ignore_patterns(".lock"))
    case.breaker(root)
    before_out = _tree(root / "out")            # what the run starts from (a broken out/ file included)
    out_dir = root / case.out
    before_sel = _tree(out_dir) if case.out != "out" else None
    inputs_before = _tree(root, skip_out="out") if root.is_dir() else {}
    args = [a.replace("{root}", str(root)) for a in case.args]
    v = _run(["validate", str(root)])
    r = _run(["run", str(root), *args])
    res: dict[str, Any] = {"name": case.name, "group": case.group, "expect": case.expect, "where": case.where,
                           "upfront": case.upfront, "validate": v, "run": r}
    problems: list[str] = []
    for label, x in (("validate", v), ("run", r)):
        if x["code"] == 1:
            problems.append(f"{label} exit 1")
        if x["code"] == -9:
            problems.append(f"{label} timed out")
        if x["traceback"]:
            problems.append(f"{label} traceback")
        if x["code"] == 2:
            m = ERROR_LINE.match(x["last"])
            if not m:
                problems.append(f"{label}: last line not 'error: <where>: <what>'")
            elif case.where and not (x["last"].startswith(f"error: {case.where}") or
                                     case.where in m.group("where").split(", ") or   # one of the files named
                                     f", {case.where}: " in x["last"]):   # a manifest field among them
                problems.append(f"{label}: names {m.group('where')!r}, not {case.where!r}")
    if case.expect == "ok" and r["code"] != 0:
        problems.append(f"run exit {r['code']}, expected 0")
    if case.expect == "refuse" and r["code"] != 2:
        problems.append(f"run exit {r['code']}, expected 2")
    if case.expect == "either" and r["code"] not in (0, 2):
        problems.append(f"run exit {r['code']}")
    if case.warns and r["code"] == 0 and not any(case.warns in w for w in r["warnings"]):
        problems.append(f"exit 0 without a warning naming {case.warns}")
    if case.upfront and case.expect == "refuse" and v["code"] != 2:
        problems.append(f"validate exit {v['code']}: not refused up front")
    if case.expect == "ok" and v["code"] != 0:
        problems.append(f"validate exit {v['code']}, expected 0")
    # out/: earlier outputs kept, nothing partial
    ran: set[str] = set()
    rj = root / "out" / "run.json"
    try:
        if rj.is_file() and _tree(root / "out").get("run.json") != before_out.get("run.json"):
            last = json.loads(rj.read_text()).get("last_run", {})
            ran = {n for n, rec in last.items() if rec.get("status") == "ran"}
    except (OSError, ValueError, AttributeError):
        pass
    after_out = _tree(root / "out") if (root / "out").is_dir() else {}
    if (root / "out").is_dir():
        leftovers = (".staging/", ".trash/", ".journal.json")
        kept = [f for f in before_out if f not in ALWAYS_REWRITTEN and not f.startswith(leftovers)
                and ".tmp" not in f and _owner(f, outputs) not in ran]
        lost = [f for f in kept if f not in after_out]
        changed = [f for f in kept if f in after_out and after_out[f] != before_out[f]]
        if lost:
            problems.append(f"lost {len(lost)} earlier outputs ({', '.join(lost[:3])})")
        if changed:
            problems.append(f"changed {len(changed)} earlier outputs of stages that did not run "
                            f"({', '.join(changed[:3])})")
        for stage in ran:
            for p in outputs.get(stage, []):
                if not (p.endswith("/") or (root / "out" / p).exists()):
                    problems.append(f"stage {stage} ran but {p} is missing")
        partial = _partial(root / "out")
        if partial:
            problems.append(f"partial files: {', '.join(partial[:3])}")
    if before_sel is not None and case.out != ".":
        made = sorted(set(_tree(out_dir)) - set(before_sel))
        if made and r["code"] != 0:
            problems.append(f"wrote {len(made)} files into {case.out}")
    if root.is_dir():
        inputs_after = _tree(root, skip_out="out")
        if case.out not in ("out", "."):
            inputs_after = {k: v for k, v in inputs_after.items() if not k.startswith(case.out + "/")}
            inputs_before = {k: v for k, v in inputs_before.items() if not k.startswith(case.out + "/")}
        touched = sorted(k for k in set(inputs_before) | set(inputs_after)
                         if inputs_before.get(k) != inputs_after.get(k))
        if touched and case.out != ".":
            problems.append(f"wrote outside out/: {', '.join(touched[:3])}")
    res["ran"] = sorted(ran)
    res["problems"] = problems
    try:                    # what the run said about itself (for exit 0 on odd input: warnings, verdicts)
        mj = json.loads((root / case.out / "metrics.json").read_text()) if r["code"] == 0 else {}
        res["verdicts"] = {k: v for k, v in mj.items() if k.startswith("verdict.")}
        res["warnings"] = mj.get("warnings.count")
    except (OSError, ValueError, AttributeError):
        pass
    if case.warns and r["code"] == 0 and root.is_dir():
        res["accuracy"] = accuracy(root, base, case.out)
        problems += res["accuracy"].pop("problems")
    if root.is_dir() and not root.is_symlink():
        shutil.rmtree(root)
    elif root.exists():
        root.unlink()
    return res


def accuracy(root: Path, base: Path, out: str = "out") -> dict[str, Any]:
    """For an input set aside (exit 0 with a warning): the run scored against the base session's
    truth (copied in after every other check), and its figures against their goals: every target
    within ``requirements.target_error_mm``, the LAZMA offset within ``lazma_error_mm``
    (session.yaml), and no command beyond its own stated 3σ (issue 20)."""
    import yaml
    shutil.copytree(base / "truth", root / "truth", dirs_exist_ok=True)
    e = _run(["evaluate", str(root)])
    acc: dict[str, Any] = {"evaluate": e["code"], "problems": []}
    if e["code"] != 0:
        acc["problems"].append(f"evaluate exit {e['code']}: {e['last'][:80]}")
        return acc
    req = (yaml.safe_load((root / "session.yaml").read_text()) or {}).get("requirements", {})
    ev = json.loads((root / out / "evaluation.json").read_text())
    tg = ev.get("targets") or {}
    acc["target_err_max_mm"] = tg.get("err_mm.max")
    acc["lazma_miss_mm"] = (ev.get("lazma") or {}).get("miss_mm")
    try:
        est = json.loads((root / out / "targets.json").read_text()).get("targets", {})
        ratios = [r["command_miss_mm"] / est[t]["placement_radius_3sigma_mm"]
                  for t, r in (tg.get("per_target") or {}).items()
                  if r.get("command_miss_mm") is not None and (est.get(t) or {}).get("placement_radius_3sigma_mm")]
        acc["command_miss_over_3sigma_max"] = max(ratios) if ratios else None
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
        acc["command_miss_over_3sigma_max"] = None
    for key, goal, what in (("target_err_max_mm", req.get("target_error_mm"), "target error"),
                            ("lazma_miss_mm", req.get("lazma_error_mm"), "LAZMA miss"),
                            ("command_miss_over_3sigma_max", 1.0, "command miss / stated 3σ")):
        v = acc.get(key)
        if v is not None and goal is not None and v > goal:
            acc["problems"].append(f"{what} {v:.2f} beyond its goal {goal:g}")
    return acc


def table(results: list[dict[str, Any]]) -> str:
    """Markdown: case, group, expected, validate and run exits, run's last line (for an input set
    aside: the run's last warning), problems (or ok; for an input set aside, its scored figures),
    run seconds."""
    def cell(s: str) -> str:
        s = s.replace("|", "\\|")
        return s if len(s) <= 150 else s[:147] + "..."

    def acc(r: dict[str, Any]) -> str:
        a = r.get("accuracy")
        if not a:
            return ""
        f = lambda k, fmt: "–" if a.get(k) is None else format(a[k], fmt)  # noqa: E731
        return (f" (target max {f('target_err_max_mm', '.2f')} mm, LAZMA {f('lazma_miss_mm', '.2f')} mm, "
                f"command miss / 3σ max {f('command_miss_over_3sigma_max', '.2f')})")
    rows = ["| case | group | expect | validate | run | run's last stderr line (cut) | result | run s |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        tb = " (traceback)" if r["run"]["traceback"] or r["validate"]["traceback"] else ""
        last = r["run"]["last"]
        if r.get("accuracy") and r["run"].get("warnings"):     # an input set aside: the warning naming it
            last = r["run"]["warnings"][-1]
        rows.append(f"| {cell(r['name'])} | {r['group']} | {r['expect']} | {r['validate']['code']} | "
                    f"{r['run']['code']}{tb} | `{cell(last)}` | "
                    f"{cell('; '.join(r['problems'])) or 'ok'}{acc(r)} | {r['run']['seconds']} |")
    n_bad = sum(1 for r in results if r["problems"])
    rows.append("")
    rows.append(f"{len(results)} cases, {len(results) - n_bad} as expected, {n_bad} not.")
    return "\n".join(rows)


def compare(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> str:
    """Markdown: the cases whose exit codes, last line or problems differ between two sweeps."""
    def cell(s: str) -> str:
        s = s.replace("|", "\\|")
        return s if len(s) <= 110 else s[:107] + "..."
    before = {r["name"]: r for r in old}
    rows = ["| case | before: validate, run | before: run's last line; problems | after: validate, run | "
            "after: run's last line; problems |", "| --- | --- | --- | --- | --- |"]
    for r in new:
        b = before.get(r["name"])
        if b is None:
            rows.append(f"| {cell(r['name'])} | (new case) | | {r['validate']['code']}, {r['run']['code']} | "
                        f"`{cell(r['run']['last'])}`; {cell('; '.join(r['problems'])) or 'ok'} |")
            continue
        same = (b["validate"]["code"], b["run"]["code"], b["run"]["last"][:100], b["problems"]) == (
            r["validate"]["code"], r["run"]["code"], r["run"]["last"][:100], r["problems"])
        if not same:
            rows.append(f"| {cell(r['name'])} | {b['validate']['code']}, {b['run']['code']} | "
                        f"`{cell(b['run']['last'])}`; {cell('; '.join(b['problems'])) or 'ok'} | "
                        f"{r['validate']['code']}, {r['run']['code']} | `{cell(r['run']['last'])}`; "
                        f"{cell('; '.join(r['problems'])) or 'ok'} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", help="only the cases whose name matches this regular expression")
    ap.add_argument("--groups", help="only these groups (comma-separated: manifest, image, picks, folder, stage, "
                                     "mislabeled), run in this order")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--table", type=Path, help="also write the markdown table here")
    ap.add_argument("--json", type=Path, default=WORK / "results.json")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"),
                    help="print the cases that differ between two --json files, and exit")
    a = ap.parse_args(argv)
    if a.compare:
        print(compare(*(json.loads(p.read_text()) for p in a.compare)))
        return 0
    all_cases = cases()
    names = [c.name for c in all_cases]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise SystemExit(f"duplicate case names: {sorted(dup)}")
    sel = [c for c in all_cases if not a.cases or re.search(a.cases, c.name)]
    if a.groups:
        order = [g.strip() for g in a.groups.split(",") if g.strip()]
        sel = [c for g in order for c in sel if c.group == g]
    if a.list:
        for c in sel:
            print(f"{c.group:9s} {c.expect:7s} {c.name}")
        return 0
    from simulator import ensure_session
    base = Path(ensure_session("bench_small"))
    os.environ["BAD_INPUTS_BASE"] = str(base)
    WORK.mkdir(parents=True, exist_ok=True)
    good = good_run(base)
    outputs = _stage_outputs()
    results = []
    for k, c in enumerate(sel, 1):
        try:
            res = run_case(c, base, good, outputs)
        except Exception as exc:  # a breaker of this script that failed: say so, go on
            res = {"name": c.name, "group": c.group, "expect": c.expect, "where": c.where, "upfront": c.upfront,
                   "validate": {"code": None, "last": "", "traceback": False, "seconds": 0},
                   "run": {"code": None, "last": "", "traceback": False, "seconds": 0},
                   "problems": [f"sweep error: {exc!r}"]}
        results.append(res)
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=1))
        flag = "ok" if not res["problems"] else "; ".join(res["problems"])
        print(f"[{k}/{len(sel)}] {c.name}: validate {res['validate']['code']}, run {res['run']['code']} "
              f"({res['run']['seconds']} s): {res['run']['last'][:120]} -> {flag}", file=sys.stderr, flush=True)
    md = table(results)
    if a.table:
        a.table.write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
