"""pipeline.photogrammetry.targets and pipeline.photogrammetry.propagation on a synthetic rig: triangulation, epipolar
residual, refinement along the epipolar line, commands, reachability, DEM heights and the
propagated covariance."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.geometry import Transform
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.propagation import ChainState, chain_covariance
from pipeline.photogrammetry.rig import Registration
from pipeline.photogrammetry.targets import (
    DemGridInfo,
    command_for_point,
    dem_height,
    dem_pick_chain,
    dem_slope,
    epipolar_residual_px,
    frames_of,
    pick_to_oskm,
    reachability,
    realized_point,
    refine_right_pick,
    triangulate_osk,
)
from pipeline.session.manifest import Limits
from tests.pipeline.test_registration import OSK_TO_OSKM, synthetic_rig

GROUND_Z = -750.0
LIMITS = Limits(az_deg=[-120.0, 120.0], r_mm=[250.0, 1100.0], h_mm=[-900.0, -100.0])


def ground_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth random-looking albedo on the OSKM ground plane (deterministic)."""
    v = np.zeros_like(x)
    rng = np.random.default_rng(11)
    for _ in range(40):
        k = rng.normal(0, 0.35, 2)
        v += np.cos(k[0] * x + k[1] * y + rng.uniform(0, 6.3))
    return 0.5 + 0.08 * v


def render_ground(rig, side: str) -> np.ndarray:
    """The textured ground plane z = GROUND_Z (OSKM) seen by one camera (one sample per pixel)."""
    cam = rig.camera(side)
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    osk_to_cam = rig.osk_to(side)
    oskm_to_cam = osk_to_cam @ OSK_TO_OSKM.inverse()
    d = cam.rays(uv) @ oskm_to_cam.R
    c = oskm_to_cam.src_origin_from_dst()
    lam = (GROUND_Z - c[2]) / d[:, 2]
    P = c + lam[:, None] * d
    img = ground_texture(P[:, 0], P[:, 1])
    img[lam <= 0] = 0.0
    return img.reshape(cam.height, cam.width).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    rig = synthetic_rig(512, 362.5)
    reg = Registration(OSK_TO_OSKM, 1.002, 2.5)
    return rig, reg, render_ground(rig, "left"), render_ground(rig, "right")


