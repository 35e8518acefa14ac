"""Floating parts: meshes of several connected components (docs/heads.md).

The vertex system is block-diagonal over the connected components, so each is solved on its own. A
component with an anchor in an input is held by it. A component without one is determined by its
gradients up to a translation: it is solved with one gauge anchor (its :attr:`Topology.gauges`
vertex, held at the start ``x0``), and its translation is then set by :func:`place_floating`:

- with an :class:`Attachment` (built from the rest mesh by :func:`attachment`): component ``c`` is
  attached to the nearest vertices ``a`` of a component placed before it. Where it *rides* that
  surface it moves away from the start ``x0`` as the surface does (``t_c = mean (x_a − x0_a) −
  mean (x_p − x0_p)`` over its attachment pairs); where it does not, it keeps the start's motion
  (its centroid the start's). Per vertex the two are blended by ``w = ride_c × near_v``: ``ride_c``
  from the source's motion in the input (1 − (slip between ``p`` and ``a`` / the part's own motion
  there)², at least 0), ``near_v`` from the rest (1 for a part that shares no position with
  the surface; for one that does, falling linearly from 1 at the shared vertices to 0 at its vertex
  farthest from them). Component after component in the order of the attachment tree (the root,
  the largest component, by its centroid as below). A part that shares positions with the surface
  is then *stitched* to it: each of its vertices ``v`` is moved by ``near_v`` × how far its nearest
  shared vertex ``p`` has drifted from the source's relation to the surface vertex ``a`` it shares
  its rest position with, ``(x_a − x_p) − (x0_a − x0_p)``; so the shared vertices keep to the
  surface exactly as the source keeps them (together, or opened as a key opens a seam);
- without one: so that its centroid is the start's, ``t_c = mean_c x0 − mean_c x``.

A part that shares no position with the surface has ``w`` constant over it and no stitch: only a
translation is added, so a rigidly moved part stays rigid. The result is linear in ``x`` and ``x0``
for given weights.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from scipy.spatial import cKDTree

from .topology import Topology


class Attachment(eqx.Module):
    """Attachment pairs, level by level of the attachment tree: at level ``l``, ``p[l]`` ``(N,)``
    vertices of the components placed there, ``a[l]`` ``(N,)`` the vertex each is attached to (on a
    component of a lower level), ``comp[l]`` ``(N,)`` the component of ``p[l]``, ``offset[l]``
    ``(N, 3)`` the rest offsets ``rest_p − rest_a`` and ``rest_p[l]`` ``(N, 3)`` the rest positions of
    ``p[l]`` (for the riding weight). ``near`` ``(V,)``: each vertex's closeness to the positions its
    component shares with the surface it is attached to (module docstring; 1 where it shares none).
    ``stitch_v[l]``, ``stitch_p[l]``, ``stitch_a[l]`` ``(M,)``: the vertices of the parts placed at
    level ``l`` that share positions with the surface they are attached to, each with its nearest
    shared vertex and the surface vertex that one shares its rest position with (empty where none).
    ``root`` is the tree's root component (placed by its centroid when it floats). ``riding=False``
    places every floating part by the translation of its attachment alone (``w = 1``, no stitch)."""

    p: tuple[Int[Array, " N"], ...]
    a: tuple[Int[Array, " N"], ...]
    comp: tuple[Int[Array, " N"], ...]
    offset: tuple[Float[Array, "N 3"], ...]
    rest_p: tuple[Float[Array, "N 3"], ...]
    near: Float[Array, " V"]
    stitch_v: tuple[Int[Array, " M"], ...]
    stitch_p: tuple[Int[Array, " M"], ...]
    stitch_a: tuple[Int[Array, " M"], ...]
    root: int = eqx.field(static=True)
    riding: bool = eqx.field(static=True, default=True)


_CACHE: OrderedDict[bytes, Attachment | None] = OrderedDict()


def attachment(rest: np.ndarray, topology: Topology, n_pairs: int = 16, riding: bool = True) -> Attachment | None:
    """:func:`build_attachment`, cached by rest positions and components (a few meshes)."""
    if topology.n_components == 1:
        return None
    h = hashlib.blake2b(digest_size=16)
    for arr in (np.asarray(rest, np.float64), np.asarray(topology.components), np.asarray(n_pairs), np.asarray(riding),
                np.asarray(np.asarray(rest).dtype.str.encode())):
        h.update(np.ascontiguousarray(arr).tobytes())
    key = h.digest()
    if key not in _CACHE:
        _CACHE[key] = build_attachment(rest, topology, n_pairs, riding)
        if len(_CACHE) > 8:
            _CACHE.popitem(last=False)
    return _CACHE[key]


#: A part's vertex shares a position with the surface it is attached to when it lies within this
#: fraction of the part's bounding-box diagonal of it.
SHARED_TOLERANCE = 1e-4


def build_attachment(rest: np.ndarray, topology: Topology, n_pairs: int = 16, riding: bool = True
                     ) -> Attachment | None:
    """The attachment tree of a rest mesh ``(V, 3)`` (NumPy, host side; ``None`` for one component).

    Root: the component with the most vertices (ties: the larger, then by position; never by the
    numbering: the tree is the same whatever order the vertices come in). Then, repeatedly, the
    unplaced component nearest to a placed one, relative to its own size (gap between vertex sets /
    bounding-box diagonal), is attached to that component: its ``n_pairs`` vertices nearest to it,
    each paired with its nearest vertex there. Two identical parts get a pair set each. A part's vertices within
    :data:`SHARED_TOLERANCE` of its size of that component share its positions; ``near`` falls from 1
    at them to 0 at the part's vertex farthest from them, and each of its vertices is stitched to the
    surface through its nearest shared vertex."""
    n_c = topology.n_components
    if n_c == 1:
        return None
    dtype = np.asarray(rest).dtype if np.issubdtype(np.asarray(rest).dtype, np.floating) else np.float64
    rest = np.asarray(rest, np.float64)
    labels = np.asarray(topology.components)
    members = [np.flatnonzero(labels == c) for c in range(n_c)]
    sizes = np.array([np.linalg.norm(np.ptp(rest[m], axis=0)) for m in members])
    sizes = np.maximum(sizes, 1e-12 * max(sizes.max(), 1.0))
    trees = [cKDTree(rest[m]) for m in members]
    gap = np.full((n_c, n_c), np.inf)  # gap[u, j]: closest distance between components u and j
    for u in range(n_c):
        for j in range(u + 1, n_c):
            small, big = (u, j) if len(members[u]) <= len(members[j]) else (j, u)
            gap[u, j] = gap[j, u] = trees[big].query(rest[members[small]])[0].min()
    # ties (two parts of as many vertices, two equally near) go by the parts' geometry, never by
    # their numbering: count, size, then the bounding box's centre (all exact whatever the order)
    boxes = [(rest[m].min(0) + rest[m].max(0)) / 2 for m in members]
    rank = np.lexsort(tuple(np.array([b[i] for b in boxes]) for i in (2, 1, 0)) + (-sizes, -np.array(
        [len(m) for m in members])))
    root = int(rank[0])
    near = np.ones(len(rest))
    level = np.full(n_c, -1)
    level[root] = 0
    pairs: dict[int, list] = {}
    stitches: dict[int, list] = {}
    for _ in range(n_c - 1):
        placed = level >= 0
        rel = np.where(placed[None, :] & ~placed[:, None], gap / sizes[:, None], np.inf)
        u, j = np.unravel_index(np.argmin(rel[np.ix_(rank, rank)]), rel.shape)
        u, j = int(rank[u]), int(rank[j])
        d, idx = trees[j].query(rest[members[u]])
        pu = rest[members[u]]
        nearest = np.lexsort((pu[:, 2], pu[:, 1], pu[:, 0], d))[:n_pairs]
        level[u] = level[j] + 1
        pairs.setdefault(int(level[u]), []).append((members[u][nearest], members[j][idx[nearest]],
                                                    np.full(len(nearest), u)))
        shared = d <= SHARED_TOLERANCE * sizes[u]
        stitches.setdefault(int(level[u]), [])
        if shared.any():
            far, k = cKDTree(rest[members[u][shared]]).query(rest[members[u]])
            near[members[u]] = 1.0 - far / far.max() if far.max() > 0 else 1.0
            stitches[int(level[u])].append((members[u], members[u][shared][k], members[j][idx[shared]][k]))
    levels = sorted(pairs)
    cat = lambda lvl, i: np.concatenate([t[i] for t in pairs[lvl]])  # noqa: E731
    p, a = [cat(lv, 0) for lv in levels], [cat(lv, 1) for lv in levels]
    ints = lambda arrs: tuple(jnp.asarray(v, jnp.int32) for v in arrs)  # noqa: E731
    stitch = [[np.concatenate([t[i] for t in stitches[lv]]) if stitches[lv] else np.zeros(0, np.int64)
               for lv in levels] for i in range(3)]
    floats = lambda arrs: tuple(jnp.asarray(v.astype(dtype)) for v in arrs)  # noqa: E731
    return Attachment(p=ints(p), a=ints(a), comp=ints(cat(lv, 2) for lv in levels),
                      offset=floats(rest[pv] - rest[av] for pv, av in zip(p, a)), rest_p=floats(rest[pv] for pv in p),
                      near=jnp.asarray(near.astype(dtype)), stitch_v=ints(stitch[0]), stitch_p=ints(stitch[1]),
                      stitch_a=ints(stitch[2]), root=root, riding=riding)


def floating(anchor_w: Float[Array, "K V"], topology: Topology) -> Bool[Array, "K C"]:
    """Per input, the components without any anchor."""
    held = jax.vmap(lambda w: jax.ops.segment_max((w > 0).astype(jnp.int32), topology.components,
                                                  num_segments=topology.n_components))(anchor_w)
    return held <= 0


def add_gauges(anchor_w: Float[Array, "K V"], rhs: Float[Array, "K V 3"], x0: Float[Array, "K V 3"],
               topology: Topology):
    """One anchor on each floating component's gauge vertex, held at ``x0`` there, weighted like the
    input's largest anchor (1 without one). Returns ``(anchor_w, rhs, floating (K, C))``."""
    free = floating(anchor_w, topology)
    scale = jnp.max(anchor_w, axis=1, keepdims=True)
    scale = jnp.where(scale > 0, scale, 1.0)
    g = jnp.zeros_like(anchor_w).at[:, topology.gauges].set(free.astype(anchor_w.dtype)) * scale
    rhs = rhs + g[..., None] * jax.lax.stop_gradient(x0)
    return anchor_w + g, rhs, free


