"""align_lazma without arm marks in the LAZMA images (issue 20): the GZU itself tells which image is
which (``align_lazma.gzu_order``, ``pipeline.photogrammetry.lazma.silhouette``).

bench/scenes/gzu_nomarks_small.yaml (1024²) puts the three arm marks outside the left image at the LAZMA-LR
window (they are seen at the registration poses): ``control_marks`` has nothing to measure. Before
``gzu_order``, the swapped pair ran to exit 0 with a final command 30.8 mm from the window (twice
the 15.4 mm control offset) and ``sigma_mm`` 0.12.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json
from pipeline.photogrammetry.lazma.silhouette import OrderFigures, gzu_order_check, mean_reflected_off_arm_mm
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm, session_copy
from tests.stages.test_register_arm import feed, run_stage

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT / "bench" / "scenes" / "gzu_nomarks_small.yaml"
REF, CTL = "lazma/reference_left.png", "lazma/control_left.png"
FILES = [REF, CTL]


def _copy(src: Path, dst: Path, background: bool = True) -> Path:
    """A session copy for align_lazma alone, with the survey's left image (the background) or without."""
    s = session_copy(src, dst)
    if background:
        shutil.copy(src / "survey" / "left.png", s / "survey" / "left.png")
    return s


def _swap(s: Path) -> None:
    a, b, t = s / REF, s / CTL, s / "lazma" / "t.png"
    a.rename(t)
    b.rename(a)
    t.rename(b)


@pytest.fixture(scope="module")
def nomarks(tmp_path_factory):
    sess = rendered(str(SCENE), truth_only=True)
    tmp = tmp_path_factory.mktemp("nomarks")
    out = feed(sess, tmp / "fed")
    good = tmp / "good"
    shutil.copytree(out, good)
    res = run_stage("align_lazma", _copy(sess, tmp / "s_good"), good, INPUTS, ["lazma"])
    return sess, out, good, res


def _run(sess: Path, fed: Path, tmp: Path):
    out = tmp / "out"
    shutil.copytree(fed, out)
    return out, run_stage("align_lazma", sess, out, INPUTS, ["lazma"])


def test_no_marks_correct_pair_passes(nomarks):
    """The correct pair: no mark seen, ``gzu_order`` passes by more than its threshold (the
    predicted order fits better by more than 1 threshold), no warning from it; the final command
    within 0.5 mm of the window and within 3σ."""
    sess, _, good, res = nomarks
    lz = read_json(good / "lazma.json")
    checks = {c["name"]: c for c in lz["checks"]}
    assert checks["align_lazma.control_marks"]["result"] == "skipped", checks["align_lazma.control_marks"]
    c = checks["align_lazma.gzu_order"]
    assert c["result"] == "pass" and c["measured"] <= -c["threshold"], c
    assert c["files"] == FILES and c["threshold_basis"], c
    assert not any("gzu_order" in w for w in res.warnings), res.warnings
    miss = miss_mm(lz, sess)
    assert miss <= 0.5 and miss <= 3 * lz["sigma_mm"], (miss, lz["sigma_mm"])


def test_no_marks_swapped_refused(nomarks, tmp_path: Path):
    """Reference and control swapped, no mark seen: exit 2 naming both files, the GZU order and
    the question; no lazma.json written."""
    sess0, fed, _, _ = nomarks
    sess = _copy(sess0, tmp_path / "s")
    _swap(sess)
    with pytest.raises(InputFileError) as ei:
        _run(sess, fed, tmp_path)
    e = ei.value
    assert REF in e.where and CTL in e.where, e.line()
    assert "align_lazma.gzu_order" in e.what and "are reference and control swapped?" in e.what, e.line()
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_no_marks_no_background_warns(nomarks, tmp_path: Path):
    """Without the survey's left image (no background) and no mark seen, nothing tells the two
    images apart: exit 0 with a warning naming both files, never a silent pass."""
    sess0, fed, _, _ = nomarks
    sess = _copy(sess0, tmp_path / "s", background=False)
    out, res = _run(sess, fed, tmp_path)
    c = {c["name"]: c for c in read_json(out / "lazma.json")["checks"]}["align_lazma.gzu_order"]
    assert c["result"] == "warn" and c["measured"] is None, c
    w = [x for x in res.warnings if "align_lazma.gzu_order" in x]
    assert len(w) == 1 and REF in w[0] and CTL in w[0] and "survey/left.png not found" in w[0], res.warnings


def test_reflection_distance():
    """The figure itself on a drawn top face (a 40 × 20 px rectangle, 1 px per mm): points reflected
    about its centre land on it (0 mm); about a centre 6 mm to the right, the left points' reflections
    land up to 12 mm beside it; the check refuses that order and passes the other."""
    arm = np.zeros((100, 100), bool)
    arm[40:60, 30:70] = True
    pts = np.array([[32.0, 45.0], [35.0, 55.0], [50.0, 50.0], [66.0, 42.0], [40.0, 58.0]])

    def uv_of(xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float)

    assert mean_reflected_off_arm_mm(arm, uv_of, pts, np.array([50.0, 50.0]), 1.0) == 0.0
    off = mean_reflected_off_arm_mm(arm, uv_of, pts, np.array([56.0, 50.0]), 1.0)
    assert 3.0 < off < 12.0, off
    fig_ok = OrderFigures(0.0, off, 0.0, off, len(pts))
    fig_bad = OrderFigures(off, 0.0, off, 0.0, len(pts))
    assert gzu_order_check(fig_ok, 0.5, False, FILES).result == "pass"
    bad = gzu_order_check(fig_bad, 0.5, False, FILES)
    assert bad.result == "fail" and "swapped" in bad.evidence, bad