def project_both(rig, X_oskm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = OSK_TO_OSKM.inverse().apply(X_oskm[None])
    return rig.left.project(X, rig.osk_to_left)[0], rig.right.project(X, rig.osk_to_right)[0]


def test_triangulation_frames_roundtrip(scene):
    """A point projected into both cameras triangulates back (1e-6 mm) in OSK, BSK and OSKM."""
    rig, reg, _, _ = scene
    Xm = np.array([-200.0, 800.0, GROUND_Z])
    uvl, uvr = project_both(rig, Xm)
    X_osk, gap = triangulate_osk(uvl, uvr, rig)
    fr = frames_of(X_osk, rig, reg)
    assert gap < 1e-6 and np.linalg.norm(fr["xyz_oskm"] - Xm) < 1e-6
    assert np.linalg.norm(rig.bsk_to_osk.apply(fr["xyz_bsk"]) - X_osk) < 1e-9
    assert np.linalg.norm(pick_to_oskm(rig, reg, np.concatenate([uvl, uvr])) - Xm) < 1e-6


def test_epipolar_residual(scene):
    """Corresponding picks have ~0 residual; a right pick moved 3 px across the line has ~3 px."""
    rig, _, _, _ = scene
    uvl, uvr = project_both(rig, np.array([100.0, 900.0, GROUND_Z]))
    assert abs(epipolar_residual_px(uvl, uvr, rig)) < 1e-6
    assert abs(abs(epipolar_residual_px(uvl, uvr + [0.0, 3.0], rig)) - 3.0) < 0.15


def test_refinement_recovers_right_pick(scene):
    """A right pick 1.3 px off along the epipolar line is refined to within 0.05 px of the truth."""
    rig, reg, L, R = scene
    up = reg.osk_to_oskm.R.T @ np.array([0.0, 0.0, 1.0])
    for Xm in (np.array([-250.0, 750.0, GROUND_Z]), np.array([150.0, 1000.0, GROUND_Z])):
        uvl, uvr = project_both(rig, Xm)
        d = rig.right.project(OSK_TO_OSKM.inverse().apply(Xm[None] * [1, 1.002, 1]), rig.osk_to_right)[0] - uvr
        rf = refine_right_pick(L, R, uvl, uvr + 1.3 * d / np.linalg.norm(d), rig, 7, 5.0, 0.6, 0.03, up)
        assert rf.ok, rf.reason
        assert np.linalg.norm(rf.uv_right - uvr) < 0.05
        assert 0.03 <= rf.sigma_px < 0.2


def test_refinement_fails_without_texture(scene):
    """A blank image gives a refinement failure with a reason, never a silent result."""
    rig, _, L, _ = scene
    uvl, uvr = project_both(rig, np.array([-250.0, 750.0, GROUND_Z]))
    rf = refine_right_pick(np.full_like(L, 0.5), np.full_like(L, 0.5), uvl, uvr, rig, 7, 5.0, 0.6, 0.03)
    assert not rf.ok and rf.reason


def test_command_compensates_radial_error(scene):
    """The command for a point, realized by the arm with the estimated radial error, lands on it."""
    _, reg, _, _ = scene
    X = np.array([-300.0, 700.0, -650.0])
    cmd = command_for_point(X, reg)
    assert np.linalg.norm(realized_point(cmd, reg.r_scale, reg.dr_mm) - X) < 1e-9
    assert cmd.r_mm != pytest.approx(np.hypot(X[0], X[1]))


@pytest.mark.parametrize("cmd, word", [(Command(0, 1200, -500), "r "), (Command(130, 600, -500), "az "),
                                       (Command(0, 600, -950), "h ")])
def test_reachability_reasons(cmd, word):
    """A command outside a limit is unreachable, with the limit named in the reason."""
    ok, why = reachability(cmd, LIMITS)
    assert not ok and why.startswith(word)
    assert reachability(Command(0, 600, -500), LIMITS) == (True, None)


def test_dem_height_bilinear_and_failures():
    """Bilinear height on a tilted plane is exact; outside or NaN cells give a reason."""
    info = DemGridInfo((-100.0, 400.0), 5.0, (20, 30))
    r, c = np.mgrid[0:20, 0:30]
    dem = (-700.0 + 0.5 * (c * 5.0) - 0.25 * (r * 5.0)).astype(np.float32)
    z, spread = dem_height(dem, info, -100 + 37.3, 400 + 41.9)
    assert z == pytest.approx(-700 + 0.5 * 37.3 - 0.25 * 41.9, abs=1e-3) and spread < 1e-3
    assert "outside" in dem_height(dem, info, -200.0, 450.0)
    dem[8, 7] = np.nan
    assert "no height" in dem_height(dem, info, -100 + 7.2 * 5, 400 + 8.1 * 5)


def test_pick_covariance_matches_monte_carlo(scene):
    """The propagated pick covariance of a raw triangulation matches 400 perturbed picks (20 %)."""
    rig, reg, _, _ = scene
    uvl, uvr = project_both(rig, np.array([-100.0, 950.0, GROUND_Z]))
    meas = np.concatenate([uvl, uvr])
    f = lambda r, g, m: pick_to_oskm(r, g, m)  # noqa: E731
    x0, cov = chain_covariance(f, rig, reg, meas, 0.09 * np.eye(4), ChainState(None, None, None))
    rng = np.random.default_rng(5)
    S = np.array([f(rig, reg, meas + rng.normal(0, 0.3, 4)) for _ in range(400)])
    ratio = np.sqrt(np.trace(np.cov(S.T)) / np.trace(cov.total))
    assert 0.8 < ratio < 1.2


def test_refinement_flags_mismatch(scene):
    """A right pick 20 px along the epipolar line from the true point has no correlation peak
    near it: the failure says the picks do not correspond."""
    rig, reg, L, R = scene
    Xm = np.array([-250.0, 750.0, GROUND_Z])
    uvl, uvr = project_both(rig, Xm)
    d = rig.right.project(OSK_TO_OSKM.inverse().apply(Xm[None] * [1, 1.002, 1]), rig.osk_to_right)[0] - uvr
    rf = refine_right_pick(L, R, uvl, uvr + 20 * d / np.linalg.norm(d), rig, 7, 5.0, 0.6, 0.03)
    assert not rf.ok and rf.mismatch


# --------------------------------------------------------------------------- curved surface

BUMP_CENTRE, BUMP_HEIGHT, BUMP_WIDTH = np.array([-150.0, 850.0]), 20.0, 60.0   # mm, OSKM


def bump_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A Gaussian mound on the ground plane (OSKM, mm): curved at the scale of a matching patch."""
    r2 = (x - BUMP_CENTRE[0]) ** 2 + (y - BUMP_CENTRE[1]) ** 2
    return GROUND_Z + BUMP_HEIGHT * np.exp(-r2 / (2 * BUMP_WIDTH ** 2))


def render_bump(rig, side: str) -> np.ndarray:
    """The textured mound seen by one camera: each pixel's ray meets the height field by bisection."""
    cam = rig.camera(side)
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    oskm_to_cam = rig.osk_to(side) @ OSK_TO_OSKM.inverse()
    d = cam.rays(np.stack([uu.ravel(), vv.ravel()], 1)) @ oskm_to_cam.R
    c = oskm_to_cam.src_origin_from_dst()
    lo = (GROUND_Z + BUMP_HEIGHT + 1.0 - c[2]) / d[:, 2]
    hi = (GROUND_Z - 1.0 - c[2]) / d[:, 2]
    for _ in range(32):
        mid = 0.5 * (lo + hi)
        P = c + mid[:, None] * d
        above = P[:, 2] > bump_height(P[:, 0], P[:, 1])
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    P = c + 0.5 * (lo + hi)[:, None] * d
    return ground_texture(P[:, 0], P[:, 1]).reshape(cam.height, cam.width).astype(np.float32)


@pytest.fixture(scope="module")
def bump_scene():
    rig = synthetic_rig(1024, 725.0)
    return rig, render_bump(rig, "left"), render_bump(rig, "right")


def test_second_order_match_removes_curvature_bias(bump_scene):
    """On a curved surface an affine patch (r = 10 px) is biased along the epipolar line by
    far more than its σ; the second-order warp matches the true correspondence to 0.03 px and
    its σ covers the error."""
    rig, L, R = bump_scene
    up = OSK_TO_OSKM.R.T @ np.array([0.0, 0.0, 1.0])
    for dx, dy in ((0.0, 0.0), (40.0, 0.0), (-40.0, 20.0)):
        x, y = BUMP_CENTRE[0] + dx, BUMP_CENTRE[1] + dy
        uvl, uvr = project_both(rig, np.array([x, y, float(bump_height(x, y))]))
        aff = refine_right_pick(L, R, uvl, uvr + [0.7, 0.1], rig, 10, 5.0, 0.6, 0.0, up, second_order=False)
        quad = refine_right_pick(L, R, uvl, uvr + [0.7, 0.1], rig, 10, 5.0, 0.6, 0.0, up, second_order=True)
        assert aff.ok and quad.ok, (aff.reason, quad.reason)
        e_aff = float((aff.uv_right - uvr) @ aff.tangent)
        e_quad = float(np.linalg.norm(quad.uv_right - uvr))
        assert abs(e_aff) > 0.08 and abs(e_aff) > 5 * aff.sigma_px
        assert e_quad < 0.03 and e_quad < 4 * quad.sigma_px + 0.005


def test_dem_slope_and_chain(scene):
    """The DEM slope of a tilted plane is exact; a DEM pick's height moves with the registration
    (a tz shift of 1 mm moves it by 1 mm) and its placement follows."""
    _, reg, _, _ = scene
    rig = scene[0]
    info = DemGridInfo((-400.0, 500.0), 5.0, (100, 120))
    r, c = np.mgrid[0:100, 0:120]
    dem = (GROUND_Z + 0.2 * (c * 5.0) - 0.1 * (r * 5.0)).astype(np.float32)
    assert np.allclose(dem_slope(dem, info, -200.0, 700.0), [0.2, -0.1], atol=1e-4)
    dem[50, 40] = np.nan
    assert np.all(dem_slope(dem, info, -400 + 40 * 5.0, 500 + 50 * 5.0) == 0)
    x = np.array([-150.0, 850.0, GROUND_Z])
    f = dem_pick_chain(x, OSK_TO_OSKM.inverse().apply(x), rig, reg, np.zeros(2), reg.r_scale, reg.dr_mm)
    y0 = f(rig, reg, np.zeros(1))
    assert y0[0] == pytest.approx(GROUND_Z, abs=1e-6)
    assert np.linalg.norm(y0[1:] - x) < 1e-6
    moved = Registration(Transform(OSK_TO_OSKM.R, OSK_TO_OSKM.t + [0, 0, 1.0], "osk", "oskm"), reg.r_scale, reg.dr_mm)
    assert f(rig, moved, np.zeros(1))[0] == pytest.approx(GROUND_Z + 1.0, abs=1e-6)
    assert f(rig, reg, np.array([0.5]))[3] == pytest.approx(GROUND_Z + 0.5, abs=1e-6)


def test_residual_correlation_factor_white_and_blurred():
    """White residuals: the factor stays near 1; residuals blurred over a few pixels (as a
    rendered or real image's noise and texture misfit are): well above 2, so the matching σ
    grows by its root; a field constant along rows is capped at ρ 0.9."""
    import cv2

    from pipeline.photogrammetry.targets import residual_correlation_factor

    rng = np.random.default_rng(3)
    white = [residual_correlation_factor(rng.normal(size=(15, 15))) for _ in range(200)]
    assert 0.9 < float(np.mean(white)) < 1.5 and max(white) < 2.5
    blurred = [residual_correlation_factor(cv2.GaussianBlur(rng.normal(size=(31, 31)), (0, 0), 1.2)[8:-8, 8:-8])
               for _ in range(50)]
    assert min(blurred) > 2.5
    rows = np.repeat((-1.0) ** np.arange(15)[:, None], 15, axis=1)   # ρ 1 along rows, −1 across
    assert abs(residual_correlation_factor(rows) - 19.0) < 1e-6      # ρx capped at 0.9, ρy at 0: 1.9/0.1
