"""A small synthetic stereo scene for the dense-matching and DEM tests: a textured height
field (a hill and a steep rock that casts a shadow and hides ground from one camera),
ray-cast with open3d from two converging cameras, with known geometry everywhere.

World frame = OSKM (Z up). ``osk_to_oskm`` is a fixed non-trivial transform so that the
frame chain of the pipeline is exercised.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.photogrammetry.geometry import Camera, Transform, rot_z_deg


@dataclass(frozen=True)
class SyntheticPair:
    left: np.ndarray              # (H, W) float32 [0, 1]
    right: np.ndarray
    cam: Camera                   # both cameras
    osk_to_left: Transform
    osk_to_right: Transform
    osk_to_oskm: Transform
    sun_dir: np.ndarray

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return surface_height(x, y)


ROCK = (120.0, 850.0, 45.0, 35.0)     # x, y, radius, height (mm)


def surface_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True OSKM height (mm) of the synthetic surface."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z = -750.0 + 25.0 * np.exp(-((x + 150) ** 2 + (y - 800) ** 2) / (2 * 120.0 ** 2))
    z += 4.0 * np.sin(x / 70.0) * np.cos(y / 90.0)
    rx, ry, rr, rh = ROCK
    rho2 = ((x - rx) ** 2 + (y - ry) ** 2) / rr ** 2
    z += rh * np.clip(1 - rho2, 0, None) ** 0.5
    return z


def _camera_pose(center: np.ndarray, yaw_deg: float, depression_deg: float, toe_deg: float) -> Transform:
    a, d = np.radians(yaw_deg + toe_deg), np.radians(depression_deg)
    z = np.array([np.sin(a) * np.cos(d), np.cos(a) * np.cos(d), -np.sin(d)])
    x = np.array([np.cos(a), -np.sin(a), 0.0])
    y = np.cross(z, x)
    R_cam_to_world = np.stack([x, y, z], 1)
    return Transform(R_cam_to_world, center, "cam", "oskm")


def _albedo_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    tex = np.zeros(shape, np.float32)
    for cell, amp in [(60.0, 0.15), (12.0, 0.2), (3.0, 0.25), (1.0, 0.2)]:
        small = (max(2, int(shape[0] / cell)), max(2, int(shape[1] / cell)))
        n = rng.normal(0, 1, small).astype(np.float32)
        tex += amp * cv2.resize(n, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(0.35 * (1 + tex), 0.03, 0.9)


def render_pair(size: int = 512, seed: int = 3, supersample: int = 2, sun_elevation_deg: float = 25.0,
                noise: float = 0.002, dist: tuple[float, ...] = (-0.05, 0.01, 0, 0, 0)) -> SyntheticPair:
    """Render the synthetic pair (``size``² px, the fixed bench-like geometry)."""
    rng = np.random.default_rng(seed)
    f = 0.7 * size
    cam = Camera(size, size, f, f, (size - 1) / 2, (size - 1) / 2, np.asarray(dist, float))
    centre = np.array([0.0, 100.0, 250.0])
    base = _camera_pose(centre, 0.0, 48.0, 0.0)
    xaxis = base.R[:, 0]
    l2w = _camera_pose(centre - 100 * xaxis, 0.0, 48.0, 2.0)
    r2w = _camera_pose(centre + 100 * xaxis, 0.0, 48.0, -2.0)
    # height field mesh
    xs = np.arange(-900.0, 900.0 + 1e-9, 2.0)
    ys = np.arange(150.0, 2200.0 + 1e-9, 2.0)
    X, Y = np.meshgrid(xs, ys)
    Z = surface_height(X, Y)
    V = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    nx = len(xs)
    i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
    T = np.concatenate([np.stack([i, i + 1, i + nx + 1], -1).reshape(-1, 3),
                        np.stack([i, i + nx + 1, i + nx], -1).reshape(-1, 3)]).astype(np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(V)
    m.triangle.indices = o3d.core.Tensor(T)
    scene.add_triangles(m)
    tex = _albedo_texture(rng, (2100, 1850))      # 1 mm texels over x ∈ [-925, 925], y ∈ [100, 2200]
    az, el = np.radians(60.0), np.radians(sun_elevation_deg)
    sun = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])

    def render(cam_to_world: Transform) -> np.ndarray:
        off = (np.arange(supersample) + 0.5) / supersample - 0.5
        v, u = np.mgrid[0:size, 0:size].astype(float)
        uu = (u[:, :, None, None] + off[None, None, None, :]) + 0 * off[None, None, :, None]
        vv = (v[:, :, None, None] + off[None, None, :, None]) + 0 * off[None, None, None, :]
        uv = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
        n = cv2.undistortPoints(uv, cam.K, cam.dist,
                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
        d = np.concatenate([n, np.ones((len(n), 1))], 1)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)) @ cam_to_world.R.T
        o = np.broadcast_to(cam_to_world.t, d.shape)
        r = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        t = r["t_hit"].numpy().astype(float)
        hit = np.isfinite(t)
        P = o + np.where(hit, t, 0)[:, None] * d
        N = r["primitive_normals"].numpy().astype(float)
        N *= np.sign(N[:, 2:3] + 1e-12)
        npx = P.shape[0]
        side = int(np.ceil(np.sqrt(npx)))
        mx = np.zeros(side * side, np.float32)
        my = np.zeros(side * side, np.float32)
        mx[:npx], my[:npx] = P[:, 0] + 925.0, P[:, 1] - 100.0
        alb = cv2.remap(tex, mx.reshape(side, side), my.reshape(side, side), cv2.INTER_LINEAR).ravel()[:npx]
        cos = np.clip(N @ sun, 0, None)
        so = P + 0.05 * N
        occ = scene.test_occlusions(o3d.core.Tensor(np.concatenate([so, np.broadcast_to(sun, so.shape)], 1)
                                                    .astype(np.float32))).numpy().astype(bool)
        L = alb * (1.8 * np.where(occ, 0.0, cos) + 0.2)
        L = np.where(hit, L, 0.0)
        img = L.reshape(size, size, supersample * supersample).mean(-1)
        img = img + rng.normal(0, noise, img.shape)
        return np.clip(img, 0, 1).astype(np.float32)

    osk_to_oskm = Transform(rot_z_deg(12.0), np.array([30.0, 650.0, -720.0]), "osk", "oskm")
    osk_to_left = Transform(l2w.R, l2w.t, "left", "oskm").inverse() @ osk_to_oskm
    osk_to_right = Transform(r2w.R, r2w.t, "right", "oskm").inverse() @ osk_to_oskm
    return SyntheticPair(render(l2w), render(r2w), cam, osk_to_left, osk_to_right, osk_to_oskm, sun)


# --------------------------------------------------------------------------- tests

import pytest  # noqa: E402

from pipeline.photogrammetry.dem import (  # noqa: E402
    DemGrid,
    DemParams,
    build_survey_dem,
    fill_holes,
    grid_mesh,
    heights_at_centres,
    occluded_from,
    remove_dem_speckles,
    sample_dem,
)
from pipeline.photogrammetry.dem.dense import (  # noqa: E402
    MatchParams,
    disparity_search_range,
    disparity_to_rect_points,
    fill_disparity,
    left_right_check,
    match_stereo,
    plain_sgbm,
    refine_subpixel,
    to_uint8_image,
)
from pipeline.photogrammetry.dem.rectify import rectify_image, rectify_points, stereo_rectify  # noqa: E402
from pipeline.photogrammetry.geometry import bsk_from_cameras  # noqa: E402
from pipeline.photogrammetry.rig import Rig  # noqa: E402


@pytest.fixture(scope="module")
def pair() -> SyntheticPair:
    return render_pair(512)


def _rig(p: SyntheticPair) -> Rig:
    l2r = p.osk_to_right @ p.osk_to_left.inverse()
    return Rig(p.cam, p.cam, p.osk_to_left, p.osk_to_right, p.osk_to_left.inverse() @ bsk_from_cameras(l2r).inverse())


def _surface_points(p: SyntheticPair, n: int = 3000, seed: int = 0) -> np.ndarray:
    """(n, 3) true surface points (OSKM) in the working area, away from the rock."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-300, 300, n), rng.uniform(600, 1200, n)
    far = np.hypot(x - ROCK[0], y - ROCK[1]) > 2 * ROCK[2]
    x, y = x[far], y[far]
    return np.stack([x, y, surface_height(x, y)], 1)


