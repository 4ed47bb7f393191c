"""The metrology stages' speed-ups (issue 22) give the numbers of what they replace, each against
the computation it replaced on a synthetic rig: register_arm's marks adjustment (Gauss–Newton with
an analytic Jacobian against scipy's Levenberg–Marquardt on differences), its batched GZU
measurement and warm-started refits, orient's rig covariance (exact columns, closed-form rotation
increments), compute_targets' placement grid and DEM picks (the map's vectorized chain, the picks
propagated together), and the map's undistortion started from the base camera's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares

from pipeline.photogrammetry.adjustment import (
    Flags,
    _small_rotvec,
    _steps,
    make_layout,
    pack,
    rig_covariance,
    rig_state_function,
)
from pipeline.photogrammetry.geometry import matrix_to_rotvec, rotvec_to_matrix
from pipeline.photogrammetry.marks_chi2 import _adjust_marks, _marks_jacobian, _project_marks
from pipeline.photogrammetry.propagation import ChainState, chain_covariance
from pipeline.photogrammetry.registration import (
    RadialChoice,
    _rotvec_matrix,
    fit_osk_to_oskm,
    fit_rigid,
    fit_state,
    gzu_of_poses,
    measure_pose,
    pose_pixels,
)
from pipeline.photogrammetry.rig import Registration
from pipeline.photogrammetry.targets import DemGridInfo, dem_pick_chain, dem_pick_placement, dem_picks_chain
from tests.pipeline.test_adjustment import POSITIONS, _solve, make_scene
from tests.pipeline.test_registration import DESIGN, OSK_TO_OSKM, POSES, pose_marks, synthetic_rig


def _reference_marks_adjustment(marks, px, cov, rig, R0, t0):
    """The adjustment before issue 22: scipy's Levenberg–Marquardt on forward differences (run
    here to its tightest tolerances)."""
    L = np.linalg.cholesky(cov)

    def resid(x):
        X = marks @ (_rotvec_matrix(x[:3]) @ R0).T + t0 + x[3:]
        return solve_triangular(L, _project_marks(X, rig) - px, lower=True)

    sol = least_squares(resid, np.zeros(6), method="lm", x_scale=np.r_[np.full(3, 1e-3), np.ones(3)],
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    r = resid(sol.x)
    return float(r @ r), L @ r


@pytest.mark.parametrize("moved_px", [0.0, 0.8])
def test_marks_adjustment_equals_levenberg_marquardt(moved_px):
    """χ² and residuals of every pose, with all marks and with each left out (two marks leave a
    rotation free), as the replaced solver's (its forward differences stop it up to 1e-9 of χ² and
    3e-6 px from the minimum Gauss–Newton reaches)."""
    rig = synthetic_rig()
    rng = np.random.default_rng(5)
    for k, c in enumerate(POSES):
        pm = pose_marks(rig, c, f"p{k}", rng, sigma=0.05)
        px, sg = pose_pixels(pm, DESIGN)
        px[1] += moved_px                   # one mark's left y off: a χ² of hundreds
        pg = measure_pose(pm, DESIGN, rig)
        R0, t0 = fit_rigid(DESIGN.marks_pskm, pg.marks_osk)
        cov = np.diag(sg ** 2) + 1e-4 * np.eye(len(px))
        for keep in (np.ones(3, bool), *[np.arange(3) != j for j in range(3)]):
            sel = np.repeat(keep, 4)
            args = (DESIGN.marks_pskm[keep], px[sel], cov[np.ix_(sel, sel)], rig, R0, t0)
            c2, r = _adjust_marks(*args)
            c2_ref, r_ref = _reference_marks_adjustment(*args)
            # the replaced solver's minimum to its own tolerance (ftol 1e-8; measured within 2e-9)
            assert abs(c2 - c2_ref) <= 1e-8 * max(1.0, c2_ref), (k, keep, c2, c2_ref)
            assert np.max(np.abs(r - r_ref)) < 1e-4       # px (measured 1.3e-5; the marks σ 0.05)


def test_marks_jacobian_equals_central_differences():
    rig = synthetic_rig()
    pg = measure_pose(pose_marks(rig, POSES[1], "p", np.random.default_rng(1)), DESIGN, rig)
    R0, t0 = fit_rigid(DESIGN.marks_pskm, pg.marks_osk)
    w = np.array([0.02, -0.01, 0.03])

    def f(x):
        return _project_marks(DESIGN.marks_pskm @ (_rotvec_matrix(x[:3]) @ R0).T + t0 + x[3:], rig)

    x = np.r_[w, 1.0, -2.0, 0.5]
    M = DESIGN.marks_pskm @ (_rotvec_matrix(w) @ R0).T
    J = _marks_jacobian(M + t0 + x[3:], M, w, rig)
    h = np.r_[np.full(3, 1e-7), np.full(3, 1e-5)]
    ref = np.stack([(f(x + h[k] * np.eye(6)[k]) - f(x - h[k] * np.eye(6)[k])) / (2 * h[k]) for k in range(6)], 1)
    assert np.max(np.abs(J - ref) / np.abs(ref).max(0)) < 1e-6


def test_batched_gzu_and_warm_refit_equal_the_per_pose_ones():
    """gzu_of_poses (one triangulation, a ray cache) gives measure_pose's GZU centres; fit_state
    from a nearby fit reaches fit_osk_to_oskm's state."""
    rig = synthetic_rig()
    rng = np.random.default_rng(7)
    pms = [pose_marks(rig, c, f"p{k}", rng, r_scale=1.002, dr=2.0) for k, c in enumerate(POSES)]
    one = np.array([measure_pose(pm, DESIGN, rig).gzu_osk for pm in pms])
    cache: dict = {}
    assert np.max(np.abs(gzu_of_poses(pms, DESIGN, rig, cache) - one)) < 1e-9
    assert np.max(np.abs(gzu_of_poses(pms, DESIGN, rig, cache) - one)) < 1e-9     # from the cache
    cov = np.array([measure_pose(pm, DESIGN, rig).cov for pm in pms])
    cmds = list(POSES)
    base = fit_osk_to_oskm(one, cov, cmds, RadialChoice(True, True))
    moved = one + rng.normal(scale=0.05, size=one.shape)
    ref = fit_osk_to_oskm(moved, cov, cmds, RadialChoice(True, True))
    st = fit_state(moved, cov, cmds, base)
    assert np.linalg.norm(matrix_to_rotvec(st.osk_to_oskm.R @ ref.osk_to_oskm.R.T)) < 1e-12
    assert np.max(np.abs(st.osk_to_oskm.t - ref.osk_to_oskm.t)) < 1e-8
    assert abs(st.r_scale - ref.r_scale) < 1e-12 and abs(st.dr_mm - ref.dr_mm) < 1e-8


