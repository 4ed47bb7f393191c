"""The detection overlay's file (JPEG) and the largest-gap measure of a dot's ray fan."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.common.errors import OutputError
from pipeline.photogrammetry.marks import DotSet, ImageDetection, overlay
from pipeline.photogrammetry.marks.boards import BoardDetection
from pipeline.photogrammetry.marks.dots import _largest_gap_deg
from pipeline.photogrammetry.marks.overlay import overlay_name, write_overlay


def _detection(xy: np.ndarray) -> ImageDetection:
    n = len(xy)
    dots = DotSet(np.zeros((n, 2), int), xy, np.full(n, 0.02), np.zeros((n, 0, 2)), np.ones((n, 2)),
                  np.full(n, 32), np.full(n, 0.8))
    det = ImageDetection("calibration/p/left.png")
    det.boards["b"] = BoardDetection("b", [], {}, np.eye(3), dots, True)
    return det


def test_overlay_written_as_jpeg_keeps_the_drawing(tmp_path):
    """The overlay file is a JPEG whose decoded pixels stay within 4 DN RMS of the drawn overlay
    (measured 3.4 DN here, 2.6 DN on a bench_small overlay; with the default 4:2:0 chroma
    subsampling 6.1 DN here, the 1-px colour circles smeared) and whose dot circles stay green."""
    rng = np.random.default_rng(3)
    img = np.clip(0.8 + 0.005 * rng.standard_normal((600, 800)), 0, 1).astype(np.float32)   # 1.3 DN of noise
    xy = np.stack(np.meshgrid(np.arange(40, 780, 40.0), np.arange(40, 580, 40.0)), -1).reshape(-1, 2)
    for x, y in xy:
        cv2.circle(img, (int(x), int(y)), 6, 0.1, -1)
    drawn = overlay(img, _detection(xy), 1024)
    path = tmp_path / overlay_name("calibration/p/left.png")
    assert path.name == "left.jpg"
    write_overlay(path, drawn)
    data = path.read_bytes()
    assert data[:3] == b"\xff\xd8\xff"                        # JPEG
    dec = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert dec is not None
    back = dec.astype(float)
    assert back.shape == drawn.shape
    assert np.sqrt(np.mean((back - drawn) ** 2)) <= 4.0
    d = drawn.astype(float)
    green = (d[..., 1] > d[..., 0] + 80) & (d[..., 1] > d[..., 2] + 80)
    assert green.sum() > 1000
    still = (back[..., 1] > back[..., 0] + 40) & (back[..., 1] > back[..., 2] + 40)
    assert still[green].mean() >= 0.9


def test_overlay_names():
    assert overlay_name("registration/pose_01/right.png") == "registration/pose_01/right.jpg"
    assert overlay_name("calibration/p/left.PNG") == "calibration/p/left.jpg"
    assert overlay_name("calibration/p/left.tif") == "calibration/p/left.tif.jpg"


def test_overlay_that_cannot_be_written_is_an_output_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError):
        write_overlay(blocker / "sub" / "left.jpg", np.zeros((8, 8, 3), np.uint8))


def _gap_walk(used: np.ndarray) -> np.ndarray:
    """The longest circular run of unused rays, by walking from every ray (degrees)."""
    D, K = used.shape
    out = np.zeros(D)
    for d in range(D):
        best = 0
        for s in range(K):
            n = 0
            while n < K and not used[d, (s + n) % K]:
                n += 1
            best = max(best, n)
        out[d] = best * 360.0 / K
    return out


@pytest.mark.parametrize("K", [4, 32, 128])
def test_largest_gap_matches_a_walk_around_the_fan(K):
    rng = np.random.default_rng(K)
    used = np.concatenate([rng.random((60, K)) < p for p in (0.0, 0.2, 0.6, 0.95, 1.0)])
    used[0, :] = False
    used[1, :] = True
    used[2, :K // 2] = False                                   # a run across ray 0 as well
    used[2, K // 2:] = True
    used[2, -1] = False
    assert np.array_equal(_largest_gap_deg(used), _gap_walk(used))
    assert _largest_gap_deg(used)[0] == 360.0 and _largest_gap_deg(used)[1] == 0.0
    assert _largest_gap_deg(used)[2] == (K // 2 + 1) * 360.0 / K
