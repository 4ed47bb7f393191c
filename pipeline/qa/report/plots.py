"""Figures of the QA report, as inline data URIs (no matplotlib: :mod:`pipeline.qa.report.svg`).

Every function takes plain arrays (units and frames in the docstring) and returns a
``data:image/...;base64,...`` string that an ``<img src>`` can hold, so the report is one
self-contained file. Plots are SVG (sharp lines, text as text, a few milliseconds each);
photographs are JPEG and rasters PNG, encoded once at display size with OpenCV (inside the
SVG when the figure has axes). Axes carry labels with units; maps carry a colour bar.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.common.images import full_scale
from pipeline.qa.report import svg

FIG_WIDTH_IN = 9.0   # 9 in at 96 px per inch ≈ 860 px: fits the page column
DPI = 96
"""CSS px per inch of the figure sizes below (their sizes were matplotlib's, in inches)."""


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
    """Residual vectors on the image, one panel per camera (SVG).

    Parameters
    ----------
    panels : dict name → (xy (N, 2) px, dxy (N, 2) px)
        Observation positions and their residuals (OpenCV pixel convention). More than
        ``max_vectors`` are averaged per cell of a ``bins``-wide grid, so systematic patterns show.
    size : (width, height) px
        Image size (the axis limits).
    """
    n = max(1, len(panels))
    W = fig_w * DPI
    left, right, wgap, bottom = 70.0, 10.0, 72.0, 46.0
    top = 72.0 if title else 44.0
    pw = (W - left - right - (n - 1) * wgap) / n
    ph = pw * size[1] / size[0]
    fig = svg.SVG(W, top + ph + bottom)
    shown: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}
    for name, (xy, dxy) in panels.items():
        if len(xy) > max_vectors:
            c, m = binned_vectors(xy, dxy, size, bins)
            shown[name] = (c, m, f" (mean per {size[0] / bins:.0f} px cell)")
        else:
            shown[name] = (np.asarray(xy, float), np.asarray(dxy, float), "")
    allnorm = np.concatenate([np.linalg.norm(d, axis=1) for _, d, _ in shown.values()]) if shown else np.ones(1)
    ref = float(np.percentile(allnorm, 95)) if allnorm.size else 1.0
    ref = ref if ref > 0 else 1.0
    scale = 0.08 * size[0] / ref        # the 95th percentile vector is drawn 8 % of the image wide
    for k, (name, (xy, dxy, how)) in enumerate(shown.items()):
        ax = svg.Axes(fig, (left + k * (pw + wgap), top, pw, ph), (0, size[0]), (size[1], 0), equal=True)
        nrm = np.linalg.norm(dxy, axis=1)
        lo, hi = (float(nrm.min()), float(nrm.max())) if nrm.size else (0.0, 1.0)
        cols = svg.colorize(nrm[None, :], "viridis", lo, hi)[0] if nrm.size else np.zeros((0, 3), np.uint8)
        X0, Y0 = ax.X(xy[:, 0]), ax.Y(xy[:, 1])
        X1, Y1 = ax.X(xy[:, 0] + dxy[:, 0] * scale), ax.Y(xy[:, 1] + dxy[:, 1] * scale)
        parts = []
        for a, b, c, d, rgb in zip(X0, Y0, X1, Y1, cols):
            L = math.hypot(c - a, d - b)
            hexc = f"#{rgb[0]:02x}{rgb[1]:02x}{rgb[2]:02x}"
            if L < 1e-6:
                continue
            ux, uy = (c - a) / L, (d - b) / L
            hl, hw = min(5.0, 0.6 * L), 1.8
            bx, by = c - hl * ux, d - hl * uy
            head = (f"{svg.num(c)},{svg.num(d)} {svg.num(bx + hw * uy)},{svg.num(by - hw * ux)} "
                    f"{svg.num(bx - hw * uy)},{svg.num(by + hw * ux)}")
            parts.append(f'<line x1="{svg.num(a)}" y1="{svg.num(b)}" x2="{svg.num(bx)}" y2="{svg.num(by)}" '
                         f'stroke="{hexc}" stroke-width="1.1"/><polygon points="{head}" fill="{hexc}"/>')
        ax.raw("".join(parts))
        ax.rect(0, 0, size[0], size[1], stroke="#808080", width=0.8)
        ax.arrow(0.05 * size[0], 0.95 * size[1], 0.05 * size[0] + ref * scale, 0.95 * size[1], "crimson", 1.2, 7)
        ax.text(0.05 * size[0], 0.92 * size[1], f"{ref:.2f} px", svg.LEGEND_PX, color_="crimson")
        ax.finish("x, px", "y, px", f"{name}: vectors ×{scale:.0f}" + (f"\n{how.strip()}" if how else ""),
                  title_px=12.0)
    if title:
        fig.text(W / 2, 18, title, svg.TITLE_PX + 1)
    return fig.uri()