def _true_rect(p: SyntheticPair, rect, P_oskm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Po = p.osk_to_oskm.inverse().apply(P_oskm)
    rl = rectify_points(rect, p.cam, "left", p.cam.project(Po, p.osk_to_left))
    rr = rectify_points(rect, p.cam, "right", p.cam.project(Po, p.osk_to_right))
    return rl, rr


def test_rectification_aligns_rows_and_triangulates_back(pair):
    """Rectified projections of 3D points share a row (< 1e-6 px), and their disparity
    triangulates back to the point (< 1e-3 mm)."""
    rect = stereo_rectify(pair.cam, pair.cam, pair.osk_to_right @ pair.osk_to_left.inverse())
    P = _surface_points(pair, 200)
    rl, rr = _true_rect(pair, rect, P)
    assert np.abs(rl[:, 1] - rr[:, 1]).max() < 1e-6
    Pr = disparity_to_rect_points(rect, (rl[:, 0] - rr[:, 0]), rl[:, 1], rl[:, 0]).astype(float)
    from pipeline.photogrammetry.geometry import Transform
    rect_to_oskm = (Transform(rect.R_left, np.zeros(3), "left", "rect") @ pair.osk_to_left
                    @ pair.osk_to_oskm.inverse()).inverse()
    assert np.abs(rect_to_oskm.apply(Pr) - P).max() < 2e-3


def test_match_stereo_is_accurate_and_unbiased(pair):
    """Dense disparities at true surface points: median |error| ≤ 0.15 px, |bias| ≤ 0.05 px."""
    rect = stereo_rectify(pair.cam, pair.cam, pair.osk_to_right @ pair.osk_to_left.inverse())
    L, R = rectify_image(pair.left, rect.maps_left), rectify_image(pair.right, rect.maps_right)
    m = match_stereo(to_uint8_image(L), to_uint8_image(R), 16, 80, MatchParams(), L, R)
    rl, rr = _true_rect(pair, rect, _surface_points(pair))
    from pipeline.photogrammetry.dem import bilinear_nan
    d, _ = bilinear_nan(m.disparity, rl[:, 0], rl[:, 1])
    e = (d - (rl[:, 0] - rr[:, 0]))[np.isfinite(d)]
    assert e.size > 0.9 * len(rl)
    assert np.median(np.abs(e)) <= 0.15 and abs(np.mean(e)) <= 0.05


def test_search_range_brackets_the_scene(pair):
    """The coarse pass finds a disparity range that contains the true disparities."""
    rect = stereo_rectify(pair.cam, pair.cam, pair.osk_to_right @ pair.osk_to_left.inverse())
    L, R = rectify_image(pair.left, rect.maps_left), rectify_image(pair.right, rect.maps_right)
    d_min, n_disp, _ = disparity_search_range(to_uint8_image(L), to_uint8_image(R), rect.fb / 250.0)
    rl, rr = _true_rect(pair, rect, _surface_points(pair))
    d = rl[:, 0] - rr[:, 0]
    assert d_min <= d.min() and d.max() <= d_min + n_disp and n_disp % 16 == 0 and n_disp <= 160


def _shifted_texture(shift: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.random((400, 1600)).astype(np.float32), (0, 0), 2.0)
    big = cv2.resize(big, (800, 200), interpolation=cv2.INTER_AREA)
    big = (big - big.min()) / (big.max() - big.min())
    left = cv2.warpAffine(big, np.float32([[1, 0, shift], [0, 1, 0]]), (800, 200), flags=cv2.INTER_CUBIC)
    return left, big


@pytest.mark.parametrize("frac", [0.25, 0.375, 0.625, 0.75])
def test_refinement_removes_pixel_locking(frac):
    """At fractional shifts SGBM's parabola is biased by ≥ 0.1 px; the refinement brings the
    bias below 0.05 px."""
    left, right = _shifted_texture(20 + frac)
    p0 = MatchParams(refine_iterations=0)
    raw = match_stereo(to_uint8_image(left), to_uint8_image(right), 0, 64, p0, left, right).disparity
    ref = refine_subpixel(left, right, raw)
    win = (slice(20, -20), slice(100, -40))
    assert abs(np.nanmean(raw[win]) - (20 + frac)) >= 0.1
    assert abs(np.nanmean(ref[win]) - (20 + frac)) <= 0.05


def test_refinement_in_strips_is_the_refinement_in_one_piece():
    """The refinement's row strips on threads (each with its windows' reach around it) give every
    pixel the value one piece gives, bit for bit, on a slanted, holed disparity map; and it still
    refines (mean error at true disparities ≤ 0.05 px from a start 0.3 px off)."""
    rng = np.random.default_rng(5)
    H, W = 480, 420
    right = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 1.5)
    right = (right - right.min()) / (right.max() - right.min())
    true = (12.0 + 6.0 * np.arange(H, dtype=np.float32)[:, None] / H) * np.ones((1, W - 40), np.float32)
    xs = np.arange(W - 40, dtype=np.float32)[None, :] + 30.0
    ys = np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], true.shape)
    left = cv2.remap(right, np.ascontiguousarray(xs - true), np.ascontiguousarray(ys), cv2.INTER_CUBIC)
    start = (true + 0.3).astype(np.float32)
    start[rng.random(start.shape) < 0.05] = np.nan
    one = refine_subpixel(left, right, start, 2, 2.0, x0=30, threads=1)
    for n in (2, 3):
        assert np.array_equal(refine_subpixel(left, right, start, 2, 2.0, x0=30, threads=n), one, equal_nan=True)
    inner = (slice(20, -20), slice(20, -20))
    assert abs(float(np.nanmean((one - true)[inner]))) <= 0.05 < abs(float(np.nanmean((start - true)[inner])))


