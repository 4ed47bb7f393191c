"""The survey consistency checks of ``build_dem`` (issue 20) on small renders, run on the true
orientation and registration (as tests/stages/test_build_dem.py): a survey pair that is a copy,
swapped, noise, of another camera pointing or of another session is refused before the dense
matching, naming both files; the DEM against the operator's picks warns when some disagree and
refuses when most do; the good sessions pass every check."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

import stages.build_dem as build_dem
from pipeline.common.errors import InputFileError
from pipeline.photogrammetry.geometry import rotvec_to_matrix
from pipeline.photogrammetry.rig import load_rig
from pipeline.session.manifest import load_session
from tests.conftest import ROOT, rendered
from tests.stages.test_build_dem import dem_run, make_ctx, write_true_geometry  # noqa: F401 (fixture)

PAIR = "survey/left.png, survey/right.png"
CHECKS = ("build_dem.survey_matches", "build_dem.survey_rows", "build_dem.survey_reversed", "build_dem.survey_yaw",
          "build_dem.picks_rays", "build_dem.picks_agree", "build_dem.picks_worst")


def _copy_survey(session, root: Path):
    """A session copy with only what build_dem reads (session.yaml and survey/)."""
    shutil.copytree(session.root, root, ignore=shutil.ignore_patterns("calibration", "registration", "lazma",
                                                                      "truth", "out"))
    return replace(session, root=root)


def _geometry(dem_run_) -> tuple[Path, Path]:
    out0, _, _ = dem_run_
    return out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json"


def _turned(img: np.ndarray, K: np.ndarray, axis, deg: float) -> np.ndarray:
    """The image of a camera turned by ``deg`` about ``axis`` (camera frame) about its centre."""
    H = K @ rotvec_to_matrix(np.radians(deg) * np.asarray(axis, float)) @ np.linalg.inv(K)
    return cv2.warpPerspective(img, H, img.shape[::-1], flags=cv2.INTER_LINEAR)


OTHER = ROOT / "bench" / "scenes" / "gzu_nomarks_small.yaml"
"""Another session of bench_small's geometry, lens and bit depth (seed 11: another terrain and rig
errors; the LAZMA tests' render, tests/stages/test_align_lazma_order.py, so no render of its own)."""


def _other_session() -> Path:
    return rendered(str(OTHER), truth_only=True)


def _other_session_right() -> np.ndarray:
    """survey/right.png of another session (:data:`OTHER`)."""
    return cv2.imread(str(_other_session() / "survey" / "right.png"), cv2.IMREAD_UNCHANGED)