def test_rig_covariance_equals_full_central_differences():
    obs, _, _ = make_scene(seed=3)
    adj = _solve(obs, Flags(baseline=True))
    lay, x = adj.layout, adj.x
    g = rig_state_function(lay, x)
    h = _steps(x, lay)
    G = np.stack([(g(x + h[k] * np.eye(len(x))[k]) - g(x - h[k] * np.eye(len(x))[k])) / (2 * h[k])
                  for k in range(len(x))], 1)
    ref = G @ adj.covariance @ G.T
    new = rig_covariance(adj)
    s_ref, s_new = np.sqrt(np.diag(ref)), np.sqrt(np.diag(new))
    live = s_ref > 0
    assert np.array_equal(live, s_new > 0)
    assert np.max(np.abs(s_new[live] / s_ref[live] - 1)) < 1e-6
    corr = lambda C, s: C[np.ix_(live, live)] / np.outer(s[live], s[live])  # noqa: E731
    assert np.max(np.abs(corr(new, s_new) - corr(ref, s_ref))) < 1e-6
    assert make_layout(adj.solution, POSITIONS, "to_center", Flags(baseline=True)).names == lay.names
    assert np.allclose(pack(adj.solution, lay), x)


def test_small_rotation_vector_equals_scipys():
    rng = np.random.default_rng(2)
    for scale in (0.0, 1e-12, 1e-9, 1e-7, 1e-4, 0.01, 0.09, 0.5, 3.0):
        for _ in range(40):
            w = rng.normal(size=3) * scale
            assert np.allclose(_small_rotvec(rotvec_to_matrix(w)), matrix_to_rotvec(rotvec_to_matrix(w)),
                               rtol=1e-11, atol=1e-17), w


def _chain_state(rng) -> ChainState:
    d = np.r_[[0.5, 0.5, 0.4, 0.4, 1e-3, 1e-3, 2e-4, 2e-4, 0.0, 1e-4, 1e-4, 1e-4, 0.05, 0.05, 0.05]] ** 2
    rig_cov = np.diag(np.r_[d, d])
    G = rng.normal(scale=0.3, size=(8, 30)) * np.r_[np.full(3, 1e-4), np.full(3, 0.1), 1e-5, 0.1][:, None]
    reg_cov = np.diag(np.r_[np.full(3, 1e-5), np.full(3, 0.2), 1e-4, 0.5] ** 2)
    return ChainState(rig_cov, reg_cov, G, np.diag(np.r_[np.zeros(6), 1e-4, 0.0] ** 2))


def _dem(info: DemGridInfo) -> np.ndarray:
    r, c = np.mgrid[0:info.shape[0], 0:info.shape[1]]
    z = -750.0 + 0.2 * c * info.cell_mm - 0.1 * r * info.cell_mm + 3 * np.sin(c / 3.0) * np.cos(r / 4.0)
    z[20:24, 30:33] = np.nan
    return z.astype(np.float32)


