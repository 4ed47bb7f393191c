"""pipeline.photogrammetry.registration: per-pose GZU measurement and the OSK → OSKM adjustment, on a
synthetic rig (known geometry, marks projected exactly plus noise)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.geometry import Camera, Transform, bsk_from_cameras, rot_z_deg, transform_error
from pipeline.photogrammetry.kinematics import Command, apply_radial_error, design_pskm_to_oskm
from pipeline.photogrammetry.registration import (
    ArmDesign,
    MarkObs,
    PoseMarks,
    choose_radial_terms,
    fit_osk_to_oskm,
    fit_rigid,
    measure_pose,
    pose_inconsistency,
    pose_problem,
    realized_gzu,
)
from pipeline.photogrammetry.rig import Rig

MARKS = np.array([[-100.0, 0.0, 62.0], [100.0, 0.0, 62.0], [0.0, -15.0, 140.0]])
GZU = np.array([0.0, 0.0, -220.0])
DESIGN = ArmDesign(("M1", "M2", "M3"), MARKS, GZU)
OSK_TO_OSKM = Transform(rot_z_deg(-147.0) @ Transform.from_rotvec([0.01, -0.02, 0], [0, 0, 0], "a", "b").R,
                        [-84.0, 1105.0, -720.0], "osk", "oskm")
POSES = [Command(-30, 600, -560), Command(-8, 900, -700), Command(12, 520, -600), Command(-42, 800, -650),
         Command(18, 760, -520), Command(-22, 1000, -620)]


def look_at(centre: np.ndarray, yaw_deg: float, depression_deg: float) -> Transform:
    """oskm_to_cam for a camera at ``centre`` (OSKM) looking along azimuth ``yaw`` and down."""
    a, e = np.radians(yaw_deg), np.radians(depression_deg)
    z = np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), -np.sin(e)])
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Transform(R, -R @ centre, "oskm", "cam")


def synthetic_rig(size: int = 1024, f: float = 725.0) -> Rig:
    """A rig like bench_small's: 200 mm baseline, 48° depression, OSK at the test object."""
    cam = Camera(size, size, f, f, (size - 1) / 2, (size - 1) / 2, np.array([-0.06, 0.05, 0, 0, 0]))
    yaw = 12.0
    c = np.array([-350.0, -150.0, 100.0])
    side = np.array([np.cos(np.radians(yaw)), -np.sin(np.radians(yaw)), 0.0]) * 100.0
    o2l = look_at(c - side, yaw + 2.5, 48.0)
    o2r = look_at(c + side, yaw - 2.5, 48.0)
    osk_to_left = Transform(o2l.R, o2l.t, "oskm", "left") @ OSK_TO_OSKM
    osk_to_right = Transform(o2r.R, o2r.t, "oskm", "right") @ OSK_TO_OSKM
    l2b = bsk_from_cameras(osk_to_right @ osk_to_left.inverse())
    return Rig(cam, cam, osk_to_left, osk_to_right, osk_to_left.inverse() @ l2b.inverse())


def pose_marks(rig: Rig, cmd: Command, name: str, rng: np.random.Generator, sigma: float = 0.05,
               r_scale: float = 1.0, dr: float = 0.0) -> PoseMarks:
    """Marks of one pose projected in both images (arm realizing r·r_scale + dr) plus noise."""
    p2o = design_pskm_to_oskm(apply_radial_error(cmd, r_scale, dr), GZU)
    X = OSK_TO_OSKM.inverse().apply(p2o.apply(MARKS))
    sides = {}
    for side in ("left", "right"):
        uv = rig.camera(side).project(X, rig.osk_to(side)) + rng.normal(0, sigma, (3, 2))
        sides[side] = {n: MarkObs(float(u), float(v), sigma) for n, (u, v) in zip(DESIGN.mark_names, uv)}
    return PoseMarks(name, cmd, sides["left"], sides["right"])


def measure(rig, cmds, rng, **kw):
    pms = [pose_marks(rig, c, f"p{k}", rng, **kw) for k, c in enumerate(cmds)]
    pgs = [measure_pose(pm, DESIGN, rig) for pm in pms]
    return np.array([p.gzu_osk for p in pgs]), np.array([p.cov for p in pgs])


def test_fit_rigid_recovers_transform():
    """Weighted Kabsch recovers a known rigid transform from exact points."""
    rng = np.random.default_rng(1)
    T = Transform.from_rotvec([0.3, -0.2, 1.0], [10, 20, 30], "a", "b")
    P = rng.normal(0, 100, (5, 3))
    R, t = fit_rigid(P, T.apply(P), rng.uniform(0.5, 2, 5))
    assert np.allclose(R, T.R, atol=1e-10) and np.allclose(t, T.t, atol=1e-8)


