"""The DEM's outlier test (pipeline.photogrammetry.dem.outliers) on a synthetic disparity map: a
floor seen from a rectified pair, its far rows at grazing incidence (points tens of mm apart in
3-D), with white disparity noise and planted gross outliers."""

from __future__ import annotations

import numpy as np

from pipeline.photogrammetry.dem.dense import MatchParams, remove_speckles
from pipeline.photogrammetry.dem.outliers import (
    disparity_plane_outliers,
    plane_residuals,
    step_edge_pixels,
    voxel_outliers,
)

F_PX, B_MM, H_MM = 1000.0, 100.0, 300.0     # focal length, baseline, camera height above the floor
SIGMA_D = 0.15                              # disparity noise, px


def floor_disparity(rows: int = 400, cols: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Disparity (px) of the floor ``y_rect = H`` seen by the rectified left camera, rows from 40 px
    below the horizon (range ~7.5 m, incidence 87.7°) down, plus white noise; and the true map."""
    v = np.arange(rows, dtype=float)[:, None] + 40.0       # pixel rows below the principal point
    true = np.broadcast_to(B_MM * v / H_MM, (rows, cols)).astype(np.float32)   # d = f B / z, z = f H / v
    rng = np.random.default_rng(seed)
    return (true + rng.normal(0.0, SIGMA_D, true.shape)).astype(np.float32), true


def test_plane_residuals_match_a_direct_least_squares_fit():
    """The box-filtered leave-one-out fit equals numpy's least squares on the same neighbours."""
    d, _ = floor_disparity(60, 70, seed=1)
    rng = np.random.default_rng(2)
    d[rng.random(d.shape) < 0.25] = np.nan
    r, s = plane_residuals(d, np.isfinite(d), 7)
    for i, j in ((30, 35), (10, 50), (45, 12)):
        nb = [(y, x) for y in range(i - 3, i + 4) for x in range(j - 3, j + 4)
              if (y, x) != (i, j) and np.isfinite(d[y, x])]
        X = np.array([[1.0, x - j, y - i] for y, x in nb])
        obs = np.array([d[y, x] for y, x in nb], float)
        theta, ssr, *_ = np.linalg.lstsq(X, obs, rcond=None)
        sigma = np.sqrt(ssr[0] / (len(nb) - 3)) * np.sqrt(1.0 + np.linalg.inv(X.T @ X)[0, 0])
        if np.isfinite(d[i, j]):
            assert abs(r[i, j] - (d[i, j] - theta[0])) < 1e-6
            assert abs(s[i, j] - sigma) < 1e-6


def test_grazing_floor_is_kept_and_gross_outliers_are_rejected():
    """Every pixel of the floor is kept, also the far rows where neighbouring pixels are 30–190 mm
    apart in 3-D (seen 85–88° from the normal; open3d's statistical test rejects points there),
    and every planted outlier is rejected: single pixels 1–10 px off by the plane test, a 3 × 3 blob
    4 px off (which hides itself from the plane test by its neighbours' scatter) by the speckle
    pass that follows it in build_dem."""
    d, true = floor_disparity()
    rng = np.random.default_rng(5)
    planted = np.zeros(d.shape, bool)
    ii = rng.integers(5, d.shape[0] - 5, 60)
    jj = rng.integers(5, d.shape[1] - 5, 60)
    planted[ii, jj] = True
    d[ii, jj] += (rng.uniform(1.0, 10.0, 60) * rng.choice([-1.0, 1.0], 60)).astype(np.float32)
    single = planted.copy()
    planted[200:203, 300:303] = True
    d[200:203, 300:303] = true[200:203, 300:303] + 4.0
    bad = disparity_plane_outliers(d, window=9, k=5.0)
    assert np.all(bad[single]), np.argwhere(single & ~bad)
    assert not np.any(bad[~planted]), np.argwhere(bad & ~planted)[:10]
    after = remove_speckles(np.where(bad, np.nan, d).astype(np.float32), MatchParams.speckle_window,
                            MatchParams.speckle_range_px)
    assert np.all(np.isnan(after[planted]))
    assert np.isfinite(after[~planted]).all()
    # the far rows are sparse in 3-D: the depth step between neighbouring rows there
    z = F_PX * B_MM / true[:40, 0]
    assert np.all(-np.diff(z) > 30.0)


def test_the_voxel_test_rejects_the_grazing_rows():
    """The former statistical test on the same floor (triangulated, 2.5 px-footprint voxels as
    build_dem did) rejects the farthest rows wholesale (measured: 57 % of the farthest 10 rows, none
    beyond the farthest 20), which the plane test keeps: the reason it was replaced."""
    d, _ = floor_disparity()
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]].astype(float)
    z = F_PX * B_MM / d
    P = np.stack([(u - d.shape[1] / 2) * z / F_PX, (v + 40.0) * z / F_PX, z], -1).reshape(-1, 3)
    voxel = 2.5 * float(np.median(B_MM / d))
    bad = voxel_outliers(P, voxel, 16, 3.0).reshape(d.shape)
    assert bad[:10].mean() > 0.3, bad[:10].mean()
    assert not np.any(disparity_plane_outliers(d)[:10])


