"""The joint adjustment on synthetic projections (no images): it recovers the rig, its σ are
honest, outliers are rejected with reasons, the PnP start works from nominal values alone."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.adjustment import (Flags, Observations, adjust, left_angles, left_rotation,
                                                parameter_table, rig_covariance)
from pipeline.photogrammetry.adjustment_start import initial_solution, pnp_pose
from pipeline.photogrammetry.opencv_crosscheck import opencv_stereo_calibrate
from pipeline.photogrammetry.geometry import Camera, Transform, bsk_from_cameras, rotation_angle_deg, rotvec_to_matrix, transform_error
from pipeline.photogrammetry.rig import RIG_STATE_NAMES

POSITIONS = ["to_left", "to_center", "to_right"]
SIDES = ("left", "right")


def _boards():
    return [("floor", np.array([0, 0, 0.]), np.array([1, 0, 0.]), np.array([0, 1, 0.]), (9, 7)),
            ("back", np.array([0, 350, 0.]), np.array([1, 0, 0.]), np.array([0, 0, 1.]), (9, 7)),
            ("side", np.array([0, 0, 0.]), np.array([0, 1, 0.]), np.array([0, 0, 1.]), (7, 7))]


def _look_at(C: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = (target - C) / np.linalg.norm(target - C)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ C


def make_scene(seed: int = 0, noise: float = 0.02, n_outliers: int = 0):
    """Three orthogonal dot boards at three positions seen by a stereo rig (2048², distortion)."""
    rng = np.random.default_rng(seed)
    dist = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])
    left = Camera(2048, 2048, 1452.0, 1451.0, 1020.0, 1027.0, dist)
    right = Camera(2048, 2048, 1448.0, 1449.5, 1026.0, 1019.0, dist * 0.9)
    Cl = np.array([300., -700, 600])
    Rl, tl = _look_at(Cl, np.array([200., 180, 100]))
    Rr, _ = _look_at(Cl + [200, 0, 0], np.array([250., 180, 100]))
    Rr = rotvec_to_matrix([0.002, -0.001, 0.003]) @ Rr
    o2l = Transform(Rl, tl, "osk", "left")
    o2r = Transform(Rr, -Rr @ (Cl + [200, 0, 0]), "osk", "right")
    pos = {"to_center": Transform.identity("to_center", "osk"),
           "to_left": Transform(rotvec_to_matrix([0, 0, np.radians(25)]), [-150, 40, 0], "to_left", "osk"),
           "to_right": Transform(rotvec_to_matrix([0, 0, np.radians(-25)]), [150, -60, 0], "to_right", "osk")}
    X, labels = [], []
    for name, o, u, v, (cu, cv) in _boards():
        for j in range(cv):
            for i in range(cu):
                X.append(o + (25 + 50 * i) * u + (25 + 50 * j) * v)
                labels.append(f"{name}({i},{j})")
    X = np.array(X)
    cols: dict[str, list] = {k: [] for k in ("xy", "sig", "X", "P", "S", "L")}
    for pi, p in enumerate(POSITIONS):
        for si, (cam, o2c) in enumerate(((left, o2l), (right, o2r))):
            uv = cam.project(X, o2c @ pos[p])
            cols["xy"].append(uv + rng.normal(0, noise, uv.shape))
            cols["sig"].append(np.full(len(uv), noise))
            cols["X"].append(X)
            cols["P"].append(np.full(len(uv), pi))
            cols["S"].append(np.full(len(uv), si))
            cols["L"] += labels
    xy = np.concatenate(cols["xy"])
    bad = rng.choice(len(xy), n_outliers, replace=False) if n_outliers else np.zeros(0, int)
    xy[bad] += rng.choice([-1, 1], (len(bad), 2)) * rng.uniform(1.0, 3.0, (len(bad), 2))
    images = tuple(f"calibration/{p}/{s}.png" for p in POSITIONS for s in SIDES)
    obs = Observations(xy, np.concatenate(cols["sig"]), np.concatenate(cols["X"]), np.concatenate(cols["P"]),
                       np.concatenate(cols["S"]), tuple(cols["L"]), images)
    return obs, {"left": left, "right": right, "osk_to_left": o2l, "osk_to_right": o2r, "positions": pos}, bad


def _solve(obs: Observations, flags: Flags = Flags()):
    nominal = Camera(2048, 2048, 1450.0, 1450.0, 1023.5, 1023.5)
    poses = {}
    for k, img in enumerate(obs.images):
        p, s = POSITIONS[k // 2], SIDES[k % 2]
        sel = obs.image_index == k
        poses[(p, s)] = pnp_pose(obs.X[sel], obs.xy[sel], nominal, p, s, img)
    init = initial_solution(poses, nominal, nominal, POSITIONS, "to_center")
    return adjust(init, obs, POSITIONS, "to_center", flags)


@pytest.fixture(scope="module")
def solved():
    obs, truth, _ = make_scene()
    return obs, truth, _solve(obs)


def test_left_angles_round_trip():
    """left_rotation and left_angles are inverse; the optical axis stays in the BSK XZ plane."""
    R = left_rotation(0.3, -0.2)
    assert abs(R[1, 2]) < 1e-15
    assert np.allclose(left_angles(R), (0.3, -0.2))


def test_recovers_rig_from_nominal_start(solved):
    """From nominal cameras (no distortion) the adjustment finds focal, pp, baseline, rotation, poses."""
    obs, truth, adj = solved
    sol = adj.solution
    for side in SIDES:
        c, t = sol.camera(side), truth[side]
        assert abs(c.fx - t.fx) < 0.3 and abs(c.fy - t.fy) < 0.3
        assert np.hypot(c.cx - t.cx, c.cy - t.cy) < 0.5
        assert np.allclose(c.dist[:4], t.dist[:4], atol=5e-3)
    l2r_true = truth["osk_to_right"] @ truth["osk_to_left"].inverse()
    rot, _ = transform_error(sol.left_to_right, l2r_true)
    assert rot < 0.01
    assert abs(sol.baseline_mm - np.linalg.norm(l2r_true.t)) < 0.05
    for side in SIDES:
        c_est = sol.osk_to(side).src_origin_from_dst()
        c_true = truth[f"osk_to_{side}"].src_origin_from_dst()
        assert np.linalg.norm(c_est - c_true) < 0.3
    for p in ("to_left", "to_right"):
        assert np.linalg.norm(sol.positions_to_osk[p].t - truth["positions"][p].t) < 0.1
    assert 0.9 < adj.sigma0 < 1.1


def test_bsk_gauge(solved):
    """The solution's BSK is the spec's: right centre on +X, left axis in the XZ plane."""
    sol = solved[2].solution
    assert np.allclose(sol.right_to_bsk.t[1:], 0)
    assert abs(sol.left_to_bsk.R[1, 2]) < 1e-12
    l2b = bsk_from_cameras(sol.left_to_right)
    assert rotation_angle_deg(l2b.R @ sol.left_to_bsk.R.T) < 1e-8


def test_sigmas_are_honest():
    """Over several noise draws the normalized errors of the interior orientation and the
    baseline have an RMS near 1 (σ from σ0²(JᵀJ)⁻¹)."""
    z = []
    for seed in range(4):
        obs, truth, _ = make_scene(seed=seed + 10)
        adj = _solve(obs)
        sig = dict(zip(adj.layout.names, adj.sigmas))
        for side in SIDES:
            for n in ("fx", "fy", "cx", "cy"):
                z.append((getattr(adj.solution.camera(side), n) - getattr(truth[side], n)) / sig[f"{side}.{n}"])
        l2r = truth["osk_to_right"] @ truth["osk_to_left"].inverse()
        z.append((adj.solution.baseline_mm - np.linalg.norm(l2r.t)) / sig["baseline_mm"])
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.5 < rms < 1.6, rms
    assert np.max(np.abs(z)) < 4.5


def test_outliers_rejected_with_reasons():
    """Gross errors (1–3 px, σ = 0.02 px) are rejected, each with its image and a reason."""
    obs, truth, bad = make_scene(seed=3, n_outliers=12)
    adj = _solve(obs)
    rejected = set(np.flatnonzero(~adj.inliers))
    assert set(bad.tolist()) <= rejected
    assert len(rejected) <= len(bad) + 3
    assert all(r.reason and r.image.startswith("calibration/") for r in adj.rejections)
    assert abs(adj.solution.left.fx - truth["left"].fx) < 0.3


def test_switchable_self_calibration():
    """With the interior orientation fixed, it stays at its starting value and is not a parameter."""
    obs, _, _ = make_scene(seed=5)
    adj = _solve(obs, Flags(intrinsics=(), baseline=True))
    assert not any(n.endswith(".fx") for n in adj.layout.names)
    assert adj.solution.left.fx == 1450.0
    assert len(adj.layout.names) == 24          # the paper's 23 + the baseline


def test_parameter_table_and_rig_covariance(solved):
    """Every parameter has a finite σ in spec units; the rig-state covariance is 30×30 PSD
    and its focal σ equals the parameter's."""
    _, _, adj = solved
    table = parameter_table(adj)
    assert [t["name"] for t in table] == list(adj.layout.names)
    assert all(np.isfinite(t["sigma"]) and t["sigma"] > 0 for t in table)
    rc = rig_covariance(adj)
    assert rc.shape == (len(RIG_STATE_NAMES), len(RIG_STATE_NAMES))
    assert np.min(np.linalg.eigvalsh(rc)) > -1e-9 * np.max(np.abs(rc))
    k = RIG_STATE_NAMES.index("left.fx")
    sig = dict(zip(adj.layout.names, adj.sigmas))
    assert np.isclose(np.sqrt(rc[k, k]), sig["left.fx"], rtol=1e-3)


def test_opencv_crosscheck_runs(solved):
    """cv2.stereoCalibrate on the same observations gives a comparable solution."""
    obs, truth, _ = solved
    nominal = Camera(2048, 2048, 1450.0, 1450.0, 1023.5, 1023.5)
    cv = opencv_stereo_calibrate(obs, POSITIONS, "to_center", nominal, nominal, fit_k3=False)
    assert abs(cv.left.fx - truth["left"].fx) < 1.0
    assert cv.rms_px < 0.1


def test_deterministic():
    """The same observations give the same solution, bit for bit."""
    obs, _, _ = make_scene(seed=7)
    a, b = _solve(obs), _solve(obs)
    assert np.array_equal(a.x, b.x)
