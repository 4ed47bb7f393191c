"""The runner: executes the declared stages on one session, with a content-keyed cache and
atomic outputs.

* Cache key of a stage = hash(stage name, parameter values, code version of its module and
  the project modules it imports, content hashes of its inputs). A rerun skips a stage
  whose key is recorded in ``run.json`` and whose outputs are intact, and says why in one
  line per stage.
* Atomic outputs: a stage writes into ``out/.staging/<stage>/``; on success the engine
  writes a journal (``out/.journal.json``) listing the moves, then moves every output into
  place; a run killed at any moment is rolled forward from the journal by the next run,
  so outputs are never partial or mixed. A failed stage leaves earlier outputs as they were.
* Stages downstream of a stage that failed are not run; independent stages still are. The
  report is rendered whatever happens.
* Independent stages run side by side (:meth:`Runner._run_stages`): at most
  :func:`pipeline.common.workers.worker_count` at once (``LUNAPIPE_WORKERS``; 1: one after
  another, in the pipeline's order, as before); the outputs, cache keys and records are the same.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import re
import resource
import shutil
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias, TypeVar

from pipeline import __version__
from pipeline.common.errors import OutputError, SessionError, StageFailure
from pipeline.common.io import WRITE_ERRNOS, atomic_write_text, file_lock, output_error, read_json, write_json
from pipeline.common.workers import worker_count
from pipeline.engine.config import (
    PROJECT_ROOT,
    PipelineDef,
    StageDef,
    load_pipeline,
    load_preset,
    stage_module,
    stage_params,
)
from pipeline.engine.hashing import HashCache, code_version, combine, params_hash
from pipeline.engine.journal import apply_journal, commit, earlier_state, json_object, remove_orphan_temporaries
from pipeline.engine.warm import start_worker_server, worker_modules

if TYPE_CHECKING:
    from pipeline.engine.stage import StageResult
    from pipeline.session.manifest import Session

# (the session's reading and checks, the stage context and the artifact models, which import
# numpy, OpenCV and pydantic's models, are imported where they are first used: the fork
# server (pipeline.engine.warm) starts before them and imports its own beside them; issue 22)

log = logging.getLogger("pipeline")
_T = TypeVar("_T")

STATE_FILE = "state.json"          # run:state.json, this run's live state (not hashed)


@dataclass
class RunOptions:
    """Command-line options of ``pipeline run``."""

    out: Path | None = None
    until: str | None = None
    only: str | None = None
    force: bool = False
    strict: bool = False
    preset: str | None = None
    config: Path | None = None
    progress: bool | None = None


@dataclass
class StageRecord:
    status: str                      # ran | skipped | failed | not_run | blocked
    reason: str = ""
    seconds: float = 0.0
    cache_key: str | None = None


@dataclass
class _Pending:
    """A stage that must run: its inputs, cache key and why (``Runner._prepare``)."""

    stage: StageDef
    paths: dict[str, Path]
    inputs: dict[str, str]
    key: str
    parts: dict[str, str]
    why: str


_Job: TypeAlias = "Future[tuple[StageResult, float, list[tuple[Path, Path]]]]"
"""A running stage: (its result, seconds, the moves of its outputs into place)."""


@dataclass
class RunOutcome:
    exit_code: int
    out_dir: Path
    records: dict[str, StageRecord] = field(default_factory=dict)
    failure: SessionError | None = None


def project_dependencies() -> list[str]:
    """The distribution names of the project's direct dependencies (``pyproject.toml``)."""
    with open(PROJECT_ROOT / "pyproject.toml", "rb") as f:
        deps = tomllib.load(f)["project"]["dependencies"]
    return [re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0] for d in deps]


def package_versions() -> dict[str, str]:
    """Python's, the pipeline's and every direct dependency's installed version."""
    out = {"python": sys.version.split()[0], "pipeline": __version__}
    for p in project_dependencies():
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "missing"
    return out


def _input_key(ref: Any) -> str:
    """The key of an input in ``ctx.inputs``: the artifact name, ``session:<path>``, or for
    engine files ``metrics``, ``evaluation`` and ``run`` (this run's state)."""
    if ref.kind == "artifact":
        return ref.name
    if ref.kind == "session":
        return ref.key
    return "run" if ref.name == STATE_FILE else ref.name.rstrip("/").rsplit(".", 1)[0]


