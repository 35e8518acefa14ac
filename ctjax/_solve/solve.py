"""The solver policy: which solver runs, the anchors each input gets, and the convergence check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._base.errors import InputError, SolverError
from .._base.precision import warn_if_narrow
from .cg import solve_cg
from .direct import solve_direct
from .parts import add_gauges, place_floating
from .system import PoissonSystem, SolveInfo, static_anchors

SOLVERS = ("auto", "cg", "direct")


def resolve_solver(solver: str) -> str:
    if solver not in SOLVERS:
        raise InputError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if solver == "auto":
        return "direct" if jax.default_backend() == "cpu" else "cg"
    return solver


def anchor_weights(displacement: Float[Array, "K V 3"], fixed: Bool[Array, " V"] | None, orphans: Bool[Array, " V"],
                   weight: float) -> Float[Array, "K V"]:
    """Per-input anchor weights: a fixed mask for every input, or each input's static vertices."""
    if fixed is None:
        mask = jax.vmap(static_anchors)(displacement)
    else:
        mask = jnp.broadcast_to(fixed, displacement.shape[:2])
    mask = mask | orphans[None]
    return weight * mask.astype(displacement.dtype)


def check_solve(info: SolveInfo, what: str, tol: float = 1e-6) -> None:
    """Raise :class:`SolverError` when a solve did not converge (outside jit): a failed result code,
    or a relative residual above ``tol`` (at least 1000 ulps of the dtype, for float32)."""
    result, steps, res = (np.asarray(a) for a in (info.result, info.steps, info.residual))
    tol = max(tol, 1000 * float(np.finfo(res.dtype).eps))
    bad = (result != 0) | ~np.isfinite(res) | (res > tol)
    if bad.any():
        k, c = (int(v) for v in np.argwhere(bad)[0])
        raise SolverError(f"{what}: the vertex solve did not converge for input {k}, coordinate {'xyz'[c]} "
                          f"(result code {int(result[k, c])}, {int(steps[k, c])} steps, relative residual "
                          f"{float(res[k, c]):.3g}); try solver='direct' or check the input for collapsed triangles")


def solve(system: PoissonSystem, anchor_w, rhs, x0, solver: str):
    """Solve ``(L + diag(anchor_w_k)) x_k = rhs_k`` for every input, ``x0`` ``(K, V, 3)`` the start.

    A connected component without an anchor in an input gets a gauge anchor for the solve and is
    then translated into place from ``x0`` (:mod:`ctjax._solve.parts`). Warns
    (:class:`ctjax.Float32SolveWarning`) when traced in float32 unasked."""
    if solver not in ("cg", "direct"):
        raise InputError(f"solver must be 'cg' or 'direct' (or 'auto' at the API), got {solver!r}")
    warn_if_narrow(rhs.dtype, f"the vertex solve (solver {solver!r}) runs")
    topo = system.topology
    several = topo.n_components > 1
    if several:
        anchor_w, rhs, free = add_gauges(anchor_w, rhs, x0, topo)
    x, info = solve_cg(system, anchor_w, rhs, x0) if solver == "cg" else solve_direct(system, anchor_w, rhs)
    if several:
        x = place_floating(x, x0, free, topo, system.attachment)
    return x, info
