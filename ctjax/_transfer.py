"""The pipelines as pure functions over arrays: Deformation Transfer and Character Transfer.

``deformation_transfer`` and ``character_transfer`` check their input (NumPy, at the boundary),
then run jitted JAX code. ``character_transfer`` is differentiable with respect to the rest
positions, the training shapes, the rough inputs and the coefficients (see :func:`ct_apply` for the
jit/vmap/grad-friendly core that takes JAX arrays and does no checking).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _validate as check
from . import _soa as soa
from ._blend import BLENDS, basis_components, blend_components
from ._coefficients import normal_equations, region_coefficients, region_membership
from ._config import default_dtype
from ._errors import InputError, SolverError
from ._gradients import deformation_gradient_components, deformation_gradients, rest_inverse
from ._mapping import MappingBasis, check_mappings, decompose, mappings
from ._poisson import PoissonSystem, SolveInfo, Topology, solve, static_anchors, surfaces_host_errors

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
    mask = mask | orphans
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


# ---------------------------------------------------------------- Deformation Transfer


@functools.partial(jax.jit, static_argnames=("solver",))
def dt_apply(system: PoissonSystem, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight,
             solver: str):
    """DT core (same topology): target gradients = the source's, solved on the target."""
    t_src, a, p, x0 = dt_system(system, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight)
    return solve(system, a, system.rhs(t_src) + a[..., None] * p, x0, solver)


@jax.jit
def dt_system(system: PoissonSystem, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight):
    """What :func:`dt_apply` solves: target gradients ``(K, T, 3, 3)``, anchor weights ``(K, V)``,
    anchor positions ``(K, V, 3)`` and a start ``(K, V, 3)``."""
    tris = system.topology.triangles
    t_src = deformation_gradients(rest_inverse(source_rest, tris), source_poses, tris)
    a = anchor_weights(source_poses - source_rest, fixed_anchors, system.topology.orphans, anchor_weight)
    p = jnp.broadcast_to(target_rest, source_poses.shape)
    x0 = target_rest + (source_poses - source_rest)
    return t_src, a, p, x0


def finish_repair(rest, system, t_out, a, p, x, by_source, what: str):
    """Run :func:`ctjax._flips.repair_flips` on a DT result and warn about what it could not repair."""
    import warnings

    from ._flips import repair_flips

    out, report = repair_flips(rest, system.topology, t_out, a, p, x, by_source, what=what)
    left = np.flatnonzero(report.after)
    if len(left):
        warnings.warn(f"{what}: triangles still turned over after the flip repair in pose(s) "
                      f"{left.tolist()[:10]} ({int(report.after.sum())} in all)", RuntimeWarning, stacklevel=3)
    return out, report


@surfaces_host_errors
def deformation_transfer(source_rest, source_poses, target_rest, triangles, *, anchors=None, anchor_weight=1.0,
                         solver="auto", drop_degenerate=False, return_info=False, correspondence=None,
                         repair_flips=False):
    """Deformation Transfer (Sumner & Popović 2004).

    Same topology: ``source_rest`` ``(V, 3)``, ``source_poses`` ``(K, V, 3)`` or ``(V, 3)``,
    ``target_rest`` ``(V, 3)``, ``triangles`` ``(T, 3)`` shared. Returns the target poses, ``(K, V, 3)``
    (or ``(V, 3)``), as NumPy.

    Different topologies: pass ``correspondence`` (from :func:`ctjax.correspond`, built from marker
    pairs); ``triangles`` are then the *target's*, the source's are the correspondence's.

    Anchors default to each source pose's static vertices (displacement norm below 1e-6 × its largest;
    else the least-moving vertex), held at the target's rest positions. ``anchors`` (indices or a
    ``(V,)`` mask) fixes one set for every pose instead.

    ``repair_flips=True``: triangles the transfer turns over (normal > 90° from rest) where the source
    does not turn its triangle over are repaired by reweighted re-solves (:mod:`ctjax._flips`); the
    default is Sumner's plain transfer. With ``return_info`` the call then returns
    ``(poses, info, flip_report)`` (a :class:`ctjax.FlipReport`); triangles left turned over
    after the repair's rounds raise a ``RuntimeWarning`` naming the poses.
    """
    if correspondence is not None:
        from ._correspond import deformation_transfer_corresponded

        if drop_degenerate:
            raise InputError("drop_degenerate is not supported with a correspondence (fix the target mesh)")
        return deformation_transfer_corresponded(source_rest, source_poses, target_rest, triangles, correspondence,
                                                 anchors=anchors, anchor_weight=anchor_weight, solver=solver,
                                                 return_info=return_info, repair_flips=repair_flips)
    dtype = default_dtype()
    src_rest = check.vertices(source_rest, "source_rest", dtype=dtype)
    n_v = src_rest.shape[0]
    poses = check.vertices(source_poses, "source_poses", n_vertices=n_v, batched=None, dtype=dtype)
    single = poses.ndim == 2
    poses = poses[None] if single else poses
    tgt_rest = check.vertices(target_rest, "target_rest", n_vertices=n_v, dtype=dtype)
    tris = check.triangles(triangles, n_v)
    tris, _ = check.rest_mesh(tgt_rest, tris, "target_rest", drop_degenerate=drop_degenerate)
    tris, _ = check.rest_mesh(src_rest, tris, "source_rest", drop_degenerate=drop_degenerate)
    fixed = None if anchors is None else jnp.asarray(check.anchors(anchors, n_v))
    weight = check.positive(anchor_weight, "anchor_weight")
    solver = resolve_solver(solver)
    system = PoissonSystem.assemble(jnp.asarray(tgt_rest), cached_topology(tris, n_v))
    args = (system, jnp.asarray(src_rest), jnp.asarray(poses), jnp.asarray(tgt_rest), fixed, jnp.asarray(weight, dtype))
    x, info = dt_apply(*args, solver)
    check_solve(info, "deformation_transfer")
    out = np.asarray(x)
    report = None
    if repair_flips:
        from ._flips import turned_over

        t_src, a, p, _ = dt_system(*args)
        by_source = turned_over(poses, src_rest, tris)
        out, report = finish_repair(tgt_rest, system, t_src, a, p, out, by_source, "deformation_transfer")
    out = out[0] if single else out
    if not return_info:
        return out
    return (out, info, report) if repair_flips else (out, info)


