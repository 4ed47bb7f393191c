"""The report's SVG figures (pipeline.qa.report.svg, plots): colour tables equal to matplotlib's,
round ticks, each figure's size and its rasters at display size, the DEM maps' raster and
requirement line."""

from __future__ import annotations

import base64
import io
import xml.etree.ElementTree as ET
from urllib.parse import unquote

import numpy as np
import pytest
from PIL import Image

from pipeline.qa.report import plots as rp
from pipeline.qa.report import svg
from pipeline.qa.report.colormaps import NAMES, lut

NS = "{http://www.w3.org/2000/svg}"


def _svg(uri: str) -> ET.Element:
    head, body = uri.split(",", 1)
    assert head == "data:image/svg+xml;charset=utf-8"
    assert not set(body) & set(" \"'<>#&")       # nothing an HTML attribute or a URL cannot hold
    return ET.fromstring(unquote(body).encode("utf-8"))


def _rasters(root: ET.Element) -> list[tuple[Image.Image, float]]:
    """Each embedded raster, decoded, with the width (px) it is shown at."""
    out = []
    for el in root.iter(f"{NS}image"):
        head, b64 = el.get("href").split(",", 1)
        assert head in ("data:image/png;base64", "data:image/jpeg;base64")
        im = Image.open(io.BytesIO(base64.b64decode(b64)))
        im.load()
        out.append((im, float(el.get("width"))))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_colour_tables_are_matplotlibs(name):
    """The 256-level tables equal matplotlib's maps to the rounding of 8 bits."""
    import matplotlib

    ref = np.asarray(matplotlib.colormaps[name](np.linspace(0, 1, 256)))[:, :3] * 255
    assert np.abs(lut(name).astype(float) - ref).max() <= 0.5 + 1e-9


def test_colorize_normalizes_as_matplotlib():
    """colorize: (v − vmin)/(vmax − vmin) clipped, 256 levels; NaN in the bad colour; a listed map
    one colour per level."""
    import matplotlib

    a = np.array([[-1.0, 0.0, 0.3], [0.7, 1.0, np.nan]])
    got = svg.colorize(a, "viridis", 0.0, 1.0)
    cm = matplotlib.colormaps["viridis"]
    ref = (np.asarray(cm(np.clip(np.nan_to_num(a), 0, 1)))[..., :3] * 255 + 0.5).astype(np.uint8)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1, :2], ref[1, :2])
    assert tuple(got[1, 2]) == (232, 232, 232)
    cat = svg.colorize(np.array([[0.0, 1.0, 2.0]]), "", -0.5, 2.5, colors=["#000000", "#ff0000", "#00ff00"])
    assert [tuple(c) for c in cat[0]] == [(0, 0, 0), (255, 0, 0), (0, 255, 0)]


@pytest.mark.parametrize("lo,hi,n,want", [(0, 1000, 5, [0, 200, 400, 600, 800, 1000]),
                                          (-6.6, 6.6, 3, [-5, 0, 5]), (300, 1200, 5, [400, 600, 800, 1000, 1200]),
                                          (0.0, 0.44, 5, [0, 0.1, 0.2, 0.3, 0.4])])
def test_nice_ticks(lo, hi, n, want):
    t, dec = svg.nice_ticks(lo, hi, n)
    assert np.allclose(t, want)
    assert [svg.tick_label(v, dec) for v in t[:1]] == [svg.minus(f"{want[0]:.{dec}f}")]


