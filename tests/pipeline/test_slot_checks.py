"""The slot checks of the calibration and registration images (issue 20): pure functions on
synthetic inputs (pixels, transforms, residuals), each against the record it must return."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.common.errors import InputFileError
from pipeline.photogrammetry.checks import enforce
from pipeline.photogrammetry.geometry import Transform, rotvec_to_matrix
from pipeline.photogrammetry.slot_checks import (
    distinct_images,
    dot_fit,
    gzu_residual,
    image_fit,
    image_rms,
    pixel_digest,
    pose_checks,
    stereo_row,
    stereo_vs_nominal,
)


def _img(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (32, 40), dtype=np.uint8)


def test_distinct_images_passes_different_pixels():
    """Every slot with its own pixels: pass, 0 duplicates."""
    c = distinct_images({f"calibration/p{k}/left.png": pixel_digest(_img(k)) for k in range(4)}, "detect_marks")
    assert c.result == "pass" and c.measured == 0 and c.name == "detect_marks.distinct_images"


def test_distinct_images_refuses_a_copy_naming_both_slots():
    """The same pixels in two slots: fail, both files named, and enforce raises naming them."""
    d = {"calibration/a/left.png": pixel_digest(_img(1)), "calibration/a/right.png": pixel_digest(_img(1)),
         "registration/pose_01/left.png": pixel_digest(_img(2))}
    c = distinct_images(d, "detect_marks")
    assert c.result == "fail" and c.measured == 1
    assert c.files == ["calibration/a/left.png", "calibration/a/right.png"]
    with pytest.raises(InputFileError) as ei:
        enforce([c])
    assert ei.value.where == "calibration/a/left.png, calibration/a/right.png"
    assert "same image in two slots" in ei.value.what


def test_pixel_digest_sees_pixels_not_encoding():
    """Equal pixels give equal digests; one changed pixel or another dtype gives another."""
    a = _img(3)
    b = a.copy()
    b[5, 5] ^= 1
    assert pixel_digest(a) == pixel_digest(a.copy())
    assert pixel_digest(a) != pixel_digest(b)
    assert pixel_digest(a) != pixel_digest(a.astype(np.uint16))


def _rig(deg: float = 0.0) -> Transform:
    return Transform(rotvec_to_matrix(np.radians([0.0, deg, 0.0])), np.array([-200.0, 0.0, 0.0]), "left", "right")


def _position(l2r: Transform) -> tuple[Transform, Transform]:
    """A test-object pose in front of the left camera and the right camera's pose through ``l2r``."""
    pos_to_left = Transform(rotvec_to_matrix(np.radians([10.0, -20.0, 5.0])), np.array([50.0, -30.0, 1500.0]),
                            "to_left", "left")
    return pos_to_left, l2r @ pos_to_left


def test_stereo_vs_nominal_passes_the_nominal_rig_and_a_few_degrees_off():
    """A position seen by a rig 3 deg off the nominal: the three checks pass."""
    pl, pr = _position(_rig(3.0))
    cs = stereo_vs_nominal("to_left", "l.png", "r.png", pl, pr, _rig(), 30.0, 15.0)
    assert [c.result for c in cs] == ["pass"] * 3
    assert cs[1].measured == pytest.approx(3.0, abs=1e-6)


def test_stereo_vs_nominal_refuses_left_right_swapped():
    """Left and right images swapped: the right camera is 180 deg off its nominal side, refused
    naming both images and suggesting the swap."""
    pl, pr = _position(_rig())
    as_left = Transform(pr.R, pr.t, "to_left", "left")      # the right camera's view in the left slot
    as_right = Transform(pl.R, pl.t, "to_left", "right")
    cs = stereo_vs_nominal("to_left", "calibration/to_left/left.png", "calibration/to_left/right.png",
                           as_left, as_right, _rig(), 30.0, 15.0)
    assert cs[0].result == "fail" and cs[0].measured == pytest.approx(180.0, abs=1e-3)
    with pytest.raises(InputFileError) as ei:
        enforce(cs)
    assert ei.value.where == "calibration/to_left/left.png, calibration/to_left/right.png"
    assert "swapped" in ei.value.what


