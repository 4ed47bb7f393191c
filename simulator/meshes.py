"""Triangle meshes of simple solids (boxes, cylinders) as numpy arrays.

Vertices are (N, 3) float64 arrays in mm in whatever frame the caller uses;
triangles are (M, 3) int arrays wound so that face normals point outwards.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Mesh", "box", "cylinder", "transform_mesh"]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Parameters
    ----------
    V : (N, 3) float array, mm
    T : (M, 3) int array, vertex indices, outward (counter-clockwise) winding
    normals : (N, 3) float array or None
        Per-vertex normals for smooth shading (else face normals are used).
    """

    V: np.ndarray
    T: np.ndarray
    normals: np.ndarray | None = None


def _orient_outward(V: np.ndarray, T: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Flip triangles of a convex solid so that their normals point away from ``centre``."""
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    n = np.cross(b - a, c - a)
    out = np.einsum("ij,ij->i", n, (a + b + c) / 3 - centre) < 0
    T = T.copy()
    T[out] = T[out][:, [0, 2, 1]]
    return T


def box(center: np.ndarray, R: np.ndarray, size: np.ndarray) -> Mesh:
    """Oriented box.

    Parameters
    ----------
    center : (3,) box centre, mm
    R : (3, 3) rotation whose columns are the box axes in the output frame
    size : (3,) full extents along the box axes, mm
    """
    h = np.asarray(size, float) / 2
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    V = (s * h) @ np.asarray(R, float).T + np.asarray(center, float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    T = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
    return Mesh(V, _orient_outward(V, T, np.asarray(center, float)))


def cylinder(p0: np.ndarray, p1: np.ndarray, radius: float, segments: int = 48) -> Mesh:
    """Closed cylinder of ``radius`` (mm) with its axis from ``p0`` to ``p1`` (3,), mm."""
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    a = p1 - p0
    a /= np.linalg.norm(a)
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    V = np.concatenate([p0 + ring, p1 + ring, [p0, p1]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    c0, c1 = 2 * segments, 2 * segments + 1
    T = np.concatenate([
        np.stack([k, k1, segments + k1], 1),
        np.stack([k, segments + k1, segments + k], 1),
        np.stack([np.full(segments, c0), k1, k], 1),
        np.stack([np.full(segments, c1), segments + k, segments + k1], 1),
    ])
    return Mesh(V, _orient_outward(V, T, (p0 + p1) / 2))


def transform_mesh(mesh: Mesh, R: np.ndarray, t: np.ndarray) -> Mesh:
    """Apply ``X' = R X + t`` to a mesh (normals rotated too)."""
    V = mesh.V @ np.asarray(R, float).T + np.asarray(t, float)
    N = None if mesh.normals is None else mesh.normals @ np.asarray(R, float).T
    return Mesh(V, mesh.T, N)
