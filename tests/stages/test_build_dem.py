"""Stage ``build_dem`` on the rendered bench_small session, run on the true orientation and
registration (written from truth/ here, so the DEM is tested apart from the orientation),
and scored by pipeline.qa.evaluate against truth/dem_truth.tif."""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

import stages.build_dem as build_dem
from pipeline.artifacts import read_dem_raster
from pipeline.common.errors import InputFileError, SessionError, StageFailure
from pipeline.common.io import read_json, write_json
from pipeline.engine.stage import StageContext, StageResult
from pipeline.photogrammetry.dem import FLAG_FILLED, FLAG_OCCLUDED, FLAG_SHADOW, DemGrid, sample_dem
from pipeline.qa.evaluate import score_dem
from pipeline.session.manifest import SurveySpec, load_session
from tests.conftest import ROOT, rendered

OUTPUTS = {"dem": "dem/dem.tif", "dem_meta": "dem/dem.json", "dem_sigma": "dem/dem_sigma.tif",
           "dem_flags": "dem/dem_flags.tif", "mesh": "dem/mesh.ply", "ortho": "dem/ortho.png",
           "ortho_world": "dem/ortho.pgw"}


def write_true_geometry(session_root: Path, folder: Path) -> tuple[Path, Path]:
    """orientation.json and registration.json (the spec's keys) from truth/truth.json."""
    t = json.loads((session_root / "truth" / "truth.json").read_text())
    folder.mkdir(parents=True, exist_ok=True)
    o, r = folder / "orientation.json", folder / "registration.json"
    write_json(o, {"cameras": t["cameras"], "left_to_right": t["left_to_right"], "bsk_to_osk": t["bsk_to_osk"],
                   "osk_to_left": t["osk_to_left"], "osk_to_right": t["osk_to_right"],
                   "baseline_mm": t["baseline_mm"], "parameters": [], "rms_px": 0.0, "n_observations": 0,
                   "n_rejected": 0}, t.get("session_id"))
    write_json(r, {"osk_to_oskm": t["osk_to_oskm"]}, t.get("session_id"))
    return o, r


def make_ctx(session, geometry: tuple[Path, Path], out: Path, params=None, name: str = "build_dem",
             outputs: dict[str, str] | None = None, extra_inputs: dict[str, Path] | None = None) -> StageContext:
    inputs = {"session:survey/left.png": session.root / "survey/left.png",
              "session:survey/right.png": session.root / "survey/right.png",
              "session:survey": session.root / "survey",
              "orientation": geometry[0], "registration": geometry[1], **(extra_inputs or {})}
    outs = {k: out / v for k, v in (outputs or OUTPUTS).items()}
    for p in outs.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    mod = build_dem if name == "build_dem" else __import__(f"stages.{name}", fromlist=["Params"])
    return StageContext(name, session, inputs, outs, params or mod.Params(), 1234, logging.getLogger("test"))


@pytest.fixture(scope="session")
def dem_run(bench_small_session: Path, tmp_path_factory) -> tuple[Path, StageResult, object]:
    """build_dem on bench_small with the true geometry: (out folder, result, session)."""
    session = load_session(bench_small_session)
    work = tmp_path_factory.mktemp("build_dem")
    geom = write_true_geometry(bench_small_session, work / "geometry")
    out = work / "out"
    res = build_dem.run(make_ctx(session, geom, out))
    return out, res, session


@pytest.fixture(scope="session")
def dem_score(dem_run, bench_small_session: Path) -> dict:
    """pipeline.evaluate's DEM score (completeness over the cells both cameras see and the sun
    lights: the truth's cameras and sun are passed)."""
    out, _, _ = dem_run
    truth = json.loads((bench_small_session / "truth" / "truth.json").read_text())
    return score_dem(out, bench_small_session / "truth", truth)


def raster(out: Path, name: str, keep_dtype: bool = False) -> np.ndarray:
    """``dem/<name>`` in memory order (row 0 the smallest Y), read as every consumer reads it."""
    return read_dem_raster(out / "dem" / name, read_json(out / "dem/dem.json"), keep_dtype=keep_dtype)


def test_writes_every_declared_output(dem_run):
    """Every output of configs/pipeline.yaml exists and is non-empty."""
    out, _, _ = dem_run
    for rel in OUTPUTS.values():
        assert (out / rel).stat().st_size > 0, rel


