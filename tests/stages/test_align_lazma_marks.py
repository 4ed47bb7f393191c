"""Stage align_lazma on GZUs unlike ours (issue 21), fed orientation and registration (see
test_register_arm), scored against the simulator's window centre.

bench/scenes/gzu_sectors_small.yaml reproduces the issue's failure: a GZU whose top carries only
four large plain sectors, and two finely textured brackets 30 mm below its top face inside the
search region. The direct method with every point on the top face (the method before issue 21)
missed by 0.67 mm with σ 0.16 mm (4.1 σ) on its seed-1 render; the SIFT method agreed with it.
gzu_sectors_wide_small: a strong wide-angle lens (fx 480 px, k1 −0.2), six sectors, the brackets
45 mm below the top, 8-bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.common.io import read_json
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm
from tests.stages.test_register_arm import feed, run_stage

ROOT = Path(__file__).resolve().parents[2]
SCENES = ("gzu_sectors_small", "gzu_sectors_wide_small")
CHECKS = ("align_lazma.marks_vs_points", "align_lazma.methods_agree", "align_lazma.reference_marks")


@pytest.fixture(scope="module", params=SCENES)
def sectors(request, tmp_path_factory):
    sess = rendered(str(ROOT / "bench" / "scenes" / f"{request.param}.yaml"), truth_only=True)
    out = feed(sess, tmp_path_factory.mktemp(f"fed_{request.param}") / "out")
    res = run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    return request.param, sess, out, res


def test_sectors_miss_within_sigma(sectors):
    """Miss ≤ 0.25 mm (goal at 1024²: 1 mm; measured 0.03–0.06 mm), within 3σ, σ below 0.3 mm;
    the result is the GZU points fitted with the arm marks."""
    name, sess, out, res = sectors
    lz = read_json(out / "lazma.json")
    miss = miss_mm(lz, sess)
    assert miss <= 0.25, (name, miss)
    assert miss <= 3 * lz["sigma_mm"] and lz["sigma_mm"] < 0.3, (name, miss, lz["sigma_mm"])
    assert lz["method"] == "combined" and lz["surfaces"]["mark"] >= 2, (name, lz["surfaces"])
    assert res.verdicts["lazma"] == "pass"


def test_sectors_points_and_surfaces(sectors):
    """lazma.json says which points were used and on which surface: the saved points carry a
    surface each, the counts add up to the points used, and the points at their own heights are
    where the brackets are (tens of mm below the top face) or above it (the arm), not on it."""
    name, sess, out, _ = sectors
    lz = read_json(out / "lazma.json")
    mp = lz["matched_points"]
    assert len(mp["surface"]) == len(mp["reference_px"]) and set(mp["surface"]) <= {"mark", "top face", "own height"}
    assert sum(lz["surfaces"].values()) == lz["n_inliers"]
    z = np.asarray(mp["height_oskm_mm"], float)
    own = np.asarray(mp["surface"]) == "own height"
    assert own.sum() >= 5, name
    assert np.median(np.abs(z[own] - lz["gzu_top_z_oskm_mm"])) > 15.0, (name, z[own] - lz["gzu_top_z_oskm_mm"])


def test_sectors_checks_and_sigma_parts(sectors):
    """The method comparisons are check records in lazma.json; the top-face-only direct method,
    which the brackets bias, is far from the marks in σ (a figure, the result does not use that
    model); the σ's systematic part is recorded by source."""
    name, sess, out, res = sectors
    lz = read_json(out / "lazma.json")
    by = {c["name"]: c for c in lz["checks"]}
    assert set(CHECKS) <= set(by), sorted(by)
    t = read_json(sess / "truth" / "truth.json")
    err_direct = float(np.linalg.norm(np.subtract(lz["methods"]["direct"]["offset_oskm_mm"],
                                                  t["lazma"]["offset_oskm_mm"])))
    if err_direct > 0.3:        # the old model's error is there: the comparison must see it
        assert lz["methods"]["direct"]["vs_marks_sigma"] > 4.5, (name, err_direct, lz["methods"]["direct"])
    err_marks = float(np.linalg.norm(np.subtract(lz["methods"]["marks"]["offset_oskm_mm"],
                                                 t["lazma"]["offset_oskm_mm"])))
    assert err_marks <= 0.15, (name, err_marks)
    s = lz["systematic_mm"]
    assert s["total"] >= s["floor"] > 0
    assert s["total"] ** 2 == pytest.approx(sum(v ** 2 for k, v in s.items() if k != "total"))


