"""Regressions from the adversarial sweep (``bench/bad_inputs.py``): inputs that gave exit 1, a
traceback, a message naming the wrong thing, or scratch files left in out/. Each refusal: exit 2,
one line ``error: <file or field>: <what>``, out/ untouched. Tiny synthetic sessions only."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.engine.runner import RunOptions, run_session
from pipeline.session.manifest import load_session
from tests.conftest import minimal_manifest, write_minimal_session
from tests.pipeline.test_engine import TOY, _config
from tests.pipeline.test_session import _del, _run_expect_refusal, _set

# --------------------------------------------------------------------------- the manifest

MANIFEST_CASES = {
    # name: (mutation of the minimal manifest, the expected start of the error line)
    "radial distortion absurd": (lambda m: _set(m, "cameras.left.dist", [5000.0, 0, 0, 0, 0]),
                                 "error: session.yaml: cameras.left.dist: radial distortion factor"),
    "radial distortion folds over": (lambda m: _set(m, "cameras.right.dist", [-0.4, 0, 0, 0, 0]),
                                     "error: session.yaml: cameras.right.dist: the radial distortion folds over"),
    "GZU centre 1e12 mm": (lambda m: _set(m, "manipulator.gzu_center_pskm_mm", [0.0, 0.0, 1e12]),
                           "error: session.yaml: manipulator.gzu_center_pskm_mm: "),
    "mark centre 100 m away": (lambda m: _set(m, "manipulator.marks_pskm_mm.M2.center", [1e5, 0.0, 0.0]),
                               "error: session.yaml: manipulator.marks_pskm_mm.M2.center: "),
    "position named ..": (lambda m: _set(m, "calibration.positions", ["to_left", "to_center", ".."]),
                          "error: session.yaml: calibration.positions.2: '..'"),
    "position with a slash": (lambda m: _set(m, "calibration.positions", ["to_left", "to_center", "a/b"]),
                              "error: session.yaml: calibration.positions.2: 'a/b'"),
    "pose named .": (lambda m: _set(m, "registration.poses.1.name", "."),
                     "error: session.yaml: registration.poses.1.name: '.'"),
    "picks path with backslashes": (lambda m: _set(m, "survey.picks", "survey\\picks.csv"),
                                    "error: session.yaml: survey.picks: path 'survey\\\\picks.csv' has a backslash"),
    "taken_at a list (no union tag in the field)": (lambda m: _set(m, "taken_at", [2026, 12, 17]),
                                                    "error: session.yaml: taken_at: Input should be a valid string"),
    "no pydantic 'Value error,' prefix": (lambda m: _set(m, "test_object.boards.0.u_axis", [2.0, 0, 0]),
                                          "error: session.yaml: test_object.boards.0: u_axis and v_axis must be"),
    "no 'or instance of <Model>'": (lambda m: _set(m, "cameras", [1, 2]),
                                    "error: session.yaml: cameras: Input should be a valid dictionary"),
    "DEM grid of one cell": (lambda m: _set(m, "survey.dem", {"x_mm": [-600.0, 600.0], "y_mm": [450.0, 1250.0],
                                                              "cell_mm": 5000.0}),
                             "error: session.yaml: survey.dem: 1x1 cells"),
    "DEM grid one cell wide": (lambda m: _set(m, "survey.dem", {"x_mm": [0.0, 3.0], "y_mm": [450.0, 1250.0],
                                                                "cell_mm": 5.0}),
                               "error: session.yaml: survey.dem: 160x1 cells"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_manifest_refusal(case, tmp_path, capsys):
    mutate, start = MANIFEST_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    (root / "session.yaml").write_text(yaml.safe_dump(mutate(minimal_manifest()), sort_keys=False))
    line = _run_expect_refusal(root, capsys, "session.yaml")
    assert line.startswith(start), line
    assert "Value error" not in line and "instance of" not in line


def test_error_line_of_a_schema_message_stays_whole(tmp_path, capsys):
    """Removing pydantic's prefix keeps the message: the DEM grid order refusal reads as written."""
    m = _set(minimal_manifest(), "survey.dem", {"x_mm": [400.0, -700.0], "y_mm": [450.0, 1250.0]})
    root = write_minimal_session(tmp_path / "s", m)
    line = _run_expect_refusal(root, capsys, "session.yaml: survey.dem")
    assert line == "error: session.yaml: survey.dem: grid bounds must be increasing [min, max]"


