"""Calibration and registration images in the wrong slot (issue 20), on bench_small: each is
refused (exit 2 naming the files and the evidence) or set aside with its reason (a warning
naming it, the accuracy still within its bound), never fitted silently; the checks are written
into the stages' artifacts."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json
from tests.conftest import run_cli
from tests.stages.test_register_arm import registration_state_error, run_stage


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out", "truth"))
    return dst


def _refused(session: Path, until: str, *names: str) -> str:
    r = run_cli("run", str(session), "--until", until)
    line = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert line.startswith("error: "), line
    for n in names:
        assert n in line, line
    return line


def test_the_nominal_session_passes_every_slot_check(oriented: Path):
    """bench_small as rendered: every check of detect_marks and orient passes (no false refusal,
    no warning), and the image fits are within 2 x the median image's."""
    det = read_json(oriented / "out" / "detections.json")
    ori = read_json(oriented / "out" / "orientation.json")
    assert [c["result"] for c in det["checks"]] == ["pass"]
    assert ori["checks"] and all(c["result"] == "pass" for c in ori["checks"])
    fits = [c["measured"] for c in ori["checks"] if c["name"].startswith("orient.image_fit.")]
    assert len(fits) == 6 and max(fits) < 1.5
    dot_fit = next(c for c in ori["checks"] if c["name"] == "orient.dot_fit")
    assert dot_fit["measured"] < 3.0 < dot_fit["threshold"]
    rows = ori["initial"]["stereo_checks"]
    assert all("rel_rotation_vs_adjusted_deg" in r for r in rows)


def test_same_calibration_image_in_two_slots_refused(bench_small_session: Path, tmp_path: Path):
    """calibration/to_center/right.png a copy of left.png: detect_marks refuses naming both."""
    s = _copy(bench_small_session, tmp_path / "s")
    shutil.copyfile(s / "calibration/to_center/left.png", s / "calibration/to_center/right.png")
    line = _refused(s, "detect_marks", "calibration/to_center/left.png", "calibration/to_center/right.png")
    assert "same image in two slots" in line


def test_registration_pose_from_another_pose_refused(bench_small_session: Path, tmp_path: Path):
    """pose_03's two images are pose_02's: refused naming the four files."""
    s = _copy(bench_small_session, tmp_path / "s")
    for side in ("left", "right"):
        shutil.copyfile(s / f"registration/pose_02/{side}.png", s / f"registration/pose_03/{side}.png")
    _refused(s, "detect_marks", "registration/pose_02/left.png", "registration/pose_03/left.png",
             "registration/pose_02/right.png", "registration/pose_03/right.png")


def _shift_marks(csv_path: Path, dx: float, dy: float, rot_deg: float = 0.0, cx: float = 512, cy: float = 512) -> None:
    """Move every row of a marks CSV by a small rotation about (cx, cy) and a shift, px: the
    same object seen by a camera a little moved (an image of another session)."""
    rows = list(csv.DictReader(open(csv_path)))
    c, s = np.cos(np.radians(rot_deg)), np.sin(np.radians(rot_deg))
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            x, y = float(r["x"]) - cx, float(r["y"]) - cy
            r["x"], r["y"] = f"{c * x - s * y + cx + dx:.4f}", f"{s * x + c * y + cy + dy:.4f}"
            w.writerow(r)


def _orient_inputs(oriented: Path, out: Path) -> None:
    out.mkdir()
    for name in ("marks", "detections.json"):
        src = oriented / "out" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, out / name)


def test_calibration_image_of_another_session_refused(oriented: Path, tmp_path: Path):
    """One calibration image whose dots sit as a camera 0.5 deg turned and 3 px shifted would
    see them (another session's image in that slot; the stereo pose vs the nominal rig still
    passes): the joint adjustment cannot fit it with the others (49 x the detector's σ), and
    orient refuses naming that position's two images."""
    out = tmp_path / "out"
    _orient_inputs(oriented, out)
    _shift_marks(out / "marks/calibration/to_center/left.png.csv", 3.0, -2.0, 0.5)
    with pytest.raises(InputFileError) as ei:
        run_stage("orient", oriented, out, ["detections", "marks"],
                  ["orientation", "orient_residuals", "colmap", "stereo_opencv"], opencv_crosscheck=False)
    assert ei.value.where == "calibration/to_center/left.png, calibration/to_center/right.png"
    assert "orient.dot_fit" in ei.value.what and "another position or session" in ei.value.what


