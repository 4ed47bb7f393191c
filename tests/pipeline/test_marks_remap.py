"""The border lines' cubic sampling from a crop (marks.arm._remap_cubic) gives remap's values on
the whole image bit for bit: 8 and 16 bits, points anywhere up to the image's edges."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.photogrammetry.marks.arm import _remap_cubic


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_crop_remap_equals_whole_image_remap(dtype) -> None:
    rng = np.random.default_rng(7)
    n = 400
    img = (rng.random((n, n)) * np.iinfo(dtype).max).astype(dtype)
    whole = np.ascontiguousarray(img, np.float32)
    for _ in range(300):
        c = rng.uniform(1, n - 2, 2)
        r = rng.uniform(0.5, 80)
        x = np.clip(c[0] + rng.uniform(-r, r, (32, 9)), 1, n - 2)
        y = np.clip(c[1] + rng.uniform(-r, r, (32, 9)), 1, n - 2)
        ref = cv2.remap(whole, x.astype(np.float32), y.astype(np.float32), cv2.INTER_CUBIC,
                        borderMode=cv2.BORDER_REPLICATE)
        np.testing.assert_array_equal(_remap_cubic(img, x, y), ref)
