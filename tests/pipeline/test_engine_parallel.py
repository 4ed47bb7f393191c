"""The engine runs independent stages side by side (LUNAPIPE_WORKERS stages at once): the
same outputs, cache keys and records as one after another, and the same error behaviour."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pipeline.common.errors import InputFileError
from pipeline.engine.config import load_pipeline
from pipeline.engine.runner import RunOptions, run_session
from tests.conftest import write_minimal_session

TIMED = "tests.toy_stages.timed"
DECL = {
    "version": 1,
    "artifacts": {"a": "a.txt", "b": "b.txt", "c": "c.txt", "d": "d.txt", "e": "e.txt", "r": "r.txt"},
    "stages": {
        "make_a": {"module": TIMED, "inputs": ["session:calibration"], "outputs": ["a"], "params": {}},
        "make_b": {"module": TIMED, "inputs": ["a"], "outputs": ["b"], "params": {"sleep_s": 0.6}},
        "make_c": {"module": TIMED, "inputs": ["b"], "outputs": ["c"], "params": {}},
        "make_d": {"module": TIMED, "inputs": ["session:survey"], "outputs": ["d"], "params": {"sleep_s": 0.6}},
        "make_e": {"module": TIMED, "inputs": ["a"], "outputs": ["e"], "params": {"sleep_s": 0.6}},
        "report": {"module": TIMED, "inputs": ["a?", "b?", "c?", "d?", "e?", "run:state.json"], "outputs": ["r"],
                   "final": True, "params": {}},
    },
}


def _config(tmp_path: Path, **stage_params) -> Path:
    d = json.loads(json.dumps(DECL))
    for stage, params in stage_params.items():
        d["stages"][stage]["params"].update(params)
    p = tmp_path / "toy.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def _run(session: Path, cfg: Path, workers: int, monkeypatch):
    monkeypatch.setenv("LUNAPIPE_WORKERS", str(workers))
    return run_session(session, RunOptions(config=cfg, progress=False))


def _spans(session: Path, names) -> dict[str, tuple[float, float]]:
    out = {}
    for n in names:
        d = json.loads((session / "out" / "metrics" / f"{n}.json").read_text())["details"]
        out[n] = (d["t0"], d["t1"])
    return out


def _most_at_once(spans: dict[str, tuple[float, float]]) -> int:
    edges = sorted([(t0, 1) for t0, _ in spans.values()] + [(t1, -1) for _, t1 in spans.values()],
                   key=lambda e: (e[0], e[1]))
    now = most = 0
    for _, step in edges:
        now += step
        most = max(most, now)
    return most


def test_side_by_side_same_outputs_and_keys(tmp_path, monkeypatch):
    """Two workers: make_b, make_d and make_e overlap, never more than two at once; the outputs,
    cache keys and records are those of a one-worker run (which runs in the pipeline's order);
    a rerun skips everything."""
    cfg = _config(tmp_path)
    ORDER = list(load_pipeline(cfg).stages)       # the execution order: the declared one, sorted
    one, two = (write_minimal_session(tmp_path / name) for name in ("one", "two"))
    o1 = _run(one, cfg, 1, monkeypatch)
    o2 = _run(two, cfg, 2, monkeypatch)
    assert o1.exit_code == o2.exit_code == 0
    assert list(o1.records) == list(o2.records) == ORDER
    assert {n: r.status for n, r in o2.records.items()} == {n: "ran" for n in ORDER}
    s1, s2 = _spans(one, ORDER), _spans(two, ORDER)
    starts = sorted(ORDER, key=lambda n: s1[n][0])
    assert starts == ORDER and _most_at_once(s1) == 1
    assert _most_at_once(s2) == 2
    assert s2["make_d"][0] < s2["make_b"][1] and s2["make_b"][0] < s2["make_d"][1]    # make_b beside make_d
    assert s2["make_b"][0] >= s2["make_a"][1] and s2["make_c"][0] >= s2["make_b"][1]  # dependencies wait
    assert s2["report"][0] >= max(t1 for n, (_, t1) in s2.items() if n != "report")   # the final stage last
    for art in ("a", "b", "c", "d", "e"):
        assert (one / "out" / f"{art}.txt").read_text() == (two / "out" / f"{art}.txt").read_text()
    r1, r2 = (json.loads((s / "out" / "run.json").read_text()) for s in (one, two))
    assert list(r2["stages"]) == list(r1["stages"])
    assert {n: r["cache_key"] for n, r in r1["stages"].items() if n != "report"} == \
           {n: r["cache_key"] for n, r in r2["stages"].items() if n != "report"}
    again = _run(two, cfg, 2, monkeypatch)
    assert {n: r.status for n, r in again.records.items() if n != "report"} == \
           {n: "skipped" for n in ORDER if n != "report"}


def test_failure_beside_a_running_stage(tmp_path, monkeypatch):
    """make_b fails while make_d and make_e run: exit 2 with make_b's error, make_c blocked,
    the others committed, make_b's earlier output intact, the report written after the failure."""
    session = write_minimal_session(tmp_path / "s")
    assert _run(session, _config(tmp_path), 2, monkeypatch).exit_code == 0
    before = (session / "out" / "b.txt").read_text()
    o = _run(session, _config(tmp_path, make_b={"fail_after_s": 0.1}, make_d={"sleep_s": 0.7},
                              make_e={"sleep_s": 0.71}), 2, monkeypatch)
    assert o.exit_code == 2 and o.failure.line() == "error: toy.yaml: fail: asked to fail"
    st = {n: r.status for n, r in o.records.items()}
    assert st == {"make_a": "skipped", "make_b": "failed", "make_c": "blocked", "make_d": "ran",
                  "make_e": "ran", "report": "ran"}
    assert o.records["make_c"].reason == "upstream stage make_b failed"
    assert (session / "out" / "b.txt").read_text() == before
    rj = json.loads((session / "out" / "run.json").read_text())
    assert rj["stages"]["make_b"]["status"] == "failed" and rj["stages"]["make_d"]["status"] == "ran"
    state = json.loads((session / "out" / "metrics" / "report.json").read_text())
    assert state["stage"] == "report"


def test_internal_error_lets_running_stages_finish(tmp_path, monkeypatch):
    """A bug in make_b is raised after the stage running beside it is committed and the report
    is written; nothing starts after the bug."""
    session = write_minimal_session(tmp_path / "s")
    cfg = _config(tmp_path, make_b={"crash": True}, make_d={"sleep_s": 0.5})
    monkeypatch.setenv("LUNAPIPE_WORKERS", "2")
    with pytest.raises(RuntimeError, match="asked to crash"):
        run_session(session, RunOptions(config=cfg, progress=False))
    rj = json.loads((session / "out" / "run.json").read_text())
    assert rj["stages"]["make_b"]["status"] == "failed" and rj["stages"]["make_d"]["status"] == "ran"
    assert (session / "out" / "d.txt").is_file() and (session / "out" / "r.txt").is_file()
    assert "make_c" not in rj["stages"]


def test_images_checked_ahead_refuse_as_one_thread(tmp_path, monkeypatch):
    """The session's images are checked side by side before the run; with two broken images
    the refusal names the one a single thread names (the first in the manifest's order), and a
    quality warning is the same whatever the worker count."""
    import cv2
    import numpy as np

    from pipeline.engine.ahead import checked_ahead
    from pipeline.session.manifest import load_session, open_session

    cfg = _config(tmp_path)
    lines = {}
    for workers in (1, 2):
        s = write_minimal_session(tmp_path / f"w{workers}")
        flat = cv2.imread(str(s / "survey" / "left.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(s / "survey" / "left.png"), np.zeros_like(flat))     # black: a quality warning
        plain = load_session(s).warnings
        monkeypatch.setenv("LUNAPIPE_WORKERS", str(workers))
        assert load_session(s, known_images=checked_ahead(open_session(s), lambda rel: None)).warnings == plain and plain
        rels = sorted(p.relative_to(s).as_posix() for p in (s / "registration").rglob("*.png"))
        rels += sorted(p.relative_to(s).as_posix() for p in (s / "calibration").rglob("*.png"))
        for rel in (rels[-1], rels[0]):
            (s / rel).write_bytes(b"not a png")
        with pytest.raises(InputFileError) as err:
            _run(s, cfg, workers, monkeypatch)
        assert not (s / "out").exists()
        lines[workers] = err.value.line()
    assert lines[1] == lines[2] and "calibration/" in lines[1], lines


def test_a_stage_declared_alone_runs_with_none_beside_it(tmp_path, monkeypatch):
    """``alone: true`` (for a stage's memory; build_dem was, until its 2048² peak fell to fit beside
    align_lazma): make_b overlaps no other stage, the others still
    overlap each other, and the outputs are those of the run without it."""
    d = json.loads(json.dumps(DECL))
    d["stages"]["make_b"]["alone"] = True
    cfg = tmp_path / "alone.yaml"
    cfg.write_text(yaml.safe_dump(d))
    session = write_minimal_session(tmp_path / "s")
    assert _run(session, cfg, 2, monkeypatch).exit_code == 0
    names = [n for n in load_pipeline(cfg).stages]
    sp = _spans(session, names)
    b0, b1 = sp["make_b"]
    assert all(t1 <= b0 or t0 >= b1 for n, (t0, t1) in sp.items() if n != "make_b")
    assert _most_at_once(sp) == 2
    other = write_minimal_session(tmp_path / "t")
    assert _run(other, _config(tmp_path), 2, monkeypatch).exit_code == 0
    for art in ("a", "b", "c", "d", "e"):
        assert (session / "out" / f"{art}.txt").read_text() == (other / "out" / f"{art}.txt").read_text()
