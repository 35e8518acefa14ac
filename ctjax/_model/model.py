"""``CharacterTransfer``: the fitted model (an ``equinox.Module``; array fields are leaves)."""

from __future__ import annotations

import dataclasses
import functools
from collections import OrderedDict

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import default_dtype, numpy_boundary
from .._pipelines.ct import CTInfo, cached_topology, ct_apply, fit_basis, unmapped_apply
from .._solve.direct import surfaces_host_errors
from .._solve.solve import check_solve, resolve_solver
from .._solve.system import PoissonSystem
from .._solve.topology import Topology
from .._stages.amplitude import amplify, gain_field
from .._stages.blend import BLENDS
from .._stages.coefficients import check_coefficients, region_membership
from .._stages.mapping import MappingBasis, check_mappings
from .._stages.segment import segment


class CharacterTransfer(eqx.Module):
    """A character's individual-expression model: mappings from M training pairs, regions, and the
    vertex-solve system of its rest mesh. Build it with :meth:`fit`; apply it with :meth:`transfer`.

    A pytree of its sources: ``rest`` ``(V, 3)``, ``rough_train``/``fine_train`` ``(M, V, 3)``,
    ``regions`` ``(T,)``, ``region_levels`` ``(L, T)`` (the ids after each level of the automatic
    segmentation; ``L = 0`` otherwise), ``membership`` ``(R, V)`` (0/1, from the regions: no
    gradient flows through it), ``topology`` (the mesh's integer structure), ``kept_triangles``
    ``(T,)`` (indices into the triangle list given to :meth:`fit`; all of them unless
    ``drop_degenerate`` dropped some), ``gain_shrink``, and for ``method="ctjax"`` the displacement
    map's ``map_settings``, its per-vertex ``map_confidence`` and the mesh's one-ring ``adjacency``
    (see :meth:`fit`).

    What derives from them, :attr:`system` (the vertex-solve matrix of ``rest``), :attr:`basis` (the
    decomposed mappings of the pairs), :attr:`gain` ``(V,)`` or ``None`` and :attr:`displacement`
    (a gated pair of ``(V, 3, 3)`` maps of ``ctjax._methods.displacement``, or ``None``), is recomputed from the
    sources wherever they are traced (``jax.grad``/``jit``/``vmap`` of the model), so gradients with
    respect to every field are true; on concrete arrays it is computed once and cached.
    """

    rest: Float[Array, "V 3"]
    rough_train: Float[Array, "M V 3"]
    fine_train: Float[Array, "M V 3"]
    regions: Int[Array, " T"]
    region_levels: Int[Array, "L T"]
    membership: Float[Array, "R V"]
    topology: Topology
    kept_triangles: Int[Array, " T"]
    bounds: tuple[float, float] = eqx.field(static=True)
    blend: str = eqx.field(static=True)
    names: tuple | None = eqx.field(static=True, default=None)
    estimator: object = None  # a learned ctjax._research.learn.Estimator, or None (see learn_estimator)
    gain_shrink: float | None = eqx.field(static=True, default=None)  # the amplitude's shrink k, or None (the paper)
    map_settings: object = eqx.field(static=True, default=None)  # method="ctjax": the map's GatedSettings, else None
    adjacency: tuple | None = None  # method="ctjax": the one-ring (senders, receivers, 1 / size), from the triangles
    map_confidence: Array | None = None  # method="ctjax": the map's per-vertex confidence (V,), learn_confidence
    method: str = eqx.field(static=True, default="paper")  # "paper" or "ctjax" (see fit)

    @property
    def triangles(self) -> np.ndarray:
        """``(T, 3)`` the triangles the model uses."""
        return np.asarray(self.topology.triangles)

    @property
    def n_regions(self) -> int:
        return int(self.membership.shape[0])

    @property
    def n_examples(self) -> int:
        return int(self.rough_train.shape[0])

    @property
    def system(self) -> PoissonSystem:
        """The vertex-solve system of ``rest`` (derived; see the class docstring)."""
        return self._derived()[0]

    @property
    def basis(self) -> MappingBasis:
        """The polar-decomposed mappings ``fine ∘ amplified-rough⁻¹`` of every pair and triangle (derived)."""
        return self._derived()[1]

    @property
    def gain(self) -> Float[Array, " V"] | None:
        """The character's amplitude (``ctjax._stages.amplitude``), or ``None`` without ``gain_shrink`` (derived)."""
        return self._derived()[2]

    @property
    def displacement(self):
        """``method="ctjax"``: the character's displacement map (``ctjax._methods.displacement``: a gated
        pair of ``(V, 3, 3)`` maps, :class:`~ctjax._methods.displacement.GatedMap`), else ``None`` (derived)."""
        return self._derived()[3]

    def _derived(self) -> tuple[PoissonSystem, MappingBasis, Array | None, Array | None]:
        """``(system, basis, gain, displacement)`` from the sources: in the trace when any source is
        traced, else cached."""
        sources = (self.rest, self.rough_train, self.fine_train, self.topology, self.adjacency, self.map_confidence)
        leaves = jax.tree.leaves(sources)
        statics = dict(shrink=self.gain_shrink, settings=self.map_settings)
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            return _derive(*sources, **statics)
        key = tuple(id(a) for a in leaves) + (self.gain_shrink, self.map_settings)
        hit = _DERIVED_CACHE.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], leaves)):
            _DERIVED_CACHE.move_to_end(key)
            return hit[1]
        derived = _derive(*sources, **statics)
        _DERIVED_CACHE[key] = (leaves, derived)
        if len(_DERIVED_CACHE) > _DERIVED_CACHE_SIZE:
            _DERIVED_CACHE.popitem(last=False)
        return derived

    @classmethod
    @numpy_boundary
    def fit(cls, rest, triangles, rough_train, fine_train, *, regions=None, levels=4, lambdas=(1, 2, 3, 4),
            segment_on="fine", bounds=(0.0, 1.0), blend="slerp", drop_degenerate=False, names=None, gain=None,
            gain_options=None, method="ctjax"):
        """Fit from the rest mesh ``(V, 3)``, ``triangles`` ``(T, 3)`` and M training pairs ``(M, V, 3)``.

        ``regions``: ``None`` (automatic hierarchical segmentation: ``levels`` splits with geometry
        weights ``lambdas``, features from the ``segment_on`` = ``"fine"`` or ``"rough"``
        displacements), ``"single"`` (one region), or ``(T,)`` ids ``0..R-1``. ``bounds``: the
        coefficient box. ``blend``: ``"slerp"`` (the paper), ``"log"`` or ``"linear"`` (baselines).
        ``drop_degenerate``: drop zero-area rest triangles instead of refusing them.

        ``gain``: ``None`` (the paper's method), ``"learned"`` or a number ``k > 0``: first estimate
        the character's amplitude, a per-vertex gain on the rough displacement fitted to the pairs
        (``ctjax._stages.amplitude``: ridge toward 1 with shrink ``k``; ``"learned"`` picks ``k`` on held-out
        training pairs by :func:`ctjax._stages.amplitude.learn_shrink`, with ``gain_options`` as its keyword
        arguments), then fit the mappings to the amplified rough shapes: they carry only the style
        the gain misses, and every input is amplified the same way before it is transferred. The
        amplitude is what the pairs say about expressions they do not cover, which the per-region
        blend alone cannot transfer (``notebooks/03_learned_coefficients.ipynb``).

        ``method``: ``"ctjax"`` (the default) learns the character's displacement map from the pairs
        (``ctjax._methods.displacement.learn_default_map``: two per-vertex maps of the rough motion, a safe
        one, a gain, and an accurate one, 3×3, a gate that uses the accurate one only where the input
        moves a vertex along the pairs' motion, and a dead zone that leaves DT where a map changes the
        motion by a percent or two; every setting chosen on held-out training pairs, with no held-out
        input more than 5 % worse than DT, then a per-vertex confidence, ``learn_confidence``, on the
        same folds, that falls back to DT where the held-out pairs say the map moves away from the fine
        shapes), and :meth:`transfer`
        then applies it with no mapping by default
        (``coefficients="none"``; ``"lsq"`` adds the paper's mappings on top of it). ``"paper"`` is
        METHOD.md exactly (with ``gain`` its amplitude variant). With one training pair nothing can be
        held out, and ``"ctjax"`` is the paper's method. ``gain`` goes with ``method="paper"`` only.
        """
        dtype = default_dtype()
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
        bounds = check.bounds(bounds)
        if blend not in BLENDS:
            raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
        if segment_on not in ("fine", "rough"):
            raise InputError(f"segment_on must be 'fine' or 'rough', got {segment_on!r}")
        if names is not None and len(names) != rough.shape[0]:
            raise InputError(f"names: {len(names)} names for {rough.shape[0]} training pairs")
        tris, kept = check.rest_mesh(rest, tris_in, "rest", drop_degenerate=drop_degenerate)
        check_mappings(rest, rough, fine, tris, names)
        method = _check_method(method, gain, gain_options, rough.shape[0])
        shrink = _gain_shrink(gain, gain_options, rest, rough, fine)
        settings, adjacency, confidence = _map_settings(rest, rough, fine, tris) if method == "ctjax" else (None,) * 3
        if shrink is not None or settings is not None:  # amplified rough shapes must stay invertible
            _, _, g, dmap = _derive(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine),
                                    cached_topology(tris, n_v), adjacency, confidence, shrink=shrink, settings=settings)
            amplified = _amplified(jnp.asarray(rest), jnp.asarray(rough), g, _plain(dmap))
            check_mappings(rest, np.asarray(amplified), fine, tris, names)

        per_level: list[np.ndarray] = []
        if regions is None:
            if int(levels) != levels or levels < 0:
                raise InputError(f"levels: expected a non-negative integer, got {levels!r}")
            if len(lambdas) < levels:
                raise InputError(f"lambdas: {len(lambdas)} values for {levels} levels (one per level needed)")
            disp = (fine if segment_on == "fine" else rough) - rest
            reg, per_level = segment(rest, tris, disp, levels=int(levels), lambdas=tuple(lambdas))
        elif isinstance(regions, str):
            if regions != "single":
                raise InputError(f"regions: expected None, 'single' or a (T,) array, got {regions!r}")
            reg = np.zeros(len(tris), np.int32)
        else:
            reg = np.asarray(regions)
            if reg.ndim == 1 and len(kept) < len(tris_in) and reg.shape[0] == len(tris_in):
                reg = reg[kept]  # given for the input triangle list
        reg, n_reg = check.regions(reg, len(tris))

        levels_arr = np.stack(per_level) if per_level else np.zeros((0, len(tris)), np.int32)
        model = cls(rest=jnp.asarray(rest), rough_train=jnp.asarray(rough), fine_train=jnp.asarray(fine),
                    regions=jnp.asarray(reg), region_levels=jnp.asarray(levels_arr),
                    membership=jnp.asarray(region_membership(reg, tris, n_v, n_reg), dtype),
                    topology=cached_topology(tris, n_v), kept_triangles=jnp.asarray(kept, jnp.int32), bounds=bounds,
                    blend=blend, names=None if names is None else tuple(str(n) for n in names), gain_shrink=shrink,
                    map_settings=settings, adjacency=adjacency, map_confidence=confidence, method=method)
        model._derived()  # computed once here, cached for the transfers
        return model

    def amplify(self, shapes: Float[Array, "*K V 3"]) -> Float[Array, "*K V 3"]:
        """Rough shapes as the mappings see them: ``rest + gain ⊙ (shapes − rest)``, or unchanged
        without a gain; with a displacement map (``method="ctjax"``), ``rest + A_v (shapes − rest)``.
        jit-able and differentiable."""
        _, _, gain, dmap = self._derived()
        return _amplified(self.rest, shapes, gain, _plain(dmap))

    def restricted(self, keep) -> "CharacterTransfer":
        """The model on the training pairs ``keep`` only (same regions, same vertex system): the
        mappings are per pair, so this is slicing; a gain or a displacement map is refitted to the
        kept pairs (same settings), and their mappings to it (derived). Used for held-out training tasks."""
        keep = np.asarray(keep)
        return dataclasses.replace(self, rough_train=self.rough_train[keep], fine_train=self.fine_train[keep],
                                   names=None)

    @numpy_boundary
    def learn_estimator(self, **kw) -> "CharacterTransfer":
        """A copy of the model with a learned coefficient estimator (``ctjax._research.learn.fit_estimator``:
        trained on held-out training pairs only, never on test shapes); then
        ``transfer(..., coefficients="learned")`` uses it. Keyword arguments go to ``fit_estimator``."""
        from .._research.learn import fit_estimator

        return dataclasses.replace(self, estimator=fit_estimator(self, **kw))

    def _resolve_coefficients(self, coefficients, rough_inputs):
        """``None``/``"lsq"``: the paper's least squares (``None`` to ct_apply); ``"learned"``: the
        model's estimator; ``"none"``: zeros (no mapping); an Estimator object: that one; else the
        array given."""
        from .._research.learn import Estimator

        if isinstance(coefficients, str):
            if coefficients == "lsq":
                return None
            if coefficients == "none":
                k = rough_inputs.shape[0] if rough_inputs.ndim == 3 else 1
                return jnp.zeros((k, self.n_regions, self.n_examples), self.rest.dtype)
            if coefficients == "learned":
                if self.estimator is None:
                    raise InputError("coefficients='learned': this model has no estimator; "
                                     "use model = model.learn_estimator() first")
                coefficients = self.estimator
            else:
                raise InputError(f"coefficients: expected None, 'lsq', 'learned', 'none', an Estimator or an array, "
                                 f"got {coefficients!r}")
        if isinstance(coefficients, Estimator):
            return coefficients.coefficients(self, rough_inputs)
        return coefficients

    @surfaces_host_errors
    def transfer(self, rough_inputs, *, coefficients=None, anchors=None, anchor_weight=1.0, solver="auto", blend=None,
                 return_info=False, sharding=None):
        """Sculpt rough inputs ``(K, V, 3)`` (or one ``(V, 3)``) in the character's style.

        NumPy in, NumPy out: the inputs are checked and the call computes in float64 (scoped; see
        ``ctjax.precision``). JAX arrays in (or tracers: under ``jax.jit``, ``jax.grad``, ``jax.vmap``,
        also of the model itself), JAX arrays out, in the dtype given, with the checks that shapes allow.

        ``coefficients``: ``None`` (the model's default: ``"none"`` for ``method="ctjax"``, else
        ``"lsq"``), ``"lsq"`` (the paper's per-region box least squares),
        ``"learned"`` (the estimator of :meth:`learn_estimator`), ``"none"`` (no mapping: the input
        as it is, amplified by the model's gain if it has one), an Estimator, or by hand,
        ``(R, M)`` for every input or ``(K, R, M)``. ``anchors``: ``None`` (each input's static vertices, held at the
        input's positions), or a fixed set (vertex indices or a ``(V,)`` mask) for every input.
        ``solver``: ``"auto"`` (direct on CPU, CG on accelerators), ``"cg"`` or ``"direct"``.
        Returns ``(K, V, 3)`` (``(V, 3)`` for one input), and with ``return_info=True`` also a
        :class:`CTInfo` (``coefficients`` ``(K, R, M)``, ``anchors`` ``(K, V)``, the solve's report; for
        ``method="ctjax"`` a :class:`DefaultInfo`, with each input's ``risk``: the share of its motion the
        training pairs do not explain, the shapes an artist should check first).
        With a gain (:meth:`fit`), every rough shape is amplified first (:meth:`amplify`).

        ``sharding``: ``None`` (one device), ``"auto"`` (the batch axis over all of ``jax.devices()``,
        every process's) or a ``jax.sharding.NamedSharding`` of the batch axis. Then the result is a
        ``jax.Array`` sharded like that when the shard count divides K (else padded, transferred,
        trimmed), ``solver="auto"`` picks CG on several devices and ``"direct"`` runs per shard;
        ``rough_inputs`` may be a global ``jax.Array`` spanning processes. See ``ctjax._scale.shard``.
        """
        coefficients = self.default_coefficients(coefficients)
        if sharding is not None:
            from .._scale.shard import transfer_sharded

            return transfer_sharded(self, rough_inputs, sharding=sharding, coefficients=coefficients, anchors=anchors,
                                    anchor_weight=anchor_weight, solver=solver, blend=blend, return_info=return_info)
        if isinstance(rough_inputs, (jax.Array, jax.core.Tracer)):
            out, info = self._transfer_traced(rough_inputs, coefficients, anchors, anchor_weight, solver, blend)
        else:
            out, info = self._transfer_numpy(rough_inputs, coefficients, anchors, anchor_weight, solver, blend)
        if return_info and self.method == "ctjax":
            info = _with_risk(self, rough_inputs, info)
        return (out, info) if return_info else out

    def default_coefficients(self, coefficients):
        """``coefficients`` as given, or when ``None`` the model's default: ``"none"`` for
        ``method="ctjax"`` (its displacement map alone), else the paper's least squares (``"lsq"``)."""
        if coefficients is None:
            return "none" if self.method == "ctjax" else "lsq"
        return coefficients

    def transfer_jax(self, rough_inputs, coefficients=None, *, anchors=None, anchor_weight=1.0, solver="auto",
                     blend=None):
        """``transfer(jnp.asarray(rough_inputs), coefficients=coefficients, ..., return_info=True)``:
        JAX arrays in, ``(outputs, CTInfo)`` out (an alias kept for older code)."""
        return self.transfer(jnp.asarray(rough_inputs), coefficients=coefficients, anchors=anchors,
                             anchor_weight=anchor_weight, solver=solver, blend=blend, return_info=True)

    def _apply(self, x, coef, fixed, weight, solver, blend, unmapped=False):
        """The core on a ``(K, V, 3)`` batch: the derived arrays from the sources (traced or cached).
        ``unmapped``: the coefficients are ``"none"`` (zero), so the solve would return its input:
        it is skipped (``ctjax._pipelines.ct.unmapped_apply``)."""
        system, basis, gain, dmap = self._derived()
        if unmapped:  # the map with the pairs' own sculpts
            return unmapped_apply(system, _amplified(self.rest, x, gain, dmap), fixed, jnp.asarray(weight, x.dtype),
                                  self.rest, n_regions=self.n_regions, n_examples=self.n_examples)
        # the mappings on top see the map without the own sculpts (their blending returns the pairs' sculpts)
        amp = functools.partial(_amplified, self.rest, gain=gain, dmap=_plain(dmap))
        membership = jax.lax.stop_gradient(self.membership)  # from the integer regions: not differentiable
        return ct_apply(system, basis, self.rest, amp(self.rough_train), membership, self.regions, amp(x), coef, fixed,
                        jnp.asarray(weight, x.dtype), bounds=self.bounds, solver=resolve_solver(solver), blend=blend)

    def _options(self, solver, blend):
        resolve_solver(solver)
        blend = self.blend if blend is None else blend
        if blend not in BLENDS:
            raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
        return blend

    def _coefficient_batch(self, coef, k: int, xp):
        """Coefficients as ``(K, R, M)``: one ``(R, M)`` set broadcast over the ``k`` inputs, or
        checked (``xp``: ``np`` or ``jnp``, the array module of ``coef``)."""
        r, m = self.n_regions, self.n_examples
        if coef.shape == (r, m):
            coef = xp.broadcast_to(coef, (k, r, m))
        if coef.shape != (k, r, m):
            raise InputError(f"coefficients: expected shape ({r}, {m}) or ({k}, {r}, {m}), got {coef.shape}")
        return coef

    def _transfer_traced(self, rough_inputs, coefficients, anchors, anchor_weight, solver, blend):
        """JAX arrays or tracers in: shape checks only; the dtype is the inputs' and the model's widest."""
        blend = self._options(solver, blend)
        n_v = self.rest.shape[0]
        if rough_inputs.ndim not in (2, 3) or rough_inputs.shape[-2:] != (n_v, 3):
            raise InputError(f"rough_inputs: expected shape (K, {n_v}, 3) or ({n_v}, 3), got {rough_inputs.shape}")
        single = rough_inputs.ndim == 2
        x = rough_inputs[None] if single else rough_inputs
        x = x.astype(jnp.result_type(x, self.rest))
        coef = self._resolve_coefficients(coefficients, x)
        if coef is not None:
            coef = self._coefficient_batch(jnp.asarray(coef, x.dtype), x.shape[0], jnp)
        fixed = None if anchors is None else _anchor_mask(anchors, n_v)
        out, info = self._apply(x, coef, fixed, anchor_weight, solver, blend,
                                unmapped=isinstance(coefficients, str) and coefficients == "none")
        return (out[0] if single else out), info

    @numpy_boundary
    def _transfer_numpy(self, rough_inputs, coefficients, anchors, anchor_weight, solver, blend):
        """NumPy in: every input checked, NumPy out, the solve's convergence checked."""
        blend = self._options(solver, blend)
        dtype = self.rest.dtype
        n_v = self.rest.shape[0]
        x = check.vertices(rough_inputs, "rough_inputs", n_vertices=n_v, batched=None, dtype=dtype)
        single = x.ndim == 2
        x = x[None] if single else x
        coef = self._resolve_coefficients(coefficients, jnp.asarray(x))
        if coef is not None:
            coef = self._coefficient_batch(check.real(coef, "coefficients", dtype), x.shape[0], np)
            if not np.all(np.isfinite(coef)):
                raise InputError("coefficients: non-finite value")
            coef = jnp.asarray(coef)
        fixed = None if anchors is None else jnp.asarray(check.anchors(anchors, n_v))
        weight = check.positive(anchor_weight, "anchor_weight")
        out, info = self._apply(jnp.asarray(x), coef, fixed, weight, solver, blend,
                                unmapped=isinstance(coefficients, str) and coefficients == "none")
        check_coefficients(info.coefficients_result, "transfer")
        check_solve(info.solve, "transfer")
        out = np.asarray(out)
        return (out[0] if single else out), info


