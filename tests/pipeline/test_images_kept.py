"""Each session image decoded once per run: the engine's check keeps the pixels it decoded
(:func:`pipeline.common.images.keep_decoded`) and a later read of the same file version in the
process copies them."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from pipeline.common import images
from pipeline.common.errors import InputFileError


@pytest.fixture(autouse=True)
def _empty_store():
    images.forget_decoded()
    yield
    images.forget_decoded()


def _png(path, value: int, size=(64, 48)) -> np.ndarray:
    rng = np.random.default_rng(value)
    img = rng.integers(0, 255, (size[1], size[0]), dtype=np.uint8)
    cv2.imwrite(str(path), img)
    return img


def test_a_kept_image_is_copied_not_shared(tmp_path):
    p = tmp_path / "a.png"
    img = _png(p, 1)
    images.check_image(tmp_path, "a.png", (64, 48), keep=True)
    first = images.decode_image(p)
    assert np.array_equal(first, img)
    first[:] = 0                                     # a reader's change stays its own
    assert np.array_equal(images.decode_image(p), img)
    assert np.array_equal(images.read_gray(p), img.astype(np.float32) / 255)


def test_a_new_version_of_the_file_is_decoded_again(tmp_path):
    p = tmp_path / "a.png"
    _png(p, 1)
    images.check_image(tmp_path, "a.png", (64, 48), keep=True)
    newer = _png(p, 2)
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))
    assert np.array_equal(images.decode_image(p), newer)


def test_the_size_is_checked_on_a_kept_image(tmp_path):
    p = tmp_path / "a.png"
    _png(p, 1)
    images.check_image(tmp_path, "a.png", (64, 48), keep=True)
    with pytest.raises(InputFileError, match="64x48, the manifest's cameras say 32x48"):
        images.decode_image(p, "a.png", (32, 48))


def test_forgotten_images_are_decoded_from_the_file(tmp_path):
    p = tmp_path / "a.png"
    img = _png(p, 1)
    images.keep_decoded(p, np.zeros_like(img))       # (what a stale entry would give)
    assert not images.decode_image(p).any()
    images.forget_decoded()
    assert np.array_equal(images.decode_image(p), img)


def test_a_run_s_stages_read_the_checked_pixels_and_nothing_is_kept_after(tmp_path, monkeypatch):
    """In a run, a stage finds the survey images the engine checked already decoded (a first
    run checks them; a rerun's earlier findings decode nothing); after the run nothing is kept."""
    import yaml

    from pipeline.engine.runner import RunOptions, run_session
    from tests.conftest import write_minimal_session

    cfg = tmp_path / "toy.yaml"
    cfg.write_text(yaml.safe_dump({"version": 1, "artifacts": {"k": "k.txt"}, "stages": {
        "look": {"module": "tests.toy_stages.kept", "inputs": ["session:survey"], "outputs": ["k"], "params": {}}}}))
    for workers in ("1", "2"):
        s = write_minimal_session(tmp_path / f"s{workers}")
        monkeypatch.setenv("LUNAPIPE_WORKERS", workers)
        assert run_session(s, RunOptions(config=cfg, progress=False)).exit_code == 0
        assert (s / "out" / "k.txt").read_text() == "True True"
        assert images.kept_decoded(s / "survey" / "left.png") is None
        assert run_session(s, RunOptions(config=cfg, progress=False, force=True)).exit_code == 0
        assert (s / "out" / "k.txt").read_text() == "False False"      # checked before: not decoded


def test_images_no_stage_still_needs_are_forgotten_during_the_run(tmp_path, monkeypatch):
    """Once every stage that declares the calibration folder has run, its kept images are
    forgotten (their memory freed before the later stages' peaks); the survey pair, declared by
    a later stage, is still kept for it."""
    import yaml

    from pipeline.engine.runner import RunOptions, run_session
    from tests.conftest import write_minimal_session

    s = write_minimal_session(tmp_path / "s")
    calib = sorted(p.relative_to(s).as_posix() for p in (s / "calibration").rglob("*.png"))
    rels = [calib[0], "survey/left.png"]
    cfg = tmp_path / "toy.yaml"
    cfg.write_text(yaml.safe_dump({"version": 1, "artifacts": {"a": "a.txt", "b": "b.txt"}, "stages": {
        "first": {"module": "tests.toy_stages.kept", "inputs": ["session:calibration", "session:survey"],
                  "outputs": ["a"], "params": {"rels": rels}},
        "second": {"module": "tests.toy_stages.kept", "inputs": ["a", "session:survey/left.png"],
                   "outputs": ["b"], "params": {"rels": rels}}}}))
    monkeypatch.setenv("LUNAPIPE_WORKERS", "2")
    assert run_session(s, RunOptions(config=cfg, progress=False)).exit_code == 0
    assert (s / "out" / "a.txt").read_text() == "True True"
    assert (s / "out" / "b.txt").read_text() == "False True"
