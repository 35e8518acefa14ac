"""Closest points on triangle meshes, vertex normals and connected components (NumPy, host side).

Used by the cross-topology correspondence (:mod:`ctjax._pipelines.correspond`) and the matching of a
head's parts (:mod:`ctjax._pipelines.counterparts`)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
from scipy.spatial import cKDTree

__all__ = ["closest_point_on_triangles", "closest_valid_points", "components", "vertex_normals"]


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) (zero for an unused vertex)."""
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # |n| = 2 area
    out = np.zeros_like(verts)
    for c in range(3):
        out[:, c] = np.bincount(tris.reshape(-1), weights=np.repeat(n[:, c], 3), minlength=len(verts))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


def closest_point_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of triangle ``tri`` ``(..., 3, 3)`` (rows = corners) to ``p`` ``(..., 3)``.

    Returns ``(q (..., 3), barycentric (..., 3))``. Ericson's region tests (Real-Time Collision
    Detection §5.1.5), vectorised: the first region that holds wins (A, B, AB, C, AC, BC, inside), so
    the assignments below go in reverse order. Triangles are non-degenerate (checked by the callers)."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac = b - a, c - a
    dot = lambda u, v: np.einsum("...i,...i->...", u, v)  # noqa: E731
    ap, bp, cp = p - a, p - b, p - c
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(num, den):
        return num / np.where(den != 0, den, 1.0)

    den = va + vb + vc
    v, w = safe(vb, den), safe(vc, den)
    bary = np.stack([1.0 - v - w, v, w], -1)
    regions = []
    t = safe(d4 - d3, (d4 - d3) + (d5 - d6))  # BC
    regions.append(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([0 * t, 1 - t, t], -1)))
    t = safe(d2, d2 - d6)  # AC
    regions.append(((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, 0 * t, t], -1)))
    one, zero = np.ones_like(d1), np.zeros_like(d1)
    regions.append(((d6 >= 0) & (d5 <= d6), np.stack([zero, zero, one], -1)))  # C
    t = safe(d1, d1 - d3)  # AB
    regions.append(((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t, t, 0 * t], -1)))
    regions.append(((d3 >= 0) & (d4 <= d3), np.stack([zero, one, zero], -1)))  # B
    regions.append(((d1 <= 0) & (d2 <= 0), np.stack([one, zero, zero], -1)))  # A
    for mask, value in regions:
        bary = np.where(mask[..., None], value, bary)
    q = np.einsum("...k,...kc->...c", bary, tri)
    return q, bary


def closest_valid_points(points: np.ndarray, normals: np.ndarray, verts: np.ndarray, tris: np.ndarray,
                         face_normals: np.ndarray, tree: cKDTree, k: int):
    """For each point, the nearest point of the surface ``(verts, tris)`` on a triangle whose normal is
    within 90° of the point's normal, among the ``k`` triangles with the nearest centroids (``tree``).

    Returns ``(q (N, 3), triangle (N,), barycentric (N, 3), valid (N,) bool)``; where no candidate is
    valid, ``q`` is the nearest candidate's point and ``valid`` is False."""
    k = int(min(k, len(tris)))
    _, cand = tree.query(points, k=k)
    cand = np.asarray(cand).reshape(len(points), k)
    q, bary = closest_point_on_triangles(points[:, None, :], verts[tris[cand]])
    dist2 = np.sum((q - points[:, None, :]) ** 2, axis=-1)
    ok = np.einsum("nkc,nc->nk", face_normals[cand], normals) > 0.0
    score = np.where(ok, dist2, np.inf)
    valid = ok.any(axis=1)
    j = np.where(valid, np.argmin(score, axis=1), np.argmin(dist2, axis=1))
    rows = np.arange(len(points))
    return q[rows, j], cand[rows, j], bary[rows, j], valid


def components(tris: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertices through triangle edges: ``(count, labels (V,))``."""
    e = tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return csgraph.connected_components(g, directed=False)