class DefaultInfo(CTInfo):
    """:class:`CTInfo` of ``method="ctjax"`` with ``risk`` ``(K,)``: per input, the share of its motion
    that the training pairs' own motion does not explain (``ctjax._methods.displacement.risk``; 0:
    every vertex moves as the pairs show, 1: none does). The shapes to check first are the riskiest."""

    risk: Float[Array, " K"] = None


def _with_risk(model, rough_inputs, info) -> DefaultInfo:
    """``info`` with the inputs' risk (:class:`DefaultInfo`): JAX in, JAX out; NumPy in, NumPy (float64)."""
    from .._methods.displacement import risk

    if isinstance(rough_inputs, (jax.Array, jax.core.Tracer)):
        value = risk(model.rest, rough_inputs.astype(jnp.result_type(rough_inputs, model.rest)), model.displacement)
    else:
        value = _numpy_risk(model, rough_inputs)
    fields = {f.name: getattr(info, f.name) for f in dataclasses.fields(info)}
    return DefaultInfo(**fields, risk=value)


@numpy_boundary
def _numpy_risk(model, rough_inputs) -> np.ndarray:
    from .._methods.displacement import risk

    return np.asarray(risk(model.rest, jnp.asarray(np.asarray(rough_inputs, np.float64)), model.displacement))


