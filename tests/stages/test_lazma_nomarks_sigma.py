"""The LAZMA σ without arm marks on a GZU whose top face has few points (gzu_sectors_small: plain
sectors): the direct method's points are mostly on its side, below the top face, and held on
the top face they give an offset 0.67 mm off (3.8 % short) that the σ (3σ 0.19 mm) did not
hold. The σ's ``higher_face`` part (``anchored.higher_face_systematic``) takes the dense cluster
of points above the held height as the alternative top face; the result then lies within 3σ.
Fed orientation and registration (``test_register_arm.feed``), scored against the simulator."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import pytest

from pipeline.common.io import read_json
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm, session_copy
from tests.stages.test_register_arm import feed, run_stage

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bad_input_mislabeled import hide_arm_marks  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SECTORS = ROOT / "bench" / "scenes" / "gzu_sectors_small.yaml"
FILES = ["lazma/reference_left.png", "lazma/control_left.png"]


@pytest.fixture(scope="module")
def sectors(tmp_path_factory):
    sess = rendered(str(SECTORS), truth_only=True)
    tmp = tmp_path_factory.mktemp("sectors")
    return sess, feed(sess, tmp / "fed")


def _align(sess: Path, fed: Path, tmp: Path, hide: bool) -> dict:
    s = session_copy(sess, tmp / "s")
    if hide:
        for rel in FILES:
            a = cv2.imread(str(s / rel), cv2.IMREAD_UNCHANGED)
            assert cv2.imwrite(str(s / rel), hide_arm_marks(a))
    out = tmp / "out"
    shutil.copytree(fed, out)
    run_stage("align_lazma", s, out, INPUTS, ["lazma"])
    return read_json(out / "lazma.json")


def test_marks_hidden_sigma_holds_the_top_face_ambiguity(sectors, tmp_path: Path):
    sess, fed = sectors
    lz = _align(sess, fed, tmp_path, hide=True)
    miss = miss_mm(lz, sess)
    assert "marks" not in lz["methods"] or "error" in lz["methods"]["marks"], lz["methods"].get("marks")
    # measured: miss 0.67 mm, σ 0.47 mm (before: σ 0.063 mm, 10.7 σ)
    assert miss <= 3 * lz["sigma_mm"], (miss, lz["sigma_mm"], lz["systematic_mm"])
    assert lz["systematic_mm"]["higher_face"] > 0.15, lz["systematic_mm"]
    rec = [c for c in lz["consistency"] if c["split"] == "higher face"]
    assert len(rec) == 1 and 15.0 <= rec[0]["height_above_top_mm"] <= 40.0, rec
    # the σ is not inflated beyond what the data shows: at most 3 × the miss
    assert lz["sigma_mm"] <= 3 * miss, (miss, lz["sigma_mm"])


def test_with_marks_no_higher_face_part(sectors, tmp_path: Path):
    sess, fed = sectors
    lz = _align(sess, fed, tmp_path, hide=False)
    miss = miss_mm(lz, sess)
    assert lz["method"] == "combined", lz["method"]
    assert lz["systematic_mm"]["higher_face"] == 0.0, lz["systematic_mm"]
    # measured: miss 0.02 mm, σ 0.056 mm
    assert miss <= 3 * lz["sigma_mm"] and lz["sigma_mm"] <= 0.1, (miss, lz["sigma_mm"])
