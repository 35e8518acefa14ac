"""Scale-out on JAX's own distribution: a batch of inputs (or a sweep of coefficient sets) sharded over
devices, and over processes started with ``jax.distributed.initialize`` (see ``docs/scale.md``).

Every input of a batch is independent of the others (its own coefficients, anchors and vertex
solve). The sharded path replicates the fitted model on the mesh, computes the coefficients with
the batch sharded (a jitted program left to XLA's SPMD partitioner: the box least squares, or an
estimator), then runs blend, right-hand side and vertex solve under ``jax.shard_map`` over the batch
axis: each device transfers its slice with no communication (the CG loop of one shard stops when
*its* columns converge, no all-reduce per iteration), and the output stays sharded the way the input
was. The same code runs on one process with several devices (GPUs, or CPU devices simulated with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``) and on several processes, where the mesh
spans devices the process cannot address (CPU collectives: gloo, jaxlib's default).

Solvers under sharding: ``"auto"`` picks CG whenever the mesh has more than one device (the direct
solve is a host callback and does not run on accelerators). ``"direct"`` works per shard: each
device's slice calls the direct-solve callback on its own inside ``shard_map`` (the factorisation cache
is per process, so shards of one process share factorisations); on accelerators that is a
device-to-host copy per shard.

The pure form needs none of this: ``jax.jit(model.transfer)`` on inputs sharded with
``jax.device_put(x, NamedSharding(mesh, P("batch")))`` is partitioned by XLA's SPMD partitioner
(there the CG's ``while`` condition, ``any(active)``, becomes one all-reduce per iteration; the
result equals one device's to rounding), and ``jax.vmap(model.transfer)`` over a leading axis of
coefficient sets shards the same way (:func:`sweep` does it with ``shard_map``).
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import numpy_boundary
from .._methods.base import AbstractTransferMethod, CoefficientOption, blend_option, coefficient_option
from .._methods.paper import PaperMethod, as_region_method
from .._solve.direct import surfaces_host_errors
from .._solve.solve import check_solve, resolve_solver
from .._stages.coefficients import check_coefficients

__all__ = ["batch_sharding", "gather", "global_batch", "resolve_shard_solver", "sweep", "transfer_sharded",
           "transfer_vertex_sharded", "vertex_sharded"]

AXIS = "batch"


# ---------------------------------------------------------------- shardings


def batch_sharding(sharding="auto") -> tuple[Mesh, object, int]:
    """``(mesh, axis, n_shards)`` for a batch sharding: ``"auto"`` (all of ``jax.devices()``, every
    process's, on one mesh axis ``"batch"``), a :class:`~jax.sharding.NamedSharding` whose spec shards
    the leading (batch) axis only, or a :class:`~jax.sharding.SingleDeviceSharding`. ``axis`` is the
    spec's first entry (a mesh axis name, a tuple of them, or ``None``: replicated)."""
    if isinstance(sharding, str):
        if sharding != "auto":
            raise InputError(f"sharding: expected None, 'auto' or a jax.sharding.Sharding, got {sharding!r}")
        return Mesh(np.array(jax.devices()), (AXIS,)), AXIS, jax.device_count()
    if isinstance(sharding, SingleDeviceSharding):
        return Mesh(np.array(list(sharding.device_set)), (AXIS,)), AXIS, 1
    if isinstance(sharding, NamedSharding):
        spec = tuple(sharding.spec)
        if any(s is not None for s in spec[1:]):
            raise InputError(f"sharding: only the batch (leading) axis may be sharded, got spec {sharding.spec}")
        axis = spec[0] if spec else None
        names = () if axis is None else (axis if isinstance(axis, tuple) else (axis,))
        n = int(np.prod([sharding.mesh.shape[a] for a in names], dtype=np.int64))
        return sharding.mesh, axis, n
    raise InputError(f"sharding: expected 'auto', a NamedSharding or a SingleDeviceSharding, got "
                     f"{type(sharding).__name__} (build one with jax.sharding.NamedSharding(mesh, P('batch')))")


def resolve_shard_solver(solver: str, mesh: Mesh) -> str:
    """``"auto"``: CG when the mesh has more than one device, else the single-device rule."""
    if solver == "auto" and mesh.devices.size > 1:
        return "cg"
    return resolve_solver(solver)


def _replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


@functools.lru_cache(maxsize=64)
def _to_sharding(sharding, n: int):
    """Jitted: pad the leading axis to ``n`` with copies of the last item, laid out as ``sharding``
    (any input sharding, processes included)."""

    def pad(x):
        if n > x.shape[0]:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], axis=0)])
        return x

    return jax.jit(pad, out_shardings=sharding)