CASES = {
    # case: (what to write into survey/ (left, right), words the refusal must carry)
    "copy": (lambda L, R, K: (L, L), "copy"),
    "swapped": (lambda L, R, K: (R, L), "swapped"),
    "noise": (lambda L, R, K: tuple(np.random.default_rng(k).integers(0, 256, L.shape, np.uint8) for k in (1, 2)),
              "another session"),
    "right camera pitched 0.5 deg": (lambda L, R, K: (L, _turned(R, K, [1, 0, 0], 0.5)), "another session"),
    "right camera rolled 1 deg": (lambda L, R, K: (L, _turned(R, K, [0, 0, 1], 1.0)), "another session"),
    "right of another session": (lambda L, R, K: (L, _other_session_right()), "another session"),
    # a yaw changes only the disparities (and the rows by θ·x·y): build_dem.survey_yaw
    "right camera yawed 0.3 deg": (lambda L, R, K: (L, _turned(R, K, [0, 1, 0], 0.3)), "right camera moved"),
    "right camera yawed -1 deg": (lambda L, R, K: (L, _turned(R, K, [0, 1, 0], -1.0)), "right camera moved"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_wrong_survey_pair_is_refused_before_matching(dem_run, tmp_path: Path, case):  # noqa: F811
    """Each wrong-pair class: InputFileError (exit 2) naming both survey images, the measured
    figure and what it suggests; no DEM file written (refused before the dense matching)."""
    _, _, session = dem_run
    s2 = _copy_survey(session, tmp_path / "s")
    L = cv2.imread(str(s2.root / "survey/left.png"), cv2.IMREAD_UNCHANGED)
    R = cv2.imread(str(s2.root / "survey/right.png"), cv2.IMREAD_UNCHANGED)
    K = load_rig(_geometry(dem_run)[0]).right.K
    make, words = CASES[case]
    left, right = make(L, R, K)
    cv2.imwrite(str(s2.root / "survey/left.png"), left)
    cv2.imwrite(str(s2.root / "survey/right.png"), right)
    with pytest.raises(InputFileError) as ei:
        build_dem.run(make_ctx(s2, _geometry(dem_run), tmp_path / "out"))
    assert ei.value.where == PAIR
    assert words in ei.value.what and "build_dem.survey_" in ei.value.what and "must be" in ei.value.what
    assert not (tmp_path / "out" / "dem" / "dem.tif").exists()


def test_good_pair_passes_every_check(dem_run):  # noqa: F811
    """bench_small: every check in dem.json, every one passing, with margin (measured: 0.995 of
    the matches consistent, median row residual 0.063 px, 0.042 reversed, 1 of 44 picks beyond 3 σ)."""
    out, res, _ = dem_run
    checks = {c["name"]: c for c in json.loads((out / "dem/dem.json").read_text())["checks"]}
    assert set(checks) == set(CHECKS)
    assert all(c["result"] == "pass" for c in checks.values()), checks
    assert checks["build_dem.survey_matches"]["measured"] >= 2 * checks["build_dem.survey_matches"]["threshold"]
    assert checks["build_dem.survey_rows"]["measured"] <= checks["build_dem.survey_rows"]["threshold"] / 4
    assert checks["build_dem.survey_reversed"]["measured"] <= checks["build_dem.survey_reversed"]["threshold"] / 4
    assert checks["build_dem.survey_yaw"]["measured"] <= checks["build_dem.survey_yaw"]["threshold"] / 4
    assert not any("build_dem." in w for w in res.warnings)


def _shift_picks(src: Path, dst: Path, every: int, dx_px: float) -> int:
    """picks.csv with the right x of every ``every``-th manual/target pick moved by ``dx_px``; the count moved."""
    lines = src.read_text().splitlines()
    out, n, k = [lines[0]], 0, 0
    for line in lines[1:]:
        f = line.split(",")
        if f[1] in ("manual", "target"):
            if k % every == 0:
                f[4] = f"{float(f[4]) + dx_px:.4f}"
                n += 1
            k += 1
        out.append(",".join(f))
    dst.write_text("\n".join(out) + "\n")
    return n


def test_picks_that_disagree_warn_and_most_refuse(dem_run, tmp_path: Path):  # noqa: F811
    """A quarter of the picks with the right point 3 px off (about 10 mm in height): a warning with
    the figure, the DEM written; every pick off: InputFileError naming survey/picks.csv."""
    _, _, session = dem_run
    s2 = _copy_survey(session, tmp_path / "some")
    n = _shift_picks(session.root / "survey/picks.csv", s2.root / "survey/picks.csv", 4, 3.0)
    assert n >= 8
    res = build_dem.run(make_ctx(s2, _geometry(dem_run), tmp_path / "out_some"))
    w = [x for x in res.warnings if x.startswith("build_dem.picks_agree")]
    assert len(w) == 1 and "picks by more than 3 σ" in w[0], res.warnings
    checks = {c["name"]: c for c in json.loads((tmp_path / "out_some/dem/dem.json").read_text())["checks"]}
    assert checks["build_dem.picks_agree"]["result"] == "warn"
    assert 0.1 < checks["build_dem.picks_agree"]["measured"] <= 0.5

    s3 = _copy_survey(session, tmp_path / "all")
    _shift_picks(session.root / "survey/picks.csv", s3.root / "survey/picks.csv", 1, 3.0)
    with pytest.raises(InputFileError) as ei:
        build_dem.run(make_ctx(s3, _geometry(dem_run), tmp_path / "out_all"))
    assert ei.value.where == "survey/picks.csv" and "build_dem.picks_agree" in ei.value.what
    assert not (tmp_path / "out_all" / "dem" / "dem.tif").exists()


def test_picks_of_another_session_are_refused(dem_run, tmp_path: Path):  # noqa: F811
    """bench_small's survey pair with the picks.csv of another session (:data:`OTHER`: another terrain
    and rig): their rays miss each other (measured: all 45, median 12.2 mm; with bench_small at seed 2,
    all 45, median 9.1 mm) → InputFileError naming survey/picks.csv."""
    _, _, session = dem_run
    s2 = _copy_survey(session, tmp_path / "s")
    shutil.copyfile(_other_session() / "survey/picks.csv", s2.root / "survey/picks.csv")
    with pytest.raises(InputFileError) as ei:
        build_dem.run(make_ctx(s2, _geometry(dem_run), tmp_path / "out"))
    assert ei.value.where == "survey/picks.csv" and "build_dem.picks_rays" in ei.value.what
    assert "are the picks of this session" in ei.value.what


@pytest.mark.parametrize("scene", ["lowtex10_512"])
def test_no_false_refusal_on_low_texture(scene, tmp_path: Path):
    """A hard good session for the pair check, low texture at 512 px (measured on lowtex10_512: 0.973
    consistent, rows 0.26 px against 1.04, 0.13 reversed against 0.5): every check passes."""
    root = rendered(str(ROOT / "bench" / "scenes" / f"{scene}.yaml"), truth_only=True)
    geom = write_true_geometry(root, tmp_path / "geometry")
    build_dem.run(make_ctx(load_session(root, check_images=False), geom, tmp_path / "out"))
    checks = json.loads((tmp_path / "out/dem/dem.json").read_text())["checks"]
    assert [c["result"] for c in checks] == ["pass"] * len(CHECKS), checks


def test_copied_right_image_exits_2_from_the_cli(bench_small_session: Path, tmp_path: Path):
    """The issue's case, through the CLI: survey/right.png a copy of survey/left.png (it was exit 0,
    0.15 % of the DEM known): exit 2, one error line naming both survey images and the copy."""
    from tests.conftest import run_cli
    root = tmp_path / "s"
    shutil.copytree(bench_small_session, root, ignore=shutil.ignore_patterns("out"))
    shutil.copyfile(root / "survey/left.png", root / "survey/right.png")
    write_true_geometry(root, root / "out")        # orientation.json, registration.json: build_dem's inputs
    r = run_cli("run", str(root), "--only", "build_dem")
    assert r.returncode == 2, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {PAIR}: the two images coincide") and "a copy of survey/left.png" in last
    assert not (root / "out/dem/dem.tif").exists()
