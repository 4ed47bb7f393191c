"""The survey check's descriptor matching (pipeline.photogrammetry.survey_checks) against OpenCV's
brute-force matcher, which it replaces: the same mutual, ratio-tested pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.photogrammetry.survey_checks import PairParams, _features, _mutual_ratio_matches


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


def _blobs(n: int = 1024, step: int = 96, sigma: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """An (n, n) float image of Gaussian dots on a grey ground, and the dots' centres (N, 2) px."""
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    img = np.full((n, n), 0.2, np.float32)
    centres = [(cx, cy) for cy in range(60, n - 40, step) for cx in range(60, n - 40, step)]
    for cx, cy in centres:
        img += 0.6 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma ** 2))
    return img, np.array(centres, float)


def test_features_at_a_scale_that_does_not_divide_the_side():
    """A scale of 3 (the pair check's on a 1536² image, 512 px at most; on 1024² at 384 px). Its features'
    positions mapped back to full resolution keep the image's scale: a dot's feature is displaced by
    the same amount (SIFT's own offset, common to both images of a pair) at the near and far sides
    (within 0.3 px; a resize to 341 px of the whole 1024 px side puts them 0.8 px apart). A blank image
    has no feature (that resize left rounding unevenness that the 8-bit stretch made into thousands)."""
    assert int(np.ceil(1536 / PairParams().max_side)) == 3
    img, centres = _blobs()
    uv, _ = _features(img, 3, 2000)
    d = np.linalg.norm(uv[None] - centres[:, None], axis=2)
    dx = uv[d.argmin(1), 0] - centres[:, 0]
    assert d.min(1).max() < 3.0                        # every dot found
    near, far = np.median(dx[centres[:, 0] < 300]), np.median(dx[centres[:, 0] > 700])
    assert abs(far - near) < 0.3, (near, far)
    uv0, desc = _features(np.full((1024, 1024), 0.35, np.float32), 3, 2000)
    assert len(uv0) == 0
