"""Stage map_placement on bench_small: the placement-accuracy map ``dem/placement_3sigma.tif``
on build_dem's north-up grid, against compute_targets' own prediction at the DEM picks."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio

from pipeline.artifacts import read_dem_raster
from pipeline.common.io import read_json
from pipeline.photogrammetry.dem import DemGrid
from pipeline.photogrammetry.placement_map import bilinear_many, nearest_many, reachable_many, spread_many
from pipeline.photogrammetry.targets import DemGridInfo, command_for_point, dem_height, reachability
from tests.stages.test_build_dem import dem_run  # noqa: F401  (session fixture)
from tests.stages.test_register_arm import feed, run_stage

TG_INPUTS = ["session:survey", "orientation", "registration", "dem", "dem_meta", "dem_sigma"]
PM_INPUTS = ["orientation", "registration", "dem", "dem_meta", "dem_sigma"]     # not targets.json


def _session_with_cell_picks(src: Path, root: Path, meta: dict, n: int = 20) -> Path:
    """bench_small with ``n`` extra DEM picks at random known cell centres (C01...)."""
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("out", ".*"))
    g = DemGrid.from_json(meta)
    z = read_dem_raster(Path(meta["_dem"]), meta)
    ok = np.argwhere(np.isfinite(z[:-1, :-1]) & np.isfinite(z[1:, :-1]) & np.isfinite(z[:-1, 1:]) & np.isfinite(z[1:, 1:]))
    pick = ok[np.random.default_rng(11).choice(len(ok), n, replace=False)]
    with open(root / "survey" / "dem_picks.csv", "a") as fh:
        for i, (r, c) in enumerate(pick):
            fh.write(f"C{i + 1:02d},target,{g.x0 + c * g.cell_mm:.6f},{g.y0 + r * g.cell_mm:.6f}\n")
    return root


@pytest.fixture(scope="module")
def mapped(dem_run, bench_small_session: Path, tmp_path_factory):  # noqa: F811
    """Fed orientation + registration (with their covariances), build_dem's DEM, compute_targets
    (bench_small's DEM picks and 20 at cell centres), then map_placement: (out, its result, seconds)."""
    dem_out, _, _ = dem_run
    work = tmp_path_factory.mktemp("pmap")
    meta = {**read_json(dem_out / "dem/dem.json"), "_dem": str(dem_out / "dem/dem.tif")}
    root = _session_with_cell_picks(bench_small_session, work / "session", meta)
    out = feed(root, work / "out")
    shutil.copytree(dem_out / "dem", out / "dem", dirs_exist_ok=True)
    run_stage("compute_targets", root, out, TG_INPUTS, ["targets"])
    t0 = time.perf_counter()
    res = run_stage("map_placement", root, out, PM_INPUTS, ["placement_map"])
    return out, res, time.perf_counter() - t0


def test_map_equals_the_targets_prediction(mapped):
    """At the 20 DEM picks on cell centres, the map's cell is within 1 % of targets.json's
    placement_radius_3sigma_mm (NaN where unreachable). At bench_small's own off-centre picks the
    map's pixel there (the nearest cell, as a GIS samples it) is within 1 % too: the pick's terrain
    spread is that of its nearest cell's window (before that change, the bilinear value of the
    map was up to 7.1 % off, and 11.5 % on bench)."""
    out, _, _ = mapped
    meta = read_json(out / "dem/dem.json")
    g = DemGrid.from_json(meta)
    info = DemGridInfo((g.x0, g.y0), g.cell_mm, g.shape)
    pm = read_dem_raster(out / "dem/placement_3sigma.tif", meta)
    tg = read_json(out / "targets.json")["targets"]
    cells = {k: t for k, t in tg.items() if k.startswith("C") and t["source"] == "dem"}
    assert len(cells) == 20
    n_reach = 0
    for k, t in cells.items():
        r, c = round((t["y_oskm_picked"] - g.y0) / g.cell_mm), round((t["x_oskm_picked"] - g.x0) / g.cell_mm)
        if not t["reachable"]:
            assert not np.isfinite(pm[r, c]), k
            continue
        n_reach += 1
        assert float(pm[r, c]) == pytest.approx(t["placement_radius_3sigma_mm"], rel=0.01), (k, pm[r, c], t)
    assert n_reach >= 10
    own = {k: t for k, t in tg.items() if k.startswith("D") and t.get("placement_radius_3sigma_mm")}
    assert len(own) >= 3
    for k, t in own.items():
        got = float(nearest_many(pm, info, np.array([t["x_oskm_picked"]]), np.array([t["y_oskm_picked"]]))[0])
        assert got == pytest.approx(t["placement_radius_3sigma_mm"], rel=0.01), (k, got, t)


def test_map_is_a_north_up_raster_on_the_dem_grid(mapped):
    """Same grid as dem.tif (north-up, mm); NaN exactly where the DEM gives no height or the arm
    cannot reach; positive radii elsewhere, above 3x the DEM pick's σ floor."""
    out, res, _ = mapped
    meta = read_json(out / "dem/dem.json")
    with rasterio.open(out / "dem/placement_3sigma.tif") as ds, rasterio.open(out / "dem/dem.tif") as dd:
        assert ds.transform == dd.transform and ds.shape == dd.shape and ds.transform.e < 0
        assert ds.crs == dd.crs
    pm = read_dem_raster(out / "dem/placement_3sigma.tif", meta)
    z = read_dem_raster(out / "dem/dem.tif", meta)
    r = pm[np.isfinite(pm)]
    assert r.size > 0.5 * np.isfinite(z).sum()
    assert np.all(r >= 3 * 0.3 - 1e-6)
    assert not np.any(np.isfinite(pm) & ~np.isfinite(z))
    assert res.metrics["cells_mapped"] == r.size


def test_vectorized_height_and_spread_equal_dem_height(dem_run):  # noqa: F811
    """The map's heights and terrain spreads are dem_height's, at 300 random points."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    g = DemGrid.from_json(meta)
    info = DemGridInfo((g.x0, g.y0), g.cell_mm, g.shape)
    z = read_dem_raster(out / "dem/dem.tif", meta)
    rng = np.random.default_rng(5)
    x = rng.uniform(g.x0 - 10, g.x0 + g.cell_mm * g.cols + 10, 300)
    y = rng.uniform(g.y0 - 10, g.y0 + g.cell_mm * g.rows + 10, 300)
    zb, sp = bilinear_many(z, info, x, y), spread_many(z, info, x, y)
    for i in range(300):
        h = dem_height(z, info, float(x[i]), float(y[i]))
        if isinstance(h, str):
            assert not np.isfinite(zb[i])
        else:
            assert zb[i] == pytest.approx(h[0], abs=1e-6) and sp[i] == pytest.approx(h[1], abs=1e-6)


def test_vectorized_reachability_equals_reachability(bench_small_session: Path):
    """reachable_many is reachability(command_for_point) at 500 points around the arm's limits."""
    from pipeline.photogrammetry.rig import Registration
    from pipeline.session.manifest import load_session

    lim = load_session(bench_small_session, check_images=False).manifest.manipulator.limits
    reg = Registration(osk_to_oskm=None, r_scale=1.003, dr_mm=-2.0)     # type: ignore[arg-type]
    rng = np.random.default_rng(3)
    P = np.stack([rng.uniform(-1500, 1500, 500), rng.uniform(-500, 1800, 500), rng.uniform(-1200, 200, 500)], 1)
    want = [reachability(command_for_point(p, reg), lim)[0] for p in P]
    assert reachable_many(P, reg, lim).tolist() == want
    assert 50 < sum(want) < 450


def test_map_cost(mapped):
    """bench_small's DEM grid (180 × 220 cells of 5 mm, as bench's) maps in seconds of CPU (measured
    1.2 s; the bench session 2.55 s), whatever the machine's load does to the wall time."""
    out, res, seconds = mapped
    assert res.metrics["map_cpu_seconds"] < 10.0, (res.metrics, seconds)


def test_the_floor_is_the_dems(mapped, bench_small_session: Path, tmp_path: Path):
    """map_placement and compute_targets take the least height σ of a pick from dem.json
    (build_dem's ``pick_sigma_floor_mm``), not from each other: a larger floor there lifts the
    map's smallest radius to 3× it; a dem.json without it is refused by both, naming the file."""
    import json

    from pipeline.common.errors import InputFileError

    out, _, _ = mapped
    work = tmp_path / "out"
    shutil.copytree(out, work)
    meta = read_json(work / "dem/dem.json")
    assert meta["pick_sigma_floor_mm"] == 0.3
    (work / "dem/dem.json").write_text(json.dumps({**meta, "pick_sigma_floor_mm": 4.0}))
    run_stage("map_placement", bench_small_session, work, PM_INPUTS, ["placement_map"])
    r = read_dem_raster(work / "dem/placement_3sigma.tif", meta)
    assert float(np.nanmin(r)) >= 3 * 4.0 - 1e-6
    del meta["pick_sigma_floor_mm"]
    (work / "dem/dem.json").write_text(json.dumps(meta))
    for stage, ins, outs in (("map_placement", PM_INPUTS, ["placement_map"]), ("compute_targets", TG_INPUTS, ["targets"])):
        with pytest.raises(InputFileError, match=r"dem/dem\.json.*pick_sigma_floor_mm"):
            run_stage(stage, bench_small_session, work, ins, outs)