def test_left_right_check_classifies_occlusion():
    """A foreground strip hides background from the right camera: those pixels fail the check
    as occluded; agreeing pixels are kept; matches beyond the image are outside."""
    W = 40
    dl = np.full((1, W), 5.0, np.float32)
    dl[0, 20:26] = 10.0                     # foreground in the left image
    dr = np.full((1, W), 5.0, np.float32)
    dr[0, 10:16] = 10.0                     # where the foreground lands in the right image
    dl[0, 16:20] = 5.0                      # background left of the strip: hidden in the right view
    keep, occ, outside, _ = left_right_check(dl, dr, 1.0)
    assert keep[0, 20:26].all() and keep[0, 30:].all()
    assert occ[0, 16:20].all() and not occ[0, 30:].any()
    assert outside[0, :5].all() and not keep[0, :5].any()


def test_fill_disparity_fills_every_row():
    """The filled map has no NaN on rows with data and keeps measured values."""
    rng = np.random.default_rng(1)
    d = rng.uniform(10, 20, (50, 60)).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = np.nan
    g = (rng.random((50, 60)) * 255).astype(np.uint8)
    f = fill_disparity(d, g)
    assert np.all(np.isfinite(f)) and np.array_equal(f[np.isfinite(d)], d[np.isfinite(d)])


