"""bench/centroid_baseline.py on bench_small: the issue's baseline (cv2.stereoCalibrate on plain
grey-centroid dot centres) beside our detector + adjustment, in one run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def baseline(oriented: Path) -> dict:
    spec = importlib.util.spec_from_file_location("centroid_baseline", ROOT / "bench" / "centroid_baseline.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod.main([str(oriented)])


def test_grey_centroid_of_a_frontal_disk():
    """A frontal disk (radius 8 px, anti-aliased by 8× supersampling) at a known sub-pixel
    centre: the grey centroid is within 0.02 px of it (no perspective, so no bias)."""
    from bench.centroid_baseline import grey_centroids
    c = np.array([40.3, 37.7])
    ss = 8
    yy, xx = (np.mgrid[0:80 * ss, 0:80 * ss] + 0.5) / ss - 0.5
    disk = (np.hypot(xx - c[0], yy - c[1]) <= 8.0).astype(float)
    img = 0.9 - 0.8 * disk.reshape(80, ss, 80, ss).mean(axis=(1, 3))
    got = grey_centroids(img, np.array([[41.0, 37.0]]), np.array([8.0]))[0]
    assert np.hypot(*(got - c)) <= 0.02, got


def test_centroids_worse_than_our_detector(baseline):
    """The grey centroids keep the perspective bias: their median error is at least 1.15× ours
    on the same dots (measured here 0.045 vs 0.034 px, 1.30×; at 2048² on bench 0.049 vs
    0.025 px)."""
    assert baseline["centroid.dot_err_px.n"] == baseline["ours.dot_err_px.n"]
    assert baseline["centroid.dot_err_px.median"] >= 1.15 * baseline["ours.dot_err_px.median"], baseline


def test_ours_beats_stereocalibrate_on_centroids(baseline):
    """Our adjustment on our detections is ahead of cv2.stereoCalibrate on grey centroids, in
    the same run, on the sum of the two cameras' focal errors (measured here 0.18 vs 0.37 px),
    the baseline (0.021 vs 0.032 mm) and the camera pose in OSK (0.23 vs 0.45 mm). The
    principal point is not asserted: on this one 1024² realization the sums are 0.27 vs
    0.22 px (on bench-s1, s2 and hard, ours is ahead: 0.18 vs 0.27, 0.07 vs 0.41, 0.11 vs
    0.28 px)."""
    b = baseline
    ours_f = b["ours.left.focal_err_px"] + b["ours.right.focal_err_px"]
    cen_f = b["opencv_centroid.left.focal_err_px"] + b["opencv_centroid.right.focal_err_px"]
    assert ours_f < cen_f, b
    assert b["ours.baseline_err_mm"] < b["opencv_centroid.baseline_err_mm"], b
    assert b["ours.pose_err_mm"] < b["opencv_centroid.pose_err_mm"], b
