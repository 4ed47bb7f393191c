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


def _ticked_and_stamped(box: tuple[int, int, int, int], size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The same axes drawn twice: with matplotlib's ticks, and tickless with :func:`rp.axes_frame`
    stamped on it (BGR pixels)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size
    x0, y0, bw, bh = box
    out = []
    for ticks in (True, False):
        fig = Figure(figsize=(w / rp.DPI, h / rp.DPI), dpi=rp.DPI)
        ax = fig.add_axes((x0 / w, 1 - (y0 + bh) / h, bw / w, bh / h))
        ax.set_xlim(-700, 400)
        ax.set_ylim(300, 1200)
        if ticks:
            ax.set_xlabel("X_OSKM, mm", fontsize=8)
            ax.set_ylabel("Y_OSKM, mm", fontsize=8)
            ax.tick_params(labelsize=7)
        else:
            ax.set_xticks([])
            ax.set_yticks([])
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
        if not ticks:
            rp.stamp(bgr, rp.axes_frame((x0 + bw + 20, 12 + bh + 50), (x0, 12, bw, bh), (-700, 400), (300, 1200),
                                        "X_OSKM, mm", "Y_OSKM, mm"), (0, y0 - 12))
        out.append(bgr)
    return out[0], out[1]


def test_a_stamped_frame_is_the_frame_matplotlib_draws():
    """A tickless axes with its frame stamped (axes_frame: drawn once, shared by panels) looks like
    the axes drawn with its own ticks, tick labels and axis labels: the same pixels but a few
    (antialiased edges), and the ticks' dark pixels all there."""
    ticked, stamped = _ticked_and_stamped((60, 30, 280, 230), (400, 330))
    diff = np.abs(ticked.astype(int) - stamped.astype(int)).max(axis=2)
    assert (diff > 40).mean() < 0.002, (diff > 40).mean()
    dark_t, dark_s = ticked.min(axis=2) < 128, stamped.min(axis=2) < 128
    assert dark_t.sum() > 800                      # tick labels and axis labels are drawn at all
    assert (dark_t & dark_s).sum() > 0.97 * dark_t.sum()


def _largest_component(mask: np.ndarray) -> tuple[int, int, int, int, int]:
    """(x, y, w, h, area) of the largest connected region of a mask."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8))
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return tuple(int(v) for v in stats[k])     # type: ignore[return-value]


def test_dem_maps_each_panel_keeps_its_frame_title_and_colour_bar():
    """Three maps (two with a colour bar): each map fills its panel (the map's colour over its
    whole box), has tick labels left of it and below it, and a colour bar right of it when it
    asks for one (the colour map's other end there), none when not; the unknown cells grey."""
    a = np.zeros((90, 110))
    b = np.ones((90, 110))
    c = np.ones((90, 110))
    c[:, 100:] = np.nan
    panels = [("zero", a, {"cmap": "viridis", "vmin": 0.0, "vmax": 1.0, "cbar": "a, mm"}),
              ("one", b, {"cmap": "magma", "vmin": 0.0, "vmax": 1.0}),
              ("grey edge", c, {"cmap": "cividis", "vmin": 0.0, "vmax": 1.0, "cbar": "c, mm"})]
    img = _decode(rp.dem_maps(panels, (-700.0, 400.0, 300.0, 1200.0))).astype(int)
    boxes = []
    for cmap, v in (("viridis", 0.0), ("magma", 1.0), ("cividis", 1.0)):
        rgb = np.round(np.array(matplotlib.colormaps[cmap](v)[:3]) * 255).astype(int)
        boxes.append(_largest_component(np.abs(img - rgb).max(axis=2) <= 2))
    for (x, y, w, h, area), (_, _, kw) in zip(boxes, panels):
        assert w > 220 and h > 200 and area > 0.85 * w * h, (x, y, w, h, area)
        dark = img.min(axis=2) < 100
        assert dark[y:y + h, max(0, x - 45):x - 4].sum() > 150        # y tick labels and axis label
        assert dark[y + h + 4:y + h + 40, x:x + w].sum() > 150        # x tick labels and axis label
        full = boxes[0][2]                  # every panel is as wide as the first, wholly known, one
        strip = img[y + 10:y + h - 10, x + full + 12:x + full + 20]      # a colour bar: its colours top to bottom
        has_bar = bool(strip.std(axis=0).mean() > 20 and (strip.min(axis=2) < 230).mean() > 0.9)
        assert has_bar == ("cbar" in kw), (kw, has_bar)
    x, y, w, h, _ = boxes[2]
    grey = np.abs(img[y:y + h, x + w:x + w + 30] - np.array([0xE8, 0xE8, 0xE8])).max(axis=2) <= 1
    assert grey.sum() > 20 * h            # the unknown columns, right of the known part


def test_contour_lines_are_where_the_field_crosses_the_level():
    """contour_px: a cone's level line is a circle of the expected radius in the panel's pixels
    (+Y up), within a pixel; unknown cells cut it."""
    yy, xx = np.mgrid[0:100, 0:100]
    cone = np.hypot(xx - 49.5, yy - 49.5)
    lines = rp.contour_px(cone, 30.0, (200, 200))          # 2 px per cell
    pts = np.concatenate(lines)
    r = np.hypot(pts[:, 0] - 100, pts[:, 1] - 100)
    assert len(lines) == 1 and np.abs(r - 60).max() < 1.0
    cut = cone.copy()
    cut[:, :50] = np.nan
    half = np.concatenate(rp.contour_px(cut, 30.0, (200, 200)))
    assert half[:, 0].min() > 95                         # nothing drawn over the unknown half


def test_raw_json_shows_the_file_as_written(tmp_path):
    """raw_json with the artifact's file shows its text; without one (or unreadable) the data dumped."""
    from pipeline.qa.report.blocks import raw_json

    f = tmp_path / "a.json"
    f.write_text('{\n "format": "x",\n "v": 1.5\n}\n')
    assert raw_json("a.json", {"v": 2}, path=f)["blocks"][0]["text"] == '{\n "format": "x",\n "v": 1.5\n}'
    assert raw_json("a.json", lambda: {"v": 2}, path=tmp_path / "none.json")["blocks"][0]["text"] == \
        '{\n "v": 2\n}'


def test_lazma_crops_are_drawn_at_the_width_the_page_shows_them():
    """The LAZMA crops' figure is 566 px wide (half the page column, beside the offset figure), its
    match lines joining the two crops (cyan between the panels)."""
    rng = np.random.default_rng(2)
    ref = cv2.GaussianBlur(rng.integers(0, 255, (300, 400), dtype=np.uint8), (0, 0), 2)
    m = np.array([[150.0 + 5 * k, 100.0 + 4 * k, 160.0 + 5 * k, 102.0 + 4 * k] for k in range(30)])
    uri = rp.lazma_figure(ref, ref, (100, 80, 300, 220), (110, 82, 310, 222), (0, 0), (0, 0), m,
                          np.array([10.0, 2.0]))
    head, b64 = uri.split(",", 1)
    assert head == "data:image/jpeg;base64"
    img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR).astype(int)
    assert img.shape[1] == 566
    cyan = (img[:, :, 0] > 150) & (img[:, :, 1] > 150) & (img[:, :, 2] < 120)
    mid = cyan[:, 262:300]                       # the gap between the two panels
    assert mid.sum() > 30
