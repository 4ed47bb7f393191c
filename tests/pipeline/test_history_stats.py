"""pipeline.qa.history: the χ² change test, differences of poses, taken_at, placement changes
(pure functions on synthetic records; the rendered series is in test_history.py)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from pipeline.common.errors import ManifestError
from pipeline.photogrammetry.geometry import Camera, Transform, rotvec_to_matrix
from pipeline.qa.history import (
    Calibration,
    GroupEstimate,
    change_test,
    group_difference,
    parse_taken_at,
    placement_change,
)


def _group(value, cov, rotation=None, group="relative_orientation"):
    k = len(value)
    return GroupEstimate(group, tuple(f"c{i}" for i in range(k)), ("deg",) * min(k, 3) + ("mm",) * (k - 3),
                         np.asarray(value, float), np.asarray(cov, float), rotation)


def test_taken_at_parses_zones_and_rejects_naive_or_malformed():
    assert parse_taken_at("2026-12-17T09:30:00Z") == dt.datetime(2026, 12, 17, 9, 30, tzinfo=dt.UTC)
    t = parse_taken_at("2026-12-17T12:30:00+03:00")
    assert t == dt.datetime(2026, 12, 17, 9, 30, tzinfo=dt.UTC)
    assert parse_taken_at(None) is None
    with pytest.raises(ManifestError, match="taken_at"):
        parse_taken_at("2026-12-17T09:30:00")
    with pytest.raises(ManifestError, match="not an ISO 8601"):
        parse_taken_at("yesterday")


def test_chi2_matches_the_mahalanobis_distance_and_rank():
    C = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.0]])   # third component fixed in both
    a = GroupEstimate("kinematics", ("x", "y", "z"), ("mm", "mm", "mm"), np.zeros(3), C)
    b = GroupEstimate("kinematics", ("x", "y", "z"), ("mm", "mm", "mm"), np.array([3.0, -1.0, 0.0]), C)
    t = change_test(a, b, level=0.01)
    d = np.array([3.0, -1.0])
    expect = float(d @ np.linalg.inv(2 * C[:2, :2]) @ d)
    assert t.dof == 2
    assert t.chi2 == pytest.approx(expect, rel=1e-9)
    assert t.top == 0 and "x +3.000 mm" in t.line
    # a component that is a function of others (baseline = |t|), linearized at two different
    # estimates, adds no degree of freedom: it is left out of the χ² but still reported
    Ja = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    Jb = np.array([[1.0, 0.0], [0.0, 1.0], [0.8, 0.6]])
    a3 = GroupEstimate("kinematics", ("x", "y", "n"), ("mm",) * 3, np.zeros(3), Ja @ np.diag([1.0, 2.0]) @ Ja.T,
                       derived=1)
    b3 = GroupEstimate("kinematics", ("x", "y", "n"), ("mm",) * 3, np.array([1.0, 1.0, 9.0]),
                       Jb @ np.diag([1.0, 2.0]) @ Jb.T, derived=1)
    t3 = change_test(a3, b3)
    assert t3.dof == 2
    assert t3.chi2 == pytest.approx(1.0 / 2 + 1.0 / 4, rel=1e-6)
    assert t3.labels[t3.top] == "n"


def test_false_alarm_rate_on_gaussian_draws_is_the_level():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 1e-4 + np.diag([1e-6] * 3 + [1e-2] * 3)
    L = np.linalg.cholesky(C)
    n, flagged = 2000, 0
    for _ in range(n):
        a = _group(L @ rng.normal(size=6), C)
        b = _group(L @ rng.normal(size=6), C)
        flagged += change_test(a, b, level=0.05).flagged
    # binomial σ at n = 2000, p = 0.05: 0.0049
    assert abs(flagged / n - 0.05) < 0.015


def test_rotation_difference_is_the_small_rotation_between_the_poses():
    R0 = rotvec_to_matrix(np.radians([40.0, -100.0, 20.0]))
    delta = np.radians([0.05, -0.02, 0.01])
    R1 = rotvec_to_matrix(delta) @ R0
    a = _group(np.concatenate([np.degrees(Transform(R0, np.zeros(3), "a", "b").rotvec()), [1, 2, 3]]),
               np.eye(6) * 1e-4, R0, "bsk_to_oskm")
    b = _group(np.concatenate([np.degrees(Transform(R1, np.zeros(3), "a", "b").rotvec()), [1, 2, 4]]),
               np.eye(6) * 1e-4, R1, "bsk_to_oskm")
    d = group_difference(a, b)
    assert np.allclose(d[:3], np.degrees(delta), atol=1e-9)
    assert np.allclose(d[3:], [0, 0, 1])


def _calibration(r_scale=1.0, dr=0.0, cx=511.5, yaw_deg=0.0):
    cam = Camera(1024, 1024, 725.0, 725.0, 511.5, 511.5, np.zeros(5))
    left = cam.with_params(cx=cx)
    l2r = Transform(rotvec_to_matrix(np.radians([0.0, -5.0, 0.0])), np.array([-200.0, 0.0, 0.0]), "left", "right")
    # BSK ≈ the left camera frame: x along the baseline, z forward along +Y and 48° down (OSKM)
    c, sn = np.cos(np.radians(48.0)), np.sin(np.radians(48.0))
    R = np.stack([[1.0, 0.0, 0.0], [0.0, -sn, -c], [0.0, c, -sn]], 1)
    M = rotvec_to_matrix(np.radians([0.0, 0.0, yaw_deg]))
    b2o = Transform(M @ R, np.array([-350.0, -150.0, 100.0]), "bsk", "oskm")
    return Calibration(left, cam, l2r, b2o, r_scale, dr)


def test_placement_change_zero_for_the_same_calibration_and_radial_for_the_arm():
    pts = np.array([[-400.0, 600.0, -780.0], [-150.0, 750.0, -780.0], [100.0, 950.0, -780.0]])
    today = _calibration(r_scale=1.006)
    assert np.abs(placement_change(today, today, pts)).max() < 1e-6
    old = _calibration(r_scale=1.0)
    d = placement_change(today, old, pts)
    r = np.hypot(pts[:, 0], pts[:, 1])
    radial = (d[:, 0] * pts[:, 0] + d[:, 1] * pts[:, 1]) / r
    assert np.allclose(radial, r * 0.006, rtol=1e-6)
    assert np.abs(d[:, 2]).max() < 1e-6
    # the old principal point with today's images: a 0.8 px disparity error, δZ ≈ Z² δd / (f B)
    d_pp = placement_change(_calibration(cx=512.3), _calibration(cx=511.5), pts)
    c, sn = np.cos(np.radians(48.0)), np.sin(np.radians(48.0))
    depth = (pts[1] - [-350.0, -150.0, 100.0]) @ [0.0, c, -sn]
    assert np.linalg.norm(d_pp[1]) == pytest.approx(depth ** 2 * 0.8 / (725.0 * 200.0), rel=0.15)


def _record(sid, taken):
    from pipeline.qa.history import SessionRecord
    return SessionRecord(sid, sid, parse_taken_at(taken), {}, _calibration(), np.zeros((3, 3)))


def test_order_by_taken_at_only_when_every_session_has_it():
    from pipeline.qa.history import order_records
    recs = [_record("x", "2026-03-02T00:00:00Z"), _record("y", "2026-03-01T23:00:00-02:00"),
            _record("z", "2026-03-01T12:00:00Z")]
    assert [r.session_id for r in order_records(recs)] == ["z", "x", "y"]   # y is 2026-03-02T01:00Z
    recs[0] = _record("x", None)
    assert [r.session_id for r in order_records(recs)] == ["x", "y", "z"]


def test_duplicate_ids_and_unknown_reference_are_errors():
    from pipeline.qa.history import history_summary
    with pytest.raises(ManifestError, match="also that of"):
        history_summary([_record("x", None), _record("x", None)])
    with pytest.raises(ManifestError, match="--reference"):
        history_summary([_record("x", None), _record("y", None)], reference="w")


def test_a_component_held_fixed_in_one_session_is_not_compared():
    C = np.diag([0.09, 4.0])
    a = GroupEstimate("kinematics", ("radial_scale", "dr"), ("%", "mm"), np.array([1.4, 3.0]), C)
    b = GroupEstimate("kinematics", ("radial_scale", "dr"), ("%", "mm"), np.array([0.0, 12.0]), C,
                      fixed=(True, False))
    t = change_test(a, b)
    assert t.dof == 1
    assert t.chi2 == pytest.approx(81.0 / 8.0)
    assert "radial_scale held fixed" in t.line and t.labels[t.top] == "dr"


def test_pair_rate_jackknife_error_matches_the_spread_of_repeated_benches():
    """bench/history_bench.py: every pair of n reruns shares reruns, so the false-alarm rate over
    the pairs varies far more than a binomial over n(n−1)/2 pairs says; the jackknife error
    must follow the rate's real spread over repeated benches (2 dof, level 0.05)."""
    from scipy.stats import chi2

    from bench.history_bench import _pair_rate
    rng = np.random.default_rng(5)
    n, repeats = 40, 300
    thr = chi2.isf(0.05, 2)
    rates, ses = [], []
    for _ in range(repeats):
        x = rng.normal(size=(n, 2))
        d = x[:, None, :] - x[None, :, :]
        rate, se = _pair_rate(np.sum(d * d, axis=2) / 2.0 > thr)
        rates.append(rate)
        ses.append(se)
    spread = float(np.std(rates, ddof=1))
    binomial = float(np.sqrt(0.05 * 0.95 / (n * (n - 1) / 2)))
    assert abs(float(np.mean(rates)) - 0.05) < 3 * spread / np.sqrt(repeats)
    assert spread > 2 * binomial                       # the pairs are far from independent
    assert 0.75 < float(np.mean(ses)) / spread < 1.3