def test_pose_gzu_matches_geometry():
    """Without noise the GZU centre carried into OSK is the true one (< 1e-6 mm)."""
    rig = synthetic_rig()
    cmd = POSES[0]
    pm = pose_marks(rig, cmd, "p", np.random.default_rng(0), sigma=1e-9)
    pg = measure_pose(pm, DESIGN, rig)
    true = OSK_TO_OSKM.inverse().apply(design_pskm_to_oskm(cmd, GZU).apply(GZU[None]))[0]
    assert np.linalg.norm(pg.gzu_osk - true) < 1e-6
    assert pose_inconsistency(pg, 3.0, 2.0) is None


def test_adjustment_recovers_transform_and_radial_error():
    """Six poses with 0.05 px noise: transform within 0.1° and 2 mm over the working area,
    r_scale and dr within 4σ."""
    rig = synthetic_rig()
    rng = np.random.default_rng(2)
    g, C = measure(rig, POSES, rng, r_scale=1.003, dr=-3.0)
    ch = choose_radial_terms(g, C, POSES, True, True, 5.0)
    assert ch.r_scale and ch.dr_mm
    fit = fit_osk_to_oskm(g, C, POSES, ch)
    rot, _ = transform_error(fit.osk_to_oskm, OSK_TO_OSKM)
    sig = np.sqrt(np.diag(fit.state_cov))
    work = np.stack(np.meshgrid(np.linspace(-500, 300, 5), np.linspace(400, 1100, 5), [-750.0]), -1).reshape(-1, 3)
    err = fit.osk_to_oskm.apply(OSK_TO_OSKM.inverse().apply(work)) - work
    assert rot < 0.1 and np.max(np.linalg.norm(err, axis=1)) < 2.0
    assert abs(fit.r_scale - 1.003) < 4 * sig[6] and abs(fit.dr_mm + 3.0) < 4 * sig[7]
    # where the arm goes for each pose command is predicted within 1.5 mm in the estimated frame
    true_osk = OSK_TO_OSKM.inverse().apply(realized_gzu(POSES, 1.003, -3.0))
    pred = realized_gzu(POSES, fit.r_scale, fit.dr_mm)
    assert np.max(np.linalg.norm(fit.osk_to_oskm.apply(true_osk) - pred, axis=1)) < 1.5


def test_covariance_matches_monte_carlo():
    """The adjustment's propagated covariance agrees with 100 noisy repetitions (within 25 %)."""
    rig = synthetic_rig()
    rng = np.random.default_rng(3)
    states, covs = [], []
    for _ in range(100):
        g, C = measure(rig, POSES, rng, r_scale=1.002, dr=2.0)
        fit = fit_osk_to_oskm(g, C, POSES, choose_radial_terms(g, C, POSES, True, True, 5.0))
        pt = fit.osk_to_oskm.apply(OSK_TO_OSKM.inverse().apply(np.array([0.0, 800.0, -750.0])))
        states.append(np.concatenate([pt, [fit.r_scale, fit.dr_mm]]))
        covs.append(fit.state_cov)
    S = np.array(states)
    sd = S.std(axis=0)
    pred = np.sqrt(np.mean([np.diag(c) for c in covs], axis=0))
    assert 0.75 < sd[3] / pred[6] < 1.25 and 0.75 < sd[4] / pred[7] < 1.25


@pytest.mark.parametrize("cmds, fixed", [
    ([Command(10, r, h) for r, h in ((500, -500), (650, -620), (800, -540), (950, -580))], "dr_mm"),
    ([Command(a, 700, h) for a, h in ((-30, -500), (-10, -620), (10, -540), (30, -580))], "r_scale"),
])
def test_undetermined_radial_term_is_fixed(cmds, fixed):
    """One azimuth → dr is a translation (fixed); one radius → only r·s + dr (r_scale fixed)."""
    rig = synthetic_rig()
    g, C = measure(rig, cmds, np.random.default_rng(4))
    ch = choose_radial_terms(g, C, cmds, True, True, 5.0)
    assert not getattr(ch, fixed) and fixed in ch.reasons
    other = "r_scale" if fixed == "dr_mm" else "dr_mm"
    assert getattr(ch, other)


def test_config_switch_fixes_term():
    """estimate_r_scale = false fixes r_scale with the configs reason."""
    rig = synthetic_rig()
    g, C = measure(rig, POSES, np.random.default_rng(5))
    ch = choose_radial_terms(g, C, POSES, False, True, 5.0)
    assert not ch.r_scale and ch.dr_mm and "configs" in ch.reasons["r_scale"]
    fit = fit_osk_to_oskm(g, C, POSES, ch)
    assert fit.r_scale == 1.0 and fit.state_cov[6, 6] == 0.0


