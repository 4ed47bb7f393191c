"""The incremental render (the ground rendered once per camera, the scene cast only where the
objects or their shadows reach) gives the same image as the full render, bit for bit.

bench_small's geometry, true cameras and objects, the cameras scaled to 384² (2×2 adaptive
supersampling as in the scene): a calibration position (three boards and their shadows), a
registration pose (the arm) and the LAZMA reference view (the GZU texture, always supersampled).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from simulator import rng as rngmod
from simulator.bench import (
    actual_gzu_point,
    arm_objects,
    board_objects,
    build_rig,
    lazma_objects,
    placed_pose,
    sun_direction,
)
from simulator.config import load_scene
from simulator.geometry import Camera
from simulator.render import (
    Layers,
    Lighting,
    SceneObject,
    World,
    affected_pixels,
    camera_rays,
    render_ground,
    render_radiance,
)
from simulator.session import Sight, _draw_truth
from simulator.terrain import build_terrain

SIZE = 384


def _scaled(cam: Camera, size: int = SIZE) -> Camera:
    k = size / cam.width
    return Camera(size, size, cam.fx * k, cam.fy * k, (cam.cx + 0.5) * k - 0.5, (cam.cy + 0.5) * k - 0.5, cam.dist)


@pytest.fixture(scope="module")
def scene():
    sc = load_scene("bench_small")
    rig = build_rig(sc, sc.seed)
    st = _draw_truth(sc, sc.seed)
    light = Lighting(sun_direction(sc.sun.azimuth_deg, sc.sun.elevation_deg), sc.sun.irradiance, sc.sun.ambient)
    terrain = build_terrain(sc.terrain, rngmod.stream(sc.seed, "terrain"), sc.test_object.blobs)
    ground = [SceneObject("terrain", terrain.mesh(), terrain.albedo, smooth=True)]
    ground += lazma_objects(sc.lazma, sc.terrain.base_z_mm)
    cam, c2w = _scaled(rig.left), rig.left_to_oskm
    kw = {"row_chunk": 64, "adaptive": sc.image.adaptive, "contrast": sc.image.edge_contrast}
    base = render_ground(World(ground), light, cam, c2w, sc.image.supersample, **kw)
    pos = sc.test_object.reference_position
    pose = sc.registration_poses[0]
    wc = np.asarray(sc.lazma.window_center_oskm_mm, float)
    cases = {
        "calibration": board_objects(sc.test_object, placed_pose(sc.test_object.positions[pos], pos)),
        "registration": arm_objects(sc.manipulator, pose.az_deg, actual_gzu_point(pose, st.kin), sc.seed)[0],
        "lazma": arm_objects(sc.manipulator, st.window_command[0], np.array([wc[0], wc[1], st.control_height]),
                             sc.seed)[0],
    }
    return sc, light, ground, cam, c2w, kw, base, cases


def test_ground_render_is_the_full_render_of_the_ground(scene):
    sc, light, ground, cam, c2w, kw, base, _ = scene
    full = render_radiance(World(ground), light, cam, c2w, sc.image.supersample, **kw)
    assert np.array_equal(full, base.img)
    assert np.isfinite(base.P[base.gid >= 0]).all() and np.isnan(base.P[base.gid < 0]).all()


@pytest.mark.parametrize("case", ["calibration", "registration", "lazma"])
def test_incremental_render_equals_the_full_render(scene, case):
    sc, light, ground, cam, c2w, kw, base, cases = scene
    parts = cases[case]
    world, alone = World(ground + parts), World(parts)
    s = sc.image.supersample
    full = render_radiance(world, light, cam, c2w, s, **kw)
    inc = render_radiance(world, light, cam, c2w, s, **kw, base=base, parts=alone)
    assert np.array_equal(full, inc), f"{int((full != inc).sum())} pixels differ, max {np.abs(full - inc).max()}"
    region = affected_pixels(alone, light, cam, c2w, s, base, kw["row_chunk"])
    changed = full != base.img
    ring = cv2.dilate(region.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0   # adaptive: a 3×3 decision
    assert changed.any() and not changed[~ring].any()
    assert region.mean() < 0.6, region.mean()          # the point: most of the image is the ground's
    if case != "calibration":
        # the arm's shadow on the ground changed too, away from every object's outline (the boards'
        # shadows fall mostly behind the boards, as seen from the left camera)
        obj = (_centre_gid(world, light, cam, c2w) >= len(ground)).astype(np.uint8)
        near = cv2.dilate(obj, np.ones((7, 7), np.uint8)) > 0
        assert (changed & ~near).sum() > 50, (changed & ~near).sum()


@pytest.mark.parametrize("case", ["calibration", "registration", "lazma"])
def test_the_ground_and_the_objects_cast_as_one_scene(scene, case):
    """The ground's raycasting scene and the objects' own (render.Layers, session.Sight: the
    ground's search structure built once per session) give the very render, ray hits and
    truth-mark visibility of one scene holding both."""
    sc, light, ground, cam, c2w, kw, base, cases = scene
    parts = cases[case]
    world, gw, alone = World(ground + parts), World(ground), World(parts)
    layers = Layers(gw, alone)
    s = sc.image.supersample
    one = render_radiance(world, light, cam, c2w, s, **kw, base=base, parts=alone)
    two = render_radiance(layers, light, cam, c2w, s, **kw, base=base, parts=alone)
    assert np.array_equal(one, two), f"{int((one != two).sum())} pixels differ"
    d, ok = camera_rays(cam, np.arange(cam.height), 1)
    dirs = (d.reshape(-1, 3)[ok.ravel()] @ c2w.R.T).astype(np.float32)
    eye = np.broadcast_to(c2w.t.astype(np.float32), dirs.shape)
    a, b = world.cast(eye, dirs), layers.cast(eye, dirs)
    hit = np.isfinite(a["t_hit"])
    assert np.array_equal(a["t_hit"], b["t_hit"])
    for k in ("geometry_ids", "primitive_ids", "primitive_uvs", "primitive_normals"):
        assert np.array_equal(a[k][hit], b[k][hit]), k
    assert (b["geometry_ids"][hit] >= len(ground)).sum() > 100 and (b["geometry_ids"][hit] < len(ground)).any()
    front = c2w.t + a["t_hit"][hit, None].astype(np.float64) * dirs[hit]      # seen: the first hits
    P = np.concatenate([front, front + 5.0 * dirs[hit]])                     # and 5 mm behind them
    seen = world.visible(c2w.t, P)
    assert np.array_equal(seen, Sight((gw, alone)).visible(c2w.t, P))
    assert seen[:len(front)].mean() > 0.95 and not seen[len(front):].any()


def _centre_gid(world: World, light: Lighting, cam: Camera, c2w) -> np.ndarray:
    """(H, W) geometry id of each pixel-centre ray (a miss: 10⁶, so it counts as no ground)."""
    from simulator.render import camera_rays, shade
    d, ok = camera_rays(cam, np.arange(cam.height), 1)
    dirs = (d.reshape(-1, 3) @ c2w.R.T).astype(np.float32)
    _, g, _, _ = shade(world, light, c2w.t, dirs, info=True)
    g = np.where(g < 0, 10 ** 6, g)
    return np.where(ok.ravel(), g, 10 ** 6).reshape(cam.height, cam.width)