def test_dem_pick_placement_equals_the_per_point_propagation():
    """The placement grid's values (the map's vectorized chain) against chain_covariance of each
    point's dem_pick_chain (what the grid computed before), to 1e-6."""
    rig, rng = synthetic_rig(512, 362.5), np.random.default_rng(4)
    reg, state = Registration(OSK_TO_OSKM, 1.002, 2.5), _chain_state(rng)
    info = DemGridInfo((-400.0, 500.0), 5.0, (60, 80))
    dem = _dem(info)
    sig = np.full(dem.shape, 0.2, np.float32)
    sig[::7, ::5] = 0.9
    xy = np.stack([info.origin_mm[0] + 5.0 * rng.integers(0, 80, 40), info.origin_mm[1] + 5.0 * rng.integers(0, 60, 40)], 1)
    xy[0] = [info.origin_mm[0] + 5.0 * 31, info.origin_mm[1] + 5.0 * 21]          # in the hole: NaN
    r3, sz, vz, tr = dem_pick_placement(xy, dem, info, sig, rig, reg, state, reg.r_scale, reg.dr_mm, 0.3)
    assert np.isnan(r3[0]) and np.isnan(sz[0])
    from pipeline.photogrammetry.targets import _bilinear, dem_height, dem_slope, nearest_cell_centre

    for i in range(1, len(xy)):
        x, y = xy[i]
        hz = dem_height(dem, info, x, y)
        if isinstance(hz, str):
            assert np.isnan(r3[i])
            continue
        s = max(0.3, hz[1], _bilinear(sig, info, *nearest_cell_centre(info, x, y)) or 0.0)
        P = np.array([x, y, hz[0]])
        f = dem_pick_chain(P, OSK_TO_OSKM.inverse().apply(P), rig, reg, dem_slope(dem, info, x, y),
                           reg.r_scale, reg.dr_mm)
        _, pc = chain_covariance(f, rig, reg, np.zeros(1), np.zeros((1, 1)), state, meas_steps=np.zeros(1))
        C = pc.rig + pc.reg
        assert abs(vz[i] / C[0, 0] - 1) < 1e-6 and abs(tr[i] / np.trace(C[1:, 1:]) - 1) < 1e-6
        assert abs(sz[i] - np.sqrt(C[0, 0] + s * s)) < 1e-6 * sz[i]
        assert abs(r3[i] - 3 * np.sqrt(np.trace(C[1:, 1:]) + s * s)) < 1e-6 * r3[i]


def test_dem_picks_propagated_together_equal_each_alone():
    rig, rng = synthetic_rig(512, 362.5), np.random.default_rng(6)
    reg, state = Registration(OSK_TO_OSKM, 1.002, 2.5), _chain_state(rng)
    P = np.array([[-150.0, 850.0, -750.0], [-60.0, 900.0, -742.0], [-220.0, 790.0, -755.0]])
    X = OSK_TO_OSKM.inverse().apply(P)
    slope = np.array([[0.1, -0.2], [0.0, 0.0], [-0.3, 0.05]])
    sz = np.array([0.3, 0.8, 0.5])
    f = dem_picks_chain(P, X, rig, reg, slope, reg.r_scale, reg.dr_mm)
    _, pc = chain_covariance(f, rig, reg, np.zeros(3), np.diag(sz ** 2), state)
    for i in range(3):
        g = dem_pick_chain(P[i], X[i], rig, reg, slope[i], reg.r_scale, reg.dr_mm)
        _, one = chain_covariance(g, rig, reg, np.zeros(1), np.array([[sz[i] ** 2]]), state)
        b = slice(4 * i, 4 * i + 4)
        for part in ("rig", "reg", "meas", "reg_fixed"):
            A, B = getattr(pc, part)[b, b], getattr(one, part)
            assert np.max(np.abs(A - B)) <= 1e-9 * max(np.max(np.abs(B)), 1e-30), part
        others = np.r_[0:4 * i, 4 * i + 4:12].astype(int)
        assert np.all(pc.meas[np.ix_(others, np.r_[b])] == 0)          # the DEM's error is each pick's own


def test_undistortion_from_a_start_equals_from_scratch():
    rig = synthetic_rig()
    rng = np.random.default_rng(8)
    uv = rng.uniform(0, 1023, size=(500, 2))
    base = rig.left.undistort_normalized(uv)
    cam = rig.left.with_params(fx=rig.left.fx + 0.4, cx=rig.left.cx - 0.3, dist=rig.left.dist + [2e-3, -1e-3, 0, 0, 0])
    assert np.max(np.abs(cam.undistort_normalized(uv, start=base) - cam.undistort_normalized(uv))) < 1e-13