# --------------------------------------------------------------------------- working area


def working_area(limits: dict[str, Sequence[float]], commanded: dict[str, np.ndarray],
                 measured: dict[str, np.ndarray], residuals: dict[str, np.ndarray],
                 dem_extent: tuple[float, float, float, float] | None = None,
                 targets: dict[str, np.ndarray] | None = None,
                 lazma_point: np.ndarray | None = None, fig_w: float = 7.5) -> str:
    """Top view of the working area in OSKM (X, Y mm): the reach (az/r limits), registration poses (SVG).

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
    W, H = fig_w * DPI, fig_w * 0.8 * DPI
    az0, az1 = limits.get("az_deg", [-180, 180])
    r0, r1 = limits.get("r_mm", [0, 1000])
    lim = r1 * 1.08
    ylo = min(-0.2 * lim, r1 * np.cos(np.radians(max(abs(az0), abs(az1)))) - 0.1 * lim)
    fig = svg.SVG(W, H)
    ax = svg.Axes(fig, (80.0, 14.0, W - 80.0 - 19.0, H - 14.0 - 53.0), (-lim, lim), (ylo, lim), equal=True)
    # the reach: azimuth from +Y towards +X (x = r sin az, y = r cos az)
    a = np.radians(np.linspace(az0, az1, 121))
    xs = np.concatenate([r1 * np.sin(a), r0 * np.sin(a[::-1])])
    ys = np.concatenate([r1 * np.cos(a), r0 * np.cos(a[::-1])])
    ax.polygon(xs, ys, "tab:green", 0.12, label="reach (limits)")
    if dem_extent is not None:
        x0, x1, y0, y1 = dem_extent
        ax.rect(x0, y0, x1, y1, stroke="tab:brown", width=1.5, dash="6,3", label="DEM grid")
    ax.markers([0], [0], "+", 16, "k")
    ax.text(0, 0, "  azimuth axis", svg.LEGEND_PX, baseline="hanging")
    res_scale = 20.0
    for k, (name, c) in enumerate(commanded.items()):
        ax.markers([c[0]], [c[1]], "o", 8, "tab:blue", label="registration pose (commanded)" if k == 0 else None)
        ax.text(c[0], c[1], f" {name}", svg.LEGEND_PX)
        if name in measured:
            m = measured[name]
            ax.markers([m[0]], [m[1]], "x", 9, "tab:red", label="measured GZU" if k == 0 else None)
        if name in residuals:
            d = residuals[name]
            ax.arrow(c[0], c[1], c[0] + res_scale * d[0], c[1] + res_scale * d[1], "tab:red", 1.2, 7)
    if residuals:
        ax.legend_items.append((f"GZU residual ×{res_scale:g}", {"kind": "line", "stroke": "tab:red", "width": 1.5}))
    for k, (tid, xyz) in enumerate((targets or {}).items()):
        ax.markers([xyz[0]], [xyz[1]], "*", 17, "tab:orange", edge="k", label="target" if k == 0 else None)
        ax.text(xyz[0], xyz[1], f" {tid}", svg.LEGEND_PX)
    if lazma_point is not None:
        ax.markers([lazma_point[0]], [lazma_point[1]], "s", 9, "tab:purple", label="LAZMA control point")
    ax.finish("X_OSKM, mm", "Y_OSKM, mm", grid=0.3)
    ax.legend("lower right")
    return fig.uri()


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


def _crossing(a: np.ndarray, level: float) -> np.ndarray:
    """Cells of ``a`` on the ``level`` line: at or below it with a 4-neighbour above it (NaN: neither)."""
    fin = np.isfinite(a)
    below = fin & (np.nan_to_num(a, nan=np.inf) <= level)
    above = fin & ~below
    near = np.zeros_like(above)
    near[1:, :] |= above[:-1, :]
    near[:-1, :] |= above[1:, :]
    near[:, 1:] |= above[:, :-1]
    near[:, :-1] |= above[:, 1:]
    return below & near


def map_raster(arr: np.ndarray, kw: dict, width_px: int) -> tuple[np.ndarray, dict]:
    """One DEM-grid map as the RGB raster shown (+Y up: row 0, the smallest Y, at the bottom),
    ``width_px`` wide at most (area-averaged colours when the grid is larger, else the grid's
    own cells), and what its colour bar needs. ``kw``: matplotlib-style ``cmap``, ``vmin``,
    ``vmax``, or ``colors`` (a listed map), and ``contour`` = (level, label): that level's line
    drawn in red."""
    a = np.asarray(arr, float)
    fin = np.isfinite(a)
    vmin = kw.get("vmin", float(np.nanmin(a)) if fin.any() else 0.0)
    vmax = kw.get("vmax", float(np.nanmax(a)) if fin.any() else 1.0)
    colors = kw.get("colors")
    rgb = svg.colorize(a, kw.get("cmap", "viridis"), vmin, vmax, colors=colors)
    rows, cols = a.shape
    s = min(1.0, width_px / cols)
    size = (max(1, round(cols * s)), max(1, round(rows * s)))
    if s < 1.0:
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_NEAREST if colors is not None else cv2.INTER_AREA)
    contour = kw.get("contour")
    label_at = None
    if contour is not None and fin.any() and np.nanmin(a) < contour[0] < np.nanmax(a):
        small = cv2.resize(a.astype(np.float32), size, interpolation=cv2.INTER_NEAREST) if s < 1.0 else a
        line = _crossing(small, float(contour[0]))
        if line.any():
            line = cv2.dilate(line.astype(np.uint8), np.ones((2, 2), np.uint8)) > 0
            rgb[line] = (255, 0, 0)
            rr, cc = np.nonzero(line)
            k = int(np.argmin((rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2))
            label_at = ((cc[k] + 0.5) / rgb.shape[1], (rr[k] + 0.5) / rgb.shape[0])   # fractions, row 0 = min Y
    return np.ascontiguousarray(rgb[::-1]), {"vmin": vmin, "vmax": vmax, "label_at": label_at}


def dem_maps(panels: list[tuple[str, np.ndarray, dict]], extent: tuple[float, float, float, float],
             fig_w: float = FIG_WIDTH_IN) -> str:
    """Several maps on the DEM grid in one figure (2 per row), each ``(title, array, kwargs)``:
    ``cmap`` (viridis, magma, gray, RdBu_r) or ``colors`` (a listed map: one colour per level
    0, 1, …, ``ticks`` their names), ``vmin``, ``vmax``, ``cbar`` (the colour bar's label; absent:
    no colour bar) and optionally ``contour`` = (level, label): a red line at that value. Axes in
    OSKM mm, +Y up (row 0 = smallest Y at the bottom); SVG, each map a PNG raster of at most
    twice its display width."""
    n = len(panels)
    ncol = 2 if n > 1 else 1
    nrow = (n + 1) // 2
    W = fig_w * DPI
    cw = W / ncol
    left, cbar_w, top, bottom = 58.0, 100.0, 24.0, 44.0
    aw = cw - left - cbar_w
    w = extent[1] - extent[0]
    h = extent[3] - extent[2]
    ah = aw * h / max(w, 1e-9)
    rh = top + ah + bottom
    fig = svg.SVG(W, nrow * rh + 6)
    for k, (title, arr, kw) in enumerate(panels):
        r, c = divmod(k, ncol)
        ax = svg.Axes(fig, (c * cw + left, r * rh + top, aw, ah), (extent[0], extent[1]), (extent[2], extent[3]),
                      equal=True)
        rgb, info = map_raster(arr, kw, int(round(2 * ax.w)))
        ax.image(svg.png_uri(rgb), extent, pixelated=rgb.shape[1] < 2 * ax.w)
        if info["label_at"] is not None:
            fx, fy = info["label_at"]
            ax.text(extent[0] + fx * w, extent[2] + fy * h, kw["contour"][1], 9.0, "middle", "red", "middle",
                    box=True)
        ax.finish("X_OSKM, mm", "Y_OSKM, mm", title, tick_px=9.5, label_px=10.5, title_px=12.0)
        if kw.get("cbar") is not None:
            ticks = kw.get("ticks")
            svg.colorbar(fig, ax, kw.get("cmap"), info["vmin"], info["vmax"], kw["cbar"] or None,
                         ticks=ticks, colors=kw.get("colors"))
    return fig.uri()


# --------------------------------------------------------------------------- LAZMA


def _photo_rgb(img: np.ndarray) -> np.ndarray:
    u = as_uint8(img)
    return cv2.cvtColor(u, cv2.COLOR_GRAY2RGB) if u.ndim == 2 else cv2.cvtColor(u, cv2.COLOR_BGR2RGB)


def lazma_figure(ref: np.ndarray, ctl: np.ndarray, ref_box: tuple[float, float, float, float],
                 ctl_box: tuple[float, float, float, float], origin_ref: tuple[float, float],
                 origin_ctl: tuple[float, float], matches: np.ndarray | None, shift_px: np.ndarray | None,
                 quality: int = 80, surfaces: list[str] | None = None) -> str:
    """Reference and control crops side by side, matched features joined, the image shift drawn (SVG,
    the crops JPEG at twice their display size at most).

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
    W = FIG_WIDTH_IN * DPI
    left, right, wgap, bottom, top = 64.0, 10.0, 70.0, 46.0, 28.0
    pw = (W - left - right - wgap) / 2
    ph = pw * max(ref.shape[0] / ref.shape[1], ctl.shape[0] / ctl.shape[1])
    fig = svg.SVG(W, top + ph + bottom)
    axes = []
    for k, (img, org, box) in enumerate(((ref, origin_ref, ref_box), (ctl, origin_ctl, ctl_box))):
        h, w = img.shape[:2]
        ext = (org[0] - 0.5, org[0] + w - 0.5, org[1] + h - 0.5, org[1] - 0.5)
        ax = svg.Axes(fig, (left + k * (pw + wgap), top, pw, ph), (ext[0], ext[1]), (ext[2], ext[3]), equal=True)
        rgb = _photo_rgb(img)
        small = fit_width(rgb, max(16, int(round(2 * ax.w))))
        ax.image(svg.jpeg_uri(small, quality), (ext[0], ext[1], ext[2], ext[3]), pixelated=small.shape[1] < ax.w)
        ax.rect(box[0], box[1], box[2], box[3], stroke="yellow", width=1.5)
        axes.append(ax)
    if matches is not None and len(matches):
        m = np.asarray(matches, float)
        lab = np.asarray(surfaces if surfaces is not None and len(surfaces) == len(m) else ["point"] * len(m))
        colours = {"top face": "lime", "own height": "orange", "mark": "magenta", "point": "cyan"}
        for name in dict.fromkeys(lab.tolist()):
            k = lab == name
            c = colours.get(name, "cyan")
            axes[0].markers(m[k, 0], m[k, 1], ".", 3, c, label=name if name != "point" else None)
            axes[1].markers(m[k, 2], m[k, 3], ".", 3, c)
        step = max(1, len(m) // 40)
        links = []
        for row in m[::step]:
            a, b = axes[0].px(row[0], row[1])
            e, f = axes[1].px(row[2], row[3])
            links.append(f'<line x1="{svg.num(a)}" y1="{svg.num(b)}" x2="{svg.num(e)}" y2="{svg.num(f)}" '
                         f'stroke="#00ffff" stroke-width="0.6" stroke-opacity="0.6"/>')
    else:
        links = []
    if shift_px is not None:
        cx, cy = (ref_box[0] + ref_box[2]) / 2, (ref_box[1] + ref_box[3]) / 2
        axes[1].markers([cx], [cy], "O", 11, "yellow")
        axes[1].arrow(cx, cy, cx + shift_px[0], cy + shift_px[1], "red", 2.0, 9)
        axes[1].text(cx, cy, f"  shift ({shift_px[0]:.1f}, {shift_px[1]:.1f}) px", svg.LEGEND_PX, color_="red",
                     box=True)
    for ax, name in zip(axes, ("reference", "control")):
        ax.finish("x, px", "y, px", f"{name} image (GZU box)", title_px=12.0)
    if surfaces is not None:
        axes[0].legend("lower left", size=9.0, alpha=0.6)
    fig.add("".join(links))
    return fig.uri()


def offset_figure(offset_mm: np.ndarray, sigma_mm: float | None, bound_mm: float) -> str:
    """The GZU offset at the control point in OSKM (dx, dy mm), its correction, the requirement circle (SVG)."""
    W = 4.0 * DPI
    aw = W - 68.0 - 14.0
    dx, dy = float(offset_mm[0]), float(offset_mm[1])
    r = max(np.hypot(dx, dy), bound_mm, 3 * (sigma_mm or 0.0)) * 1.3
    items_n = 4 + (1 if sigma_mm else 0)
    leg_h = items_n * 1.45 * 9.0 + 6
    H = 14.0 + aw + 40.0 + leg_h + 8
    fig = svg.SVG(W, H)
    ax = svg.Axes(fig, (68.0, 14.0, aw, aw), (-r, r), (-r, r), equal=True)
    ax.ellipse(0, 0, bound_mm, bound_mm, "tab:green", 1.5, label=f"requirement {bound_mm:g} mm")
    if sigma_mm:
        ax.ellipse(0, 0, 3 * sigma_mm, 3 * sigma_mm, "tab:blue", 1.2, "5,3",
                   label=f"predicted 3σ = {3 * sigma_mm:.2f} mm")
    ax.arrow(0, 0, dx, dy, "tab:red", 2.0, 9)
    ax.markers([dx], [dy], "o", 8, "tab:red", label=f"GZU at control point ({dx:.2f}, {dy:.2f}) mm")
    ax.arrow(dx, dy, 0, 0, "tab:purple", 1.2, 8, dash="1.5,2.5")
    ax.legend_items.append(("correction (−offset)", {"kind": "line", "stroke": "tab:purple", "width": 1.2,
                                                      "dash": "1.5,2.5"}))
    ax.markers([0], [0], "+", 16, "k", label="window centre")
    ax.finish("ΔX_OSKM, mm", "ΔY_OSKM, mm", grid=0.3)
    ax.legend(size=9.0, at=(W / 2, H - leg_h - 4))     # in the figure's bottom margin
    return fig.uri()


# --------------------------------------------------------------------------- report figures (issue 14)


def normalized_histogram(groups: dict[str, np.ndarray], fig_w: float = 4.2, bins: int = 50) -> str:
    """Histogram (density) of normalized residuals (residual / σ, dimensionless) per camera,
    with the N(0, 1) density drawn over it; |values| beyond 6 are counted in the legend (SVG)."""
    W, H = fig_w * DPI, fig_w * 0.8 * DPI
    edges = np.linspace(-6, 6, bins + 1)
    curves = []
    top = 0.0
    for name, v in groups.items():
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        out = int(np.sum(np.abs(v) > 6))
        cnt, _ = np.histogram(np.clip(v, -6, 6), bins=edges)
        dens = cnt / max(1, cnt.sum()) / np.diff(edges)
        top = max(top, float(dens.max()) if dens.size else 0.0)
        curves.append((dens, f"{name}: n={v.size}, std {v.std():.2f}" + (f", {out} beyond ±6" if out else "")))
    x = np.linspace(-6, 6, 300)
    g = np.exp(-x ** 2 / 2) / np.sqrt(2 * np.pi)
    top = max(top, float(g.max())) * 1.05
    fig = svg.SVG(W, H)
    ax = svg.Axes(fig, (67.0, 10.0, W - 67.0 - 10.0, H - 10.0 - 48.0), (-6.6, 6.6), (0.0, top))
    for k, (dens, label) in enumerate(curves):
        xs = np.repeat(edges, 2)
        ys = np.concatenate([[0.0], np.repeat(dens, 2), [0.0]])
        ax.plot(xs, ys, svg.CYCLE[k % len(svg.CYCLE)], 1.6, label=label)
    ax.plot(x, g, "k", 1.2, dash="5,3", label="N(0, 1)")
    ax.finish("residual / σ (dimensionless)", "density", grid=0.3)
    ax.legend("upper right", size=9.0)
    return fig.uri()


def pose_residuals(residuals: dict[str, np.ndarray], used: dict[str, bool], fig_w: float = 4.6) -> str:
    """Grouped bars of the per-pose GZU residual (dX, dY, dZ, |d|, mm); unused poses hatched (SVG)."""
    names = list(residuals)
    R = np.array([residuals[n] for n in names], float).reshape(-1, 3)
    W, H = fig_w * DPI, fig_w * 0.8 * DPI
    series = (("dX", R[:, 0]), ("dY", R[:, 1]), ("dZ", R[:, 2]), ("|d|", np.linalg.norm(R, axis=1)))
    w = 0.2
    vals = np.concatenate([v for _, v in series] + [np.zeros(1)])
    lo, hi = float(np.nanmin(vals)), float(np.nanmax(vals))
    pad = 0.05 * ((hi - lo) or 1.0)
    x0, x1 = -0.5, len(names) - 0.5
    fig = svg.SVG(W, H)
    ax = svg.Axes(fig, (72.0, 10.0, W - 72.0 - 10.0, H - 10.0 - 82.0), (x0 - 0.05 * (x1 - x0), x1 + 0.05 * (x1 - x0)),
                  (lo - pad if lo < 0 else 0.0, hi + pad))
    hatch = svg.hatch_pattern(fig)
    avoid = []
    for k, (lab, v) in enumerate(series):
        col = svg.CYCLE[k]
        for i, n in enumerate(names):
            xc = i + (k - 1.5) * w
            ax.rect(xc - w / 2, 0, xc + w / 2, float(v[i]), stroke=None, fill=col,
                    pattern=None if used.get(n, True) else hatch)
            avoid += [ax.px(xc, float(v[i])), ax.px(xc, float(v[i]) / 2)]
        ax.legend_items.append((lab, {"kind": "patch", "fill": col, "stroke": None}))
    ax.plot([ax.xlim[0], ax.xlim[1]], [0, 0], "k", 0.6)
    ax.finish("", "GZU residual, mm", grid=0.3, grid_axis="y", xticks=[(i, n) for i, n in enumerate(names)],
              xtick_rotate=45.0, tick_px=10.5)
    ax.legend("best", size=9.0, ncol=4, avoid=avoid)
    return fig.uri()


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