def _reshard(tree, sharding):
    """The same arrays laid out as ``sharding`` (XLA moves the data, across processes too)."""
    return jax.jit(lambda t: t, out_shardings=sharding)(tree)


def _place(x, n: int, sharding: NamedSharding):
    """A global array of ``n`` rows, sharded: NumPy (every process holds the whole batch) is padded on
    the host and each process places only its own rows; a ``jax.Array`` (possibly spanning processes)
    is padded and resharded by XLA."""
    if isinstance(x, jax.Array):
        if x.shape[0] == n and x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        return _to_sharding(sharding, n)(x)
    if x.shape[0] < n:
        x = np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)])
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


@jax.jit
def _finite(x):
    return jnp.all(jnp.isfinite(x))


def _check_positions(x, name: str, n_v: int, dtype, *, batched):
    """NumPy arrays get the full boundary check; a ``jax.Array`` (maybe not addressable from this
    process) its shape, and finiteness by a global reduction."""
    if not isinstance(x, jax.Array):
        return check.vertices(x, name, n_vertices=n_v, batched=batched, dtype=dtype)
    ok_ndim = {None: (2, 3), True: (3,)}[batched]
    if x.ndim not in ok_ndim or x.shape[-1] != 3 or x.shape[-2] != n_v or (x.ndim == 3 and x.shape[0] == 0):
        raise InputError(f"{name}: expected shape {'(K, V, 3)' if batched else '(V, 3) or (K, V, 3)'} with "
                         f"V = {n_v}, got {x.shape}")
    if not bool(_finite(x)):
        raise InputError(f"{name}: non-finite value (in a jax.Array: position not reported)")
    return x.astype(dtype)


def _options(fixed, weight, dtype, mesh: Mesh):
    """The anchor mask and weight, replicated on the mesh."""
    rep = _replicated(mesh)
    w = np.asarray(weight, dtype)
    w = jax.make_array_from_callback((), rep, lambda idx: w)
    if fixed is None:
        return None, w
    f = np.asarray(fixed, bool)
    return jax.make_array_from_callback(f.shape, rep, lambda idx: f[idx]), w


def _check_options(method, anchors, anchor_weight, blend):
    fixed = None if anchors is None else check.anchors(anchors, method.rest.shape[0])
    weight = check.positive(anchor_weight, "anchor_weight")
    blend = blend_option(blend, method.blend)
    return fixed, weight, blend


def _check_coefficients(method, coefficients, lead: tuple[int, ...], dtype):
    r, m = method.n_regions, method.n_examples
    if isinstance(coefficients, jax.Array):
        if coefficients.shape[-2:] != (r, m) or coefficients.shape[:-2] not in ((), lead):
            raise InputError(f"coefficients: expected shape ({r}, {m}) or {lead + (r, m)}, got {coefficients.shape}")
        if not bool(_finite(coefficients)):
            raise InputError("coefficients: non-finite value")
        coef = coefficients.astype(dtype)
        return coef if coef.ndim == len(lead) + 2 else jnp.broadcast_to(coef, lead + (r, m))
    coef = np.asarray(coefficients, dtype)
    if coef.shape == (r, m):
        coef = np.broadcast_to(coef, lead + (r, m))
    if coef.shape != lead + (r, m):
        raise InputError(f"coefficients: expected shape ({r}, {m}) or {lead + (r, m)}, got {coef.shape}")
    if not np.all(np.isfinite(coef)):
        raise InputError("coefficients: non-finite value")
    return np.ascontiguousarray(coef)


