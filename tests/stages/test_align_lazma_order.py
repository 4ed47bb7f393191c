"""align_lazma without arm marks in the LAZMA images (issue 20): the GZU itself tells which image is
which (``align_lazma.gzu_order``, ``pipeline.photogrammetry.lazma.silhouette``: the half-turn
symmetry of the GZU's edges on its top-face plane about the predicted axis against the swapped one).

bench/scenes/gzu_nomarks_small.yaml (1024²) puts the three arm marks outside the left image at the LAZMA-LR
window (they are seen at the registration poses): ``control_marks`` has nothing to measure. Before
``gzu_order``, the swapped pair ran to exit 0 with a final command 30.8 mm from the window (twice
the 15.4 mm control offset) and ``sigma_mm`` 0.12.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json
from pipeline.photogrammetry.lazma.silhouette import OrderFigures, gzu_order_check, plane_view, symmetry_score
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm, session_copy, swap_lazma_images
from tests.stages.test_register_arm import feed, run_stage

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bad_input_mislabeled import hide_arm_marks  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT / "bench" / "scenes" / "gzu_nomarks_small.yaml"
CHECKER = ROOT / "bench" / "scenes" / "gzu_checker_small.yaml"
REF, CTL = "lazma/reference_left.png", "lazma/control_left.png"
FILES = [REF, CTL]


def _copy(src: Path, dst: Path, background: bool = True) -> Path:
    """A session copy for align_lazma alone, with the survey's left image (the background) or without."""
    s = session_copy(src, dst)
    if background:
        shutil.copy(src / "survey" / "left.png", s / "survey" / "left.png")
    return s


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


def _assert_refused_as_swapped(sess: Path, fed: Path, tmp_path: Path) -> None:
    """The stage on ``sess`` is exit 2 naming both files, the GZU order and the question, and
    writes no lazma.json."""
    with pytest.raises(InputFileError) as ei:
        _run(sess, fed, tmp_path)
    e = ei.value
    assert REF in e.where and CTL in e.where, e.line()
    assert "align_lazma.gzu_order" in e.what and "are reference and control swapped?" in e.what, e.line()
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_no_marks_swapped_refused(nomarks, tmp_path: Path):
    """Reference and control swapped, no mark seen: exit 2 naming both files, the GZU order and
    the question; no lazma.json written."""
    sess0, fed, _, _ = nomarks
    sess = _copy(sess0, tmp_path / "s")
    swap_lazma_images(sess)
    _assert_refused_as_swapped(sess, fed, tmp_path)


def test_no_marks_no_background_still_decides(nomarks, tmp_path: Path):
    """The figure needs no background: without the survey's left image the correct pair still
    passes ``gzu_order`` by more than its threshold, with no warning from it."""
    sess0, fed, _, _ = nomarks
    sess = _copy(sess0, tmp_path / "s", background=False)
    out, res = _run(sess, fed, tmp_path)
    c = {c["name"]: c for c in read_json(out / "lazma.json")["checks"]}["align_lazma.gzu_order"]
    assert c["result"] == "pass" and c["measured"] <= -c["threshold"], c
    assert not any("gzu_order" in w for w in res.warnings), res.warnings


def _hide_marks(s: Path) -> None:
    for rel in FILES:
        a = cv2.imread(str(s / rel), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(s / rel), hide_arm_marks(a))


@pytest.fixture(scope="module")
def checker(tmp_path_factory):
    """gzu_checker_small (a plain-sided GZU with a checker top, 11.3 mm control offset) with the arm
    marks painted over in both LAZMA images, fed."""
    sess = rendered(str(CHECKER), truth_only=True)
    tmp = tmp_path_factory.mktemp("checker")
    return sess, feed(sess, tmp / "fed")