# ---------------------------------------------------------------- Character Transfer core


def fit_basis(rest: Float[Array, "V 3"], rough_train, fine_train, tris) -> MappingBasis:
    """Mappings of every training pair and triangle, polar-decomposed (jit-able, differentiable)."""
    del rest  # G = E_F E_R⁻¹: the rest frame cancels
    return decompose(mappings(rough_train, fine_train, tris))


class CTInfo(eqx.Module):
    """Per-call information: ``coefficients`` ``(K, R, M)``, ``anchors`` ``(K, V)`` bool, and the solve's
    :class:`SolveInfo`."""

    coefficients: Float[Array, "K R M"]
    anchors: Bool[Array, "K V"]
    solve: SolveInfo


def blended_rhs(system: PoissonSystem, basis: MappingBasis, regions: Int[Array, " T"], coefficients: Float[Array, "K R M"],
                inputs: Float[Array, "K V 3"], blend: str) -> Float[Array, "K V 3"]:
    """The solve's right-hand side ``Σ W (G_blend T_in)ᵀ`` of every input (METHOD.md §5-6).

    On component arrays (``ctjax._soa``), one input at a time (``lax.map``): one input's
    per-triangle temporaries (13K triangles: ~100 KB each) stay in cache, where all 72 at once are
    68 MB each and page-fault on every call; measured on the ICT face, 72 inputs: 0.30 s against
    1.1 s all at once and 0.65-0.77 s for the ``(K, T, 3, 3)`` path. The body is checkpointed: the
    reverse pass recomputes one input's temporaries instead of storing every input's (hundreds of
    MB); value-and-gradient of 24 inputs w.r.t. coefficients and fine shapes 1.3 s -> 0.88 s."""
    tris = system.topology.triangles
    n_m = basis.rot_log.shape[0]
    # split every per-triangle constant once, outside the loop (see BasisComponents)
    bc = basis_components(basis.rot_log, basis.stretch_log, basis.g)
    rest_inv, w, inc = soa.split(system.rest_inv), soa.split(system.w), system.corner_incidence()

    def one(args):
        c, x = args  # (R, M), (V, 3)
        wm = [c[regions, m][None] for m in range(n_m)]  # (1, T) each
        g = blend_components(bc, wm, blend)
        t_in = deformation_gradient_components(rest_inv, x[None], tris)
        return system.rhs_components(soa.matmul(g, t_in), w, inc)[0]

    return jax.lax.map(jax.checkpoint(one), (coefficients, inputs))


@functools.partial(jax.jit, static_argnames=("bounds", "solver", "blend"))
def ct_apply(system: PoissonSystem, basis: MappingBasis, rest, rough_train, membership, regions, inputs,
             coefficients, fixed_anchors, anchor_weight, *, bounds, solver, blend):
    """Character Transfer of a batch of rough inputs ``(K, V, 3)`` with a fitted basis.

    ``coefficients``: ``(K, R, M)`` to set them by hand, or ``None`` for the per-region box least
    squares. No input checks: this is the jit/vmap/grad core; the public functions check first."""
    if coefficients is None:
        h, g = normal_equations(membership, rest, rough_train, inputs)
        coefficients = region_coefficients(h, g, bounds)
    rhs = blended_rhs(system, basis, regions, coefficients, inputs, blend)
    a = anchor_weights(inputs - rest, fixed_anchors, system.topology.orphans, anchor_weight)
    x, sinfo = solve(system, a, rhs + a[..., None] * inputs, inputs, solver)
    return x, CTInfo(coefficients=coefficients, anchors=a > 0, solve=sinfo)


