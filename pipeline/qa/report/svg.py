"""A small SVG plotting layer for the report's figures: axes with ticks, labels and a grid,
lines, markers, bars, arrows, text, legends, embedded rasters and colour bars.

Why not matplotlib: a report's seven matplotlib figures cost about 2 s of CPU (their artists'
creation and ``savefig``), most of the report's time (BENCHMARKS.md, issue 22); the same
figures written as SVG text take a few milliseconds each, stay sharp at any zoom and need no
worker process. Rasters (DEM maps, photographs) are colour-mapped with numpy and encoded once
with OpenCV at display size, then placed in the SVG.

Coordinates: an :class:`Axes` maps data (x, y) to figure pixels (y down); ``ylim=(hi, lo)``
draws an image-style axis (y down). Sizes are CSS pixels; text sizes px (10 pt at 96 dpi ≈ 13 px).
"""

from __future__ import annotations

import base64
import math
import re
from collections.abc import Iterable, Sequence
from html import escape
from typing import Any
from urllib.parse import quote

import cv2
import numpy as np

from pipeline.qa.report.colormaps import lut

URI_SAFE = "/+=:;,.-_~!*()@$?"
"""Characters left as they are in an SVG's data URI (:meth:`SVG.uri`); the others are %-escaped."""

_SAFE = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789" + URI_SAFE
_UNSAFE = re.compile("[^" + re.escape(_SAFE) + "]")
_ESCAPES = {chr(c): f"%{c:02X}" for c in range(128) if chr(c) not in _SAFE}


def uri_escape(text: str) -> str:
    """``urllib.parse.quote(text, safe=URI_SAFE)``, 7× faster on an SVG whose rasters are long
    base64 runs (one regular expression over the text; quote looks up every character:
    40 ms per MB)."""
    return _UNSAFE.sub(lambda m: _ESCAPES.get(m.group()) or quote(m.group(), safe=""), text)


FONT = "DejaVu Sans, Verdana, Arial, sans-serif"
TICK_PX = 11.0
LABEL_PX = 12.0
TITLE_PX = 13.0
LEGEND_PX = 10.0

# matplotlib's tab10 (the default colour cycle) and the named colours the figures use
COLORS = {"tab:blue": "#1f77b4", "tab:orange": "#ff7f0e", "tab:green": "#2ca02c", "tab:red": "#d62728",
          "tab:purple": "#9467bd", "tab:brown": "#8c564b", "tab:pink": "#e377c2", "tab:gray": "#7f7f7f",
          "crimson": "#dc143c", "cyan": "#00ffff", "lime": "#00ff00", "magenta": "#ff00ff", "yellow": "#ffff00",
          "orange": "#ffa500", "red": "#ff0000", "k": "#000000", "w": "#ffffff"}
CYCLE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]


def color(c: str) -> str:
    return COLORS.get(c, c)


def num(v: float) -> str:
    """A coordinate as short SVG text (two decimals)."""
    return f"{v:.2f}".rstrip("0").rstrip(".") if math.isfinite(v) else "0"


def text_width(s: str, size: float) -> float:
    """Approximate width (px) of ``s`` in the sans-serif font at ``size`` px (DejaVu Sans' mean advance)."""
    return 0.56 * size * len(s)


def minus(s: str) -> str:
    """A number's text with the typographic minus (as matplotlib writes tick labels)."""
    return s.replace("-", "\u2212")


def nice_ticks(lo: float, hi: float, n: int = 6) -> tuple[np.ndarray, int]:
    """Round ticks (1, 2, 2.5, 5 × 10^k apart) within [lo, hi], at most ``n`` intervals between
    them (as matplotlib's ``MaxNLocator``), and the decimals their labels need."""
    lo, hi = min(lo, hi), max(lo, hi)
    span = hi - lo
    if not math.isfinite(span) or span <= 0:
        return np.array([lo]), 0
    raw = span / max(1, n)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = mag
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        step = m * mag
        if math.floor(hi / step + 1e-9) - math.ceil(lo / step - 1e-9) <= n:    # intervals between ticks inside
            break
    t0 = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(t0, hi + step * 1e-6, step)
    dec = max(0, -int(math.floor(math.log10(step) + 1e-9)))
    if abs(step / 10 ** -dec - round(step / 10 ** -dec)) > 1e-6:
        dec += 1
    return ticks, dec


