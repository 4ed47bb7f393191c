"""Figures of the QA report, as inline data URIs (matplotlib's object API on its Agg canvas, no pyplot).

Every function takes plain arrays (units and frames in the docstring) and returns a
``data:image/...;base64,...`` string that an ``<img src>`` can hold, so the report is one
self-contained file. Plots are PNG (sharp lines), figures holding a photograph (an image with
overlays) JPEG, both at display size (96 px per inch) and encoded by OpenCV from the canvas's
pixels (PNG at compression level 1; the encoding releases the GIL). Rasters (DEM maps, LAZMA
crops) are reduced to their display size before ``imshow``. Axes carry labels with units; maps
carry a colour bar. The figures have fixed layouts (no ``bbox_inches="tight"``, no layout
engine: each would draw a figure twice).
"""

from __future__ import annotations

import base64
import io
import threading
from collections.abc import Sequence
from typing import Any

import cv2
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.backends.backend_svg import FigureCanvasSVG
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Rectangle, Wedge

from pipeline.common.images import full_scale

FIG_WIDTH_IN = 9.0   # 9 in at 96 dpi ≈ 860 px: fits the page column
DPI = 96
PNG_LEVEL = 1
"""zlib level of the figures' PNG: level 1 encodes a figure in a few ms (matplotlib's default, 6, took
as long as drawing some of them) for a page under 15 MB (BENCHMARKS.md, issue 22)."""


# --------------------------------------------------------------------------- encoding


def data_uri(payload: bytes, mime: str) -> str:
    """``data:<mime>;base64,<payload>``."""
    return f"data:{mime};base64,{base64.b64encode(payload).decode('ascii')}"


def fit_width(img: np.ndarray, max_px: int) -> np.ndarray:
    """Downscale (area interpolation) so that the larger side is at most ``max_px``; never upscale."""
    h, w = img.shape[:2]
    s = max_px / max(h, w)
    if s >= 1.0:
        return img
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def as_uint8(img: np.ndarray) -> np.ndarray:
    """Any image (uint8, uint16, float in [0, 1]) → uint8, gray or BGR as given."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:      # on its own white level (12 bits in a 16-bit file read whole)
        return np.clip(img * (255.0 / full_scale(img)) + 0.5, 0, 255).astype(np.uint8)
    f = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0)
    return np.clip(f * 255.0 + 0.5, 0, 255).astype(np.uint8)


def image_uri(img: np.ndarray, max_px: int = 900, quality: int = 80, fmt: str = "jpeg") -> str:
    """A photo (gray or BGR, any depth) downscaled to ``max_px`` and encoded as JPEG (or PNG)."""
    small = fit_width(as_uint8(img), max_px)
    if fmt == "png":
        ok, buf = cv2.imencode(".png", small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        mime = "image/png"
    else:
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        mime = "image/jpeg"
    if not ok:
        raise ValueError("image encoding failed")
    return data_uri(buf.tobytes(), mime)


_SVG_RC: dict[Any, Any] = {"svg.fonttype": "none", "svg.hashsalt": "report"}
"""matplotlib's SVG backend settings for the line figures: text as text (the browser's font, not
glyph outlines), element ids derived from a fixed salt (the same figure, the same bytes)."""
_SVG_LOCK = threading.Lock()      # rcParams are global: one SVG at a time changes them


def figure_uri(fig: Figure, photo: bool = False, quality: int = 80, svg: bool = False) -> str:
    """Draw a figure once at its own size and dpi (:func:`_fig`: 96) and encode it: PNG for plots
    (its Agg canvas's pixels, level :data:`PNG_LEVEL`), JPEG (``photo=True``) when it shows an
    image, or matplotlib's SVG (``svg=True``: the line plots, for which it is cheaper than Agg's
    pixels and about as small).

    The figures have fixed margins (:func:`_fig`), so no ``bbox_inches="tight"`` nor layout
    engine, which draw each figure again to measure its text (BENCHMARKS.md, issue 22).
    """
    if svg:
        text = io.StringIO()
        with _SVG_LOCK, matplotlib.rc_context(_SVG_RC):
            FigureCanvasSVG(fig).print_svg(text, metadata={"Date": None, "Creator": None})
        return data_uri(text.getvalue().encode("utf-8"), "image/svg+xml")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)    # opaque: white figure
    return _encode(bgr, photo, quality)


def display_size(img: np.ndarray, ax: Any, nearest: bool = False) -> np.ndarray:
    """An image reduced (area interpolation, or ``nearest`` for categories) to the pixel size of
    the axes ``ax`` that shows it whole (aspect kept), so that ``imshow`` resamples no more than
    it displays; never enlarged."""
    pos = ax.get_position()
    fw, fh = ax.figure.get_size_inches() * ax.figure.dpi
    h, w = img.shape[:2]
    s = min(pos.width * fw / w, pos.height * fh / h)
    if s >= 1.0:
        return img
    size = (max(1, int(np.ceil(w * s))), max(1, int(np.ceil(h * s))))
    return cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _fig(w: float = FIG_WIDTH_IN, h: float = 4.5, left: float = 0.75, right: float = 0.15, bottom: float = 0.55,
         top: float = 0.35, ncol: int = 1, nrow: int = 1, wgap: float = 0.0, hgap: float = 0.0) -> Figure:
    """A ``w`` × ``h`` inch figure whose ``nrow`` × ``ncol`` subplots leave fixed margins: ``left``,
    ``right``, ``bottom``, ``top`` around them and ``wgap``, ``hgap`` between them, inches (room
    for the tick labels, axis labels and titles at the report's font sizes)."""
    fig = Figure(figsize=(w, h), dpi=DPI)
    aw = max(0.1, (w - left - right - (ncol - 1) * wgap) / ncol)
    ah = max(0.1, (h - bottom - top - (nrow - 1) * hgap) / nrow)
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wgap / aw, hspace=hgap / ah)
    return fig


