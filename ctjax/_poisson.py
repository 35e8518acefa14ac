"""The vertex solve (METHOD.md §6, eq. 11–12): anchored Poisson-style least squares on gradients.

Sumner's formulation has the V vertices and one free fourth vertex per triangle as unknowns. The
fourth vertex of triangle ``i`` appears only in triangle ``i``'s term, so it is eliminated exactly
(a Schur complement of each 4×4 local block), which leaves a V×V symmetric system ``L x = b`` with
the sparsity of the mesh's edges. The three coordinates share ``L``; anchors add a diagonal:
``(L + diag(a)) x = b + a ∘ p``. Translation is in the null space of ``L``: anchors remove it.

``L`` is stored as a padded-neighbour table (``(V, D)`` indices and weights): a matvec is a sum over
the ``D`` slots of one-column gathers (:func:`gather_sum`), which XLA fuses into one loop, far faster
than a general sparse format or a materialised ``(V, D, ·)`` gather.

Two solvers, both differentiable with gradients from one more solve with the same operator:

- ``"cg"``: Jacobi-preconditioned block conjugate gradients in pure JAX, every (input, coordinate)
  column with its own step sizes in one loop (one gather per step for all of them), warm-started
  from the rough input, with single-anchor inputs deflated (below). The path for accelerators.
  (A vmapped ``lineax.CG`` per column was measured first: 88 s for 72 ICT inputs against a few
  seconds for the block loop, as vmap turns its periodic-restart ``cond`` into both branches.)
- ``"direct"``: a sparse ``LDLᵀ`` factorisation (qdldl) called back from JAX inside
  ``lax.custom_linear_solve(symmetric=True)``. All anchor patterns share ``L``'s structure, so one
  symbolic analysis serves them and each pattern costs one numeric refactorisation. An input with
  a single anchor needs no factorisation of its own: its solution is the
  anchor-free least-squares solution translated so that the anchor lands (the constants span the
  null space of ``L``), solved with one gauge-fixed factorisation shared by all such inputs.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import threading
from collections import OrderedDict

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import qdldl
import scipy.sparse as sp
from jaxtyping import Array, Bool, Float, Int

from ._errors import SolverError

try:  # jax >= 0.7 (experimental); without it the CPU path uses pure_callback like the others
    from jax.experimental.buffer_callback import buffer_callback as _buffer_callback
except ImportError:  # pragma: no cover
    _buffer_callback = None
from . import _dense as dense
from . import _soa as soa
from ._gradients import inv3, frames

# ---------------------------------------------------------------- structure (NumPy, from triangles)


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
    - ``orphans``: ``(V,)`` vertices no triangle uses (anchored to the input, always).
    """

    triangles: Int[Array, "T 3"]
    neighbours: Int[Array, "V D"]
    slots: Int[Array, "T 3 3"]
    incidence: Int[Array, "V I"]
    aggregates: Int[Array, " V"]
    members: Int[Array, "A S"]
    orphans: Bool[Array, " V"]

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
        return Topology(triangles=jnp.asarray(tris, jnp.int32), neighbours=jnp.asarray(nbr, jnp.int32),
                        slots=jnp.asarray(slots, jnp.int32), incidence=jnp.asarray(inc, jnp.int32),
                        aggregates=jnp.asarray(agg, jnp.int32), members=jnp.asarray(members, jnp.int32),
                        orphans=jnp.asarray(count == 0))

    def vertex_sum(self, corner_values: Float[Array, "T 3 *C"]) -> Float[Array, "V *C"]:
        """Sum per-corner values onto vertices: ``out[v] = Σ_{corners at v} corner_values``."""
        flat = corner_values.reshape((-1,) + corner_values.shape[2:])
        flat = jnp.concatenate([flat, jnp.zeros((1,) + flat.shape[1:], flat.dtype)])
        return gather_sum(flat, self.incidence)


_UNROLL_MAX = 48


