"""Albedo functions ("prints") of the objects: boards, arm marks, GZU top, plain surfaces.

An albedo function takes hit points ``P`` (N, 3) and unit normals ``N`` (N, 3),
both in the world frame (OSKM, mm), and returns the albedo (N,) in [0, 1].
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

__all__ = [
    "Albedo",
    "Constant",
    "Marker",
    "PlanarPrint",
    "GzuTop",
    "GzuPainted",
    "marker_bits",
    "marker_uv_to_bits",
    "bilinear",
]


class Albedo(Protocol):
    """Albedo of an object at world points (N, 3) with normals (N, 3) -> (N,)."""

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Constant:
    """Uniform albedo."""

    value: float

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        return np.full(len(P), self.value)


def marker_bits(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker's cells (n, n) bool, True = white, incl. a one-cell black border.

    Exactly ``cv2.aruco.generateImageMarker(dict, id, n, borderBits=1)`` with
    one pixel per cell.
    """
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    return img > 127


@dataclass(frozen=True)
class Marker:
    """An ArUco marker on a print, in the print's (u, v) plane coordinates (mm).

    ``rotation_deg`` turns the marker about its centre from +u towards +v; the
    marker image's columns run along the (rotated) u axis, its rows along −v.
    """

    center: tuple[float, float]
    size_mm: float
    bits: np.ndarray
    rotation_deg: float = 0.0