# --------------------------------------------------------------------------- helpers


def ellipse_axes(cov2: np.ndarray, k: float = 3.0) -> tuple[float, float, float]:
    """Full axes (width, height) and angle (deg) of the ``k``-sigma ellipse of a 2×2 covariance.

    Returns
    -------
    width, height : float
        Full lengths of the ellipse axes, in the covariance's units (2·k·sqrt(eigenvalue)).
    angle_deg : float
        Angle of the ``width`` axis from +x towards +y.
    """
    c = 0.5 * (np.asarray(cov2, float) + np.asarray(cov2, float).T)
    w, v = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    return 2 * k * float(np.sqrt(w[1])), 2 * k * float(np.sqrt(w[0])), float(np.degrees(np.arctan2(v[1, 1], v[0, 1])))


def binned_vectors(xy: np.ndarray, dxy: np.ndarray, size: tuple[int, int], bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean residual per cell of a ``bins``-wide grid over the image: (cell centres (M, 2), means (M, 2)) px."""
    cell = size[0] / bins
    ij = np.floor(xy / cell).astype(int)
    key = ij[:, 1] * (bins + 1) + ij[:, 0]
    uniq, inv = np.unique(key, return_inverse=True)
    n = np.bincount(inv)
    mean = np.stack([np.bincount(inv, dxy[:, 0]) / n, np.bincount(inv, dxy[:, 1]) / n], axis=1)
    centre = np.stack([(uniq % (bins + 1) + 0.5) * cell, (uniq // (bins + 1) + 0.5) * cell], axis=1)
    return centre, mean


def vector_field(panels: dict[str, tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
                 title: str = "", max_vectors: int = 400, bins: int = 24, fig_w: float = FIG_WIDTH_IN) -> str:
    """Residual vectors on the image, one panel per camera.

    Parameters
    ----------
    panels : dict name → (xy (N, 2) px, dxy (N, 2) px)
        Observation positions and their residuals (OpenCV pixel convention). More than
        ``max_vectors`` are averaged per cell of a ``bins``-wide grid, so systematic patterns show.
    size : (width, height) px
        Image size (the axis limits).

    The panels share their size, limits and labels: their frame is drawn once and stamped on
    each (:func:`axes_frame`, as the DEM maps'); the layout is in whole pixels.
    """
    n = max(1, len(panels))
    px = lambda inch: int(round(inch * DPI))       # noqa: E731
    left, right, bottom, top, gap = px(0.7), px(0.1), px(0.5), px(0.8 if title else 0.5), px(0.75)
    W = px(fig_w)
    pw = (W - left - right - (n - 1) * gap) // n
    ph = int(round(pw * size[1] / size[0]))
    H = top + ph + bottom
    fig = Figure(figsize=(W / DPI, H / DPI), dpi=DPI)
    shown: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}
    for name, (xy, dxy) in panels.items():
        if len(xy) > max_vectors:
            c, m = binned_vectors(xy, dxy, size, bins)
            shown[name] = (c, m, f" (mean per {size[0] / bins:.0f} px cell)")
        else:
            shown[name] = (xy, dxy, "")
    allnorm = np.concatenate([np.linalg.norm(d, axis=1) for _, d, _ in shown.values()]) if shown else np.ones(1)
    ref = float(np.percentile(allnorm, 95)) if allnorm.size else 1.0
    ref = ref if ref > 0 else 1.0
    scale = 0.08 * size[0] / ref        # the 95th percentile vector is drawn 8 % of the image wide
    corners = []
    for k, (name, (xy, dxy, how)) in enumerate(shown.items()):
        x0 = left + k * (pw + gap)
        corners.append(x0)
        ax = fig.add_axes((x0 / W, bottom / H, pw / W, ph / H))
        ax.quiver(xy[:, 0], xy[:, 1], dxy[:, 0] * scale, dxy[:, 1] * scale, np.linalg.norm(dxy, axis=1),
                  angles="xy", scale_units="xy", scale=1, cmap="viridis", width=0.004)
        ax.set_xlim(0, size[0])
        ax.set_ylim(size[1], 0)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{name}: vectors ×{scale:.0f}" + (f"\n{how.strip()}" if how else ""), fontsize=10,
                     y=1.0)  # fits a panel; y given: no tick boxes measured to place it
        ax.add_patch(Rectangle((0, 0), size[0], size[1], fill=False, lw=0.8, color="0.5"))
        ax.annotate("", xy=(0.05 * size[0] + ref * scale, 0.95 * size[1]), xytext=(0.05 * size[0], 0.95 * size[1]),
                    arrowprops={"arrowstyle": "->", "color": "crimson"})
        ax.text(0.05 * size[0], 0.92 * size[1], f"{ref:.2f} px", color="crimson", fontsize=8)
    if title:
        fig.suptitle(title)
    pad = px(0.12)
    frame = axes_frame((left + pw + pad, pad + ph + bottom), (left, pad, pw, ph), (0, size[0]), (size[1], 0),
                       "x, px", "y, px", fontsize=10, labelsize=10)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    for x0 in corners:
        stamp(bgr, frame, (x0 - left, top - pad))
    return _encode(bgr)


# --------------------------------------------------------------------------- working area


def working_area(limits: dict[str, Sequence[float]], commanded: dict[str, np.ndarray],
                 measured: dict[str, np.ndarray], residuals: dict[str, np.ndarray],
                 dem_extent: tuple[float, float, float, float] | None = None,
                 targets: dict[str, np.ndarray] | None = None,
                 lazma_point: np.ndarray | None = None, fig_w: float = 7.5) -> str:
    """Top view of the working area in OSKM (X, Y mm): the reach (az/r limits), registration poses.

    Parameters
    ----------
    limits : {"az_deg": [lo, hi], "r_mm": [lo, hi]}
        Arm limits; azimuth from +Y towards +X.
    commanded : pose → (3,) mm, OSKM
        Commanded GZU centres of the registration poses.
    measured : pose → (3,) mm, OSKM
        Measured GZU centres (when the registration gives them).
    residuals : pose → (3,) mm
        Per-pose GZU residuals (drawn ×20 from the commanded point).
    """
    fig = _fig(fig_w, fig_w * 0.8, left=0.8, right=0.2, bottom=0.55, top=0.15)
    ax = fig.add_subplot()
    az0, az1 = limits.get("az_deg", [-180, 180])
    r0, r1 = limits.get("r_mm", [0, 1000])
    # matplotlib angles are from +X counter-clockwise; azimuth is from +Y towards +X (clockwise)
    ax.add_patch(Wedge((0, 0), r1, 90 - az1, 90 - az0, width=r1 - r0, alpha=0.12, color="tab:green",
                       label="reach (limits)"))
    if dem_extent is not None:
        x0, x1, y0, y1 = dem_extent
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="tab:brown", lw=1.5, ls="--",
                               label="DEM grid"))
    ax.plot([0], [0], "k+", ms=12)
    ax.text(0, 0, "  azimuth axis", fontsize=8, va="top")
    res_scale = 20.0

    def xy(points: list) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([[p[0], p[1]] for p in points], float).reshape(-1, 2)
        return a[:, 0], a[:, 1]

    # one line artist per kind of marker (not one per pose): the same markers, fewer artists to draw
    if commanded:
        ax.plot(*xy(list(commanded.values())), "o", color="tab:blue", ms=6, label="registration pose (commanded)")
    seen = [measured[n] for n in commanded if n in measured]
    if seen:
        ax.plot(*xy(seen), "x", color="tab:red", ms=7, label="measured GZU")
    for name, c in commanded.items():
        ax.text(c[0], c[1], f" {name}", fontsize=8, clip_on=True)
        if name in residuals:
            d = residuals[name]
            ax.annotate("", xy=(c[0] + res_scale * d[0], c[1] + res_scale * d[1]), xytext=(c[0], c[1]),
                        arrowprops={"arrowstyle": "->", "color": "tab:red"})
    if residuals:
        ax.plot([], [], color="tab:red", label=f"GZU residual ×{res_scale:g}")
    if targets:
        ax.plot(*xy(list(targets.values())), "*", color="tab:orange", ms=11, mec="k", label="target")
    for tid, xyz in (targets or {}).items():
        ax.text(xyz[0], xyz[1], f" {tid}", fontsize=8, clip_on=True)
    if lazma_point is not None:
        ax.plot(lazma_point[0], lazma_point[1], "s", color="tab:purple", ms=7, label="LAZMA control point")
    ax.set_aspect("equal")
    ax.autoscale_view()
    lim = r1 * 1.08
    ax.set_xlim(-lim, lim)
    ax.set_ylim(min(-0.2 * lim, r1 * np.cos(np.radians(max(abs(az0), abs(az1)))) - 0.1 * lim), lim)
    ax.set_xlabel("X_OSKM, mm")
    ax.set_ylabel("Y_OSKM, mm")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return figure_uri(fig, svg=True)


# --------------------------------------------------------------------------- DEM


def hillshade(dem: np.ndarray, cell_mm: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """Shaded relief (0…1; NaN where the DEM is unknown) of a DEM whose rows run along +Y, columns along +X.

    The light comes from ``azimuth_deg`` (clockwise from +Y, i.e. from north when +Y is up)
    at ``altitude_deg`` above the horizon.
    """
    z = np.asarray(dem, float)
    fill = np.where(np.isfinite(z), z, np.nanmean(z) if np.isfinite(z).any() else 0.0)
    dzdy, dzdx = np.gradient(fill, cell_mm)
    slope = np.arctan(np.hypot(dzdx, dzdy))
    aspect = np.arctan2(-dzdx, -dzdy)        # direction of steepest descent, clockwise from +Y
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    shade = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    shade = np.clip(shade, 0, 1)
    shade[~np.isfinite(z)] = np.nan
    return shade


# --------------------------------------------------------------------------- targets


# --------------------------------------------------------------------------- LAZMA


def lazma_figure(ref: np.ndarray, ctl: np.ndarray, ref_box: tuple[float, float, float, float],
                 ctl_box: tuple[float, float, float, float], origin_ref: tuple[float, float],
                 origin_ctl: tuple[float, float], matches: np.ndarray | None, shift_px: np.ndarray | None,
                 quality: int = 80, surfaces: list[str] | None = None, fig_w: float = 5.9) -> str:
    """Reference and control crops side by side, matched features joined, the image shift drawn.

    Parameters
    ----------
    ref, ctl : crops (gray or BGR)
    ref_box, ctl_box : (x0, y0, x1, y1) full-image px of the GZU box in each image
    origin_ref, origin_ctl : full-image (x, y) px of each crop's pixel (0, 0)
    matches : (N, 4) full-image px ``x_ref, y_ref, x_ctl, y_ctl``, or None
    shift_px : (2,) control − reference position of the GZU, px, or None
    surfaces : per match, the surface it was taken on (``top face``, ``own height``, ``mark``;
        lazma.json ``matched_points.surface``), drawn in its own colour; None: all cyan
    """
    # 5.9 in (566 px): the page shows it beside the offset figure, in half its width
    fig = _fig(fig_w, (fig_w - 1.45) / 2 * max(ref.shape[0] / ref.shape[1], ctl.shape[0] / ctl.shape[1]) + 0.8,
               left=0.65, right=0.1, bottom=0.5, top=0.3, ncol=2, wgap=0.7)
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    for ax, img, org, box, name in ((axes[0], ref, origin_ref, ref_box, "reference"),
                                    (axes[1], ctl, origin_ctl, ctl_box, "control")):
        h, w = img.shape[:2]
        ext = (org[0] - 0.5, org[0] + w - 0.5, org[1] + h - 0.5, org[1] - 0.5)
        ax.imshow(display_size(as_uint8(img) if img.ndim == 2 else cv2.cvtColor(as_uint8(img), cv2.COLOR_BGR2RGB),
                               ax), cmap="gray", extent=ext, vmin=0, vmax=255)
        ax.add_patch(Rectangle((box[0], box[1]), box[2] - box[0], box[3] - box[1], fill=False, color="yellow", lw=1.5))
        ax.set_title(f"{name} image (GZU box)", fontsize=10, y=1.0)
        ax.set_xlabel("x, px")
        ax.set_ylabel("y, px")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    if matches is not None and len(matches):
        m = np.asarray(matches, float)
        lab = np.asarray(surfaces if surfaces is not None and len(surfaces) == len(m) else ["point"] * len(m))
        colours = {"top face": "lime", "own height": "orange", "mark": "magenta", "point": "cyan"}
        for name in dict.fromkeys(lab.tolist()):
            k = lab == name
            c = colours.get(name, "cyan")
            axes[0].plot(m[k, 0], m[k, 1], ".", color=c, ms=3, label=name if name != "point" else None)
            axes[1].plot(m[k, 2], m[k, 3], ".", color=c, ms=3)
        if surfaces is not None:
            axes[0].legend(loc="lower left", fontsize=7, framealpha=0.6)
        step = max(1, len(m) // 40)
        # one line collection in figure coordinates (the axes' boxes fixed first: imshow's equal
        # aspect) instead of one ConnectionPatch per line
        for ax in axes:
            ax.apply_aspect()
        to_fig = fig.transFigure.inverted()
        a_ = to_fig.transform(axes[0].transData.transform(m[::step, 0:2]))
        b_ = to_fig.transform(axes[1].transData.transform(m[::step, 2:4]))
        fig.add_artist(LineCollection(list(np.stack([a_, b_], axis=1)), transform=fig.transFigure, colors="cyan",
                                      linewidths=0.5, alpha=0.6))
    if shift_px is not None:
        cx, cy = (ref_box[0] + ref_box[2]) / 2, (ref_box[1] + ref_box[3]) / 2
        axes[1].plot(cx, cy, "o", mfc="none", color="yellow", ms=8)
        axes[1].annotate("", xy=(cx + shift_px[0], cy + shift_px[1]), xytext=(cx, cy),
                         arrowprops={"arrowstyle": "->", "color": "red", "lw": 2})
        axes[1].text(0.03, 0.03, f"shift ({shift_px[0]:.1f}, {shift_px[1]:.1f}) px", color="red", fontsize=8,
                     transform=axes[1].transAxes, ha="left", va="bottom",       # inside the panel, whatever the shift
                     bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1})
    return figure_uri(fig, photo=True, quality=quality)


def offset_figure(offset_mm: np.ndarray, sigma_mm: float | None, bound_mm: float) -> str:
    """The GZU offset at the control point in OSKM (dx, dy mm), its correction, the requirement circle."""
    fig = _fig(4.0, 4.4, left=0.7, right=0.15, bottom=1.05, top=0.15)
    ax = fig.add_subplot()
    dx, dy = float(offset_mm[0]), float(offset_mm[1])
    r = max(np.hypot(dx, dy), bound_mm, 3 * (sigma_mm or 0.0)) * 1.3
    ax.add_patch(Ellipse((0, 0), 2 * bound_mm, 2 * bound_mm, fill=False, color="tab:green", lw=1.5,
                         label=f"requirement {bound_mm:g} mm"))
    if sigma_mm:
        ax.add_patch(Ellipse((0, 0), 6 * sigma_mm, 6 * sigma_mm, fill=False, color="tab:blue", ls="--",
                             label=f"predicted 3σ = {3 * sigma_mm:.2f} mm"))
    ax.annotate("", xy=(dx, dy), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "tab:red", "lw": 2})
    ax.plot([dx], [dy], "o", color="tab:red", label=f"GZU at control point ({dx:.2f}, {dy:.2f}) mm")
    ax.annotate("", xy=(0, 0), xytext=(dx, dy),
                arrowprops={"arrowstyle": "->", "color": "tab:purple", "lw": 1.2, "ls": ":"})
    ax.plot([], [], ":", color="tab:purple", label="correction (−offset)")
    ax.plot([0], [0], "k+", ms=12, label="window centre")
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.set_xlabel("ΔX_OSKM, mm")
    ax.set_ylabel("ΔY_OSKM, mm")
    ax.grid(alpha=0.3)
    fig.legend(loc="lower center", ncol=2, fontsize=7)   # in the figure's bottom margin
    return figure_uri(fig, svg=True)


# --------------------------------------------------------------------------- report figures (issue 14)


def normalized_histogram(groups: dict[str, np.ndarray], fig_w: float = 4.2, bins: int = 50) -> str:
    """Histogram (density) of normalized residuals (residual / σ, dimensionless) per camera,
    with the N(0, 1) density drawn over it; |values| beyond 6 are counted in the legend."""
    fig = _fig(fig_w, fig_w * 0.8, left=0.7, right=0.1, bottom=0.5, top=0.1)
    ax = fig.add_subplot()
    edges = np.linspace(-6, 6, bins + 1)
    for name, v in groups.items():
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        out = int(np.sum(np.abs(v) > 6))
        ax.hist(np.clip(v, -6, 6), bins=edges.tolist(), density=True, histtype="step", lw=1.6,
                label=f"{name}: n={v.size}, std {v.std():.2f}" + (f", {out} beyond ±6" if out else ""))
    x = np.linspace(-6, 6, 300)
    ax.plot(x, np.exp(-x ** 2 / 2) / np.sqrt(2 * np.pi), "k--", lw=1.2, label="N(0, 1)")
    ax.set_xlabel("residual / σ (dimensionless)")
    ax.set_ylabel("density")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return figure_uri(fig, svg=True)


def pose_residuals(residuals: dict[str, np.ndarray], used: dict[str, bool], fig_w: float = 4.6) -> str:
    """Grouped bars of the per-pose GZU residual (dX, dY, dZ, |d|, mm); unused poses hatched."""
    names = list(residuals)
    R = np.array([residuals[n] for n in names], float)
    fig = _fig(fig_w, fig_w * 0.8, left=0.75, right=0.1, bottom=0.85, top=0.1)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    w = 0.2
    for k, (lab, vals) in enumerate((("dX", R[:, 0]), ("dY", R[:, 1]), ("dZ", R[:, 2]),
                                     ("|d|", np.linalg.norm(R, axis=1)))):
        bars = ax.bar(x + (k - 1.5) * w, vals, w, label=lab)
        for b, n in zip(bars, names):
            if not used.get(n, True):
                b.set_hatch("//")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(x, names, rotation=45, fontsize=8)
    ax.set_ylabel("GZU residual, mm")
    ax.legend(fontsize=7, ncol=4)
    ax.grid(axis="y", alpha=0.3)
    return figure_uri(fig, svg=True)


def correlation_cells(names: Sequence[str], cov: np.ndarray) -> tuple[list[str], list[list[tuple[str, str]]]]:
    """Correlation matrix of a covariance as HTML heat-map cells: (names, rows of (text, CSS
    background colour)); red positive, blue negative, white zero."""
    cov = np.asarray(cov, float)
    d = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(d, d)
    rows = []
    for i in range(len(names)):
        r = []
        for j in range(len(names)):
            c = corr[i, j]
            if not np.isfinite(c):
                r.append(("", "#eeeeee"))
                continue
            a = min(1.0, abs(float(c)))
            fade = int(255 * (1 - a))
            col = (255, fade, fade) if c >= 0 else (fade, fade, 255)
            r.append((f"{c:.2f}", f"#{col[0]:02x}{col[1]:02x}{col[2]:02x}"))
        rows.append(r)
    return list(names), rows


def _bgr(img: np.ndarray) -> np.ndarray:
    u = as_uint8(img)
    return cv2.cvtColor(u, cv2.COLOR_GRAY2BGR) if u.ndim == 2 else u.copy()


def _label(img: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int]) -> None:
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    x, y = org
    cv2.rectangle(img, (x, y - h - 3), (x + w + 2, y + 2), (255, 255, 255), -1)
    cv2.putText(img, text, (x + 1, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


def image_targets_cv(img: np.ndarray, targets: dict[str, tuple[np.ndarray, np.ndarray | None, bool]],
                     max_px: int = 700, quality: int = 80) -> str:
    """Targets on a camera image (cv2 drawing): cross, 3σ ellipse of the position (px; dashed
    ×10 when under 4 px on the page), label. Green reachable, red not."""
    h, w = img.shape[:2]
    s = min(1.0, max_px / max(h, w))
    out = _bgr(fit_width(img, max_px))
    for tid, (uv, cov, ok) in targets.items():
        col = (0, 200, 0) if ok else (0, 0, 230)
        c = (int(round(uv[0] * s)), int(round(uv[1] * s)))
        cv2.drawMarker(out, c, col, cv2.MARKER_CROSS, 14, 2)
        lab = tid
        if cov is not None and np.all(np.isfinite(cov)):
            ew, eh, ang = ellipse_axes(cov, 3.0)
            k = 10.0 if max(ew, eh) * s < 8 else 1.0
            cv2.ellipse(out, c, (max(1, int(round(ew * s * k / 2))), max(1, int(round(eh * s * k / 2)))), ang, 0, 360,
                        col, 1, cv2.LINE_AA)
            lab += f" 3s {max(ew, eh) / 2:.1f} px" + (" (x10)" if k > 1 else "")
        _label(out, lab, (c[0] + 6, c[1] - 6), col)
    return image_uri(out, max_px, quality)


def ortho_circles_cv(ortho: np.ndarray | None, shape: tuple[int, int], extent: tuple[float, float, float, float],
                     targets: dict[str, tuple[np.ndarray, float | None, str]], width_px: int = 560,
                     quality: int = 80) -> str:
    """Targets on the orthoimage (row 0 = smallest Y drawn at the bottom, +Y up) with their
    predicted 3σ placement circles (to scale; dashed ×10 when under 5 px), a 100 mm scale bar."""
    rows, cols = shape
    base = _bgr(ortho) if ortho is not None else np.full((rows, cols, 3), 220, np.uint8)
    base = cv2.flip(base, 0)
    k = width_px / base.shape[1]
    out = cv2.resize(base, (width_px, max(1, int(round(base.shape[0] * k)))), interpolation=cv2.INTER_NEAREST)
    mm = width_px / (extent[1] - extent[0])          # px per mm

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round((x - extent[0]) * mm)), int(round((extent[3] - y) * mm))

    for tid, (xy, r3, verdict) in targets.items():
        col = {"pass": (0, 200, 0), "fail": (0, 0, 230)}.get(verdict, (0, 140, 255))
        c = px(xy[0], xy[1])
        cv2.drawMarker(out, c, col, cv2.MARKER_CROSS, 12, 2)
        lab = tid
        if r3 is not None:
            rp = r3 * mm
            cv2.circle(out, c, max(1, int(round(rp))), col, 1, cv2.LINE_AA)
            if rp < 5:
                cv2.circle(out, c, max(1, int(round(10 * rp))), col, 1, cv2.LINE_AA)
            lab += f" 3s {r3:.1f} mm" + (" (x10)" if rp < 5 else "")
        _label(out, lab, (c[0] + 6, c[1] - 6), col)
    L = 100.0
    y0 = out.shape[0] - 12
    cv2.line(out, (10, y0), (10 + int(L * mm), y0), (0, 0, 0), 4)
    cv2.line(out, (10, y0), (10 + int(L * mm), y0), (255, 255, 255), 2)
    _label(out, f"{L:g} mm", (12, y0 - 6), (0, 0, 0))
    return image_uri(out, 10_000, quality)


def axes_frame(size_px: tuple[int, int], box_px: tuple[int, int, int, int], xlim: tuple[float, float],
               ylim: tuple[float, float], xlabel: str, ylabel: str, fontsize: float = 8,
               labelsize: float = 7) -> np.ndarray:
    """The frame of one axes drawn by matplotlib alone, as BGR pixels on white: spines, ticks, tick
    labels and axis labels of an axes at ``box_px`` = (x0, y0 from the top, width, height) px in a
    ``size_px`` = (width, height) px canvas, nothing inside it. Panels that share their limits,
    size and labels (the DEM maps) get their frame from one drawing (:func:`stamp`) instead of
    matplotlib creating and laying out the same ticks once per panel (BENCHMARKS.md, issue 22)."""
    w, h = size_px
    x0, y0, bw, bh = box_px
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    ax = fig.add_axes((x0 / w, 1 - (y0 + bh) / h, bw / w, bh / h))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel(xlabel, fontsize=fontsize)
    ax.set_ylabel(ylabel, fontsize=fontsize)
    ax.tick_params(labelsize=labelsize)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)


def stamp(bgr: np.ndarray, frame: np.ndarray, at: tuple[int, int]) -> None:
    """Draw ``frame`` (dark on white, :func:`axes_frame`) into ``bgr`` in place with its top-left
    corner at ``at`` = (x, y) px: the darker of the two pixels wins, so what is already there
    (a colour bar, a title) stays; clipped at the edges."""
    x, y = at
    H, W = bgr.shape[:2]
    fh, fw = frame.shape[:2]
    a0, b0 = max(0, -x), max(0, -y)
    a1, b1 = min(fw, W - x), min(fh, H - y)
    if a1 <= a0 or b1 <= b0:
        return
    dst = bgr[y + b0:y + b1, x + a0:x + a1]
    np.minimum(dst, frame[b0:b1, a0:a1], out=dst)


def _encode(bgr: np.ndarray, photo: bool = False, quality: int = 80) -> str:
    """A figure's BGR pixels as a data URI: JPEG (``photo``) or PNG (level :data:`PNG_LEVEL`)."""
    if photo:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        mime = "image/jpeg"
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
        mime = "image/png"
    if not ok:
        raise ValueError("figure encoding failed")
    return data_uri(buf.tobytes(), mime)


def map_pixels(rgba: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """A colour-mapped grid (RGBA bytes, row 0 = smallest Y) as the BGR pixels of a ``size`` =
    (width, height) px panel, +Y up: flipped, then reduced by area (``nearest``: categories) or
    enlarged by nearest neighbour, as ``imshow(..., interpolation="nearest")`` shows it."""
    img = cv2.cvtColor(np.ascontiguousarray(rgba[::-1]), cv2.COLOR_RGBA2BGR)
    w, h = size
    shrink = w < img.shape[1] or h < img.shape[0]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink and not nearest else cv2.INTER_NEAREST)


def contour_px(arr: np.ndarray, level: float, size: tuple[int, int]) -> list[np.ndarray]:
    """The lines where ``arr`` (row 0 = smallest Y, cell centres) crosses ``level``, by contourpy
    (matplotlib's contouring; unknown cells cut the lines), in the pixels of a ``size`` panel
    (+Y up): one (N, 2) float array per line."""
    import contourpy

    rows, cols = arr.shape
    z = np.ma.masked_invalid(arr)
    gen = contourpy.contour_generator(np.arange(cols, dtype=float), np.arange(rows, dtype=float), z)
    w, h = size
    out = []
    for line in gen.lines(level):
        xy = np.asarray(line, float)
        if len(xy) >= 2:
            out.append(np.stack([(xy[:, 0] + 0.5) * w / cols, h - (xy[:, 1] + 0.5) * h / rows], axis=1))
    return out


def dem_maps(panels: list[tuple[str, np.ndarray, dict]], extent: tuple[float, float, float, float],
             fig_w: float = FIG_WIDTH_IN) -> str:
    """Several maps on the DEM grid in one figure (2 per row), each ``(title, array, kwargs)``:
    ``cmap`` (a matplotlib colour map's name) or ``colors`` (a listed map: one colour per level
    0, 1, …, ``ticks`` their names), ``vmin``, ``vmax``, ``cbar`` (the colour bar's label; absent:
    no colour bar) and optionally ``contour`` = (level, label): a red line at that value, labelled.
    Axes in OSKM mm, row 0 = smallest Y at the bottom; unknown cells grey.

    Every panel has the same size, limits and axis labels: matplotlib draws the colour bars, the
    titles and one panel's frame (ticks, tick labels, axis labels: :func:`axes_frame`); each map
    is colour-mapped by matplotlib's map and norm and put in its panel as pixels (:func:`map_pixels`,
    ``figimage``: no resampling; its contour by contourpy, drawn by OpenCV), the frame stamped on it.
    The layout is in whole pixels, so the pixels land where the frame says."""
    n = len(panels)
    ncol = 2 if n > 1 else 1
    nrow = (n + 1) // 2
    w = max(extent[1] - extent[0], 1e-9)
    h = max(extent[3] - extent[2], 1e-9)
    px = lambda inch: int(round(inch * DPI))       # noqa: E731
    left, gap, cbw, cbr, bottom, top, right = px(0.62), px(0.1), px(0.13), px(0.8), px(0.45), px(0.3), px(0.1)
    col_w = (px(fig_w) - right) // ncol
    mw = col_w - left - gap - cbw - cbr
    mh = int(round(mw * h / w))
    if mh > px(4.0):                      # a tall grid: the panel's height bounds it
        mh = px(4.0)
        mw = int(round(mh * w / h))
    row_h = top + mh + bottom
    W, H = px(fig_w), nrow * row_h + px(0.05)
    fig = Figure(figsize=(W / DPI, H / DPI), dpi=DPI)
    corners = []
    for k, (title, arr, kw) in enumerate(panels):
        r, c = divmod(k, ncol)
        x0, y0 = c * col_w + left, r * row_h + top          # the map's top-left corner, px from the top
        label = kw.get("cbar")
        ticks = kw.get("ticks")
        contour = kw.get("contour")
        colors = kw.get("colors")
        cmap = ListedColormap(colors) if colors is not None else matplotlib.colormaps[kw.get("cmap", "viridis")]
        masked = np.ma.masked_invalid(arr)
        norm = Normalize(kw.get("vmin"), kw.get("vmax"))
        norm.autoscale_None(masked)
        if label is not None:
            cax = fig.add_axes(((x0 + mw + gap) / W, 1 - (y0 + mh) / H, cbw / W, mh / H))
            cb = fig.colorbar(ScalarMappable(norm, cmap), cax=cax)
            cb.set_label(label, fontsize=8)
            cb.ax.tick_params(labelsize=7)
            if ticks is not None:
                cb.set_ticks(range(len(ticks)))
                cb.ax.set_yticklabels(ticks, fontsize=7)
        pix = map_pixels(cmap.with_extremes(bad="#e8e8e8")(norm(masked), bytes=True), (mw, mh),
                         nearest=colors is not None)
        if contour is not None and np.isfinite(arr).any() and np.nanmin(arr) < contour[0] < np.nanmax(arr):
            lines = contour_px(arr, contour[0], (mw, mh))
            cv2.polylines(pix, [np.round(ln * 16).astype(np.int32) for ln in lines], False, (0, 0, 255), 1,
                          cv2.LINE_AA, shift=4)
            if lines:                     # the level's label at the middle of its longest line
                longest = max(lines, key=lambda ln: float(np.sum(np.hypot(*np.diff(ln, axis=0).T))))
                lx, ly = longest[len(longest) // 2]
                lx, ly = min(max(lx, 24.0), mw - 24.0), min(max(ly, 8.0), mh - 8.0)    # the label inside the panel
                fig.text((x0 + lx) / W, 1 - (y0 + ly) / H, contour[1], fontsize=7, color="red", ha="center",
                         va="center", bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1})
        fig.figimage(cv2.cvtColor(pix, cv2.COLOR_BGR2RGB), xo=x0, yo=H - y0 - mh, origin="upper")   # 1:1 px
        corners.append((x0, y0))
        fig.text((x0 + mw / 2) / W, 1 - (y0 - 6 * DPI / 72) / H, title, fontsize=10, ha="center",
                 va="baseline")       # where matplotlib puts an axes title (6 pt above the axes)
    fw, fh = left + mw + px(0.15), px(0.1) + mh + bottom          # the frame: room for its overhanging labels
    frame = axes_frame((fw, fh), (left, px(0.1), mw, mh), (extent[0], extent[1]), (extent[2], extent[3]),
                       "X_OSKM, mm", "Y_OSKM, mm")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    for x0, y0 in corners:
        stamp(bgr, frame, (x0 - left, y0 - px(0.1)))
    return _encode(bgr)