# ---------------------------------------------------------------- the sharded programs
#
# Two programs per call. (1) The per-region box least squares (optimistix Newton → lineax LU) runs
# once per device on its shard (``_per_device``; an SPMD-partitioned version deadlocked on 2 CPU
# devices, see there), not under ``shard_map``: there lineax 0.1.1
# fails its own structure check (``pytree does not match out_structure``: a shape with a manual-mesh
# sharding against one without; with ``check_vma=True`` a tangent/primal varying-axes mismatch in
# the Newton linearisation; lineax issue #185). (2) Blend, right-hand side and vertex solve, with the
# coefficients given, run under ``shard_map``: each shard on its own, the direct solve's host callback
# per shard.


_REPLICATED: OrderedDict = OrderedDict()


def _replicate(tree, mesh: Mesh):
    """A method's (or an estimator's) arrays replicated on every device of the mesh (cached per set of
    arrays and mesh, so that repeated calls do not copy them again; across processes each process
    places its own copies)."""
    leaves, treedef = jax.tree.flatten(tree)
    key = (tuple(id(a) for a in leaves), treedef, mesh)
    hit = _REPLICATED.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], leaves)):
        _REPLICATED.move_to_end(key)
        return hit[1]
    rep = _replicated(mesh)

    def place(a):
        if not isinstance(a, jax.Array):
            return a
        host = np.asarray(a)
        return jax.make_array_from_callback(host.shape, rep, lambda idx: host[idx])

    out = jax.tree.map(place, tree)
    _REPLICATED[key] = (leaves, out)
    while len(_REPLICATED) > 4:
        _REPLICATED.popitem(last=False)
    return out


@jax.jit
def _lsq(method: PaperMethod, x):
    return method.coefficients(x)  # the paper's estimator (amplified shapes and all)


@jax.jit
def _estimated(method: PaperMethod, estimator, x):
    return estimator.coefficients(method, x)


def _on_device(tree, device):
    """Each replicated ``jax.Array`` leaf of ``tree`` as its copy on ``device`` (other leaves as they are)."""
    def pick(a):
        if not isinstance(a, jax.Array):
            return a
        for sh in a.addressable_shards:
            if sh.device == device:
                return sh.data
        raise ValueError(f"no copy of a model array on {device}")
    return jax.tree.map(pick, tree)


def _per_device(fn, trees, x: jax.Array, sharding: NamedSharding, out_tail: tuple[int, ...]):
    """``fn(*trees, x_shard)`` on each addressable device, on that device's shard of ``x`` (the trees
    replicated), assembled into one global array sharded like ``x`` along the batch axis.

    The box least squares is an optimistix Newton loop whose stopping test reduces over the batch:
    left to XLA's SPMD partitioner, that is an all-reduce inside a while loop, where one device's
    program can wait for another's that never gets a thread (seen on simulated CPU devices:
    docs/notes.md). Run per device, the loops are independent and need no collective; dispatch is
    asynchronous, so the devices still run concurrently."""
    outs = [fn(*(_on_device(t, sh.device) for t in trees), sh.data) for sh in x.addressable_shards]
    return jax.make_array_from_single_device_arrays((x.shape[0],) + out_tail, sharding, outs)


