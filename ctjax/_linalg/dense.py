"""Dense linear solves that never let jaxlib split a batch over XLA's CPU thread pool.

Why this module exists (jaxlib 0.10; docs/scale.md and docs/notes.md): jaxlib's batched LAPACK kernels on CPU
(``getrf`` behind ``jnp.linalg.solve``/``inv`` and lineax's ``LU``, ``syevd`` behind ``eigh``) cut a
large batch into chunks, schedule them on XLA's intra-op thread pool and *block the calling pool
thread* until they finish (``jax::ParallelBatchMap``). When as many such kernels run at once as the
pool has threads, every thread waits for chunks that no thread is left to run: a silent deadlock.
On a machine with N cores, N devices (or N independent kernels of one program) can reach such
kernels together: the coarse ``inv`` of the CG preconditioner, the ``getrf`` of the box least squares.

Two remedies, one per size:

- Small systems (the ``M × M`` region least squares, ``M`` = training examples): LU with partial
  pivoting written in XLA operations (:func:`lu_factor`, :func:`lu_solve`, :func:`solve`, and the
  lineax solver :class:`PlainLU` for optimistix's Newton step). No custom call at all; under ``vmap``
  it is ordinary batched arithmetic. For these sizes it is as fast as LAPACK (per-call overhead
  dominates there).
- Large systems (the CG coarse matrices, ``A × A`` with ``A`` ≈ V / 50): :func:`inv_each` calls
  LAPACK on one matrix at a time (``lax.map``; ``vmap`` of it still maps one matrix at a time), and
  jaxlib runs a batch of one inline, on the calling thread. LAPACK keeps its blocked ``O(A³)`` speed.

Accuracy: partial pivoting, the same algorithm as ``getrf``; a zero pivot (an exactly singular
matrix) gives ``inf``/``nan`` like LAPACK's solve, and callers regularise first.
"""

from __future__ import annotations

from typing import Any

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
from jax import lax
from jaxtyping import Array, Float, Int


def lu_factor(a: Float[Array, "N N"]) -> tuple[Float[Array, "N N"], Int[Array, " N"]]:
    """``P a = L U`` by Gaussian elimination with partial pivoting. Returns ``(lu, perm)``: ``L``
    (unit diagonal, strictly below) and ``U`` packed in one matrix, and ``perm`` with
    ``a[perm] = L U``. One matrix; ``vmap`` for a batch."""
    n = a.shape[-1]
    idx = jnp.arange(n)

    def step(k, carry):
        lu, perm = carry
        p = jnp.argmax(jnp.where(idx >= k, jnp.abs(lu[:, k]), -1.0))
        row_k, row_p = lu[k], lu[p]
        lu = lu.at[k].set(row_p).at[p].set(row_k)
        perm_k = perm[k]
        perm = perm.at[k].set(perm[p]).at[p].set(perm_k)
        below = idx > k
        l_col = jnp.where(below, lu[:, k] / lu[k, k], 0.0)  # (N,)
        lu = lu - l_col[:, None] * jnp.where(below, lu[k], 0.0)[None, :]
        lu = lu.at[:, k].set(jnp.where(below, l_col, lu[:, k]))
        return lu, perm

    return lax.fori_loop(0, n, step, (a, idx.astype(jnp.int32)))


_WRITTEN_OUT = 8  # up to this size the substitutions are straight-line arithmetic, not loops


def _substitute(lu: Float[Array, "N N"], rhs: Float[Array, " N"], diag: Float[Array, " N"] | None, *,
                lower: bool) -> Float[Array, " N"]:
    """Forward (``lower``: ``lu``'s strict lower part) or backward (strict upper part) substitution,
    written out over the small static ``N``; ``diag`` ``None``: a unit diagonal."""
    n = rhs.shape[-1]
    x = [None] * n
    for i in (range(n) if lower else reversed(range(n))):
        xi = rhs[..., i]
        for j in (range(i) if lower else range(i + 1, n)):
            xi = xi - lu[..., i, j] * x[j]
        x[i] = xi if diag is None else xi / diag[..., i]
    return jnp.stack(x, axis=-1)


