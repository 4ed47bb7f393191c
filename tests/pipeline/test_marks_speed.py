"""The detector's speed-ups give the same numbers as what they replace (issue 22): the row-wise
NaN median/percentile and the 90th percentile against numpy's, the batched homography Jacobian
against the per-item one, a second pass from the first pass's markers against a fresh one, one
decode per image in detect_marks, and the BLAS thread limit restored after its block."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.photogrammetry.marks.boards import _percentile90
from pipeline.photogrammetry.marks.homography import h_jacobian, h_jacobian_batch
from pipeline.photogrammetry.marks.stats import nanmedian_rows, nanpercentile_rows


def _rows_with_nans(rng: np.random.Generator) -> np.ndarray:
    D, K = int(rng.integers(1, 25)), int(rng.integers(1, 60))
    a = rng.normal(size=(D, K))
    a[rng.random((D, K)) < rng.random()] = np.nan
    a[0] = np.nan if rng.random() < 0.3 else a[0]          # an all-NaN row now and then
    return np.round(a, 1) if rng.random() < 0.3 else a      # ties


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_row_statistics_equal_numpys():
    rng = np.random.default_rng(22)
    for _ in range(400):
        a = _rows_with_nans(rng)
        assert np.array_equal(nanmedian_rows(a), np.nanmedian(a, axis=1), equal_nan=True)
        assert np.array_equal(nanmedian_rows(a, keepdims=True), np.nanmedian(a, axis=1, keepdims=True),
                              equal_nan=True)
        for q in (25, 50, 90):
            assert np.array_equal(nanpercentile_rows(a, q), np.nanpercentile(a, q, axis=-1), equal_nan=True)


def test_percentile90_equals_numpys():
    rng = np.random.default_rng(7)
    for _ in range(300):
        h, w = int(rng.integers(3, 40)), int(rng.integers(3, 40))
        patch = rng.random((h, w)).astype(np.float32)
        if rng.random() < 0.5:
            patch = np.round(patch * 255) / np.float32(255)
        assert _percentile90(patch) == float(np.percentile(patch, 90))


def test_batched_jacobian_equals_per_item():
    rng = np.random.default_rng(3)
    H = np.eye(3)[None] + 0.05 * rng.normal(size=(50, 3, 3))
    p = rng.normal(scale=20.0, size=(50, 2))
    one = np.stack([h_jacobian(H[d], p[d:d + 1])[0] for d in range(50)])
    np.testing.assert_allclose(h_jacobian_batch(H, p), one, rtol=1e-12, atol=1e-15)


def test_blas_threads_limits_the_block_and_restores():
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS too)

    from pipeline.common import workers

    handles = workers._openblas_handles()
    if not handles:
        pytest.skip("no OpenBLAS found in /proc/self/maps")
    before = [g() for _, g in handles]
    with workers.blas_threads(1):
        assert [g() for _, g in handles] == [1] * len(handles)
    assert [g() for _, g in handles] == before


def test_second_pass_from_first_pass_markers_equals_a_fresh_detection(bench_small_session: Path):
    """detect_image with the markers find_markers gave (as the stage's second pass reuses them)
    measures exactly the dots and marks of a detection that looks for the markers itself."""
    from pipeline.common.images import read_gray
    from pipeline.photogrammetry.marks import DetectorParams, arm_mark_models, board_model, detect_image, find_markers
    from pipeline.session.manifest import load_session

    s = load_session(bench_small_session)
    models = [board_model(b) for b in s.manifest.test_object.boards]
    arms = arm_mark_models(s.manifest.manipulator)
    rel_cal = s.calibration_images()["to_center"]["left"]
    rel_reg = next(iter(s.registration_images().values()))["left"]
    for rel in (rel_cal, rel_reg):
        img = read_gray(s.path(rel))
        cam = s.camera("left")
        fresh = detect_image(img, rel, cam, models, arms, DetectorParams())
        again = detect_image(img, rel, cam, models, arms, DetectorParams(), hits=find_markers(img, models, arms))
        assert fresh.markers == again.markers and fresh.rejected == again.rejected
        assert sorted(fresh.boards) == sorted(again.boards) and sorted(fresh.marks) == sorted(again.marks)
        for name, bd in fresh.boards.items():
            assert bd.dots is not None and again.boards[name].dots is not None
            assert np.array_equal(bd.dots.xy, again.boards[name].dots.xy)
        for name, mk in fresh.marks.items():
            assert np.array_equal(mk.xy, again.marks[name].xy)
    assert any(b.accepted for b in fresh.boards.values()) or fresh.marks


def test_detect_marks_decodes_each_image_once(bench_small_session: Path, monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path):
    """A run to detect_marks decodes every calibration and registration image exactly once,
    though the calibration images are detected twice: the engine's check decodes them and
    keeps the pixels (:func:`pipeline.common.images.keep_decoded`), the stage sends those to
    its detection (here in one process, LUNAPIPE_WORKERS=1); a rerun whose images an earlier run
    checked decodes each once in the stage."""
    import json
    import shutil

    import pipeline.common.images as im
    import pipeline.photogrammetry.marks.tasks as dm  # where the stage's images are decoded
    from pipeline.cli import main

    work = tmp_path / "session"
    shutil.copytree(bench_small_session, work, ignore=shutil.ignore_patterns("out"))
    decoded: list[str] = []
    real = im.decode_image

    def counting(path: Path, rel: str | None = None, *a: object, **k: object) -> np.ndarray:
        if im.kept_decoded(Path(path)) is None:     # a real decode, not a copy of kept pixels
            decoded.append(Path(path).relative_to(work).as_posix())
        return real(path, rel, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(im, "decode_image", counting)
    monkeypatch.setattr(dm, "decode_image", counting)
    monkeypatch.setenv("LUNAPIPE_WORKERS", "1")
    assert main(["run", str(work), "--until", "detect_marks"]) in (0, None)
    summary = json.loads((work / "out" / "detections.json").read_text())["images"]
    assert len(summary) == 18
    assert set(summary) <= set(decoded) and not any(r.startswith("out/") for r in decoded)
    assert len(decoded) == len(set(decoded))          # each image once (the check's decode), no other file
    decoded.clear()
    assert main(["run", str(work), "--only", "detect_marks", "--force"]) in (0, None)
    assert sorted(decoded) == sorted(summary)          # checked before: the stage decodes each once


def test_batched_homographies_are_the_least_squares_opencv_converges_to():
    """fit_homographies (all local homographies at once) against cv2.findHomography (method 0)
    item by item: on exact correspondences the same homography; on noisy ones a reprojection
    error never above OpenCV's (its Levenberg–Marquardt stops after 10 steps) and the same
    points to well below the noise; degenerate items come back NaN."""
    from pipeline.photogrammetry.marks.homography import fit_homographies, fit_homography

    rng = np.random.default_rng(22)
    E, N = 300, 25
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5)), -1).reshape(-1, 2) * 4.0
    src = grid[None] + rng.uniform(-60, 60, (E, 1, 2))
    H = np.zeros((E, 3, 3))
    H[:, 0, 0] = H[:, 1, 1] = 0.004
    H += 0.0005 * rng.normal(size=(E, 3, 3))
    H[:, 2, :2] *= 0.02
    H[:, 2, 2] = 1.0
    q = np.einsum("eij,enj->eni", H, np.concatenate([src, np.ones((E, N, 1))], -1))
    exact = q[..., :2] / q[..., 2:]
    use = rng.random((E, N)) > 0.25
    use[:, :6] = True

    def project(Hs: np.ndarray) -> np.ndarray:
        p = np.einsum("eij,enj->eni", Hs, np.concatenate([src, np.ones((E, N, 1))], -1))
        return p[..., :2] / p[..., 2:]

    np.testing.assert_allclose(fit_homographies(src, exact, use), H, rtol=1e-7, atol=1e-10)
    noisy = exact + rng.normal(scale=1e-5, size=exact.shape)
    ours = fit_homographies(src, noisy, use)
    cv = np.stack([fit_homography(src[e][use[e]], noisy[e][use[e]]) for e in range(E)])
    cost = lambda Hs: np.sum(np.where(use, np.sum((project(Hs) - noisy) ** 2, -1), 0.0), 1)  # noqa: E731
    assert np.all(cost(ours) <= cost(cv) * (1 + 1e-9))
    assert np.max(np.abs(project(ours) - project(cv))[use]) < 0.2e-5       # a fifth of the noise
    few = use.copy()
    few[0] = False
    few[0, :3] = True                                                       # 3 points
    line = src.copy()
    line[1, :, 1] = 7.0                                                     # all on one row
    out = fit_homographies(line, noisy, few)
    assert np.all(np.isnan(out[:2])) and np.all(np.isfinite(out[2:]))


def test_batched_homographies_survive_an_exactly_singular_item():
    """An item whose points make the normal equations exactly singular (two points, each three
    times; six points on a diagonal line: neither caught by the point count or the spread) comes
    back NaN and leaves the other items' fits alone (found on the tele 768² session, where
    ``np.linalg.solve`` raised for the whole batch and detect_marks ended in a traceback)."""
    from pipeline.photogrammetry.marks.homography import fit_homographies

    g = np.array([[0, 0], [4, 0], [0, 4], [4, 4], [8, 0], [0, 8]], float)
    src = np.stack([g, np.array([[0, 0], [4, 4]] * 3, float), np.arange(6)[:, None] * np.array([2.0, 2.0])])
    dst = src * 0.01 + 1.0
    out = fit_homographies(src, dst, np.ones((3, 6), bool))
    assert np.all(np.isnan(out[1:]))
    np.testing.assert_allclose(out[0], [[0.01, 0, 1], [0, 0.01, 1], [0, 0, 1]], atol=1e-12)
