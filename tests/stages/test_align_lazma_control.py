"""align_lazma: a control image taken at another command, with no arm mark in view (issue 20):
``align_lazma.control_position`` (``pipeline.photogrammetry.lazma.locate``: the control image's GZU
top face matched against the registration images' at the place their arm marks put it).

Before it, on bench_small with the arm marks painted over and ``control_command`` moved by az −1°
or r −6 mm, the stage gave exit 0 with a pass and a final command 10.6 / 6.8 mm off (3σ ~0.2 mm):
nothing but the marks located the GZU absolutely.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.common.errors import InputFileError
from pipeline.common.io import read_json
from pipeline.photogrammetry.lazma.locate import (
    SEARCH_MM,
    ControlPosition,
    PoseMatch,
    _subsample_peak,
    control_position_check,
)
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm
from tests.stages.test_register_arm import feed, run_stage

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from bad_input_mislabeled import hide_arm_marks  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CHECKER = ROOT / "bench" / "scenes" / "gzu_checker_small.yaml"
REF, CTL = "lazma/reference_left.png", "lazma/control_left.png"
FIELD = "lazma.control_command"
NAME = "align_lazma.control_position"


def _copy(src: Path, dst: Path, hide: bool, move: tuple[float, float] = (0.0, 0.0),
          registration: bool = True) -> Path:
    """A session copy for align_lazma alone (LAZMA, registration images, survey's left image), the arm
    marks painted over in the LAZMA images (``hide``), ``control_command`` moved by (Δaz °, Δr mm)."""
    skip = ["out", "calibration", "truth", "right.png"] + ([] if registration else ["registration"])
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*skip))
    if hide:
        for rel in (REF, CTL):
            assert cv2.imwrite(str(dst / rel), hide_arm_marks(cv2.imread(str(dst / rel), cv2.IMREAD_UNCHANGED)))
    m = yaml.safe_load((dst / "session.yaml").read_text())
    c = m["lazma"]["control_command"]
    c["az_deg"] += move[0]
    c["r_mm"] += move[1]
    (dst / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return dst


@pytest.fixture(scope="module")
def fed(bench_small_session: Path, tmp_path_factory) -> Path:
    return feed(bench_small_session, tmp_path_factory.mktemp("fed_ctl") / "out")


def _run(sess: Path, fed: Path, tmp: Path):
    out = tmp / "out"
    shutil.copytree(fed, out)
    return out, run_stage("align_lazma", sess, out, INPUTS, ["lazma"])


def _checks(out: Path) -> dict[str, dict]:
    return {c["name"]: c for c in read_json(out / "lazma.json")["checks"]}


def test_correct_pair_marks_hidden_passes(bench_small_session: Path, fed: Path, tmp_path: Path):
    """Marks painted over, the right command: control_position passes at most half its threshold,
    naming the control image and the command; no warning from it; the final command within 3σ."""
    sess = _copy(bench_small_session, tmp_path / "s", hide=True)
    out, res = _run(sess, fed, tmp_path)
    c = _checks(out)
    assert c["align_lazma.control_marks"]["result"] == "skipped", c["align_lazma.control_marks"]
    cp = c[NAME]
    assert cp["result"] == "pass" and cp["measured"] <= 0.5 * cp["threshold"], cp
    assert CTL in cp["files"] and any(FIELD in f for f in cp["files"]) and cp["threshold_basis"], cp
    assert not any(NAME in w for w in res.warnings), res.warnings
    lz = read_json(out / "lazma.json")
    assert miss_mm(lz, bench_small_session) <= 3 * lz["sigma_mm"]
    # what the final command assumes, said: the command confirmed to control_position's level
    assert lz["control_command_check"] == NAME and lz["control_command_confirmed_mm"] == cp["threshold"]
    assert res.metrics["control_command_confirmed_mm"] == cp["threshold"]


def test_correct_pair_with_marks_recorded(bench_small_session: Path, fed: Path, tmp_path: Path):
    """Marks seen: control_marks passes, and control_position is recorded beside it and passes too
    (it would only warn: control_marks is the refusal with marks)."""
    sess = _copy(bench_small_session, tmp_path / "s", hide=False)
    out, res = _run(sess, fed, tmp_path)
    c = _checks(out)
    assert c["align_lazma.control_marks"]["result"] == "pass", c["align_lazma.control_marks"]
    cp = c[NAME]
    assert cp["result"] == "pass" and cp["measured"] <= 0.5 * cp["threshold"], cp
    assert not any(NAME in w for w in res.warnings), res.warnings
    lz = read_json(out / "lazma.json")      # the marks decide how far the command is confirmed
    assert lz["control_command_check"] == "align_lazma.control_marks"
    assert lz["control_command_confirmed_mm"] == c["align_lazma.control_marks"]["threshold"]


@pytest.mark.parametrize("move", [(-1.0, 0.0), (0.0, -6.0)], ids=["az-1", "r-6"])
def test_moved_command_marks_hidden_refused(bench_small_session: Path, fed: Path, tmp_path: Path,
                                            move: tuple[float, float]):
    """Marks painted over, ``control_command`` moved by az −1° (10.6 mm at the GZU) or r −6 mm: exit 2
    naming the control image and ``lazma.control_command``, the distance and the question; no
    lazma.json written."""
    sess = _copy(bench_small_session, tmp_path / "s", hide=True, move=move)
    with pytest.raises(InputFileError) as ei:
        _run(sess, fed, tmp_path)
    e = ei.value
    assert CTL in e.where and FIELD in e.where, e.line()
    assert NAME in e.what and "another command" in e.what, e.line()
    assert not (tmp_path / "out" / "lazma.json").exists()


def test_without_registration_images(bench_small_session: Path, fed: Path, tmp_path: Path):
    """No registration image, marks hidden: skipped with the reason (not a refusal, no warning)."""
    sess = _copy(bench_small_session, tmp_path / "s", hide=True, registration=False)
    out, res = _run(sess, fed, tmp_path)
    cp = _checks(out)[NAME]
    assert cp["result"] == "skipped" and "no registration left image" in cp["evidence"], cp
    assert not any(NAME in w for w in res.warnings), res.warnings


def _m(name: str, e: tuple[float, float], peak: float = 0.6, ppm: float = 0.6) -> PoseMatch:
    return PoseMatch(name, np.array(e, float), peak, ppm)


def test_check_decides_only_when_the_poses_agree():
    """The record from the poses' matches: three poses agreeing near the prediction pass; agreeing
    10 mm off fail (exit 2 without marks, a warning with them), also when a third pose's match is a
    false peak far away; one pose 8 mm from the other two: no figure (skipped, with the poses' figures), never a refusal; a swapped pair's figure (the GZU the
    measured offset away) says so."""
    files = [REF, CTL]
    ok = ControlPosition([_m("p1", (0.3, -0.2)), _m("p2", (-0.4, 0.1)), _m("p3", (0.1, 0.5))])
    c = control_position_check(ok, 0.8, False, files)
    assert c.result == "pass" and c.threshold and c.threshold_basis and c.measured is not None, c
    off = ControlPosition([_m("p1", (10.3, -0.2)), _m("p2", (9.6, 0.1)), _m("p3", (10.1, 0.5))])
    c = control_position_check(off, 0.8, False, files)
    assert c.result == "fail" and abs(c.measured - 10.0) < 0.3 and "another command" in c.evidence, c
    assert control_position_check(off, 0.8, True, files).result == "warn"
    split = ControlPosition([_m("p1", (0.3, -0.2)), _m("p2", (-0.4, 0.1)), _m("p3", (8.0, 0.5))])
    assert not split.decided
    c = control_position_check(split, 0.8, False, files)
    assert c.result == "skipped" and "do not agree" in c.evidence and "p3 (+8.0, +0.5) mm" in c.evidence, c
    # two agreeing, the third a false peak far away: decided by the two
    gross = ControlPosition([_m("p1", (10.3, -0.2)), _m("p2", (9.6, 0.1)), _m("p3", (-40.0, 20.0), 0.4)])
    c = control_position_check(gross, 0.8, False, files)
    assert gross.decided and c.result == "fail" and abs(c.measured - 10.0) < 0.5, c
    c = control_position_check(off, 0.8, False, files, offset_mm=np.array([10.0, 0.2]))
    assert c.result == "fail" and "swapped" in c.evidence, c


@pytest.fixture(scope="module")
def checker(tmp_path_factory) -> tuple[Path, Path]:
    """gzu_checker_small rendered whole (its registration images are the templates), fed."""
    sess = rendered(str(CHECKER))
    return sess, feed(sess, tmp_path_factory.mktemp("fed_ctl_checker") / "out")


def test_checker_marks_hidden_decided(checker, tmp_path: Path):
    """gzu_checker_small, marks painted over, the right command: control_position is made (before the
    search was held to SEARCH_MM two of the three poses' peaks were false ones 63 and 72 mm away, above
    the right place's 0.24 and 0.28, and the check was skipped: a moved command went through) and passes
    at most half its threshold; the final command within 3σ."""
    sess0, fed = checker
    sess = _copy(sess0, tmp_path / "s", hide=True)
    out, res = _run(sess, fed, tmp_path)
    c = _checks(out)
    assert c["align_lazma.control_marks"]["result"] == "skipped", c["align_lazma.control_marks"]
    cp = c[NAME]
    assert cp["result"] == "pass" and cp["measured"] <= 0.5 * cp["threshold"], cp
    assert not any(NAME in w for w in res.warnings), res.warnings
    lz = read_json(out / "lazma.json")
    assert miss_mm(lz, sess0) <= 3 * lz["sigma_mm"]


def test_checker_moved_command_marks_hidden_refused(checker, tmp_path: Path):
    """gzu_checker_small, marks painted over, ``control_command`` az −1° (10.6 mm at the GZU): exit 2
    naming the control image and the command."""
    sess0, fed = checker
    sess = _copy(sess0, tmp_path / "s", hide=True, move=(-1.0, 0.0))
    with pytest.raises(InputFileError) as ei:
        _run(sess, fed, tmp_path)
    e = ei.value
    assert CTL in e.where and FIELD in e.where and NAME in e.what, e.line()


def test_peak_held_to_the_search():
    """The correlation peak is taken only where ``allowed``: a higher peak outside is passed over, the
    one inside found to a sub-sample by its neighbours."""
    yy, xx = np.mgrid[0:41, 0:41].astype(float)
    r = 0.9 * np.exp(-((xx - 35) ** 2 + (yy - 5) ** 2) / 4.0) + 0.4 * np.exp(-((xx - 12.3) ** 2 + (yy - 20.6) ** 2) / 4.0)
    i, j, v = _subsample_peak(r)
    assert abs(i - 5) < 0.1 and abs(j - 35) < 0.1 and v > 0.85
    allowed = np.hypot(xx - 20, yy - 20) <= SEARCH_MM / 3
    i, j, v = _subsample_peak(r, allowed)
    assert abs(i - 20.6) < 0.15 and abs(j - 12.3) < 0.15 and 0.35 < v < 0.45, (i, j, v)


def test_dim_reference_marks_hidden_aligns(bench_small_session: Path, fed: Path, tmp_path: Path):
    """Marks painted over and the reference (taken on the ground bench) at gain 0.7, gamma 1.2
    (``bench/trust_runs.py`` reference_dim): the stage aligns, the final command within 3σ of the
    window. Before, the change mask measured the window's difference over pixels that all differ (the
    tone everywhere, the GZU filling the smaller search region of a session without marks): exit 2,
    "GZU not visible enough to align"; now, where that finds too little, over the background around
    the region with the reference on the control's tone there."""
    from trust_runs import regrade
    sess = _copy(bench_small_session, tmp_path / "s", hide=True)
    regrade(sess, "reference_left.png", 0.7, 1.2)
    out, res = _run(sess, fed, tmp_path)
    lz = read_json(out / "lazma.json")
    assert miss_mm(lz, bench_small_session) <= 3 * lz["sigma_mm"], (miss_mm(lz, bench_small_session), lz["sigma_mm"])
    assert _checks(out)[NAME]["result"] == "pass", _checks(out)[NAME]