def _coefficient_kind(method: PaperMethod, option: CoefficientOption):
    """``("lsq", None)``, ``("estimator", estimator)`` or ``("array", coefficients)`` of a read
    ``coefficients=`` option (``"none"``: zero coefficients; ``"learned"`` must have been resolved to
    the model's estimator by the caller)."""
    if option.kind == "none":
        return "array", np.zeros((method.n_regions, method.n_examples))
    if option.kind == "learned":
        raise InputError("coefficients='learned': pass the model's estimator (model.transfer resolves it)")
    return option.kind, option.value


@functools.lru_cache(maxsize=64)
def _program(mesh: Mesh, axis, solver: str, blend: str, has_fixed: bool, sweep: bool):
    """One jitted ``shard_map`` per (mesh, axis, options); XLA's cache handles the shapes."""
    spec = P(axis)

    def one(method, x, coef, fixed, weight):
        return method.transfer(x, coef, anchors=fixed, anchor_weight=weight, solver=solver, blend=blend)

    def local(model, x, coef, fixed, weight):
        if sweep:
            return jax.vmap(one, in_axes=(None, None, 0, None, None))(model, x, coef, fixed, weight)
        return one(model, x, coef, fixed, weight)

    in_specs = (P(), P() if sweep else spec, spec, P() if has_fixed else None, P())
    # check_vma=False: the direct-solve callback (solver="direct") carries no varying-manual-axes type.
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=spec, check_vma=False))


@functools.partial(jax.jit, static_argnames=("n",))
def _trim(tree, n: int):
    return jax.tree.map(lambda a: a[:n], tree)


def _report(solve, mesh: Mesh):
    """The solve report as NumPy on every process: read from the shards when this process holds them
    all (no XLA collective), else replicated by an all-gather (every process calls this)."""
    if all(a.is_fully_addressable for a in jax.tree.leaves(solve)):
        return jax.tree.map(np.asarray, solve)
    return jax.tree.map(np.asarray, _reshard(solve, _replicated(mesh)))


def _trimmed(tree, n: int, mesh: Mesh):
    """The first ``n`` rows, replicated on the mesh (JAX cannot shard ``n`` rows over more shards than
    divide ``n``). One process: through the host, device copies only; several: an XLA all-gather."""
    leaves = jax.tree.leaves(tree)
    if all(a.is_fully_addressable for a in leaves):
        rep = _replicated(mesh)
        return jax.tree.map(lambda a: jax.device_put(np.asarray(a)[:n], rep), tree)
    return _trim(tree, n)


def _finish(out, info, n: int, n_padded: int, mesh: Mesh, what: str):
    # Every process reads the whole (K, 3) solve report and raises the same SolverError.
    check_coefficients(_report(info.coefficients_result, mesh), what)
    check_solve(_report(info.solve, mesh), what)
    if n_padded != n:
        out, info = _trimmed((out, info), n, mesh)
    return out, info


class Prepared(NamedTuple):
    """What :func:`transfer_sharded` and :func:`sweep` both check first (:func:`_prepare`): the inputs'
    ``dtype``, the ``mesh``, its batch ``axis`` and ``n_shards``, the inputs ``x`` as a ``(K, V, 3)``
    batch (``single``: one ``(V, 3)`` input was given), the anchor mask ``fixed`` and ``weight``, the
    ``solver`` and the ``blend``."""

    dtype: object
    mesh: Mesh
    axis: object
    n_shards: int
    x: object
    single: bool
    fixed: np.ndarray | None
    weight: float
    solver: str
    blend: str


def _prepare(method: PaperMethod, rough_inputs, sharding, anchors, anchor_weight, solver, blend) -> Prepared:
    """The checks :func:`transfer_sharded` and :func:`sweep` share (a :class:`Prepared`)."""
    dtype = method.rest.dtype
    mesh, axis, n_shards = batch_sharding(sharding)
    x = _check_positions(rough_inputs, "rough_inputs", method.rest.shape[0], dtype, batched=None)
    single = x.ndim == 2
    x = x[None] if single else x
    fixed, weight, blend = _check_options(method, anchors, anchor_weight, blend)
    return Prepared(dtype, mesh, axis, n_shards, x, single, fixed, weight, resolve_shard_solver(solver, mesh), blend)


