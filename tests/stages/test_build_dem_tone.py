"""Survey cameras whose brightness scales differ (gain, gamma): build_dem puts the right image
on the left one's tone scale before matching (``dem.dense.tone_curve``), so the DEM of such a pair
is as complete and as accurate as that of a matched pair; a matched pair is left as it is."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

import stages.build_dem as build_dem
from pipeline.photogrammetry.dem.dense import TONE_MISMATCH_MAX, match_brightness, tone_curve, tone_mismatch
from pipeline.qa.evaluate import score_dem
from tests.stages.test_build_dem import dem_run, dem_score, make_ctx  # noqa: F401 (fixtures)


def _regraded(img: np.ndarray, gain: float, gamma: float) -> np.ndarray:
    top = float(np.iinfo(img.dtype).max)
    return np.clip(np.rint(top * gain * np.power(img / top, gamma)), 0, top).astype(img.dtype)


def test_tone_curve_undoes_a_gain_and_gamma():
    """A textured image against itself at gain 0.55 and gamma 1.3: the mismatch far above
    TONE_MISMATCH_MAX, the mapped image within 1 % of the range of the original; against itself
    the mismatch 0."""
    rng = np.random.default_rng(3)
    ref = cv2.GaussianBlur(rng.random((300, 300)).astype(np.float32), (0, 0), 2.0)
    ref = (ref - ref.min()) / (ref.max() - ref.min())
    img = (0.55 * np.power(ref, 1.3)).astype(np.float32)
    valid = np.ones(ref.shape, bool)
    curve = tone_curve(img, ref, valid, valid)
    assert tone_mismatch(curve) > 4 * TONE_MISMATCH_MAX
    assert float(np.median(np.abs(match_brightness(img, curve) - ref))) < 0.01
    assert tone_mismatch(tone_curve(ref, ref, valid, valid)) < 1e-6
    assert tone_curve(img, ref, valid & False, valid) is None


def test_dem_of_a_dimmer_right_camera(dem_run, dem_score, tmp_path: Path):  # noqa: F811
    """bench_small with the right survey image at gain 0.55 and gamma 1.3 (true geometry): the
    tone is matched and the DEM's completeness and RMSE stay those of the pair as rendered
    (measured on the whole session: completeness 0.32 and RMSE 4.30 mm before the matching,
    0.98 and 1.73 mm with it; the pair as rendered 0.98, 1.65 mm)."""
    out0, _, session = dem_run
    root = tmp_path / "s"
    shutil.copytree(session.root, root, ignore=shutil.ignore_patterns("calibration", "registration", "lazma", "out"))
    right = root / "survey" / "right.png"
    cv2.imwrite(str(right), _regraded(cv2.imread(str(right), cv2.IMREAD_UNCHANGED), 0.55, 1.3))
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    out = tmp_path / "out"
    build_dem.run(make_ctx(replace(session, root=root), geom, out))
    stats = json.loads((out / "dem" / "dem.json").read_text())["stats"]
    assert stats["right_tone_matched"] and stats["right_tone_mismatch"] > 4 * TONE_MISMATCH_MAX
    truth = json.loads((root / "truth" / "truth.json").read_text())
    score = score_dem(out, root / "truth", truth)
    assert score["completeness"] >= dem_score["completeness"] - 0.02, (score, dem_score)
    assert score["rmse_mm"] <= 1.15 * dem_score["rmse_mm"], (score, dem_score)
    as_rendered = json.loads((out0 / "dem" / "dem.json").read_text())["stats"]
    assert not as_rendered["right_tone_matched"] and as_rendered["right_tone_mismatch"] < TONE_MISMATCH_MAX / 2
