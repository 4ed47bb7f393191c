"""The LAZMA σ on GZUs and lenses unlike ours (issue 21): align_lazma alone, fed orientation and
registration (``feed``), scored against the simulator's window centre; and the chain's
propagation of the estimator as it is (``refit_geometry``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.common.io import read_json
from pipeline.photogrammetry.geometry import Camera, Transform
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.lazma import control_centre, fit_fixed
from pipeline.photogrammetry.lazma.anchored import refit_geometry
from pipeline.photogrammetry.lazma.heights import _move, _Rays
from pipeline.photogrammetry.rig import RIG_STATE_NAMES, Registration, Rig, perturb_registration, perturb_rig
from tests.conftest import rendered
from tests.stages.test_align_lazma import INPUTS, miss_mm
from tests.stages.test_register_arm import RIG_SIGMA, feed, run_stage

ROOT = Path(__file__).resolve().parents[2]

# tests/scenes/lazma_*_768.yaml: (miss bound, mm; σ bound, mm). Measured (fed, seed 7; BENCHMARKS.md,
# "LAZMA σ, its parts against truth"): miss / σ 0.040 / 0.099 mm (tele), 0.111 / 0.131 (strong
# wide-angle), 0.101 / 0.089 (azimuth-only offset). lazma_offset_small_768 (a 3.4 mm offset) is a
# bench session only (0.058 / 0.056 mm); its reference_roi case is tests/pipeline/test_lazma_roi_check.py.
VARIANTS = {
    "lazma_tele_768": (0.3, 0.3),           # fx 900 px at 768² (46° field), sectors GZU with brackets, 16-bit
    "lazma_fisheye_768": (0.5, 0.4),        # fx 340 px (97° field), k1 -0.30, stripes GZU, 8-bit
    "lazma_offset_az_768": (0.4, 0.3),      # sectors, brackets 45 mm below the top, 8-bit, -3.3° az offset
}


@pytest.fixture(scope="module", params=sorted(VARIANTS))
def lens_variant(request, tmp_path_factory):
    sess = rendered(str(ROOT / "tests" / "scenes" / f"{request.param}.yaml"), truth_only=True)
    out = feed(sess, tmp_path_factory.mktemp(f"fed_{request.param}") / "out")
    res = run_stage("align_lazma", sess, out, INPUTS, ["lazma"])
    return request.param, sess, out, res


def test_variant_miss_within_sigma(lens_variant):
    """Tele, strong wide-angle, an azimuth-only large offset (768²): the final
    command puts the simulated GZU within the variant's bound and within 3σ; σ below its bound;
    the result fitted with the arm marks."""
    name, sess, out, res = lens_variant
    lz = read_json(out / "lazma.json")
    miss = miss_mm(lz, sess)
    max_miss, max_sigma = VARIANTS[name]
    assert miss <= max_miss, (name, miss)
    assert miss <= 3 * lz["sigma_mm"], (name, miss, lz["sigma_mm"])
    assert lz["sigma_mm"] <= max_sigma, (name, lz["sigma_mm"])
    assert lz["method"] == "combined" and lz["surfaces"]["mark"] >= 2
    assert res.verdicts["lazma"] == "pass"


def test_variant_points_and_surfaces(lens_variant):
    """lazma.json says which points were used and on which surface: the counts per surface add
    up to the points used, each saved point names its surface, and the σ's parts are there."""
    name, sess, out, res = lens_variant
    lz = read_json(out / "lazma.json")
    assert sum(lz["surfaces"].values()) == lz["n_inliers"]
    mp = lz["matched_points"]
    assert len(mp["surface"]) == len(mp["reference_px"]) == len(mp["height_oskm_mm"]) > 0
    assert set(mp["surface"]) <= {"mark", "top face", "own height"}
    parts = lz["cov_parts_mm"]
    assert {"rig", "registration", "match"} <= set(parts)
    assert set(lz["systematic_mm"]) >= {"floor", "halves", "marks_vs_points", "sift", "total"}


# --------------------------------------------------------------------------- the chain's propagation