def lu_solve(lu: Float[Array, "N N"], perm: Int[Array, " N"], b: Float[Array, " N"], *, transpose: bool = False):
    """Solve ``a x = b`` (or ``aᵀ x = b``) from :func:`lu_factor`'s ``(lu, perm)``. ``b``: ``(N,)``.

    Up to ``N = 8`` (the region least squares' ``M``) the substitutions are written out: straight-line
    arithmetic, which batches over many small systems far better than a loop (the box least squares'
    3^M patterns of every region and input spent most of their time in the loop form). There the
    arrays may also carry leading batch axes, ``(..., N, N)``, ``(..., N)``, ``(..., N)``: one batched
    call, as fast as the loop-free code written for the batch (``vmap`` of it gathers ``b[perm]``
    per system, which is slower: docs/notes.md)."""
    n = lu.shape[-1]
    diag = jnp.diagonal(lu, axis1=-2, axis2=-1)
    if n <= _WRITTEN_OUT:
        if not transpose:  # L U x = b[perm]
            return _substitute(lu, _substitute(lu, jnp.take_along_axis(b, perm, axis=-1), None, lower=True), diag,
                               lower=False)
        lu_t = jnp.swapaxes(lu, -1, -2)  # aᵀ = Uᵀ Lᵀ P:  Uᵀ z = b,  Lᵀ w = z,  x[perm] = w
        w = _substitute(lu_t, _substitute(lu_t, b, diag, lower=True), None, lower=False)
        return jnp.put_along_axis(jnp.zeros_like(w), perm, w, axis=-1, inplace=False)
    idx = jnp.arange(n)
    lower = jnp.where(idx[:, None] > idx[None, :], lu, 0.0)
    strict_upper = jnp.where(idx[:, None] < idx[None, :], lu, 0.0)

    def forward(mat, rhs, unit):  # lower-triangular mat
        def body(i, y):
            yi = (rhs[i] - mat[i] @ y) / (1.0 if unit else diag[i])
            return y.at[i].set(yi)
        return lax.fori_loop(0, n, body, jnp.zeros_like(rhs))

    def backward(mat, rhs, unit):  # upper-triangular mat (strict part used)
        def body(j, y):
            i = n - 1 - j
            yi = (rhs[i] - mat[i] @ y) / (1.0 if unit else diag[i])
            return y.at[i].set(yi)
        return lax.fori_loop(0, n, body, jnp.zeros_like(rhs))

    if not transpose:  # L U x = b[perm]
        y = forward(lower, b[perm], unit=True)
        return backward(strict_upper, y, unit=False)
    # aᵀ = Uᵀ Lᵀ P:  Uᵀ z = b,  Lᵀ w = z,  x[perm] = w
    z = forward(strict_upper.T, b, unit=False)
    w = backward(lower.T, z, unit=True)
    return jnp.zeros_like(w).at[perm].set(w)


def solve(a: Float[Array, "N N"], b: Float[Array, " N"]) -> Float[Array, " N"]:
    """``a⁻¹ b`` for one small square matrix, in XLA operations (see the module docstring)."""
    lu, perm = lu_factor(a)
    return lu_solve(lu, perm, b)


@jax.custom_batching.custom_vmap
def _inv_map(mats):
    return lax.map(jnp.linalg.inv, mats)


@_inv_map.def_vmap
def _inv_map_vmap(axis_size, in_batched, mats):
    (batched,) = in_batched
    if not batched:
        return _inv_map(mats), False
    flat = mats.reshape((-1,) + mats.shape[-2:])
    return _inv_map(flat).reshape(mats.shape), True


def inv_each(mats: Float[Array, "K N N"]) -> Float[Array, "K N N"]:
    """The inverse of each matrix, LAPACK called on one matrix at a time (also under ``vmap``), so
    that jaxlib never splits the batch over the thread pool. No derivative: callers use it under
    ``stop_gradient`` (it is a preconditioner)."""
    return _inv_map(lax.stop_gradient(mats))


