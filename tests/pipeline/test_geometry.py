"""Typed geometric records: transforms, cameras, triangulation, BSK, kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.photogrammetry.geometry import Camera, Transform, bsk_from_cameras, rotvec_to_matrix, triangulate_pixels
from pipeline.photogrammetry.kinematics import Command, command_to_oskm, design_pskm_to_oskm, oskm_to_command


def test_distortion_round_trip():
    """undistort then distort returns the pixel to 1e-6 px over the whole image."""
    c = Camera(2048, 2048, 1450, 1452, 1020, 1030, np.array([-0.25, 0.08, 0.001, -0.0008, -0.01]))
    uv = np.random.default_rng(0).uniform(0, 2047, (20000, 2))
    xn = c.undistort_normalized(uv)
    back = c.project_cam(np.c_[xn, np.ones(len(xn))])
    assert np.abs(back - uv).max() < 1e-6


def test_composition_checks_frames():
    """a_to_b composes with b_to_c; a wrong chain fails loudly."""
    a2b = Transform.from_rotvec([0.1, 0.2, 0.3], [1, 2, 3], "a", "b")
    b2c = Transform.from_rotvec([-0.3, 0.1, 0.0], [4, 5, 6], "b", "c")
    a2c = b2c @ a2b
    X = np.array([[10.0, -20.0, 30.0]])
    assert a2c.name == "a_to_c"
    assert np.allclose(a2c.apply(X), b2c.apply(a2b.apply(X)))
    assert np.allclose((a2b.inverse() @ a2b).R, np.eye(3))
    with pytest.raises(ValueError, match="cannot compose"):
        a2b @ b2c


def test_triangulation_exact():
    """Noise-free projections triangulate to the 3D points (< 1e-6 mm)."""
    cam = Camera(1024, 1024, 725, 725, 511.5, 511.5, np.array([-0.1, 0.02, 0, 0, 0]))
    w2l = Transform.identity("osk", "left")
    w2r = Transform(rotvec_to_matrix([0, -0.08, 0]), [-200.0, 0, 8], "osk", "right")
    X = np.random.default_rng(1).uniform([-300, -300, 900], [300, 300, 1500], (50, 3))
    Xt, gap = triangulate_pixels(cam.project(X, w2l), cam.project(X, w2r), cam, cam, w2l, w2r)
    assert np.abs(Xt - X).max() < 1e-6 and gap.max() < 1e-6


def test_bsk_definition():
    """BSK: X along the baseline to the right camera, Y = z_left × X, Z = X × Y."""
    l2r = Transform(rotvec_to_matrix([0.01, -0.08, 0.02]), [-199.0, 3.0, 9.0], "left", "right")
    l2b = bsk_from_cameras(l2r)
    c_right = l2r.inverse().t
    assert np.allclose(l2b.apply(c_right), [np.linalg.norm(c_right), 0, 0])
    assert np.allclose(l2b.R @ l2b.R.T, np.eye(3)) and np.linalg.det(l2b.R) > 0
    assert abs((l2b.R.T @ [0, 1, 0]) @ [0, 0, 1]) < 1e-12     # Y ⟂ z_left


@pytest.mark.parametrize("cmd", [Command(0, 500, -300), Command(92, 400, -250), Command(-119, 1000, -800)])
def test_kinematics_round_trip(cmd):
    """Inverse cylindrical kinematics recovers the command; az is positive from +Y to +X."""
    p = command_to_oskm(cmd)
    back = oskm_to_command(p)
    assert np.allclose([back.az_deg, back.r_mm, back.h_mm], [cmd.az_deg, cmd.r_mm, cmd.h_mm])
    assert np.allclose(command_to_oskm(Command(90, 100, 0)), [100, 0, 0], atol=1e-12)
    T = design_pskm_to_oskm(cmd, np.array([5.0, 20.0, -30.0]))
    assert np.allclose(T.apply(np.array([5.0, 20.0, -30.0])), p)
    a = np.radians(cmd.az_deg)
    assert np.allclose(T.R @ [0, 1, 0], [np.sin(a), np.cos(a), 0])


def _brown_reference(dist, x, y):
    """The Brown model written out plainly (each expression left to right)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def _undistort_reference(cam, px, max_steps=12):
    """Newton's iteration written out plainly, the stopping rule of Camera.undistort_normalized."""
    k1, k2, p1, p2, k3 = cam.dist
    xd, yd = (px[..., 0] - cam.cx) / cam.fx, (px[..., 1] - cam.cy) / cam.fy
    x, y = xd.copy(), yd.copy()
    for _ in range(max_steps):
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        fx_ = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy_ = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        e = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * b
        dx = (e * fx_ - b * fy_) / det
        dy = (-b * fx_ + a * fy_) / det
        x, y = x - dx, y - dy
        if np.nanmax(np.abs(dx) + np.abs(dy), initial=0.0) < 1e-14:
            break
    return np.stack([x, y], -1)


def test_brown_model_in_place_is_bit_identical():
    """The in-place, shared-term forms of distort / undistort give the doubles the plain
    expressions give (other stages compare their outputs byte for byte), NaN passing through,
    for random lenses, shapes and points (the few-points path included)."""
    rng = np.random.default_rng(7)
    for trial in range(120):
        dist = rng.normal(0, [0.2, 0.1, 0.003, 0.003, 0.05])
        cam = Camera(1024, 768, 900 + 300 * rng.random(), 900 + 300 * rng.random(),
                     512 + 10 * rng.normal(), 384 + 10 * rng.normal(), dist)
        shape = [(3,), (9,), (40,), (4, 7), (20, 32)][trial % 5]
        px = rng.uniform(-50, 1100, shape + (2,))
        px[rng.random(shape) < 0.1] = np.nan
        got = cam.undistort_normalized(px)
        assert np.array_equal(got, _undistort_reference(cam, px), equal_nan=True)
        xn = rng.uniform(-0.7, 0.7, shape + (2,))
        xd, yd = _brown_reference(dist, xn[..., 0], xn[..., 1])
        assert np.array_equal(cam.distort_normalized(xn), np.stack([xd, yd], -1))
        assert np.array_equal(cam.normalized_to_pixels(xn),
                              np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], -1))
