"""The default method: the character's displacement map (``ctjax._methods.displacement``) as a method
object, :class:`DisplacementMethod`, and its pure form, :func:`displacement_transfer`.

A rough input ``x`` becomes ``rest + A_v (x − rest)`` per vertex, with ``A_v`` the gated pair of 3×3
maps learned from the training pairs (``learn_default_map``: every setting chosen on held-out
training pairs) and the per-vertex confidence that falls back to the rough input (DT) where the
held-out pairs do not support the map. No mapping, no region coefficients and no vertex solve.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import default_dtype, numpy_boundary, warn_if_narrow
from .base import AbstractTransferMethod, cached, widest_float
from .displacement import (
    GatedMap,
    GatedSettings,
    MapSettings,
    apply_map,
    coverage,
    displacement_map,
    learn_default_map,
    risk,
    vertex_adjacency,
)

__all__ = ["DisplacementInfo", "DisplacementMethod", "checked_pairs", "displacement_transfer"]


class DisplacementInfo(eqx.Module):
    """Per-call information of the default method: ``gate`` ``(K, V)`` in ``[0, 1]``, per input and
    vertex the share of the accurate map in the gated map (1 everywhere for a single map), and
    ``confidence`` ``(V,)``, the share of the map's change to the rough input each vertex keeps, and
    ``risk`` ``(K,)``, per input the share of its motion the training pairs' own motion does not explain
    (``ctjax._methods.displacement.risk``): the shapes an artist should check first are the riskiest."""

    gate: Float[Array, "K V"]
    confidence: Float[Array, " V"]
    risk: Float[Array, " K"]


def _info(rest, x, dmap) -> DisplacementInfo:
    k, n_v = x.shape[0], x.shape[1]
    if isinstance(dmap, GatedMap):
        gate = jnp.clip((coverage(rest, x, dmap.rr) - dmap.threshold) / dmap.width, 0.0, 1.0)
        conf = jnp.ones(n_v, x.dtype) if dmap.confidence is None else dmap.confidence
    else:
        gate, conf = jnp.ones((k, n_v), x.dtype), jnp.ones(n_v, x.dtype)
    return DisplacementInfo(gate=gate, confidence=conf, risk=risk(rest, x, dmap))


@functools.partial(jax.jit, static_argnames="settings")
def _displacement_core(rest, rough_train, fine_train, adjacency, confidence, inputs, *, settings):
    """The pure form after its checks: the map of the pairs, applied to the inputs."""
    senders, receivers, weight = adjacency
    dmap = displacement_map(rest, rough_train, fine_train, (senders, receivers, jax.lax.stop_gradient(weight)),
                            settings, confidence)
    return apply_map(rest, inputs, dmap), _info(rest, inputs, dmap)


class DisplacementMethod(AbstractTransferMethod):
    """The default method (``CharacterTransfer.fit(method="ctjax")``): a learned per-vertex
    displacement map of the rough motion (``ctjax.learn_default_map``, ``ctjax.apply_map``).

    Fields: ``rest`` ``(V, 3)``, ``rough_train``/``fine_train`` ``(M, V, 3)``, ``adjacency`` (the
    mesh's one-ring ``(senders, receivers, 1 / ring size)``, ``ctjax.vertex_adjacency``),
    ``confidence`` ``(V,)`` (``ctjax.learn_confidence``) and the map's ``settings`` (static, a
    ``ctjax.GatedSettings``). The map itself (:attr:`map`) is derived from the pairs: recomputed in
    the trace wherever they are traced, so gradients with respect to every field are true. Build it
    with :meth:`fit`; :meth:`transfer` equals :func:`displacement_transfer` of the same arrays."""

    rest: Float[Array, "V 3"]
    rough_train: Float[Array, "M V 3"]
    fine_train: Float[Array, "M V 3"]
    adjacency: tuple
    confidence: Float[Array, " V"] | None
    settings: GatedSettings | MapSettings = eqx.field(static=True)

    @classmethod
    @numpy_boundary
    def fit(cls, rest, triangles, rough_train, fine_train, *, drop_degenerate=False) -> DisplacementMethod:
        """Learn the map from the rest mesh ``(V, 3)``, ``triangles`` ``(T, 3)`` and M ≥ 2 training pairs
        ``(M, V, 3)``, from the pairs only (``ctjax.learn_default_map``: held-out training pairs).
        NumPy in (checked; float64 unless inside ``ctjax.precision("float32")``)."""
        rest, _, tris, _, rough, fine = checked_pairs(rest, triangles, rough_train, fine_train,
                                                      drop_degenerate=drop_degenerate)
        if rough.shape[0] < 2:
            raise InputError("DisplacementMethod.fit: needs at least two training pairs (each is held out in turn); "
                             "with one pair use PaperMethod")
        return cls.from_settings(rest, tris, rough, fine, *learn_default_map(rest, rough, fine, tris))

    @classmethod
    def from_settings(cls, rest, triangles, rough_train, fine_train, settings, confidence=None) -> DisplacementMethod:
        """The method of given map ``settings`` (and per-vertex ``confidence``), without learning them."""
        rest = jnp.asarray(rest)
        senders, receivers, weight = vertex_adjacency(np.asarray(triangles), rest.shape[0])
        adjacency = (jnp.asarray(senders), jnp.asarray(receivers), jnp.asarray(weight, rest.dtype))
        return cls(rest=rest, rough_train=jnp.asarray(rough_train, rest.dtype),
                   fine_train=jnp.asarray(fine_train, rest.dtype), adjacency=adjacency,
                   confidence=None if confidence is None else jnp.asarray(confidence, rest.dtype), settings=settings)

    @property
    def map(self) -> GatedMap | Float[Array, "V 3 3"]:
        """The displacement map of the pairs (``ctjax.displacement_map``; derived, cached on concrete arrays)."""
        senders, receivers, weight = self.adjacency

        def make(rest, rough, fine, senders, receivers, weight, confidence):
            return displacement_map(rest, rough, fine, (senders, receivers, jax.lax.stop_gradient(weight)),
                                    self.settings, confidence)

        return cached("displacement", make, (self.rest, self.rough_train, self.fine_train, senders, receivers, weight,
                                             self.confidence), (self.settings,))

    def amplify(self, shapes: Float[Array, "*K V 3"]) -> Float[Array, "*K V 3"]:
        """``rest + A_v (shapes − rest)`` per vertex: the map applied (``ctjax.apply_map``), without the
        pairs' own sculpts (what the paper's mappings on top are fitted to: with them each amplified
        training shape would be its fine one, and every mapping the identity)."""
        dmap = self.map
        if isinstance(dmap, GatedMap) and dmap.residual is not None:
            dmap = dmap._replace(residual=None)
        return apply_map(self.rest, shapes, dmap)

    def transfer(self, rough_inputs: Float[Array, "K V 3"]) -> tuple[Float[Array, "K V 3"], DisplacementInfo]:
        """The map applied to rough inputs ``(K, V, 3)``: ``(outputs (K, V, 3), DisplacementInfo)``.
        Pure (jit/vmap/grad); computed in the widest float dtype of the inputs and the method's arrays."""
        method, x = _common_dtype(self, rough_inputs)
        warn_if_narrow(x.dtype, "the displacement map runs", solve=False)
        dmap = method.map
        return apply_map(method.rest, x, dmap), _info(method.rest, x, dmap)

    def restricted(self, keep) -> DisplacementMethod:
        """The map of the training pairs ``keep`` only (same settings and confidence)."""
        keep = np.asarray(keep)
        return dataclasses.replace(self, rough_train=self.rough_train[keep], fine_train=self.fine_train[keep])


