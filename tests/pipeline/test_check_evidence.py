"""A check record's evidence follows its result (issue 20): the text of a miss (what it suggests:
swapped, another session, set aside) is recorded on a warning or a refusal, never on a pass. Each
check is built by its pure function on both sides of its threshold; measured figures, thresholds and
results are those of the same inputs as before (only the text of a pass changed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.photogrammetry.checks import at_least, at_most, check_line
from pipeline.photogrammetry.geometry import Transform, rotvec_to_matrix
from pipeline.photogrammetry.lazma.combine import method_check
from pipeline.photogrammetry.lazma.consistency import (
    MarkPositions,
    changed_area_check,
    control_marks_check,
    reference_marks_check,
    reference_roi_check,
    same_view_check,
)
from pipeline.photogrammetry.lazma.locate import ControlPosition, PoseMatch, control_position_check
from pipeline.photogrammetry.slot_checks import (
    dot_fit,
    fit_sigma0,
    gzu_residual,
    image_fit,
    image_rms,
    pnp_fit,
    pose_checks,
    radial_miss,
    stereo_vs_nominal,
)

FILES = ["lazma/reference_left.png", "lazma/control_left.png"]


def _sides(ok, bad, *words: str) -> None:
    """``ok`` passes with no word of the miss in its evidence; ``bad`` does not pass and says them."""
    assert ok.result == "pass", ok
    assert bad.result in ("warn", "fail"), bad
    for w in words:
        assert w not in ok.evidence, (w, ok.evidence)
        assert w in bad.evidence, (w, bad.evidence)
    assert bad.evidence != ok.evidence


# --------------------------------------------------------------------------- the helpers


@pytest.mark.parametrize("make, good, bad", [(at_most, 1.0, 3.5), (at_least, 3.5, 1.0)])
def test_helpers_record_the_miss_text_only_when_not_passing(make, good, bad):
    kw = dict(compares="a against b", threshold=3.0, unit="mm", evidence="are the two swapped?")
    ok, miss = make("s.x", measured=good, **kw), make("s.x", measured=bad, **kw)
    assert ok.result == "pass" and ok.evidence == "" and miss.result == "fail"
    assert miss.evidence == "are the two swapped?" and "swapped" in check_line(miss)
    warn = make("s.x", measured=bad, refuse=False, **kw)
    assert warn.result == "warn" and warn.evidence == "are the two swapped?"
    said = make("s.x", measured=good, pass_evidence="the figure, beyond the noise", **kw)
    assert said.result == "pass" and said.evidence == "the figure, beyond the noise"
    assert make("s.x", measured=math.nan, pass_evidence="x", **kw).evidence == "are the two swapped?"


# --------------------------------------------------------------------------- calibration, registration


def _rig(deg: float = 0.0) -> Transform:
    return Transform(rotvec_to_matrix(np.radians([0.0, deg, 0.0])), np.array([-200.0, 0.0, 0.0]), "left", "right")


def test_pnp_fit():
    _sides(pnp_fit("calibration/a/left.png", 0.8, 40, True, 5.0),
           pnp_fit("calibration/a/left.png", 9.0, 40, True, 5.0), "do not fit one camera pose")


def test_stereo_vs_nominal():
    pl = Transform(rotvec_to_matrix(np.radians([10.0, -20.0, 5.0])), np.array([50.0, -30.0, 1500.0]),
                   "to_left", "left")
    ok = stereo_vs_nominal("to_left", "l.png", "r.png", pl, _rig(3.0) @ pl, _rig(), 30.0, 15.0)
    # the right camera at 2.7 x the baseline, turned 40 deg: every one of the three misses
    far = Transform(rotvec_to_matrix(np.radians([0.0, 40.0, 0.0])), np.array([-200.0, 500.0, 0.0]), "left",
                    "right")
    bad = stereo_vs_nominal("to_left", "l.png", "r.png", pl, far @ pl, _rig(), 30.0, 15.0)
    for o, b, w in zip(ok, bad, ("off its nominal direction", "off the nominal", "x the nominal one")):
        _sides(o, b, w)


def _rms(bad_sd: float | None) -> tuple[np.ndarray, list[str]]:
    rng = np.random.default_rng(0)
    idx = np.repeat(np.arange(6), 60)
    res = rng.normal(0, 0.035, (360, 2))
    if bad_sd is not None:
        res[idx >= 4] = rng.normal(0, bad_sd, (120, 2))
    return image_rms(res, idx, 6), [f"calibration/p{k // 2}/{'lr'[k % 2]}.png" for k in range(6)]


def test_dot_fit_and_image_fit():
    (good, imgs), (bad, _) = _rms(None), _rms(1.4)
    _sides(dot_fit(imgs, good, 0.02, 10.0, 4.0), dot_fit(imgs, bad, 0.02, 10.0, 4.0), "cannot explain")
    _sides(image_fit(imgs, good, 3.0)[4], image_fit(imgs, bad, 3.0)[4], "miss the adjusted rig")


def test_pose_checks():
    fs = ["registration/pose_03/left.png", "registration/pose_03/right.png"]
    ok = pose_checks("pose_03", fs, None, 0.4, 0.5, 3.0, 2.0, chi2=4.0, chi2_bound=20.0)
    bad = pose_checks("pose_03", fs, None, 5.0, 9.0, 3.0, 2.0, chi2=80.0, chi2_bound=20.0,
                      chi2_why="marks beyond their σ", behind=True)
    assert [c.name for c in ok] == [c.name for c in bad] and len(ok) == 3
    for o, b in zip(ok, bad):
        _sides(o, b, "set aside")
    assert "behind the cameras" in bad[1].evidence


def test_gzu_residual_radial_miss_fit_sigma0():
    _sides(gzu_residual(np.array([[1.0, 0.5, 0.2], [0.3, 1.2, 0.1]]), ["a", "b"], 20.0),
           gzu_residual(np.array([[300.0, 0, 0], [1.0, 0, 0]]), ["a", "b"], 20.0), "do not agree", "more than")
    _sides(radial_miss([400.0, 500.0], 1.0005, 0.5, ["a", "b"], 20.0),
           radial_miss([400.0, 500.0], 1.0, 105.0, ["a", "b"], 20.0), "more than", "two marks' ids swapped")
    _sides(fit_sigma0(1.1, 30, residuals_mm=[1.0, 2.0], poses=["a", "b"]),
           fit_sigma0(11.7, 30, residuals_mm=[1.0, 20.0], poses=["a", "b"]), "do not follow the commands")


# --------------------------------------------------------------------------- LAZMA


def _marks(e_mm: float) -> MarkPositions:
    return MarkPositions(["M1", "M2"], np.array([[e_mm, 0.0], [0.0, e_mm]]), 2.0)


def test_control_and_reference_marks():
    _sides(control_marks_check(_marks(0.2), _marks(0.2), 0.3, FILES),
           control_marks_check(_marks(10.0), _marks(0.2), 0.3, FILES), "mm from where", "swapped")
    _sides(reference_marks_check(_marks(0.2), 0.3, FILES), reference_marks_check(_marks(10.0), 0.3, FILES),
           "mm from where")


def test_reference_roi():
    rng = np.random.default_rng(0)
    ref = rng.uniform(110, 210, (80, 2))
    ctl = ref + np.array([40.0, 0.0])
    _sides(reference_roi_check(ref, ctl, [100, 100, 220, 220], 4.0, 2.0, FILES),
           reference_roi_check(ctl, ref, [100, 100, 220, 220], 4.0, 2.0, FILES), "outside lazma.gzu_roi_px",
           "swapped")


def _scene(seed: int, arm_at: int | None, noise_seed: int) -> np.ndarray:
    """A smooth 200 × 200 terrain (``seed`` turns its pattern) with its own noise (σ 0.002), and a
    bright 20 × 12 px 'arm' from column ``arm_at`` (None: stowed)."""
    y, x = np.mgrid[0:200, 0:200].astype(np.float64)
    img = 0.5 + 0.3 * np.sin(x / 7.0 + 2.0 * seed) * np.cos(y / 9.0 - seed)
    img += np.random.default_rng(noise_seed).normal(0, 0.002, img.shape)
    if arm_at is not None:
        img[80:100, arm_at:arm_at + 12] = 0.98
    return img.astype(np.float32)


def test_images_differ_and_same_view():
    bg, ref, ctl = _scene(0, None, 1), _scene(0, 90, 2), _scene(0, 96, 3)    # the arm moved by 6 px
    _sides(changed_area_check(ref, ctl, 2, 50.0, False, FILES),
           changed_area_check(ref, ref.copy(), 2, 50.0, False, FILES), "nowhere beyond the noise")
    _sides(same_view_check(ref, ctl, bg, FILES, "survey/left.png"),
           same_view_check(ref, _scene(1, 96, 3), bg, FILES, "survey/left.png"), "of another session")


def _m(name: str, e: tuple[float, float]) -> PoseMatch:
    return PoseMatch(name, np.array(e, float), 0.6, 0.6)


def test_control_position():
    ok = ControlPosition([_m("p1", (0.3, -0.2)), _m("p2", (-0.4, 0.1)), _m("p3", (0.1, 0.5))])
    off = ControlPosition([_m("p1", (10.3, -0.2)), _m("p2", (9.6, 0.1)), _m("p3", (10.1, 0.5))])
    _sides(control_position_check(ok, 0.8, False, FILES), control_position_check(off, 0.8, False, FILES),
           "another command")
    _sides(control_position_check(ok, 0.8, True, FILES), control_position_check(off, 0.8, True, FILES),
           "another command")


def test_method_check_keeps_its_figure_on_a_pass():
    """marks_vs_points' evidence is the figure itself (no suggestion): kept on a pass as on a warning."""
    a = {"offset_oskm_mm": [1.0, 2.0], "cov_offset_mm": np.eye(2) * 0.01}
    near = {"offset_oskm_mm": [1.05, 2.0], "cov_offset_mm": np.eye(2) * 0.01}
    far = {"offset_oskm_mm": [3.0, 2.0], "cov_offset_mm": np.eye(2) * 0.01}
    ok = method_check("align_lazma.marks_vs_points", "a against b", a, near, 3.0, FILES, "none")
    bad = method_check("align_lazma.marks_vs_points", "a against b", a, far, 3.0, FILES, "none")
    assert ok.result == "pass" and bad.result == "warn"
    assert ok.evidence.startswith("the offsets differ by (-0.05, 0.00) mm") and "(-2.00, 0.00) mm" in bad.evidence