def gather_sum(values: Float[Array, "N *C"], index: Int[Array, "V S"],
               weights: Float[Array, "V S"] | None = None) -> Float[Array, "V *C"]:
    """``out[v] = Σ_s weights[v, s] · values[index[v, s]]`` (weights 1 if ``None``).

    Written as a sum over the ``S`` slots of one-column gathers, so that XLA fuses the gathers into
    the sum instead of materialising the ``(V, S, *C)`` gathered array: on the ICT face (V = 6,706,
    S = 10, 216 columns) 1.3 ms against 47 ms for ``sum(w * values[index], axis=1)`` on this CPU.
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


# ---------------------------------------------------------------- the system (JAX, from rest positions)

_D = np.array([[-1.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 1.0]])


def local_system(q: Float[Array, "3 3"]) -> tuple[Float[Array, "3 3"], Float[Array, "3 3"]]:
    """One triangle's reduced block. ``q = E_rest⁻¹``. Returns ``(K_red, W)``: the 3×3 stiffness on
    its vertices after eliminating the fourth vertex, and ``W`` with ``b_red = W · T_outᵀ``."""
    a = q.T @ jnp.asarray(_D, q.dtype)  # (3, 4): T_i(x)[c, :]ᵀ = a · (x1, x2, x3, x4)_c
    k = a.T @ a  # (4, 4)
    k_a4, k_44 = k[:3, 3], k[3, 3]
    k_red = k[:3, :3] - jnp.outer(k_a4, k_a4) / k_44
    w = a.T[:3] - jnp.outer(k_a4, a.T[3]) / k_44
    return k_red, w


class PoissonSystem(eqx.Module):
    """``L`` (padded-neighbour weights ``offdiag`` ``(V, D)`` and ``diag`` ``(V,)``), plus what the
    right-hand side needs: ``rest_inv`` ``(T, 3, 3)`` and ``w`` ``(T, 3, 3)``."""

    topology: Topology
    rest_inv: Float[Array, "T 3 3"]
    w: Float[Array, "T 3 3"]
    diag: Float[Array, " V"]
    offdiag: Float[Array, "V D"]

    @staticmethod
    def assemble(rest: Float[Array, "V 3"], topology: Topology,
                 weights: Float[Array, " T"] | None = None) -> "PoissonSystem":
        """The system of ``Σ_t weights_t ‖T_t(x) − T_out,t‖²`` (``weights`` default 1: METHOD.md §6's
        unweighted sum)."""
        tris = topology.triangles
        rest_inv = jax.vmap(inv3)(frames(rest, tris))
        k_red, w = jax.vmap(local_system)(rest_inv)
        if weights is not None:
            k_red = weights[:, None, None] * k_red
            w = weights[:, None, None] * w
        n_v, d = topology.neighbours.shape
        diag = topology.vertex_sum(jnp.diagonal(k_red, axis1=1, axis2=2))
        off = ~np.eye(3, dtype=bool)
        offdiag = jnp.zeros(n_v * d, rest.dtype).at[topology.slots[:, off].reshape(-1)].add(k_red[:, off].reshape(-1))
        return PoissonSystem(topology=topology, rest_inv=rest_inv, w=w, diag=diag, offdiag=offdiag.reshape(n_v, d))

    def rhs(self, t_out: Float[Array, "*K T 3 3"]) -> Float[Array, "*K V 3"]:
        """``b = Σ_i W_i T_out,iᵀ`` scattered to the triangles' vertices."""
        if t_out.ndim == 4:
            return jax.vmap(self.rhs)(t_out)
        b_loc = self.w @ jnp.swapaxes(t_out, -1, -2)  # (T, 3, 3): rows = local vertices, cols = xyz
        return self.topology.vertex_sum(b_loc)

    def corner_incidence(self) -> Int[Array, "V I"]:
        """``incidence`` renumbered for corner-major values: corner ``p`` of triangle ``t`` at
        ``p·T + t`` (padding ``3T``), the layout of :meth:`rhs_components`."""
        n_t = self.topology.triangles.shape[0]
        inc = self.topology.incidence  # flat corner ids 3t + p, padded with 3T
        return jnp.where(inc >= 3 * n_t, 3 * n_t, (inc % 3) * n_t + inc // 3)

    def rhs_components(self, t_out, w=None, inc=None) -> Float[Array, "*K V 3"]:
        """:meth:`rhs` of target gradients given as component arrays ``t_out[i][j]``, each
        ``(*K, T)`` (the batched path, see ``ctjax._soa``): the corner values stay one contiguous
        ``(*K, 3T)`` array per coordinate, summed onto the vertices by the same gathers. ``w``
        (``soa.split(self.w)``) and ``inc`` (:meth:`corner_incidence`) may be given precomputed,
        as a loop over inputs should (outside its body)."""
        w = soa.split(self.w) if w is None else w  # w[p][i]: (T,)
        inc = self.corner_incidence() if inc is None else inc
        out = []
        for c in range(3):
            corners = [w[p][0] * t_out[c][0] + w[p][1] * t_out[c][1] + w[p][2] * t_out[c][2] for p in range(3)]
            flat = jnp.concatenate(corners + [jnp.zeros_like(corners[0][..., :1])], axis=-1)  # (*K, 3T + 1)
            acc = None
            for s in range(inc.shape[1]):
                g = flat[..., inc[:, s]]
                acc = g if acc is None else acc + g
            out.append(acc)
        return jnp.stack(out, -1)

    def matvec(self, anchor_w: Float[Array, " V"], x: Float[Array, "V *C"]) -> Float[Array, "V *C"]:
        """``(L + diag(anchor_w)) x`` for one input (``x``: ``(V,)`` or ``(V, 3)``)."""
        d = self.diag + anchor_w
        return d.reshape(d.shape + (1,) * (x.ndim - 1)) * x + gather_sum(x, self.topology.neighbours, self.offdiag)


# ---------------------------------------------------------------- anchors


def static_anchors(displacement: Float[Array, "V 3"], rel_tol: float = 1e-6) -> Bool[Array, " V"]:
    """Default anchor set of one shape: vertices whose displacement norm is strictly below
    ``rel_tol`` × the largest; if none, the least-moving vertex. Discrete: no gradient."""
    n = jnp.sqrt(jnp.sum(jax.lax.stop_gradient(displacement) ** 2, axis=-1))
    mask = n < rel_tol * jnp.max(n)
    fallback = jnp.arange(n.shape[0]) == jnp.argmin(n)
    return jnp.where(jnp.any(mask), mask, fallback)


# ---------------------------------------------------------------- conjugate gradients


class SolveInfo(eqx.Module):
    """What a solve reports: per (input, coordinate) ``result`` codes (0 = success), ``steps``
    (CG iterations; 0 for the direct solve) and relative residuals."""

    result: Int[Array, "K 3"]
    steps: Int[Array, "K 3"]
    residual: Float[Array, "K 3"]


def _relative_residual(system, anchor_w, rhs, x):
    r = jax.vmap(system.matvec)(anchor_w, x) - rhs
    return jnp.max(jnp.abs(r), axis=1) / jnp.maximum(jnp.max(jnp.abs(rhs), axis=1), jnp.finfo(rhs.dtype).tiny)


def _deflate(anchor_w: Float[Array, "K V"], b: Float[Array, "K V 3"]):
    """Single-anchor inputs: solve the anchor-free system and translate afterwards.

    With one anchor ``a`` of weight ``w``, ``(L + w e_a e_aᵀ) x = b`` is solved by ``x = y + c`` with
    ``L y = b − s e_a`` (``s = 1ᵀ b``, which makes the right side consistent) and ``c = s/w − y_a``:
    the constants span the null space of ``L``. For CG this removes the near-null translation mode
    (eigenvalue ~ w/V) that otherwise dominates its iteration count. Returns the modified system
    and a function that maps ``y`` back to ``x``."""
    mask = anchor_w > 0
    single = jnp.sum(mask, axis=1) == 1  # (K,)
    idx = jnp.argmax(mask, axis=1)
    onehot = jax.nn.one_hot(idx, anchor_w.shape[1], dtype=b.dtype)  # (K, V)
    w_a = jnp.sum(anchor_w * onehot, axis=1)
    s = jnp.sum(b, axis=1)  # (K, 3)
    b_eff = jnp.where(single[:, None, None], b - onehot[:, :, None] * s[:, None, :], b)
    a_eff = jnp.where(single[:, None], 0.0, anchor_w)

    def back(y):
        y_a = jnp.einsum("kv,kvc->kc", onehot, y)
        shift = s / jnp.where(single, w_a, 1.0)[:, None] - y_a
        return jnp.where(single[:, None, None], y + shift[:, None, :], y)

    return a_eff, b_eff, back


def _two_level(system: PoissonSystem, anchor_w: Float[Array, "K V"], d: Float[Array, "V C"]):
    """Additive two-level preconditioner ``M⁻¹ r = D⁻¹ r + P A_c⁻¹ Pᵀ r``: Jacobi plus an exact
    solve on the coarse space of piecewise-constant aggregates (``A_c = Pᵀ (L + diag a) P``, one small
    dense inverse per input; a coarse system left singular by a deflated input gets ``+ τ 11ᵀ``).
    Restriction and prolongation are gathers. It removes the smooth error modes that Jacobi leaves,
    which set CG's iteration count on a mesh (measured on the ICT face: see benchmarks)."""
    topo = system.topology
    agg, members = topo.aggregates, topo.members
    n_a = members.shape[0]
    k = anchor_w.shape[0]
    ac0 = jnp.zeros((n_a, n_a), d.dtype)
    ac0 = ac0.at[agg[:, None], agg[topo.neighbours]].add(system.offdiag)
    ac0 = ac0.at[agg, agg].add(system.diag)
    a_c = jnp.zeros((k, n_a), d.dtype).at[:, agg].add(anchor_w)  # (K, A)
    tau = jnp.mean(jnp.diagonal(ac0)) / n_a
    free = jnp.all(anchor_w == 0, axis=1)
    mats = ac0[None] + jax.vmap(jnp.diag)(a_c) + jnp.where(free, tau, 0.0)[:, None, None]
    inv = dense.inv_each(mats)  # (K, A, A), stop_gradient inside; one LAPACK call per matrix (see _dense)
    dinv = 1.0 / d

    def apply(r):  # r (V, C)
        rc = jax.ops.segment_sum(r, agg, n_a).reshape(n_a, k, 3)  # Pᵀ r (measured 5x faster than a gather-sum)
        zc = jnp.einsum("kij,jkc->ikc", inv, rc).reshape(n_a, 3 * k)
        return dinv * r + zc[agg]

    return apply


def block_cg(system: PoissonSystem, anchor_w: Float[Array, "K V"], b: Float[Array, "K V 3"], x0: Float[Array, "K V 3"],
             *, rtol: float, max_steps: int, restart_every: int = 50, patience: int = 200):
    """Preconditioned CG (two-level: Jacobi + aggregates) on every column (input × coordinate) at
    once, each column with its own step sizes; converged columns are frozen. The true residual is recomputed every
    ``restart_every`` steps. Stops when ``max_v |r| ≤ rtol · max_v |b|`` in every column.
    Returns ``(x, steps (K, 3), converged (K, 3))``.

    Inside, the columns are laid out as ``(V, K·3)``, so that the neighbour gather of a matvec reads
    contiguous rows (measured 5x faster than gathering from ``(K, V, 3)`` on a 2-core CPU)."""
    k, n_v, _ = b.shape
    to_cols = lambda y: jnp.transpose(y, (1, 0, 2)).reshape(n_v, k * 3)  # noqa: E731
    from_cols = lambda y: jnp.transpose(y.reshape(n_v, k, 3), (1, 0, 2))  # noqa: E731
    d = system.diag[:, None] + jnp.repeat(anchor_w.T, 3, axis=1)  # (V, C)
    nbr, off = system.topology.neighbours, system.offdiag

    def op(x):  # x (V, C)
        return d * x + gather_sum(x, nbr, off)

    bc = to_cols(b)
    precond = _two_level(system, anchor_w, d)
    tol = rtol * jnp.max(jnp.abs(bc), axis=0)  # (C,)
    x = to_cols(x0)
    r = bc - op(x)
    z = precond(r)
    rz = jnp.sum(r * z, axis=0)
    res0 = jnp.max(jnp.abs(r), axis=0)
    active = res0 > tol
    steps = jnp.zeros(active.shape, jnp.int32)
    # The iterate with the smallest residual is kept, and a column whose residual has not improved for
    # `patience` steps stops: where rounding puts the tolerance out of reach (a large translation
    # component on an input with few anchors, seen in a cotangent solve), CG stagnates and then drifts,
    # and the last iterate can be far worse than the best one (measured: gradients of 1e40 after 20,000
    # steps instead of a 1e-9-accurate answer after a few hundred).
    since = jnp.zeros(active.shape, jnp.int32)

    def cond(state):
        return (state[-1] < max_steps) & jnp.any(state[5])

    def body(state):
        x, r, p, rz, steps, active, best_x, best_res, since, it = state
        ap = op(p)
        pap = jnp.sum(p * ap, axis=0)
        alpha = jnp.where(active & (pap > 0), rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x = x + alpha * p
        it = it + 1
        r = jax.lax.cond(it % restart_every == 0, lambda: bc - op(x), lambda: r - alpha * ap)
        z = precond(r)
        rz_new = jnp.sum(r * z, axis=0)
        beta = jnp.where(active & (rz > 0), rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta * p
        steps = steps + active.astype(jnp.int32)
        res = jnp.max(jnp.abs(r), axis=0)
        better = active & (res < best_res)
        best_x = jnp.where(better, x, best_x)
        best_res = jnp.where(better, res, best_res)
        since = jnp.where(better, 0, since + 1)
        active = active & (res > tol) & (since < patience)
        return x, r, p, rz_new, steps, active, best_x, best_res, since, it

    state = (x, r, z, rz, steps, active, x, res0, since, jnp.int32(0))
    _, _, _, _, steps, _, x, best_res, _, _ = jax.lax.while_loop(cond, body, state)
    return from_cols(x), steps.reshape(k, 3), (best_res <= tol).reshape(k, 3)


def solve_cg(system: PoissonSystem, anchor_w: Float[Array, "K V"], rhs: Float[Array, "K V 3"], x0: Float[Array, "K V 3"],
             *, rtol: float = 1e-10, max_steps: int = 20_000) -> tuple[Float[Array, "K V 3"], SolveInfo]:
    """Solve ``(L + diag(a_k)) x_k = rhs_k`` for every input ``k`` and coordinate by block Jacobi-PCG
    (pure JAX: the path for accelerators), warm-started at ``x0``, single-anchor inputs deflated.

    Differentiable through ``lax.custom_linear_solve(symmetric=True)``: the gradient is one more
    CG solve with the same operator, never a backpropagation through the iterations."""

    def matvec(x):
        return jax.vmap(system.matvec)(anchor_w, x)

    # float32 cannot reach 1e-10: stop at a few ulps of the dtype instead
    rtol_eff = max(rtol, 8 * float(jnp.finfo(rhs.dtype).eps))

    def solve(_, b):  # cold start: also serves the tangent and cotangent solves
        a_eff, b_eff, back = _deflate(anchor_w, b)
        y, steps, ok = block_cg(system, jax.lax.stop_gradient(a_eff), b_eff, jnp.zeros_like(b_eff),
                                rtol=rtol_eff, max_steps=max_steps)
        return back(y), (steps, ok)

    # Warm start as a correction: x = x0 + A⁻¹ (rhs − A x0). The solve itself starts from zero, so
    # the derivative solves (whose right sides have nothing to do with x0) start from zero too; a
    # warm start from the rough input there cost up to 50x the primal's iterations.
    x0 = jax.lax.stop_gradient(x0)
    delta, (steps, ok) = jax.lax.custom_linear_solve(matvec, rhs - matvec(x0), solve, symmetric=True, has_aux=True)
    x = x0 + delta
    info = SolveInfo(result=jnp.where(ok, 0, 1).astype(jnp.int32), steps=steps,
                     residual=_relative_residual(system, anchor_w, rhs, x))
    return x, info


# ---------------------------------------------------------------- direct (host) solve


class _LDL:
    """A sparse ``LDLᵀ`` factorisation of a symmetric positive definite matrix given by its upper
    triangle (qdldl: AMD ordering once, then a numeric factorisation that :meth:`refactor` redoes in
    place for new values on the same structure). No pivoting is needed; a pivot below ``1000 ε`` of
    the largest marks the matrix singular (a connected component without an anchor), which would
    otherwise come back as a solution of size 1e16 and no error.

    Measured on the ICT face (V = 6,706): 11 ms for the first factorisation and 4.4-5.6 ms to redo
    it for another anchor pattern, against 24-28 ms per SuperLU ``splu`` (COLAMD; 20 ms with
    MMD_AT_PLUS_A, which did not finish at 148K vertices); at 148K, 1.0 s / 0.8 s against 1.5-1.9 s.
    Residuals equal SuperLU's (5e-10 / 3e-7 relative on a random right-hand side).
    """

    def __init__(self, u: sp.csc_matrix):
        try:
            self.solver = qdldl.Solver(u, upper=True)
        except RuntimeError as e:  # an exactly zero pivot
            raise _Singular() from e
        self._check()

    def refactor(self, u: sp.csc_matrix) -> "_LDL":
        try:
            self.solver.update(u, upper=True)
        except RuntimeError as e:
            raise _Singular() from e
        self._check()
        return self

    def _check(self):
        d = np.abs(self.solver.factors()[1])
        if not np.all(np.isfinite(d)) or d.min() <= 1000 * np.finfo(np.float64).eps * d.max():
            raise _Singular()

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``b`` ``(V, C)``: qdldl solves one column at a time."""
        return np.stack([self.solver.solve(np.ascontiguousarray(b[:, j])) for j in range(b.shape[1])], axis=1)


class _Singular(Exception):
    pass


def _factorise(u: sp.csc_matrix, reuse: _LDL | None = None) -> _LDL:
    """Factorise ``u`` (the upper triangle), in place in ``reuse`` when given (same structure)."""
    return _LDL(u) if reuse is None else reuse.refactor(u)


class _HostFactors:
    """The factorisations one matrix ``L`` needs: a gauge-fixed ``L + e_0 e_0ᵀ`` for single-anchor
    inputs (kept), and one ``L + diag(a)`` per multi-anchor pattern, redone in place on one
    workspace (same structure: only the diagonal changes), so memory stays at two factors however
    many patterns a batch has. Access is serialised by a lock (``shard_map`` may call back from
    several device threads at once)."""

    def __init__(self, upper: sp.csc_matrix):
        self.upper = upper  # upper triangle of L, every diagonal entry stored (explicit zeros kept)
        self.diag_pos = upper.indptr[1:] - 1  # sorted columns: the diagonal is each column's last entry
        self._gauge = None
        self._work = None
        self.lock = threading.Lock()

    def with_diagonal(self, a: np.ndarray) -> sp.csc_matrix:
        data = self.upper.data.copy()
        data[self.diag_pos] += a
        return sp.csc_matrix((data, self.upper.indices, self.upper.indptr), shape=self.upper.shape)

    @property
    def gauge(self) -> _LDL:
        """``L + e_0 e_0ᵀ`` factorised on first use (only single-anchor inputs need it). Singular when
        the mesh has several connected components: one anchor cannot hold them all."""
        if self._gauge is None:
            e0 = np.zeros(self.upper.shape[0])
            e0[0] = 1.0
            try:
                self._gauge = _factorise(self.with_diagonal(e0))
            except _Singular as e:
                raise SolverError("direct solve: a single anchor cannot hold this mesh (is it made of several "
                                  "connected components? anchor a vertex in each)") from e
        return self._gauge

    def for_pattern(self, a: np.ndarray) -> _LDL:
        """``L + diag(a)`` factorised (valid until the next call)."""
        try:
            self._work = _factorise(self.with_diagonal(a), self._work)
        except _Singular as e:
            self._work = None
            raise SolverError("direct solve: the anchored system is singular (a connected component of the "
                              "mesh without an anchor?)") from e
        return self._work


_FACTOR_CACHE: OrderedDict[bytes, _HostFactors] = OrderedDict()
_FACTOR_CACHE_SIZE = 8
_CACHE_LOCK = threading.Lock()


def _host_factors(diag: np.ndarray, offdiag: np.ndarray, nbr: np.ndarray) -> _HostFactors:
    h = hashlib.blake2b(digest_size=16)
    for arr in (diag, offdiag, nbr):
        h.update(np.ascontiguousarray(arr).tobytes())
    key = h.digest()
    with _CACHE_LOCK:
        f = _FACTOR_CACHE.get(key)
        if f is None:
            n_v, d = offdiag.shape
            rows = np.repeat(np.arange(n_v), d)
            cols = nbr.reshape(-1)
            keep = cols > rows  # the upper triangle (padding slots point at the vertex itself: dropped)
            off = sp.coo_matrix((offdiag.reshape(-1)[keep], (rows[keep], cols[keep])), shape=(n_v, n_v))
            # the diagonal through a sparse sum with ones, minus one: every diagonal entry stays stored,
            # so that every anchor pattern gives the same structure
            upper = (off.tocsc() + sp.diags(diag + 1.0)).tocsc()
            upper.sort_indices()
            pos = upper.indptr[1:] - 1
            assert np.array_equal(upper.indices[pos], np.arange(n_v))
            upper.data[pos] -= 1.0
            f = _HostFactors(upper)
            _FACTOR_CACHE[key] = f
            if len(_FACTOR_CACHE) > _FACTOR_CACHE_SIZE:
                _FACTOR_CACHE.popitem(last=False)
        else:
            _FACTOR_CACHE.move_to_end(key)
    return f


_HOST_ERROR: list[SolverError] = []  # the last error raised inside the callback (any thread)


def surfaces_host_errors(fn):
    """Decorator for public functions that may run the direct solve: JAX wraps an exception raised
    inside a host callback in a ``JaxRuntimeError`` carrying the whole callback traceback; re-raise
    the :class:`SolverError` itself instead (one line naming the problem)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _HOST_ERROR.clear()
        try:
            return fn(*args, **kwargs)
        except jax.errors.JaxRuntimeError:
            if not _HOST_ERROR:
                raise
            err = _HOST_ERROR.pop()
            _HOST_ERROR.clear()
            raise err from None

    return wrapper


class _DropSolverErrorLogs(logging.Filter):
    """JAX logs every exception raised in a callback with its traceback before re-raising it; a
    :class:`SolverError` is re-raised cleanly by :func:`surfaces_host_errors`, so drop that log."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and isinstance(record.exc_info[1], SolverError))


logging.getLogger("jax._src.callback").addFilter(_DropSolverErrorLogs())


def _host_solve(diag, offdiag, nbr, anchor_w, rhs):
    """``rhs``: (K, V, 3), ``anchor_w``: (K, V). NumPy in, NumPy out (float64 inside)."""
    try:
        return _host_solve_np(diag, offdiag, nbr, anchor_w, rhs)
    except SolverError as e:
        _HOST_ERROR.append(e)
        raise


def _host_solve_into(ctx, out, diag, offdiag, nbr, anchor_w, rhs):
    """:func:`_host_solve` as a ``buffer_callback`` on CPU: XLA's buffers are read and written in place.

    Why not ``pure_callback`` there: it first ``device_put``s its arguments onto CPU device 0 and
    waits for that copy from inside the callback, which runs on an XLA intra-op pool thread; with
    several CPU devices solving at once (``shard_map``, 2 simulated devices on 2 cores) every pool
    thread sat in such a wait for a copy that needed a pool thread (``gdb``, session 4: both
    ``tf_XLAEigen`` threads in ``PyArray_bf_getbuffer`` → ``Future::Await``), and the program hung."""
    del ctx
    np.asarray(out)[...] = _host_solve(*(np.asarray(a) for a in (diag, offdiag, nbr, anchor_w, rhs)))


def _host_solve_np(diag, offdiag, nbr, anchor_w, rhs):
    diag, offdiag, anchor_w = (np.asarray(a, np.float64) for a in (diag, offdiag, anchor_w))
    dtype = rhs.dtype
    rhs = np.asarray(rhs, np.float64)
    f = _host_factors(diag, offdiag, np.asarray(nbr))
    out = np.empty_like(rhs)
    n_anchor = (anchor_w != 0).sum(1)
    single = np.flatnonzero(n_anchor == 1)
    if single.size:
        # Single anchor a with weight w: x = x_free + c, L x_free = b - s e_a with s = 1ᵀb, c = s/w - x_free[a].
        b = rhs[single]
        s = b.sum(1)  # (k, 3)
        a_idx = np.argmax(anchor_w[single] != 0, axis=1)
        w = anchor_w[single, a_idx]
        b_free = b.copy()
        b_free[np.arange(len(single)), a_idx] -= s
        with f.lock:  # a qdldl Solver is not documented as thread-safe: one caller at a time
            y = f.gauge.solve(b_free.transpose(1, 0, 2).reshape(b.shape[1], -1))
        y = y.reshape(b.shape[1], len(single), 3)
        y = y.transpose(1, 0, 2)
        c = s / w[:, None] - y[np.arange(len(single)), a_idx]
        out[single] = y + c[:, None, :]
    multi = np.flatnonzero(n_anchor != 1)
    if multi.size:
        groups: dict[bytes, list[int]] = {}
        for k in multi:
            groups.setdefault(anchor_w[k].tobytes(), []).append(int(k))
        for ks in groups.values():
            b = rhs[ks].transpose(1, 0, 2).reshape(rhs.shape[1], -1)
            with f.lock:
                x = f.for_pattern(anchor_w[ks[0]]).solve(b)
            out[ks] = x.reshape(rhs.shape[1], len(ks), 3).transpose(1, 0, 2)
    return out.astype(dtype)


def solve_direct(system: PoissonSystem, anchor_w: Float[Array, "K V"], rhs: Float[Array, "K V 3"]) -> tuple[Float[Array, "K V 3"], SolveInfo]:
    """Factorised sparse solve on the host; gradients by ``lax.custom_linear_solve`` (one more solve)."""
    nbr = system.topology.neighbours

    def matvec(x):
        return jax.vmap(system.matvec)(anchor_w, x)

    def solve(_, b):
        shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
        args = (system.diag, system.offdiag, nbr, anchor_w, b)

        def on_accelerator(*a):  # the arguments come to the host through pure_callback's device_put
            return jax.pure_callback(_host_solve, shape, *a, vmap_method="sequential")

        if _buffer_callback is None:
            return on_accelerator(*args)

        def on_cpu(*a):  # the buffers are host memory already: read and written in place
            return _buffer_callback(_host_solve_into, shape, vmap_method="sequential")(*a)

        return jax.lax.platform_dependent(*args, cpu=on_cpu, default=on_accelerator)

    x = jax.lax.custom_linear_solve(matvec, rhs, solve, symmetric=True)
    k = rhs.shape[0]
    info = SolveInfo(result=jnp.zeros((k, 3), jnp.int32), steps=jnp.zeros((k, 3), jnp.int32),
                     residual=_relative_residual(system, anchor_w, rhs, x))
    return x, info


def solve(system: PoissonSystem, anchor_w, rhs, x0, solver: str):
    if solver == "cg":
        return solve_cg(system, anchor_w, rhs, x0)
    if solver == "direct":
        return solve_direct(system, anchor_w, rhs)
    raise ValueError(f"solver must be 'cg' or 'direct' (or 'auto' at the API), got {solver!r}")