def _common_dtype(method, x):
    """The method and the inputs in one float dtype, the widest of both (as JAX canonicalises it)."""
    dtype = widest_float(x, method.rest)
    if method.rest.dtype != dtype:
        method = cast_floats(method, dtype)
    return method, x.astype(dtype) if x.dtype != dtype else x


def cast_floats(tree, dtype):
    """``tree`` with its floating array leaves in ``dtype``."""
    return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) and a.dtype != dtype else a, tree)


def displacement_transfer(rest, triangles, rough_train, fine_train, rough_inputs, settings, confidence=None):
    """The default method (``CharacterTransfer.fit(method="ctjax")``) as one pure, differentiable
    function of arrays: the displacement map of the pairs applied to the inputs.

    ``rest`` ``(V, 3)``; ``triangles`` ``(T, 3)`` ints (structure: must be concrete); ``rough_train``,
    ``fine_train`` ``(M, V, 3)``; ``rough_inputs`` ``(K, V, 3)``; ``settings`` the map's
    ``ctjax.GatedSettings`` (or ``ctjax.MapSettings``) and ``confidence`` ``(V,)`` or ``None``, as
    ``ctjax.learn_default_map`` returns them (a fitted model's ``model.map_settings`` and
    ``model.map_confidence``). Returns ``(outputs (K, V, 3), DisplacementInfo)`` as JAX arrays, in the
    widest float dtype given (nothing here turns x64 on). ``jax.grad`` flows to ``rest``, the pairs,
    the inputs and ``confidence``."""
    rest = jnp.asarray(rest)
    tris = check.triangles(np.asarray(triangles), rest.shape[0])
    if not isinstance(settings, (GatedSettings, MapSettings)):
        raise InputError(f"settings: expected a GatedSettings or MapSettings, got {type(settings).__name__}")
    arrays = [rest] + [jnp.asarray(a) for a in (rough_train, fine_train, rough_inputs)]
    if confidence is not None:
        arrays.append(jnp.asarray(confidence))
    dtype = widest_float(*arrays)
    rest, rough, fine, x = (a.astype(dtype) for a in arrays[:4])
    n_v = rest.shape[0]
    for name, a in (("rough_train", rough), ("fine_train", fine), ("rough_inputs", x)):
        if a.ndim != 3 or a.shape[1:] != (n_v, 3):
            raise InputError(f"{name}: expected shape (K, {n_v}, 3), got {a.shape}")
    if rough.shape != fine.shape:
        raise InputError(f"rough_train {rough.shape} and fine_train {fine.shape} differ in shape")
    conf = None if confidence is None else arrays[4].astype(dtype)
    if conf is not None and conf.shape != (n_v,):
        raise InputError(f"confidence: expected shape ({n_v},), got {conf.shape}")
    warn_if_narrow(dtype, "the displacement map runs", solve=False)
    senders, receivers, weight = vertex_adjacency(tris, n_v)
    adjacency = (jnp.asarray(senders), jnp.asarray(receivers), jnp.asarray(weight.astype(dtype)))
    return _displacement_core(rest, rough, fine, adjacency, conf, x, settings=settings)


