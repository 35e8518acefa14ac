"""Integer structure of a triangle mesh for the vertex solve: neighbours, fourth-vertex
incidence, the coarse aggregates of CG's two-level preconditioner (NumPy, built once per mesh)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, Bool, Float, Int


class Topology(eqx.Module):
    """Integer structure of a triangle mesh for the solve (all arrays are integer leaves).

    - ``triangles``: ``(T, 3)``;
    - ``neighbours``: ``(V, D)`` neighbour ids, padded with the vertex itself (weight 0);
    - ``slots``: ``(T, 3, 3)`` flat index into the ``(V·D)`` weight table for each ordered local pair
      ``(p, q)``, ``p ≠ q`` (the diagonal entries are unused);
    - ``incidence``: ``(V, I)`` the triangle corners (flat ids ``3·t + p``) at each vertex, padded
      with ``3·T`` (a zero row): per-vertex sums are gathers, which XLA's CPU backend does far faster
      than scatter-adds;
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
                        aggregates=jnp.asarray(agg, jnp.int32), members=jnp.asarray(members, jnp.int32),
                        orphans=jnp.asarray(count == 0), components=jnp.asarray(comp, jnp.int32),
                        gauges=jnp.asarray(gauges, jnp.int32), n_components=n_comp)

    def vertex_sum(self, corner_values: Float[Array, "T 3 *C"]) -> Float[Array, " V *C"]:
        """Sum per-corner values onto vertices: ``out[v] = Σ_{corners at v} corner_values``."""
        flat = corner_values.reshape((-1,) + corner_values.shape[2:])
        flat = jnp.concatenate([flat, jnp.zeros((1,) + flat.shape[1:], flat.dtype)])
        return gather_sum(flat, self.incidence)


_UNROLL_MAX = 48


def gather_sum(values: Float[Array, " N *C"], index: Int[Array, "V S"],
               weights: Float[Array, "V S"] | None = None) -> Float[Array, " V *C"]:
    """``out[v] = Σ_s weights[v, s] · values[index[v, s]]`` (weights 1 if ``None``).

    Written as a sum over the ``S`` slots of one-column gathers, so that XLA fuses the gathers into
    the sum instead of materialising the ``(V, S, *C)`` gathered array (far faster on CPU than
    ``sum(w * values[index], axis=1)``).
    Tables wider than ``_UNROLL_MAX`` (very high valence) keep the single gather."""
    n_slots = index.shape[1]
    tail = (1,) * (values.ndim - 1)
    if n_slots > _UNROLL_MAX:
        g = values[index]
        return jnp.sum(g if weights is None else weights.reshape(weights.shape + tail) * g, axis=1)
    out = None
    for j in range(n_slots):
        g = values[index[:, j]]
        term = g if weights is None else weights[:, j].reshape(weights.shape[:1] + tail) * g
        out = term if out is None else out + term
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