def test_step_edges_drop_the_near_side_only():
    """A box top (disparity 60 px) over a floor (40 px): the first 2 known pixels of the top next
    to the floor across a row gap (an occlusion, 20 px wide), across a hole strip of 2 rows and
    at a direct step are marked; the floor, a shadow-like hole on the floor (equal sides) and the
    top's interior are not."""
    d = np.full((80, 120), 40.0, np.float32)
    d[20:60, 50:100] = 60.0                      # the top
    d[20:60, 30:50] = np.nan                     # occlusion gap along the rows, left of the top
    d[18:20, 50:100] = np.nan                    # a hole strip above it
    d[65:75, 5:40] = np.nan                      # a hole on the floor (a shadow)
    bad = step_edge_pixels(d, margin_px=2, step_px=4.0)
    top = np.zeros(d.shape, bool)
    top[20:60, 50:100] = True
    assert np.all(bad[22:58, 50:52]) and not np.any(bad[22:58, 52:98])     # behind the row gap
    assert np.all(bad[20:22, 55:95])                                         # below the strip
    assert np.all(bad[30:50, 98:100])                                        # the direct step
    assert not np.any(bad & ~top)


def test_the_first_pass_in_strips_equals_the_whole_image():
    """disparity_plane_outliers runs its first pass on strips of rows (for memory): the same
    rejections as one pass over the whole map, holes and outliers across the strip borders."""
    rng = np.random.default_rng(0)
    H, W = 1100, 700
    v, u = np.mgrid[0:H, 0:W]
    d = (50 + 0.02 * u + 0.01 * v + rng.normal(0, 0.1, (H, W))).astype(np.float32)
    out = rng.random((H, W)) < 0.002
    d[out] += rng.choice([-3.0, 3.0], int(out.sum())).astype(np.float32)
    d[rng.random((H, W)) < 0.05] = np.nan
    d[480:560, 200:500] = np.nan                      # a hole across the first strip border (512)
    strips = disparity_plane_outliers(d, tile=128)
    whole = disparity_plane_outliers(d, tile=10 ** 6)
    assert np.array_equal(strips, whole)
    assert strips[out & np.isfinite(d)].mean() > 0.9


def test_plane_test_threads_reject_the_same_pixels():
    """The first pass on narrower strips in two threads rejects exactly the pixels one thread
    rejects (a sloping map with 0.5 % blunders and 5 % holes, several strips)."""
    import numpy as np

    from pipeline.photogrammetry.dem.outliers import disparity_plane_outliers

    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:700, 0:600]
    d = (150 + 0.02 * xx - 0.01 * yy + rng.normal(0, 0.05, xx.shape)).astype(np.float32)
    d[rng.random(d.shape) < 0.005] += 4.0
    d[rng.random(d.shape) < 0.05] = np.nan
    one = disparity_plane_outliers(d, tile=64, threads=1)
    two = disparity_plane_outliers(d, tile=64, threads=2)
    assert one.sum() > 1000
    assert np.array_equal(one, two)
