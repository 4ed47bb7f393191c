"""Every DEM raster is a north-up GeoTIFF on the DEM grid (OSKM, mm), checked with rasterio and,
when Debian's ``gdal-bin`` is installed, GDAL's own ``gdalinfo``: corner coordinates against
``dem.json``, a negative y pixel size, the CRS unit (millimetre), nodata, heights at known cells;
``ortho.png`` is north-up with its world file. Every consumer reads a north-up DEM and a
version-1 (rows along +Y) DEM the same way (:func:`pipeline.artifacts.read_dem_raster`)."""

from __future__ import annotations

import base64
import json
import math
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import rasterio
import tifffile
from rasterio.transform import Affine

import stages.build_manual_dem as build_manual_dem
import stages.compute_targets as compute_targets
from bench.dem_completeness import _truth_at_cells
from pipeline.artifacts import read_dem_raster
from pipeline.common.errors import InputFileError
from pipeline.common.io import (
    OSKM_WKT,
    grid_transform,
    read_grid_tif,
    read_json,
    write_geotiff,
    write_grid_png,
    write_json,
    write_world_file,
)
from pipeline.photogrammetry.dem import DemGrid, sample_dem
from pipeline.photogrammetry.targets import dem_height
from pipeline.qa.evaluate import score_dem
from pipeline.qa.report.inputs import Sources
from tests.stages.test_build_dem import dem_run, make_ctx  # noqa: F401  (session fixture)

FLOATS = ("dem/dem.tif", "dem/dem_sigma.tif")
GDALINFO = shutil.which("gdalinfo")
MM_UNIT = 'UNIT["millimetre",0.001'


@pytest.fixture(scope="module")
def manual_out(dem_run, tmp_path_factory) -> Path:  # noqa: F811
    """build_manual_dem with its dem_diff output too."""
    dem_out, _, session = dem_run
    out = tmp_path_factory.mktemp("geotiff_manual") / "out"
    geom = (dem_out.parent / "geometry" / "orientation.json", dem_out.parent / "geometry" / "registration.json")
    build_manual_dem.run(make_ctx(session, geom, out, build_manual_dem.Params(), name="build_manual_dem",
                                  outputs={"manual_dem": "dem/manual_dem.tif", "dem_compare": "dem/compare.json",
                                           "dem_diff": "dem/diff.tif"},
                                  extra_inputs={"dem": dem_out / "dem/dem.tif", "dem_meta": dem_out / "dem/dem.json"}))
    return out


