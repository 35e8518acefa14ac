"""Deformation Transfer (Sumner & Popović 2004) on one topology: the source's deformation gradients
solved on the target; through a correspondence in :mod:`.correspond`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import default_dtype, numpy_boundary
from .._geometry.gradients import deformation_gradient_components, deformation_gradients, rest_inverse
from .._linalg import soa
from .._solve.direct import surfaces_host_errors
from .._solve.parts import attachment
from .._solve.solve import anchor_weights, check_solve, resolve_solver, solve
from .._solve.system import PoissonSystem
from .ct import cached_topology
from .flips import finish_repair


@functools.partial(jax.jit, static_argnames=("solver",))
def dt_apply(system: PoissonSystem, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight,
             solver: str):
    """DT core (same topology): target gradients = the source's, solved on the target.

    The gradients and the right-hand side are formed on component arrays (``ctjax._linalg.soa``):
    batched 3×3 products cost XLA's CPU backend scalar loops (on the ICT head, 53 poses: 12 s)."""
    tris = system.topology.triangles
    rest_inv, w, inc = soa.split(rest_inverse(source_rest, tris)), soa.split(system.w), system.corner_incidence()

    def one(pose):  # one pose at a time: its per-triangle temporaries stay in cache
        return system.rhs_components(deformation_gradient_components(rest_inv, pose[None], tris), w, inc)[0]

    a, p, x0 = _anchors_and_start(system, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight)
    return solve(system, a, jax.lax.map(one, source_poses) + a[..., None] * p, x0, solver)


@jax.jit
def dt_system(system: PoissonSystem, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight):
    """What :func:`dt_apply` solves: target gradients ``(K, T, 3, 3)``, anchor weights ``(K, V)``,
    anchor positions ``(K, V, 3)`` and a start ``(K, V, 3)``."""
    tris = system.topology.triangles
    t_src = deformation_gradients(rest_inverse(source_rest, tris), source_poses, tris)
    return (t_src,) + _anchors_and_start(system, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight)


def _anchors_and_start(system, source_rest, source_poses, target_rest, fixed_anchors, anchor_weight):
    a = anchor_weights(source_poses - source_rest[None], fixed_anchors, system.topology.orphans, anchor_weight)
    p = jnp.broadcast_to(target_rest, source_poses.shape)
    x0 = target_rest[None] + (source_poses - source_rest[None])
    return a, p, x0


@numpy_boundary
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
    does not turn its triangle over are repaired by reweighted re-solves (:mod:`ctjax._pipelines.flips`); the
    default is Sumner's plain transfer. With ``return_info`` the call then returns
    ``(poses, info, flip_report)`` (a :class:`ctjax.FlipReport`); triangles left turned over
    after the repair's rounds raise a ``RuntimeWarning`` naming the poses.
    """
    if correspondence is not None:
        from .correspond import deformation_transfer_corresponded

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
    topo = cached_topology(tris, n_v)
    system = PoissonSystem.assemble(jnp.asarray(tgt_rest), topo, attachment=attachment(tgt_rest, topo))
    args = (system, jnp.asarray(src_rest), jnp.asarray(poses), jnp.asarray(tgt_rest), fixed, jnp.asarray(weight, dtype))
    x, info = dt_apply(*args, solver)
    check_solve(info, "deformation_transfer")
    out = np.asarray(x)
    report = None
    if repair_flips:
        from .flips import turned_over

        t_src, a, p, _ = dt_system(*args)
        by_source = turned_over(poses, src_rest, tris)
        out, report = finish_repair(tgt_rest, system, t_src, a, p, out, by_source, "deformation_transfer", solver)
    out = out[0] if single else out
    if not return_info:
        return out
    return (out, info, report) if repair_flips else (out, info)
