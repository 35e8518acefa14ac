"""Per-region blending coefficients (METHOD.md §4, eq. 6–7), box-constrained, differentiable.

For region ``r`` with vertex set ``V_r`` and input ``k``::

    w_kr = argmin_{lo ≤ w ≤ hi} ‖ d_kr − B_r w ‖²,     d = (Y − X0)|V_r,   B[:, m] = (R_m − X0)|V_r

i.e. the box QP ``min ½ wᵀHw − gᵀw`` with ``H = BᵀB`` (M×M) and ``g = Bᵀd``.

Optimistix has no bound-constrained least-squares solver, and its implicit adjoint assumes the
gradient vanishes at the solution, which is false where a bound is active. The design here:

1. **Active set, exactly.** For M ≤ 6 every pattern of {free, at lo, at hi} is solved at once
   (3^M small masked systems, vectorised) and the feasible one of least objective is the exact
   minimiser (the minimiser of a convex QP over a box is the unconstrained minimiser on one of its
   faces). For larger M, projected coordinate descent finds the active set. The choice is
   discrete: no gradient flows through it.
2. **Masked KKT system in optimistix.** With that active set frozen, ``w`` is the root of
   ``F·(Hw − g) + (1 − F)·(w − c)`` (``F`` the free mask, ``c`` the active bound values), found by
   ``optx.root_find`` with Newton from the exact solution (one step) and differentiated by
   ``optx.ImplicitAdjoint``. Its derivative is the right one at active bounds: zero for the
   clamped coefficients, ``H_ff⁻¹ (dg_f − dH_f· w)`` for the free ones (one-sided at a weakly
   active bound, where the exact derivative does not exist).

The root find's result code (0 = converged) is returned beside the coefficients, never dropped:
under ``jit`` nothing can raise, so the pipelines carry it in their info object and
:func:`check_coefficients` turns a failure into a :class:`SolverError` at the NumPy boundary.

A region where a training example does not move (a zero column of ``B``) is made well posed by a
relative Tikhonov term of 1e-15 on ``H``: that coefficient is 0 (a region where every rough
example is zero gets ``w = 0``).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from .._base.errors import SolverError
from .._linalg import dense

MAX_ENUMERATED = 6
_REL_TIKHONOV = 1e-15


def region_membership(regions: np.ndarray, tris: np.ndarray, n_vertices: int, n_regions: int) -> np.ndarray:
    """``(R, V)`` 0/1: vertex ``v`` belongs to region ``r`` when a triangle of ``r`` uses it (regions
    overlap at their borders; each vertex counts once per region)."""
    memb = np.zeros((n_regions, n_vertices), np.float64)
    memb[np.repeat(regions, 3), tris.reshape(-1)] = 1.0
    return memb


def normal_equations(membership: Float[Array, "R V"], rest: Float[Array, "V 3"], rough_train: Float[Array, "M V 3"],
                     inputs: Float[Array, "K V 3"]) -> tuple[Float[Array, "R M M"], Float[Array, "K R M"]]:
    """``H_r = B_rᵀ B_r`` and ``g_kr = B_rᵀ d_kr`` for every region and input (displacements from rest)."""
    b = rough_train - rest[None]
    d = inputs - rest[None]
    h = jnp.einsum("rv,mvc,nvc->rmn", membership, b, b)
    g = jnp.einsum("rv,mvc,kvc->krm", membership, b, d)
    return h, g


def _regularise(h: Float[Array, "M M"]) -> Float[Array, "M M"]:
    m = h.shape[-1]
    scale = jnp.max(jnp.diagonal(h))
    eps = _REL_TIKHONOV * scale + jnp.finfo(h.dtype).tiny
    return h + eps * jnp.eye(m, dtype=h.dtype)


def _patterns(m: int, lo: float, hi: float) -> np.ndarray:
    """All {0 free, 1 at lo, 2 at hi} patterns that the bounds allow (an infinite bound is never active)."""
    choices = [0] + ([1] if np.isfinite(lo) else []) + ([2] if np.isfinite(hi) else [])
    return np.array(list(itertools.product(choices, repeat=m)), np.int32).reshape(-1, m)


def _pattern_lu(h: Float[Array, "M M"], lo: float, hi: float):
    """LU factors ``(P, M, M)``, ``(P, M)`` of every pattern's masked matrix ``F H F + (1 − F)`` for
    one (regularised) region: they depend on ``H`` alone, not on the input, so that a batch of inputs
    factorises them once per region instead of once per input."""
    free = jnp.asarray(_patterns(h.shape[-1], lo, hi) == 0, h.dtype)
    a = free[:, :, None] * h[None] * free[:, None, :] + jax.vmap(jnp.diag)(1.0 - free)
    return jax.vmap(dense.lu_factor)(a)


def _active_set_enumerated(h, g, lo: float, hi: float, lu=None):
    """Every pattern's masked solve ``F(Hw − g) + (1 − F)(w − c) = 0`` (``lu``: :func:`_pattern_lu`
    of ``h``, computed here when not given), and the feasible one of least objective."""
    pats = jnp.asarray(_patterns(h.shape[-1], lo, hi))
    free = (pats == 0).astype(h.dtype)
    c = jnp.where(pats == 1, lo if np.isfinite(lo) else 0.0, jnp.where(pats == 2, hi if np.isfinite(hi) else 0.0, 0.0))
    c = c.astype(h.dtype)
    lu, perm = _pattern_lu(h, lo, hi) if lu is None else lu
    rhs = free * (g[None] - c @ h.T) + (1.0 - free) * c
    w = dense.lu_solve(lu, perm, rhs)  # (P, M): the small path takes a batch
    tol = 1e-9 * (1.0 + jnp.max(jnp.abs(w), axis=-1, keepdims=True))
    feasible = jnp.all((w >= lo - tol) & (w <= hi + tol), axis=-1)
    f = 0.5 * jnp.einsum("pi,ij,pj->p", w, h, w) - w @ g
    best = jnp.argmin(jnp.where(feasible, f, jnp.inf))
    return free[best], c[best], jnp.clip(w[best], lo, hi)


def _active_set_descent(h, g, lo: float, hi: float, sweeps: int = 500):
    m = h.shape[-1]
    diag = jnp.diagonal(h)

    def sweep(_, w):
        for i in range(m):
            wi = w[i] - (h[i] @ w - g[i]) / diag[i]
            w = w.at[i].set(jnp.clip(wi, lo, hi))
        return w

    w = jax.lax.fori_loop(0, sweeps, sweep, jnp.clip(jnp.zeros(m, h.dtype), lo, hi))
    grad = h @ w - g
    at_lo = (w <= lo + 1e-10 * (1 + abs(lo) if np.isfinite(lo) else 1)) & (grad > 0)
    at_hi = (w >= hi - 1e-10 * (1 + abs(hi) if np.isfinite(hi) else 1)) & (grad < 0)
    free = (~(at_lo | at_hi)).astype(h.dtype)
    c = jnp.where(at_lo, lo if np.isfinite(lo) else 0.0, jnp.where(at_hi, hi if np.isfinite(hi) else 0.0, 0.0))
    return free, c.astype(h.dtype), w


def _kkt(w, args):
    h, g, free, c = args
    return free * (h @ w - g) + (1.0 - free) * (w - c)


def box_lsq_one(h: Float[Array, "M M"], g: Float[Array, " M"], lo: float, hi: float,
                lu=None) -> tuple[Float[Array, " M"], Float[Array, " M"], Int[Array, ""]]:
    """Exact minimiser of ``½ wᵀHw − gᵀw`` over ``lo ≤ w ≤ hi`` for one region, its free mask, and
    the KKT root find's result code (0 = converged; optimistix's ``RESULTS`` otherwise).

    Differentiable in ``h`` and ``g`` (see the module docstring). vmap over regions and inputs.
    ``lu``: :func:`pattern_factors`' factors of this region (``M ≤ MAX_ENUMERATED``), when at hand."""
    h = _regularise(h)
    if h.shape[-1] <= MAX_ENUMERATED:
        free, c, w0 = jax.lax.stop_gradient(_active_set_enumerated(h, g, lo, hi, lu))
    else:
        free, c, w0 = jax.lax.stop_gradient(_active_set_descent(h, g, lo, hi))
    sol = optx.root_find(_kkt, optx.Newton(rtol=1e-12, atol=1e-14, linear_solver=dense.PlainLU()), w0,
                         args=(h, g, free, c),
                         adjoint=optx.ImplicitAdjoint(), throw=False, max_steps=16)
    # The root is exact after one Newton step from w0; clip only rounding at the bounds.
    w = jnp.where(free > 0, sol.value, c)
    return w, free, _result_code(w, (h, g, free, c), sol.result._value)