def test_beats_plain_sgbm_on_middlebury_motorcycle():
    """Middlebury 2014 Motorcycle (scikit-image): our matcher, filled, has bad-2 ≤ 10 % over all
    ground-truth pixels (missing counts as bad) and at most 0.6× plain SGBM's."""
    import skimage.data
    lft, rgt, gt = skimage.data.stereo_motorcycle()
    L, R = cv2.cvtColor(lft, cv2.COLOR_RGB2GRAY), cv2.cvtColor(rgt, cv2.COLOR_RGB2GRAY)
    valid = np.isfinite(gt)

    def bad2(d):
        ok = np.isfinite(d) & valid & (np.abs(np.nan_to_num(d, nan=1e9) - np.nan_to_num(gt)) <= 2)
        return 1 - ok.sum() / valid.sum()

    ours = fill_disparity(match_stereo(L, R, 0, 64).disparity, L)
    plain = plain_sgbm(L, R, 0, 64)
    assert bad2(ours) <= 0.10 and bad2(ours) <= 0.6 * bad2(plain), (bad2(ours), bad2(plain))


def test_survey_dem_on_the_synthetic_scene(pair):
    """The synthetic scene's DEM: RMSE ≤ 4 mm at 512 px (≈ 0.15 px of disparity), no spike
    (max ≤ 20 mm), ≥ 90 % of the cells; flagged-occluded cells are NaN, and around the rock
    (35 mm high with vertical flanks) no cell makes a ridge: each is unknown or within 15 mm
    (at 512 px a pixel is ≈ 3.6 mm there, and a 3-px block blurs the flank over a cell or two)."""
    grid = DemGrid.from_extent((-400, 400), (500, 1300), 5.0)
    d = build_survey_dem(pair.left, pair.right, _rig(pair), pair.osk_to_oskm, grid, DemParams())
    X, Y = grid.centers()
    e = d.z - surface_height(X, Y)
    assert np.sqrt(np.nanmean(e ** 2)) <= 4.0 and np.nanmax(np.abs(e)) <= 20.0
    assert np.isfinite(d.z).mean() >= 0.9
    occ = (d.flags & 2) > 0
    assert np.all(~np.isfinite(d.z[occ]))
    rx, ry, rr, _ = ROCK
    ring = (np.hypot(X - rx, Y - ry) > 0.8 * rr) & (np.hypot(X - rx, Y - ry) < 2.5 * rr)
    assert np.all(~np.isfinite(e[ring]) | (np.abs(e[ring]) <= 15.0))


