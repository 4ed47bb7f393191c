"""Start-up work done ahead (issue 22): a stage that waits on its workers lends the time to
import the modules of the stages that run later (``StageContext.idle``), only when no other
stage runs beside it; the fork server is started with the stages' declared worker modules."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.engine.runner import RunOptions, run_session
from pipeline.engine.warm import worker_modules
from tests.conftest import ROOT, write_minimal_session

LATE = "tests.toy_stages.late"


def _config(tmp_path: Path, beside: bool) -> Path:
    stages = {
        "lend": {"module": "tests.toy_stages.lender", "inputs": ["session:calibration"], "outputs": ["a"],
                 "params": {"wait_s": 0.6}},
        "later": {"module": LATE, "inputs": ["a"], "outputs": ["b"], "params": {}},
    }
    if beside:     # ready at the same time as "lend": it runs beside it
        stages["beside"] = {"module": "tests.toy_stages.timed", "inputs": ["session:survey"], "outputs": ["c"],
                            "params": {"sleep_s": 1.0}}
    d = {"version": 1, "artifacts": {"a": "a.txt", "b": "b.txt", "c": "c.txt"}, "stages": stages}
    p = tmp_path / "toy.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def _lend_details(session: Path) -> dict:
    return json.loads((session / "out" / "metrics" / "lend.json").read_text())["details"]


@pytest.mark.parametrize("workers, beside, imported", [(2, False, True), (2, True, False), (1, False, False)])
def test_a_waiting_stage_imports_the_later_stages_only_alone(tmp_path, monkeypatch, workers, beside, imported):
    """Two workers and the lending stage alone: the later stage's module is imported during its
    wait; with a stage running beside it, or one stage at a time, it is not (it is imported when
    its stage is prepared, as before). The run is the same either way."""
    sys.modules.pop(LATE, None)
    monkeypatch.setenv("LUNAPIPE_WORKERS", str(workers))
    session = write_minimal_session(tmp_path / "s")
    out = run_session(session, RunOptions(config=_config(tmp_path, beside), progress=False))
    assert out.exit_code == 0
    assert {n: r.status for n, r in out.records.items()} == {n: "ran" for n in out.records}
    d = _lend_details(session)
    assert d["late_imported"] is imported
    assert (d["lent"] >= 1) is imported
    assert (session / "out" / "b.txt").read_text() == "later"


def test_the_final_stage_is_imported_ahead_after_the_others(tmp_path, monkeypatch):
    """The final stage (the report: matplotlib and its sections, about 0.5 s at the end of every
    run otherwise) is imported ahead too, after the stages that run before it."""
    final = "tests.toy_stages.late_final"
    for m in (LATE, final):
        sys.modules.pop(m, None)
    monkeypatch.setenv("LUNAPIPE_WORKERS", "2")
    d = yaml.safe_load(_config(tmp_path, False).read_text())
    d["artifacts"]["r"] = "r.txt"
    d["stages"]["report"] = {"module": final, "inputs": ["a?", "b?", "run:state.json"], "outputs": ["r"],
                             "final": True, "params": {}}
    cfg = tmp_path / "with_final.yaml"
    cfg.write_text(yaml.safe_dump(d))
    session = write_minimal_session(tmp_path / "s")
    assert run_session(session, RunOptions(config=cfg, progress=False)).exit_code == 0
    details = _lend_details(session)
    assert details["late_imported"] and details["final_imported"] and details["lent"] >= 2
    assert (session / "out" / "r.txt").read_text() == "report"


def test_worker_modules_are_declared_and_importable():
    """The stages that work in worker processes declare what those import; every declared
    module exists; a stage without workers declares none."""
    assert worker_modules("stages.detect_marks") == ("pipeline.photogrammetry.marks.tasks",)
    assert worker_modules("stages.render_report") == ()     # its figures are drawn in its threads
    assert worker_modules("stages.orient") == ()
    assert worker_modules("numpy") == ()
    for stage in ("stages.detect_marks",):
        mod = importlib.import_module(stage)
        assert tuple(mod.WORKER_MODULES) == worker_modules(stage)
        for m in mod.WORKER_MODULES:
            importlib.import_module(m)


def test_the_fork_server_starts_before_numpy_opencv_and_the_models_are_imported(tmp_path):
    """What the engine imports before it starts the fork server (its runner, the pipeline's
    config, ``Runner`` built) holds no numpy, OpenCV, artifact or session models, nor the
    stage context: the server imports numpy and OpenCV on the other core meanwhile (issue 22,
    start-up). A fresh interpreter, so that nothing imported by other tests counts."""
    heavy = ["numpy", "cv2", "pipeline.artifacts", "pipeline.session.manifest", "pipeline.engine.stage"]
    code = (f"import sys\nHEAVY = {heavy!r}\n"
            "import pipeline.engine.runner as runner\n"
            "loaded = {}\n"
            "runner.start_worker_server = lambda mods: bool(loaded.update({m: m in sys.modules for m in HEAVY}))\n"
            "try:\n"
            "    runner.Runner(sys.argv[1]).run()     # (no such session: refused after the server's start)\n"
            "except Exception as exc:\n"
            "    print(type(exc).__name__)\n"
            "print(sorted(m for m, v in loaded.items() if v), len(loaded))\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "no-such-session")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.stdout.split("\n")[:2] == ["ManifestError", f"[] {len(heavy)}"], r.stdout + r.stderr


def test_package_versions_are_looked_up_once_per_run(tmp_path, monkeypatch):
    """run.json is written after every stage and at the end; the installed versions it records
    are looked up once per run (23 look-ups, 19 ms of CPU each time), and are the real ones."""
    import pipeline.engine.runner as runner

    calls: list[int] = []
    real = runner.package_versions

    def counted() -> dict[str, str]:
        calls.append(1)
        return real()

    monkeypatch.setattr(runner, "package_versions", counted)
    monkeypatch.setenv("LUNAPIPE_WORKERS", "2")
    session = write_minimal_session(tmp_path / "s")
    out = run_session(session, RunOptions(config=_config(tmp_path, beside=True), progress=False))
    assert out.exit_code == 0 and len(out.records) == 3
    assert len(calls) == 1
    recorded = json.loads((session / "out" / "run.json").read_text())["packages"]
    assert recorded == real() and recorded["pydantic"] != "missing"