def test_anchored_fit_against_top_plane_on_synthetic_points(bench_small_session: Path, tmp_path: Path):
    """The mechanism, on exact projections through bench_small's fed rig: a horizontal motion of
    14 mm and 1°, two marks at their known heights, 10 GZU points on the top face and 40 on a
    bracket 30 mm below it (0.03 px noise). The top-face model takes them all for the top face
    and is biased by ≈ 3 % of the motion (> 0.3 mm); the fit anchored by the marks gives each
    bracket point its own height and the offset within 0.05 mm."""
    from pipeline.photogrammetry.kinematics import Command
    from pipeline.photogrammetry.lazma import fit_anchored, fit_motion
    from pipeline.photogrammetry.lazma.geometry import control_centre
    from pipeline.photogrammetry.rig import load_registration, load_rig

    out = feed(bench_small_session, tmp_path / "out")
    rig, reg = load_rig(out / "orientation.json"), load_registration(out / "registration.json")
    control = Command(-65.0, 620.0, -560.0)
    z_top = -500.0
    pivot = control_centre(control, reg)[:2]
    rng = np.random.default_rng(3)
    th, t = np.radians(1.0), np.array([-9.0, 10.7])
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def pts(n, z, spread):
        xy = pivot + rng.uniform(-spread, spread, (n, 2))
        return np.column_stack([xy, np.full(n, z)])

    marks = np.array([[pivot[0] - 90, pivot[1], z_top + 220.0], [pivot[0] + 20, pivot[1] - 15, z_top + 300.0]])
    P = np.concatenate([marks, pts(10, z_top, 40.0), pts(40, z_top - 30.0, 60.0)])
    Q = P.copy()
    Q[:, :2] = (P[:, :2] - pivot) @ R.T + pivot + t
    inv = reg.osk_to_oskm.inverse()
    uv_ref = rig.left.project(inv.apply(P), rig.osk_to_left)
    uv_ctl = rig.left.project(inv.apply(Q), rig.osk_to_left) + rng.normal(0, 0.03, (len(P), 2))
    info = np.repeat(np.eye(2)[None] / 0.03 ** 2, len(P), axis=0)
    true_off = R.T @ t
    top = fit_motion(uv_ref[2:], uv_ctl[2:], info[2:], rig, reg, control, z_top, z_top - 60.0)
    assert np.linalg.norm(top.geometry.offset_mm - true_off) > 0.3
    zk = np.concatenate([marks[:, 2], np.full(len(P) - 2, np.nan)])
    m0 = np.array([top.geometry.theta_rad, *(top.geometry.tau_mm - pivot + R @ pivot)])
    af = fit_anchored(uv_ref, uv_ctl, info, zk, rig, reg, control, z_top, m0)
    assert np.linalg.norm(af.geometry.offset_mm - true_off) < 0.05, af.geometry.offset_mm - true_off
    own = af.surface == "own height"
    assert own[12:].mean() > 0.9 and not own[2:12].any(), af.surface
    dz = af.heights_mm[12:][own[12:]] - (z_top - 30.0)     # height σ ≈ 2 mm at 0.03 px over 14 mm
    assert abs(float(np.median(dz))) < 1.5 and np.all(np.abs(dz) < 8.0), dz