def test_dem_json_follows_the_spec(dem_run):
    """dem.json: origin (centre of the file's first cell, north-up), row_axis, cell, shape, frame, format, session id, flag meanings."""
    out, _, session = dem_run
    meta = read_json(out / "dem/dem.json")
    z = raster(out, "dem.tif")
    assert meta["format"] == "stereo-session/1" and meta["session_id"] == session.id
    assert meta["frame"] == "oskm" and list(z.shape) == meta["shape"]
    spec = session.manifest.survey.dem
    assert meta["cell_mm"] == spec.cell_mm
    # north-up: origin_mm is the centre of the file's first row (the largest Y) and column
    assert meta["row_axis"] == "-y"
    assert meta["origin_mm"] == pytest.approx([spec.x_mm[0] + spec.cell_mm / 2, spec.y_mm[1] - spec.cell_mm / 2])
    assert set(meta["flags"]["bits"]) == {"1", "2", "4"}


def test_dem_rmse_against_truth(dem_score):
    """RMSE of the dense DEM against the true surface on the cells with data ≤ 2 mm (measured
    1.63 mm on bench_small with the true geometry; bench at 2048²: 0.64 mm)."""
    assert dem_score["rmse_mm"] <= 2.0, dem_score


def truth_on_grid(out: Path, session_root: Path) -> tuple[np.ndarray, np.ndarray]:
    """The true heights at the DEM's cell centres (bilinear in the 2 mm truth grid) and a mask
    of the cells next to a vertical wall (the truth spans > 20 mm within one truth cell
    around the centre, so the height at the centre is not defined to better than that)."""
    g = DemGrid.from_json(read_json(out / "dem/dem.json"))
    tj = read_json(session_root / "truth/dem_truth.json")
    tg, tz = DemGrid.from_json(tj), read_dem_raster(session_root / "truth/dem_truth.tif", tj)
    X, Y = (a.ravel() for a in g.centers())
    zt = sample_dem(tg, tz, X, Y).reshape(g.shape)
    h = tg.cell_mm
    around = np.stack([sample_dem(tg, tz, X + dx, Y + dy) for dx in (-h, 0, h) for dy in (-h, 0, h)])
    wall = (np.nanmax(around, 0) - np.nanmin(around, 0) > 20.0).reshape(g.shape)
    return zt, wall


def test_dem_has_no_spikes(dem_run, dem_score, bench_small_session: Path):
    """No ridge or spike: 99th percentile |error| ≤ 6 mm; away from vertical walls (where the
    truth itself is blended) the largest |error| ≤ 25 mm."""
    assert dem_score["abs_err_mm.p99"] <= 6.0, dem_score
    out, _, _ = dem_run
    z = raster(out, "dem.tif")
    zt, wall = truth_on_grid(out, bench_small_session)
    e = np.abs(z - zt)[np.isfinite(z - zt) & ~wall]
    assert e.size > 0.8 * np.isfinite(z).sum()
    assert e.max() <= 25.0, e.max()


def test_dem_completeness(dem_score):
    """At least 97 % of the cells both cameras see and the sun lights have a height (issue #12:
    0.941 on bench_small before the outlier filter's voxel followed the pixel footprint, 0.967
    after; 0.981 with the local-plane test in disparity space that replaced the voxel filter), and
    at least 91 % of all true cells (0.940; 0.926 before)."""
    assert dem_score["completeness_definition"].startswith("cells with a height among those both cameras see")
    assert dem_score["completeness"] >= 0.97, dem_score
    assert dem_score["completeness_all_cells"] >= 0.91, dem_score


def test_sigma_matches_the_errors(dem_run, bench_small_session: Path):
    """The per-cell σ is finite where the DEM is, and its median is within a factor 2 of the
    actual RMS error (away from walls)."""
    out, _, _ = dem_run
    z = raster(out, "dem.tif")
    s = raster(out, "dem_sigma.tif")
    assert s.shape == z.shape
    assert np.all(np.isfinite(s) == np.isfinite(z))
    assert np.all(s[np.isfinite(s)] > 0)
    zt, wall = truth_on_grid(out, bench_small_session)
    e = (z - zt)[np.isfinite(z - zt) & ~wall]
    rms = float(np.sqrt(np.mean(e ** 2)))
    med = float(np.median(s[np.isfinite(s)]))
    assert rms / 2 <= med <= 2 * rms, (med, rms)


def test_sigma_is_honest_against_truth(dem_score):
    """The per-cell σ describes the actual errors: the RMS of err/σ over the scored cells is in
    [0.5, 2] and at most 2 % of them are off by more than 3σ (measured on bench_small with the
    true geometry: 0.96 and 0.1 %; the former σ, disparity noise through the secant slope of
    the centre intersection: 2.85 and 16 %)."""
    assert dem_score["normalized_n"] > 0.9 * dem_score["abs_err_mm.n"], dem_score
    assert 0.5 <= dem_score["normalized_rms"] <= 2.0, dem_score
    assert dem_score["frac_over_3sigma"] <= 0.02, dem_score


