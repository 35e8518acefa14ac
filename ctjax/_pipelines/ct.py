"""Character Transfer as pure functions over arrays (docs/method.md): the fitted basis, the blended
right-hand side, the jit/vmap/grad core and the checked public function."""

from __future__ import annotations

import functools
import hashlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._geometry.gradients import deformation_gradient_components
from .._linalg import soa
from .._solve.solve import anchor_weights, resolve_solver, solve
from .._solve.system import PoissonSystem, SolveInfo
from .._solve.topology import Topology
from .._stages.blend import BLENDS, basis_components, blend_components
from .._stages.coefficients import (
    normal_equations,
    region_coefficients,
    region_membership,
)
from .._stages.mapping import MappingBasis, decompose, mappings


def fit_basis(rest: Float[Array, "V 3"], rough_train, fine_train, tris) -> MappingBasis:
    """Mappings of every training pair and triangle, polar-decomposed (jit-able, differentiable)."""
    del rest  # G = E_F E_R⁻¹: the rest frame cancels
    return decompose(mappings(rough_train, fine_train, tris))


class CTInfo(eqx.Module):
    """Per-call information: ``coefficients`` ``(K, R, M)``, ``anchors`` ``(K, V)`` bool, the solve's
    :class:`SolveInfo`, and ``coefficients_result`` ``(K, R)``: the coefficient root finds' result
    codes (0 = converged, and always 0 for coefficients given by hand; see ``check_coefficients``)."""

    coefficients: Float[Array, "K R M"]
    anchors: Bool[Array, "K V"]
    solve: SolveInfo
    coefficients_result: Int[Array, "K R"]


def blended_rhs(system: PoissonSystem, basis: MappingBasis, regions: Int[Array, " T"],
                coefficients: Float[Array, "K R M"], inputs: Float[Array, "K V 3"],
                blend: str) -> Float[Array, "K V 3"]:
    """The solve's right-hand side ``Σ W (G_blend T_in)ᵀ`` of every input (docs/method.md §5-6).

    On component arrays (``ctjax._linalg.soa``), one input at a time (``lax.map``): one input's
    per-triangle temporaries stay in cache, where a whole batch's would not. The body is
    checkpointed: the reverse pass recomputes one input's temporaries instead of storing every
    input's (timings of both choices: docs/notes.md)."""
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
        coefficients, result = region_coefficients(h, g, bounds, return_result=True)
    else:
        result = jnp.zeros(coefficients.shape[:-1], jnp.int32)
    rhs = blended_rhs(system, basis, regions, coefficients, inputs, blend)
    a = anchor_weights(inputs - rest[None], fixed_anchors, system.topology.orphans, anchor_weight)
    x, sinfo = solve(system, a, rhs + a[..., None] * inputs, inputs, solver)
    return x, CTInfo(coefficients=coefficients, anchors=a > 0, solve=sinfo, coefficients_result=result)


@functools.partial(jax.jit, static_argnames=("n_regions", "n_examples"))
def unmapped_apply(system: PoissonSystem, inputs: Float[Array, "K V 3"], fixed_anchors: Bool[Array, " V"] | None,
                   anchor_weight, rest: Float[Array, "V 3"], n_regions: int, n_examples: int):
    """:func:`ct_apply` with every coefficient zero, without its solve: the blended mappings are then
    the identity, the right-hand side is the inputs' own, ``b = L x_in``, and the anchored solve
    ``(L + A) x = L x_in + A x_in`` returns the inputs exactly, whatever the anchors (a floating
    component's gauge is held at the input too). Returns ``(inputs, CTInfo)`` with the info that
    solve reports: zero coefficients, the anchors, converged with a zero residual. ``n_regions``
    and ``n_examples`` are static (the coefficients' shape)."""
    k = inputs.shape[0]
    a = anchor_weights(inputs - rest[None], fixed_anchors, system.topology.orphans, anchor_weight)
    zeros3 = jnp.zeros((k, 3), jnp.int32)
    info = CTInfo(coefficients=jnp.zeros((k, n_regions, n_examples), inputs.dtype), anchors=a > 0,
                  solve=SolveInfo(result=zeros3, steps=zeros3, residual=jnp.zeros((k, 3), inputs.dtype)),
                  coefficients_result=jnp.zeros((k, n_regions), jnp.int32))
    return inputs, info