def _check_grid(path: Path, meta: dict) -> rasterio.DatasetReader:
    """rasterio sees the north-up grid dem.json describes: cell centres, negative y size, CRS in mm."""
    ds = rasterio.open(path)
    rows, cols = meta["shape"]
    x0, ytop = meta["origin_mm"]          # the centre of the file's first row and column
    cell = meta["cell_mm"]
    assert meta["row_axis"] == "-y"
    assert (ds.height, ds.width, ds.count) == (rows, cols, 1), path
    for r, c in ((0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1), (rows // 2, cols // 3)):
        x, y = ds.xy(r, c)              # rasterio: the centre of cell (row, col) of the file
        assert math.isclose(x, x0 + c * cell, abs_tol=1e-6) and math.isclose(y, ytop - r * cell, abs_tol=1e-6), \
            (path, r, c, x, y)
    assert ds.transform.a == cell and ds.transform.e == -cell, ds.transform    # north-up
    assert ds.res == (cell, cell)
    assert ds.crs is not None and not ds.crs.is_geographic and ds.crs.units_factor[1] == pytest.approx(0.001)
    assert "OSKM" in ds.crs.to_wkt() and MM_UNIT in ds.crs.to_wkt(), ds.crs.to_wkt()
    assert ds.tags()["FRAME"] == "oskm"
    return ds


def _gdalinfo(path: Path) -> dict:
    out = subprocess.run([GDALINFO, "-json", str(path)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_dem_rasters_carry_the_grid(dem_run):  # noqa: F811
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    for rel in FLOATS:
        with _check_grid(out / rel, meta) as ds:
            assert ds.dtypes[0] == "float32" and ds.nodata is not None and math.isnan(ds.nodata)
            a = ds.read(1)
            # the same cells and values as the memory array, only the row order differs
            np.testing.assert_array_equal(a[::-1], read_dem_raster(out / rel, meta))
            assert np.isnan(a).any() or rel != "dem/dem.tif" or meta["stats"]["known_fraction"] == 1.0
    with _check_grid(out / "dem/dem_flags.tif", meta) as ds:
        assert ds.dtypes[0] == "uint8" and ds.nodata is None
        assert set(np.unique(ds.read(1))) <= {0, 1, 2, 3, 4, 5, 6, 7}


def test_heights_at_20_known_cells_by_coordinates(dem_run):  # noqa: F811
    """rasterio's sample at the OSKM X, Y of 20 random known cells with known neighbours (the memory grid's centres)
    equals the DEM's value there, and so does the pipeline's own bilinear sampling."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    g = DemGrid.from_json(meta)
    z = read_dem_raster(out / "dem/dem.tif", meta)
    # cells whose 3×3 neighbourhood is known: the bilinear sampling at a centre reads its neighbours
    # too (a centre at x0 + c·cell lands a rounding error off the cell), NaN beside an unknown one
    fin = np.pad(np.isfinite(z), 1)
    inner = np.ones(z.shape, bool)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            inner &= fin[dr:dr + z.shape[0], dc:dc + z.shape[1]]
    known = np.argwhere(inner)
    pick = known[np.random.default_rng(23).choice(len(known), 20, replace=False)]
    xy = [(g.x0 + c * g.cell_mm, g.y0 + r * g.cell_mm) for r, c in pick]
    with rasterio.open(out / "dem/dem.tif") as ds:
        got = np.array([v[0] for v in ds.sample(xy)])
        rc = [ds.index(x, y) for x, y in xy]
    want = np.array([z[r, c] for r, c in pick])
    np.testing.assert_array_equal(got, want)
    assert [(g.rows - 1 - r, c) for r, c in pick] == [tuple(map(int, v)) for v in rc]   # file row = rows-1-r
    np.testing.assert_allclose(sample_dem(g, z, np.array([p[0] for p in xy]), np.array([p[1] for p in xy])),
                               want, rtol=0, atol=1e-4)


@pytest.mark.skipif(GDALINFO is None, reason="gdalinfo (Debian gdal-bin) is not installed")
def test_gdalinfo_sees_north_up_in_millimetres(dem_run):  # noqa: F811
    """GDAL's own gdalinfo: negative y pixel size, unit millimetre, corners = the grid's extent."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    rows, cols = meta["shape"]
    cell = meta["cell_mm"]
    x_min, y_max = meta["origin_mm"][0] - cell / 2, meta["origin_mm"][1] + cell / 2
    x_max, y_min = x_min + cols * cell, y_max - rows * cell
    for rel in ("dem/dem.tif", "dem/dem_sigma.tif", "dem/dem_flags.tif"):
        info = _gdalinfo(out / rel)
        gt = info["geoTransform"]
        assert gt[1] == cell and gt[5] == -cell, (rel, gt)
        assert 'LENGTHUNIT["millimetre",0.001' in info["coordinateSystem"]["wkt"], info["coordinateSystem"]
        cc = info["cornerCoordinates"]
        assert cc["upperLeft"] == pytest.approx([x_min, y_max]) and cc["lowerRight"] == pytest.approx([x_max, y_min])
    ortho = _gdalinfo(out / "dem/ortho.png")          # placed by its world file ortho.pgw
    assert ortho["geoTransform"] == pytest.approx([x_min, cell, 0.0, y_max, 0.0, -cell])


def test_manual_and_diff_rasters_carry_the_grid(dem_run, manual_out):  # noqa: F811
    """build_manual_dem read the north-up dem.tif right: diff.tif = dense − manual cell by cell."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    for rel in ("dem/manual_dem.tif", "dem/diff.tif"):
        with _check_grid(manual_out / rel, meta) as ds:
            assert ds.nodata is not None and math.isnan(ds.nodata)
            assert np.isfinite(ds.read(1)).any(), rel
    dense = read_dem_raster(out / "dem/dem.tif", meta)
    manual = read_dem_raster(manual_out / "dem/manual_dem.tif", meta)
    diff = read_dem_raster(manual_out / "dem/diff.tif", meta)
    both = np.isfinite(diff)
    np.testing.assert_allclose(diff[both], (dense - manual)[both], atol=1e-3)


def test_ortho_world_file(dem_run):  # noqa: F811
    """dem/ortho.pgw: six numbers, the y size negative; GDAL places the north-up ortho.png on the grid."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    vals = [float(v) for v in (out / "dem/ortho.pgw").read_text().split()]
    cell, (x0, ytop) = meta["cell_mm"], meta["origin_mm"]
    assert vals == [cell, 0.0, 0.0, -cell, x0, ytop]
    g = DemGrid.from_json(meta)
    with rasterio.open(out / "dem/ortho.png") as ds:
        assert ds.transform == grid_transform((g.x0, g.y0), cell, g.rows)
        assert ds.shape == tuple(meta["shape"])


def test_write_geotiff_round_trip(tmp_path: Path):
    """A non-square grid with a fractional origin: north-up corners, NaN, the memory array back; no sidecar."""
    a = np.arange(12, dtype=np.float32).reshape(3, 4)       # memory order: row 0 the smallest Y
    a[1, 2] = np.nan
    p = tmp_path / "x.tif"
    write_geotiff(p, a, (-702.5, 301.25), 2.5)
    with rasterio.open(p) as ds:
        assert ds.xy(0, 0) == (-702.5, 301.25 + 5.0) and ds.xy(2, 3) == (-702.5 + 7.5, 301.25)
        assert ds.transform @ (0, 0) == (-703.75, 307.5) and ds.transform @ (4, 3) == (-693.75, 300.0)
        np.testing.assert_array_equal(ds.read(1), a[::-1])
        assert next(ds.sample([(-702.5, 301.25)]))[0] == a[0, 0]
    np.testing.assert_array_equal(read_grid_tif(p, "-y"), a)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["x.tif"]


# --------------------------------------------------------------------------- every consumer, both orders

ROWS, COLS, CELL = 30, 40, 5.0
X0, Y0 = -100.0 + CELL / 2, 600.0 + CELL / 2      # memory origin: the smallest-Y cell's centre


def _surface(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """A plane tilted along both axes: a flipped or shifted row order changes every height."""
    return (-50.0 + 0.20 * X + 0.35 * (Y - 600.0)).astype(np.float32)


def _write_dem(out: Path, order: str) -> np.ndarray:
    """dem/ (dem.tif, dem_sigma.tif, ortho.png) of a known surface in the given file order:
    ``"-y"`` with today's writers, ``"+y"`` as version 1 wrote it (rows along +Y, no row_axis)."""
    g = DemGrid(X0, Y0, CELL, ROWS, COLS)
    XX, YY = g.centers()
    z = _surface(XX, YY)
    z[0, :3] = np.nan                               # unknown cells at the smallest Y
    sig = np.full(z.shape, 0.5, np.float32) + 0.01 * np.arange(ROWS, dtype=np.float32)[:, None]
    ortho = (np.arange(ROWS)[:, None] * 8 % 256 + np.zeros(COLS, int)).astype(np.uint8)
    d = out / "dem"
    d.mkdir(parents=True, exist_ok=True)
    if order == "-y":
        write_geotiff(d / "dem.tif", z, (g.x0, g.y0), CELL)
        write_geotiff(d / "dem_sigma.tif", sig, (g.x0, g.y0), CELL)
        write_grid_png(d / "ortho.png", ortho)
        write_world_file(d / "ortho.pgw", (g.x0, g.y0), CELL, ROWS)
        meta = g.to_json()
    else:
        prof = {"driver": "GTiff", "width": COLS, "height": ROWS, "count": 1, "dtype": "float32",
                "crs": rasterio.crs.CRS.from_wkt(OSKM_WKT), "nodata": float("nan"),
                "transform": Affine(CELL, 0.0, X0 - CELL / 2, 0.0, CELL, Y0 - CELL / 2)}
        for name, a in (("dem.tif", z), ("dem_sigma.tif", sig)):
            with rasterio.open(d / name, "w", **prof) as ds:
                ds.write(a, 1)
        cv2.imwrite(str(d / "ortho.png"), ortho)
        meta = {"origin_mm": [X0, Y0], "cell_mm": CELL, "shape": [ROWS, COLS], "frame": "oskm"}
    meta["pick_sigma_floor_mm"] = 0.3        # (build_dem's, read by compute_targets and map_placement)
    write_json(d / "dem.json", meta, "geotiff-test")
    return z


def _write_truth(root: Path) -> None:
    """The simulator's way: a plain float32 TIFF, rows along +Y, dem_truth.json without row_axis,
    on a finer grid that covers the DEM."""
    t = DemGrid(-110.0, 590.0, 2.0, 100, 120)
    XX, YY = t.centers()
    (root / "truth").mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(root / "truth" / "dem_truth.tif", _surface(XX, YY))
    write_json(root / "truth" / "dem_truth.json",
               {"origin_mm": [t.x0, t.y0], "cell_mm": t.cell_mm, "shape": [t.rows, t.cols]}, None)


@pytest.mark.parametrize("order", ["-y", "+y"])
def test_every_consumer_reads_either_order(tmp_path: Path, order: str):
    """A north-up DEM (today's files) and a version-1 DEM (rows along +Y, no row_axis) read the
    same through every consumer: the reader, compute_targets, the report (rasters and the
    orthoimage), evaluation against the simulator's truth (itself rows along +Y), the bench."""
    out = tmp_path / "out"
    z = _write_dem(out, order)
    _write_truth(tmp_path)
    meta = read_json(out / "dem" / "dem.json")
    assert meta.get("row_axis", "+y") == order
    # the reader
    np.testing.assert_array_equal(read_dem_raster(out / "dem/dem.tif", meta), z)
    # compute_targets: the height of a DEM pick at an OSKM point
    ctx = SimpleNamespace(inputs={"dem": out / "dem/dem.tif", "dem_meta": out / "dem/dem.json",
                                  "dem_sigma": out / "dem/dem_sigma.tif"})
    dem, info, sig, floor = compute_targets._read_dem(ctx)
    assert floor == 0.3
    for x, y in ((-60.0, 610.0), (50.0, 700.0), (80.0, 735.0)):
        h = dem_height(dem, info, x, y)
        assert not isinstance(h, str) and h[0] == pytest.approx(float(_surface(np.array(x), np.array(y))), abs=1e-3)
    assert sig is not None and sig[5, 0] == pytest.approx(0.55)
    # the report's sources (and the explorer, which reads through them)
    src = Sources({"dem": out / "dem/dem.tif", "dem_meta": out / "dem/dem.json", "ortho": out / "dem/ortho.png",
                   "dem_sigma": out / "dem/dem_sigma.tif"})
    np.testing.assert_array_equal(src.tif("dem"), z)
    img = src.grid_image("ortho")
    assert img is not None and img[:, 0].tolist() == [r * 8 % 256 for r in range(ROWS)]
    assert src.problems == []
    # the explorer: its grid and heights are the memory order the page's script indexes
    from pipeline.qa.report.explorer import explorer_data
    lim = SimpleNamespace(az_deg=(-180.0, 180.0), r_mm=(0.0, 2000.0), h_mm=(-2000.0, 0.0))
    ctx = SimpleNamespace(src=src, opts=SimpleNamespace(jpeg_quality=80),
                          manifest=SimpleNamespace(manipulator=SimpleNamespace(limits=lim),
                                                   requirements=SimpleNamespace(target_error_mm=15.0)))
    tg = SimpleNamespace(kinematic_compensation=None, placement_grid=None, requirement_mm=15.0, targets={})
    ex = explorer_data(ctx, tg)
    assert ex is not None and ex["data"]["grid"]["x0"] == X0 and ex["data"]["grid"]["y0"] == Y0
    zz = np.frombuffer(base64.b64decode(ex["data"]["z"]), "<f4").reshape(ROWS, COLS)
    np.testing.assert_array_equal(zz, z)
    # evaluation: the DEM against the true surface (the same plane) is exact wherever both exist
    sc = score_dem(out, tmp_path / "truth")
    assert sc["rmse_mm"] is not None and sc["rmse_mm"] < 1e-3 and sc["cells_scored"] == ROWS * COLS, sc
    # the bench: the true heights at the DEM cells
    g = DemGrid.from_json(meta)
    np.testing.assert_allclose(_truth_at_cells(out, tmp_path / "truth"), _surface(*g.centers()), atol=1e-3)


def test_a_raster_and_a_grid_of_different_orders_are_refused(tmp_path: Path):
    """A north-up dem.tif beside a dem.json that says rows along +Y: one clear error naming the file."""
    out = tmp_path / "out"
    _write_dem(out, "-y")
    meta = read_json(out / "dem" / "dem.json")
    meta.pop("row_axis")
    with pytest.raises(InputFileError, match="dem.tif: its georeferencing has rows along -Y"):
        read_dem_raster(out / "dem/dem.tif", meta, "dem/dem.tif")
    with pytest.raises(InputFileError, match="row_axis"):
        read_dem_raster(out / "dem/dem.tif", {**meta, "row_axis": "down"}, "dem/dem.tif")
