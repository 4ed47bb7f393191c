"""Every DEM raster is a GeoTIFF on the DEM grid (OSKM, mm), read back with rasterio (GDAL):
cell centres against ``dem.json``, the local CRS, nodata; ``ortho.png`` has a world file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import rasterio

import stages.build_manual_dem as build_manual_dem
from pipeline.common.io import grid_transform, read_float_tif, read_json, write_geotiff
from tests.stages.test_build_dem import dem_run, make_ctx  # noqa: F401  (session fixture)

FLOATS = ("dem/dem.tif", "dem/dem_sigma.tif")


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
    ds = rasterio.open(path)
    rows, cols = meta["shape"]
    x0, y0 = meta["origin_mm"]
    cell = meta["cell_mm"]
    assert (ds.height, ds.width, ds.count) == (rows, cols, 1), path
    for r, c in ((0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1), (rows // 2, cols // 3)):
        x, y = ds.xy(r, c)              # rasterio: the centre of cell (row, col)
        assert math.isclose(x, x0 + c * cell, abs_tol=1e-6) and math.isclose(y, y0 + r * cell, abs_tol=1e-6), \
            (path, r, c, x, y)
    assert ds.res == (cell, cell)
    assert ds.crs is not None and not ds.crs.is_geographic and ds.crs.units_factor[1] == pytest.approx(0.001)
    assert "OSKM" in ds.crs.to_wkt()
    assert ds.tags()["FRAME"] == "oskm"
    return ds


def test_dem_rasters_carry_the_grid(dem_run):  # noqa: F811
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    for rel in FLOATS:
        with _check_grid(out / rel, meta) as ds:
            assert ds.dtypes[0] == "float32" and ds.nodata is not None and math.isnan(ds.nodata)
            a = ds.read(1)
            # the array is as stored before: every reader of the pipeline sees the same values
            np.testing.assert_array_equal(a, read_float_tif(out / rel))
            assert np.isnan(a).any() or rel != "dem/dem.tif" or meta["stats"]["known_fraction"] == 1.0
    with _check_grid(out / "dem/dem_flags.tif", meta) as ds:
        assert ds.dtypes[0] == "uint8" and ds.nodata is None
        assert set(np.unique(ds.read(1))) <= {0, 1, 2, 3, 4, 5, 6, 7}


def test_height_at_a_cell_centre_by_coordinates(dem_run):  # noqa: F811
    """Sampling dem.tif at an OSKM X, Y through GDAL gives the cell dem.json puts there."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    z = read_float_tif(out / "dem/dem.tif")
    r, c = np.argwhere(np.isfinite(z))[len(np.argwhere(np.isfinite(z))) // 2]
    x = meta["origin_mm"][0] + c * meta["cell_mm"]
    y = meta["origin_mm"][1] + r * meta["cell_mm"]
    with rasterio.open(out / "dem/dem.tif") as ds:
        assert ds.index(x, y) == (r, c)
        assert next(ds.sample([(x, y)]))[0] == z[r, c]


def test_manual_and_diff_rasters_carry_the_grid(dem_run, manual_out):  # noqa: F811
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    for rel in ("dem/manual_dem.tif", "dem/diff.tif"):
        with _check_grid(manual_out / rel, meta) as ds:
            assert ds.nodata is not None and math.isnan(ds.nodata)
            assert np.isfinite(ds.read(1)).any(), rel


def test_ortho_world_file(dem_run):  # noqa: F811
    """dem/ortho.pgw: six numbers; GDAL places ortho.png with it on the DEM grid."""
    out, _, _ = dem_run
    meta = read_json(out / "dem/dem.json")
    vals = [float(v) for v in (out / "dem/ortho.pgw").read_text().split()]
    cell, (x0, y0) = meta["cell_mm"], meta["origin_mm"]
    assert vals == [cell, 0.0, 0.0, cell, x0, y0]
    with rasterio.open(out / "dem/ortho.png") as ds:
        assert ds.transform == grid_transform((x0, y0), cell)
        assert ds.shape == tuple(meta["shape"])


def test_write_geotiff_round_trip(tmp_path: Path):
    """A non-square grid with a fractional origin: corners and NaN survive; no sidecar file."""
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[1, 2] = np.nan
    p = tmp_path / "x.tif"
    write_geotiff(p, a, (-702.5, 301.25), 2.5)
    with rasterio.open(p) as ds:
        assert ds.xy(0, 0) == (-702.5, 301.25) and ds.xy(2, 3) == (-702.5 + 7.5, 301.25 + 5.0)
        assert ds.transform @ (0, 0) == (-703.75, 300.0) and ds.transform @ (4, 3) == (-693.75, 307.5)
        np.testing.assert_array_equal(ds.read(1), a)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["x.tif"]
