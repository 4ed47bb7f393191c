"""rotvec_to_matrix (Rodrigues' formula) against scipy's Rotation, which it replaced for speed."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.photogrammetry.geometry import matrix_to_rotvec, rotvec_to_matrix


def test_rotvec_to_matrix_is_scipys_rotation():
    """Random axes at angles from 0 to π (and the series' range below 1e-4 rad): the same
    matrix as ``Rotation.from_rotvec`` to 1e-14, orthonormal, and back through matrix_to_rotvec."""
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-9, 3e-5, 9.99e-5, 1.0001e-4, 1e-3, np.pi - 1e-9],
                             10 ** rng.uniform(-8, np.log10(np.pi), 392)])
    worst = 0.0
    for ax, ang in zip(axes, angles):
        v = ax * ang
        R = rotvec_to_matrix(v)
        worst = max(worst, float(np.abs(R - Rotation.from_rotvec(v).as_matrix()).max()))
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-14
        assert np.linalg.det(R) > 0.999999
        if 1e-6 < ang < np.pi - 1e-6:
            assert np.abs(matrix_to_rotvec(R) - v).max() < 1e-12
    assert worst < 1e-14, worst
    assert np.array_equal(rotvec_to_matrix([0.0, 0.0, 0.0]), np.eye(3))


def test_undistortion_of_a_few_points_is_the_array_version():
    """Camera.undistort_normalized iterates on Python floats for up to 8 points: bit for bit the
    numbers of its array iteration (run on 9+ points), NaN passed, shapes kept."""
    from pipeline.photogrammetry.geometry import Camera

    cam = Camera(fx=2100.0, fy=2095.0, cx=1020.3, cy=1030.8, dist=np.array([-0.21, 0.09, 4e-4, -3e-4, -0.02]),
                 width=2048, height=2048)
    rng = np.random.default_rng(5)
    uv = rng.uniform(-50, 2100, (40, 2))
    uv[7] = np.nan
    big = cam.undistort_normalized(uv)              # 40 points: the array iteration
    for n in (1, 2, 5, 8):
        few = cam.undistort_normalized(uv[:n])
        assert few.shape == (n, 2)
        # the array version on the same points padded to 9+ (same stopping rule over these points)
        ref = cam.undistort_normalized(np.concatenate([uv[:n], np.repeat(uv[:1], 9, axis=0)]))[:n]
        assert np.array_equal(few, ref, equal_nan=True)
    assert np.isnan(cam.undistort_normalized(uv[7]).ravel()).all()
    assert cam.undistort_normalized(uv[3]).shape == (2,)
    np.testing.assert_allclose(cam.undistort_normalized(uv[:5]), big[:5], rtol=0, atol=1e-13)
