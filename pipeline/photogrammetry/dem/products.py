"""Products on the DEM grid: sampling, the cells projected into a camera, the orthoimage, the
textured mesh, statistics.
"""


from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.photogrammetry.dem.cells import bilinear_nan
from pipeline.photogrammetry.dem.grid import DemGrid
from pipeline.photogrammetry.geometry import Camera, Transform

# --------------------------------------------------------------------------- sampling, products


def sample_dem(grid: DemGrid, z: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear height of the DEM at OSKM (x, y) (N,), mm; NaN where a neighbour is NaN or
    the point is outside the grid."""
    col = (np.asarray(x, float) - grid.x0) / grid.cell_mm
    row = (np.asarray(y, float) - grid.y0) / grid.cell_mm
    zz = np.pad(z.astype(float), 1, constant_values=np.nan)
    val, _ = bilinear_nan(zz, col + 1, row + 1)
    return val


def project_cells(grid: DemGrid, z: np.ndarray, cam: Camera, oskm_to_cam: Transform) -> np.ndarray:
    """(rows, cols, 2) pixel of every cell centre's surface point in a camera (NaN for NaN cells)."""
    X, Y = grid.centers()
    P = np.stack([X, Y, z], -1).reshape(-1, 3)
    uv = np.full((P.shape[0], 2), np.nan)
    ok = np.isfinite(P[:, 2])
    Pc = oskm_to_cam.apply(P[ok])
    front = Pc[:, 2] > 1e-6
    uv_ok = np.full((ok.sum(), 2), np.nan)
    uv_ok[front] = cam.project_cam(Pc[front])
    uv[ok] = uv_ok
    return uv.reshape(grid.rows, grid.cols, 2)


def orthoimage(grid: DemGrid, z: np.ndarray, img: np.ndarray, cam: Camera, oskm_to_cam: Transform) -> np.ndarray:
    """Orthoimage on the DEM grid: the image (H, W, [0, 1]) sampled bilinearly at each cell
    centre's projection; (rows, cols) float32 in [0, 1], NaN for NaN or unseen cells.
    Row 0 has the smallest Y (as the DEM)."""
    uv = project_cells(grid, z, cam, oskm_to_cam).astype(np.float32)
    H, W = img.shape
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    val = cv2.remap(np.asarray(img, np.float32), np.nan_to_num(uv[..., 0], nan=-1),
                    np.nan_to_num(uv[..., 1], nan=-1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(inside, val, np.nan).astype(np.float32)


@dataclass(frozen=True)
class GridMesh:
    """A triangle mesh of the DEM (the attribute names of an open3d TriangleMesh's, as arrays).

    Attributes
    ----------
    vertices : (N, 3) float64
        mm, OSKM.
    triangles : (M, 3) int32
        Vertex indices, counter-clockwise seen from +Z.
    vertex_colors : (N, 3) float64
        Gray in [0, 1], three times.
    vertex_normals : (N, 3) float64
        Unit normals: the area-weighted sum of the normals of the triangles at the vertex.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_colors: np.ndarray
    vertex_normals: np.ndarray

    def triangle_normals(self) -> np.ndarray:
        """(M, 3) unit normal of each triangle."""
        n = _triangle_cross(self.vertices, self.triangles)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _triangle_cross(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(M, 3) (b − a) × (c − a) of each triangle: twice its area along its normal."""
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return np.cross(b - a, c - a)


def grid_mesh(grid: DemGrid, z: np.ndarray, gray: np.ndarray, max_jump_mm: float) -> GridMesh:
    """A triangle mesh of the DEM: a vertex at every known cell centre, two triangles per
    grid square whose corners are known (or one, when three are), none across a height
    jump larger than ``max_jump_mm`` (so the mesh is cropped to the data and has no skirt
    down occlusion edges); vertex colours from ``gray`` ((rows, cols), [0, 1]).

    Returns
    -------
    GridMesh
        mm, OSKM; only the vertices of some triangle, with vertex normals.
    """
    X, Y = grid.centers()
    known = np.isfinite(z)
    vid = -np.ones(grid.shape, np.int64)
    vid[known] = np.arange(int(known.sum()))
    V = np.stack([X[known], Y[known], z[known]], 1)
    g = np.nan_to_num(gray[known], nan=0.0)
    C = np.repeat(np.clip(g, 0, 1)[:, None], 3, 1)
    a, b = vid[:-1, :-1], vid[:-1, 1:]
    c, d = vid[1:, :-1], vid[1:, 1:]
    za, zb, zc, zd = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]

    def whole(i, j, k, zi, zj, zk) -> np.ndarray:
        """Triangle corners all known and within ``max_jump_mm`` of each other."""
        with np.errstate(invalid="ignore"):
            span = np.fmax(np.fmax(zi, zj), zk) - np.fmin(np.fmin(zi, zj), zk)
        return (i >= 0) & (j >= 0) & (k >= 0) & (span <= max_jump_mm)

    # a square (a b / c d) splits into (a, b, d) + (a, d, c); with a corner missing, the
    # triangle of the other three is kept when it is whole
    abd, adc = whole(a, b, d, za, zb, zd), whole(a, d, c, za, zd, zc)
    abc = (d < 0) & whole(a, b, c, za, zb, zc)
    bdc = (a < 0) & whole(b, d, c, zb, zd, zc)
    T = np.concatenate([np.stack([a[abd], b[abd], d[abd]], 1), np.stack([a[adc], d[adc], c[adc]], 1),
                        np.stack([a[abc], b[abc], c[abc]], 1),
                        np.stack([b[bdc], d[bdc], c[bdc]], 1)]).astype(np.int32)
    # all counter-clockwise seen from +Z (normals up): a = (x, y), b = (x+1, y), c = (x, y+1)
    used = np.zeros(len(V), bool)
    used[T.ravel()] = True
    new_id = np.cumsum(used) - 1                 # unreferenced vertices dropped, the others renumbered
    V, C, T = V[used], C[used], new_id[T].astype(np.int32)
    N = np.zeros_like(V)
    cross = _triangle_cross(V, T)
    for k in range(3):
        np.add.at(N, T[:, k], cross)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    return GridMesh(V, T, C, N)


def finite_stats(values: np.ndarray) -> dict[str, float]:
    """mean, RMS, max |·|, and |·| percentiles 50/90/95/99 of the finite values (NaN when none)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": math.nan, "rms": math.nan, "max_abs": math.nan, "p50_abs": math.nan,
                "p90_abs": math.nan, "p95_abs": math.nan, "p99_abs": math.nan}
    a = np.abs(v)
    p = np.percentile(a, [50, 90, 95, 99])
    return {"n": int(v.size), "mean": float(v.mean()), "rms": float(np.sqrt(np.mean(v * v))),
            "max_abs": float(a.max()), "p50_abs": float(p[0]), "p90_abs": float(p[1]),
            "p95_abs": float(p[2]), "p99_abs": float(p[3])}