def test_dem_bias_from_few_points_keeps_its_false_alarm_rate():
    """The DEM bias's σ is its points' own standard error: with 6 and 8 points the normal test
    would flag an unchanged bias almost 3 times too often at level 0.01 (measured with this
    test's draws: 0.027); Welch's t keeps the level."""
    from pipeline.qa.history import dem_bias_group, welch_dof

    rng = np.random.default_rng(11)
    n, welch, normal = 4000, 0, 0
    for _ in range(n):
        groups = []
        for k in (6, 8):
            pts = {f"P{i}": {"dense_minus_point_mm": float(v)} for i, v in enumerate(rng.normal(0.7, 3.0, k))}
            groups.append(dem_bias_group({"dense_at_points": {"points": pts}}))
        a, b = groups
        assert a.sample_dof == 5 and b.sample_dof == 7
        t = change_test(a, b, level=0.01)
        welch += t.flagged
        normal += t.chi2 > 6.635   # χ²₁ at 0.01: the test without the points' degrees of freedom
        assert "Welch t" in t.line and t.dof == 1
    assert 4.0 < welch_dof(a, b) < 13.0
    # binomial σ at n = 4000, p = 0.01: 0.0016
    assert abs(welch / n - 0.01) < 0.005
    assert normal / n > 0.02