def test_survey_dem_sigma_is_honest_on_the_synthetic_scene(pair):
    """The σ map describes this other renderer's errors too: RMS of err/σ in [0.5, 2] and at
    most 2 % beyond 3σ (measured 1.07 and 0.6 % at 512 px; the former σ: 2.37 and 12 %)."""
    grid = DemGrid.from_extent((-400, 400), (500, 1300), 5.0)
    d = build_survey_dem(pair.left, pair.right, _rig(pair), pair.osk_to_oskm, grid, DemParams())
    X, Y = grid.centers()
    e = d.z - surface_height(X, Y)
    ok = np.isfinite(e)
    r = e[ok] / d.sigma[ok]
    assert ok.sum() > 0.9 * ok.size
    assert 0.5 <= float(np.sqrt(np.mean(r ** 2))) <= 2.0
    assert float(np.mean(np.abs(r) > 3)) <= 0.02


def test_heights_at_centres_on_a_plane():
    """On an exact fronto-parallel disparity plane the centre intersection returns its height."""
    from pipeline.photogrammetry.dem.rectify import Rectification
    from pipeline.photogrammetry.geometry import Transform
    empty = (np.zeros((0, 0), np.float32),) * 2
    rect = Rectification((200, 200), 100.0, 99.5, 99.5, 100.0, np.eye(3), np.eye(3), empty, empty)
    # rect frame = OSKM turned to look down: camera z = −Z, height plane Z = −1000 → depth 1000
    oskm_to_rect = Transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3), "oskm", "rect")
    disp = np.full((200, 200), rect.fb / 1000.0, np.float32)
    x = np.array([0.0, 100.0, -250.0])
    y = np.array([0.0, -50.0, 300.0])
    h = heights_at_centres(x, y, np.full(3, -990.0), disp, rect, oskm_to_rect)
    assert np.allclose(h.z, -1000.0, atol=1e-3)
    assert np.allclose(h.dz_dd, 1000.0 ** 2 / rect.fb, rtol=1e-3)


def test_centre_intersection_refused_beside_an_unknown_pixel_or_a_step():
    """A sample with an unknown pixel or a depth step among its four neighbours is refused; the
    same sample beside known, smooth pixels is taken."""
    from pipeline.photogrammetry.dem.rectify import Rectification
    from pipeline.photogrammetry.geometry import Transform
    empty = (np.zeros((0, 0), np.float32),) * 2
    rect = Rectification((200, 200), 100.0, 99.5, 99.5, 100.0, np.eye(3), np.eye(3), empty, empty)
    oskm_to_rect = Transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3), "oskm", "rect")
    plane = np.full((200, 200), rect.fb / 1000.0, np.float32)
    # the centres (0, 0) and (100, -50) project to (99.5, 99.5) and (109.5, 104.5) at depth 1000
    disp = plane.copy()
    disp[100, 100] = np.nan               # an unknown neighbour of the first (bilinear weight 0.25)
    disp[104, 109] = rect.fb / 500.0      # a step among the neighbours of the second
    x, y = np.array([0.0, 100.0]), np.array([0.0, -50.0])
    assert np.all(np.isnan(heights_at_centres(x, y, np.full(2, -990.0), disp, rect, oskm_to_rect).z))
    assert np.allclose(heights_at_centres(x, y, np.full(2, -990.0), plane, rect, oskm_to_rect).z, -1000.0, atol=1e-3)


def test_grid_json_round_trip_and_sampling():
    """DemGrid survives dem.json, and sample_dem is exact on a plane, NaN outside."""
    g = DemGrid.from_extent((-100, 100), (0, 50), 5.0)
    assert DemGrid.from_json(g.to_json()) == g and g.shape == (10, 40)
    X, Y = g.centers()
    z = 0.3 * X - 0.2 * Y
    v = sample_dem(g, z, np.array([1.3, -50.0, 500.0]), np.array([20.1, 7.0, 0.0]))
    assert np.allclose(v[:2], [0.3 * 1.3 - 0.2 * 20.1, 0.3 * -50 - 0.2 * 7]) and np.isnan(v[2])


def test_fill_holes_and_speckles():
    """A small hole in a plane is filled exactly (harmonic on a plane), a blocked one is not;
    an isolated spike is removed."""
    g = DemGrid.from_extent((0, 100), (0, 100), 5.0)
    X, Y = g.centers()
    z = 0.5 * X + 0.1 * Y
    ref = z.copy()
    z[5:7, 5:7] = np.nan
    z[12:14, 12:14] = np.nan
    fillable = np.ones(z.shape, bool)
    fillable[12, 12] = False
    filled = fill_holes(z, fillable, 25)
    assert filled[5:7, 5:7].all() and np.allclose(z[5:7, 5:7], ref[5:7, 5:7], atol=1e-2)
    assert np.isnan(z[12:14, 12:14]).all()
    z2 = ref.copy()
    z2[10, 3] += 80.0
    removed = remove_dem_speckles(z2, 4, 10.0)
    assert removed.sum() == 1 and np.isnan(z2[10, 3])