def test_flags_are_consistent(dem_run):
    """Flags are uint8 bits 1/2/4 only; occluded cells without a height are NaN, filled and
    shadow cells have one; some shadow is found (the LAZMA box casts one)."""
    out, _, _ = dem_run
    f = raster(out, "dem_flags.tif", keep_dtype=True)
    z = raster(out, "dem.tif")
    assert f.dtype == np.uint8 and f.shape == z.shape
    assert not np.any(f & ~np.uint8(FLAG_SHADOW | FLAG_OCCLUDED | FLAG_FILLED))
    assert np.all(np.isfinite(z[(f & FLAG_FILLED) > 0]))
    assert np.all(np.isfinite(z[(f & FLAG_SHADOW) > 0]))
    assert np.all(~np.isfinite(z[(f & FLAG_OCCLUDED) > 0]))
    assert ((f & FLAG_SHADOW) > 0).sum() > 100
    assert ((f & FLAG_OCCLUDED) > 0).sum() > 10


def test_shadowed_cells_are_accurate(dem_run, bench_small_session: Path):
    """Cells estimated in shadow are within 3 mm RMS of the truth."""
    out, _, _ = dem_run
    f = raster(out, "dem_flags.tif", keep_dtype=True)
    z = raster(out, "dem.tif")
    zt, wall = truth_on_grid(out, bench_small_session)
    e = (z - zt)[((f & FLAG_SHADOW) > 0) & np.isfinite(zt) & ~wall]
    assert e.size > 100
    assert float(np.sqrt(np.mean(e ** 2))) <= 3.0


def test_mesh_reads_back_with_open3d(dem_run):
    """open3d reads mesh.ply back: vertices on the DEM (heights within its range), triangles,
    vertex colours, normals pointing up."""
    out, _, _ = dem_run
    mesh = o3d.io.read_triangle_mesh(str(out / "dem/mesh.ply"))
    z = raster(out, "dem.tif")
    V = np.asarray(mesh.vertices)
    assert len(V) > 1000 and len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    assert np.nanmin(z) - 1e-3 <= V[:, 2].min() and V[:, 2].max() <= np.nanmax(z) + 1e-3
    mesh.compute_triangle_normals()
    assert np.median(np.asarray(mesh.triangle_normals)[:, 2]) > 0.5


def test_ortho_is_on_the_dem_grid(dem_run):
    """ortho.png: 8-bit gray with the DEM's shape, black where the DEM is unknown."""
    out, _, _ = dem_run
    img = cv2.imread(str(out / "dem/ortho.png"), cv2.IMREAD_UNCHANGED)[::-1]     # north-up file
    z = raster(out, "dem.tif")
    assert img.dtype == np.uint8 and img.shape == z.shape
    assert np.all(img[~np.isfinite(z)] == 0)
    assert img[np.isfinite(z)].mean() > 10


def test_default_grid_is_the_area_both_cameras_see(dem_run, tmp_path: Path):
    """Without survey.dem the grid covers the matched area (5 mm cells) and overlaps the
    manifest's working area."""
    out0, _, session = dem_run
    m = session.manifest.model_copy(update={"survey": SurveySpec(picks=session.manifest.survey.picks, dem=None)})
    s2 = replace(session, manifest=m)
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    res = build_dem.run(make_ctx(s2, geom, tmp_path / "out"))
    meta = read_json(tmp_path / "out/dem/dem.json")
    g = DemGrid.from_json(meta)
    assert meta["grid_source"] == "area both cameras see" and g.cell_mm == 5.0
    x0, x1, y0, y1 = g.bounds
    spec = session.manifest.survey.dem
    assert x0 < spec.x_mm[1] and x1 > spec.x_mm[0] and y0 < spec.y_mm[1] and y1 > spec.y_mm[0]
    assert res.metrics["known_fraction"] > 0.5


def test_image_size_mismatch_is_refused(dem_run, tmp_path: Path):
    """An orientation whose cameras do not match the survey images → InputFileError naming the image."""
    out0, _, session = dem_run
    o = read_json(out0.parent / "geometry" / "orientation.json")
    o["cameras"]["left"]["width"] = 512
    write_json(tmp_path / "orientation.json", o)
    geom = (tmp_path / "orientation.json", out0.parent / "geometry" / "registration.json")
    with pytest.raises(InputFileError) as ei:
        build_dem.run(make_ctx(session, geom, tmp_path / "out"))
    assert "survey/left.png" in ei.value.where