def riding_weights(x0: Float[Array, "K V 3"], attach: Attachment, n_c: int) -> Float[Array, "K C"]:
    """Per input and component, how much it rides the surface it is attached to in the start ``x0``
    (the source's motion): ``max(1 − S / P, 0)``, ``S`` the squared slip summed over its
    attachment pairs (``(x0_p − x0_a) − (rest_p − rest_a)``: the motion of ``p`` relative to ``a``),
    ``P`` the squared motion of ``p`` (``x0_p − rest_p``). 1 for a part moved with the surface, 0 for
    one that slides by as much as it moves (or that is still where the surface moves); 1 for the
    root and for components without pairs."""
    dt = x0.dtype
    slip = jnp.zeros((x0.shape[0], n_c), dt)
    own = jnp.zeros((x0.shape[0], n_c), dt)
    for p, a, comp, off, rp in zip(attach.p, attach.a, attach.comp, attach.offset, attach.rest_p):
        s2 = jnp.sum((x0[:, p] - x0[:, a] - off.astype(dt)[None]) ** 2, axis=-1)  # (K, N)
        m2 = jnp.sum((x0[:, p] - rp.astype(dt)[None]) ** 2, axis=-1)
        slip = slip + jax.vmap(lambda v: jax.ops.segment_sum(v, comp, n_c))(s2)  # noqa: B023
        own = own + jax.vmap(lambda v: jax.ops.segment_sum(v, comp, n_c))(m2)  # noqa: B023
    ratio = jnp.where(own > 0, slip / jnp.where(own > 0, own, 1.0), jnp.where(slip > 0, 1.0, 0.0))
    return jnp.maximum(1.0 - ratio, 0.0)  # the ratio is never negative