def _result_code(w: Float[Array, " M"], args, code: Int[Array, ""]) -> Int[Array, ""]:
    """0 when ``w`` is finite and solves the KKT system to rounding (a backward-error test:
    ``|r| ≤ tol (|H||w| + |g| + |c|)`` per entry, ``tol``: 1e-8, or 1000 ulps), else the root find's code (at least 1).

    Newton's step test can stall at rounding on a nearly singular ``H`` (two training pairs that
    move a region alike) and report "max steps" although the residual is at rounding level; a
    non-finite input fails both tests."""
    h, g, free, c = args
    r = _kkt(w, args)
    scale = free * (jnp.abs(h) @ jnp.abs(w) + jnp.abs(g)) + (1.0 - free) * (jnp.abs(w) + jnp.abs(c))
    tol = max(1e-8, 1000 * float(jnp.finfo(w.dtype).eps))  # float32: 1.2e-4
    ok = jnp.all(jnp.isfinite(w)) & jnp.all(jnp.abs(r) <= tol * scale + jnp.finfo(w.dtype).tiny)
    return jnp.where(ok, 0, jnp.maximum(jnp.asarray(code, jnp.int32), 1)).astype(jnp.int32)


def region_coefficients(h: Float[Array, "R M M"], g: Float[Array, "K R M"], bounds: tuple[float, float], *,
                        return_result: bool = False):
    """Box-constrained coefficients of every region for every input: ``(K, R, M)``; with
    ``return_result``, also the root finds' result codes ``(K, R)`` (0 = converged)."""
    lo, hi = bounds
    lu = pattern_factors(h, lo, hi)
    f = jax.vmap(jax.vmap(lambda hh, gg, pp: box_lsq_one(hh, gg, lo, hi, pp)), in_axes=(None, 0, None))
    w, _, result = f(h, g, lu)
    return (w, result) if return_result else w


def pattern_factors(h: Float[Array, "R M M"], lo: float, hi: float):
    """The active-set search's LU factors of every region (:func:`_pattern_lu`), shared by all the
    inputs (``None`` when ``M > MAX_ENUMERATED``: no enumeration). No gradient: the search is discrete."""
    if h.shape[-1] > MAX_ENUMERATED:
        return None
    return jax.vmap(lambda hh: _pattern_lu(_regularise(hh), lo, hi))(jax.lax.stop_gradient(h))


def check_coefficients(result: Int[Array, "K R"], what: str) -> None:
    """Raise :class:`SolverError` when a coefficient root find failed (outside jit): ``result`` is
    the ``(K, R)`` result codes that :func:`region_coefficients` returns."""
    result = np.asarray(result)
    if result.any():
        k, r = (int(v) for v in np.argwhere(result != 0)[0])
        raise SolverError(f"{what}: the blending coefficients of input {k}, region {r} were not found (optimistix "
                          f"result code {int(result[k, r])}); check the input and training shapes for non-finite "
                          "or collapsed values")
