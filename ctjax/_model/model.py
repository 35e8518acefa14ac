"""``CharacterTransfer``: the fitted model (an ``equinox.Module``; array fields are leaves)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import default_dtype
from .._pipelines.ct import cached_topology, ct_apply, fit_basis
from .._solve.direct import surfaces_host_errors
from .._solve.solve import check_solve, resolve_solver
from .._solve.system import PoissonSystem
from .._stages.amplitude import amplify, gain_field
from .._stages.blend import BLENDS
from .._stages.coefficients import check_coefficients, region_membership
from .._stages.mapping import MappingBasis, check_mappings
from .._stages.segment import segment


class CharacterTransfer(eqx.Module):
    """A character's individual-expression model: mappings from M training pairs, regions, and the
    vertex-solve system of its rest mesh. Build it with :meth:`fit`; apply it with :meth:`transfer`.

    Array fields are leaves: ``rest`` ``(V, 3)``, ``rough_train``/``fine_train`` ``(M, V, 3)``,
    ``regions`` ``(T,)``, ``region_levels`` ``(L, T)`` (the ids after each level of the automatic
    segmentation; ``L = 0`` otherwise), ``membership`` ``(R, V)``, ``basis`` (the decomposed
    mappings), ``system`` (the vertex-solve matrix), ``kept_triangles`` ``(T,)`` (indices into the
    triangle list given to :meth:`fit`; all of them unless ``drop_degenerate`` dropped some),
    ``gain`` ``(V,)`` or ``None`` (see :meth:`fit`; ``rough_train`` stays as given, and every rough
    shape, training or input, is amplified by :meth:`amplify` before the mappings see it),
    ``displacement`` ``(V, 3, 3)`` or ``None`` (``method="ctjax"``: the displacement map of
    ``ctjax._research.style``, applied by :meth:`amplify` in place of the gain).
    """

    rest: Float[Array, "V 3"]
    rough_train: Float[Array, "M V 3"]
    fine_train: Float[Array, "M V 3"]
    regions: Int[Array, " T"]
    region_levels: Int[Array, "L T"]
    membership: Float[Array, "R V"]
    basis: MappingBasis
    system: PoissonSystem
    kept_triangles: Int[Array, " T"]
    bounds: tuple[float, float] = eqx.field(static=True)
    blend: str = eqx.field(static=True)
    names: tuple | None = eqx.field(static=True, default=None)
    estimator: object = None  # a learned ctjax._research.learn.Estimator, or None (see learn_estimator)
    gain: Float[Array, " V"] | None = None  # the character's amplitude (ctjax._stages.amplitude), or None (the paper)
    gain_shrink: float | None = eqx.field(static=True, default=None)  # its shrink k (refit on held-out pairs)
    displacement: Float[Array, "V 3 3"] | None = None  # method="ctjax": the displacement map (ctjax._research.style)
    map_settings: object = eqx.field(static=True, default=None)  # its MapSettings (refit on held-out pairs)
    method: str = eqx.field(static=True, default="paper")  # "paper" or "ctjax" (see fit)

    @property
    def triangles(self) -> np.ndarray:
        """``(T, 3)`` the triangles the model uses."""
        return np.asarray(self.system.topology.triangles)

    @property
    def n_regions(self) -> int:
        return int(self.membership.shape[0])

    @property
    def n_examples(self) -> int:
        return int(self.rough_train.shape[0])

    @classmethod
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
        (``ctjax._research.style``: a per-vertex 3×3 map of the rough motion, its settings chosen on
        held-out training pairs), and :meth:`transfer` then applies it with no mapping by default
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
        if method not in ("ctjax", "paper"):
            raise InputError(f"method: expected 'ctjax' or 'paper', got {method!r}")
        if method == "ctjax" and (gain is not None or gain_options):
            raise InputError("gain / gain_options go with method='paper' "
                             "(method='ctjax' learns its own displacement map)")
        method = "paper" if rough.shape[0] < 2 else method
        shrink = _gain_shrink(gain, gain_options, rest, rough, fine)
        g = None if shrink is None else gain_field(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine), shrink)
        rough_used = rough if g is None else np.asarray(amplify(jnp.asarray(rest), jnp.asarray(rough), g))
        dmap, settings = _displacement_map(rest, rough, fine, tris) if method == "ctjax" else (None, None)
        if dmap is not None:
            from .._research.style import apply_map

            rough_used = np.asarray(apply_map(jnp.asarray(rest), jnp.asarray(rough), dmap))
        if g is not None or dmap is not None:
            check_mappings(rest, rough_used, fine, tris, names)  # amplified rough shapes must stay invertible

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

        topo = cached_topology(tris, n_v)
        rest_j = jnp.asarray(rest)
        system = PoissonSystem.assemble(rest_j, topo)
        basis = jax.jit(fit_basis)(rest_j, jnp.asarray(rough_used), jnp.asarray(fine), topo.triangles)
        levels_arr = np.stack(per_level) if per_level else np.zeros((0, len(tris)), np.int32)
        return cls(rest=rest_j, rough_train=jnp.asarray(rough), fine_train=jnp.asarray(fine), regions=jnp.asarray(reg),
                   region_levels=jnp.asarray(levels_arr),
                   membership=jnp.asarray(region_membership(reg, tris, n_v, n_reg), dtype),
                   basis=basis, system=system, kept_triangles=jnp.asarray(kept, jnp.int32), bounds=bounds, blend=blend,
                   names=None if names is None else tuple(str(n) for n in names), gain=g, gain_shrink=shrink,
                   displacement=dmap, map_settings=settings, method=method)

    def amplify(self, shapes: Float[Array, "*K V 3"]) -> Float[Array, "*K V 3"]:
        """Rough shapes as the mappings see them: ``rest + gain ⊙ (shapes − rest)``, or unchanged
        without a gain; with a displacement map (``method="ctjax"``), ``rest + A_v (shapes − rest)``.
        jit-able and differentiable."""
        if self.displacement is not None:
            from .._research.style import apply_map

            return apply_map(self.rest, shapes, self.displacement)
        return shapes if self.gain is None else amplify(self.rest, shapes, self.gain)

    def restricted(self, keep) -> "CharacterTransfer":
        """The model on the training pairs ``keep`` only (same regions, same vertex system): the
        mappings are per pair, so this is slicing; with a gain, the gain is refitted to the kept
        pairs (same shrink) and their mappings to it. Used for held-out training tasks."""
        keep = np.asarray(keep)
        rough, fine = self.rough_train[keep], self.fine_train[keep]
        if self.displacement is not None:
            from .._research.style import displacement_map, vertex_adjacency

            adjacency = vertex_adjacency(self.triangles, self.rest.shape[0])
            disp = displacement_map(self.rest, rough, fine, adjacency, self.map_settings)
            model = dataclasses.replace(self, rough_train=rough, fine_train=fine, displacement=disp, names=None)
            basis = jax.jit(fit_basis)(self.rest, model.amplify(rough), fine, self.system.topology.triangles)
            return dataclasses.replace(model, basis=basis)
        if self.gain is None:
            return dataclasses.replace(self, rough_train=rough, fine_train=fine,
                                       basis=jax.tree.map(lambda a: a[keep], self.basis), names=None)
        g = gain_field(self.rest, rough, fine, self.gain_shrink)
        basis = jax.jit(fit_basis)(self.rest, amplify(self.rest, rough, g), fine, self.system.topology.triangles)
        return dataclasses.replace(self, rough_train=rough, fine_train=fine, basis=basis, gain=g, names=None)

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

        coefficients = self.default_coefficients(coefficients)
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

    def default_coefficients(self, coefficients):
        """``coefficients`` as given, or when ``None`` the model's default: ``"none"`` for
        ``method="ctjax"`` (its displacement map alone), else the paper's least squares (``None``)."""
        return "none" if coefficients is None and self.method == "ctjax" else coefficients

    def transfer_jax(self, rough_inputs: Float[Array, "K V 3"], coefficients: Float[Array, "K R M"] | None = None,
                     *, anchors=None, anchor_weight: float = 1.0, solver: str = "cg", blend: str | None = None):
        """The differentiable core of :meth:`transfer`: JAX arrays in, ``(outputs, CTInfo)`` out, no
        checks (safe under ``jit``/``vmap``/``grad``). ``anchors``: ``None`` or a ``(V,)`` bool mask.
        ``coefficients``: ``None``/``"lsq"``, ``"learned"``, ``"none"``, an Estimator, or ``(K, R, M)``.
        With a gain (:meth:`fit`), every rough shape is amplified first (:meth:`amplify`)."""
        coefficients = self._resolve_coefficients(coefficients, rough_inputs)
        blend = self.blend if blend is None else blend
        fixed = None if anchors is None else jnp.asarray(anchors, bool)
        return ct_apply(self.system, self.basis, self.rest, self.amplify(self.rough_train), self.membership,
                        self.regions, self.amplify(rough_inputs), coefficients, fixed,
                        jnp.asarray(anchor_weight, self.rest.dtype), bounds=self.bounds,
                        solver=resolve_solver(solver), blend=blend)

    @surfaces_host_errors
    def transfer(self, rough_inputs, *, coefficients=None, anchors=None, anchor_weight=1.0, solver="auto", blend=None,
                 return_info=False, sharding=None):
        """Sculpt rough inputs ``(K, V, 3)`` (or one ``(V, 3)``) in the character's style.

        ``coefficients``: ``None`` (the model's default: ``"none"`` for ``method="ctjax"``, else
        ``"lsq"``), ``"lsq"`` (the paper's per-region box least squares),
        ``"learned"`` (the estimator of :meth:`learn_estimator`), ``"none"`` (no mapping: the input
        as it is, amplified by the model's gain if it has one), an Estimator, or by hand,
        ``(R, M)`` for every input or ``(K, R, M)``. ``anchors``: ``None`` (each input's static vertices, held at the
        input's positions), or a fixed set (vertex indices or a ``(V,)`` mask) for every input.
        ``solver``: ``"auto"`` (direct on CPU, CG on accelerators), ``"cg"`` or ``"direct"``.
        Returns NumPy ``(K, V, 3)`` (``(V, 3)`` for one input), and with ``return_info=True`` also a
        :class:`CTInfo` (``coefficients`` ``(K, R, M)``, ``anchors`` ``(K, V)``, the solve's report).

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
        dtype = self.rest.dtype
        n_v = self.rest.shape[0]
        x = check.vertices(rough_inputs, "rough_inputs", n_vertices=n_v, batched=None, dtype=dtype)
        single = x.ndim == 2
        x = x[None] if single else x
        coef = self._resolve_coefficients(coefficients, jnp.asarray(x))
        if coef is not None:
            coef = check.real(coef, "coefficients", dtype)
            r, m = self.n_regions, self.n_examples
            if coef.shape == (r, m):
                coef = np.broadcast_to(coef, (x.shape[0], r, m))
            if coef.shape != (x.shape[0], r, m):
                raise InputError(f"coefficients: expected shape ({r}, {m}) or ({x.shape[0]}, {r}, {m}), "
                                 f"got {coef.shape}")
            if not np.all(np.isfinite(coef)):
                raise InputError("coefficients: non-finite value")
            coef = jnp.asarray(coef)
        fixed = None if anchors is None else check.anchors(anchors, n_v)
        weight = check.positive(anchor_weight, "anchor_weight")
        blend = self.blend if blend is None else blend
        if blend not in BLENDS:
            raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
        coef = "lsq" if coef is None else coef  # resolved: None here is the least squares, not the default
        out, info = self.transfer_jax(jnp.asarray(x), coef, anchors=fixed, anchor_weight=weight, solver=solver,
                                      blend=blend)
        check_coefficients(info.coefficients_result, "transfer")
        check_solve(info.solve, "transfer")
        out = np.asarray(out)
        out = out[0] if single else out
        return (out, info) if return_info else out


def _displacement_map(rest, rough, fine, tris):
    """``method="ctjax"``'s displacement map ``(V, 3, 3)`` and its settings, learned from the pairs."""
    from .._research.style import displacement_map, learn_map, vertex_adjacency

    settings = learn_map(rest, rough, fine, tris)
    disp = displacement_map(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine),
                            vertex_adjacency(tris, rest.shape[0]), settings)
    return disp, settings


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
