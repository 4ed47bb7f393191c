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
