"""The whole pipeline on the rendered bench_small session, scored by `evaluate` against the
simulator's truth. Bounds are looser than the issues' bench figures (1024² renders, half the
resolution of `bench`); `make bench` checks the full figures on `bench`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.conftest import run_cli

# bound per evaluated figure on bench_small: (section, key, bound)
BOUNDS = [
    ("marks", "dot_err_px.median", 0.05),
    ("marks", "dot_err_px.p99", 0.15),
    ("orientation", "left.focal_err_px", 0.3),
    ("orientation", "right.focal_err_px", 0.3),
    ("orientation", "left.pp_err_px", 0.5),
    ("orientation", "right.pp_err_px", 0.5),
    ("orientation", "baseline_err_mm", 0.05),
    ("orientation", "rel_rotation_err_deg", 0.03),
    ("orientation", "pose_err_mm", 0.3),
    ("registration", "rms_mm", 3.0),
    ("targets", "err_mm.rms", 4.0),
    ("targets", "err_mm.max", 8.0),
    ("targets", "command_miss_mm.max", 8.0),
    ("lazma", "miss_mm", 1.0),
    ("dem", "rmse_mm", 2.0),
]


@pytest.fixture(scope="module")
def evaluation(sample_run: Path) -> dict:
    return json.loads((sample_run / "evaluation.json").read_text())


def test_nothing_missing(evaluation):
    """Every output the evaluation scores exists."""
    assert evaluation["missing"] == []


@pytest.mark.parametrize("section,key,bound", BOUNDS, ids=[f"{s}.{k}" for s, k, _ in BOUNDS])
def test_accuracy_against_truth(evaluation, section, key, bound):
    """The evaluated error is within its bench_small bound."""
    v = evaluation[section][key]
    assert v is not None and v <= bound, f"{section}.{key} = {v} > {bound}"


def test_dem_completeness(evaluation):
    """The DEM has a height on at least 97 % of the cells both cameras see and the sun lights
    (the issue's goal, #12, was 95 %; bench_small gave 0.942 before the outlier filter's voxel
    followed the pixel footprint, 0.967 after, 0.980 with the local-plane test in disparity space
    that replaced the voxel filter), and its RMSE against the truth stays ≤ 2 mm (1.65)."""
    dem = evaluation["dem"]
    assert dem["completeness_definition"].startswith("cells with a height among those both cameras see")
    assert dem["completeness"] >= 0.97, dem
    assert dem["rmse_mm"] <= 2.0, dem


def test_sigmas_honest_for_targets(evaluation):
    """Target errors are consistent with their predicted covariance (the issue's bounds: normalized
    RMS in [0.5, 2], none above 4.5; bench_small gave 1.06)."""
    z = evaluation["targets"].get("normalized_rms")
    assert z is not None and 0.5 <= z <= 2
    assert evaluation["targets"]["normalized_max"] <= 4.5


def test_verdicts_and_metrics(sample_run: Path):
    """metrics.json is flat key → number with the two verdicts; on bench_small both pass, and each
    equals what its artifact implies: every reachable target's predicted 3σ placement radius within
    ``requirements.target_error_mm`` (15 mm; bench_small's largest is 7.0 mm), the LAZMA 3σ within
    ``lazma_error_mm`` (4 mm; bench_small's is 0.06 mm)."""
    m = json.loads((sample_run / "metrics.json").read_text())
    assert all(isinstance(v, (int, float, str)) for v in m.values())
    assert m["verdict.target"] == "pass" and m["verdict.lazma"] == "pass"
    req = yaml.safe_load((sample_run.parent / "session.yaml").read_text())["requirements"]
    targets = json.loads((sample_run / "targets.json").read_text())["targets"]
    radii = [e["placement_radius_3sigma_mm"] for e in targets.values() if e["reachable"]]
    assert radii and max(radii) <= req["target_error_mm"]
    assert 3 * json.loads((sample_run / "lazma.json").read_text())["sigma_mm"] <= req["lazma_error_mm"]


def test_second_run_executes_no_stage(sample_run: Path):
    """Rerunning the real pipeline on an unchanged session skips every stage."""
    r = run_cli("run", str(sample_run.parent))
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("[")]
    assert lines and all("skipped: unchanged" in ln for ln in lines), "\n".join(lines)


def test_outputs_follow_the_spec(sample_run: Path):
    """Every output the spec names exists and carries format and session_id."""
    for rel in ["orientation.json", "registration.json", "targets.json", "lazma.json", "metrics.json",
                "run.json", "dem/dem.json", "dem/compare.json"]:
        d = json.loads((sample_run / rel).read_text())
        assert d["format"] == "stereo-session/1" and d["session_id"], rel
    for rel in ["colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt", "stereo_opencv.yaml",
                "dem/dem.tif", "dem/mesh.ply", "dem/ortho.png", "dem/manual_dem.tif", "dem/placement_3sigma.tif",
                "report.html",
                "marks/calibration/to_center/left.png.csv"]:
        assert (sample_run / rel).stat().st_size > 0, rel
    o = json.loads((sample_run / "orientation.json").read_text())
    for k in ["cameras", "left_to_right", "bsk_to_osk", "osk_to_left", "osk_to_right", "to_left_to_osk",
              "baseline_mm", "parameters", "rms_px", "n_observations", "n_rejected"]:
        assert k in o, k
    lz = json.loads((sample_run / "lazma.json").read_text())
    for k in ["image_shift_px", "offset_oskm_mm", "final_command", "sigma_mm"]:
        assert k in lz, k
    t = json.loads((sample_run / "targets.json").read_text())["targets"]
    for tid, rec in t.items():
        for k in ["xyz_bsk", "xyz_osk", "xyz_oskm", "cov_oskm", "command", "reachable", "source", "raw"]:
            assert k in rec, (tid, k)