def checked_pairs(rest, triangles, rough_train, fine_train, *, drop_degenerate=False, names=None, dtype=None):
    """A fit's inputs checked at the NumPy boundary (a clear ``InputError`` naming the array):
    ``(rest, triangles as given, triangles kept, kept indices, rough, fine)``, in ``dtype`` (default:
    ``ctjax.default_dtype()``)."""
    dtype = default_dtype() if dtype is None else dtype
    rest = check.vertices(rest, "rest", dtype=dtype)
    n_v = rest.shape[0]
    tris_in = check.triangles(triangles, n_v)
    for name, arr in (("rough_train", rough_train), ("fine_train", fine_train)):
        if np.ndim(arr) == 3 and np.shape(arr)[0] == 0:
            raise InputError(f"{name}: at least one training pair is needed (M = 0)")
    rough = check.vertices(rough_train, "rough_train", n_vertices=n_v, batched=True, dtype=dtype)
    fine = check.vertices(fine_train, "fine_train", n_vertices=n_v, batched=True, dtype=dtype)
    if fine.shape[0] != rough.shape[0]:
        raise InputError(f"fine_train has {fine.shape[0]} shapes but rough_train has {rough.shape[0]}: "
                         "they must be pairs")
    if names is not None and len(names) != rough.shape[0]:
        raise InputError(f"names: {len(names)} names for {rough.shape[0]} training pairs")
    tris, kept = check.rest_mesh(rest, tris_in, "rest", drop_degenerate=drop_degenerate)
    return rest, tris_in, tris, kept, rough, fine
