"""``CharacterTransfer``: the fitted model (an ``equinox.Module``; array fields are leaves)."""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import numpy_boundary
from .._methods.base import (
    AbstractTransferMethod,
    CoefficientOption,
    blend_option,
    coefficient_option,
    is_jax,
    is_traced,
    widest_float,
)
from .._methods.default import DisplacementMethod, cast_floats, checked_pairs
from .._methods.paper import PaperMethod, fit_paper
from .._pipelines.ct import CTInfo, unmapped_apply
from .._solve.direct import surfaces_host_errors
from .._solve.solve import check_solve, resolve_solver
from .._solve.system import PoissonSystem
from .._solve.topology import Topology
from .._stages.coefficients import check_coefficients
from .._stages.mapping import MappingBasis, check_mappings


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
    method: MethodName = eqx.field(static=True, default="paper")  # "paper" or "ctjax" (see fit)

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
    def region_method(self) -> PaperMethod:
        """The region-coefficient method the model's ``coefficients=`` act on: the paper's method
        (:class:`ctjax.PaperMethod`; for ``method="ctjax"`` on top of its displacement map, ``premap``),
        sharing the model's arrays."""
        premap = self._displacement_method() if self.method == "ctjax" else None
        return PaperMethod(rest=self.rest, rough_train=self.rough_train, fine_train=self.fine_train,
                           regions=self.regions, membership=self.membership, topology=self.topology,
                           bounds=self.bounds, blend=self.blend, gain_shrink=self.gain_shrink, premap=premap)

    @property
    def transfer_method(self) -> AbstractTransferMethod:
        """The method object of the model's own transfer (``coefficients=None``), sharing its arrays:
        :class:`ctjax.DisplacementMethod` for ``method="ctjax"``, :class:`ctjax.PaperMethod` for
        ``"paper"``. Its ``transfer`` is the pure form of :meth:`transfer`."""
        return self._displacement_method() if self.method == "ctjax" else self.region_method

    def _displacement_method(self) -> DisplacementMethod:
        return DisplacementMethod(rest=self.rest, rough_train=self.rough_train, fine_train=self.fine_train,
                                  adjacency=self.adjacency, confidence=self.map_confidence,
                                  settings=self.map_settings)

    @property
    def system(self) -> PoissonSystem:
        """The vertex-solve system of ``rest`` (derived; see the class docstring)."""
        return self.region_method.system

    @property
    def basis(self) -> MappingBasis:
        """The polar-decomposed mappings ``fine ∘ amplified-rough⁻¹`` of every pair and triangle (derived)."""
        return self.region_method.basis

    @property
    def gain(self) -> Float[Array, " V"] | None:
        """The character's amplitude (``ctjax.gain_field``), or ``None`` without ``gain_shrink`` (derived)."""
        return self.region_method.gain

    @property
    def displacement(self):
        """``method="ctjax"``: the character's displacement map (a gated pair of ``(V, 3, 3)`` maps,
        ``DisplacementMethod.map``), else ``None`` (derived)."""
        return self._displacement_method().map if self.method == "ctjax" else None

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

        ``method``: ``"ctjax"`` (the default; :class:`ctjax.DisplacementMethod`) learns the
        character's displacement map from the pairs (``ctjax.learn_default_map``: two per-vertex maps
        of the rough motion, a safe one, a gain, and an accurate one, 3×3, a gate that uses the
        accurate one only where the input moves a vertex along the pairs' motion, a dead zone that
        leaves DT where a map changes the motion by a percent or two, and a per-vertex confidence that
        falls back to DT where the held-out pairs say the map moves away from the fine shapes; every
        setting chosen on held-out training pairs), and :meth:`transfer` then applies it with no
        mapping by default (``coefficients="none"``; ``"lsq"`` adds the paper's mappings on top of
        it). ``"paper"`` (:class:`ctjax.PaperMethod`) is docs/method.md §1-§6 exactly. With one training pair
        nothing can be held out, and ``"ctjax"`` is the paper's method. The regions are segmented for
        both (the coefficients of ``"lsq"`` are per region).

        ``gain`` (``method="paper"`` only): ``None`` (the paper's method), ``"learned"`` or a number
        ``k > 0``: first estimate the character's amplitude, a per-vertex gain on the rough
        displacement fitted to the pairs (``ctjax.gain_field``: ridge toward 1 with shrink ``k``;
        ``"learned"`` picks ``k`` on held-out training pairs by ``ctjax.learn_shrink``, with
        ``gain_options`` as its keyword arguments), then fit the mappings to the amplified rough
        shapes: they carry only the style the gain misses, and every input is amplified the same way
        before it is transferred (``notebooks/03_learned_coefficients.ipynb``).
        """
        rest_c, _, tris, _, rough, fine = checked_pairs(rest, triangles, rough_train, fine_train,
                                                        drop_degenerate=drop_degenerate, names=names)
        method = _check_method(method, gain, gain_options, rough.shape[0])
        shrink = _gain_shrink(gain, gain_options, rest_c, rough, fine)
        premap = None
        if method == "ctjax":
            check_mappings(rest_c, rough, fine, tris, names)  # the paper's mappings, as for "paper", first
            premap = DisplacementMethod.fit(rest_c, tris, rough, fine)
        fitted = fit_paper(rest, triangles, rough, fine, regions=regions, levels=levels, lambdas=lambdas,
                           segment_on=segment_on, bounds=bounds, blend=blend, drop_degenerate=drop_degenerate,
                           gain_shrink=shrink, premap=premap, names=names)
        p, kept = fitted.method, fitted.kept
        model = cls(rest=p.rest, rough_train=p.rough_train, fine_train=p.fine_train, regions=p.regions,
                    region_levels=jnp.asarray(fitted.levels), membership=p.membership, topology=p.topology,
                    kept_triangles=jnp.asarray(kept, jnp.int32), bounds=p.bounds, blend=p.blend,
                    names=None if names is None else tuple(str(n) for n in names), gain_shrink=shrink,
                    map_settings=None if premap is None else premap.settings,
                    adjacency=None if premap is None else premap.adjacency,
                    map_confidence=None if premap is None else premap.confidence, method=method)
        # what the transfers derive, computed once here on the model's own arrays (cached by identity)
        model.region_method.system
        if method == "paper":
            model.region_method.basis
        else:
            model.displacement
        return model

    def amplify(self, shapes: Float[Array, "*K V 3"]) -> Float[Array, "*K V 3"]:
        """Rough shapes as the mappings see them: ``rest + gain ⊙ (shapes − rest)``, or unchanged
        without a gain; with a displacement map (``method="ctjax"``), ``rest + A_v (shapes − rest)``.
        jit-able and differentiable."""
        return self.region_method.amplify(shapes)

    def restricted(self, keep) -> "CharacterTransfer":
        """The model on the training pairs ``keep`` only (same regions, same vertex system): the
        mappings are per pair, so this is slicing; a gain or a displacement map is refitted to the
        kept pairs (same settings), and their mappings to it (derived). Used for held-out training tasks."""
        keep = np.asarray(keep)
        return dataclasses.replace(self, rough_train=self.rough_train[keep], fine_train=self.fine_train[keep],
                                   names=None)

    @numpy_boundary
    def learn_estimator(self, **kw) -> "CharacterTransfer":
        """A copy of the model with a learned coefficient estimator (``ctjax.fit_estimator``: trained
        on held-out training pairs only, never on test shapes); then
        ``transfer(..., coefficients="learned")`` uses it. Keyword arguments go to ``fit_estimator``."""
        from .._research.learn import fit_estimator

        return dataclasses.replace(self, estimator=fit_estimator(self.region_method, **kw))

    def coefficient_option(self, coefficients) -> CoefficientOption:
        """``coefficients=`` as the model reads it (a :class:`CoefficientOption`): ``None`` is the model's
        default (``"none"`` for ``method="ctjax"``, else ``"lsq"``); ``"learned"`` is the model's
        estimator (a clear error without one)."""
        option = coefficient_option(coefficients, default="none" if self.method == "ctjax" else "lsq")
        if option.kind == "learned":
            if self.estimator is None:
                raise InputError("coefficients='learned': this model has no estimator; "
                                 "use model = model.learn_estimator() first")
            option = CoefficientOption("estimator", self.estimator)
        return option

    @surfaces_host_errors
    def transfer(self, rough_inputs, *, coefficients=None, anchors=None, anchor_weight=1.0, solver="auto", blend=None,
                 return_info=False, sharding=None):
        """Sculpt rough inputs ``(K, V, 3)`` (or one ``(V, 3)``) in the character's style.

        NumPy in, NumPy out: the inputs are checked and the call computes in float64 (scoped; see
        ``ctjax.precision``). JAX in, JAX out: when any array argument (the inputs, the coefficients,
        the anchors) is a JAX array or a tracer, or the model itself is traced (``jax.jit``,
        ``jax.grad``, ``jax.vmap`` of the model), the call is the method's pure transfer
        (:attr:`transfer_method`, :attr:`region_method`), with the checks that shapes allow, and
        returns JAX arrays in the widest float dtype given (as JAX canonicalises it: float32 with x64
        off, with a ``ctjax.Float32SolveWarning``).

        ``coefficients``: ``None`` (the model's default: ``"none"`` for ``method="ctjax"``, else
        ``"lsq"``), ``"lsq"`` (the paper's per-region box least squares),
        ``"learned"`` (the estimator of :meth:`learn_estimator`), ``"none"`` (no mapping: the input
        as it is, amplified by the model's gain or displacement map if it has one), an Estimator, or
        by hand, ``(R, M)`` for every input or ``(K, R, M)``. ``anchors``: ``None`` (each input's
        static vertices, held at the input's positions), or a fixed set (vertex indices or a ``(V,)``
        mask) for every input. ``solver``: ``"auto"`` (direct on CPU, CG on accelerators), ``"cg"``
        or ``"direct"``. Returns ``(K, V, 3)`` (``(V, 3)`` for one input), and with
        ``return_info=True`` also a :class:`CTInfo` (``coefficients`` ``(K, R, M)``, ``anchors``
        ``(K, V)``, the solve's report; zero coefficients and no solve for ``"none"``).

        ``sharding``: ``None`` (one device), ``"auto"`` (the batch axis over all of ``jax.devices()``,
        every process's) or a ``jax.sharding.NamedSharding`` of the batch axis. Then the result is a
        ``jax.Array`` sharded like that when the shard count divides K (else padded, transferred,
        trimmed), ``solver="auto"`` picks CG on several devices and ``"direct"`` runs per shard;
        ``rough_inputs`` may be a global ``jax.Array`` spanning processes. See ``ctjax._scale.shard``.
        """
        option = self.coefficient_option(coefficients)
        if sharding is not None:
            from .._scale.shard import transfer_sharded

            return transfer_sharded(self.region_method, rough_inputs, sharding=sharding, coefficients=option,
                                    anchors=anchors, anchor_weight=anchor_weight, solver=solver, blend=blend,
                                    return_info=return_info)
        traced_estimator = option.kind == "estimator" and is_traced(option.value)
        if is_jax(rough_inputs, option.value if option.kind == "array" else None, anchors) or is_traced(self) \
                or traced_estimator:
            out, info = self._transfer_traced(rough_inputs, option, anchors, anchor_weight, solver, blend)
        else:
            out, info = self._transfer_numpy(rough_inputs, option, anchors, anchor_weight, solver, blend)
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

    def _apply(self, x, option: CoefficientOption, coef, fixed, weight, solver, blend):
        """The methods on a ``(K, V, 3)`` JAX batch: ``(outputs, CTInfo)``."""
        resolve_solver(solver)
        blend = blend_option(blend, self.blend)
        paper = self.region_method
        if option.kind == "none":
            if self.method == "ctjax":  # the default method itself; the info of a solve with zero coefficients
                out, dinfo = self._displacement_method().transfer(x)
                out, info = _unmapped_info(paper, out, fixed, weight)
                return out, DefaultInfo(**{f.name: getattr(info, f.name) for f in dataclasses.fields(info)},
                                        risk=dinfo.risk)
            return paper.unmapped(x, anchors=fixed, anchor_weight=weight)
        if option.kind == "estimator":
            coef = option.value.coefficients(paper, x)
        return paper.transfer(x, coef, anchors=fixed, anchor_weight=weight, solver=solver, blend=blend)

    def _coefficient_batch(self, coef, k: int, xp):
        """Coefficients as ``(K, R, M)``: one ``(R, M)`` set broadcast over the ``k`` inputs, or
        checked (``xp``: ``np`` or ``jnp``, the array module of ``coef``)."""
        r, m = self.n_regions, self.n_examples
        if coef.shape == (r, m):
            coef = xp.broadcast_to(coef, (k, r, m))
        if coef.shape != (k, r, m):
            raise InputError(f"coefficients: expected shape ({r}, {m}) or ({k}, {r}, {m}), got {coef.shape}")
        return coef

    def _transfer_traced(self, rough_inputs, option, anchors, anchor_weight, solver, blend):
        """JAX arrays or tracers in (NumPy arrays beside them are checked): shape checks only; the dtype is
        the widest of the inputs, the coefficients and the model's (as JAX canonicalises it)."""
        n_v = self.rest.shape[0]
        if not is_jax(rough_inputs):
            rough_inputs = jnp.asarray(check.vertices(rough_inputs, "rough_inputs", n_vertices=n_v, batched=None,
                                                      dtype=np.asarray(rough_inputs).dtype if np.asarray(
                                                          rough_inputs).dtype.kind == "f" else np.float64))
        if rough_inputs.ndim not in (2, 3) or rough_inputs.shape[-2:] != (n_v, 3):
            raise InputError(f"rough_inputs: expected shape (K, {n_v}, 3) or ({n_v}, 3), got {rough_inputs.shape}")
        single = rough_inputs.ndim == 2
        x = rough_inputs[None] if single else rough_inputs
        dtype = widest_float(x, self.rest, option.value if option.kind == "array" else None)
        x = x.astype(dtype)
        coef = None
        if option.kind == "array":
            value = option.value
            if not is_jax(value):
                value = check.real(value, "coefficients", np.asarray(value).dtype if np.asarray(value).dtype.kind
                                   == "f" else np.float64)
                if not np.all(np.isfinite(value)):
                    raise InputError("coefficients: non-finite value")
            coef = self._coefficient_batch(jnp.asarray(value).astype(dtype), x.shape[0], jnp)
        fixed = None if anchors is None else _anchor_mask(anchors, n_v)
        weight = anchor_weight if is_jax(anchor_weight) else check.positive(anchor_weight, "anchor_weight")
        out, info = self._apply(x, option, coef, fixed, jnp.asarray(weight).astype(dtype), solver, blend)
        return (out[0] if single else out), info

    @numpy_boundary
    def _transfer_numpy(self, rough_inputs, option, anchors, anchor_weight, solver, blend):
        """NumPy in: every input checked, NumPy out, the solve's convergence checked."""
        dtype = self.rest.dtype
        n_v = self.rest.shape[0]
        x = check.vertices(rough_inputs, "rough_inputs", n_vertices=n_v, batched=None, dtype=dtype)
        single = x.ndim == 2
        x = x[None] if single else x
        coef = None
        if option.kind == "array":
            coef = self._coefficient_batch(check.real(option.value, "coefficients", dtype), x.shape[0], np)
            if not np.all(np.isfinite(coef)):
                raise InputError("coefficients: non-finite value")
            coef = jnp.asarray(coef)
        fixed = None if anchors is None else jnp.asarray(check.anchors(anchors, n_v))
        weight = check.positive(anchor_weight, "anchor_weight")
        out, info = self._apply(jnp.asarray(x), option, coef, fixed, jnp.asarray(weight, dtype), solver, blend)
        check_coefficients(info.coefficients_result, "transfer")
        check_solve(info.solve, "transfer")
        out = np.asarray(out)
        return (out[0] if single else out), info


class DefaultInfo(CTInfo):
    """:class:`CTInfo` of the default method (``method="ctjax"``, no mapping on top) with ``risk``
    ``(K,)``: per input the share of its motion the training pairs' own motion does not explain
    (``ctjax._methods.displacement.risk``); the shapes an artist should check first are the riskiest."""

    risk: Float[Array, " K"] | None = None


def _unmapped_info(paper: PaperMethod, out, fixed, weight):
    """``(out, CTInfo)`` of a transfer with no mapping whose output ``out`` is already known (the
    default method's): the info the zero-coefficient solve reports (``unmapped_apply`` of ``out``)."""
    if paper.rest.dtype != out.dtype:
        paper = cast_floats(paper, out.dtype)
    return unmapped_apply(paper.system, out, fixed, weight, paper.rest, n_regions=paper.n_regions,
                          n_examples=paper.n_examples)


def _anchor_mask(anchors, n_v: int):
    """A ``(V,)`` bool mask from anchors given to the traced path: a mask, or vertex indices."""
    if not isinstance(anchors, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(check.anchors(anchors, n_v))
    if anchors.dtype == bool:
        if anchors.shape != (n_v,):
            raise InputError(f"anchors: a mask must have shape ({n_v},), got {anchors.shape}")
        return anchors
    return jnp.zeros(n_v, bool).at[anchors.reshape(-1)].set(True)


#: ``fit``'s ``method``: the default (:class:`ctjax.DisplacementMethod`) or the paper's (:class:`ctjax.PaperMethod`)
MethodName = Literal["ctjax", "paper"]


def _check_method(method, gain, gain_options, n_pairs: int) -> MethodName:
    """``fit``'s ``method``, checked (the one place); ``"ctjax"`` with one pair is the paper's (nothing
    to hold out)."""
    if method not in get_args(MethodName):
        raise InputError(f"method: expected 'ctjax' or 'paper', got {method!r}")
    if method == "ctjax" and (gain is not None or gain_options):
        raise InputError("gain / gain_options go with method='paper' "
                         "(method='ctjax' learns its own displacement map)")
    return "paper" if n_pairs < 2 else method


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
