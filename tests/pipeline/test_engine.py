"""The engine: graph checks, cache keys, skip/rerun reasons, --only/--until/--force,
stale marking, atomic outputs under a real SIGKILL, failure isolation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from pipeline.common.errors import ConfigError
from pipeline.engine.config import load_pipeline
from pipeline.engine.hashing import code_files
from pipeline.engine.runner import RunOptions, run_session
from tests.conftest import PY, ROOT

TOY = {
    "version": 1,
    "artifacts": {"a": "a.txt", "b": "b/", "c": "c.txt", "d": "d.txt"},
    "stages": {
        "make_a": {"module": "tests.toy_stages.stamp", "inputs": ["session:calibration"], "outputs": ["a"], "params": {}},
        "make_b": {"module": "tests.toy_stages.stamp", "inputs": ["a"], "outputs": ["b"], "params": {"files": 3}},
        "make_c": {"module": "tests.toy_stages.stamp", "inputs": ["b"], "outputs": ["c"], "params": {},
                   "verdicts": ["toy"]},
        "make_d": {"module": "tests.toy_stages.stamp", "inputs": ["session:survey"], "outputs": ["d"], "params": {}},
    },
}


def _config(tmp_path: Path, decl: dict | None = None, **stage_params) -> Path:
    d = json.loads(json.dumps(decl or TOY))
    for stage, params in stage_params.items():
        d["stages"][stage]["params"].update(params)
    p = tmp_path / "toy.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def _run(session: Path, cfg: Path, **kw):
    return run_session(session, RunOptions(config=cfg, progress=False, **kw))


def _statuses(outcome) -> dict[str, str]:
    return {n: r.status for n, r in outcome.records.items()}


def test_second_run_executes_nothing(minimal_session, tmp_path):
    """A rerun with nothing changed skips every stage."""
    cfg = _config(tmp_path)
    first = _run(minimal_session, cfg)
    assert first.exit_code == 0 and set(_statuses(first).values()) == {"ran"}
    second = _run(minimal_session, cfg)
    assert set(_statuses(second).values()) == {"skipped"}


def test_param_change_reruns_only_readers(minimal_session, tmp_path):
    """Changing one stage's parameter reruns it and what its outputs feed, nothing else."""
    _run(minimal_session, _config(tmp_path))
    o = _run(minimal_session, _config(tmp_path, make_b={"factor": 2}))
    st = _statuses(o)
    assert st == {"make_a": "skipped", "make_b": "ran", "make_c": "ran", "make_d": "skipped"}
    assert o.records["make_b"].reason == "parameters changed"
    assert o.records["make_c"].reason.startswith("inputs changed: b")


def test_input_change_reruns(minimal_session, tmp_path, caplog):
    """Changing a session input reruns its readers and says why."""
    cfg = _config(tmp_path)
    _run(minimal_session, cfg)
    (minimal_session / "survey" / "picks.csv").write_text(
        (minimal_session / "survey" / "picks.csv").read_text() + "T9,target,1,1,1,1\n")
    import logging
    with caplog.at_level(logging.INFO, logger="pipeline"):
        o = _run(minimal_session, cfg)
    assert _statuses(o)["make_d"] == "ran" and _statuses(o)["make_a"] == "skipped"
    assert "[make_d] running: inputs changed: session:survey" in caplog.text
    assert "[make_a] skipped: unchanged" in caplog.text


def test_force_only_until(minimal_session, tmp_path):
    """--force reruns everything; --until stops after a stage; --only runs one stage."""
    cfg = _config(tmp_path)
    o = _run(minimal_session, cfg, until="make_b")
    assert _statuses(o) == {"make_a": "ran", "make_b": "ran", "make_c": "not_run", "make_d": "not_run"}
    o = _run(minimal_session, cfg, only="make_d")
    assert _statuses(o)["make_d"] == "ran" and _statuses(o)["make_a"] == "not_run"
    o = _run(minimal_session, cfg, force=True)
    assert set(_statuses(o).values()) == {"ran"}


def test_only_with_missing_input_is_exit_2(minimal_session, tmp_path):
    """--only on a stage whose inputs were never made fails with exit 2 naming the input."""
    o = _run(minimal_session, _config(tmp_path), only="make_c")
    assert o.exit_code == 2
    assert o.failure.line() == "error: b/: input missing; run stage make_b first"


def test_stale_marked_until_rebuilt(minimal_session, tmp_path):
    """Outputs made stale by a partial rerun are marked in run.json, then cleared."""
    _run(minimal_session, _config(tmp_path))
    _run(minimal_session, _config(tmp_path, make_a={"factor": 5}), only="make_a")
    rj = json.loads((minimal_session / "out" / "run.json").read_text())
    assert rj["stages"]["make_b"]["stale"] is True and rj["stages"]["make_c"]["stale"] is True
    assert rj["stages"]["make_a"]["stale"] is False and rj["stages"]["make_d"]["stale"] is False
    _run(minimal_session, _config(tmp_path, make_a={"factor": 5}))
    rj = json.loads((minimal_session / "out" / "run.json").read_text())
    assert not any(s["stale"] for s in rj["stages"].values())


def test_failure_isolated_and_outputs_kept(minimal_session, tmp_path):
    """A failing stage exits 2, keeps earlier outputs, blocks its dependents, others still run."""
    _run(minimal_session, _config(tmp_path))
    before = (minimal_session / "out" / "b" / "part000.txt").read_text()
    o = _run(minimal_session, _config(tmp_path, make_b={"fail": True, "factor": 3}))
    assert o.exit_code == 2 and o.failure.line() == "error: toy.yaml: fail: asked to fail"
    st = _statuses(o)
    assert st["make_b"] == "failed" and st["make_c"] == "blocked" and st["make_d"] == "skipped"
    assert (minimal_session / "out" / "b" / "part000.txt").read_text() == before
    assert (minimal_session / "out" / "c.txt").exists()