def place_floating(x: Float[Array, "K V 3"], x0: Float[Array, "K V 3"], free: Bool[Array, "K C"],
                   topology: Topology, attach: Attachment | None) -> Float[Array, "K V 3"]:
    """Move every floating component of ``x`` (the gauge-anchored solution) into place (module
    docstring): by its attachment, blended per vertex with its centroid's placement by the riding
    weight ``w = ride_c × near_v``, then stitched where it shares positions with the surface, when
    ``attach`` is given; else (and for the root) by its centroid.

    The attachment translations ``(K, C, 3)`` are found level by level from the attachment pairs
    alone (a pair's attached-to vertex moved by its own component's placement there, found at a lower
    level), and applied to the vertices once."""
    labels, n_c = topology.components, topology.n_components
    count = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(labels, x.dtype), labels, n_c), 1.0)
    t = jax.vmap(lambda d: jax.ops.segment_sum(d, labels, n_c))(x0 - x) / count[None, :, None]  # (K, C, 3) shifts
    if attach is None:
        return x + jnp.where(free[:, :, None], t, 0.0)[:, labels]
    centroid = jnp.where(free[:, :, None], t, 0.0)  # (K, C, 3): each floating part by its centroid
    if attach.riding:
        w = riding_weights(x0, attach, n_c)[:, labels] * attach.near.astype(x.dtype)[None]  # (K, V)
    else:
        w = jnp.ones(x.shape[:2], x.dtype)
    shift = jnp.where((free & (jnp.arange(n_c) == attach.root)[None])[:, :, None], t, 0.0)  # (K, C, 3)
    for p, a, comp in zip(attach.p, attach.a, attach.comp):
        n = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(comp, x.dtype), comp, n_c), 1.0)
        w_a = w[:, a, None]  # the attached-to vertex as its component is placed there
        at_a = w_a * shift[:, labels[a]] + (1.0 - w_a) * centroid[:, labels[a]]
        d = (x[:, a] - x0[:, a] + at_a) - (x[:, p] - x0[:, p])  # (K, N, 3)
        t = jax.vmap(lambda dk: jax.ops.segment_sum(dk, comp, n_c))(d) / n[None, :, None]  # noqa: B023
        here = jnp.zeros(n_c, bool).at[comp].set(True)
        shift = shift + jnp.where((free & here[None])[:, :, None], t, 0.0)
    x = x + w[..., None] * shift[:, labels] + (1.0 - w[..., None]) * centroid[:, labels]
    if not attach.riding:
        return x
    near = attach.near.astype(x.dtype)
    for v, p, a in zip(attach.stitch_v, attach.stitch_p, attach.stitch_a):  # level by level: a placed first
        if v.shape[0] == 0:
            continue
        drift = (x[:, a] - x[:, p]) - (x0[:, a] - x0[:, p])  # (K, M, 3)
        on = free[:, labels[v]][..., None]  # (K, M, 1): only where the part floats
        x = x.at[:, v].add(jnp.where(on, near[v][None, :, None] * drift, 0.0))
    return x