def test_figure_sizes_and_their_rasters():
    """Each figure helper gives an SVG of its designed size (the page column: 864 px for the
    full-width ones), whose rasters are at most twice the width they are shown at."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 1000, (600, 2))
    vf = _svg(rp.vector_field({"left": (xy, rng.normal(0, 0.1, (600, 2))),
                               "right": (xy, rng.normal(0, 0.1, (600, 2)))}, (1000, 800), fig_w=6.0))
    assert float(vf.get("width")) == 576.0
    assert len(vf.findall(f".//{NS}polygon")) > 200          # one head per (binned) vector
    nh = _svg(rp.normalized_histogram({"left": rng.normal(0, 1, 500)}))
    assert (float(nh.get("width")), float(nh.get("height"))) == (403.2, 322.56)
    pr = _svg(rp.pose_residuals({"p1": np.array([0.1, -0.2, 0.3]), "p2": np.array([1.0, 0.5, -0.4])},
                                {"p1": True, "p2": False}))
    assert float(pr.get("width")) == 441.6 and pr.find(f".//{NS}pattern") is not None   # p2 hatched
    dem = rng.normal(0, 5, (300, 1200)).cumsum(axis=1)
    ext = (-400.0, 400.0, 300.0, 900.0)
    dm = _svg(rp.dem_maps([("hillshade", rp.hillshade(dem, 2.0), {"cmap": "gray", "vmin": 0, "vmax": 1}),
                           ("σ", np.abs(dem), {"cmap": "magma", "cbar": "σ_Z, mm"})], ext))
    assert float(dm.get("width")) == 864.0
    rasters = _rasters(dm)
    maps = [(im, w) for im, w in rasters if im.size[0] > 20]      # the colour bar's table is 1 px wide
    assert len(maps) == 2
    for im, w in maps:
        assert im.size[0] <= 2 * w + 1 and im.size[0] < 1200     # the 1200-column grid at twice ~260 px
        assert abs(im.size[1] / im.size[0] - 300 / 1200) < 0.02
    crop = rng.integers(0, 255, (700, 900), dtype=np.uint8)
    lz = _svg(rp.lazma_figure(crop, crop, (100, 100, 600, 500), (110, 100, 610, 500), (0, 0), (0, 0),
                              np.array([[200.0, 200, 210, 200]] * 50), np.array([10.0, 0.0]), 80,
                              ["top face"] * 50))
    assert float(lz.get("width")) == 864.0
    photos = _rasters(lz)
    assert len(photos) == 2 and all(im.format == "JPEG" and im.size[0] <= 2 * w + 1 for im, w in photos)
    off = _svg(rp.offset_figure(np.array([-7.5, 0.6]), 0.05, 4.0))
    assert float(off.get("width")) == 384.0
    text = ET.tostring(off, encoding="unicode")
    assert "requirement 4 mm" in text and "predicted 3σ = 0.15 mm" in text and "(-7.50, 0.60) mm" in text


def test_dem_map_requirement_line_and_nan():
    """map_raster: +Y up (row 0 at the bottom), NaN cells grey, the contour level drawn red on
    the cells at the level next to a cell above it, nowhere else."""
    a = np.tile(np.linspace(0.0, 10.0, 50), (40, 1))         # rises with X
    a[:5] = np.nan                                            # the 5 smallest-Y rows unknown
    rgb, info = rp.map_raster(a, {"cmap": "viridis", "vmin": 0.0, "vmax": 10.0, "contour": (5.0, "5 mm")}, 1000)
    assert rgb.shape == (40, 50, 3)
    assert (rgb[-5:] == 232).all()                            # the NaN rows at the bottom
    red = (rgb[..., 0] == 255) & (rgb[..., 1] == 0) & (rgb[..., 2] == 0)
    cols = np.nonzero(red.any(axis=0))[0]
    assert red[:-5].any(axis=1).all() and not red[-5:].any()
    assert set(cols) <= {24, 25, 26}                          # 5.0 is crossed between columns 24 and 25
    assert info["label_at"] is not None


def test_uri_escape_is_quote():
    """uri_escape gives urllib's quote with the same safe characters, non-ASCII text included."""
    from urllib.parse import quote

    text = ('<svg a="b"><text>σ_Z, mm − 3σ ×10 Δ 100 % #1 & \'q\'</text>'
            '<image href="data:image/png;base64,iVBORw0KGgo+/=="/></svg>\n')
    assert svg.uri_escape(text) == quote(text, safe=svg.URI_SAFE)