def _truth_geometry(session: Path) -> tuple[Rig, Registration, dict]:
    t = json.loads((session / "truth" / "truth.json").read_text())
    cams = {s: Camera.from_json(t["cameras"][s]) for s in ("left", "right")}
    rig = Rig(cams["left"], cams["right"], Transform.from_json(t["osk_to_left"], "osk", "left"),
              Transform.from_json(t["osk_to_right"], "osk", "right"), Transform.from_json(t["bsk_to_osk"], "bsk", "osk"))
    return rig, Registration(Transform.from_json(t["osk_to_oskm"], "osk", "oskm")), t


def test_refit_matches_a_full_fit(bench_small_session: Path):
    """Through a rig moved by 3σ and a registration moved by 1 mm / 0.5 mrad, the one-step refit
    that the σ propagates (``refit_geometry``) gives the offset that the fit run again gives
    (within 2 µm of a change of tens of µm)."""
    rig, reg, t = _truth_geometry(bench_small_session)
    w = np.asarray(t["lazma_window_center_oskm_mm"], float)
    from pipeline.photogrammetry.kinematics import oskm_to_command
    c = oskm_to_command(w)
    control = Command(c.az_deg + 1.2, c.r_mm + 8.0, -560.0)
    z_top = -580.0
    rng = np.random.default_rng(3)
    piv = control_centre(control, reg)[:2]
    # 2 marks 270 mm above the top, 15 points on the top face, 40 at heights of their own
    n_m, n_t, n_o = 2, 15, 40
    xy = piv + rng.uniform(-60, 60, (n_m + n_t + n_o, 2))
    z = np.concatenate([[z_top + 270, z_top + 280], np.full(n_t, z_top), z_top - rng.uniform(5, 40, n_o)])
    P = np.column_stack([xy, z])
    m = np.array([np.radians(-0.8), -9.0, 6.0])
    ref_to_ctl = _move(P, -m, piv)         # reference positions (the GZU moved back by the motion)
    rays_tmp = _Rays(np.zeros((1, 2)), rig, reg)
    oskm_to_left = rays_tmp.oskm_to_left
    uv_ref = rig.left.project(ref_to_ctl, oskm_to_left)
    uv_ctl = rig.left.project(_move(ref_to_ctl, m, piv), oskm_to_left)
    info = np.repeat(np.eye(2)[None] / 0.05 ** 2, len(P), axis=0)
    free = np.zeros(len(P), bool)
    free[n_m + n_t:] = True
    m_fit, z_fit, off0, _, _, _, _ = fit_fixed(uv_ref, uv_ctl, info, z, free, rig, reg, control, m)
    refit = refit_geometry(uv_ref, uv_ctl, info, z_fit, free, rig, reg, control, m_fit)
    assert np.allclose(refit(rig, reg).offset_mm, off0, atol=1e-6)
    d_rig = 3 * RIG_SIGMA * np.where(np.arange(len(RIG_STATE_NAMES)) % 2 == 0, 1.0, -1.0)
    d_reg = np.array([5e-4, -3e-4, 2e-4, 1.0, -1.0, 1.0, 0.0, 0.0])
    r2, g2 = perturb_rig(rig, d_rig), perturb_registration(reg, d_reg)
    full = fit_fixed(uv_ref, uv_ctl, info, z_fit, free, r2, g2, control, m_fit)[2]
    one = refit(r2, g2).offset_mm
    assert np.linalg.norm(full - off0) > 0.01
    assert np.linalg.norm(one - full) < 0.002, (one - off0, full - off0)


def test_combination_systematic_is_the_joint_fits_share():
    """Marks and points 0.4 mm apart (σ 0.01 mm each): the joint fit halfway between them is off
    by 0.2 mm whichever is right (σ per axis √(0.2² / 2) less the noise's share); the joint fit on
    one of them is off by 0 or 0.4 mm (mean square 0.08 mm²); within the noise, no systematic part."""
    from pipeline.photogrammetry.lazma.anchored import combination_systematic
    a, b, C = np.array([1.0, 2.0]), np.array([0.6, 2.0]), 1e-4 * np.eye(2)
    share = (0.16 - 4e-4) / 0.16
    assert combination_systematic(a, C, b, C, (a + b) / 2) == pytest.approx(np.sqrt(0.04 * share / 2), rel=1e-9)
    assert combination_systematic(a, C, b, C, a) == pytest.approx(np.sqrt(0.08 * share / 2), rel=1e-9)
    assert combination_systematic(a, C, a + 0.01, C, a) == 0.0
