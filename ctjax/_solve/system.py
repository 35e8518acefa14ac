"""The vertex solve (docs/method.md §6, eq. 11–12): anchored Poisson-style least squares on gradients.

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
  (Not a vmapped ``lineax.CG`` per column: vmap turns its periodic-restart ``cond`` into both
  branches, far slower.)
- ``"direct"``: a sparse ``LDLᵀ`` factorisation (qdldl) called back from JAX inside
  ``lax.custom_linear_solve(symmetric=True)``. All anchor patterns share ``L``'s structure, so one
  symbolic analysis serves them and each pattern costs one numeric refactorisation, kept for the
  next solve with that pattern (the adjoint solve of a gradient, the next call). An input with
  a single anchor needs no factorisation of its own: its solution is the
  anchor-free least-squares solution translated so that the anchor lands (the constants span the
  null space of ``L``), solved with one gauge-fixed factorisation shared by all such inputs.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._geometry.gradients import frames
from .._linalg import soa
from .._linalg.mat3 import inv3
from .parts import Attachment
from .topology import Topology, gather_sum, slot_sum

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


@jax.jit
def _assembled(rest, topology, weights):
    """:meth:`PoissonSystem.assemble`'s arrays, as one compiled program (called eagerly, its few dozen
    operations would each compile on their own)."""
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
    return rest_inv, w, diag, offdiag.reshape(n_v, d)


class PoissonSystem(eqx.Module):
    """``L`` (padded-neighbour weights ``offdiag`` ``(V, D)`` and ``diag`` ``(V,)``), plus what the
    right-hand side needs: ``rest_inv`` ``(T, 3, 3)`` and ``w`` ``(T, 3, 3)``; ``attachment``: how
    floating components are placed (:mod:`ctjax._solve.parts`; ``None``: by their centroids)."""

    topology: Topology
    rest_inv: Float[Array, "T 3 3"]
    w: Float[Array, "T 3 3"]
    diag: Float[Array, " V"]
    offdiag: Float[Array, "V D"]
    attachment: Attachment | None = None

    @staticmethod
    def assemble(rest: Float[Array, "V 3"], topology: Topology,
                 weights: Float[Array, " T"] | None = None, attachment: Attachment | None = None) -> "PoissonSystem":
        """The system of ``Σ_t weights_t ‖T_t(x) − T_out,t‖²`` (``weights`` default 1: docs/method.md §6's
        unweighted sum); ``attachment`` from :func:`ctjax._solve.parts.attachment`."""
        rest_inv, w, diag, offdiag = _assembled(rest, topology, weights)
        return PoissonSystem(topology=topology, rest_inv=rest_inv, w=w, diag=diag, offdiag=offdiag,
                             attachment=attachment)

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
        ``(*K, T)`` (the batched path, see ``ctjax._linalg.soa``): the corner values stay one contiguous
        ``(*K, 3T)`` array per coordinate, summed onto the vertices by the same gathers. ``w``
        (``soa.split(self.w)``) and ``inc`` (:meth:`corner_incidence`) may be given precomputed,
        as a loop over inputs should (outside its body)."""
        w = soa.split(self.w) if w is None else w  # w[p][i]: (T,)
        inc = self.corner_incidence() if inc is None else inc
        out = []
        for c in range(3):
            with jax.numpy_rank_promotion("allow"):  # w[p][i] (T,) meets t_out[c][i] (*K, T), by design
                corners = [w[p][0] * t_out[c][0] + w[p][1] * t_out[c][1] + w[p][2] * t_out[c][2] for p in range(3)]
            flat = jnp.concatenate(corners + [jnp.zeros_like(corners[0][..., :1])], axis=-1)  # (*K, 3T + 1)
            out.append(slot_sum(lambda idx: flat[..., idx], inc, None, self.topology.wide_incidence, 0,  # noqa: B023
                                axis=flat.ndim - 1))
        return jnp.stack(out, -1)

    def matvec(self, anchor_w: Float[Array, " V"], x: Float[Array, " V *C"]) -> Float[Array, " V *C"]:
        """``(L + diag(anchor_w)) x`` for one input (``x``: ``(V,)`` or ``(V, 3)``)."""
        d = self.diag + anchor_w
        return d.reshape(d.shape + (1,) * (x.ndim - 1)) * x + gather_sum(x, self.topology.neighbours, self.offdiag,
                                                                    wide=self.topology.wide_neighbours)


# ---------------------------------------------------------------- anchors


def static_anchors(displacement: Float[Array, "V 3"], rel_tol: float = 1e-6) -> Bool[Array, " V"]:
    """Default anchor set of one shape: vertices whose displacement norm is strictly below
    ``rel_tol`` × the largest; if none, the least-moving vertex. Discrete: no gradient."""
    n = jnp.sqrt(jnp.sum(jax.lax.stop_gradient(displacement) ** 2, axis=-1))
    mask = n < rel_tol * jnp.max(n)
    fallback = jnp.arange(n.shape[0]) == jnp.argmin(n)
    return jnp.where(jnp.any(mask), mask, fallback)


class SolveInfo(eqx.Module):
    """What a solve reports: per (input, coordinate) ``result`` codes (0 = success), ``steps``
    (CG iterations; 0 for the direct solve) and relative residuals."""

    result: Int[Array, "K 3"]
    steps: Int[Array, "K 3"]
    residual: Float[Array, "K 3"]


def _relative_residual(system, anchor_w, rhs, x):
    r = jax.vmap(system.matvec)(anchor_w, x) - rhs
    return jnp.max(jnp.abs(r), axis=1) / jnp.maximum(jnp.max(jnp.abs(rhs), axis=1), jnp.finfo(rhs.dtype).tiny)
