"""The lunar-like working area: a height field (relief, craters, rocks) and its regolith albedo.

The surface is a triangulated height field over OSKM X/Y on a tensor grid:
fine cells (``fine_cell_mm``) over the working area, coarse cells around it
out to the far background. Heights are OSKM Z, mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from .config import Blob, TerrainCfg
from .meshes import Mesh
from .prints import bilinear

__all__ = ["Terrain", "build_terrain"]


@dataclass(frozen=True)
class Feature:
    """A crater or rock: centre (x, y), semi-axes (a, b), orientation, height/depth, mm."""

    x: float
    y: float
    a: float
    b: float
    angle: float
    h: float


@dataclass(frozen=True)
class Terrain:
    """The working area.

    Attributes
    ----------
    xs : (nx,) node X coordinates, mm, OSKM, increasing
    ys : (ny,) node Y coordinates, mm, OSKM, increasing
    Z : (ny, nx) node heights, mm, OSKM
    tex_fine : (H, W) albedo over the fine region, texel size ``fine_cell``
    tex_coarse : (H2, W2) albedo over the whole extent, texel size ``coarse_cell``
    """

    xs: np.ndarray
    ys: np.ndarray
    Z: np.ndarray
    tex_fine: np.ndarray
    fine_origin: tuple[float, float]
    fine_cell: float
    tex_coarse: np.ndarray
    coarse_origin: tuple[float, float]
    coarse_cell: float
    fine_box: tuple[float, float, float, float]

    def mesh(self) -> Mesh:
        """Triangulated height field with smooth vertex normals."""
        X, Y = np.meshgrid(self.xs, self.ys)
        V = np.stack([X, Y, self.Z], -1).reshape(-1, 3)
        nx = len(self.xs)
        ny = len(self.ys)
        i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
        T = np.concatenate([np.stack([i, i + 1, i + nx + 1], 1), np.stack([i, i + nx + 1, i + nx], 1)])
        gy, gx = np.gradient(self.Z, self.ys, self.xs)
        N = np.stack([-gx, -gy, np.ones_like(gx)], -1).reshape(-1, 3)
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        return Mesh(V, T, N)

    def albedo(self, P: np.ndarray, N: np.ndarray) -> np.ndarray:
        """Regolith albedo at world points (N, 3): fine texture inside the work area, coarse outside."""
        x, y = P[:, 0], P[:, 1]
        out = bilinear(self.tex_coarse, (x - self.coarse_origin[0]) / self.coarse_cell,
                       (y - self.coarse_origin[1]) / self.coarse_cell)
        x0, x1, y0, y1 = self.fine_box
        inside = (x > x0) & (x < x1) & (y > y0) & (y < y1)
        if np.any(inside):
            out[inside] = bilinear(self.tex_fine, (x[inside] - self.fine_origin[0]) / self.fine_cell,
                                   (y[inside] - self.fine_origin[1]) / self.fine_cell)
        return out


def _axis_nodes(lo: float, f0: float, f1: float, hi: float, fine: float, coarse: float) -> np.ndarray:
    """1-D node coordinates: coarse on [lo, f0], fine on [f0, f1], coarse on [f1, hi]."""
    left = np.arange(f0 - coarse, lo - coarse, -coarse)[::-1]
    mid = f0 + fine * np.arange(int(round((f1 - f0) / fine)) + 1)
    right = np.arange(mid[-1] + coarse, hi + coarse, coarse)
    return np.concatenate([left, mid, right])


def _noise_sampler(rng: np.random.Generator, extent: tuple[float, float, float, float], cell: float):
    """A smooth random field (cubic spline through N(0,1) values on a ``cell`` grid) as a function."""
    x0, x1, y0, y1 = extent
    nx = int(np.ceil((x1 - x0) / cell)) + 4
    ny = int(np.ceil((y1 - y0) / cell)) + 4
    grid = rng.standard_normal((ny, nx))
    coef = ndimage.spline_filter(grid, order=3, mode="mirror")

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c = (x - x0) / cell + 1.5
        r = (y - y0) / cell + 1.5
        return ndimage.map_coordinates(coef, [r.ravel(), c.ravel()], order=3, prefilter=False,
                                       mode="mirror").reshape(np.shape(x))

    return f


def _noise_image(rng: np.random.Generator, shape: tuple[int, int], texel: float, cell: float) -> np.ndarray:
    """(H, W) float32 smooth noise (unit-ish sd) with correlation length ``cell`` on ``texel`` pixels."""
    H, W = shape
    if cell <= texel * 1.5:
        return rng.standard_normal((H, W)).astype(np.float32)
    gh = int(np.ceil(H * texel / cell)) + 3
    gw = int(np.ceil(W * texel / cell)) + 3
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (int(round(gw * cell / texel)), int(round(gh * cell / texel))),
                     interpolation=cv2.INTER_CUBIC)
    return big[:H, :W] / 0.75


def _features(rng: np.random.Generator, n: int, box: tuple[float, float, float, float],
              radius: tuple[float, float], ratio: float) -> list[Feature]:
    """Random craters or rocks: log-uniform sizes, mildly elliptic, uniform over ``box``."""
    x0, x1, y0, y1 = box
    out = []
    for _ in range(n):
        r = float(np.exp(rng.uniform(np.log(radius[0]), np.log(radius[1]))))
        e = rng.uniform(0.7, 1.0)
        out.append(Feature(float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)), r, r * e,
                           float(rng.uniform(0, np.pi)), r * ratio * float(rng.uniform(0.6, 1.2))))
    return out


def _local(f: Feature, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Normalised elliptic radius of points (x, y) about a feature."""
    c, s = np.cos(f.angle), np.sin(f.angle)
    dx, dy = x - f.x, y - f.y
    return np.hypot((c * dx + s * dy) / f.a, (-s * dx + c * dy) / f.b)


