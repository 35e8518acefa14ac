"""Integer structure of a triangle mesh for the vertex solve: neighbours, fourth-vertex
incidence, the coarse aggregates of CG's two-level preconditioner (NumPy, built once per mesh)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, Bool, Float, Int


class Wide(eqx.Module):
    """The rows of a padded ``(V, S)`` table that use more than its first ``width`` slots: ``rows``
    ``(E,)``. Every other row's slots from ``width`` on are padding, so that :func:`gather_sum` sums
    the first ``width`` slots of every row and the rest of these rows alone (``width = S``, no rows:
    the whole table)."""

    rows: Int[Array, " E"]
    width: int = eqx.field(static=True)

    @staticmethod
    def of(counts: np.ndarray, n_slots: int) -> "Wide":
        """From the used slots per row ``(V,)``: the narrowest ``width`` that leaves at most 1/64 of
        the rows (and no more than 4096) beyond it. A few high-valence vertices (poles, fans) then
        cost no more than the rest: on the ICT head 78 of 26,719 rows use 9-32 slots, the rest at most 8."""
        counts = np.asarray(counts)
        limit = min(len(counts) // 64, 4096)
        width = n_slots
        for w in range(1, n_slots):
            if np.count_nonzero(counts > w) <= limit:
                width = w
                break
        return Wide(rows=jnp.asarray(np.flatnonzero(counts > width), jnp.int32), width=width)


class Topology(eqx.Module):
    """Integer structure of a triangle mesh for the solve (all arrays are integer leaves).

    - ``triangles``: ``(T, 3)``;
    - ``neighbours``: ``(V, D)`` neighbour ids, padded with the vertex itself (weight 0);
    - ``slots``: ``(T, 3, 3)`` flat index into the ``(V·D)`` weight table for each ordered local pair
      ``(p, q)``, ``p ≠ q`` (the diagonal entries are unused);
    - ``incidence``: ``(V, I)`` the triangle corners (flat ids ``3·t + p``) at each vertex, padded
      with ``3·T`` (a zero row): per-vertex sums are gathers, which XLA's CPU backend does far faster
      than scatter-adds;
    - ``wide_neighbours``, ``wide_incidence``: the rows of those two tables that need more slots
      than most (:class:`Wide`; :func:`gather_sum` takes them);
    - ``aggregates``: ``(V,)`` id of each vertex's aggregate (connected patches of ~50 vertices, by
      two passes of greedy 1-ring aggregation), and ``members`` ``(A, S)`` the vertices of each,
      padded with ``V``: the coarse space of CG's two-level preconditioner;
    - ``orphans``: ``(V,)`` vertices no triangle uses (anchored to the input, always);
    - ``components``: ``(V,)`` connected-component label of each vertex (by shared edges; an orphan is
      a component of its own), ``gauges`` ``(C,)`` one vertex of each (its lowest index), and
      ``n_components`` ``C`` (static): the vertex system is block-diagonal over the components.
    """

    triangles: Int[Array, "T 3"]
    neighbours: Int[Array, "V D"]
    slots: Int[Array, "T 3 3"]
    incidence: Int[Array, "V I"]
    wide_neighbours: Wide
    wide_incidence: Wide
    aggregates: Int[Array, " V"]
    members: Int[Array, "A S"]
    orphans: Bool[Array, " V"]
    components: Int[Array, " V"]
    gauges: Int[Array, " C"]
    n_components: int = eqx.field(static=True)

    @staticmethod
    def build(tris: np.ndarray, n_vertices: int) -> "Topology":
        tris = np.asarray(tris, np.int64)
        p, q = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        off = p != q
        src = tris[:, p[off]].reshape(-1)
        dst = tris[:, q[off]].reshape(-1)
        key = src * n_vertices + dst
        uniq, inv = np.unique(key, return_inverse=True)
        u_src, u_dst = uniq // n_vertices, uniq % n_vertices
        deg = np.bincount(u_src, minlength=n_vertices)
        d = max(int(deg.max()), 1)
        start = np.concatenate([[0], np.cumsum(deg)[:-1]])
        col = np.arange(len(uniq)) - start[u_src]  # uniq is sorted by src, then dst
        nbr = np.repeat(np.arange(n_vertices)[:, None], d, axis=1)
        nbr[u_src, col] = u_dst
        flat = (u_src * d + col)[inv].reshape(len(tris), 6)
        slots = np.zeros((len(tris), 3, 3), np.int64)
        slots[:, p[off], q[off]] = flat
        corner_v = tris.reshape(-1)
        count = np.bincount(corner_v, minlength=n_vertices)
        order = np.argsort(corner_v, kind="stable")
        first = np.concatenate([[0], np.cumsum(count)[:-1]])
        pos = np.arange(len(corner_v)) - first[corner_v[order]]
        inc = np.full((n_vertices, max(int(count.max()), 1)), len(corner_v), np.int64)
        inc[corner_v[order], pos] = order
        indptr = np.concatenate([[0], np.cumsum(deg)])
        agg1 = _aggregate(indptr, u_dst, n_vertices)
        # second pass on the graph of first-pass aggregates
        a_src, a_dst = agg1[u_src], agg1[u_dst]
        keep = a_src != a_dst
        n1 = int(agg1.max()) + 1
        akey = np.unique(a_src[keep] * n1 + a_dst[keep])
        asrc, adst = akey // n1, akey % n1
        aptr = np.concatenate([[0], np.cumsum(np.bincount(asrc, minlength=n1))])
        agg = _aggregate(aptr, adst, n1)[agg1]
        n_agg = int(agg.max()) + 1
        sizes = np.bincount(agg, minlength=n_agg)
        members = np.full((n_agg, int(sizes.max())), n_vertices, np.int64)
        order_a = np.argsort(agg, kind="stable")
        first_a = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        members[agg[order_a], np.arange(n_vertices) - first_a[agg[order_a]]] = order_a
        comp = trimesh.graph.connected_component_labels(np.stack([u_src, u_dst], 1), node_count=n_vertices)
        n_comp = int(comp.max()) + 1 if n_vertices else 1
        gauges = np.full(n_comp, n_vertices, np.int64)
        np.minimum.at(gauges, comp, np.arange(n_vertices))
        return Topology(triangles=jnp.asarray(tris, jnp.int32), neighbours=jnp.asarray(nbr, jnp.int32),
                        slots=jnp.asarray(slots, jnp.int32), incidence=jnp.asarray(inc, jnp.int32),
                        wide_neighbours=Wide.of(deg, d), wide_incidence=Wide.of(count, inc.shape[1]),
                        aggregates=jnp.asarray(agg, jnp.int32), members=jnp.asarray(members, jnp.int32),
                        orphans=jnp.asarray(count == 0), components=jnp.asarray(comp, jnp.int32),
                        gauges=jnp.asarray(gauges, jnp.int32), n_components=n_comp)

    def vertex_sum(self, corner_values: Float[Array, "T 3 *C"]) -> Float[Array, " V *C"]:
        """Sum per-corner values onto vertices: ``out[v] = Σ_{corners at v} corner_values``."""
        flat = corner_values.reshape((-1,) + corner_values.shape[2:])
        flat = jnp.concatenate([flat, jnp.zeros((1,) + flat.shape[1:], flat.dtype)])
        return gather_sum(flat, self.incidence, wide=self.wide_incidence)


_UNROLL_MAX = 48


def gather_sum(values: Float[Array, " N *C"], index: Int[Array, "V S"],
               weights: Float[Array, "V S"] | None = None, wide: Wide | None = None) -> Float[Array, " V *C"]:
    """``out[v] = Σ_s weights[v, s] · values[index[v, s]]`` (weights 1 if ``None``).

    Written as a sum over the ``S`` slots of one-column gathers, so that XLA fuses the gathers into
    the sum instead of materialising the ``(V, S, *C)`` gathered array (far faster on CPU than
    ``sum(w * values[index], axis=1)``). With ``wide`` (:class:`Wide`: slots from ``wide.width`` on
    are padding, of weight 0 or pointing at a zero row, except in ``wide.rows``) only the first
    ``wide.width`` slots are summed so, and the rest of ``wide.rows`` by one small gather added there.
    Tables wider than ``_UNROLL_MAX`` (very high valence) keep the single gather."""
    return slot_sum(lambda idx: values[idx], index, weights, wide, values.ndim - 1)


def slot_sum(take, index: Int[Array, "V S"], weights: Float[Array, "V S"] | None, wide: Wide | None,
             n_tail: int, axis: int = 0):
    """:func:`gather_sum` over a gather ``take(idx)``: the values at ``idx`` (any shape) along
    ``axis`` of the result, followed by ``n_tail`` trailing axes (``values[idx]``: ``axis`` 0)."""
    n_slots = index.shape[1]
    width = n_slots if wide is None else wide.width

    def scaled(g, w):  # w (V,) or (E, S'): the weights of g's gathered axis (or axes)
        if w is None:
            return g
        shape = (1,) * axis + w.shape + (1,) * n_tail
        return w.reshape(shape) * g

    if width > _UNROLL_MAX:
        return jnp.sum(scaled(take(index), weights), axis=axis + 1)
    out = None
    for j in range(width):
        term = scaled(take(index[:, j]), None if weights is None else weights[:, j])
        out = term if out is None else out + term
    if width < n_slots and wide.rows.shape[0]:
        r = wide.rows
        extra = jnp.sum(scaled(take(index[r, width:]), None if weights is None else weights[r, width:]), axis=axis + 1)
        pad = (slice(None),) * axis
        out = out.at[pad + (r,)].add(extra, unique_indices=True, indices_are_sorted=True)
    return out


def _aggregate(indptr: np.ndarray, nbrs: np.ndarray, n: int) -> np.ndarray:
    """Greedy plain aggregation of a graph (CSR): a node whose neighbours are all free starts an
    aggregate with them; the rest join a neighbouring aggregate (or start their own). Deterministic."""
    agg = np.full(n, -1, np.int64)
    count = 0
    for v in range(n):
        nb = nbrs[indptr[v]:indptr[v + 1]]
        if agg[v] < 0 and np.all(agg[nb] < 0):
            agg[v] = count
            agg[nb] = count
            count += 1
    for v in range(n):
        if agg[v] < 0:
            nb = nbrs[indptr[v]:indptr[v + 1]]
            taken = agg[nb][agg[nb] >= 0]
            if taken.size:
                agg[v] = taken[0]
            else:
                agg[v] = count
                count += 1
    return agg
