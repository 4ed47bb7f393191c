"""Stage align_lazma on bench_small (fed orientation and registration, see
test_register_arm), scored against the simulator's window centre."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.common.errors import StageFailure
from pipeline.common.images import read_gray
from pipeline.common.io import read_json
from pipeline.photogrammetry.lazma import roi_from_difference
from tests.stages.test_compute_targets import realized
from tests.stages.test_register_arm import feed, run_stage

INPUTS = ["session:lazma", "orientation", "registration"]


@pytest.fixture(scope="module")
def fed_lazma(bench_small_session: Path, tmp_path_factory):
    out = feed(bench_small_session, tmp_path_factory.mktemp("fed_lz") / "out")
    res = run_stage("align_lazma", bench_small_session, out, INPUTS, ["lazma"])
    return out, res


def session_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out", "calibration", "registration", "survey"))
    (dst / "survey").mkdir()
    shutil.copy(src / "survey" / "picks.csv", dst / "survey" / "picks.csv")
    return dst


def test_lazma_miss(fed_lazma, bench_small_session: Path):
    """The final command puts the simulated arm's GZU within 0.5 mm of the window centre."""
    out, res = fed_lazma
    lz = read_json(out / "lazma.json")
    t = json.loads((bench_small_session / "truth" / "truth.json").read_text())
    p = realized(lz["final_command"], t["kinematic_error"])
    miss = float(np.linalg.norm(p[:2] - np.asarray(t["lazma_window_center_oskm_mm"])[:2]))
    assert miss <= 0.5
    assert lz["final_command"]["h_mm"] == yaml.safe_load((bench_small_session / "session.yaml").read_text())[
        "lazma"]["control_command"]["h_mm"]
    assert res.verdicts["lazma"] == "pass"


def test_lazma_offset(fed_lazma, bench_small_session: Path):
    """The measured offset agrees with the simulated one within 0.3 mm; σ is positive and below 1 mm."""
    out, _ = fed_lazma
    lz = read_json(out / "lazma.json")
    t = json.loads((bench_small_session / "truth" / "truth.json").read_text())
    assert np.linalg.norm(np.subtract(lz["offset_oskm_mm"], t["lazma"]["offset_oskm_mm"])) <= 0.3
    assert 0 < lz["sigma_mm"] < 1.0 and lz["n_inliers"] >= 20


def test_roi_from_difference_covers_gzu(bench_small_session: Path):
    """The changed region near the GZU, found from the image difference, covers the GZU's box
    and stays close to it (the rest of the arm, which moved too, is left out)."""
    m = yaml.safe_load((bench_small_session / "session.yaml").read_text())
    x0, y0, x1, y1 = m["lazma"]["gzu_roi_px"]
    ref = read_gray(bench_small_session / "lazma" / "reference_left.png")
    ctl = read_gray(bench_small_session / "lazma" / "control_left.png")
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    roi = roi_from_difference(ref, ctl, c, 0.75 * max(x1 - x0, y1 - y0))
    assert roi is not None
    assert roi[0] <= c[0] <= roi[2] and roi[1] <= c[1] <= roi[3]
    assert roi[2] - roi[0] <= 2 * (x1 - x0) and roi[3] - roi[1] <= 2 * (y1 - y0)
    whole = roi_from_difference(ref, ctl)
    assert whole[2] - whole[0] > roi[2] - roi[0]


def test_without_roi_still_aligns(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """A manifest without gzu_roi_px gives the same final command within 0.2 mm of radius."""
    out0, _ = fed_lazma
    sess = session_copy(bench_small_session, tmp_path / "s")
    m = yaml.safe_load((sess / "session.yaml").read_text())
    m["lazma"].pop("gzu_roi_px")
    (sess / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    a, b = read_json(out0 / "lazma.json"), read_json(out / "lazma.json")
    assert read_json(out / "lazma.json")["roi_source"] == "image difference"
    assert np.linalg.norm(np.subtract(a["offset_oskm_mm"], b["offset_oskm_mm"])) < 0.2


def test_failed_match_is_stage_failure(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """A control image without the GZU texture (blurred flat) fails with a reason, never a command."""
    out0, _ = fed_lazma
    sess = session_copy(bench_small_session, tmp_path / "s")
    img = cv2.imread(str(sess / "lazma" / "control_left.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(sess / "lazma" / "control_left.png"), cv2.blur(img, (41, 41)))
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    (out / "lazma.json").unlink()
    with pytest.raises(StageFailure) as ei:
        run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    assert ei.value.where == "lazma" and ("GZU" in ei.value.what or "inliers" in ei.value.what)
    assert not (out / "lazma.json").exists()


def test_real_pipeline_lazma(sample_run: Path):
    """End to end on bench_small: LAZMA miss through the simulated kinematics ≤ 1 mm."""
    ev = read_json(sample_run / "evaluation.json")["lazma"]
    assert ev["miss_mm"] <= 1.0


def test_propagate_off_and_parts(fed_lazma, bench_small_session: Path, tmp_path: Path):
    """The chain part of the σ splits into rig + registration; propagate: false (the Monte Carlo
    reruns) gives the same final command with a null σ and a failed verdict."""
    src, _ = fed_lazma
    lz = read_json(src / "lazma.json")
    for key in ("cov_parts_mm", "cov_offset_parts_mm"):
        p = lz[key]
        assert np.allclose(np.add(p["rig"], p["registration"]), p["chain"], atol=1e-15)
    out = tmp_path / "out"
    shutil.copytree(src, out)
    res = run_stage("align_lazma", bench_small_session, out, INPUTS, ["lazma"], propagate=False)
    lz2 = read_json(out / "lazma.json")
    assert lz2["final_command"] == lz["final_command"] and lz2["offset_oskm_mm"] == lz["offset_oskm_mm"]
    assert lz2["sigma_mm"] is None and lz2["cov_parts_mm"] is None
    assert res.verdicts["lazma"] == "fail" and "sigma_mm" not in res.metrics