@numpy_boundary
@surfaces_host_errors
def transfer_sharded(method, rough_inputs, *, sharding="auto", coefficients=None, anchors=None, anchor_weight=1.0,
                     solver="auto", blend=None, return_info=False):
    """A region method's transfer (``ctjax.PaperMethod``, or a fitted ``ctjax.CharacterTransfer``'s
    ``region_method``) with the batch axis sharded (``model.transfer(..., sharding=...)`` calls this).
    Returns ``jax.Array`` outputs, ``(K, V, 3)`` (``(V, 3)`` for one input), sharded like the input
    when the mesh's shard count divides K; otherwise the batch is padded with copies of its last
    input, transferred, and trimmed (the trimmed array is replicated over the mesh).
    ``np.asarray(out)`` (one process) or :func:`gather` (several) brings it home.

    ``rough_inputs``: NumPy (every process passes the whole batch: each places only its own rows), or
    a global ``jax.Array`` (e.g. from :func:`global_batch`: each process holds its own rows only).
    ``coefficients``: a ``CoefficientOption``, or as ``coefficient_option`` reads it (``None``/``"lsq"``,
    ``"none"``, an Estimator, ``(R, M)`` or ``(K, R, M)``; a ``jax.Array`` may span processes).
    ``solver``: ``"auto"`` = CG on a multi-device mesh; ``"direct"`` runs the host LDLᵀ per shard."""
    method = as_region_method(method)
    p = _prepare(method, rough_inputs, sharding, anchors, anchor_weight, solver, blend)
    k = p.x.shape[0]
    kind, coefficients = _coefficient_kind(method, coefficient_option(coefficients))
    coef = _check_coefficients(method, coefficients, (k,), p.dtype) if kind == "array" else None
    kp = -(-k // p.n_shards) * p.n_shards
    shard = NamedSharding(p.mesh, P(p.axis))
    xs = _place(p.x, kp, shard)
    rmethod = _replicate(method, p.mesh)
    tail = (method.n_regions, method.n_examples)
    if kind == "lsq":
        cs = _per_device(_lsq, (rmethod,), xs, shard, tail)
    elif kind == "estimator":
        cs = _per_device(_estimated, (rmethod, _replicate(coefficients, p.mesh)), xs, shard, tail)
    else:
        cs = _place(coef, kp, shard)
    fn = _program(p.mesh, p.axis, p.solver, p.blend, p.fixed is not None, False)
    out, info = fn(rmethod, xs, cs, *_options(p.fixed, p.weight, p.dtype, p.mesh))
    out, info = _finish(out, info, k, kp, p.mesh, "transfer")
    out = out[0] if p.single else out
    return (out, info) if return_info else out


@numpy_boundary
@surfaces_host_errors
def sweep(model, rough_inputs, coefficient_sets, *, sharding="auto", anchors=None, anchor_weight=1.0, solver="auto",
          blend=None, return_info=False):
    """Transfer the same rough inputs ``(K, V, 3)`` (or ``(V, 3)``) with S coefficient sets
    ``(S, K, R, M)`` (or ``(S, R, M)``: one per set for every input), the sweep axis S sharded:
    ``jax.vmap`` of the region method's transfer (``model``: a ``ctjax.PaperMethod`` or a fitted
    ``ctjax.CharacterTransfer``, its ``region_method``) over the sets inside ``shard_map``. Returns
    ``(S, K, V, 3)`` (``(S, V, 3)`` for one input) as a ``jax.Array`` sharded over S (padded and
    trimmed as in :func:`transfer_sharded` when the shard count does not divide S)."""
    method = as_region_method(model)
    p = _prepare(method, rough_inputs, sharding, anchors, anchor_weight, solver, blend)
    k = p.x.shape[0]
    r, m = method.n_regions, method.n_examples
    shape = tuple(getattr(coefficient_sets, "shape", np.shape(coefficient_sets)))
    if len(shape) == 3 and shape[1:] == (r, m):
        coefficient_sets = (coefficient_sets[:, None] if isinstance(coefficient_sets, jax.Array)
                            else np.asarray(coefficient_sets)[:, None])
        shape = (shape[0], 1, r, m)
    if len(shape) != 4 or shape[0] == 0:
        raise InputError(f"coefficient_sets: expected shape (S, {k}, {r}, {m}) or (S, {r}, {m}), got {shape}")
    s = shape[0]
    coef = _check_coefficients(method, coefficient_sets, (s, shape[1]), p.dtype)
    if shape[1] != k:
        if shape[1] != 1:
            raise InputError(f"coefficient_sets: {shape[1]} coefficient rows per set for {k} inputs")
        coef = (jnp if isinstance(coef, jax.Array) else np).broadcast_to(coef, (s, k, r, m))
    sp = -(-s // p.n_shards) * p.n_shards
    cs = _place(coef if isinstance(coef, jax.Array) else np.ascontiguousarray(coef), sp,
                NamedSharding(p.mesh, P(p.axis)))
    xr = _place(p.x, k, _replicated(p.mesh))
    fn = _program(p.mesh, p.axis, p.solver, p.blend, p.fixed is not None, True)
    out, info = fn(_replicate(method, p.mesh), xr, cs, *_options(p.fixed, p.weight, p.dtype, p.mesh))
    check_solve(jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), _report(info.solve, p.mesh)), "sweep")
    if sp != s:
        out, info = _trimmed((out, info), s, p.mesh)
    out = out[:, 0] if p.single else out
    return (out, info) if return_info else out