def test_calibration_left_images_of_two_positions_swapped_refused(oriented: Path, tmp_path: Path):
    """to_left/left.png and to_center/left.png swapped (each an image of another position):
    refused naming a calibration image."""
    out = tmp_path / "out"
    _orient_inputs(oriented, out)
    d = out / "marks" / "calibration"
    (d / "to_left/left.png.csv").rename(d / "x.csv")
    (d / "to_center/left.png.csv").rename(d / "to_left/left.png.csv")
    (d / "x.csv").rename(d / "to_center/left.png.csv")
    with pytest.raises(InputFileError) as ei:
        run_stage("orient", oriented, out, ["detections", "marks"],
                  ["orientation", "orient_residuals", "colmap", "stereo_opencv"], opencv_crosscheck=False)
    assert "calibration/to_" in ei.value.where and "orient." in ei.value.what


def test_registration_image_of_another_session_set_aside(oriented: Path, tmp_path: Path):
    """pose_03's left marks as a camera 2 px shifted would see them (another session's image):
    the pose is set aside with a warning naming its files, its check warns in
    registration.json, and the registration still matches the truth within its σ."""
    from scipy.stats import chi2
    out = tmp_path / "out"
    out.mkdir()
    for name in ("marks", "detections.json", "orientation.json"):
        src = oriented / "out" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, out / name)
    _shift_marks(out / "marks/registration/pose_03/left.png.csv", 0.0, 6.0)
    res = run_stage("register_arm", oriented, out, ["marks", "detections", "orientation"], ["registration"])
    reg = read_json(out / "registration.json")
    assert reg["n_poses_used"] == 5
    w = [x for x in res.warnings if "pose_03" in x]
    assert w and "registration/pose_03/left.png" in w[0]
    checks = {c["name"]: c for c in reg["checks"]}
    assert checks["register_arm.ray_gap.pose_03"]["result"] == "warn"
    assert checks["register_arm.gzu_residual"]["result"] == "pass"
    d, C = registration_state_error(out, oriented)
    assert float(d @ np.linalg.pinv(C) @ d) < chi2.ppf(0.999, 8)


def test_checks_in_metrics_warnings_count(oriented: Path):
    """metrics.json's warnings.count counts the stages' warnings too (here: the orient run's)."""
    m = json.loads((oriented / "out" / "metrics.json").read_text())
    stage_w = sum(len(json.loads(p.read_text()).get("warnings") or [])
                  for p in (oriented / "out" / "metrics").glob("*.json"))
    run = json.loads((oriented / "out" / "run.json").read_text())
    assert m["warnings.count"] == stage_w + len(run.get("warnings") or [])


def test_registration_left_right_swapped_set_aside_with_the_hint(oriented: Path, tmp_path: Path):
    """pose_03's left and right marks swapped: the marks triangulate behind the cameras, the pose
    is set aside with a warning naming its files and suggesting the swap; five poses register."""
    out = tmp_path / "out"
    out.mkdir()
    for name in ("marks", "detections.json", "orientation.json"):
        src = oriented / "out" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, out / name)
    d = out / "marks/registration/pose_03"
    (d / "left.png.csv").rename(d / "x.csv")
    (d / "right.png.csv").rename(d / "left.png.csv")
    (d / "x.csv").rename(d / "right.png.csv")
    res = run_stage("register_arm", oriented, out, ["marks", "detections", "orientation"], ["registration"])
    w = [x for x in res.warnings if "pose_03" in x]
    assert w and "registration/pose_03/right.png" in w[0] and "swapped" in w[0], res.warnings
    assert read_json(out / "registration.json")["n_poses_used"] == 5
