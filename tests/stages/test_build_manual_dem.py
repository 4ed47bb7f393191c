"""Stage ``build_manual_dem`` on bench_small (true geometry, the dense DEM from test_build_dem)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import stages.build_manual_dem as build_manual_dem
from pipeline.artifacts import read_dem_raster
from pipeline.common.io import read_json
from pipeline.photogrammetry.dem import DemGrid, sample_dem
from tests.stages.test_build_dem import dem_run, make_ctx  # noqa: F401  (session fixture)

OUTPUTS = {"manual_dem": "dem/manual_dem.tif", "dem_compare": "dem/compare.json"}


def _ctx(dem_out: Path, session, out: Path, params=None):
    geom = (dem_out.parent / "geometry" / "orientation.json", dem_out.parent / "geometry" / "registration.json")
    return make_ctx(session, geom, out, params or build_manual_dem.Params(), name="build_manual_dem",
                    outputs=OUTPUTS, extra_inputs={"dem": dem_out / "dem/dem.tif",
                                                   "dem_meta": dem_out / "dem/dem.json"})


@pytest.fixture(scope="session")
def manual_run(dem_run, tmp_path_factory):
    dem_out, _, session = dem_run
    out = tmp_path_factory.mktemp("manual") / "out"
    res = build_manual_dem.run(_ctx(dem_out, session, out))
    return out, res, dem_out, session


def test_manual_points_match_the_truth(manual_run, bench_small_session: Path):
    """The triangulated manual picks are within 6 mm RMS (3D) of their true points (the picks
    carry 0.3 px of click noise, several mm in depth at 1024 px)."""
    out, _, _, _ = manual_run
    cmp = read_json(out / "dem/compare.json")
    truth = json.loads((bench_small_session / "truth/truth.json").read_text())["manual"]
    pts = cmp["dense_at_points"]["points"]
    assert len(pts) >= 35
    d = np.array([np.subtract(p["xyz_oskm"], truth[i]["xyz_oskm"]) for i, p in pts.items()])
    assert float(np.sqrt(np.mean(np.sum(d ** 2, 1)))) <= 6.0


def test_compare_json_has_both_comparisons(manual_run):
    """compare.json: dense-at-points statistics (this measures the dense DEM) and dense − manual
    over common cells with a coarse map (and says it measures the interpolation)."""
    out, res, _, session = manual_run
    cmp = read_json(out / "dem/compare.json")
    assert cmp["format"] == "stereo-session/1" and cmp["session_id"] == session.id
    a, b = cmp["dense_at_points"], cmp["dense_minus_manual"]
    for s in (a, b):
        assert {"mean", "rms", "max_abs", "p50_abs", "p90_abs", "p95_abs", "p99_abs", "n"} <= set(s)
    assert "interpolation" in b["meaning"]
    assert b["cells_compared"] > 1000 and len(b["coarse_map"]["values_mm"]) > 5
    assert res.metrics["points_rms_mm"] == pytest.approx(a["rms"])


def test_dense_dem_agrees_with_manual_points(manual_run):
    """The dense DEM at the manual points agrees with them to the pick noise: RMS ≤ 5 mm,
    |mean| ≤ 2 mm, nearly every point covered."""
    out, _, _, _ = manual_run
    a = read_json(out / "dem/compare.json")["dense_at_points"]
    assert a["rms"] <= 5.0 and abs(a["mean"]) <= 2.0, a
    assert a["n"] >= 0.85 * (a["n"] + a["n_missing"])


def test_manual_dem_interpolates_the_points(manual_run):
    """The manual DEM passes through its points and is NaN outside their convex hull."""
    out, _, dem_out, _ = manual_run
    meta = read_json(dem_out / "dem/dem.json")
    m = read_dem_raster(out / "dem/manual_dem.tif", meta)
    grid = DemGrid.from_json(meta)
    assert m.shape == grid.shape
    pts = read_json(out / "dem/compare.json")["dense_at_points"]["points"]
    P = np.array([p["xyz_oskm"] for p in pts.values()])
    at = sample_dem(grid, m, P[:, 0], P[:, 1])
    ok = np.isfinite(at)
    # bilinear sampling between cell centres of a piecewise-linear surface: close, not exact
    assert ok.sum() >= 0.5 * len(P) and np.median(np.abs(at[ok] - P[ok, 2])) <= 1.0
    X, Y = grid.centers()
    far = (X < P[:, 0].min() - grid.cell_mm) | (Y > P[:, 1].max() + grid.cell_mm)
    assert np.all(~np.isfinite(m[far]))
    assert np.isfinite(m).sum() > 1000


def test_too_few_manual_picks_give_an_empty_manual_dem(dem_run, tmp_path: Path):
    """With fewer than 3 manual picks the manual DEM is all NaN and the stage says so."""
    dem_out, _, session = dem_run
    root = tmp_path / "s"
    (root / "survey").mkdir(parents=True)
    for f in ("session.yaml",):
        (root / f).write_bytes((session.root / f).read_bytes())
    for f in ("left.png", "right.png"):
        (root / "survey" / f).write_bytes((session.root / "survey" / f).read_bytes())
    lines = (session.root / "survey/picks.csv").read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if ",target," in ln] + [ln for ln in lines[1:] if ",manual," in ln][:2]
    (root / "survey/picks.csv").write_text("\n".join(keep) + "\n")
    s2 = replace(session, root=root)
    res = build_manual_dem.run(_ctx(dem_out, s2, tmp_path / "out"))
    assert np.all(~np.isfinite(read_dem_raster(tmp_path / "out/dem/manual_dem.tif", read_json(dem_out / "dem/dem.json"))))
    assert any("manual DEM is empty" in w for w in res.warnings)
    assert read_json(tmp_path / "out/dem/compare.json")["n_manual_points"] == 2
