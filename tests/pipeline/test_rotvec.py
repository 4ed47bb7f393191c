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