def test_plain_top_marks_hidden_correct_passes(checker, tmp_path: Path):
    """Marks hidden, correct pair: ``gzu_order`` passes by more than its threshold (no warning
    from it), and the final command within 3σ of the window."""
    sess0, fed = checker
    sess = _copy(sess0, tmp_path / "s")
    _hide_marks(sess)
    out, res = _run(sess, fed, tmp_path)
    lz = read_json(out / "lazma.json")
    c = {c["name"]: c for c in lz["checks"]}
    assert c["align_lazma.control_marks"]["result"] == "skipped", c["align_lazma.control_marks"]
    g = c["align_lazma.gzu_order"]
    assert g["result"] == "pass" and g["measured"] <= -g["threshold"], g
    v = c["align_lazma.same_view"]
    assert v["result"] == "pass" and v["measured"] <= v["threshold"] / 2, v
    assert not any("gzu_order" in w for w in res.warnings), res.warnings
    assert miss_mm(lz, sess0) <= 3 * lz["sigma_mm"], (miss_mm(lz, sess0), lz["sigma_mm"])


def test_plain_top_marks_hidden_swapped_refused(checker, tmp_path: Path):
    """Marks hidden, the pair swapped: exit 2 naming both files and the GZU order's evidence; no
    lazma.json written."""
    sess0, fed = checker
    sess = _copy(sess0, tmp_path / "s")
    swap_lazma_images(sess)
    _hide_marks(sess)
    _assert_refused_as_swapped(sess, fed, tmp_path)


@pytest.mark.parametrize("slot", [CTL, REF])
def test_marks_hidden_image_of_another_session_refused(checker, bench_small_session: Path, tmp_path: Path, slot: str):
    """Marks hidden, one LAZMA image of another session (bench_small's, another terrain and rig):
    before ``same_view``, the control image gave exit 0 with ``gzu_order`` passing and a final
    command 8.5 mm off (3σ 0.8 mm). Now exit 2 naming both files, the image that differs from the
    survey's left image and the question; no lazma.json written."""
    sess0, fed = checker
    sess = _copy(sess0, tmp_path / "s")
    (sess / slot).unlink()
    shutil.copy(bench_small_session / slot, sess / slot)
    _hide_marks(sess)
    with pytest.raises(InputFileError) as ei:
        _run(sess, fed, tmp_path)
    e = ei.value
    assert REF in e.where and CTL in e.where, e.line()
    assert "align_lazma.same_view" in e.what and f"is {slot} of another session" in e.what, e.line()
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_symmetry_score_on_a_drawn_top_face():
    """The score on a drawn top face seen from above (1 px per mm, a 40 × 30 mm rectangle's rim
    centred at (60, 50) with an off-centre blob inside): about the centre it is higher than about an
    axis 6 mm off; the check passes the order whose axis is the centre and refuses the other."""
    img = np.full((120, 120), 0.3)
    cv2.rectangle(img, (40, 35), (80, 65), 0.8, 2)
    cv2.circle(img, (50, 42), 3, 0.6, -1)

    def uv_of(xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float)

    view = plane_view(img, uv_of, np.array([60.0, 50.0]), 45.0, np.array([0.0, 1.0]))
    s0 = symmetry_score(view, np.array([60.0, 50.0]), 30.0)
    s6 = symmetry_score(view, np.array([66.0, 50.0]), 30.0)
    assert s0 > s6 + 0.2, (s0, s6)
    ok = OrderFigures(s0, s6, s0, s6, 0.005, 30.0, 10)
    bad = OrderFigures(s6, s0, s6, s0, 0.005, 30.0, 10)
    assert ok.delta < 0 < bad.delta
    c = gzu_order_check(ok, 0.5, False, FILES)
    # a pass says so (it said "cannot be told apart" whatever the margin)
    assert c.result == "pass" and "more symmetric, beyond the noise" in c.evidence and "told apart" not in c.evidence
    tie = OrderFigures(s0, s0, s0, s0, 0.005, 30.0, 10)
    assert "told apart" in gzu_order_check(tie, 0.5, False, FILES).evidence
    assert "the arm marks decided" in gzu_order_check(tie, 0.5, True, FILES).evidence
    c = gzu_order_check(bad, 0.5, False, FILES)
    assert c.result == "fail" and "swapped" in c.evidence and c.threshold_basis, c
    # a control command moved by 4 mm puts the axis off too (gzu_checker_small, BENCHMARKS.md, s10-trust-sweep)
    assert "another command than lazma.control_command" in c.evidence, c.evidence
    assert gzu_order_check(bad, 0.5, True, FILES).result == "warn"  # with marks, only a warning