def test_stereo_row_compares_with_nominal_and_adjusted():
    """The report's row: against the nominal rig and against the adjusted one, separately."""
    pl, pr = _position(_rig(4.0))
    row = stereo_row("to_left", pl, pr, _rig(), _rig(4.0))
    assert row["rel_rotation_vs_nominal_deg"] == pytest.approx(4.0, abs=1e-6)
    assert row["rel_rotation_vs_adjusted_deg"] == pytest.approx(0.0, abs=1e-6)


def _residuals(bad_sd: float | None) -> tuple[np.ndarray, list[str]]:
    """Residuals of six images (three positions) at 0.035 px per coordinate; image 4 at ``bad_sd``."""
    rng = np.random.default_rng(0)
    n = 60
    idx = np.repeat(np.arange(6), n)
    res = rng.normal(0, 0.035, (6 * n, 2))
    if bad_sd is not None:
        res[idx >= 4] = rng.normal(0, bad_sd, (2 * n, 2))
    return image_rms(res, idx, 6), [f"calibration/p{k // 2}/{'lr'[k % 2]}.png" for k in range(6)]


def test_dot_fit_passes_residuals_at_the_detection_sigma():
    """Residuals at 0.035 px per coordinate, detector σ 0.02 px: ~1.75 x σ, pass."""
    rms, imgs = _residuals(None)
    c = dot_fit(imgs, rms, 0.02, 10.0, 4.0)
    assert c.result == "pass" and 1.5 < c.measured < 2.0


def test_dot_fit_refuses_naming_the_worst_position():
    """One position's images at 1.4 px (an image the rig cannot explain): refused, naming that
    position's two images; the per-image records warn on those two only."""
    rms, imgs = _residuals(1.4)
    c = dot_fit(imgs, rms, 0.02, 10.0, 4.0)
    assert c.result == "fail" and c.files == ["calibration/p2/l.png", "calibration/p2/r.png"]
    with pytest.raises(InputFileError) as ei:
        enforce([c])
    assert ei.value.where == "calibration/p2/l.png, calibration/p2/r.png"
    assert [x.result for x in image_fit(imgs, rms, 3.0)] == ["pass"] * 4 + ["warn"] * 2


def test_pose_checks_set_a_pose_aside_never_refuse():
    """A pose whose rays miss by 9 px: a warning (set aside), not a failure; a missing mark likewise."""
    cs = pose_checks("pose_03", ["registration/pose_03/left.png", "registration/pose_03/right.png"], None,
                     0.4, 9.0, 3.0, 2.0)
    assert {c.name: c.result for c in cs} == {"register_arm.ray_gap.pose_03": "warn",
                                               "register_arm.marks_shape.pose_03": "pass"}
    enforce(cs)     # nothing refused
    miss = pose_checks("pose_01", ["l", "r"], "mark M2 missing in the left image", None, None, 3.0, 2.0)
    assert miss[0].result == "warn" and "M2 missing" in miss[0].evidence


def test_gzu_residual_refuses_images_and_commands_that_disagree():
    """Residuals of hundreds of mm (poses swapped): refused naming the poses and the commands."""
    ok = gzu_residual(np.array([[1.0, 0.5, 0.2], [0.3, 1.2, 0.1], [0.5, 0.5, 0.5]]), ["a", "b", "c"], 20.0)
    assert ok.result == "pass"
    bad = gzu_residual(np.array([[300.0, 0, 0], [1.0, 0, 0], [0, 200.0, 0]]), ["a", "b", "c"], 20.0)
    with pytest.raises(InputFileError) as ei:
        enforce([bad])
    assert ei.value.where.startswith("registration.poses") and "a 300 mm" in ei.value.what