def test_occlusion_behind_a_wall():
    """Cells behind a 50 mm wall, seen from a low camera, are hidden; cells in front are not."""
    g = DemGrid.from_extent((0, 500), (0, 100), 5.0)
    z = np.zeros(g.shape)
    z[:, 50:52] = 50.0                      # wall at x ≈ 250 mm
    eye = np.array([0.0, 50.0, 100.0])      # camera at x = 0, 100 mm up
    cells = np.array([[10, 40], [10, 60], [10, 99]])
    hid = occluded_from(g, z, cells, eye)
    assert list(hid) == [False, True, True]


def test_grid_mesh_cuts_jumps():
    """The grid mesh has two triangles per known square, normals up, none across a jump."""
    g = DemGrid.from_extent((0, 50), (0, 50), 5.0)
    X, Y = g.centers()
    z = 0.1 * X
    z[:, 5:] += 100.0
    mesh = grid_mesh(g, z, np.full(g.shape, 0.5), max_jump_mm=20.0)
    assert len(mesh.triangles) == 2 * 9 * 9 - 2 * 9
    assert np.all(mesh.triangle_normals()[:, 2] > 0.9)
    assert np.all(mesh.vertex_normals[:, 2] > 0.9) and np.allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1)


def test_band_ranges_follow_the_rows_inside_the_pair_range():
    """Each band's range holds the coarse disparities of its rows (and of ``reach_rows`` around),
    stays inside the pair's range, and spans a fraction of it when the disparity changes down the
    image; a band without coarse values takes the fallback's, and with none there the pair's range."""
    from pipeline.photogrammetry.dem.dense import band_ranges
    f, H = 4, 1024
    rows = (np.arange(H // f) * f)[:, None]
    coarse = np.broadcast_to(40.0 + 0.2 * rows, (H // f, 64)).astype(float).copy()   # 40 → 244 px
    fallback = coarse.copy()
    coarse[:64] = np.nan                      # the first band outside the "grid": the fallback's values
    fallback[:32] = np.nan
    b = band_ranges(coarse, f, H, 32, 224, band_rows=256, reach_rows=32, fallback_disp=fallback)
    assert b.starts == (0, 256, 512, 768, 1024) and all(n % 16 == 0 for n in b.n_disp)
    lo, hi = b.row_ranges()
    assert np.all(lo >= 32) and np.all(hi <= 32 + 224)
    for i in range(1, 4):                     # the band's own rows are inside its range
        r0, r1 = b.starts[i], b.starts[i + 1]
        assert b.d_min[i] <= 40 + 0.2 * r0 and 40 + 0.2 * (r1 - 1) <= b.d_min[i] + b.n_disp[i]
    assert b.disparities_searched() < 0.5 * H * 224
    empty = band_ranges(np.full((H // f, 64), np.nan), f, H, 32, 224, band_rows=256)
    assert set(empty.d_min) == {32} and set(empty.n_disp) == {224}
    whole = band_ranges(coarse, f, H, 32, 224, band_rows=0)
    assert whole.starts == (0, H) and whole.d_min == (32,) and whole.n_disp == (224,)


def test_banded_matching_keeps_the_dem(pair):
    """The DEM matched in bands of 128 rows (each over its own range) against one band over the
    whole range, on the synthetic scene at 512 px: fewer disparities searched, the same errors
    against the true surface (RMSE within 0.1 mm of each other, and within the 4 mm of the DEM
    test), the same completeness within 1 %."""
    grid = DemGrid.from_extent((-400, 400), (500, 1300), 5.0)
    X, Y = grid.centers()
    res = {}
    for rows in (0, 128):
        d = build_survey_dem(pair.left, pair.right, _rig(pair), pair.osk_to_oskm, grid, DemParams(band_rows=rows))
        e = d.z - surface_height(X, Y)
        res[rows] = (float(np.sqrt(np.nanmean(e ** 2))), float(np.isfinite(d.z).mean()), d.stats)
    r0, r1 = res[128][2]["matched_rows"]           # the rows that see the grid, in bands of 128
    n = r1 - r0
    assert res[0][2]["disparity_bands"] == 1
    assert res[128][2]["disparity_bands"] == len(range(0, n, 128)) - (0 < n % 128 < 64 and n > 128)
    assert res[128][2]["sgbm_work_fraction"] < 0.9 * res[0][2]["sgbm_work_fraction"]
    assert abs(res[128][0] - res[0][0]) <= 0.1 and res[128][0] <= 4.0
    assert abs(res[128][1] - res[0][1]) <= 0.01


def test_mesh_ply_reads_back_with_open3d(tmp_path):
    """The PLY writer's file as open3d reads it: the same vertices, triangles, normals and colours
    (8-bit), and the normals are open3d's own (area-weighted, unit)."""
    from pathlib import Path

    from pipeline.common.io import write_mesh_ply
    g = DemGrid.from_extent((0, 100), (0, 80), 5.0)
    X, Y = g.centers()
    z = 0.2 * X + 0.01 * Y ** 1.5
    z[3:5, 6:9] = np.nan
    mesh = grid_mesh(g, z, np.random.default_rng(0).random(g.shape), max_jump_mm=20.0)
    write_mesh_ply(Path(tmp_path / "m.ply"), mesh)
    r = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert np.array_equal(np.asarray(r.vertices), mesh.vertices)
    assert np.array_equal(np.asarray(r.triangles), mesh.triangles)
    assert np.abs(np.asarray(r.vertex_normals) - mesh.vertex_normals).max() < 1e-12
    assert np.abs(np.asarray(r.vertex_colors) - mesh.vertex_colors).max() <= 0.5 / 255 + 1e-9
    r.compute_vertex_normals()
    assert np.abs(np.asarray(r.vertex_normals) - mesh.vertex_normals).max() < 1e-9


def test_matching_only_the_rows_that_see_the_grid_keeps_the_dem(pair):
    """The rows matched are the bands that hold the rows seeing the grid
    (``DemParams.grid_rows_margin_px``; bands of 64 rows here): on the synthetic scene at 512 px
    fewer rows than the image's, each band matched as with every row, so the same heights (all
    within 0.01 mm; the rest of the chain sees the rows near the cut differently) and the same
    completeness; the disparity map is returned at the full rectified size, unknown outside
    those rows."""
    from pipeline.photogrammetry.dem.survey import grid_rows
    grid = DemGrid.from_extent((-400, 400), (500, 1300), 5.0)
    X, Y = grid.centers()
    res = {}
    for margin in (-1, 64):
        d = build_survey_dem(pair.left, pair.right, _rig(pair), pair.osk_to_oskm, grid,
                             DemParams(grid_rows_margin_px=margin, band_rows=64))
        e = d.z - surface_height(X, Y)
        res[margin] = (float(np.sqrt(np.nanmean(e ** 2))), float(np.isfinite(d.z).mean()), d)
    W, H = res[64][2].rect.size
    r0, r1 = res[64][2].stats["matched_rows"]
    assert res[-1][2].stats["matched_rows"] == [0, H] and 0 < r1 - r0 < H
    assert res[64][2].disparity.shape == (H, W)
    assert not np.any(np.isfinite(res[64][2].disparity[:r0])) and not np.any(np.isfinite(res[64][2].disparity[r1:]))
    za, zb = res[-1][2].z, res[64][2].z
    assert np.array_equal(np.isfinite(za), np.isfinite(zb))
    assert np.nanmax(np.abs(za - zb)) <= 0.01
    wanted = np.zeros((100, 40), bool)
    wanted[30:41, 5] = True
    assert grid_rows(wanted, 4, 400, 10) == (108, 174) and grid_rows(wanted, 4, 400, -1) == (0, 400)
    assert grid_rows(np.zeros((100, 40), bool), 4, 400, 10) == (0, 400)
    from pipeline.photogrammetry.dem.dense import DisparityBands
    b = DisparityBands((0, 64, 128, 192, 250), (10, 20, 30, 40), (16, 32, 48, 64))
    w = b.within(100, 140)
    assert w.starts == (64, 128, 192) and w.d_min == (20, 30) and w.n_disp == (32, 48)
    assert w.row_ranges()[0].shape == (128,) and b.within(0, 250) == b


def test_survey_dem_on_two_threads_is_the_one_thread_dem(pair, monkeypatch):
    """The work put beside other work (the texture mask beside SGBM, the σ map's measured cells
    beside the occlusion test and the fill, and the rest of the second thread's) changes nothing:
    with two workers the DEM, σ and flags are bit for bit those of one worker, and that DEM is
    still within the synthetic scene's bounds (RMSE ≤ 4 mm, ≥ 90 % of the cells, the σ's RMS of
    err/σ in [0.5, 2])."""
    grid = DemGrid.from_extent((-400, 400), (500, 1300), 5.0)
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv("LUNAPIPE_WORKERS", n)
        out[n] = build_survey_dem(pair.left, pair.right, _rig(pair), pair.osk_to_oskm, grid, DemParams())
    one, two = out["1"], out["2"]
    for a, b in ((one.z, two.z), (one.sigma, two.sigma), (one.flags, two.flags)):
        assert a.tobytes() == b.tobytes()
    assert one.stats["sigma_d_px_median"] == two.stats["sigma_d_px_median"]
    X, Y = grid.centers()
    e = two.z - surface_height(X, Y)
    ok = np.isfinite(e)
    assert np.sqrt(np.mean(e[ok] ** 2)) <= 4.0 and ok.mean() >= 0.9
    assert 0.5 <= float(np.sqrt(np.mean((e[ok] / two.sigma[ok]) ** 2))) <= 2.0


def test_sigma_map_from_the_heights_before_the_fill_is_the_sigma_map():
    """The σ map's measured-cell part (:func:`_measured_sigma_parts`) taken from the heights before
    the holes are filled gives the σ map computed after the fill, bit for bit, with and without
    a texture bound; and a filled cell gets a σ (finite, positive) from the cells around it."""
    from pipeline.photogrammetry.dem.grid import CellStats
    from pipeline.photogrammetry.dem.rectify import Rectification
    from pipeline.photogrammetry.dem.survey import _measured_sigma_parts, _sigma_map
    g = DemGrid.from_extent((-100, 100), (-100, 100), 5.0)
    X, Y = g.centers()
    z = (-750 + 0.05 * X + 3 * np.sin(Y / 30)).astype(float)
    z[10:13, 20:22] = np.nan                              # a hole the fill closes
    z[:2, :5] = np.nan                                    # a border gap it leaves
    f, B = 1200.0, 80.0
    no_maps = (np.zeros((0, 0), np.float32),) * 2
    rect = Rectification((512, 512), f, 256.0, 256.0, B, np.eye(3), np.eye(3), no_maps, no_maps)
    oskm_to_rect = Transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3), "oskm", "rect")
    rng = np.random.default_rng(3)
    disp = (f * B / 750 + rng.normal(0, 0.1, (512, 512))).astype(np.float32)
    count = np.where(np.isfinite(z), 9, 0)
    cells = CellStats(np.where(np.isfinite(z), z, np.nan), np.where(np.isfinite(z), 0.3, np.nan), count,
                      np.where(np.isfinite(z), 0.1, np.nan))
    before = z.copy()
    filled = fill_holes(z, np.ones(z.shape, bool), 20)
    assert filled.sum() == 6
    for bound in (None, np.full((512, 512), 0.05, np.float32)):
        sd = None if bound is None else np.full((512, 512), 0.08, np.float32)
        whole = _sigma_map(g, z, cells, np.zeros(z.shape, bool), filled, disp, rect, oskm_to_rect, 8.0, bound, sd)
        parts = _measured_sigma_parts(g, before, disp, rect, oskm_to_rect, 8.0, bound, sd)
        split = _sigma_map(g, z, cells, np.zeros(z.shape, bool), filled, disp, rect, oskm_to_rect, 8.0, parts=parts)
        assert whole[0].tobytes() == split[0].tobytes() and whole[1] == split[1]
        assert np.all(np.isfinite(whole[0][filled])) and np.all(whole[0][filled] > 0)


def test_search_range_after_the_prepass_brackets_the_scene(pair, monkeypatch):
    """With the pre-pass at half the coarse resolution (forced here: at 512 px the coarse pass
    searches few disparities), the coarse pass searches a narrower range than the whole
    ``0 … fb / min_depth``, and the full-resolution range it finds still contains every true
    disparity, within 2 px and 16 disparities of the range found without it."""
    import pipeline.photogrammetry.dem.dense as dense
    monkeypatch.setattr(dense, "PREPASS_MIN_DISP", 0)
    rect = stereo_rectify(pair.cam, pair.cam, pair.osk_to_right @ pair.osk_to_left.inverse())
    L, R = rectify_image(pair.left, rect.maps_left), rectify_image(pair.right, rect.maps_right)
    Lm, Rm = to_uint8_image(L), to_uint8_image(R)
    d0, n0, whole = disparity_search_range(Lm, Rm, rect.fb / 250.0)
    d_min, n_disp, coarse = disparity_search_range(Lm, Rm, rect.fb / 250.0, prepass=True)
    rl, rr = _true_rect(pair, rect, _surface_points(pair))
    d = rl[:, 0] - rr[:, 0]
    assert d_min <= d.min() and d.max() <= d_min + n_disp and n_disp % 16 == 0
    assert coarse.d_min > whole.d_min or coarse.n_disp < whole.n_disp
    assert coarse.d_min <= d.min() / 4 and d.max() / 4 <= coarse.d_min + coarse.n_disp
    assert abs(d_min - d0) <= 2 and abs(n_disp - n0) <= 16
