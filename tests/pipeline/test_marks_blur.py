"""Dot detection that survives blur: seeds snapped to the dark blobs (pipeline.photogrammetry.marks.snap_homography).

A homography from one small blurred marker predicts the dots around it pixels off; the seeds
are found again as dark blobs and the homography refit, so boards seen through one marker
still yield their dots, at the usual accuracy.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.photogrammetry.marks import dark_blob_centres
from tests.conftest import run_cli, working_copy


def test_dark_blob_centres_find_blurred_dots_from_far_predictions():
    rng = np.random.default_rng(3)
    img = np.full((240, 320), 0.85, np.float32)
    true = np.array([[60.3 + 50 * i, 50.7 + 45 * j] for i in range(5) for j in range(4)])
    for x, y in true:  # anti-aliased discs, radius 6 px, 8 sub-pixel bits
        cv2.circle(img, (int(round(x * 256)), int(round(y * 256))), 6 * 256, 0.05, -1, cv2.LINE_AA, 8)
    img = cv2.GaussianBlur(img, (0, 0), 1.3) + rng.normal(0, 0.01, img.shape).astype(np.float32)
    pred = true + rng.uniform(-9, 9, true.shape)  # predictions up to 9 px off (pitch ~45-50 px)
    got = dark_blob_centres(img, pred, np.full(len(pred), 18.0), 6.0)
    err = np.linalg.norm(got - true, axis=1)
    assert np.all(np.isfinite(err)) and np.max(err) < 0.2
    blank = np.full_like(img, 0.85)
    assert np.all(np.isnan(dark_blob_centres(blank, pred[:3], np.full(3, 18.0), 6.0)))


def test_boards_found_in_blurred_calibration_images(bench_small_session: Path):
    """bench_small with its calibration images blurred by σ = 0.9 px more (σ ≈ 1.1 px in all):
    before the seed snapping, 'back' and 'side' were lost in most images and orient failed;
    'floor', whose markers ArUco then finds in one image of six, is placed through the other
    boards (pipeline.photogrammetry.marks.object_pose / predict_board). All 18 board views are found."""
    work = working_copy(bench_small_session, "blurred_bench_small")
    stamp = work / ".blurred"
    if not stamp.exists():
        for f in sorted((work / "calibration").rglob("*.png")):
            im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float64)
            cv2.imwrite(str(f), np.clip(np.rint(cv2.GaussianBlur(im, (0, 0), 0.9)), 0, 255).astype(np.uint8))
        stamp.write_text("calibration images blurred, sigma 0.9 px\n")
    r = run_cli("run", str(work), "--until", "orient")
    assert r.returncode == 0, r.stderr
    det = json.loads((work / "out" / "detections.json").read_text())
    cal = {k: im for k, im in det["images"].items() if k.startswith("calibration/")}
    accepted = {k: [b for b, v in im["boards"].items() if v["accepted"]] for k, im in cal.items()}
    assert len(cal) == 6
    assert all(len(b) == 3 for b in accepted.values()), accepted
    from pipeline.qa.evaluate import score_marks
    m = score_marks(work / "out", work / "truth")
    assert m["dot_err_px.median"] < 0.045 and m["dot_err_px.p99"] < 0.13, m


def test_shadowed_arm_mark_found_again():
    """A shadow edge across an arm mark's corner hides it from ArUco; the brightened retry finds
    it (only while another mark of the arm is in view)."""
    from pipeline.photogrammetry.marks import ArmMarkModel, detect_aruco, retry_shadowed_marks
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    f = np.full((300, 400), 150, np.float32)
    for k, x in enumerate((60, 230)):
        pad = np.full((80, 80), 230, np.uint8)
        pad[10:70, 10:70] = cv2.aruco.generateImageMarker(d, 40 + k, 60)
        f[100:180, x:x + 80] = pad
    yy, xx = np.mgrid[0:300, 0:400]
    f = np.where(((xx - 230) + (yy - 100) < 45) & (xx >= 230), f * 0.12, f)  # the shadow of a plate
    img = np.clip(cv2.GaussianBlur(f, (0, 0), 0.8) + np.random.default_rng(1).normal(0, 1.0, f.shape),
                  0, 255).astype(np.uint8)
    arms = [ArmMarkModel("M1", 40, "DICT_4X4_50", 36.0), ArmMarkModel("M2", 41, "DICT_4X4_50", 36.0)]
    hits = detect_aruco(img, ["DICT_4X4_50"])
    assert sorted(h.id for h in hits) == [40]
    again = retry_shadowed_marks(img, hits, arms)
    assert [h.id for h in again] == [41]
    c = again[0].corners.mean(axis=0)
    assert np.hypot(c[0] - 269.5, c[1] - 139.5) < 1.0  # the marker's centre (pixel-centre convention)
    assert retry_shadowed_marks(img, [], arms) == []  # no arm in view: no retry


def _blurred_markers(cell_px: float, sigma_px: float, ids: tuple[int, ...]) -> np.ndarray:
    """Three DICT_4X4_50 markers of ``cell_px`` px per cell on white, blurred by ``sigma_px``, with noise."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = np.full((200, 400), 255, np.uint8)
    n = int(round(6 * cell_px))
    for k, mid in enumerate(ids):
        m = cv2.resize(cv2.aruco.generateImageMarker(d, mid, n * 8, borderBits=1), (n, n),
                       interpolation=cv2.INTER_AREA)
        img[80:80 + n, 60 + k * 110:60 + k * 110 + n] = m
    b = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma_px)
    return np.clip(b + np.random.default_rng(0).normal(0, 2, b.shape), 0, 255).astype(np.uint8)


def test_blurred_markers_found_again_in_a_sharpened_copy():
    """At 3 px per cell and a 1.6 px PSF ArUco finds none of three markers; the unsharp-masked copy
    finds two of them (measured: ids 3 and 11), only ids that were expected, at their true place."""
    from pipeline.photogrammetry.marks import detect_aruco, retry_blurred_markers
    img = _blurred_markers(3.0, 1.6, (3, 7, 11))
    hits = detect_aruco(img, ["DICT_4X4_50"])
    again = retry_blurred_markers(img, hits, {("DICT_4X4_50", 3), ("DICT_4X4_50", 7), ("DICT_4X4_50", 11)})
    assert not hits and len(again) >= 2 and {h.id for h in again} <= {3, 7, 11}
    for h in again:
        k = (3, 7, 11).index(h.id)
        centre = np.array([60 + k * 110 + 9 - 0.5, 80 + 9 - 0.5])
        assert np.linalg.norm(h.corners.mean(axis=0) - centre) < 1.0
    # an id the manifest does not name is never taken from the sharpened copy
    assert [h.id for h in retry_blurred_markers(img, hits, {("DICT_4X4_50", 3)})] == [3]