class PlainLU(lx.AbstractLinearSolver):
    """lineax's ``LU`` on :func:`lu_factor`/:func:`lu_solve`: for optimistix's Newton step on small
    systems without a LAPACK custom call (see the module docstring)."""

    def init(self, operator, options: dict[str, Any]):
        del options
        if operator.in_size() != operator.out_size():
            raise ValueError("PlainLU needs a square operator")
        if jax.tree.structure(operator.in_structure()).num_leaves != 1 or \
                jax.tree.structure(operator.out_structure()).num_leaves != 1:
            raise ValueError("PlainLU handles operators on a single array")
        return lu_factor(operator.as_matrix()), eqxi.Static(False)

    def compute(self, state, vector, options: dict[str, Any]):
        del options
        (lu, perm), transpose = state
        shape = vector.shape
        x = lu_solve(lu, perm, vector.reshape(-1), transpose=transpose.value)
        return x.reshape(shape), lx.RESULTS.successful, {}

    def transpose(self, state, options: dict[str, Any]):
        factors, transpose = state
        return (factors, eqxi.Static(not transpose.value)), {}

    def conj(self, state, options: dict[str, Any]):
        return state, {}  # real matrices only (ctjax computes in float32/float64)

    def assume_full_rank(self):
        return True


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_ALL = tuple((i, j) for i in range(3) for j in range(3))


def _jacobi_sweep(carry):
    """One cyclic sweep of the three plane rotations on the components ``(a (6,), u (9,))``."""
    a = dict(zip(_UPPER, carry[0]))
    u = dict(zip(_ALL, carry[1]))
    key = lambda i, j: (i, j) if i <= j else (j, i)  # noqa: E731
    for p, q, r in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
        apq, app, aqq = a[p, q], a[p, p], a[q, q]
        nz = apq != 0
        theta = (aqq - app) / (2.0 * jnp.where(nz, apq, 1.0))
        t = jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta) + jnp.sqrt(1.0 + theta * theta))
        t = jnp.where(nz, t, 0.0)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        sn = t * c
        arp, arq = a[key(r, p)], a[key(r, q)]
        a[p, p], a[q, q], a[p, q] = app - t * apq, aqq + t * apq, jnp.zeros_like(apq)
        a[key(r, p)], a[key(r, q)] = c * arp - sn * arq, sn * arp + c * arq
        for k in range(3):
            ukp, ukq = u[k, p], u[k, q]
            u[k, p], u[k, q] = c * ukp - sn * ukq, sn * ukp + c * ukq
    return tuple(a[k] for k in _UPPER), tuple(u[k] for k in _ALL)


def eigh3(s: Float[Array, "3 3"], sweeps: int = 5) -> tuple[Float[Array, " 3"], Float[Array, "3 3"]]:
    """Eigenvalues and eigenvectors (columns) of one symmetric 3×3 matrix by cyclic Jacobi rotations,
    in XLA operations: ``s = u diag(lam) uᵀ``. The replacement for ``jnp.linalg.eigh`` on the
    ``(M, T, 3, 3)`` stretches of the mapping fit, a batched LAPACK ``syevd`` otherwise (see the module
    docstring). Eigenvalues unsorted. Jacobi converges quadratically: 4 sweeps of the 3 rotations
    reached rounding level in the tests (random, repeated and 1e8-spread eigenvalues), 5 are run, in a
    ``fori_loop`` (unrolled runs faster but compiles much slower: docs/notes.md). A zero off-diagonal
    entry gives no rotation, so a diagonal matrix (the identity) comes back exactly. Written on scalar
    components (a rotation touches 5 of the 6 entries and 6 of the 9 vector entries), which ``vmap``
    turns into whole-array arithmetic. Not differentiated: callers write the derivative from
    ``(lam, u)`` (``_rotation.spd_log``)."""
    a0 = tuple(0.5 * (s[i, j] + s[j, i]) for i, j in _UPPER)
    one, zero = jnp.ones_like(s[0, 0]), jnp.zeros_like(s[0, 0])
    u0 = tuple(one if i == j else zero for i, j in _ALL)
    a, u = lax.fori_loop(0, sweeps, lambda _, c: _jacobi_sweep(c), (a0, u0))
    lam = jnp.stack([a[0], a[3], a[5]])
    vec = jnp.stack([jnp.stack(u[3 * i:3 * i + 3]) for i in range(3)])
    return lam, vec
