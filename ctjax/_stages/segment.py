"""Automatic hierarchical region segmentation (docs/method.md §3): recursive deterministic 2-means.

Pure NumPy and float64: the tree is discrete (no gradient flows through it), and determinism is
part of the contract: same input, same regions, every run.
"""

from __future__ import annotations

import numpy as np
import trimesh

from .._base.errors import InputError


def features(rest: np.ndarray, tris: np.ndarray, displacements: np.ndarray, lam: float) -> np.ndarray:
    """Per-triangle features ``[λ x_i1, λ x_i2, λ x_i3, d¹_i1, d¹_i2, d¹_i3, …, d^M_i3]``: ``(T, 9 + 9M)``.

    ``rest``: ``(V, 3)``; ``displacements``: ``(M, V, 3)`` (fine − rest by default)."""
    geo = lam * rest[tris].reshape(len(tris), 9)
    mov = displacements[:, tris].reshape(displacements.shape[0], len(tris), 9)
    return np.concatenate([geo] + list(mov), axis=1)


def two_means(p: np.ndarray, max_iter: int = 10_000) -> np.ndarray:
    """Deterministic 2-means of the rows of ``p`` (``(n, d)``); labels ``(n,)`` in {0, 1}.

    Seeds: ``c0`` is the point farthest from the centroid, ``c1`` the point farthest from ``c0``
    (lowest index on ties). Lloyd iterations until the labels stop changing; a point joins cluster 1
    only when strictly closer to ``c1``. A cluster whose points are all equal stays whole."""
    n = len(p)
    if n < 2 or np.all(p == p[0]):
        return np.zeros(n, np.int64)
    c0 = p[np.argmax(((p - p.mean(0)) ** 2).sum(1))]
    c1 = p[np.argmax(((p - c0) ** 2).sum(1))]
    labels = None
    for _ in range(max_iter):
        new = (((p - c1) ** 2).sum(1) < ((p - c0) ** 2).sum(1)).astype(np.int64)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        if (labels == 0).any():
            c0 = p[labels == 0].mean(0)
        if (labels == 1).any():
            c1 = p[labels == 1].mean(0)
    return labels


def segment(rest: np.ndarray, tris: np.ndarray, displacements: np.ndarray, levels: int = 4,
            lambdas=(1.0, 2.0, 3.0, 4.0)) -> tuple[np.ndarray, list[np.ndarray]]:
    """Split the triangles recursively, ``levels`` times, with geometry weight ``lambdas[l]`` at level l.

    Returns ``(regions, per_level)``: ``regions`` ``(T,)`` ids ``0..R-1`` (R = 2**levels when every
    split succeeds on a connected mesh), and the ids after each level (for pictures of the tree).
    Region ids are the binary codes ``code ← 2·code + label`` relabelled in increasing order. On a
    mesh of several connected components, each final region is split by component, so that no
    region spans parts that do not touch (a tooth and the lip)."""
    if levels < 0:
        raise InputError(f"levels must be >= 0, got {levels}")
    if len(lambdas) < levels:
        raise InputError(f"lambdas has {len(lambdas)} values, but levels = {levels} needs one per level")
    rest = np.asarray(rest, np.float64)
    displacements = np.asarray(displacements, np.float64)
    code = np.zeros(len(tris), np.int64)
    per_level = []
    for lvl in range(levels):
        p_all = features(rest, tris, displacements, float(lambdas[lvl]))
        new = 2 * code
        for c in np.unique(code):
            idx = np.flatnonzero(code == c)
            new[idx] += two_means(p_all[idx])
        code = new
        per_level.append(np.unique(code, return_inverse=True)[1].astype(np.int32))
    comp = trimesh.graph.connected_component_labels(trimesh.geometry.faces_to_edges(np.asarray(tris)),
                                                   node_count=len(rest))[np.asarray(tris)[:, 0]]
    regions = np.unique(code * (int(comp.max()) + 1) + comp, return_inverse=True)[1].astype(np.int32)
    return regions, per_level