def test_pose_problems():
    """A missing mark or one outside the image is reported; swapped marks are inconsistent."""
    rig = synthetic_rig()
    pm = pose_marks(rig, POSES[0], "p", np.random.default_rng(6))
    left = dict(pm.left)
    del left["M2"]
    assert "M2 missing" in pose_problem(PoseMarks("p", pm.command, left, pm.right), DESIGN, rig)
    left = dict(pm.left)
    left["M1"] = MarkObs(-20.0, 10.0, 0.1)
    assert "outside" in pose_problem(PoseMarks("p", pm.command, left, pm.right), DESIGN, rig)
    assert "no marks file" in pose_problem(PoseMarks("p", pm.command, None, pm.right), DESIGN, rig)
    right = dict(pm.right)
    right["M1"], right["M3"] = pm.right["M3"], pm.right["M1"]
    pg = measure_pose(PoseMarks("p", pm.command, pm.left, right), DESIGN, rig)
    assert pose_inconsistency(pg, 3.0, 2.0) is not None


def test_fixed_term_prior_enters_as_consider_covariance():
    """A fixed r_scale with a prior σ keeps that variance and passes it on to the transform."""
    rig = synthetic_rig()
    g, C = measure(rig, POSES, np.random.default_rng(8))
    ch = choose_radial_terms(g, C, POSES, False, True, 5.0)
    fit = fit_osk_to_oskm(g, C, POSES, ch, prior_sigma={"r_scale": 0.003})
    F = fit.fixed_cov
    assert F[6, 6] == pytest.approx(0.003 ** 2) and F[7, 7] > 0
    assert np.min(np.linalg.eigvalsh(F)) > -1e-12
    assert not np.any(fit_osk_to_oskm(g, C, POSES, ch).fixed_cov)


def _marks_tests(rig, design, rng, moved=None, sigma=0.05):
    """MarksTest of the six POSES (marks projected from the true design, noise σ); ``moved``:
    (pose index, mark, side, (dx, dy) px) added to one observation."""
    from pipeline.photogrammetry.marks_chi2 import marks_test
    out = []
    for k, c in enumerate(POSES):
        pm = pose_marks(rig, c, f"p{k}", rng, sigma=sigma)
        if moved is not None and moved[0] == k:
            _, name, side, (dx, dy) = moved
            obs = dict(getattr(pm, side))
            o = obs[name]
            obs[name] = MarkObs(o.x + dx, o.y + dy, o.sigma_px)
            pm = PoseMarks(pm.name, pm.command, obs if side == "left" else pm.left, obs if side == "right" else pm.right)
        out.append(marks_test(pm, design, rig, measure_pose(pm, design, rig)))
    return out


def test_marks_chi2_flags_the_moved_mark():
    """One mark moved by 1.2 px (σ 0.05 px) in one of six poses: that pose fails the marks' χ²
    test naming the mark; the others pass, and over many draws a good pose's χ² follows
    χ²(6) (mean 6 ± 0.5)."""
    from pipeline.photogrammetry.marks_chi2 import marks_rejection, marks_scale
    rig = synthetic_rig()
    rng = np.random.default_rng(11)
    tests = _marks_tests(rig, DESIGN, rng, moved=(3, "M2", "left", (-1.18, -0.25)))
    scale = marks_scale(tests)
    why = [marks_rejection(t, 0.9999, scale) for t in tests]
    assert why[3] is not None and "mark M2 is the suspect" in why[3]
    assert tests[3].worst_mark == "M2" and tests[3].chi2 - tests[3].worst_drop < 20
    assert all(w is None for k, w in enumerate(why) if k != 3)
    c2 = [t.chi2 for _ in range(12) for t in _marks_tests(rig, DESIGN, rng)]
    assert all(t.dof == 6 for t in tests) and abs(np.mean(c2) - 6.0) < 1.5


def test_marks_chi2_scale_absorbs_a_design_off_for_every_pose():
    """The arm's marks 0.6 mm off their design positions (another arm, the same design): every
    pose's χ² rises alike (most beyond the bound of level 0.9999), the session's median scales
    the bound and no pose is dropped, while a moved mark still stands out."""
    from pipeline.photogrammetry.marks_chi2 import marks_rejection, marks_scale
    rig = synthetic_rig()
    off = ArmDesign(DESIGN.mark_names, MARKS + np.array([[0.6, 0.0, 0.0], [0.0, -0.6, 0.0], [0.0, 0.0, 0.6]]), GZU)
    rng = np.random.default_rng(12)
    tests = _marks_tests(rig, off, rng)
    scale = marks_scale(tests)
    assert sum(marks_rejection(t, 0.9999, 1.0) is not None for t in tests) >= 4
    assert all(marks_rejection(t, 0.9999, scale) is None for t in tests)
    tests = _marks_tests(rig, off, rng, moved=(2, "M3", "right", (2.0, 0.5)))
    scale = marks_scale(tests)
    why = [marks_rejection(t, 0.9999, scale) for t in tests]
    assert why[2] is not None and "M3" in why[2] and sum(w is not None for w in why) == 1