def marker_uv_to_bits(m: Marker, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Look up marker cells at print coordinates (N,), mm.

    Returns
    -------
    inside : (N,) bool, the point lies on the marker square
    white : (N,) bool, the cell there is white (meaningful where ``inside``)
    """
    a = np.radians(m.rotation_deg)
    du = u - m.center[0]
    dv = v - m.center[1]
    xm = np.cos(a) * du + np.sin(a) * dv
    ym = -np.sin(a) * du + np.cos(a) * dv
    n = m.bits.shape[0]
    col = np.floor((xm / m.size_mm + 0.5) * n).astype(np.int64)
    row = np.floor((0.5 - ym / m.size_mm) * n).astype(np.int64)
    inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    white = np.zeros(len(u), bool)
    white[inside] = m.bits[row[inside], col[inside]]
    return inside, white


@dataclass(frozen=True)
class PlanarPrint:
    """Printing on one face of a solid: white, black dot grid, ArUco markers.

    Parameters
    ----------
    origin, u_axis, v_axis : (3,) arrays, world frame
        The face's point (u=0, v=0) and unit axes; the printed side faces u × v.
    size_mm : (2,) extent along u and v
    dots : optional (first_u, first_v, pitch, count_u, count_v, radius) of a dot grid
    markers : ArUco markers on the face
    white, black : albedo of paper and ink
    other : albedo of the rest of the solid (sides, back)
    """

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    size_mm: tuple[float, float]
    dots: tuple[float, float, float, int, int, float] | None = None
    markers: tuple[Marker, ...] = ()
    white: float = 0.85
    black: float = 0.04
    other: float = 0.5
    normal: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = np.cross(self.u_axis, self.v_axis)
        object.__setattr__(self, "normal", n / np.linalg.norm(n))

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        d = P - self.origin
        u = d @ self.u_axis
        v = d @ self.v_axis
        w = d @ self.normal
        front = (np.abs(w) < 0.05) & (N @ self.normal > 0.9)
        front &= (u >= 0) & (u <= self.size_mm[0]) & (v >= 0) & (v <= self.size_mm[1])
        out = np.full(len(P), self.other)
        out[front] = self.white
        uf, vf = u[front], v[front]
        val = np.full(len(uf), self.white)
        if self.dots is not None:
            fu, fv, pitch, cu, cv, rad = self.dots
            i = np.clip(np.rint((uf - fu) / pitch), 0, cu - 1)
            j = np.clip(np.rint((vf - fv) / pitch), 0, cv - 1)
            r2 = (uf - fu - i * pitch) ** 2 + (vf - fv - j * pitch) ** 2
            val[r2 <= rad * rad] = self.black
        for m in self.markers:
            inside, white = marker_uv_to_bits(m, uf, vf)
            val[inside] = np.where(white[inside], self.white, self.black)
        out[front] = val
        return out


@dataclass(frozen=True)
class GzuTop:
    """The GZU: textured top face (a fixed random pattern in PSKM), plain elsewhere.

    Parameters
    ----------
    world_to_pskm_R, world_to_pskm_t : rotation (3, 3) and translation (3,) of OSKM -> PSKM
    top_z : PSKM z of the top face, mm
    texture : (H, W) float array, albedo over the top face, rows along +y, columns along +x
    x0, y0, cell : PSKM x, y of texel [0, 0]'s centre and the texel size, mm
    other : albedo of the sides and bottom
    """

    world_to_pskm_R: np.ndarray
    world_to_pskm_t: np.ndarray
    top_z: float
    texture: np.ndarray
    x0: float
    y0: float
    cell: float
    other: float = 0.45

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        Q = P @ self.world_to_pskm_R.T + self.world_to_pskm_t
        nz = N @ self.world_to_pskm_R[2]
        top = (np.abs(Q[:, 2] - self.top_z) < 0.05) & (nz > 0.9)
        out = np.full(len(P), self.other)
        if np.any(top):
            out[top] = bilinear(self.texture, (Q[top, 0] - self.x0) / self.cell, (Q[top, 1] - self.y0) / self.cell)
        return out


@dataclass(frozen=True)
class GzuPainted:
    """A GZU box without a fine texture: plain faces, with either a coarse checker on the side
    faces (``pattern="checker_side"``: 2 rows over the height, 4 columns across each face) or
    a few painted stripes across the top and the sides (``pattern="stripes"``).

    Parameters
    ----------
    world_to_pskm_R, world_to_pskm_t : rotation (3, 3) and translation (3,) of OSKM -> PSKM
    center : (3,) PSKM centre of the box (x, y) and its bottom height (z), mm
    size : (3,) box extent along PSKM X, Y, Z, mm
    pattern : "checker_side", "stripes" or "sectors" (``n_sectors`` plain sectors on the top
        face, alternately dark and light, their edges straight through the axis; the side checker)
    """

    world_to_pskm_R: np.ndarray
    world_to_pskm_t: np.ndarray
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    pattern: str
    top: float = 0.6
    other: float = 0.5
    dark: float = 0.15
    light: float = 0.75
    n_sectors: int = 4

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        Q = P @ self.world_to_pskm_R.T + self.world_to_pskm_t
        n = N @ self.world_to_pskm_R.T
        x, y, z = Q[:, 0] - self.center[0], Q[:, 1] - self.center[1], Q[:, 2] - self.center[2]
        gx, gy, hz = self.size
        top = n[:, 2] > 0.9
        side = np.abs(n[:, 2]) < 0.1
        out = np.full(len(P), self.other)
        out[top] = self.top
        if self.pattern == "sectors":
            k = np.floor((np.arctan2(y, x) + np.pi + 0.3) / (2 * np.pi / self.n_sectors)).astype(int)
            out[top] = np.where(k[top] % 2 == 1, self.light, self.dark)
        if self.pattern in ("checker_side", "sectors"):
            xface = np.abs(n[:, 0]) > np.abs(n[:, 1])
            s = np.where(xface, (y + gy / 2) / (gy / 4), (x + gx / 2) / (gx / 4))
            row = np.floor(np.clip(z / (hz / 2), 0, 1.999))
            col = np.floor(np.clip(s, 0, 3.999))
            out[side] = np.where((row + col)[side] % 2 == 1, self.light, self.dark)
        else:
            a = np.radians(30.0)
            d = x * np.cos(a) + y * np.sin(a)
            paint = np.zeros(len(P), bool)
            for c in (-28.0, 4.0, 26.0):
                paint |= np.abs(d - c) < 3.0
            out[paint & (top | side)] = self.dark
        return out


@dataclass(frozen=True)
class BoxTexture:
    """A fine random texture on every face of a box fixed to the arm (a bracket): each face
    samples the texture in its own two in-plane PSKM coordinates.

    Parameters
    ----------
    world_to_pskm_R, world_to_pskm_t : rotation (3, 3) and translation (3,) of OSKM -> PSKM
    texture : (H, W) float array, albedo; texel [0, 0] at PSKM coordinate ``origin`` on each axis pair
    origin : float, mm
    cell : texel size, mm
    """

    world_to_pskm_R: np.ndarray
    world_to_pskm_t: np.ndarray
    texture: np.ndarray
    origin: float
    cell: float

    def __call__(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        Q = P @ self.world_to_pskm_R.T + self.world_to_pskm_t
        n = np.abs(N @ self.world_to_pskm_R.T)
        ax = np.argmax(n, axis=1)
        u = np.where(ax == 0, Q[:, 1], Q[:, 0])
        v = np.where(ax == 2, Q[:, 1], Q[:, 2])
        return bilinear(self.texture, (u - self.origin) / self.cell, (v - self.origin) / self.cell)


def bilinear(tex: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a float32 texture (H, W) at fractional (col, row) (N,), edge-clamped.

    Uses ``cv2.remap`` (multi-threaded; interpolation weights quantised to 1/32 texel).
    """
    n = len(col)
    if n == 0:
        return np.zeros(0)
    w = 4096
    m = -(-n // w)
    mx = np.zeros(m * w, np.float32)
    my = np.zeros(m * w, np.float32)
    mx[:n] = col
    my[:n] = row
    out = cv2.remap(np.ascontiguousarray(tex, np.float32), mx.reshape(m, w), my.reshape(m, w),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n].astype(np.float64)
