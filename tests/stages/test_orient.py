"""Stage orient on bench_small: accuracy against the simulator's truth, honest σ, the
OpenCV cross-check, COLMAP / FileStorage read-back, and refusals of bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.photogrammetry.geometry import Transform, rotation_angle_deg
from pipeline.photogrammetry.rig import RIG_STATE_NAMES, load_rig, rig_state_covariance
from tests.conftest import run_cli


@pytest.fixture(scope="session")
def est_truth(oriented: Path) -> tuple[dict, dict]:
    est = json.loads((oriented / "out" / "orientation.json").read_text())
    truth = json.loads((oriented / "truth" / "truth.json").read_text())
    return est, truth


def _T(d: dict, src: str, dst: str) -> Transform:
    return Transform(np.asarray(d["R"]), np.asarray(d["t"]), src, dst)


def _errors(est: dict, truth: dict) -> dict[str, float]:
    out = {}
    for side in ("left", "right"):
        c, t = est["cameras"][side], truth["cameras"][side]
        out[f"{side}.focal"] = max(abs(c["fx"] - t["fx"]), abs(c["fy"] - t["fy"]))
        out[f"{side}.pp"] = float(np.hypot(c["cx"] - t["cx"], c["cy"] - t["cy"]))
    le, lt = _T(est["left_to_right"], "left", "right"), _T(truth["left_to_right"], "left", "right")
    out["baseline"] = abs(np.linalg.norm(le.t) - np.linalg.norm(lt.t))
    out["rotation"] = rotation_angle_deg(le.R @ lt.R.T)
    return out


def test_orientation_accuracy(est_truth):
    """At 1024² (half the bench resolution; bounds 2–3× the bench figures): focal ≤ 0.5 px,
    principal point ≤ 0.6 px, baseline ≤ 0.08 mm, relative rotation ≤ 0.03°, camera
    centres in OSK ≤ 0.4 mm, outer positions ≤ 0.3 mm."""
    est, truth = est_truth
    e = _errors(est, truth)
    assert e["left.focal"] <= 0.5 and e["right.focal"] <= 0.5, e
    assert e["left.pp"] <= 0.6 and e["right.pp"] <= 0.6, e
    assert e["baseline"] <= 0.08, e
    assert e["rotation"] <= 0.03, e
    for side in ("left", "right"):
        ce = _T(est[f"osk_to_{side}"], "osk", side).src_origin_from_dst()
        ct = _T(truth[f"osk_to_{side}"], "osk", side).src_origin_from_dst()
        assert np.linalg.norm(ce - ct) <= 0.4
    for p in ("to_left", "to_right"):
        assert np.linalg.norm(np.subtract(est[f"{p}_to_osk"]["t"], truth[f"{p}_to_osk"]["t"])) <= 0.3


def test_sigmas_honest(est_truth):
    """Normalized errors (error / σ, σ scaled by σ0) of fx, fy, cx, cy and the baseline:
    RMS in [0.3, 2.5], none beyond 4.5."""
    est, truth = est_truth
    rc = np.asarray(est["rig_covariance"]["matrix"])
    names = est["rig_covariance"]["names"]
    z = []
    for side in ("left", "right"):
        for n in ("fx", "fy", "cx", "cy"):
            k = names.index(f"{side}.{n}")
            z.append((est["cameras"][side][n] - truth["cameras"][side][n]) / np.sqrt(rc[k, k]))
    b = next(p for p in est["parameters"] if p["name"] == "baseline_mm")
    z.append((est["baseline_mm"] - np.linalg.norm(truth["left_to_right"]["t"])) / b["sigma"])
    z = np.array(z)
    assert 0.3 <= np.sqrt(np.mean(z ** 2)) <= 2.5, z
    assert np.abs(z).max() <= 4.5, z


def test_orientation_json_contract(est_truth, oriented):
    """orientation.json has the spec's keys, parameters with σ, a covariance and the 30×30 rig
    covariance that pipeline.photogrammetry.rig reads; BSK follows the spec's definition."""
    est, _ = est_truth
    for k in ("cameras", "left_to_right", "bsk_to_osk", "osk_to_left", "osk_to_right", "to_left_to_osk",
              "to_center_to_osk", "to_right_to_osk", "baseline_mm", "parameters", "rms_px", "n_observations",
              "n_rejected", "covariance", "image_size", "sigma0", "per_image"):
        assert k in est, k
    assert len(est["parameters"]) >= 24 and all(p["sigma"] > 0 for p in est["parameters"])
    cov = np.asarray(est["covariance"]["matrix"])
    assert cov.shape == (len(est["parameters"]),) * 2
    rig = load_rig(oriented / "out" / "orientation.json")
    rc = rig_state_covariance(rig)
    assert rc.shape == (len(RIG_STATE_NAMES),) * 2
    l2r = rig.left_to_right
    c = l2r.src_origin_from_dst()
    x_bsk = rig.bsk_to_osk.inverse().apply(rig.osk_to_left.inverse().apply(c)) - \
        rig.bsk_to_osk.inverse().apply(rig.osk_to_left.inverse().apply(np.zeros(3)))
    assert np.allclose(x_bsk / np.linalg.norm(x_bsk), [1, 0, 0], atol=1e-9)
    assert abs(np.linalg.norm(c) - est["baseline_mm"]) < 1e-6


