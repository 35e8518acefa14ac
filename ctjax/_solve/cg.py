"""Block Jacobi-preconditioned conjugate gradients for the anchored vertex system (pure JAX: the
path for accelerators), with single-anchor inputs deflated and a two-level preconditioner."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._linalg import dense
from .system import PoissonSystem, SolveInfo, _relative_residual
from .topology import gather_sum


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
    which set CG's iteration count on a mesh (``benchmarks/speed.py`` counts the steps)."""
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
        rc = jax.ops.segment_sum(r, agg, n_a).reshape(n_a, k, 3)  # Pᵀ r (faster than a gather-sum)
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
    contiguous rows (much faster than gathering from ``(K, V, 3)`` on CPU)."""
    k, n_v, _ = b.shape
    to_cols = lambda y: jnp.transpose(y, (1, 0, 2)).reshape(n_v, k * 3)  # noqa: E731
    from_cols = lambda y: jnp.transpose(y.reshape(n_v, k, 3), (1, 0, 2))  # noqa: E731
    d = system.diag[:, None] + jnp.repeat(anchor_w.T, 3, axis=1)  # (V, C)
    nbr, off, wide = system.topology.neighbours, system.offdiag, system.topology.wide_neighbours

    def op(x):  # x (V, C)
        return d * x + gather_sum(x, nbr, off, wide=wide)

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
    # and the last iterate can be far worse than the best one.
    since = jnp.zeros(active.shape, jnp.int32)

    def cond(state):
        return (state[-1] < max_steps) & jnp.any(state[5])

    def body(state):
        x, r, p, rz, steps, active, best_x, best_res, since, it = state
        ap = op(p)
        pap = jnp.sum(p * ap, axis=0)
        alpha = jnp.where(active & (pap > 0), rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x = x + alpha[None] * p
        it = it + 1
        r = jax.lax.cond(it % restart_every == 0, lambda: bc - op(x), lambda: r - alpha[None] * ap)
        z = precond(r)
        rz_new = jnp.sum(r * z, axis=0)
        beta = jnp.where(active & (rz > 0), rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta[None] * p
        steps = steps + active.astype(jnp.int32)
        res = jnp.max(jnp.abs(r), axis=0)
        better = active & (res < best_res)
        best_x = jnp.where(better[None], x, best_x)
        best_res = jnp.where(better, res, best_res)
        since = jnp.where(better, 0, since + 1)
        active = active & (res > tol) & (since < patience)
        return x, r, p, rz_new, steps, active, best_x, best_res, since, it

    state = (x, r, z, rz, steps, active, x, res0, since, jnp.int32(0))
    _, _, _, _, steps, _, x, best_res, _, _ = jax.lax.while_loop(cond, body, state)
    return from_cols(x), steps.reshape(k, 3), (best_res <= tol).reshape(k, 3)


def solve_cg(system: PoissonSystem, anchor_w: Float[Array, "K V"], rhs: Float[Array, "K V 3"],
             x0: Float[Array, "K V 3"],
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