def tick_label(v: float, dec: int) -> str:
    v = 0.0 if abs(v) < 1e-12 else v
    return minus(f"{v:.{dec}f}")


def png_uri(rgb: np.ndarray) -> str:
    """An RGB (or gray) uint8 raster as a PNG data URI (fast compression: level 1)."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def jpeg_uri(rgb: np.ndarray, quality: int = 80) -> str:
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def colorize(arr: np.ndarray, cmap: str, vmin: float, vmax: float, bad: tuple[int, int, int] = (232, 232, 232),
             colors: Sequence[str] | None = None) -> np.ndarray:
    """``arr`` (2-D) through a colour map as an RGB uint8 raster: matplotlib's normalization
    (``(v − vmin) / (vmax − vmin)``, clipped, 256 levels) or, with ``colors``, a listed map of
    ``len(colors)`` levels; NaN cells in ``bad``."""
    a = np.asarray(arr, np.float64)
    fin = np.isfinite(a)
    span = (vmax - vmin) if vmax > vmin else 1.0
    t = np.clip(np.where(fin, (a - vmin) / span, 0.0), 0.0, 1.0)
    if colors is not None:
        table = np.array([[int(c.lstrip("#")[i:i + 2], 16) for i in (0, 2, 4)] for c in colors], np.uint8)
        idx = np.minimum((t * len(colors)).astype(np.intp), len(colors) - 1)
    else:
        table = lut(cmap)
        idx = np.minimum((t * 256).astype(np.intp), 255)
    out = table[idx]
    out[~fin] = bad
    return out


class SVG:
    """A figure of ``w`` × ``h`` px; :meth:`uri` gives its data URI."""

    def __init__(self, w: float, h: float):
        self.w, self.h = float(w), float(h)
        self.defs: list[str] = []
        self.parts: list[str] = []
        self._ids = 0

    def uid(self, stem: str) -> str:
        self._ids += 1
        return f"{stem}{self._ids}"

    def add(self, s: str) -> None:
        self.parts.append(s)

    def text(self, x: float, y: float, s: str, size: float = LABEL_PX, anchor: str = "middle", color_: str = "#000",
             rotate: float = 0.0, baseline: str = "auto", weight: str = "normal", box: bool = False) -> None:
        """Text at figure px (``baseline``: auto, middle, hanging); ``box``: a white background."""
        tr = f' transform="rotate({num(rotate)} {num(x)} {num(y)})"' if rotate else ""
        dy = {"middle": 0.35 * size, "hanging": 0.8 * size}.get(baseline, 0.0)
        if box:
            w = text_width(s, size)
            x0 = x - {"middle": w / 2, "end": w}.get(anchor, 0.0)
            self.add(f'<rect x="{num(x0 - 2)}" y="{num(y + dy - 0.85 * size)}" width="{num(w + 4)}" '
                     f'height="{num(1.1 * size)}" fill="#fff" fill-opacity="0.7"{tr}/>')
        self.add(f'<text x="{num(x)}" y="{num(y + dy)}" font-size="{num(size)}" text-anchor="{anchor}" '
                 f'fill="{color(color_)}" font-weight="{weight}" xml:space="preserve"{tr}>{escape(s)}</text>')

    def line(self, x0: float, y0: float, x1: float, y1: float, stroke: str = "#000", width: float = 1.0,
             dash: str | None = None, opacity: float = 1.0) -> None:
        d = f' stroke-dasharray="{dash}"' if dash else ""
        o = f' stroke-opacity="{num(opacity)}"' if opacity < 1 else ""
        self.add(f'<line x1="{num(x0)}" y1="{num(y0)}" x2="{num(x1)}" y2="{num(y1)}" stroke="{color(stroke)}" '
                 f'stroke-width="{num(width)}"{d}{o}/>')

    def arrow(self, x0: float, y0: float, x1: float, y1: float, stroke: str = "#000", width: float = 1.2,
              head: float = 8.0, dash: str | None = None) -> None:
        """A line with an open head (matplotlib's ``->``) at (x1, y1), figure px."""
        self.line(x0, y0, x1, y1, stroke, width, dash)
        L = math.hypot(x1 - x0, y1 - y0)
        if L < 1e-6:
            return
        ux, uy = (x1 - x0) / L, (y1 - y0) / L
        h = min(head, 0.8 * L + 2)
        pts = [(x1 - h * ux + 0.45 * h * uy, y1 - h * uy - 0.45 * h * ux), (x1, y1),
               (x1 - h * ux - 0.45 * h * uy, y1 - h * uy + 0.45 * h * ux)]
        self.add(f'<polyline points="{" ".join(f"{num(a)},{num(b)}" for a, b in pts)}" fill="none" '
                 f'stroke="{color(stroke)}" stroke-width="{num(width)}"/>')

    def uri(self) -> str:
        body = "".join(self.parts)
        defs = f"<defs>{''.join(self.defs)}</defs>" if self.defs else ""
        doc = (f'<svg xmlns="http://www.w3.org/2000/svg" '
               f'width="{num(self.w)}" height="{num(self.h)}" viewBox="0 0 {num(self.w)} {num(self.h)}" '
               f'font-family="{FONT}"><rect width="100%" height="100%" fill="#fff"/>{defs}{body}</svg>')
        # percent-encoded, not base64: the rasters inside are base64 already (a second base64
        # would make them 4/3 larger again); only what a URL or an HTML attribute cannot hold is escaped
        return "data:image/svg+xml;charset=utf-8," + uri_escape(doc)


def marker_svg(x: float, y: float, kind: str, size: float, fill: str, edge: str | None = None) -> str:
    """One marker at figure px: ``o`` disc, ``x``, ``+``, ``*`` star, ``s`` square, ``.`` dot, ``O`` ring."""
    c = color(fill)
    r = size / 2
    if kind in ("o", "."):
        rr = r if kind == "o" else max(1.0, r)
        e = f' stroke="{color(edge)}" stroke-width="0.8"' if edge else ""
        return f'<circle cx="{num(x)}" cy="{num(y)}" r="{num(rr)}" fill="{c}"{e}/>'
    if kind == "O":
        return f'<circle cx="{num(x)}" cy="{num(y)}" r="{num(r)}" fill="none" stroke="{c}" stroke-width="1.2"/>'
    if kind == "s":
        e = f' stroke="{color(edge)}" stroke-width="0.8"' if edge else ""
        return f'<rect x="{num(x - r)}" y="{num(y - r)}" width="{num(size)}" height="{num(size)}" fill="{c}"{e}/>'
    if kind == "x":
        return (f'<path d="M{num(x - r)},{num(y - r)}L{num(x + r)},{num(y + r)}M{num(x - r)},{num(y + r)}'
                f'L{num(x + r)},{num(y - r)}" stroke="{c}" stroke-width="1.5" fill="none"/>')
    if kind == "+":
        return (f'<path d="M{num(x - r)},{num(y)}L{num(x + r)},{num(y)}M{num(x)},{num(y - r)}L{num(x)},{num(y + r)}" '
                f'stroke="{c}" stroke-width="1.5" fill="none"/>')
    if kind == "*":
        pts = []
        for k in range(10):
            a = -math.pi / 2 + k * math.pi / 5
            rr = r if k % 2 == 0 else r * 0.42
            pts.append(f"{num(x + rr * math.cos(a))},{num(y + rr * math.sin(a))}")
        e = color(edge) if edge else c
        return f'<polygon points="{" ".join(pts)}" fill="{c}" stroke="{e}" stroke-width="0.8"/>'
    raise ValueError(f"unknown marker {kind!r}")


class Axes:
    """A plotting area of ``box`` = (x, y, w, h) figure px over ``xlim`` × ``ylim`` (data);
    ``equal``: one data unit the same length on both axes (the box shrinks about its centre,
    as matplotlib's ``set_aspect('equal')``)."""

    def __init__(self, fig: SVG, box: tuple[float, float, float, float], xlim: tuple[float, float],
                 ylim: tuple[float, float], equal: bool = False):
        self.fig = fig
        x, y, w, h = box
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        dx = abs(self.xlim[1] - self.xlim[0]) or 1.0
        dy = abs(self.ylim[1] - self.ylim[0]) or 1.0
        if equal:
            s = min(w / dx, h / dy)
            nw, nh = dx * s, dy * s
            x, y, w, h = x + (w - nw) / 2, y + (h - nh) / 2, nw, nh
        self.x, self.y, self.w, self.h = x, y, w, h
        self.clip = fig.uid("c")
        fig.defs.append(f'<clipPath id="{self.clip}"><rect x="{num(x)}" y="{num(y)}" width="{num(w)}" '
                        f'height="{num(h)}"/></clipPath>')
        self.body: list[str] = []
        self.legend_items: list[tuple[str, dict]] = []

    # data → figure px
    def X(self, v: Any) -> Any:
        return self.x + (np.asarray(v, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * self.w

    def Y(self, v: Any) -> Any:
        return self.y + (self.ylim[1] - np.asarray(v, float)) / (self.ylim[1] - self.ylim[0]) * self.h

    def px(self, x: float, y: float) -> tuple[float, float]:
        return float(self.X(x)), float(self.Y(y))

    def scale(self) -> float:
        """Figure px per x data unit."""
        return self.w / (self.xlim[1] - self.xlim[0])

    def _label(self, label: str | None, kind: str, **style) -> None:
        if label:
            self.legend_items.append((label, {"kind": kind, **style}))

    def plot(self, xs: Iterable[float], ys: Iterable[float], stroke: str = "tab:blue", width: float = 1.5,
             dash: str | None = None, label: str | None = None, opacity: float = 1.0) -> None:
        X, Y = self.X(np.asarray(list(xs), float)), self.Y(np.asarray(list(ys), float))
        ok = np.isfinite(X) & np.isfinite(Y)
        pts = " ".join(f"{num(a)},{num(b)}" for a, b in zip(X[ok], Y[ok]))
        d = f' stroke-dasharray="{dash}"' if dash else ""
        o = f' stroke-opacity="{num(opacity)}"' if opacity < 1 else ""
        self.body.append(f'<polyline points="{pts}" fill="none" stroke="{color(stroke)}" '
                         f'stroke-width="{num(width)}"{d}{o} stroke-linejoin="round"/>')
        self._label(label, "line", stroke=stroke, width=width, dash=dash)

    def markers(self, xs: Iterable[float], ys: Iterable[float], kind: str = "o", size: float = 6.0,
                fill: str = "tab:blue", edge: str | None = None, label: str | None = None) -> None:
        X, Y = self.X(np.asarray(list(xs), float)), self.Y(np.asarray(list(ys), float))
        self.body.extend(marker_svg(float(a), float(b), kind, size, fill, edge)
                         for a, b in zip(np.atleast_1d(X), np.atleast_1d(Y)) if math.isfinite(a) and math.isfinite(b))
        self._label(label, "marker", marker=kind, size=size, fill=fill, edge=edge)

    def rect(self, x0: float, y0: float, x1: float, y1: float, stroke: str | None = "#000", fill: str = "none",
             width: float = 1.0, dash: str | None = None, opacity: float = 1.0, label: str | None = None,
             pattern: str | None = None) -> None:
        a, b = self.px(x0, y0)
        c, d = self.px(x1, y1)
        st = f' stroke="{color(stroke)}" stroke-width="{num(width)}"' if stroke else ""
        ds = f' stroke-dasharray="{dash}"' if dash else ""
        op = f' fill-opacity="{num(opacity)}"' if opacity < 1 else ""
        self.body.append(f'<rect x="{num(min(a, c))}" y="{num(min(b, d))}" width="{num(abs(c - a))}" '
                         f'height="{num(abs(d - b))}" fill="{color(fill)}"{op}{st}{ds}/>')
        if pattern:
            self.body.append(f'<rect x="{num(min(a, c))}" y="{num(min(b, d))}" width="{num(abs(c - a))}" '
                             f'height="{num(abs(d - b))}" fill="url(#{pattern})"/>')
        self._label(label, "patch", stroke=stroke, fill=fill, dash=dash, opacity=opacity)

    def ellipse(self, cx: float, cy: float, rx: float, ry: float, stroke: str = "#000", width: float = 1.2,
                dash: str | None = None, label: str | None = None) -> None:
        x, y = self.px(cx, cy)
        sx = self.w / abs(self.xlim[1] - self.xlim[0])
        sy = self.h / abs(self.ylim[1] - self.ylim[0])
        ds = f' stroke-dasharray="{dash}"' if dash else ""
        self.body.append(f'<ellipse cx="{num(x)}" cy="{num(y)}" rx="{num(rx * sx)}" ry="{num(ry * sy)}" fill="none" '
                         f'stroke="{color(stroke)}" stroke-width="{num(width)}"{ds}/>')
        self._label(label, "patch", stroke=stroke, fill="none", dash=dash, opacity=1.0)

    def polygon(self, xs: Any, ys: Any, fill: str, opacity: float = 1.0,
                label: str | None = None) -> None:
        X, Y = self.X(np.asarray(xs, float)), self.Y(np.asarray(ys, float))
        self.body.append(f'<polygon points="{" ".join(f"{num(a)},{num(b)}" for a, b in zip(X, Y))}" '
                         f'fill="{color(fill)}" fill-opacity="{num(opacity)}"/>')
        self._label(label, "patch", stroke=None, fill=fill, dash=None, opacity=opacity)

    def arrow(self, x0: float, y0: float, x1: float, y1: float, stroke: str = "#000", width: float = 1.2,
              head: float = 8.0, dash: str | None = None) -> None:
        """A data-space arrow (drawn inside the axes' clip)."""
        sub = SVG(0, 0)
        a, b = self.px(x0, y0)
        c, d = self.px(x1, y1)
        sub.arrow(a, b, c, d, stroke, width, head, dash)
        self.body.extend(sub.parts)

    def text(self, x: float, y: float, s: str, size: float = LEGEND_PX, anchor: str = "start", color_: str = "#000",
             baseline: str = "auto", box: bool = False, clip: bool = True) -> None:
        sub = SVG(0, 0)
        a, b = self.px(x, y)
        sub.text(a, b, s, size, anchor, color_, baseline=baseline, box=box)
        (self.body if clip else self.fig.parts).extend(sub.parts)

    def image(self, uri: str, extent: tuple[float, float, float, float], pixelated: bool = True) -> None:
        """A raster over ``extent`` = (x_left, x_right, y_bottom_edge_of_last_row, y_top_edge_of_row_0)
        in data units (as matplotlib's ``imshow(extent=...)``: the picture's first row at ``extent[3]``)."""
        a, b = self.px(extent[0], extent[3])
        c, d = self.px(extent[1], extent[2])
        style = ' style="image-rendering:pixelated"' if pixelated else ""
        tr = ""
        if c < a or d < b:     # flipped axes: mirror the picture
            sx, sy = (-1 if c < a else 1), (-1 if d < b else 1)
            tr = f' transform="translate({num(a + c if sx < 0 else 0)},{num(b + d if sy < 0 else 0)}) scale({sx},{sy})"'
        self.body.append(f'<image x="{num(min(a, c) if not tr else a)}" y="{num(min(b, d) if not tr else b)}" '
                         f'width="{num(abs(c - a))}" height="{num(abs(d - b))}" preserveAspectRatio="none" '
                         f'href="{uri}"{style}{tr}/>')

    def raw(self, s: str) -> None:
        self.body.append(s)

    def finish(self, xlabel: str = "", ylabel: str = "", title: str = "", grid: float = 0.0,
               xticks: Sequence[tuple[float, str]] | None = None, yticks: Sequence[tuple[float, str]] | None = None,
               tick_px: float = TICK_PX, label_px: float = LABEL_PX, title_px: float = TITLE_PX,
               xtick_rotate: float = 0.0, grid_axis: str = "both", facecolor: str | None = None) -> None:
        """The axes' frame, ticks, tick labels, axis labels, title and grid, and its drawn content (clipped)."""
        f = self.fig
        if facecolor:
            f.add(f'<rect x="{num(self.x)}" y="{num(self.y)}" width="{num(self.w)}" height="{num(self.h)}" '
                  f'fill="{facecolor}"/>')
        if xticks is None:
            t, dec = nice_ticks(*self.xlim, n=max(2, min(9, int(self.w / 42))))
            xticks = [(v, tick_label(v, dec)) for v in t]
        if yticks is None:
            t, dec = nice_ticks(*self.ylim, n=max(2, min(8, int(self.h / 40))))
            yticks = [(v, tick_label(v, dec)) for v in t]
        lox, hix = sorted(self.xlim)
        loy, hiy = sorted(self.ylim)
        eps = 1e-9 * max(1.0, hix - lox, hiy - loy)
        xticks = [(v, s) for v, s in xticks if lox - eps <= v <= hix + eps]
        yticks = [(v, s) for v, s in yticks if loy - eps <= v <= hiy + eps]
        if grid > 0:
            if grid_axis in ("both", "x"):
                for v, _ in xticks:
                    X = float(self.X(v))
                    f.add(f'<line x1="{num(X)}" y1="{num(self.y)}" x2="{num(X)}" y2="{num(self.y + self.h)}" '
                          f'stroke="#b0b0b0" stroke-opacity="{num(grid)}" stroke-width="0.8"/>')
            if grid_axis in ("both", "y"):
                for v, _ in yticks:
                    Y = float(self.Y(v))
                    f.add(f'<line x1="{num(self.x)}" y1="{num(Y)}" x2="{num(self.x + self.w)}" y2="{num(Y)}" '
                          f'stroke="#b0b0b0" stroke-opacity="{num(grid)}" stroke-width="0.8"/>')
        f.add(f'<g clip-path="url(#{self.clip})">{"".join(self.body)}</g>')
        f.add(f'<rect x="{num(self.x)}" y="{num(self.y)}" width="{num(self.w)}" height="{num(self.h)}" '
              f'fill="none" stroke="#000" stroke-width="0.8"/>')
        yb = self.y + self.h
        for v, s in xticks:
            X = float(self.X(v))
            f.line(X, yb, X, yb + 3.5, width=0.8)
            if xtick_rotate:
                f.text(X, yb + 6, s, tick_px, "end", rotate=-xtick_rotate, baseline="hanging")
            else:
                f.text(X, yb + 5, s, tick_px, "middle", baseline="hanging")
        wmax = 0.0
        for v, s in yticks:
            Y = float(self.Y(v))
            f.line(self.x - 3.5, Y, self.x, Y, width=0.8)
            f.text(self.x - 5, Y, s, tick_px, "end", baseline="middle")
            wmax = max(wmax, text_width(s, tick_px))
        if xlabel:
            off = (max((text_width(s, tick_px) for _, s in xticks), default=0) * 0.75 + 10 if xtick_rotate
                   else tick_px + 8)
            f.text(self.x + self.w / 2, yb + off, xlabel, label_px, "middle", baseline="hanging")
        if ylabel:
            X = self.x - wmax - 10
            f.text(X, self.y + self.h / 2, ylabel, label_px, "middle", rotate=-90.0)
        if title:
            lines = title.split("\n")
            for k, ln in enumerate(lines):
                f.text(self.x + self.w / 2, self.y - 6 - (len(lines) - 1 - k) * 1.2 * title_px, ln, title_px, "middle")

    def legend(self, loc: str = "upper right", size: float = LEGEND_PX, ncol: int = 1,
               items: list[tuple[str, dict]] | None = None, at: tuple[float, float] | None = None,
               alpha: float = 0.8, avoid: Sequence[tuple[float, float]] = ()) -> None:
        """The labelled artists' legend in a corner of the axes (``loc``; ``best``: the corner
        holding the fewest of the figure-px points ``avoid``), or centred at figure px ``at``
        (x centre, y top)."""
        legend(self.fig, self.legend_items if items is None else items, self, loc, size, ncol, at, alpha, avoid)


def _legend_key(x: float, y: float, st: dict, size: float) -> str:
    kind = st["kind"]
    if kind == "line":
        d = f' stroke-dasharray="{st["dash"]}"' if st.get("dash") else ""
        return (f'<line x1="{num(x)}" y1="{num(y)}" x2="{num(x + 2 * size)}" y2="{num(y)}" '
                f'stroke="{color(st["stroke"])}" stroke-width="{num(min(st.get("width", 1.5), 3))}"{d}/>')
    if kind == "marker":
        return marker_svg(x + size, y, st["marker"], min(st["size"], 1.2 * size), st["fill"], st.get("edge"))
    fill = color(st.get("fill") or "none")
    op = f' fill-opacity="{num(max(st.get("opacity", 1.0), 0.25))}"' if fill != "none" else ""
    stroke = f' stroke="{color(st["stroke"])}"' if st.get("stroke") else ""
    d = f' stroke-dasharray="{st["dash"]}"' if st.get("dash") else ""
    pat = f'<rect x="{num(x)}" y="{num(y - 0.45 * size)}" width="{num(2 * size)}" height="{num(0.9 * size)}" ' \
          f'fill="url(#{st["pattern"]})"/>' if st.get("pattern") else ""
    return (f'<rect x="{num(x)}" y="{num(y - 0.45 * size)}" width="{num(2 * size)}" height="{num(0.9 * size)}" '
            f'fill="{fill}"{op}{stroke}{d}/>' + pat)


def legend(fig: SVG, items: list[tuple[str, dict]], ax: Axes | None, loc: str = "upper right",
           size: float = LEGEND_PX, ncol: int = 1, at: tuple[float, float] | None = None, alpha: float = 0.8,
           avoid: Sequence[tuple[float, float]] = ()) -> None:
    """A legend box: one key and label per item, ``ncol`` columns (see :meth:`Axes.legend`)."""
    if not items:
        return
    nrow = math.ceil(len(items) / ncol)
    colw = [max(text_width(lab, size) for lab, _ in items[c * nrow:(c + 1) * nrow]) + 3.2 * size
            for c in range(ncol)]
    w = sum(colw) + 0.8 * size
    h = nrow * 1.45 * size + 0.6 * size
    if at is not None:
        x0, y0 = at[0] - w / 2, at[1]
    else:
        assert ax is not None
        pad = 6.0

        def corner(where: str) -> tuple[float, float]:
            return ((ax.x + pad if "left" in where else (ax.x + ax.w - w - pad if "right" in where
                                                         else ax.x + (ax.w - w) / 2)),
                    ax.y + pad if "upper" in where else ax.y + ax.h - h - pad)

        if loc == "best":
            def inside(c: tuple[float, float]) -> int:
                return sum(1 for px, py in avoid if c[0] <= px <= c[0] + w and c[1] <= py <= c[1] + h)

            loc = min(("upper right", "upper left", "lower left", "lower right"), key=lambda k: inside(corner(k)))
        x0, y0 = corner(loc)
    parts = [f'<rect x="{num(x0)}" y="{num(y0)}" width="{num(w)}" height="{num(h)}" rx="3" fill="#fff" '
             f'fill-opacity="{num(alpha)}" stroke="#cccccc" stroke-width="0.8"/>']
    for k, (lab, st) in enumerate(items):
        c, r = divmod(k, nrow)
        x = x0 + 0.4 * size + sum(colw[:c])
        y = y0 + 0.3 * size + (r + 0.5) * 1.45 * size
        parts.append(_legend_key(x, y, st, size))
        parts.append(f'<text x="{num(x + 2.6 * size)}" y="{num(y + 0.35 * size)}" font-size="{num(size)}">'
                     f'{escape(lab)}</text>')
    fig.add("".join(parts))


def hatch_pattern(fig: SVG, stroke: str = "#000") -> str:
    """A ``//`` hatch (as matplotlib's ``hatch="//"``), its pattern id."""
    pid = fig.uid("h")
    fig.defs.append(f'<pattern id="{pid}" width="6" height="6" patternUnits="userSpaceOnUse" '
                    f'patternTransform="rotate(45)"><line x1="0" y1="0" x2="0" y2="6" stroke="{stroke}" '
                    f'stroke-width="1.2"/></pattern>')
    return pid


def colorbar(fig: SVG, ax: Axes, cmap: str | None, vmin: float, vmax: float, label: str | None,
             ticks: Sequence[str] | None = None, colors: Sequence[str] | None = None, width: float = 12.0,
             gap: float = 10.0) -> float:
    """A vertical colour bar right of ``ax`` (its height ×0.9, centred), tick labels and ``label``
    right of it; with ``ticks`` (and ``colors``, a listed map) one named tick per level. Returns
    the x (figure px) where its labels end."""
    h = 0.9 * ax.h
    x = ax.x + ax.w + gap
    y = ax.y + (ax.h - h) / 2
    if colors is not None:
        n = len(colors)
        for k, c in enumerate(colors):
            yy = y + h - (k + 1) * h / n
            fig.add(f'<rect x="{num(x)}" y="{num(yy)}" width="{num(width)}" height="{num(h / n + 0.3)}" fill="{c}"/>')
        levels = [(y + h - (k + 0.5) * h / n, s) for k, s in enumerate(ticks or [])]
    else:
        grad = lut(cmap or "viridis")[::-1][:, None, :]
        fig.add(f'<image x="{num(x)}" y="{num(y)}" width="{num(width)}" height="{num(h)}" preserveAspectRatio="none" '
                f'href="{png_uri(np.ascontiguousarray(grad))}"/>')
        t, dec = nice_ticks(vmin, vmax, n=max(3, min(8, int(h / 35))))
        span = (vmax - vmin) or 1.0
        levels = [(y + h - (v - vmin) / span * h, tick_label(v, dec)) for v in t]
    fig.add(f'<rect x="{num(x)}" y="{num(y)}" width="{num(width)}" height="{num(h)}" fill="none" stroke="#000" '
            f'stroke-width="0.8"/>')
    wmax = 0.0
    for yy, s in levels:
        fig.line(x + width, yy, x + width + 3, yy, width=0.8)
        fig.text(x + width + 5, yy, s, TICK_PX - 1.5, "start", baseline="middle")
        wmax = max(wmax, text_width(s, TICK_PX - 1.5))
    end = x + width + 5 + wmax
    if label:
        fig.text(end + 6, y + h / 2, label, LABEL_PX - 1.5, "middle", rotate=-90.0, baseline="hanging")
        end += 6 + LABEL_PX
    return end