def _declared_hash(s: StageDef) -> str:
    """Hash of the parameter values declared for a stage (YAML and preset)."""
    return hashlib.sha256(json.dumps(s.params, sort_keys=True, default=str).encode()).hexdigest()


def resolved_params(s: StageDef) -> dict[str, Any]:
    """Every parameter value a stage runs with (declared, preset and the module's defaults),
    JSON-safe: what ``run.json`` records, as a lock file does."""
    return stage_params(s, stage_module(s)).model_dump(mode="json")


def stage_seed(session_id: str, stage: str) -> int:
    return int(hashlib.sha256(f"{session_id}/{stage}".encode()).hexdigest()[:8], 16)


# --------------------------------------------------------------------------- the output folder


def prepare_out(out: Path, root: Path, input_folders: tuple[str, ...]) -> None:
    """Create the output folder, or refuse one a run cannot use, before any stage runs.

    Parameters
    ----------
    out : Path
        The output folder (``SESSION/out`` or ``--out``).
    root : Path
        The session folder.
    input_folders : tuple of str
        The session's input folders (SESSION_FORMAT.md, Layout), which outputs must stay out of.

    Raises
    ------
    OutputError
        ``out`` is the session folder or inside one of its input folders (the outputs would
        become inputs), a file or something else that is not a folder is in the way (``out``
        itself or its lock file), or it cannot be created or written.
    """
    where = str(out)
    real, real_root = out.resolve(), root.resolve()
    if real == real_root:
        raise OutputError(where, "is the session folder itself: the outputs would mix with the inputs "
                                 "(the default is SESSION/out)")
    for top in (*input_folders, "truth"):
        if real == real_root / top or (real_root / top) in real.parents:
            raise OutputError(where, f"is inside the session's input folder {top}/: the outputs would become inputs")
    if out.exists() and not out.is_dir():
        raise OutputError(where, "exists and is not a folder")
    lock = out / ".lock"
    if (lock.exists() or lock.is_symlink()) and not lock.is_file():
        raise OutputError(str(lock), "the run's lock file is not a regular file")
    probe = out / f".write-test-{os.getpid()}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OutputError(where, f"cannot write the output folder ({exc.strerror or exc.__class__.__name__})") from None


# --------------------------------------------------------------------------- the runner


def _in_order(d: dict[str, Any], order: Any) -> dict[str, Any]:
    """``d`` with the keys in ``order`` first, in that order (stages finish in any order)."""
    return {**{n: d[n] for n in order if n in d}, **{n: v for n, v in d.items() if n not in order}}


def _call(in_thread: bool, fn: Callable[..., _T], *args: Any) -> Future[_T]:
    """``fn(*args)`` as a future: run here at once, or in a new daemon thread (so that an
    interrupted run exits without waiting for a stage to end, as it did with one thread)."""
    fut: Future[_T] = Future()

    def target() -> None:
        fut.set_running_or_notify_cancel()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed over to the caller with the result
            fut.set_exception(exc)

    if in_thread:
        threading.Thread(target=target, daemon=True, name=f"stage-{getattr(args[0], 'name', '')}").start()
    else:
        target()
    return fut