def character_transfer(rest, triangles, rough_train, fine_train, rough_inputs, regions, *, coefficients=None,
                       bounds=(0.0, 1.0), anchors=None, anchor_weight=1.0, solver="auto", blend="slerp",
                       gain_shrink=None):
    """The paper's method (docs/method.md; ``CharacterTransfer.fit(method="paper")``, ``ctjax.PaperMethod``)
    as one pure, differentiable function of arrays. The default method's pure form is
    ``ctjax.displacement_transfer``.

    ``rest`` ``(V, 3)``; ``triangles`` ``(T, 3)`` ints (structure: must be concrete); ``rough_train``,
    ``fine_train`` ``(M, V, 3)``; ``rough_inputs`` ``(K, V, 3)``; ``regions`` ``(T,)`` concrete ints
    ``0..R-1``; ``coefficients`` ``(K, R, M)`` or ``(R, M)`` or ``None`` (least squares). Returns
    ``(outputs (K, V, 3), CTInfo)`` as JAX arrays.

    ``jax.grad`` flows to ``rest``, ``rough_train``, ``fine_train``, ``rough_inputs`` and
    ``coefficients``. Under ``jax.jit`` pass ``triangles`` and ``regions`` as static/closed-over
    NumPy arrays. Input checks run when the arrays are concrete. ``solver``: ``"auto"`` (direct on
    CPU, CG on accelerators), ``"cg"`` or ``"direct"``. The float arrays are computed in one dtype,
    the widest given (a float32 ``rest`` with float64 shapes: float64); nothing here turns x64 on, so
    NumPy float64 arrays become float32 unless x64 is on (``ctjax.precision`` tells the warning).

    ``gain_shrink``: ``None`` (the paper), or the shrink ``k > 0`` of the character's amplitude
    (``ctjax._stages.amplitude``; as ``CharacterTransfer.fit(gain=k)``): the gain is fitted to the pairs inside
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
    dtype = np.result_type(*(a.dtype for a in arrays))  # NumPy's lattice, whatever JAX's promotion mode
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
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
                    fixed, jnp.asarray(anchor_weight, rest.dtype), gain_shrink, bounds=bounds, solver=solver,
                    blend=blend)


@functools.partial(jax.jit, static_argnames=("bounds", "solver", "blend"))
def _ct_core(topo, rest, rough_train, fine_train, memb, regions, inputs, coefficients, fixed, anchor_weight,
             gain_shrink, *, bounds, solver, blend):
    """Everything after the checks, as one compiled function (so ``jax.grad`` of the pure form
    compiles once instead of dispatching the system assembly and the polar decompositions op by op)."""
    if gain_shrink is not None:
        from .._stages.amplitude import amplify, gain_field

        g = gain_field(rest, rough_train, fine_train, gain_shrink)
        rough_train, inputs = amplify(rest, rough_train, g), amplify(rest, inputs, g)
    system = PoissonSystem.assemble(rest, topo)
    basis = fit_basis(rest, rough_train, fine_train, topo.triangles)
    return ct_apply(system, basis, rest, rough_train, memb, regions, inputs, coefficients, fixed, anchor_weight,
                    bounds=bounds, solver=solver, blend=blend)


_TOPOLOGY_CACHE: dict = {}


def cached_topology(tris: np.ndarray, n_vertices: int) -> Topology:
    """:meth:`Topology.build` (pure NumPy, with a Python aggregation loop), cached by triangle list."""
    key = (hashlib.blake2b(np.ascontiguousarray(tris, np.int32).tobytes(), digest_size=16).digest(), n_vertices)
    topo = _TOPOLOGY_CACHE.get(key)
    if topo is None:
        if len(_TOPOLOGY_CACHE) > 16:
            _TOPOLOGY_CACHE.clear()
        topo = _TOPOLOGY_CACHE[key] = Topology.build(tris, n_vertices)
    return topo
