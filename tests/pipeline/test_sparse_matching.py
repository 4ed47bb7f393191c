"""The survey check's descriptor matching (pipeline.photogrammetry.survey_checks) against OpenCV's
brute-force matcher, which it replaces: the same mutual, ratio-tested pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.photogrammetry.survey_checks import _mutual_ratio_matches


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mutual_ratio_matches_are_bfmatchers(seed):
    """SIFT-like descriptors (integers 0–255, 128-D): 300 of the right image's are noisy copies of
    left ones, 900 are unrelated; the pairs equal those of ``BFMatcher(NORM_L2)``'s ``knnMatch(k=2)``
    + ratio test + reverse ``match``, in the same order."""
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 120, (1000, 128)).astype(np.float32)
    right = np.concatenate([left[rng.choice(1000, 300, replace=False)] + rng.normal(0, 8, (300, 128)),
                            rng.integers(0, 120, (900, 128))]).clip(0, 255).round().astype(np.float32)
    right = right[rng.permutation(len(right))]
    bf = cv2.BFMatcher(cv2.NORM_L2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(right, left)}
    want = [(m.queryIdx, m.trainIdx) for m, n in bf.knnMatch(left, right, k=2)
            if m.distance < 0.8 * n.distance and back.get(m.trainIdx) == m.queryIdx]
    i, j = _mutual_ratio_matches(left, right, 0.8)
    assert len(want) >= 250
    assert list(zip(i.tolist(), j.tolist())) == want
