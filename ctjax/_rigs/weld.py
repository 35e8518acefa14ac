"""Welding: coincident vertices that an exporter split (UV seams, hard edges, flat shading) made one.

A glTF exporter writes one vertex per distinct (position, normal, UV) combination, so a flat-shaded
cube comes out as 24 vertices instead of 8, and as a triangle soup its deformation solve is
singular. :func:`weld_map` finds the copies of one vertex and numbers the welded vertices; the
writer expands the map again, so the file keeps its own layout.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["WELD_TOLERANCE", "weld_map"]

#: Weld distance relative to the diagonal of the mesh's bounding box. float32 storage rounds
#: coordinates to ~6e-8 relative, so true copies agree far closer than this, while the closest
#: distinct vertices of a sculpted head (ICT: 0.0058 cm of a 40 cm head, 1.5e-4) stay apart.
WELD_TOLERANCE = 1e-6


def weld_map(rest: Float[np.ndarray, "F 3"], shapes: Float[np.ndarray, "N F 3"], used: Bool[np.ndarray, " F"],
             tolerance: float = WELD_TOLERANCE) -> tuple[Int[np.ndarray, " F"], int]:
    """Number the welded vertices of one part.

    Two vertices are copies when their rest positions *and* their offsets in every shape agree
    within ``tolerance * diag`` (``diag``: the rest bounding box's diagonal); copies of copies are
    one vertex. Coincident vertices that move apart in some shape (lips that touch at rest) stay
    two vertices.

    Args:
        rest: ``(F, 3)`` the file's vertices.
        shapes: ``(N, F, 3)`` their positions or offsets in the N shapes (compared between copies).
        used: ``(F,)`` which vertices a face uses; a group of copies none of which is used is dropped.
        tolerance: the weld distance relative to the bounding-box diagonal.

    Returns:
        ``(index, W)``: ``(F,)`` int64, each file vertex's welded vertex in ``[0, W)``, or -1 for a
        dropped one. Welded vertices are numbered in the order of their first file vertex, so a
        file without copies maps to ``0..W-1`` in order.
    """
    n = len(rest)
    diag = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0))) if n else 0.0
    radius = tolerance * diag
    pairs = _candidate_pairs(rest, radius) if n and radius > 0 else np.zeros((0, 2), np.int64)
    for shape in shapes:  # one shape at a time, pruning: no (N, pairs, 3) temporaries
        if not len(pairs):
            break
        pairs = pairs[np.abs(shape[pairs[:, 0]] - shape[pairs[:, 1]]).max(axis=1) <= radius]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    keep = np.zeros(label.max() + 1 if n else 0, dtype=bool)
    keep[label[used]] = True
    _, first = np.unique(label, return_index=True)  # the first file vertex of each group
    order = first[keep[label[first]]]  # kept groups, numbered by their first vertex
    number = np.full(len(keep), -1, dtype=np.int64)
    number[label[np.sort(order)]] = np.arange(len(order))
    return number[label], len(order)


def _candidate_pairs(rest: np.ndarray, radius: float) -> np.ndarray:
    """Vertex pairs whose rest positions are within ``radius``: the exact copies of one position
    paired with each other (every pair in a group of up to :data:`_ALL_PAIRS` copies, so that
    copies of a vertex on a spot that another vertex shares, the lids on an eye, still pair when
    that vertex moves apart in a shape; in larger groups each copy with the next _ALL_PAIRS - 1),
    and the first vertices of near (not equal) positions paired by a KD-tree."""
    _, first, group = np.unique(rest, axis=0, return_index=True, return_inverse=True)
    group = group.ravel()
    order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    exact = [np.stack([order[:-k], order[k:]], axis=1)[sorted_group[:-k] == sorted_group[k:]]
             for k in range(1, min(_ALL_PAIRS, len(rest)))]
    near = cKDTree(rest[first]).query_pairs(radius, output_type="ndarray")
    return np.concatenate([*exact, first[near].reshape(-1, 2)]).astype(np.int64)


#: Exact copies of one position are paired all with all in groups up to this size (a flat-shaded
#: vertex has one copy per face around it, about 6).
_ALL_PAIRS = 16


def overshared_vertices(polygons: Int[np.ndarray, "P K"]) -> Int[np.ndarray, " M"]:
    """The vertices of edges that more than two polygons share (``(P, K)`` rows, -1 padded)."""
    p = np.asarray(polygons, dtype=np.int64)
    nxt = np.concatenate([p[:, 1:], p[:, :1]], axis=1)
    nxt = np.where(nxt >= 0, nxt, p[:, :1])
    valid = p >= 0
    a, b = np.minimum(p, nxt)[valid], np.maximum(p, nxt)[valid]
    edges, count = np.unique(np.stack([a, b], 1), axis=0, return_counts=True)
    return np.unique(edges[count > 2])


def unweld(index: Int[np.ndarray, " F"], welded: Int[np.ndarray, " M"]) -> tuple[Int[np.ndarray, " F"], int]:
    """Undo the welds of the welded vertices ``welded``: each of their file copies is a vertex again.

    Used where welding joined two surfaces that only touch (an edge of three or more faces); the
    numbering stays in the order of first file vertex.
    """
    label = index.copy()
    split = np.isin(index, welded) & (index >= 0)
    label[split] = index.max() + 1 + np.arange(split.sum())
    kept = label >= 0
    _, first, inverse = np.unique(label[kept], return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    out = np.full(len(index), -1, dtype=np.int64)
    out[kept] = rank[inverse]
    return out, len(first)
