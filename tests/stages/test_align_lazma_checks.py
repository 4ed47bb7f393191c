"""align_lazma's consistency checks (issue 20) on bench_small and the GZU variants: the wrong LAZMA
images (swapped, the reference twice, a near copy, a control image of another command or of another
session) refused with exit 2 naming both files and the evidence; the good sessions pass every check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json
from tests.conftest import rendered, run_cli
from tests.stages.test_align_lazma import INPUTS, VARIANTS, miss_mm, rerun, session_copy, swap_lazma_images
from tests.stages.test_register_arm import feed, run_stage

ROOT = Path(__file__).resolve().parents[2]
REF, CTL = "lazma/reference_left.png", "lazma/control_left.png"


@pytest.fixture(scope="module")
def fed_small(bench_small_session: Path, tmp_path_factory) -> Path:
    out = feed(bench_small_session, tmp_path_factory.mktemp("fed_lzc") / "out")
    run_stage("align_lazma", bench_small_session, out, INPUTS, ["lazma"])
    return out


def _refused(out0: Path, sess: Path, tmp: Path) -> InputFileError:
    with pytest.raises(InputFileError) as ei:
        rerun(out0, sess, tmp)
    assert REF in ei.value.where and CTL in ei.value.where, ei.value.line()
    assert not (tmp / "out" / "lazma.json").exists()
    return ei.value


def test_good_session_checks(fed_small: Path, bench_small_session: Path):
    """bench_small: every check passes, the marks found in both images lie within a third of
    their threshold of where they are predicted; the records are complete."""
    lz = read_json(fed_small / "lazma.json")
    checks = {c["name"]: c for c in lz["checks"]}
    assert set(checks) >= {"align_lazma.images_differ", "align_lazma.control_marks", "align_lazma.reference_marks",
                           "align_lazma.reference_roi", "align_lazma.methods_agree"}
    assert all(c["result"] == "pass" for c in checks.values()), checks
    for n in ("align_lazma.control_marks", "align_lazma.reference_marks"):
        c = checks[n]
        assert c["measured"] <= c["threshold"] / 3 and c["threshold_basis"] and c["files"] == [REF, CTL], c
    assert miss_mm(lz, bench_small_session) <= 0.5


def test_swapped_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path):
    """The known case: reference and control exchanged (before: exit 0, verdict pass, a final
    command 15 mm off on bench_small): exit 2 naming both files, the marks' distance from where
    control_command puts them, and the question."""
    sess = session_copy(bench_small_session, tmp_path / "s")
    swap_lazma_images(sess)
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.control_marks" in e.what and "are reference and control swapped?" in e.what, e.line()


def test_reference_twice_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path):
    """The reference image in both slots: exit 2, the same file content."""
    sess = session_copy(bench_small_session, tmp_path / "s")
    shutil.copy(sess / REF, sess / CTL)
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.images_differ" in e.what and "same file content" in e.what, e.line()


def test_near_copy_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path):
    """The control slot holds the reference image re-saved with noise (0.4 % of full scale): the
    files differ, the images nowhere beyond the noise: exit 2."""
    sess = session_copy(bench_small_session, tmp_path / "s")
    img = cv2.imread(str(sess / REF), cv2.IMREAD_UNCHANGED)
    top = np.iinfo(img.dtype).max
    noisy = img + np.random.default_rng(3).normal(0.0, 0.004 * top, img.shape)
    cv2.imwrite(str(sess / CTL), np.clip(np.rint(noisy), 0, top).astype(img.dtype))
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.images_differ" in e.what and "nowhere beyond the noise" in e.what, e.line()


@pytest.mark.parametrize("field,delta", [("az_deg", 3.0), ("r_mm", 15.0)])
def test_control_at_another_command_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path, field: str,
                                            delta: float):
    """control_command 3° or 15 mm away from the one the control image was taken at: exit 2,
    the marks tens of mm (≥ 10) from where the command puts them."""
    sess = session_copy(bench_small_session, tmp_path / "s")
    m = yaml.safe_load((sess / "session.yaml").read_text())
    m["lazma"]["control_command"][field] += delta
    (sess / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.control_marks" in e.what and "another command" in e.what, e.line()
    assert float(e.what.split(" mm from where")[0].rsplit(" ", 1)[1]) >= 10.0, e.line()


def test_control_of_another_session_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path):
    """The control image of another session (gzu_checker_small, the arm at its own control
    command) in bench_small: exit 2 naming both files."""
    other = rendered(str(ROOT / "bench" / "scenes" / "gzu_checker_small.yaml"), truth_only=True)
    sess = session_copy(bench_small_session, tmp_path / "s")
    shutil.copy(other / CTL, sess / CTL)
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.control_marks" in e.what, e.line()


def test_reference_of_another_session_refused(fed_small: Path, bench_small_session: Path, tmp_path: Path):
    """The reference image of another session (gzu_checker_small) in bench_small: the alignment
    runs (before: exit 0, verdict pass, a final command 5.6 mm off), the arm marks of the reference
    image are not where the measured GZU motion carries the control image's: exit 2 naming both files."""
    other = rendered(str(ROOT / "bench" / "scenes" / "gzu_checker_small.yaml"), truth_only=True)
    sess = session_copy(bench_small_session, tmp_path / "s")
    shutil.copy(other / REF, sess / REF)
    e = _refused(fed_small, sess, tmp_path)
    assert "align_lazma.reference_marks" in e.what and "of this session" in e.what, e.line()


