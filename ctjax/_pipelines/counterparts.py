"""Whole heads across topologies: each part of the source finds its counterpart in the target.

A head is one mesh of many connected components (skin, gums, 32 teeth, eyeballs, lashes, ...). The
markers pin the main surface; every other source component is found in the target by itself
(docs/heads.md, "Parts across topologies"):

1. **Carry** (:func:`carry`): components are visited in the order of the source's attachment tree
   (the nearest to a placed component, relative to its size, first; the marked components are
   placed from the start). A component is moved by the affine map that best takes its
   neighbourhood (the ``k`` placed vertices nearest to each of its vertices, counted with
   multiplicity) from the source's rest to where that neighbourhood was put (the skin's
   correspondence, or an already registered part), kept near a similarity where the neighbourhood
   is flat.
2. **Match** (:func:`match_level`): the components of one tree level are assigned one-to-one
   (Hungarian, ``scipy.optimize.linear_sum_assignment``) to the unclaimed target components they
   overlap: the cost is the larger of the two RMS nearest-vertex distances (carried source to target
   and target to carried source) over the target component's size; a pair above ``max_cost`` is no
   match. Where a component's part names occur in the target's names, only target components
   sharing one are candidates. A component left over that lies on a target component of its own
   part name (one of sixteen teeth that the character has as one mesh) joins it
   (:func:`join_level`).
3. **Register** (:func:`register_affine`): an affine ICP from the carried position: each step fits
   the affine map taking the carried vertices to their closest points on the target component and,
   the other way, the target's vertices to the carried part (both directions, so a part cannot
   shrink onto a piece of its counterpart), lightly pulled towards the identity. The
   correspondence then pulls the registered part onto the target with the closest valid points, as
   the skin is pulled (:mod:`ctjax._pipelines.correspond`).

Everything here is NumPy/SciPy on the host; nothing is differentiated.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .._geometry.closest import closest_point_on_triangles

__all__ = ["Part", "attachment_levels", "carry", "component_names", "join_level", "match_level", "register_affine"]

MAX_COST = 0.3  # RMS distance / target component size above which two components are not counterparts
K_CARRY = 16


class Part(NamedTuple):
    """One connected component: its vertex ids, triangle ids and the set of part names it carries."""

    vertices: np.ndarray
    triangles: np.ndarray
    names: frozenset


def split_components(tris: np.ndarray, comp: np.ndarray, n_c: int, labels) -> list[Part]:
    """The components as :class:`Part` (``labels`` ``(V,)`` names or ``None``)."""
    tri_comp = comp[tris[:, 0]]
    v_order, t_order = np.argsort(comp, kind="stable"), np.argsort(tri_comp, kind="stable")
    v_split = np.split(v_order, np.cumsum(np.bincount(comp, minlength=n_c))[:-1])
    t_split = np.split(t_order, np.cumsum(np.bincount(tri_comp, minlength=n_c))[:-1])
    return [Part(v, t, frozenset() if labels is None else frozenset(np.unique(labels[v]).tolist()))
            for v, t in zip(v_split, t_split)]


def component_names(parts: list[Part], labels) -> list[str]:
    """A name per component for messages: its most common part name with a running number when the
    name has several components (``teeth #3``), else ``component N``."""
    if labels is None:
        return [f"component {i}" for i in range(len(parts))]
    first = []
    for p in parts:
        u, cnt = np.unique(labels[p.vertices], return_counts=True)
        first.append(str(u[np.argmax(cnt)]) if len(u) else "")
    seen: dict[str, int] = {}
    total = {n: first.count(n) for n in first}
    out = []
    for i, n in enumerate(first):
        if not n:
            out.append(f"component {i}")
            continue
        seen[n] = seen.get(n, 0) + 1
        out.append(n if total[n] == 1 else f"{n} #{seen[n]}")
    return out


def _size(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0


def attachment_levels(rest: np.ndarray, parts: list[Part], placed: np.ndarray) -> list[list[int]]:
    """The components not in ``placed`` ``(C,)`` bool, level by level of the attachment tree grown from
    the placed ones: repeatedly the unplaced component nearest to a placed one (closest vertex gap /
    its bounding-box diagonal) joins one level above the component it is nearest to."""
    n_c = len(parts)
    sizes = np.array([max(_size(rest[p.vertices]), 1e-12) for p in parts])
    trees = [cKDTree(rest[p.vertices]) for p in parts]
    gap = np.full((n_c, n_c), np.inf)
    for u in range(n_c):
        for j in range(u + 1, n_c):
            small, big = (u, j) if len(parts[u].vertices) <= len(parts[j].vertices) else (j, u)
            gap[u, j] = gap[j, u] = trees[big].query(rest[parts[small].vertices])[0].min()
    level = np.where(placed, 0, -1)
    for _ in range(int((~placed).sum())):
        done = level >= 0
        rel = np.where(done[None, :] & ~done[:, None], gap / sizes[:, None], np.inf)
        u, j = np.unravel_index(np.argmin(rel), rel.shape)
        level[u] = level[j] + 1
    return [list(np.flatnonzero(level == lv)) for lv in range(1, int(level.max(initial=0)) + 1)]


def fit_affine(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None, *, toward: str = "similarity",
               reg: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """``(A (3, 3), b (3,))`` minimising ``Σ w ‖A x + b − y‖² + λ ‖A − A₀‖²_F``, ``λ = reg · tr(XᵀWX)/3``:
    ``A₀`` is the best similarity (Umeyama; ``toward="similarity"``) or the identity (``"identity"``),
    so a flat or tiny neighbourhood cannot squash the part along its normal."""
    w = np.ones(len(x)) if w is None else np.asarray(w, np.float64)
    w = w / w.sum()
    xc, yc = w @ x, w @ y
    xd, yd = x - xc, y - yc
    sxx = (xd * w[:, None]).T @ xd
    syx = (yd * w[:, None]).T @ xd
    if toward == "identity":
        a0 = np.eye(3)
    else:
        u, s, vt = np.linalg.svd(syx)
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
        scale = float(np.trace(np.diag(s) @ d) / max(np.trace(sxx), 1e-300))
        a0 = scale * (u @ d @ vt)
    lam = reg * np.trace(sxx) / 3.0
    a = (syx + lam * a0) @ np.linalg.inv(sxx + lam * np.eye(3))
    return a, yc - a @ xc


def carry(rest: np.ndarray, part: Part, placed_ids: np.ndarray, placed_at: np.ndarray, k: int = K_CARRY) -> np.ndarray:
    """The part's vertices ``(n, 3)`` moved by the affine map of its neighbourhood: the ``k`` placed
    vertices (``placed_ids`` in ``rest``, now at ``placed_at``) nearest to each of its vertices."""
    k = int(min(k, len(placed_ids)))
    _, near = cKDTree(rest[placed_ids]).query(rest[part.vertices], k=k)
    ids, count = np.unique(np.asarray(near).reshape(-1), return_counts=True)
    a, b = fit_affine(rest[placed_ids[ids]], placed_at[ids], count.astype(np.float64))
    return rest[part.vertices] @ a.T + b


def overlap_cost(points: np.ndarray, target_points: np.ndarray, target_tree: cKDTree) -> float:
    """The larger of the RMS nearest-vertex distances, ``points`` to the target and back, over the
    target component's size."""
    d1 = target_tree.query(points)[0]
    d2 = cKDTree(points).query(target_points)[0]
    return float(max(np.sqrt(np.mean(d1**2)), np.sqrt(np.mean(d2**2))) / max(_size(target_points), 1e-12))


def match_level(carried: dict[int, np.ndarray], source_parts: list[Part], target: np.ndarray,
                target_parts: list[Part], free: np.ndarray, target_names: frozenset,
                max_cost: float = MAX_COST) -> dict[int, tuple[int, float]]:
    """One-to-one assignment of the carried source components (id → positions) to the unclaimed
    (``free`` ``(Ct,)`` bool) target components: ``{source component: (target component, cost)}`` for
    the pairs at or below ``max_cost`` (module docstring)."""
    src_ids = list(carried)
    cand = np.flatnonzero(free)
    if not src_ids or not cand.size:
        return {}
    centres = np.array([target[target_parts[t].vertices].mean(0) for t in cand])
    sizes = np.array([_size(target[target_parts[t].vertices]) for t in cand])
    cost = np.full((len(src_ids), len(cand)), np.inf)
    trees: dict[int, cKDTree] = {}
    for i, s in enumerate(src_ids):
        pts = carried[s]
        named = source_parts[s].names & target_names
        near = np.linalg.norm(centres - pts.mean(0), axis=1) <= sizes + _size(pts)
        for j in np.flatnonzero(near):
            t = int(cand[j])
            if named and not (source_parts[s].names & target_parts[t].names):
                continue
            if t not in trees:
                trees[t] = cKDTree(target[target_parts[t].vertices])
            cost[i, j] = overlap_cost(pts, target[target_parts[t].vertices], trees[t])
    big = 1e6
    rows, cols = linear_sum_assignment(np.where(cost <= max_cost, cost, big))
    return {int(src_ids[r]): (int(cand[c]), float(cost[r, c])) for r, c in zip(rows, cols) if cost[r, c] <= max_cost}


def join_level(carried: dict[int, np.ndarray], source_parts: list[Part], target: np.ndarray, target_tris: np.ndarray,
               target_parts: list[Part], allowed: np.ndarray,
               max_cost: float = MAX_COST) -> dict[int, tuple[int, float]]:
    """Source components left unmatched by :func:`match_level` that are one piece of a target
    component sharing one of their part names (sixteen teeth that the character has as one mesh):
    ``{source component: (target component, cost)}``, the cost the RMS distance of the carried
    vertices to that component's surface over their own size, at most ``max_cost`` (``allowed``
    ``(Ct,)``: the target components that may take them). Without names nothing is joined."""
    out = {}
    for s, pts in carried.items():
        if not source_parts[s].names:
            continue
        size = max(_size(pts), 1e-12)
        best = None
        for t in np.flatnonzero(allowed):
            if not (source_parts[s].names & target_parts[int(t)].names):
                continue
            tri_pts = target[target_tris[target_parts[int(t)].triangles]]
            fi, fb = _closest_on(pts, tri_pts, cKDTree(tri_pts.mean(1)), 8)
            d = np.sqrt(np.mean(np.sum((np.einsum("nk,nkc->nc", fb, tri_pts[fi]) - pts) ** 2, 1))) / size
            if d <= max_cost and (best is None or d < best[1]):
                best = (int(t), float(d))
        if best is not None:
            out[int(s)] = best
    return out


def _mean_edge(verts: np.ndarray, tris: np.ndarray) -> float:
    p = verts[tris]
    return float(np.mean(np.linalg.norm(p - p[:, [1, 2, 0]], axis=2)))


def _closest_on(points: np.ndarray, tri_pts: np.ndarray, tree: cKDTree, k: int):
    """Closest points of ``points`` on the triangles ``tri_pts`` ``(T, 3, 3)`` (``tree``: their
    centroids; ``k`` candidates): the triangle ids ``(N,)`` and barycentric weights ``(N, 3)``."""
    kk = int(min(k, len(tri_pts)))
    _, cand = tree.query(points, k=kk)
    cand = np.asarray(cand).reshape(len(points), kk)
    q, bary = closest_point_on_triangles(points[:, None, :], tri_pts[cand])
    best = np.argmin(np.sum((q - points[:, None]) ** 2, -1), axis=1)
    rows = np.arange(len(points))
    return cand[rows, best], bary[rows, best]


def register_affine(points: np.ndarray, tris: np.ndarray, target: np.ndarray, target_tris: np.ndarray, *,
                    iterations: int = 30, k: int = 8, tol: float = 1e-7, reg: float = 1e-3,
                    both_ways: bool = True) -> tuple[np.ndarray, int]:
    """Affine ICP of the part ``(points (n, 3), tris)`` onto the surface ``(target, target_tris)``
    (module docstring): each step, the part's vertices to their closest points on the target, and the
    target's vertices back to the part: to its nearest vertex where the part is at least as fine as
    the target (which also pulls along the surface, where the two overlap), else to the closest point
    on its surface (as barycentric weights on its triangles, so that the affine map moves it).
    ``both_ways=False``: the part's vertices to the target only (a part that is one piece of its
    counterpart, :func:`join_level`). Returns the registered points and the steps taken."""
    tri_pts = target[target_tris]
    tree = cKDTree(tri_pts.mean(1))
    t_pts = target[np.unique(target_tris)]
    size = max(_size(t_pts), 1e-12)
    by_vertex = _mean_edge(points, tris) <= _mean_edge(target, target_tris)
    x = points.copy()
    w = np.concatenate([np.full(len(points), 1.0 / len(points)), np.full(len(t_pts), 1.0 / len(t_pts))])
    steps = 0
    for steps in range(1, iterations + 1):
        fi, fb = _closest_on(x, tri_pts, tree, k)
        q = np.einsum("nk,nkc->nc", fb, tri_pts[fi])
        if not both_ways:  # a piece of its counterpart may slide along it: kept near its carried shape
            a, b = fit_affine(points, q, None, toward="identity", reg=max(reg, 1.0))
        else:
            if by_vertex:
                back = points[cKDTree(x).query(t_pts)[1]]
            else:
                bi, bb = _closest_on(t_pts, x[tris], cKDTree(x[tris].mean(1)), k)
                back = np.einsum("nk,nkc->nc", bb, points[tris[bi]])
            a, b = fit_affine(np.concatenate([points, back]), np.concatenate([q, t_pts]), w, toward="identity",
                              reg=reg)
        new = points @ a.T + b
        moved = float(np.abs(new - x).max())
        x = new
        if moved < tol * size:
            break
    return x, steps
