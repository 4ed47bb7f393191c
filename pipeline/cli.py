"""Command line: ``python -m pipeline {run,validate,params,evaluate,summary,history,batch} ...`` (or ``lunapipe``).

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
from typing import Any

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


DESCRIPTION = """\
The Luna-Glob stereo session pipeline: calibrates the stereo pair, registers the sampling arm,
builds the DEM of the working area, computes the arm commands for the chosen targets, aligns
the LAZMA window, and writes an HTML QA report, all from one session folder.

Exit codes: 0 done; 2 the session is invalid or a stage cannot succeed (the last line of
stderr is "error: <file or field>: <what is wrong>"); 3 a QA verdict failed (with --strict);
1 a bug.

Run "%(prog)s COMMAND --help" for the options and an example of each command."""

EXAMPLES = {
    "run": "%(prog)s sample_sessions/bench    (outputs in sample_sessions/bench/out/, report.html among them)",
    "validate": "%(prog)s sample_sessions/bench    (checks session.yaml and the files it names, runs nothing)",
    "evaluate": "%(prog)s sample_sessions/bench    (simulated sessions only: writes out/evaluation.json)",
    "summary": "%(prog)s sessions/*/ --html summary.html",
    "params": "%(prog)s sample_sessions/bench --preset fast",
    "history": "%(prog)s sessions/2026-*/ --html history.html",
    "batch": "%(prog)s sessions/ --workers 2 --html batch_summary.html",
}


def version_text() -> str:
    """``lunapipe --version``: the package version and the git commit of the checkout, when known."""
    import subprocess

    from pipeline import __version__
    here = Path(__file__).resolve().parent
    commit = None
    try:
        out = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty", "--abbrev=12"],
                             capture_output=True, text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            commit = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = None
    return f"lunapipe {__version__} (" + (f"git commit {commit}" if commit else "git commit unknown") + ")"


class _Version(argparse.Action):
    """``--version``, asking git only when it is given."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(version_text())
        parser.exit()


