"""align_lazma.reference_roi on point sets of known geometry: the GZU's points inside the box in
the reference image and moved by the motion in the control image; the arm's points beside it,
outside the box in both (taken for top-face points at a small motion, lazma_offset_small_768)."""

from __future__ import annotations

import numpy as np

from pipeline.photogrammetry.lazma.consistency import reference_roi_check

FILES = ("lazma/reference_left.png", "lazma/control_left.png")
ROI = [100, 100, 220, 220]
PPM = 2.0  # px per mm on the top face


def _points(motion_mm: float, n_arm: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gzu = rng.uniform(110, 210, (80, 2))
    arm = np.column_stack([rng.uniform(300, 340, n_arm), rng.uniform(120, 200, n_arm)])
    ref = np.vstack([gzu, arm])
    return ref, ref + np.array([motion_mm * PPM, 0.0])


def test_small_motion_with_the_arm_beside_passes():
    ref, ctl = _points(1.8, 30)
    c = reference_roi_check(ref, ctl, ROI, 4.0, PPM, FILES)
    assert c.result == "pass" and c.measured <= 0.5, c


def test_arm_points_alone_would_refuse():
    """Without the restriction (every point judged), the arm's points outside the box fail it: the
    restriction is what passes the case above."""
    ref, ctl = _points(1.8, 30)
    c = reference_roi_check(ref, ctl, ROI, 4.0, PPM, FILES, min_near=1.01)
    assert c.result == "fail" and c.measured > 30, c


def test_swapped_pair_refused():
    """Reference and control exchanged at a 20 mm motion: the 'reference' points lie up to 20 mm
    outside the box, and the evidence asks whether the two are swapped."""
    ref, ctl = _points(20.0, 30)
    c = reference_roi_check(ctl, ref, ROI, 4.0, PPM, FILES)
    assert c.result == "fail" and 5 < c.measured <= 20.5 and "swapped" in c.evidence, c


def test_box_of_another_image_refused():
    """A box where the GZU is in neither image: judged on all points, refused."""
    ref, ctl = _points(5.0, 0)
    c = reference_roi_check(ref, ctl, [400, 400, 520, 520], 4.0, PPM, FILES)
    assert c.result == "fail" and c.measured > 50, c
    assert c.files == [*FILES, "session.yaml: lazma.gzu_roi_px"] and "is gzu_roi_px of this reference image?" in c.evidence