# ---------------------------------------------------------------- several processes


def global_batch(local_inputs, sharding="auto"):
    """One global ``jax.Array`` from each process's own rows (``jax.make_array_from_process_local_data``):
    process p passes its slice ``(k_p, V, 3)``; the global batch is the processes' slices in process
    order. Every process must pass the same number of rows, a multiple of its local device count."""
    mesh, axis, _ = batch_sharding(sharding)
    return jax.make_array_from_process_local_data(NamedSharding(mesh, P(axis)), np.asarray(local_inputs))


def gather(x) -> np.ndarray:
    """A (possibly multi-process) ``jax.Array`` as NumPy on every process. With several processes this
    is a collective: every process must call it."""
    if x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


# ---------------------------------------------------------------- one large mesh over devices

VERTEX_AXIS = "vertex"


def _vertex_spec(shape, n_v: int, n_t: int, axis: str) -> P:
    """Split the first axis of length V or T, replicate the rest."""
    spec = [None] * len(shape)
    for i, n in enumerate(shape):
        if n in (n_v, n_t):
            spec[i] = axis
            break
    return P(*spec)


def _constrain(tree, mesh: Mesh, n_v: int, n_t: int, axis: str):
    return jax.tree.map(lambda a: jax.lax.with_sharding_constraint(
                            a, NamedSharding(mesh, _vertex_spec(a.shape, n_v, n_t, axis)))
                        if isinstance(a, jax.Array) and a.ndim else a, tree)


def _vertex_place(a, mesh: Mesh, n_v: int, n_t: int, axis: str):
    """``a`` on the mesh: split by :func:`_vertex_spec` where the device count divides that axis,
    else whole on every device (the program splits it, see :func:`vertex_sharded`)."""
    spec = _vertex_spec(a.shape, n_v, n_t, axis)
    split = all(d is None or a.shape[i] % mesh.shape[axis] == 0 for i, d in enumerate(spec))
    return jax.device_put(a, NamedSharding(mesh, spec if split else P()))