def character_transfer(rest, triangles, rough_train, fine_train, rough_inputs, regions, *, coefficients=None,
                       bounds=(0.0, 1.0), anchors=None, anchor_weight=1.0, solver="cg", blend="slerp", gain_shrink=None):
    """Character Transfer as one pure, differentiable function of arrays.

    ``rest`` ``(V, 3)``; ``triangles`` ``(T, 3)`` ints (structure: must be concrete); ``rough_train``,
    ``fine_train`` ``(M, V, 3)``; ``rough_inputs`` ``(K, V, 3)``; ``regions`` ``(T,)`` concrete ints
    ``0..R-1``; ``coefficients`` ``(K, R, M)`` or ``(R, M)`` or ``None`` (least squares). Returns
    ``(outputs (K, V, 3), CTInfo)`` as JAX arrays.

    ``jax.grad`` flows to ``rest``, ``rough_train``, ``fine_train``, ``rough_inputs`` and
    ``coefficients``. Under ``jax.jit`` pass ``triangles`` and ``regions`` as static/closed-over
    NumPy arrays. Input checks run when the arrays are concrete; solver default is ``"cg"`` (pure JAX)
    so the whole function also runs on accelerators; ``"direct"`` works too. The float arrays are
    computed in one dtype, the widest given (a float32 ``rest`` with float64 shapes: float64).

    ``gain_shrink``: ``None`` (the paper), or the shrink ``k > 0`` of the character's amplitude
    (``ctjax._gain``; as ``CharacterTransfer.fit(gain=k)``): the gain is fitted to the pairs inside
    the function, every rough shape is amplified by it, and ``jax.grad`` also flows to ``k``.
    """
    tris = np.asarray(triangles)
    regions_np = np.asarray(regions)
    rest = jnp.asarray(rest)
    n_v = rest.shape[0]
    tris = check.triangles(tris, n_v)
    regions_np, n_regions = check.regions(regions_np, len(tris))
    if blend not in BLENDS:
        raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
    bounds = check.bounds(bounds)
    solver = resolve_solver(solver)
    topo = cached_topology(tris, n_v)
    # one float dtype for every array: the widest given (a float32 rest with float64 inputs would
    # otherwise assemble and solve the vertex system in float32, silently: seen 0.016 cm (direct) and
    # 0.31 cm (CG) off the float64 result on the ICT scenario, whose arrays are stored as float32)
    arrays = [rest] + [jnp.asarray(a) for a in (rough_train, fine_train, rough_inputs)]
    if coefficients is not None:
        arrays.append(jnp.asarray(coefficients))
    dtype = jnp.result_type(*arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = default_dtype()
    rest, rough_train, fine_train, rough_inputs = (a.astype(dtype) for a in arrays[:4])
    memb = jnp.asarray(region_membership(regions_np, tris, n_v, n_regions), rest.dtype)
    if coefficients is not None:
        coefficients = arrays[4].astype(dtype)
        if coefficients.ndim == 2:
            coefficients = jnp.broadcast_to(coefficients, (rough_inputs.shape[0],) + coefficients.shape)
    fixed = None if anchors is None else jnp.asarray(check.anchors(anchors, n_v))
    if gain_shrink is not None:
        if not isinstance(gain_shrink, jax.core.Tracer):
            if np.shape(gain_shrink) != ():
                raise InputError(f"gain_shrink: expected None or a positive number, got {gain_shrink!r}")
            check.positive(gain_shrink, "gain_shrink")
        gain_shrink = jnp.asarray(gain_shrink, rest.dtype)
    return _ct_core(topo, rest, rough_train, fine_train, memb, jnp.asarray(regions_np), rough_inputs, coefficients,
                    fixed, jnp.asarray(anchor_weight, rest.dtype), gain_shrink, bounds=bounds, solver=solver, blend=blend)


@functools.partial(jax.jit, static_argnames=("bounds", "solver", "blend"))
def _ct_core(topo, rest, rough_train, fine_train, memb, regions, inputs, coefficients, fixed, anchor_weight, gain_shrink,
             *, bounds, solver, blend):
    """Everything after the checks, as one compiled function (so ``jax.grad`` of the pure form
    compiles once instead of dispatching the system assembly and the polar decompositions op by op)."""
    if gain_shrink is not None:
        from ._gain import amplify, gain_field

        g = gain_field(rest, rough_train, fine_train, gain_shrink)
        rough_train, inputs = amplify(rest, rough_train, g), amplify(rest, inputs, g)
    system = PoissonSystem.assemble(rest, topo)
    basis = fit_basis(rest, rough_train, fine_train, topo.triangles)
    return ct_apply(system, basis, rest, rough_train, memb, regions, inputs, coefficients, fixed, anchor_weight,
                    bounds=bounds, solver=solver, blend=blend)


_TOPOLOGY_CACHE: dict = {}


def cached_topology(tris: np.ndarray, n_vertices: int) -> Topology:
    """:meth:`Topology.build` (pure NumPy, with a Python aggregation loop), cached by triangle list."""
    import hashlib

    key = (hashlib.blake2b(np.ascontiguousarray(tris, np.int32).tobytes(), digest_size=16).digest(), n_vertices)
    topo = _TOPOLOGY_CACHE.get(key)
    if topo is None:
        if len(_TOPOLOGY_CACHE) > 16:
            _TOPOLOGY_CACHE.clear()
        topo = _TOPOLOGY_CACHE[key] = Topology.build(tris, n_vertices)
    return topo