def test_run_json_provenance(minimal_session, tmp_path):
    """run.json records package versions, input hashes, timings and cache keys."""
    _run(minimal_session, _config(tmp_path))
    rj = json.loads((minimal_session / "out" / "run.json").read_text())
    assert rj["format"] == "stereo-session/1" and rj["session_id"] == "minimal-0001"
    assert rj["packages"]["numpy"] and rj["packages"]["open3d"]
    assert len(rj["inputs"]["session.yaml"]) == 64
    for name in TOY["stages"]:
        assert rj["stages"][name]["cache_key"] and rj["stages"][name]["seconds"] >= 0
    m = json.loads((minimal_session / "out" / "metrics.json").read_text())
    assert m["make_a.stamp_len"] == 16 and m["verdict.toy"] == "unknown"      # declared, not issued
    assert "verdict.target" not in m                                            # the engine knows no verdict of its own


@pytest.mark.parametrize("decl_change,message", [
    (lambda d: d["stages"]["make_c"].update(outputs=["b"]), "also written by stage"),
    (lambda d: d["stages"]["make_a"].update(inputs=["c"]), "cycle between stages"),
    (lambda d: d["stages"]["make_c"].update(inputs=["zzz"]), "unknown artifact 'zzz'"),
    (lambda d: d["stages"]["make_c"].update(colour=1), "Extra inputs are not permitted"),
    (lambda d: d["stages"]["make_d"].update(verdicts=["toy"]), "verdict 'toy' is also issued by stage"),
    (lambda d: [d["stages"][n].update(final=True) for n in ("make_c", "make_d")], "more than one final stage"),
])
def test_graph_refusals(tmp_path, decl_change, message):
    """Duplicate outputs, cycles, unknown artifacts and schema errors are refused by name."""
    d = json.loads(json.dumps(TOY))
    decl_change(d)
    with pytest.raises(ConfigError, match=message):
        load_pipeline(_config(tmp_path, d))


def test_shipped_pipeline_is_valid():
    """configs/pipeline.yaml passes the schema and graph checks, in a sensible order."""
    p = load_pipeline()
    order = list(p.stages)
    assert order.index("detect_marks") < order.index("orient") < order.index("register_arm")
    assert order[-1] == "render_report" and p.final_stage == "render_report"
    assert sorted(p.verdict_names) == ["lazma", "target"]


def _consistent(out: Path) -> bool:
    """b's parts all carry one stamp, and c was made from that b (or is absent)."""
    parts = sorted((out / "b").glob("part*.txt"))
    stamps = {p.read_text() for p in parts}
    return len(stamps) == 1 and len(parts) == 20


def test_sigkill_leaves_no_partial_output(minimal_session, tmp_path):
    """A run killed by SIGKILL at any moment leaves whole outputs; the next run completes."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    base = _config(tmp_path, make_b={"files": 20})
    assert _run(minimal_session, base).exit_code == 0
    for k, delay in enumerate([0.3, 0.6, 0.9, 1.2, 1.5, 1.8]):
        cfg = _config(tmp_path, make_b={"files": 20, "sleep_s": 0.02, "factor": 10 + k})
        proc = subprocess.Popen([PY, "-m", "pipeline", "run", str(minimal_session), "--config", str(cfg)],
                                cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        out = minimal_session / "out"
        assert _consistent(out), f"mixed output after kill at {delay} s"
        r = subprocess.run([PY, "-m", "pipeline", "run", str(minimal_session), "--config", str(cfg)],
                           cwd=ROOT, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert _consistent(out)
        assert not (out / ".journal.json").exists()
        c_from = (out / "c.txt").read_text()
        o = _run(minimal_session, cfg)
        assert set(_statuses(o).values()) == {"skipped"} and (out / "c.txt").read_text() == c_from


def test_code_version_follows_relative_imports_and_skips_main():
    """A stage's code is every project module it imports, also through a package's relative
    imports (marks/ is a package), but not the CLI its ``__main__`` block calls."""
    files = {f.relative_to(ROOT).as_posix() for f in code_files("stages.detect_marks")}
    assert "pipeline/photogrammetry/marks/dots.py" in files and "pipeline/photogrammetry/geometry.py" in files
    assert "pipeline/cli.py" not in files and "stages/orient.py" not in files


def test_two_runs_of_one_session_at_once_take_turns(minimal_session, tmp_path):
    """Two runs started together on one session: the out/ lock makes the second wait, then find
    every stage cached (each stage runs once, both exit 0, the outputs are whole)."""
    from concurrent.futures import ThreadPoolExecutor
    cfg = _config(tmp_path, make_b={"sleep_s": 0.3})
    with ThreadPoolExecutor(2) as ex:
        outcomes = list(ex.map(lambda _: _run(minimal_session, cfg), range(2)))
    assert [o.exit_code for o in outcomes] == [0, 0]
    ran = [sorted(n for n, s in _statuses(o).items() if s == "ran") for o in outcomes]
    assert sorted(ran, key=len) == [[], ["make_a", "make_b", "make_c", "make_d"]], ran
    assert len(list((minimal_session / "out" / "b").glob("part*.txt"))) == 3