def _anchor_mask(anchors, n_v: int):
    """A ``(V,)`` bool mask from anchors given to the traced path: a mask, or vertex indices."""
    if not isinstance(anchors, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(check.anchors(anchors, n_v))
    if anchors.dtype == bool:
        if anchors.shape != (n_v,):
            raise InputError(f"anchors: a mask must have shape ({n_v},), got {anchors.shape}")
        return anchors
    return jnp.zeros(n_v, bool).at[anchors.reshape(-1)].set(True)


@functools.partial(jax.jit, static_argnames=("shrink", "settings"))
def _derive(rest, rough_train, fine_train, topology: Topology, adjacency, confidence=None, *, shrink, settings):
    """``(system, basis, gain, displacement)`` of a model's sources (as ``_pipelines.ct._ct_core``
    derives them; the displacement map as ``ctjax._methods.displacement.displacement_map``)."""
    from .._methods.displacement import displacement_map

    system = PoissonSystem.assemble(rest, topology)
    gain = None if shrink is None else gain_field(rest, rough_train, fine_train, shrink)
    dmap = None
    if settings is not None:
        senders, receivers, weight = adjacency
        dmap = displacement_map(rest, rough_train, fine_train, (senders, receivers, jax.lax.stop_gradient(weight)),
                                settings, confidence)
    rough = _amplified(rest, rough_train, gain, _plain(dmap))
    return system, fit_basis(rest, rough, fine_train, topology.triangles), gain, dmap


def _plain(dmap):
    """The displacement map without the pairs' own sculpts (what the paper's mappings on top are fitted
    to: with them, each amplified training shape would be its fine shape, and every mapping the identity)."""
    return dmap._replace(residual=None) if getattr(dmap, "residual", None) is not None else dmap


def _amplified(rest, shapes, gain=None, dmap=None):
    """Rough shapes as the mappings see them: the displacement map's, the gain's, or unchanged."""
    from .._methods.displacement import apply_map

    if dmap is not None:
        return apply_map(rest, shapes, dmap)
    return shapes if gain is None else amplify(rest, shapes, gain)


def _check_method(method, gain, gain_options, n_pairs: int) -> str:
    """``fit``'s ``method``, checked; ``"ctjax"`` with one pair is the paper's (nothing to hold out)."""
    if method not in ("ctjax", "paper"):
        raise InputError(f"method: expected 'ctjax' or 'paper', got {method!r}")
    if method == "ctjax" and (gain is not None or gain_options):
        raise InputError("gain / gain_options go with method='paper' "
                         "(method='ctjax' learns its own displacement map)")
    return "paper" if n_pairs < 2 else method


def _map_settings(rest, rough, fine, tris):
    """``method="ctjax"``: the displacement map's settings and per-vertex confidence learned from the
    pairs, and the one-ring."""
    from .._methods.displacement import learn_default_map, vertex_adjacency

    senders, receivers, weight = vertex_adjacency(tris, rest.shape[0])
    settings, confidence = learn_default_map(rest, rough, fine, tris)
    confidence = jnp.asarray(confidence, rest.dtype)
    return settings, (jnp.asarray(senders), jnp.asarray(receivers), jnp.asarray(weight, rest.dtype)), confidence


_DERIVED_CACHE: OrderedDict = OrderedDict()  # source leaves' ids -> (the leaves, (system, basis, gain))
_DERIVED_CACHE_SIZE = 8


def _gain_shrink(gain, options, rest, rough, fine) -> float | None:
    """``fit``'s ``gain`` argument as a shrink ``k`` (or ``None``): checked, or learned."""
    if gain is None:
        if options:
            raise InputError("gain_options given without gain='learned'")
        return None
    if isinstance(gain, str):
        if gain != "learned":
            raise InputError(f"gain: expected None, 'learned' or a positive number, got {gain!r}")
        from .._research.shrink import learn_shrink

        return float(learn_shrink(rest, rough, fine, **(options or {})))
    if options:
        raise InputError("gain_options only go with gain='learned'")
    try:
        float(gain)
    except (TypeError, ValueError):
        raise InputError(f"gain: expected None, 'learned' or a positive number, got {gain!r}") from None
    return check.positive(gain, "gain")