def _sub(sub, name: str, help_text: str) -> argparse.ArgumentParser:
    """A subcommand whose help ends with its example."""
    return sub.add_parser(name, help=help_text, description=help_text[:1].upper() + help_text[1:] + ".",
                          epilog="example:\n  " + EXAMPLES[name],
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def _parser() -> argparse.ArgumentParser:
    prog = "lunapipe" if Path(sys.argv[0]).name == "lunapipe" else "python -m pipeline"
    ap = argparse.ArgumentParser(prog=prog, description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="examples:\n" + "\n".join(f"  {prog} {k} {v.split(' ', 1)[1]}"
                                                                    for k, v in EXAMPLES.items()))
    ap.add_argument("-v", "--verbose", action="store_true", help="log every step (debug level)")
    ap.add_argument("--version", action=_Version, nargs=0, help="print the version and the git commit, then exit")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    r = _sub(sub, "run", "run the declared stages on one session")
    r.add_argument("session")
    r.add_argument("--out", help="output folder (default SESSION/out)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--until", metavar="STAGE", help="run up to and including STAGE")
    g.add_argument("--only", metavar="STAGE", help="run STAGE alone (its inputs must exist)")
    r.add_argument("--force", action="store_true", help="run even if unchanged")
    r.add_argument("--strict", action="store_true", help="exit 3 when a QA verdict fails")
    r.add_argument("--preset", help="parameter preset configs/presets/NAME.yaml")
    r.add_argument("--config", help="pipeline declaration (default configs/pipeline.yaml)")
    v = _sub(sub, "validate", "check the session folder and manifest only (and each stage's preflight)")
    v.add_argument("session")
    v.add_argument("--preset", help="parameter preset configs/presets/NAME.yaml (the stages' checks use its values)")
    v.add_argument("--config", help="pipeline declaration (default configs/pipeline.yaml)")
    e = _sub(sub, "evaluate", "score out/ against the simulator's reference values (simulated sessions)")
    e.add_argument("session")
    e.add_argument("--out", help="output folder (default SESSION/out)")
    s = _sub(sub, "summary", "one HTML page across many sessions")
    s.add_argument("dirs", nargs="+", help="session folders (or their out/ folders)")
    s.add_argument("--html", default="summary.html", help="where to write the page")
    p = _sub(sub, "params", "print the parameter values a run of SESSION would use")
    p.add_argument("session")
    p.add_argument("--preset", help="parameter preset configs/presets/NAME.yaml")
    p.add_argument("--config", help="pipeline declaration (default configs/pipeline.yaml)")
    p.add_argument("--out", help="output folder (default SESSION/out): compared with its run.json")
    p.add_argument("--json", action="store_true", help="JSON {stage: {param: value}} instead of annotated YAML")
    h = _sub(sub, "history", "has the rig or the arm changed between sessions? (χ² change tests)")
    h.add_argument("dirs", nargs="+", help="session folders, run at least through register_arm")
    h.add_argument("--html", default="history.html", help="the page to write (the JSON summary goes beside it)")
    h.add_argument("--reference", help="session id every other session is compared with (default: the first)")
    h.add_argument("--level", type=float, default=None, help="significance level of each test (default 0.01)")
    h.add_argument("--inflation", type=float, default=1.0, help="variance-inflation factor on σ (default 1)")
    b = _sub(sub, "batch", "run many sessions in parallel on Dask")
    b.add_argument("dirs", nargs="+", help="session folders, or folders holding session folders")
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--scheduler", help="address of an existing dask.distributed scheduler")
    b.add_argument("--html", default=None, help="summary page (default: batch_summary.html in the cwd)")
    b.add_argument("--preset")
    b.add_argument("--force", action="store_true")
    b.add_argument("--config", help="pipeline declaration (default configs/pipeline.yaml)")
    b.add_argument("--session-timeout", type=float, default=None, metavar="S",
                   help="stop and report a session whose run takes longer than S seconds")
    b.add_argument("--worker-wait", type=float, default=60.0, metavar="S",
                   help="with --scheduler: seconds to wait for a worker before reporting sessions lost (default 60)")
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
    from pipeline.engine.config import load_pipeline, load_preset, preflight
    from pipeline.session.manifest import load_session
    s = load_session(Path(a.session))
    preflight(load_pipeline(Path(a.config) if a.config else None, load_preset(a.preset)), s)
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


def _cmd_params(a: argparse.Namespace) -> int:
    import json

    from pipeline.common.io import read_json
    from pipeline.engine.config import effective_params
    from pipeline.session.manifest import load_manifest
    m = load_manifest(Path(a.session))        # the session must be one (images are not decoded)
    eff = effective_params(Path(a.config) if a.config else None, a.preset)
    if a.json:
        print(json.dumps({st: {k: v.value for k, v in ps.items()} for st, ps in eff.items()}, indent=1))
        return 0
    rj = (Path(a.out) if a.out else Path(a.session) / "out") / "run.json"
    last: dict = {}
    if rj.is_file():
        try:
            last = read_json(rj).get("stages") or {}
        except SessionError:
            last = {}
    print(f"# effective parameters of session {m.id}; preset: {a.preset or 'none'}; "
          "after each value: where it comes from, and the value of the last run when it differs")
    for st, ps in eff.items():
        print(f"{st}:")
        used = (last.get(st) or {}).get("params") or {}
        for k, v in ps.items():
            note = v.source
            if k in used and used[k] != v.value:
                note += f"; last run: {json.dumps(used[k])}"
            print(f"  {k}: {json.dumps(v.value)}  # {note}")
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
                     html=Path(a.html) if a.html else None, preset=a.preset, force=a.force,
                     config=Path(a.config) if a.config else None, session_timeout=a.session_timeout,
                     worker_wait=a.worker_wait)


def stage_main(stage_name: str, argv: list[str] | None = None) -> None:
    """``python -m stages.<name> SESSION [--out DIR] [--force]``: run this stage alone
    (its inputs must exist from an earlier run)."""
    ap = argparse.ArgumentParser(prog=f"python -m stages.{stage_name}")
    ap.add_argument("session")
    ap.add_argument("--out")
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    args = ["run", a.session, "--only", stage_name]
    args += (["--out", a.out] if a.out else []) + (["--force"] if a.force else [])
    sys.exit(main(args))


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    _setup_logging(a.verbose)
    cmds = {"run": _cmd_run, "validate": _cmd_validate, "evaluate": _cmd_evaluate,
            "summary": _cmd_summary, "history": _cmd_history, "batch": _cmd_batch,
            "params": _cmd_params}
    try:
        return cmds[a.cmd](a)
    except SessionError as exc:
        sys.stderr.flush()
        print(exc.line(), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
