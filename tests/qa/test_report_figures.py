"""The report's matplotlib figures (pipeline.qa.report.plots): rasters reduced to their display
size before imshow, maps in matplotlib's colours, SVG figures the same bytes for the same data."""

from __future__ import annotations

import base64

import cv2
import matplotlib
import numpy as np

from pipeline.qa.report import plots as rp


def _decode(uri: str) -> np.ndarray:
    head, b64 = uri.split(",", 1)
    assert head == "data:image/png;base64", head
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]   # RGB


def test_display_size_reduces_to_the_axes_pixels_and_never_enlarges():
    fig = rp._fig(6.0, 4.0, left=1.0, right=1.0, bottom=1.0, top=1.0)     # a 4 × 2 in axes: 384 × 192 px
    ax = fig.add_subplot()
    big = np.zeros((3000, 4000, 3), np.uint8)
    small = rp.display_size(big, ax)
    assert small.shape[:2] == (192, 256)          # the height limits it, the aspect is kept
    tall = rp.display_size(np.zeros((4000, 1000), np.float32), ax, nearest=True)
    assert tall.shape == (192, 48)
    tiny = np.zeros((50, 60), np.uint8)
    assert rp.display_size(tiny, ax) is tiny


def test_dem_map_shows_matplotlibs_colours_and_grey_unknown_cells():
    """A grid larger than its panel (reduced before imshow): its three regions are drawn in
    viridis' colours at 0 and 1 and the unknown cells' grey, each over most of its area."""
    a = np.zeros((600, 900))
    a[:, 300:600] = 1.0
    a[:, 600:] = np.nan
    uri = rp.dem_maps([("t", a, {"cmap": "viridis", "vmin": 0.0, "vmax": 1.0})], (0.0, 900.0, 0.0, 600.0))
    img = _decode(uri).astype(int)
    lo, hi = (np.round(np.array(matplotlib.colormaps["viridis"](v)[:3]) * 255).astype(int) for v in (0.0, 1.0))
    grey = np.array([0xE8, 0xE8, 0xE8])
    counts = [int((np.abs(img - c).max(axis=2) <= 1).sum()) for c in (lo, hi, grey)]
    assert min(counts) > 0.6 * max(counts), counts       # three regions of the same area
    assert min(counts) > 10_000, counts


def test_listed_map_and_colour_bar_ticks():
    """A category map (``colors``): each level in its own listed colour."""
    cat = np.repeat(np.arange(3.0), 100)[None, :].repeat(60, axis=0)
    colors = ["#f2f2f2", "#404040", "#d95f02"]
    img = _decode(rp.dem_maps([("flags", cat, {"colors": colors, "vmin": -0.5, "vmax": 2.5, "cbar": "",
                                               "ticks": ["none", "a", "b"]})], (0.0, 300.0, 0.0, 60.0))).astype(int)
    for c in colors:
        rgb = np.array([int(c[i:i + 2], 16) for i in (1, 3, 5)])
        assert (np.abs(img - rgb).max(axis=2) == 0).sum() > 2000, c


def test_svg_figures_are_the_same_bytes_for_the_same_data():
    """matplotlib's SVG for the line figures: text as text, ids from a fixed salt, no date, so
    the page does not change from one drawing to the next (the threads test compares pages)."""
    args = ({"cam0": np.linspace(-3, 3, 200), "cam1": np.linspace(-2, 2, 150)},)
    one, two = rp.normalized_histogram(*args), rp.normalized_histogram(*args)
    assert one.startswith("data:image/svg+xml;base64,")
    assert one == two
    svg = base64.b64decode(one.split(",", 1)[1]).decode("utf-8")
    assert "<text" in svg and "N(0, 1)" in svg and "<dc:date>" not in svg


def test_a_thumbnail_s_jpeg_is_decoded_at_the_least_size_that_holds_it(tmp_path):
    """decode_image(p, min_side): a JPEG decoded at 1/8, 1/4 or 1/2 when its larger side still
    holds min_side (libjpeg's scaled decoding), whole otherwise; a PNG always whole; and the
    thumbnail looks like the one from the whole image."""
    import cv2
    import numpy as np

    from pipeline.qa.report.inputs import decode_image
    from pipeline.qa.report.plots import fit_width

    rng = np.random.default_rng(5)
    big = cv2.GaussianBlur(rng.integers(0, 255, (1024, 768, 3), dtype=np.uint8), (0, 0), 3)
    for name, img in (("big.jpg", big), ("big.png", big), ("small.jpg", big[:300, :250])):
        cv2.imwrite(str(tmp_path / name), img)
    assert decode_image(tmp_path / "big.jpg", 240)[0].shape == (256, 192, 3)       # 1024 // 4 ≥ 240
    assert decode_image(tmp_path / "big.jpg", 100)[0].shape == (128, 96, 3)        # 1/8
    assert decode_image(tmp_path / "big.jpg")[0].shape == (1024, 768, 3)
    assert decode_image(tmp_path / "big.png", 240)[0].shape == (1024, 768, 3)
    assert decode_image(tmp_path / "small.jpg", 240)[0].shape == (300, 250, 3)     # 300 // 2 < 240
    a = fit_width(decode_image(tmp_path / "big.jpg", 240)[0], 240).astype(float)
    b = fit_width(decode_image(tmp_path / "big.jpg")[0], 240).astype(float)
    assert a.shape == b.shape and np.abs(a - b).mean() < 3.0
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    assert decode_image(tmp_path / "bad.jpg", 240) == (None, "bad.jpg: cannot decode image")