class Runner:
    """Runs the pipeline on one session folder."""

    def __init__(self, session_root: Path, options: RunOptions | None = None):
        self.root = Path(session_root)
        self.opt = options or RunOptions()
        self.pipe: PipelineDef = load_pipeline(self.opt.config, load_preset(self.opt.preset))
        for flag, name in (("--until", self.opt.until), ("--only", self.opt.only)):
            if name is not None and name not in self.pipe.stages:
                raise SessionError(flag, f"unknown stage {name!r} (stages: {', '.join(self.pipe.stages)})")
        if self.opt.preset:     # a preset's typo is refused before any stage runs
            for s in self.pipe.stages.values():
                stage_params(s, stage_module(s))
        self.out = Path(self.opt.out) if self.opt.out else self.root / "out"
        self.hashes = HashCache()
        self.prev: dict[str, Any] = {}
        self.records: dict[str, StageRecord] = {}
        self.warnings: list[str] = []
        self.progress = sys.stderr.isatty() if self.opt.progress is None else self.opt.progress
        # held by the engine's thread except while it waits on the running stages (_run_stages):
        # what a stage's idle() may do (import) never meets the engine's own imports
        self._gate = threading.Lock()
        self._running_n = 0
        self._later: list[str] = []
        self._packages: dict[str, str] | None = None

    def packages(self) -> dict[str, str]:
        """:func:`package_versions`, looked up once per run: ``run.json`` is written after every
        stage, and the 23 ``importlib.metadata`` look-ups took 19 ms of CPU each time, in the
        engine's thread between one stage's end and the next one's start (issue 22)."""
        if self._packages is None:
            self._packages = package_versions()
        return self._packages

    # -- paths and hashes ------------------------------------------------------------

    def artifact_path(self, name: str, base: Path | None = None) -> Path:
        return (base or self.out) / self.pipe.artifacts[name].rstrip("/")

    def _input_paths(self, s: StageDef, state_file: Path | None) -> tuple[dict[str, Path], list[str]]:
        """Existing input paths by key, and the required ones that are missing."""
        paths: dict[str, Path] = {}
        missing: list[str] = []
        for ref in s.inputs:
            p: Path | None
            if ref.kind == "artifact":
                p = self.artifact_path(ref.name)
                key = ref.name
            elif ref.kind == "session":
                p = self.root / ref.name
                key = ref.key
            else:
                p = state_file if ref.name == STATE_FILE else self.out / ref.name.rstrip("/")
                key = _input_key(ref)
            if p is not None and p.exists():
                paths[key] = p
            elif not ref.optional:
                missing.append(ref.key)
        return paths, missing

    def _input_hashes(self, s: StageDef, paths: dict[str, Path]) -> dict[str, str]:
        from pipeline.session.manifest import MANIFEST

        h: dict[str, str] = {"session.yaml": self.hashes.file(self.root / MANIFEST)}
        for ref in s.inputs:
            if ref.kind == "run" and ref.name == STATE_FILE:
                continue
            key = _input_key(ref)
            if key in paths:
                skip = (f"{s.name}.json",) if ref.kind == "run" else ()
                h[ref.key] = self.hashes.path(paths[key], skip) or ""
        return h

    def _params_hash(self, s: StageDef, stages_state: dict[str, Any]) -> str:
        """Hash of the stage's resolved parameter values. When neither the declared values
        nor the module's code changed since the recorded run, the recorded hash stands
        (the defaults live in the code), so an unchanged stage is not even imported."""
        rec = stages_state.get(s.name) or {}
        parts = rec.get("key_parts") or {}
        if (parts.get("params") and rec.get("declared_params") == _declared_hash(s)
                and parts.get("code") == code_version(s.module)):
            return parts["params"]
        return params_hash(stage_params(s, stage_module(s)))

    def _cache_key(self, s: StageDef, params: str, inputs: dict[str, str]) -> tuple[str, dict[str, str]]:
        parts = {"stage": s.name, "params": params, "code": code_version(s.module),
                 "inputs": combine(*(f"{k}={v}" for k, v in sorted(inputs.items())))}
        return combine(*(f"{k}={v}" for k, v in parts.items())), parts

    def _why(self, s: StageDef, key: str, parts: dict[str, str], inputs: dict[str, str]) -> str | None:
        """Why the stage must run (None: it may be skipped)."""
        if self.opt.force:
            return "forced"
        rec = self.prev.get("stages", {}).get(s.name)
        if not rec or not rec.get("cache_key"):
            return "no earlier result"
        if rec.get("status") == "failed":
            return "failed last time"
        for art in s.outputs:
            p = self.artifact_path(art)
            want = rec.get("outputs", {}).get(art)
            if not p.exists() or (want and self.hashes.path(p) != want):
                return f"output {self.pipe.artifacts[art]} missing or changed"
        metrics = self.out / "metrics" / f"{s.name}.json"
        if not json_object(metrics):
            return f"metrics/{s.name}.json missing or unreadable"
        if rec["cache_key"] == key:
            return None
        old = rec.get("key_parts", {})
        if old.get("params") != parts["params"]:
            return "parameters changed"
        if old.get("code") != parts["code"]:
            return "code changed"
        changed = [k for k, v in inputs.items() if rec.get("inputs", {}).get(k) != v]
        return f"inputs changed: {', '.join(changed)}" if changed else "cache key changed"

    # -- selection -------------------------------------------------------------------

    def _selected(self) -> list[str]:
        if self.opt.only:
            return [self.opt.only]
        if self.opt.until:
            return self.pipe.upstream(self.opt.until) + [self.opt.until]
        return list(self.pipe.stages)

    # -- one stage -------------------------------------------------------------------

    def _ahead(self, name: str) -> Callable[[], bool]:
        """The ``idle`` of stage ``name``'s context: import the module of the next stage that is
        still to run (in pipeline order) and not imported yet, and say whether it did.

        Stage modules import scipy, open3d and the like (about a second each for some); the
        engine imports a stage's module just before the stage starts, on the critical path.
        A stage that waits on worker processes (detect_marks) lends that time. It is done only
        when nothing else can import at the same moment: the engine's thread waits on the
        running stages (it holds :attr:`_gate` otherwise) and no other stage runs beside this
        one (two threads importing modules that import each other can deadlock). An import
        that fails is left for the engine to report when it prepares that stage."""
        def idle() -> bool:
            if not self._gate.acquire(blocking=False):
                return False
            try:
                if self._running_n != 1:
                    return False
                for n in self._later:
                    mod = self.pipe.stages[n].module
                    if n == name or mod in sys.modules:
                        continue
                    try:
                        importlib.import_module(mod)
                    except Exception:  # noqa: BLE001 - raised again where the stage is prepared
                        pass
                    return True
                return False
            finally:
                self._gate.release()
        return idle

    def _release_images(self, pending: list[str]) -> None:
        """Forget the pixels kept from the check of the run (:func:`~pipeline.common.images.keep_decoded`)
        of the session images that no stage still to run or running declares among its inputs
        (a ``session:`` input names the image or a folder holding it; the final stage counts):
        in the shipped pipeline the six calibration images (24 MB at 2048², 8 bits) go once
        detect_marks has ended; the registration images stay for align_lazma, which declares them."""
        final = self.pipe.final_stage
        roots = [(self.root / ref.name).resolve() for n in [*pending, *([final] if final else [])]
                 for ref in self.pipe.stages[n].inputs if ref.kind == "session"]
        from pipeline.common.images import forget_decoded

        forget_decoded(lambda p: any(p == r or r in p.parents for r in roots))

    def _execute(self, s: StageDef, session: Session,
                 paths: dict[str, Path]) -> tuple[StageResult, float, list[tuple[Path, Path]]]:
        from pipeline.artifacts import StageMetrics, write_artifact
        from pipeline.engine.stage import StageContext, StageResult

        mod = stage_module(s)
        params = stage_params(s, mod)
        staging = self.out / ".staging" / s.name
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        outputs = {}
        for art in s.outputs:
            p = self.artifact_path(art, staging)
            if self.pipe.is_dir(art):
                p.mkdir(parents=True, exist_ok=True)
            else:
                p.parent.mkdir(parents=True, exist_ok=True)
            outputs[art] = p
        ctx = StageContext(s.name, session, paths, outputs, params, stage_seed(session.id, s.name), log,
                           self.progress, self._ahead(s.name))
        t0 = time.perf_counter()
        result = mod.run(ctx)
        seconds = time.perf_counter() - t0
        if not isinstance(result, StageResult):
            raise TypeError(f"stage {s.name} returned {type(result).__name__}, not StageResult")
        for art, p in outputs.items():
            if not self.pipe.is_dir(art) and not p.is_file():
                raise RuntimeError(f"stage {s.name} did not write its output {art!r}")
        mpath = staging / "metrics" / f"{s.name}.json"
        write_artifact(mpath, StageMetrics.build({"stage": s.name, "seconds": seconds, "metrics": result.metrics,
                                                  "verdicts": result.verdicts, "warnings": result.warnings,
                                                  "details": result.details}, session.id))
        moves = [(outputs[a], self.artifact_path(a)) for a in s.outputs]
        moves.append((mpath, self.out / "metrics" / f"{s.name}.json"))
        return result, seconds, moves

    # -- the whole run ---------------------------------------------------------------

    def _known_images(self) -> Any:
        """Images checked by an earlier run in their current version → their findings."""
        prev = earlier_state(self.out / "run.json")
        table = HashCache(prev.get("hash_cache"))
        checked = prev.get("images_checked") or {}

        def known(rel: str) -> list[str] | None:
            rec = checked.get(rel)
            p = self.root / rel
            if not rec or not p.is_file():
                return None
            hit = table.table.get(str(p.resolve()))
            st = p.stat()
            if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns and hit[2] == rec["sha256"]:
                return list(rec["warnings"])
            return None
        return known

    def _warm_workers(self) -> bool:
        """Start the fork server now with the worker modules of the selected stages that have
        no result of an earlier run (every stage, on a first run or with ``--force``), in
        pipeline order: it imports them beside this process's start-up (:mod:`pipeline.engine.warm`).
        A rerun, whose stages are likely skipped, starts none."""
        prev = {} if self.opt.force else earlier_state(self.out / "run.json").get("stages", {})
        selected = set(self._selected())
        mods = [m for n, s in self.pipe.stages.items()
                if n in selected and not (prev.get(n) or {}).get("cache_key") for m in worker_modules(s.module)]
        return start_worker_server(mods)

    def run(self) -> RunOutcome:
        self._warm_workers()
        try:
            return self._run_checked()
        finally:
            from pipeline.common.images import forget_decoded

            forget_decoded()

    def _run_checked(self) -> RunOutcome:
        from pipeline.engine.ahead import checked_ahead
        from pipeline.session.manifest import checked_session, open_session

        opened = open_session(self.root)
        session = checked_session(opened, known_images=checked_ahead(opened, self._known_images(), keep=True),
                                  keep=True)      # each image decoded once in this run (kept for the stages)
        # (refusals: nothing written yet)
        self.warnings = list(session.warnings)
        for w in self.warnings:
            log.warning("warning: %s", w)
        prepare_out(self.out, self.root, session.input_folders)
        with file_lock(self.out / ".lock"):
            if apply_journal(self.out):
                log.info("completed an interrupted commit from an earlier run")
            shutil.rmtree(self.out / ".staging", ignore_errors=True)
            remove_orphan_temporaries(self.out)
            try:
                return self._run_locked(session)
            finally:     # the scratch space goes with the run (unless a commit is pending: its files are there)
                if not (self.out / ".journal.json").exists():
                    shutil.rmtree(self.out / ".staging", ignore_errors=True)

    def _run_locked(self, session: Session) -> RunOutcome:
        self.prev = earlier_state(self.out / "run.json")
        self.hashes = HashCache(self.prev.get("hash_cache"))
        stages_state: dict[str, Any] = dict(self.prev.get("stages", {}))
        selected = set(self._selected())
        final = self.pipe.final_stage
        failure, bug = self._run_stages(session, stages_state, selected)
        if final is not None and (final in selected or failure or bug):
            late = self._final(final, session, stages_state,
                               failure or (SessionError("internal error", repr(bug)) if bug else None))
            failure = failure or late
        self._mark_stale(session, stages_state)
        try:
            self._write_run_json(session, stages_state)
            self._write_metrics(session)
        except SessionError as exc:     # a full disk at the very end: the stages' own outputs stand
            log.info("run.json / metrics.json not written: %s", exc.line())
            failure = failure or exc
        if bug is not None:
            raise bug
        code = 2 if failure else 0
        if not failure and self.opt.strict:
            m = read_json(self.out / "metrics.json")
            if any(v == "fail" for k, v in m.items() if k.startswith("verdict.")):
                code = 3
        return RunOutcome(code, self.out, self.records, failure)

    def _run_stages(self, session: Session, stages_state: dict[str, Any],
                    selected: set[str]) -> tuple[SessionError | None, BaseException | None]:
        """Run every selected stage but the final one; independent stages side by side.

        A stage starts when every stage it depends on (``PipelineDef.upstream``) has finished;
        at most :func:`pipeline.common.workers.worker_count` stages run at once (``LUNAPIPE_WORKERS``;
        1: one after another, in the pipeline's order); a stage declared ``alone`` runs with no
        other beside it (its peak memory). Stages run in worker threads; everything
        else (cache keys, commits, ``run.json``) happens here, in this thread, one stage at a
        time. Outputs do not depend on the order: a stage reads only its declared inputs and
        seeds its own generators (OpenCV's is per thread). Returns (the failure of the earliest
        failed stage in pipeline order, the internal error that stopped the run, if any).
        """
        final = self.pipe.final_stage
        order = [n for n in self.pipe.stages if n != final]
        todo = [n for n in order if n in selected]
        for n in order:
            if n not in selected:
                self.records[n] = StageRecord("not_run", "not selected")
        ups = {n: [u for u in self.pipe.upstream(n) if u in todo] for n in todo}
        budget = worker_count()
        running: dict[_Job, tuple[str, _Pending]] = {}
        # the stages still to run, whose modules a waiting stage may import (:meth:`_ahead`), the
        # final one (the report) last; one at a time: no stage waits beside another
        self._later = list(todo) + ([final] if final is not None and final in selected else []) if budget > 1 else []
        self._gate.acquire()
        try:
            return self._loop(session, stages_state, order, todo, ups, budget, running)
        finally:
            self._gate.release()
            self._later = []

    def _loop(self, session: Session, stages_state: dict[str, Any], order: list[str], todo: list[str],
              ups: dict[str, list[str]], budget: int, running: dict[_Job, tuple[str, _Pending]]
              ) -> tuple[SessionError | None, BaseException | None]:
        """The scheduling loop of :meth:`_run_stages` (run with :attr:`_gate` held, released
        while it waits on the running stages)."""
        done: set[str] = set()
        failed: set[str] = set()
        failures: dict[str, SessionError] = {}
        bug: BaseException | None = None

        def settle(name: str, exc: BaseException) -> None:
            nonlocal bug
            failed.add(name)
            done.add(name)
            if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:   # a library's own write, failing
                exc = output_error(exc.filename or self.out, exc)
            if isinstance(exc, SessionError):
                failures[name] = exc
                self.records[name] = StageRecord("failed", exc.line())
                stages_state[name] = {"status": "failed", "reason": exc.line()}
                try:
                    stages_state[name]["params"] = resolved_params(self.pipe.stages[name])   # what it used
                except SessionError:
                    pass                                               # the parameters were the failure
                log.info("[%s] failed: %s", name, exc.line())
                return
            bug = bug or exc   # a bug: record, let running stages finish, render the report, re-raise
            self.records[name] = StageRecord("failed", f"internal error: {exc!r}")
            stages_state[name] = {"status": "failed", "reason": f"internal error: {exc!r}"}
            log.error("[%s] internal error:\n%s", name,
                      "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))

        while todo or running:
            self._release_images([*todo, *(n for n, _ in running.values())])
            for name in list(todo):
                if bug is not None or len(running) >= budget or any(j.stage.alone for _, j in running.values()):
                    break
                if not all(u in done for u in ups[name]):
                    continue
                if self.pipe.stages[name].alone and running:
                    break        # it waits for the running stages, and nothing starts before it
                todo.remove(name)
                blocked = [u for u in ups[name] if u in failed]
                if blocked:
                    self.records[name] = StageRecord("blocked", f"upstream stage {blocked[0]} failed")
                    log.info("[%s] not run: upstream stage %s failed", name, blocked[0])
                    failed.add(name)
                    done.add(name)
                    continue
                try:
                    job = self._prepare(self.pipe.stages[name], stages_state)
                except Exception as exc:
                    settle(name, exc)
                    continue
                if isinstance(job, StageRecord):
                    self.records[name] = job
                    done.add(name)
                    continue
                running[_call(budget > 1, self._execute, job.stage, session, job.paths)] = (name, job)
            if not running:
                if bug is not None or not todo or not any(all(u in done for u in ups[n]) for n in todo):
                    break          # (the last: cannot happen, the stages are in execution order)
                continue           # a stage settled in this thread: its dependents may be ready
            self._running_n = len(running)
            self._gate.release()
            try:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
            finally:
                self._gate.acquire()
            self._running_n = 0
            for fut in sorted(finished, key=lambda f: order.index(running[f][0])):
                name, job = running.pop(fut)
                try:
                    self.records[name] = self._finish(job, *fut.result(), session, stages_state)
                    done.add(name)
                except Exception as exc:
                    settle(name, exc)
        self.records = {n: self.records[n] for n in self.pipe.stages if n in self.records}
        first = next((failures[n] for n in order if n in failures), None)
        return first, bug

    def _prepare(self, s: StageDef, stages_state: dict[str, Any],
                 state_file: Path | None = None) -> _Pending | StageRecord:
        """The stage's inputs and cache key: a record when it may be skipped, else what to run."""
        paths, missing = self._input_paths(s, state_file)
        if missing:
            ref = missing[0]
            where = self.pipe.artifacts.get(ref, ref)
            producer = self.pipe.producer(ref) if ref in self.pipe.artifacts else None
            raise StageFailure(where, f"input missing{f'; run stage {producer} first' if producer else ''}")
        inputs = self._input_hashes(s, paths)
        key, parts = self._cache_key(s, self._params_hash(s, stages_state), inputs)
        why = self._why(s, key, parts, inputs)
        if why is None:
            log.info("[%s] skipped: unchanged", s.name)
            stages_state[s.name]["declared_params"] = _declared_hash(s)
            if "params" not in stages_state[s.name]:      # a run.json from before values were recorded
                stages_state[s.name]["params"] = resolved_params(s)
            return StageRecord("skipped", "unchanged", stages_state[s.name].get("seconds", 0.0), key)
        log.info("[%s] running: %s", s.name, why)
        return _Pending(s, paths, inputs, key, parts, why)

    def _finish(self, job: _Pending, result: StageResult, seconds: float, moves: list[tuple[Path, Path]],
                session: Session, stages_state: dict[str, Any]) -> StageRecord:
        """Commit a stage's staged outputs and record it (``run.json`` is written at once)."""
        s = job.stage
        commit(self.out, moves)
        for w in result.warnings:
            log.warning("warning: %s: %s", s.name, w)
        stages_state[s.name] = {
            "status": "ran", "reason": job.why, "seconds": round(seconds, 3), "cache_key": job.key,
            "peak_rss_mb_so_far": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "key_parts": job.parts, "declared_params": _declared_hash(s), "params": resolved_params(s),
            "inputs": job.inputs, "stale": False,
            "outputs": {a: self.hashes.path(self.artifact_path(a)) for a in s.outputs},
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        # persist after every stage: a later kill keeps this stage's cache entry
        self._write_run_json(session, stages_state)
        log.info("[%s] done in %.2f s", s.name, seconds)
        return StageRecord("ran", job.why, seconds, job.key)

    def _stage(self, s: StageDef, session: Session, stages_state: dict[str, Any],
               state_file: Path | None = None) -> StageRecord:
        """Prepare, run (in this thread) and commit one stage."""
        job = self._prepare(s, stages_state, state_file)
        if isinstance(job, StageRecord):
            return job
        return self._finish(job, *self._execute(s, session, job.paths), session, stages_state)

    def _final(self, name: str, session: Session, stages_state: dict[str, Any],
               failure: SessionError | None) -> SessionError | None:
        """Run the final stage (the report) with this run's state; after a failure too, uncached.

        Returns the report's own failure (a full disk, say) when the run had none before, else None."""
        s = self.pipe.stages[name]
        staging = self.out / ".staging"
        staging.mkdir(parents=True, exist_ok=True)
        state_file = staging / STATE_FILE
        stages: dict[str, Any] = {}
        for n, r in self.records.items():
            earlier = stages_state.get(n) or {}
            if r.status == "not_run" and earlier.get("cache_key"):
                # not selected this time: show the result that stands from an earlier run
                stages[n] = {"status": "stale" if earlier.get("stale") else "earlier",
                             "reason": "not selected in this run; result of an earlier run",
                             "seconds": earlier.get("seconds", 0.0), "cache_key": earlier.get("cache_key")}
            else:
                stages[n] = {"status": r.status, "reason": r.reason, "seconds": round(r.seconds, 3),
                             "cache_key": r.cache_key}
        state = {"session_id": session.id, "packages": self.packages(), "stages": stages,
                 "failure": None if failure is None else {"stage": next(
                     (n for n, r in self.records.items() if r.status == "failed"), None),
                     "where": failure.where, "what": failure.what},
                 "warnings": self.warnings}
        try:
            atomic_write_text(state_file, json.dumps(state, indent=1))
            paths, missing = self._input_paths(s, state_file)
            if failure is None:
                rec = self._stage(s, session, stages_state, state_file)
                self.records[name] = rec
                return None
            # after a failure: render what exists, not cached (the next run renders again)
            result, seconds, moves = self._execute(s, session, paths)
            commit(self.out, moves)
            stages_state[name] = {"status": "ran", "reason": "after a failure", "seconds": round(seconds, 3)}
            self.records[name] = StageRecord("ran", "after a failure", seconds)
            log.info("[%s] written after a failure", name)
        except Exception as exc:  # the report must never hide the original failure
            if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
                exc = output_error(exc.filename or self.out, exc)
            line = exc.line() if isinstance(exc, SessionError) else repr(exc)
            log.error("[%s] failed%s: %s", name, " after a failure" if failure else "", line)
            self.records[name] = StageRecord("failed", line)
            stages_state[name] = {"status": "failed", "reason": line}
            if failure is None:
                if not isinstance(exc, SessionError):
                    raise
                return exc          # the report could not be written: the run says so (exit 2)
        return None

    def _mark_stale(self, session: Session, stages_state: dict[str, Any]) -> None:
        """Outputs whose recorded inputs no longer match the current ones are stale."""
        for name, s in self.pipe.stages.items():
            rec = stages_state.get(name)
            if not rec or not rec.get("inputs") or self.pipe.stages[name].final:
                continue
            paths, missing = self._input_paths(s, None)
            now = self._input_hashes(s, paths)
            upstream_stale = any(stages_state.get(u, {}).get("stale") for u in self.pipe.upstream(name))
            rec["stale"] = (bool(missing) or upstream_stale
                            or any(rec["inputs"].get(k) != v for k, v in now.items()))

    def _write_run_json(self, session: Session, stages_state: dict[str, Any]) -> None:
        from pipeline.session.manifest import MANIFEST

        sess_inputs = {MANIFEST: self.hashes.file(self.root / MANIFEST)}
        for top in session.input_folders:        # the session's declared input layout
            for p in sorted((self.root / top).rglob("*")):
                if p.is_file() and not p.is_relative_to(self.out):
                    sess_inputs[p.relative_to(self.root).as_posix()] = self.hashes.file(p)
        write_json(self.out / "run.json", {
            "pipeline": str(self.pipe.source), "preset": self.opt.preset, "packages": self.packages(),
            "inputs": sess_inputs, "stages": _in_order(stages_state, self.pipe.stages),
            "last_run": {n: vars(r) for n, r in self.records.items()},
            "warnings": self.warnings, "images_checked": self._images_checked(session, sess_inputs),
            "hash_cache": self.hashes.table}, session.id)

    def _images_checked(self, session: Session, sess_inputs: dict[str, str]) -> dict[str, Any]:
        """Each validated image's hash and quality findings, so a rerun need not decode it."""
        out = {}
        for rel, sha in sess_inputs.items():
            if rel.endswith((".png", ".tif", ".tiff")):
                out[rel] = {"sha256": sha, "warnings": [w for w in session.warnings if w.startswith(f"{rel}: ")]}
        return out

    def _write_metrics(self, session: Session) -> None:
        """``metrics.json``: every stage's figures flat as ``<stage>.<key>``, plus verdicts."""
        flat: dict[str, Any] = {}
        verdicts: dict[str, str] = {}
        n_warnings = len(self.warnings)      # the session's and its images' warnings
        mdir = self.out / "metrics"
        for name in self.pipe.stages:
            m = json_object(mdir / f"{name}.json")
            if m is None:       # absent, or broken since (its stage reruns next time: Runner._why)
                continue
            said_w = m.get("warnings")
            n_warnings += len(said_w) if isinstance(said_w, list) else 0   # each stage's, cached ones too
            flat[f"{name}.seconds"] = m.get("seconds")
            figures, said = m.get("metrics"), m.get("verdicts")
            for k, v in (figures if isinstance(figures, dict) else {}).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    flat[f"{name}.{k}"] = v
            verdicts.update(said if isinstance(said, dict) else {})
        for k in self.pipe.verdict_names:
            flat[f"verdict.{k}"] = verdicts.get(k, "unknown")
        for k, v in verdicts.items():
            flat.setdefault(f"verdict.{k}", v)
        flat["warnings.count"] = n_warnings
        from pipeline.artifacts import MetricsSummary, write_artifact

        write_artifact(self.out / "metrics.json", MetricsSummary.build(flat, session.id))


def run_session(session_root: Path | str, options: RunOptions | None = None) -> RunOutcome:
    """Run the pipeline on one session (see :class:`Runner`)."""
    return Runner(Path(session_root), options).run()
