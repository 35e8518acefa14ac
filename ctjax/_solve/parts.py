"""Floating parts: meshes of several connected components (docs/heads.md).

The vertex system is block-diagonal over the connected components, so each is solved on its own. A
component with an anchor in an input is held by it. A component without one is determined by its
gradients up to a translation: it is solved with one gauge anchor (its :attr:`Topology.gauges`
vertex, held at the start ``x0``), and its translation is then set by :func:`place_floating`:

- with an :class:`Attachment` (built from the rest mesh by :func:`attachment`): component ``c`` is
  attached to the nearest vertices ``a`` of a component placed before it, and is translated so that
  its attachment vertices ``p`` move away from the start ``x0`` as those do,
  ``t_c = mean (x_a − x0_a) − mean (x_p − x0_p)``, component after component in the order of the
  attachment tree (the root, the largest component, by its centroid as below);
- without one: so that its centroid is the start's, ``t_c = mean_c x0 − mean_c x``.

Only a translation is added, so a rigidly moved part stays rigid; ``t`` is linear in ``x`` and ``x0``.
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
    component of a lower level), ``comp[l]`` ``(N,)`` the component of ``p[l]``. ``root`` is the
    tree's root component (placed by its centroid when it floats)."""

    p: tuple[Int[Array, " N"], ...]
    a: tuple[Int[Array, " N"], ...]
    comp: tuple[Int[Array, " N"], ...]
    root: int = eqx.field(static=True)


_CACHE: OrderedDict[bytes, Attachment | None] = OrderedDict()


def attachment(rest: np.ndarray, topology: Topology, n_pairs: int = 16) -> Attachment | None:
    """:func:`build_attachment`, cached by rest positions and components (a few meshes)."""
    if topology.n_components == 1:
        return None
    h = hashlib.blake2b(digest_size=16)
    for arr in (np.asarray(rest, np.float64), np.asarray(topology.components), np.asarray(n_pairs)):
        h.update(np.ascontiguousarray(arr).tobytes())
    key = h.digest()
    if key not in _CACHE:
        _CACHE[key] = build_attachment(rest, topology, n_pairs)
        if len(_CACHE) > 8:
            _CACHE.popitem(last=False)
    return _CACHE[key]


def build_attachment(rest: np.ndarray, topology: Topology, n_pairs: int = 16) -> Attachment | None:
    """The attachment tree of a rest mesh ``(V, 3)`` (NumPy, host side; ``None`` for one component).

    Root: the component with the most vertices. Then, repeatedly, the unplaced component nearest to a
    placed one, relative to its own size (gap between vertex sets / bounding-box diagonal), is
    attached to that component: its ``n_pairs`` vertices nearest to it, each paired with its nearest
    vertex there. Two identical parts get a pair set each."""
    n_c = topology.n_components
    if n_c == 1:
        return None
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
    root = int(np.argmax([len(m) for m in members]))
    level = np.full(n_c, -1)
    level[root] = 0
    pairs: dict[int, list] = {}
    for _ in range(n_c - 1):
        placed = level >= 0
        rel = np.where(placed[None, :] & ~placed[:, None], gap / sizes[:, None], np.inf)
        u, j = np.unravel_index(np.argmin(rel), rel.shape)
        d, idx = trees[j].query(rest[members[u]])
        near = np.argsort(d, kind="stable")[:n_pairs]
        level[u] = level[j] + 1
        pairs.setdefault(int(level[u]), []).append((members[u][near], members[j][idx[near]], np.full(len(near), u)))
    levels = sorted(pairs)
    cat = lambda lvl, i: jnp.asarray(np.concatenate([t[i] for t in pairs[lvl]]), jnp.int32)  # noqa: E731
    return Attachment(p=tuple(cat(lv, 0) for lv in levels), a=tuple(cat(lv, 1) for lv in levels),
                      comp=tuple(cat(lv, 2) for lv in levels), root=root)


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


def place_floating(x: Float[Array, "K V 3"], x0: Float[Array, "K V 3"], free: Bool[Array, "K C"],
                   topology: Topology, attach: Attachment | None) -> Float[Array, "K V 3"]:
    """Translate every floating component of ``x`` (the gauge-anchored solution) into place (module
    docstring): by its attachment when ``attach`` is given, else (and for the root) by its centroid.

    The translations ``(K, C, 3)`` are found level by level from the attachment pairs alone (a pair's
    attached-to vertex moved by its own component's translation, found at a lower level), and
    applied to the vertices once."""
    labels, n_c = topology.components, topology.n_components
    count = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(labels, x.dtype), labels, n_c), 1.0)
    t = jax.vmap(lambda d: jax.ops.segment_sum(d, labels, n_c))(x0 - x) / count[None, :, None]  # (K, C, 3) shifts
    if attach is None:
        return x + jnp.where(free[:, :, None], t, 0.0)[:, labels]
    shift = jnp.where((free & (jnp.arange(n_c) == attach.root)[None])[:, :, None], t, 0.0)  # (K, C, 3)
    for p, a, comp in zip(attach.p, attach.a, attach.comp):
        n = jnp.maximum(jax.ops.segment_sum(jnp.ones_like(comp, x.dtype), comp, n_c), 1.0)
        d = (x[:, a] - x0[:, a] + shift[:, labels[a]]) - (x[:, p] - x0[:, p])  # (K, N, 3)
        t = jax.vmap(lambda dk: jax.ops.segment_sum(dk, comp, n_c))(d) / n[None, :, None]
        here = jnp.zeros(n_c, bool).at[comp].set(True)
        shift = shift + jnp.where((free & here[None])[:, :, None], t, 0.0)
    return x + shift[:, labels]