def test_swapped_exit_2_cli(sample_run: Path, tmp_path: Path):
    """End to end through the command line: a full run's session with the LAZMA images swapped,
    rerun: exit 2, stderr ends with one line naming both files; the earlier lazma.json intact."""
    work = tmp_path / "w"
    shutil.copytree(sample_run.parent, work, ignore=shutil.ignore_patterns(".lock"))
    before = (work / "out" / "lazma.json").read_bytes()
    swap_lazma_images(work)
    r = run_cli("run", str(work))
    assert r.returncode == 2, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {REF}, {CTL}:") and "swapped" in last, last
    assert (work / "out" / "lazma.json").read_bytes() == before


# --------------------------------------------------------------------------- the GZU variants


@pytest.fixture(scope="module", params=VARIANTS)
def variant_fed(request, tmp_path_factory):
    sess = rendered(str(ROOT / "tests" / "scenes" / f"{request.param}.yaml"), truth_only=True)
    out = feed(sess, tmp_path_factory.mktemp(f"fed_c_{request.param}") / "out")
    run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    return request.param, sess, out


def test_variant_checks_pass(variant_fed):
    """No false refusal on the GZU variants: every check passes (or has nothing to measure), the
    control marks within half their threshold."""
    name, _, out = variant_fed
    checks = {c["name"]: c for c in read_json(out / "lazma.json")["checks"]}
    assert all(c["result"] in ("pass", "skipped") for c in checks.values()), (name, checks)
    c = checks["align_lazma.control_marks"]
    assert c["result"] == "pass" and c["measured"] <= c["threshold"] / 2, (name, c)


def test_variant_swapped_refused(variant_fed, tmp_path: Path):
    """Each variant with its LAZMA images swapped: exit 2 naming both files."""
    name, sess0, out0 = variant_fed
    sess = session_copy(sess0, tmp_path / "s")
    swap_lazma_images(sess)
    e = _refused(out0, sess, tmp_path)
    assert "swapped" in e.what, (name, e.line())


def test_checks_in_report_json(fed_small: Path):
    """The records are plain JSON the report reads (name, compares, measured, threshold, unit, result)."""
    raw = json.loads((fed_small / "lazma.json").read_text())
    for c in raw["checks"]:
        assert {"name", "compares", "measured", "threshold", "unit", "result"} <= set(c)
