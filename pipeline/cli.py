"""Command line: ``python -m pipeline {run,validate,evaluate,summary,history,batch} ...``.

Exit codes (SESSION_FORMAT.md): 0 done; 2 the session is invalid or a stage cannot succeed
(stderr ends with ``error: <file or field>: <what is wrong>``); 3 a failed QA verdict with
``--strict``; 1 a bug.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pipeline.common.errors import SessionError


def _setup_logging(verbose: bool) -> None:
    root = logging.getLogger()
    if not any(getattr(h, "_pipeline", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        h._pipeline = True  # type: ignore[attr-defined]
        root.addHandler(h)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    for noisy in ("matplotlib", "PIL", "distributed", "asyncio", "bokeh", "tornado"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the declared stages on one session")
    r.add_argument("session")
    r.add_argument("--out", help="output folder (default SESSION/out)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--until", metavar="STAGE", help="run up to and including STAGE")
    g.add_argument("--only", metavar="STAGE", help="run STAGE alone (its inputs must exist)")
    r.add_argument("--force", action="store_true", help="run even if unchanged")
    r.add_argument("--strict", action="store_true", help="exit 3 when a QA verdict fails")
    r.add_argument("--preset", help="parameter preset configs/presets/NAME.yaml")
    r.add_argument("--config", help="pipeline declaration (default configs/pipeline.yaml)")
    v = sub.add_parser("validate", help="check the session folder and manifest only")
    v.add_argument("session")
    e = sub.add_parser("evaluate", help="score out/ against the simulator's reference values (simulated sessions)")
    e.add_argument("session")
    e.add_argument("--out", help="output folder (default SESSION/out)")
    s = sub.add_parser("summary", help="one HTML page across many sessions")
    s.add_argument("dirs", nargs="+", help="session folders (or their out/ folders)")
    s.add_argument("--html", default="summary.html", help="where to write the page")
    h = sub.add_parser("history", help="has the rig or the arm changed between sessions? (χ² change tests)")
    h.add_argument("dirs", nargs="+", help="session folders, run at least through register_arm")
    h.add_argument("--html", default="history.html", help="the page to write (the JSON summary goes beside it)")
    h.add_argument("--reference", help="session id every other session is compared with (default: the first)")
    h.add_argument("--level", type=float, default=None, help="significance level of each test (default 0.01)")
    h.add_argument("--inflation", type=float, default=1.0, help="variance-inflation factor on σ (default 1)")
    b = sub.add_parser("batch", help="run many sessions in parallel on Dask")
    b.add_argument("dirs", nargs="+", help="session folders, or folders holding session folders")
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--scheduler", help="address of an existing dask.distributed scheduler")
    b.add_argument("--html", default=None, help="summary page (default: batch_summary.html in the cwd)")
    b.add_argument("--preset")
    b.add_argument("--force", action="store_true")
    return ap


def _cmd_run(a: argparse.Namespace) -> int:
    from pipeline.engine.runner import RunOptions, run_session
    opts = RunOptions(out=Path(a.out) if a.out else None, until=a.until, only=a.only, force=a.force,
                      strict=a.strict, preset=a.preset, config=Path(a.config) if a.config else None)
    outcome = run_session(Path(a.session), opts)
    report = outcome.out_dir / "report.html"
    if report.exists():
        logging.getLogger("pipeline").info("report: %s", report)
    if outcome.failure is not None:
        failed = [n for n, r in outcome.records.items() if r.status == "failed"]
        if failed:
            logging.getLogger("pipeline").info(
                "after fixing it, resume with: python -m pipeline run %s (stage %s onwards reruns; "
                "finished stages are cached)", a.session, failed[0])
        print(outcome.failure.line(), file=sys.stderr)
    return outcome.exit_code


def _cmd_validate(a: argparse.Namespace) -> int:
    from pipeline.session.manifest import load_session
    s = load_session(Path(a.session))
    for w in s.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"ok: {s.id}: {len(s.manifest.calibration.positions)} positions, "
          f"{len(s.manifest.registration.poses)} poses, {len(s.picks())} picks")
    return 0


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from pipeline.engine.config import load_pipeline
    from pipeline.engine.runner import RunOptions, run_session
    from pipeline.qa.evaluate import evaluate_session
    out = Path(a.out) if a.out else None
    path = evaluate_session(Path(a.session), out)
    final = load_pipeline().final_stage
    if final is not None:       # show the evaluation in the report
        try:
            run_session(Path(a.session), RunOptions(out=out, only=final, progress=False))
        except SessionError:
            pass                # the report's inputs are not there yet: the evaluation itself stands
    print(f"evaluation: {path}")
    return 0


def _cmd_summary(a: argparse.Namespace) -> int:
    from pipeline.qa.summary import write_summary
    outs = []
    for d in a.dirs:
        p = Path(d)
        outs.append(p / "out" if (p / "session.yaml").exists() else p)
    path = write_summary(outs, Path(a.html))
    print(f"summary: {path}")
    return 0


def _cmd_history(a: argparse.Namespace) -> int:
    from pipeline.common.errors import ConfigError
    from pipeline.qa.history import DEFAULT_LEVEL
    from pipeline.qa.history_page import write_history
    level = DEFAULT_LEVEL if a.level is None else a.level
    if not 0.0 < level < 1.0:
        raise ConfigError("--level", f"{level} is not in (0, 1)")
    if not a.inflation > 0.0:
        raise ConfigError("--inflation", f"{a.inflation} is not positive")
    html, js = write_history([Path(d) for d in a.dirs], Path(a.html), a.reference, level, a.inflation)
    summary = json.loads(js.read_text(encoding="utf-8"))
    for p in summary["pairs"]:
        changed = ", ".join(p["flagged"]) or "no significant change"
        print(f"{p['a']} -> {p['b']} ({p['kind']}): {changed}")
    print(f"history: {html} (summary {js})")
    return 0


def _cmd_batch(a: argparse.Namespace) -> int:
    from pipeline.batch import run_batch
    return run_batch([Path(d) for d in a.dirs], workers=a.workers, scheduler=a.scheduler,
                     html=Path(a.html) if a.html else None, preset=a.preset, force=a.force)


def stage_main(stage_name: str, argv: list[str] | None = None) -> None:
    """``python -m stages.<name> SESSION [--out DIR] [--force]``: run this stage alone
    (its inputs must exist from an earlier run)."""
    ap = argparse.ArgumentParser(prog=f"python -m stages.{stage_name}")
    ap.add_argument("session")
    ap.add_argument("--out")
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    args = ["run", a.session, "--only", stage_name] + (["--out", a.out] if a.out else []) + (["--force"] if a.force else [])
    sys.exit(main(args))


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    _setup_logging(a.verbose)
    cmds = {"run": _cmd_run, "validate": _cmd_validate, "evaluate": _cmd_evaluate,
            "summary": _cmd_summary, "history": _cmd_history, "batch": _cmd_batch}
    try:
        return cmds[a.cmd](a)
    except SessionError as exc:
        sys.stderr.flush()
        print(exc.line(), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