def test_better_than_or_equal_to_opencv(est_truth):
    """The cv2.stereoCalibrate cross-check on the same detections is written; our errors are
    no worse than 1.5× its errors (plus a small floor) on every figure."""
    est, truth = est_truth
    cv = est["x_opencv_crosscheck"]
    ours, theirs = _errors(est, truth), _errors(cv, truth)
    floor = {"left.focal": 0.05, "right.focal": 0.05, "left.pp": 0.05, "right.pp": 0.05, "baseline": 0.01,
             "rotation": 0.002}
    for k in ours:
        assert ours[k] <= 1.5 * theirs[k] + floor[k], (k, ours[k], theirs[k])


def test_colmap_reads_back(est_truth, oriented):
    """pycolmap reads colmap/ with the same camera parameters (+0.5 pixel convention) and one
    image per calibration image."""
    import pycolmap
    est, _ = est_truth
    rec = pycolmap.Reconstruction(str(oriented / "out" / "colmap"))
    assert rec.num_images() == 6 and rec.num_points3D() > 500
    cams = {c.camera_id: c for c in rec.cameras.values()}
    for cid, side in ((1, "left"), (2, "right")):
        c, e = cams[cid], est["cameras"][side]
        assert np.allclose(c.params[:4], [e["fx"], e["fy"], e["cx"] + 0.5, e["cy"] + 0.5])
        assert np.allclose(c.params[4:8], e["dist"][:4])
    for im in rec.images.values():
        side = "left" if im.name.endswith("left.png") else "right"
        T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        assert np.allclose(T.matrix()[:, 3], est[f"osk_to_{side}"]["t"], atol=1e-6)


def test_stereo_yaml_reads_back(est_truth, oriented):
    """cv2.FileStorage reads stereo_opencv.yaml with K1, D1, K2, D2, R, T, image_size."""
    est, _ = est_truth
    fs = cv2.FileStorage(str(oriented / "out" / "stereo_opencv.yaml"), cv2.FILE_STORAGE_READ)
    K1, T, R = fs.getNode("K1").mat(), fs.getNode("T").mat(), fs.getNode("R").mat()
    D2, size = fs.getNode("D2").mat(), fs.getNode("image_size").mat()
    fs.release()
    assert np.isclose(K1[0, 0], est["cameras"]["left"]["fx"]) and np.isclose(K1[1, 2], est["cameras"]["left"]["cy"])
    assert np.allclose(T.ravel(), est["left_to_right"]["t"]) and np.allclose(R, est["left_to_right"]["R"])
    assert np.allclose(D2.ravel(), est["cameras"]["right"]["dist"])
    assert list(size.ravel()) == est["image_size"]


def test_residuals_csv(oriented):
    """orientation_residuals.csv lists every observation with its status; rejected ones say why."""
    import csv
    with open(oriented / "out" / "orientation_residuals.csv") as fh:
        rows = list(csv.DictReader(fh))
    est = json.loads((oriented / "out" / "orientation.json").read_text())
    assert len(rows) == est["n_observations"] + est["n_rejected"]
    assert all(r["reason"] for r in rows if r["status"] == "rejected")


# --------------------------------------------------------------------------- bad input


def _bad_copy(src: Path, dst: Path) -> Path:
    """A copy of the session without out/ and truth/, and with its first three registration poses
    only: each bad input here is in the calibration, and three poses (the fewest the manifest
    allows) leave detect_marks 12 images to read before orient instead of 18."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("out", "truth"))
    m = yaml.safe_load((dst / "session.yaml").read_text())
    for pose in m["registration"]["poses"][3:]:
        shutil.rmtree(dst / "registration" / pose["name"])
    m["registration"]["poses"] = m["registration"]["poses"][:3]
    (dst / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return dst


def _fails_naming(session: Path, name: str) -> str:
    r = run_cli("run", str(session), "--until", "orient")
    line = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2, r.stderr[-2000:]
    assert line.startswith("error: ") and name in line, line
    assert "Traceback" not in r.stderr
    return line


def test_swapped_left_right_fails(bench_small_session, tmp_path):
    """Left and right images swapped at one position → exit 2 naming that position's image."""
    s = _bad_copy(bench_small_session, tmp_path / "swap")
    d = s / "calibration" / "to_left"
    (d / "left.png").rename(d / "tmp.png")
    (d / "right.png").rename(d / "left.png")
    (d / "tmp.png").rename(d / "right.png")
    line = _fails_naming(s, "calibration/to_left/")
    assert "swapped" in line


def test_position_without_markers_fails(bench_small_session, tmp_path):
    """A calibration image without the test object → exit 2 naming the image."""
    s = _bad_copy(bench_small_session, tmp_path / "blank")
    p = s / "calibration" / "to_right" / "right.png"
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), cv2.GaussianBlur(img, (0, 0), 25))
    line = _fails_naming(s, "calibration/to_right/right.png")
    assert "marker" in line


def test_board_never_seen_fails(bench_small_session, tmp_path):
    """The manifest names markers no image shows for one board → exit 2 naming the board."""
    s = _bad_copy(bench_small_session, tmp_path / "board")
    m = yaml.safe_load((s / "session.yaml").read_text())
    for mk in m["test_object"]["boards"][2]["aruco"]["markers"]:
        mk["id"] += 20
    (s / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    _fails_naming(s, m["test_object"]["boards"][2]["name"])


def test_wrong_test_object_fails(bench_small_session, tmp_path):
    """Images of another test object (the manifest's dot pitch differs) → exit 2, not a
    diverged solution."""
    s = _bad_copy(bench_small_session, tmp_path / "object")
    m = yaml.safe_load((s / "session.yaml").read_text())
    for b in m["test_object"]["boards"]:
        b["dots"]["pitch_mm"] = 40.0
        b["dots"]["count"] = [c + 2 for c in b["dots"]["count"]]
    (s / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    _fails_naming(s, "calibration/")