def test_blank_survey_is_a_stage_failure(dem_run, tmp_path: Path):
    """Blank survey images (nothing to match) → a SessionError, never an empty success."""
    out0, _, session = dem_run
    root = tmp_path / "blank"
    shutil.copytree(session.root, root, ignore=shutil.ignore_patterns("calibration", "registration", "lazma",
                                                                      "truth", "out"))
    for side in ("left", "right"):
        cv2.imwrite(str(root / "survey" / f"{side}.png"), np.full((1024, 1024), 90, np.uint8))
    s2 = replace(session, root=root)
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    with pytest.raises(SessionError) as ei:
        build_dem.run(make_ctx(s2, geom, tmp_path / "out"))
    assert isinstance(ei.value, StageFailure) and "survey/left.png" in ei.value.where


def test_no_wall_top_blunder_at_occlusion_edges(tmp_path: Path):
    """On gzu_checker_768 (gzu_checker_small at 768², the LAZMA tests' render: a GZU with 165 mm
    walls on the survey area, another texture) no scored cell is more than 30 mm off the truth
    (measured: 17.1 mm, completeness 0.985; at 1024² 14.8 mm, 0.984). The matcher carries a wall top's
    disparity into the edge of the hole that the left–right check leaves behind the wall; before
    the edges of the disparity map's large holes were dropped, cell (8, 10) had the top of a wall
    where the truth has its foot (164 mm off, σ 2 mm), and gzu_stem_small had 13 such cells."""
    root = rendered(str(ROOT / "tests" / "scenes" / "gzu_checker_768.yaml"), truth_only=True)
    geom = write_true_geometry(root, tmp_path / "geometry")
    build_dem.run(make_ctx(load_session(root, check_images=False), geom, tmp_path / "out"))
    score = score_dem(tmp_path / "out", root / "truth", read_json(root / "truth" / "truth.json"))
    assert score["abs_err_mm.max"] <= 30.0, score
    assert score["completeness"] >= 0.97, score


def _with_grid(session, x_mm, y_mm, cell_mm=5.0):
    from pipeline.session.manifest import DemGrid as GridSpec
    m = session.manifest
    grid = GridSpec(x_mm=list(x_mm), y_mm=list(y_mm), cell_mm=cell_mm)
    return replace(session, manifest=m.model_copy(update={"survey": m.survey.model_copy(update={"dem": grid})}))


def test_grid_away_from_the_survey_names_the_grid(dem_run, tmp_path: Path):
    """survey.dem where the cameras do not look: the refusal names session.yaml: survey.dem and
    says where the survey pair's points are (it used to blame survey/left.png)."""
    out0, _, session = dem_run
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    with pytest.raises(StageFailure) as ei:
        build_dem.run(make_ctx(_with_grid(session, (50000.0, 51000.0), (50000.0, 51000.0)), geom, tmp_path / "out"))
    assert ei.value.where == "session.yaml: survey.dem"
    assert "X [50000, 51000] Y [50000, 51000] mm" in ei.value.what and "points lie in X [" in ei.value.what


@pytest.mark.parametrize("side", [1, 3])
def test_grid_the_spike_filter_would_remove_whole(dem_run, tmp_path: Path, side):
    """A grid of at most spike_max_cells cells (3x3 of 5 mm on bench_small ended with no cell;
    1x1 crashed in np.gradient) is refused before matching, naming survey.dem."""
    out0, _, session = dem_run
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    s2 = _with_grid(session, (-200.0, -200.0 + 5 * side), (800.0, 800.0 + 5 * side))
    with pytest.raises(StageFailure) as ei:
        build_dem.run(make_ctx(s2, geom, tmp_path / "out"))
    assert ei.value.where == "session.yaml: survey.dem" and f"{side}x{side} cells" in ei.value.what


def test_small_grid_is_built(dem_run, tmp_path: Path):
    """The smallest square grid the default spike filter keeps, 4x4 cells of 5 mm, is built whole."""
    out0, _, session = dem_run
    geom = (out0.parent / "geometry" / "orientation.json", out0.parent / "geometry" / "registration.json")
    res = build_dem.run(make_ctx(_with_grid(session, (-200.0, -180.0), (800.0, 820.0)), geom, tmp_path / "out"))
    assert read_json(tmp_path / "out/dem/dem.json")["shape"] == [4, 4]
    assert res.metrics["known_fraction"] > 0.9


def test_stage_module_imports_the_geotiff_writer():
    """Importing the stage imports rasterio (write_geotiff's, imported lazily there): the engine
    imports a stage's module ahead, while detect_marks waits, so the import (0.11 s CPU) is not
    paid beside align_lazma. Checked in a fresh interpreter (this one has imported it already)."""
    import subprocess
    import sys
    code = ("import sys; import stages.build_dem; "
            "missing = [m for m in ('rasterio', 'rasterio.io', 'rasterio.crs') if m not in sys.modules]; "
            "sys.exit(1 if missing else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