def vertex_sharded(model, mesh: Mesh | None = None, axis: str = VERTEX_AXIS):
    """The model with its per-vertex and per-triangle arrays split over ``mesh``'s ``axis`` (every
    array's first axis of length V or T; all else replicated), for :func:`transfer_vertex_sharded`.
    An axis that the device count does not divide is placed whole on every device and split inside
    the program (XLA pads it), so any V and T work; divisible sizes also save the memory of the
    arguments. ``mesh``: default all of ``jax.devices()`` on one axis ``"vertex"``."""
    mesh = Mesh(np.array(jax.devices()), (axis,)) if mesh is None else mesh
    if axis not in mesh.shape:
        raise InputError(f"vertex_sharded: the mesh has no axis {axis!r} (axes {tuple(mesh.shape)})")
    n_v, n_t = model.rest.shape[0], model.topology.triangles.shape[0]
    return jax.tree.map(lambda a: _vertex_place(a, mesh, n_v, n_t, axis) if isinstance(a, jax.Array) else a, model)


@functools.lru_cache(maxsize=16)
def _vertex_program(mesh: Mesh, axis: str, n_v: int, n_t: int, blend: str | None, mapped: bool):
    def run(method, x, c):
        method, x = _constrain((method, x), mesh, n_v, n_t, axis)
        if mapped:
            out, info = method.transfer(x, c, solver="cg", blend=blend)
        else:
            out, info = method.transfer(x)
        return _constrain(out, mesh, n_v, n_t, axis), info
    return jax.jit(run)


@numpy_boundary
@surfaces_host_errors
def transfer_vertex_sharded(sharded_model, rough_inputs, coefficients=None, *, axis: str = VERTEX_AXIS,
                            blend=None, return_info=False):
    """Transfer ``(K, V, 3)`` inputs with one mesh's vertices (and triangles) split over devices: the
    method's pure transfer (CG solve) under ``jax.jit`` on the arrays of :func:`vertex_sharded`, every
    per-vertex and per-triangle array (inputs, CG state, right-hand sides) constrained to the split;
    XLA's SPMD partitioner inserts the communication (the matvec's neighbour gathers, CG's dot
    products). For meshes whose CG state does not fit one device comfortably;
    ``benchmarks/scale.py --vertex MESH`` measures whether it pays off (docs/scale.md). Returns
    ``(K, V, 3)`` as a ``jax.Array`` (split along V when the device count divides V).

    ``sharded_model``: :func:`vertex_sharded` of a method object or a fitted model (then its own
    method, ``transfer_method``, or with ``coefficients`` its ``region_method``)."""
    m = sharded_model
    sharding = getattr(m.rest, "sharding", None)
    if not isinstance(sharding, NamedSharding) or axis not in sharding.mesh.shape:
        raise InputError("transfer_vertex_sharded: pass a model from ctjax.vertex_sharded(model)")
    if coefficients is not None or isinstance(m, PaperMethod):
        method = as_region_method(m)
    else:
        method = m if isinstance(m, AbstractTransferMethod) else m.transfer_method
    mapped = isinstance(method, PaperMethod)
    mesh = sharding.mesh
    dtype = m.rest.dtype
    n_v = m.rest.shape[0]
    n_t = m.topology.triangles.shape[0] if hasattr(m, "topology") else -1
    x = _check_positions(rough_inputs, "rough_inputs", n_v, dtype, batched=True)
    k = x.shape[0]
    xs = _vertex_place(x, mesh, n_v, n_t, axis)
    c = None
    if coefficients is not None:
        c = jax.device_put(_check_coefficients(method, coefficients, (k,), dtype), _replicated(mesh))
    out, info = _vertex_program(mesh, axis, n_v, n_t, blend, mapped)(method, xs, c)
    if mapped:
        check_coefficients(info.coefficients_result, "transfer")
        check_solve(jax.tree.map(np.asarray, info.solve), "transfer")
    return (out, info) if return_info else out