def test_default_distortion_grid_and_wide_lens_accepted(tmp_path):
    """A wide-angle lens's nominal distortion (k1 −0.18, k2 0.08, as bench/scenes/wide_lowsun.yaml's
    lenses) and a 2×2-cell DEM grid are accepted."""
    m = _set(minimal_manifest(), "cameras.left.dist", [-0.18, 0.08, 0.0, 0.0, 0.0])
    _set(m, "survey.dem", {"x_mm": [0.0, 10.0], "y_mm": [450.0, 460.0], "cell_mm": 5.0})
    root = write_minimal_session(tmp_path / "s", m)
    assert load_session(root).manifest.survey.dem.cell_mm == 5.0


FILE_CASES = {
    # name: (breaker, expected error line start)
    "empty manifest": (lambda r: (r / "session.yaml").write_text(""), "error: session.yaml: empty manifest"),
    "manifest a list": (lambda r: (r / "session.yaml").write_text("- a\n- b\n"),
                        "error: session.yaml: the manifest must be a mapping, not a list"),
    "manifest UTF-16": (lambda r: (r / "session.yaml").write_bytes(
        (r / "session.yaml").read_text().encode("utf-16")), "error: session.yaml: not UTF-8 text (byte 0xff"),
    "manifest with a tab": (lambda r: (r / "session.yaml").write_text(
        (r / "session.yaml").read_text().replace("  left:", "\tleft:", 1)),
        "error: session.yaml: not valid YAML at line 5: found character '\\t'"),
    "manifest a folder": (lambda r: (r / "session.yaml").unlink() or (r / "session.yaml").mkdir(),
                          "error: session.yaml: not a file"),
    "manifest a symlink out of the session": (
        lambda r: os.replace(r / "session.yaml", r.parent / "elsewhere.yaml")
        or os.symlink(r.parent / "elsewhere.yaml", r / "session.yaml"),
        "error: session.yaml: a symlink to a file outside the session folder"),
    "picks path a folder": (lambda r: (r / "session.yaml").write_text(yaml.safe_dump(
        _set(minimal_manifest(), "survey.picks", "survey"), sort_keys=False)),
        "error: survey: a folder, not a CSV file"),
    "image a folder": (lambda r: (r / "survey/left.png").unlink() or (r / "survey/left.png").mkdir(),
                       "error: survey/left.png: a folder, not an image file"),
    "image a symlink out of the session": (
        lambda r: (r / "survey/left.png").unlink() or os.symlink(r / ".." / "outside.png", r / "survey/left.png")
        or (r.parent / "outside.png").write_bytes((r / "survey/right.png").read_bytes()),
        "error: survey/left.png: a symlink (or a folder on its path) that leaves the session folder"),
    "position folder a symlink out of the session": (
        lambda r: os.replace(r / "calibration/to_left", r.parent / "to_left")
        or os.symlink(r.parent / "to_left", r / "calibration/to_left"),
        "error: calibration/to_left/left.png: a symlink (or a folder on its path) that leaves the session"),
    "DEM pick with a target's id": (lambda r: (r / "survey/dem_picks.csv").write_text(
        "id,kind,x_oskm,y_oskm\nT1,target,0.0,800.0\n"),
        "error: survey/dem_picks.csv: id 'T1' is also a target in survey/picks.csv"),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_file_refusal(case, tmp_path, capsys):
    breaker, start = FILE_CASES[case]
    root = write_minimal_session(tmp_path / "s")
    breaker(root)
    line = _run_expect_refusal(root, capsys, start.split(": ")[1])
    assert line.startswith(start), line


def test_session_folder_that_is_a_file(tmp_path, capsys):
    """A file given as the session: named as not a folder (it exists), exit 2."""
    f = tmp_path / "session.zip"
    f.write_bytes(b"PK\x03\x04")
    assert main(["validate", str(f)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"error: {f}: not a folder: a session is a folder (with session.yaml)")


def test_dem_pick_id_of_a_manual_pick_is_fine(tmp_path):
    """Only target ids collide (targets.json is keyed by them); a manual pick's id may recur."""
    root = write_minimal_session(tmp_path / "s")
    (root / "survey/dem_picks.csv").write_text("id,kind,x_oskm,y_oskm\nM1,target,0.0,800.0\n")
    assert [p.id for p in load_session(root).dem_picks()] == ["M1"]


# --------------------------------------------------------------------------- the output folder


def _toy(tmp_path: Path) -> Path:
    return _config(tmp_path, TOY)


def _refused(capsys, argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    return err.strip().splitlines()[-1]


def test_out_is_a_file(minimal_session, tmp_path, capsys):
    (minimal_session / "out").write_text("keep me")
    line = _refused(capsys, ["run", str(minimal_session), "--config", str(_toy(tmp_path))])
    assert line == f"error: {minimal_session / 'out'}: exists and is not a folder"
    assert (minimal_session / "out").read_text() == "keep me"


def test_lock_file_is_a_folder(minimal_session, tmp_path, capsys):
    (minimal_session / "out" / ".lock").mkdir(parents=True)
    line = _refused(capsys, ["run", str(minimal_session), "--config", str(_toy(tmp_path))])
    assert line == f"error: {minimal_session / 'out' / '.lock'}: the run's lock file is not a regular file"


def test_out_not_writable(minimal_session, tmp_path, capsys):
    """An output folder that cannot be made (as root, /proc stands in for a read-only disk)."""
    line = _refused(capsys, ["run", str(minimal_session), "--config", str(_toy(tmp_path)), "--out",
                             "/proc/lunapipe-out"])
    assert line.startswith("error: /proc/lunapipe-out: cannot write the output folder ("), line


@pytest.mark.parametrize("out,what", [(".", "is the session folder itself"),
                                      ("calibration/out", "is inside the session's input folder calibration/"),
                                      ("survey", "is inside the session's input folder survey/")])
def test_out_among_the_inputs(minimal_session, tmp_path, capsys, out, what):
    """--out the session folder or inside its inputs: refused before anything is written."""
    before = sorted(p.relative_to(minimal_session) for p in minimal_session.rglob("*"))
    target = minimal_session / out
    line = _refused(capsys, ["run", str(minimal_session), "--config", str(_toy(tmp_path)), "--out", str(target)])
    assert line.startswith(f"error: {target}: {what}"), line
    assert sorted(p.relative_to(minimal_session) for p in minimal_session.rglob("*")) == before


@pytest.mark.parametrize("fail", [False, True])
def test_no_staging_left_after_a_run(minimal_session, tmp_path, fail):
    """A finished run leaves no out/.staging (scratch of the stages and the report's state),
    after a success and after a failed stage."""
    cfg = _config(tmp_path, TOY, make_c={"fail": fail})
    code = main(["run", str(minimal_session), "--config", str(cfg)])
    assert code == (2 if fail else 0)
    out = minimal_session / "out"
    assert (out / "a.txt").is_file() and not (out / ".staging").exists()
    assert not any(".tmp" in p.name for p in out.rglob("*"))


def test_staging_kept_for_a_pending_commit(minimal_session, tmp_path):
    """A commit journal left by a killed run is rolled forward from .staging on the next run."""
    cfg = _toy(tmp_path)
    assert main(["run", str(minimal_session), "--config", str(cfg)]) == 0
    out = minimal_session / "out"
    staged = out / ".staging" / "make_d" / "d.txt"
    staged.parent.mkdir(parents=True)
    staged.write_text("from the interrupted commit")
    (out / ".journal.json").write_text('{"moves": [[".staging/make_d/d.txt", "d.txt"]]}')
    assert main(["run", str(minimal_session), "--config", str(cfg)]) == 0
    assert not (out / ".journal.json").exists() and not (out / ".staging").exists()


def test_a_minimal_manifest_without_optional_sections(tmp_path):
    """The optional sections (survey, requirements, taken_at) may be left out."""
    m = _del(_del(minimal_manifest(), "survey"), "requirements")
    root = write_minimal_session(tmp_path / "s", m)
    assert load_session(root).manifest.survey.picks == "survey/picks.csv"


# --------------------------------------------------------------------------- the earlier run's files


@pytest.mark.parametrize("content", [b"[1, 2, 3]", b'{"stages": [], "hash_cache": "x", "images_checked": 5}',
                                     b'{"stages": {"make_a": {"cache_key": 5, "key_parts": []}}}',
                                     b'{"hash_cache": {"/x": [1]}, "images_checked": {"survey/left.png": []}}',
                                     b"\x00garbage{"])
def test_malformed_run_json_means_no_earlier_run(minimal_session, tmp_path, content):
    """A run.json that is not what the runner wrote (hand-edited, foreign, truncated) costs reruns,
    never exit 1: the stages whose records cannot be read run again."""
    cfg = _toy(tmp_path)
    assert main(["run", str(minimal_session), "--config", str(cfg)]) == 0
    (minimal_session / "out" / "run.json").write_bytes(content)
    o = run_session(minimal_session, RunOptions(config=cfg, progress=False))
    assert o.exit_code == 0 and set(r.status for r in o.records.values()) <= {"ran", "skipped"}
    if b"make_a" in content:
        assert o.records["make_a"].status == "ran" and o.records["make_d"].status == "ran"


@pytest.mark.parametrize("content", [b"{garbage", b"[]", b""])
def test_broken_stage_metrics_rerun_that_stage(minimal_session, tmp_path, content):
    """metrics/<stage>.json broken after a run: that stage reruns (rewriting it), metrics.json is whole."""
    cfg = _toy(tmp_path)
    assert main(["run", str(minimal_session), "--config", str(cfg)]) == 0
    out = minimal_session / "out"
    (out / "metrics" / "make_b.json").write_bytes(content)
    o = run_session(minimal_session, RunOptions(config=cfg, progress=False))
    assert o.exit_code == 0
    assert o.records["make_b"].status == "ran" and o.records["make_b"].reason == "metrics/make_b.json missing or unreadable"
    assert o.records["make_a"].status == "skipped"
    assert json.loads((out / "metrics" / "make_b.json").read_text())["stage"] == "make_b"
    assert "make_b.seconds" in json.loads((out / "metrics.json").read_text())


def test_orphan_temporary_files_removed(minimal_session, tmp_path):
    """A temporary file of a killed writer (.<name>.tmp<dead pid>) goes; a live writer's stays."""
    cfg = _toy(tmp_path)
    out = minimal_session / "out"
    (out / "metrics").mkdir(parents=True)
    dead = _dead_pid()
    orphan = out / f".run.json.tmp{dead}"
    orphan.write_text('{"form')
    (out / "metrics" / f".make_a.json.tmp{dead}").write_text("{")
    live = out / f".evaluation.json.tmp{os.getpid()}"
    live.write_text("{")
    assert main(["run", str(minimal_session), "--config", str(cfg)]) == 0
    assert not orphan.exists() and not (out / "metrics" / f".make_a.json.tmp{dead}").exists()
    assert live.exists()


def _dead_pid() -> int:
    """The pid of a process that has ended."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid
