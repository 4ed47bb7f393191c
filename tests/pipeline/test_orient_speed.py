"""orient's and register_arm's speed-ups give the numbers of what they replace (issue 22): the
adjustment's Jacobian (each parameter moving only its part of the solution, each image
projected once for all its parameters) against plain central differences of the residuals,
and registration's rotation vector → matrix against scipy's."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.photogrammetry.adjustment import Flags, _steps, jacobian, make_layout, pack, residuals
from pipeline.photogrammetry.registration import _rotvec_matrix
from tests.pipeline.test_adjustment import POSITIONS, _solve, make_scene


def test_adjustment_jacobian_equals_central_differences_of_the_residuals():
    obs, _, _ = make_scene(seed=3)
    sol = _solve(obs, Flags(baseline=True)).solution
    lay = make_layout(sol, POSITIONS, "to_center", Flags(baseline=True))
    x = pack(sol, lay) + np.random.default_rng(1).normal(scale=1e-4, size=len(lay.names))   # off the solution
    J = jacobian(x, lay, obs).toarray()
    h = _steps(x, lay)
    ref = np.empty_like(J)
    for k in range(len(x)):
        xp, xm = x.copy(), x.copy()
        xp[k] += h[k]
        xm[k] -= h[k]
        ref[:, k] = (residuals(xp, lay, obs) - residuals(xm, lay, obs)) / (2 * h[k])
    scale = np.max(np.abs(ref), axis=0)
    assert np.all(scale > 0)
    np.testing.assert_allclose(J / scale, ref / scale, rtol=0, atol=1e-6)
    # the block sparsity: a position's parameters move nothing in the other positions' images
    k = lay.index["to_left_to_osk.tx"]
    rows = np.repeat(obs.image_index // 2 == POSITIONS.index("to_left"), 2)
    assert np.all(J[~rows, k] == 0) and np.any(J[rows, k] != 0)


def test_registration_rotation_matrix_equals_scipys():
    rng = np.random.default_rng(22)
    for scale in (0.0, 1e-9, 1e-5, 9e-4, 1.1e-3, 0.1, 1.0, 3.0):
        for _ in range(50):
            v = rng.normal(size=3) * scale
            assert np.array_equal(_rotvec_matrix(v), Rotation.from_rotvec(v).as_matrix()), v