def _crater(f: Feature, rho: np.ndarray) -> np.ndarray:
    """Bowl with a raised rim; depth ``f.h`` below the rim, mm."""
    bowl = np.where(rho < 1, f.h * (rho**2 - 1), 0.0)
    rim = 0.3 * f.h * np.exp(-(((rho - 1) / 0.3) ** 2))
    return bowl + rim


def _rock(f: Feature, rho: np.ndarray, burial: float = 0.25) -> np.ndarray:
    """Partly buried ellipsoidal cap, height ``f.h``, mm."""
    cap = np.sqrt(np.clip(1 - rho**2 * (1 - burial**2), 0, None))
    return f.h * np.clip((cap - burial) / (1 - burial), 0, None)


def build_terrain(cfg: TerrainCfg, rng: np.random.Generator, blobs: list[Blob] = ()) -> Terrain:
    """Make the height field and the albedo textures from the seed's terrain stream."""
    ext = (cfg.extent_x_mm[0], cfg.extent_x_mm[1], cfg.extent_y_mm[0], cfg.extent_y_mm[1])
    fine_box = (cfg.fine_x_mm[0], cfg.fine_x_mm[1], cfg.fine_y_mm[0], cfg.fine_y_mm[1])
    xs = _axis_nodes(ext[0], fine_box[0], fine_box[1], ext[1], cfg.fine_cell_mm, cfg.coarse_cell_mm)
    ys = _axis_nodes(ext[2], fine_box[2], fine_box[3], ext[3], cfg.fine_cell_mm, cfg.coarse_cell_mm)
    X, Y = np.meshgrid(xs, ys)
    Z = np.full(X.shape, cfg.base_z_mm)
    for cell, amp in cfg.relief_octaves:
        Z += amp * _noise_sampler(rng, ext, cell)(X, Y)
    craters = _features(rng, cfg.craters, fine_box, cfg.crater_radius_mm, cfg.crater_depth_ratio)
    rocks = _features(rng, cfg.rocks, fine_box, cfg.rock_radius_mm, cfg.rock_height_ratio)
    for f in craters:
        win = (np.abs(X - f.x) < 2 * f.a) & (np.abs(Y - f.y) < 2 * f.a)
        Z[win] += _crater(f, _local(f, X[win], Y[win]))
    for f in rocks:
        win = (np.abs(X - f.x) < 1.1 * f.a) & (np.abs(Y - f.y) < 1.1 * f.a)
        Z[win] += _rock(f, _local(f, X[win], Y[win]))

    # albedo: coarse over the extent, fine over the working area (+ rocks, blobs)
    cc = cfg.coarse_texture_cell_mm
    shape_c = (int((ext[3] - ext[2]) / cc) + 2, int((ext[1] - ext[0]) / cc) + 2)
    tc = np.zeros(shape_c, np.float32)
    fc = cfg.texture_cell_mm
    shape_f = (int((fine_box[3] - fine_box[2]) / fc) + 2, int((fine_box[1] - fine_box[0]) / fc) + 2)
    tf = np.zeros(shape_f, np.float32)
    for cell, amp in cfg.albedo_octaves:
        if cell >= 2 * cc:
            tc += amp * _noise_image(rng, shape_c, cc, cell)
            big = _noise_image(rng, shape_f, fc, cell)  # independent but same statistics
            tf += amp * big
        else:
            tf += amp * _noise_image(rng, shape_f, fc, cell)
    # coarse texture: average detail energy is lost; keep the same mean
    tex_c = cfg.albedo_mean * np.exp(tc)
    tex_f = cfg.albedo_mean * np.exp(tf)
    FX, FY = np.meshgrid(fine_box[0] + fc * np.arange(shape_f[1]), fine_box[2] + fc * np.arange(shape_f[0]))
    for f in rocks:
        win = (np.abs(FX - f.x) < 1.1 * f.a) & (np.abs(FY - f.y) < 1.1 * f.a)
        rho = _local(f, FX[win], FY[win])
        tex_f[win] = np.where(rho < 1, tex_f[win] * 1.35 + 0.04, tex_f[win])
    for f in craters:
        win = (np.abs(FX - f.x) < 2 * f.a) & (np.abs(FY - f.y) < 2 * f.a)
        rho = _local(f, FX[win], FY[win])
        tex_f[win] *= 1 + 0.15 * np.exp(-(((rho - 1) / 0.25) ** 2))
    for b in blobs:
        d2 = (FX - b.center_oskm_mm[0]) ** 2 + (FY - b.center_oskm_mm[1]) ** 2
        tex_f[d2 <= b.radius_mm**2] = b.albedo
    tex_c = np.clip(tex_c, 0.03, 0.95).astype(np.float32)
    tex_f = np.clip(tex_f, 0.03, 0.95).astype(np.float32)
    return Terrain(xs, ys, Z, tex_f, (fine_box[0], fine_box[2]), fc, tex_c, (ext[0], ext[2]), cc, fine_box)
