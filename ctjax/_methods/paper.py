"""The paper's method (Kato et al., METHOD.md) as a method object: :class:`PaperMethod`.

Mappings ``fine ∘ rough⁻¹`` of every training pair and triangle, polar-decomposed; automatic
hierarchical regions; per-region box-constrained coefficients fitted to each input; the blended
mappings applied to the input's deformation gradients; one vertex solve. Its pure form is
``ctjax.character_transfer`` (``ctjax._pipelines.ct``), which :meth:`PaperMethod.transfer` equals.

With ``gain_shrink`` it is the paper's method on amplified rough shapes (the character's amplitude,
``ctjax.gain_field``), and with ``premap`` (a :class:`~ctjax.DisplacementMethod`) the paper's mappings
on top of the default method's displacement map (``coefficients="lsq"`` of a default model).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._pipelines.ct import CTInfo, cached_topology, ct_apply, fit_basis, unmapped_apply
from .._solve.solve import resolve_solver
from .._solve.system import PoissonSystem
from .._solve.topology import Topology
from .._stages.amplitude import amplify, gain_field
from .._stages.coefficients import normal_equations, region_coefficients, region_membership
from .._stages.mapping import MappingBasis, check_mappings
from .._stages.segment import segment
from .base import AbstractTransferMethod, Blend, blend_option, cached, widest_float
from .default import DisplacementMethod, cast_floats, checked_pairs

__all__ = ["PaperMethod", "as_region_method"]


class PaperMethod(AbstractTransferMethod):
    """The paper's method (METHOD.md exactly; ``CharacterTransfer.fit(method="paper")``).

    Fields: ``rest`` ``(V, 3)``, ``rough_train``/``fine_train`` ``(M, V, 3)``, ``regions`` ``(T,)``,
    ``membership`` ``(R, V)`` (0/1, from the regions: no gradient flows through it), ``topology``
    (the mesh's integer structure), and static ``bounds`` (the coefficient box), ``blend``
    (``"slerp"``: the paper; ``"log"``, ``"linear"``: baselines), ``gain_shrink`` (``None``, or the
    amplitude's shrink ``k``) and ``premap`` (``None``, or a :class:`DisplacementMethod` whose map
    every rough shape goes through first). What derives from them (:attr:`system`, :attr:`basis`,
    :attr:`gain`) is recomputed in the trace wherever they are traced, so gradients with respect to
    every field are true. Build it with :meth:`fit`; :meth:`transfer` equals
    ``ctjax.character_transfer`` of the same arrays."""

    rest: Float[Array, "V 3"]
    rough_train: Float[Array, "M V 3"]
    fine_train: Float[Array, "M V 3"]
    regions: Int[Array, " T"]
    membership: Float[Array, "R V"]
    topology: Topology
    bounds: tuple[float, float] = eqx.field(static=True, default=(0.0, 1.0))
    blend: Blend = eqx.field(static=True, default="slerp")
    gain_shrink: float | None = eqx.field(static=True, default=None)
    premap: DisplacementMethod | None = None

    @classmethod
    def fit(cls, rest, triangles, rough_train, fine_train, *, regions=None, levels=4, lambdas=(1, 2, 3, 4),
            segment_on="fine", bounds=(0.0, 1.0), blend="slerp", drop_degenerate=False, gain_shrink=None,
            premap: DisplacementMethod | None = None) -> PaperMethod:
        """Fit from the rest mesh ``(V, 3)``, ``triangles`` ``(T, 3)`` and M training pairs ``(M, V, 3)``
        (NumPy in, checked; float64 unless inside ``ctjax.precision("float32")``).

        ``regions``: ``None`` (automatic hierarchical segmentation: ``levels`` splits with geometry
        weights ``lambdas``, features from the ``segment_on`` = ``"fine"`` or ``"rough"``
        displacements), ``"single"`` (one region), or ``(T,)`` ids ``0..R-1``. ``bounds``: the
        coefficient box; ``blend``: ``"slerp"``, ``"log"`` or ``"linear"``; ``drop_degenerate``: drop
        zero-area rest triangles instead of refusing them; ``gain_shrink``: ``None`` or ``k > 0`` (the
        amplitude; ``ctjax.learn_shrink`` learns one); ``premap``: a fitted :class:`DisplacementMethod`."""
        from .._base.precision import numpy_boundary

        return numpy_boundary(fit_paper)(rest, triangles, rough_train, fine_train, regions=regions, levels=levels,
                                         lambdas=lambdas, segment_on=segment_on, bounds=bounds, blend=blend,
                                         drop_degenerate=drop_degenerate, gain_shrink=gain_shrink,
                                         premap=premap).method

    @property
    def n_regions(self) -> int:
        """R, the number of regions."""
        return int(self.membership.shape[0])

    @property
    def gain(self) -> Float[Array, " V"] | None:
        """The character's amplitude ``(V,)`` (``ctjax.gain_field``), or ``None`` without ``gain_shrink``."""
        if self.gain_shrink is None:
            return None
        return cached("gain", functools.partial(_gain, shrink=self.gain_shrink),
                      (self.rest, self.rough_train, self.fine_train), (self.gain_shrink,))

    @property
    def system(self) -> PoissonSystem:
        """The vertex-solve system of ``rest`` (derived)."""
        return cached("system", _assemble, (self.rest, self.topology))

    @property
    def basis(self) -> MappingBasis:
        """The polar-decomposed mappings ``fine ∘ amplified-rough⁻¹`` of every pair and triangle (derived)."""
        settings = None if self.premap is None else self.premap.settings
        return cached("basis", functools.partial(_basis, shrink=self.gain_shrink),
                      (self.rest, self.rough_train, self.fine_train, self.topology, self.premap),
                      (self.gain_shrink, settings))

    def amplify(self, shapes: Float[Array, "*K V 3"]) -> Float[Array, "*K V 3"]:
        """Rough shapes as the mappings see them: through ``premap``'s map, or ``rest + gain ⊙ (shapes −
        rest)``, or unchanged (the paper)."""
        if self.premap is not None:
            return self.premap.amplify(shapes)
        gain = self.gain
        return shapes if gain is None else amplify(self.rest, shapes, gain)

    def coefficients(self, rough_inputs: Float[Array, "K V 3"]) -> Float[Array, "K R M"]:
        """The paper's coefficients ``(K, R, M)``: per region, the box least squares of the input's
        displacement on the training pairs' (METHOD.md §4)."""
        h, g = normal_equations(self.membership, self.rest, self.amplify(self.rough_train), self.amplify(rough_inputs))
        return region_coefficients(h, g, self.bounds)

    def transfer(self, rough_inputs: Float[Array, "K V 3"], coefficients: Float[Array, "*K R M"] | None = None, *,
                 anchors: Bool[Array, " V"] | None = None, anchor_weight=1.0, solver: str = "auto",
                 blend: str | None = None) -> tuple[Float[Array, "K V 3"], CTInfo]:
        """Character Transfer of rough inputs ``(K, V, 3)``: ``(outputs (K, V, 3), CTInfo)``.

        ``coefficients``: ``None`` (the paper's box least squares), or ``(R, M)`` / ``(K, R, M)``.
        ``anchors``: ``None`` (each input's static vertices) or a ``(V,)`` bool mask. ``solver``:
        ``"auto"``, ``"cg"`` or ``"direct"``; ``blend``: the method's own unless given. Pure: computed
        in the widest float dtype of the inputs, the coefficients and the method's arrays."""
        method, x, coef = _common_dtype(self, rough_inputs, coefficients)
        if coef is not None and coef.ndim == 2:
            coef = jnp.broadcast_to(coef, (x.shape[0],) + coef.shape)
        blend = blend_option(blend, method.blend)
        membership = jax.lax.stop_gradient(method.membership)  # from the integer regions: not differentiable
        return ct_apply(method.system, method.basis, method.rest, method.amplify(method.rough_train), membership,
                        method.regions, method.amplify(x), coef, anchors, jnp.asarray(anchor_weight, x.dtype),
                        bounds=method.bounds, solver=resolve_solver(solver), blend=blend)

    def unmapped(self, rough_inputs: Float[Array, "K V 3"], *, anchors: Bool[Array, " V"] | None = None,
                 anchor_weight=1.0) -> tuple[Float[Array, "K V 3"], CTInfo]:
        """:meth:`transfer` with every coefficient zero, without its solve (whose result it is exactly:
        the amplified inputs; ``ctjax._pipelines.ct.unmapped_apply``)."""
        method, x, _ = _common_dtype(self, rough_inputs, None)
        return unmapped_apply(method.system, method.amplify(x), anchors, jnp.asarray(anchor_weight, x.dtype),
                              method.rest, n_regions=method.n_regions, n_examples=method.n_examples)

    def restricted(self, keep) -> PaperMethod:
        """The method on the training pairs ``keep`` only (same regions, same vertex system): the mappings
        are per pair, so this is slicing; a gain or a premap is refitted to the kept pairs (derived)."""
        keep = np.asarray(keep)
        premap = None if self.premap is None else self.premap.restricted(keep)
        return dataclasses.replace(self, rough_train=self.rough_train[keep], fine_train=self.fine_train[keep],
                                   premap=premap)


_assemble = jax.jit(PoissonSystem.assemble)


@functools.partial(jax.jit, static_argnames="shrink")
def _gain(rest, rough_train, fine_train, *, shrink):
    return gain_field(rest, rough_train, fine_train, shrink)


@functools.partial(jax.jit, static_argnames="shrink")
def _basis(rest, rough_train, fine_train, topology: Topology, premap, *, shrink) -> MappingBasis:
    """The mappings of the pairs, of the amplified rough shapes (as ``_pipelines.ct._ct_core`` fits them)."""
    if premap is not None:
        rough = premap.amplify(rough_train)
    elif shrink is not None:
        rough = amplify(rest, rough_train, gain_field(rest, rough_train, fine_train, shrink))
    else:
        rough = rough_train
    return fit_basis(rest, rough, fine_train, topology.triangles)


def _common_dtype(method, x, coefficients):
    arrays = [x, method.rest] + ([] if coefficients is None else [coefficients])
    dtype = widest_float(*arrays)
    if method.rest.dtype != dtype:
        method = cast_floats(method, dtype)
    x = x.astype(dtype) if x.dtype != dtype else x
    coef = None if coefficients is None else jnp.asarray(coefficients).astype(dtype)
    return method, x, coef


class PaperFit(NamedTuple):
    """:func:`fit_paper`'s result: the method, the kept triangles' indices ``(T,)`` into the list
    given, and the region ids after each segmentation level ``(L, T)`` (``L = 0`` without one)."""

    method: PaperMethod
    kept: np.ndarray
    levels: np.ndarray


def fit_paper(rest, triangles, rough_train, fine_train, *, regions=None, levels=4, lambdas=(1, 2, 3, 4),
              segment_on="fine", bounds=(0.0, 1.0), blend="slerp", drop_degenerate=False, gain_shrink=None,
              premap=None, names=None) -> PaperFit:
    """:meth:`PaperMethod.fit` (its NumPy-boundary body), with what a fitted model also keeps."""
    rest, tris_in, tris, kept, rough, fine = checked_pairs(rest, triangles, rough_train, fine_train,
                                                           drop_degenerate=drop_degenerate, names=names)
    dtype = rest.dtype
    n_v = rest.shape[0]
    bounds = check.bounds(bounds)
    blend = blend_option(blend)
    if segment_on not in ("fine", "rough"):
        raise InputError(f"segment_on must be 'fine' or 'rough', got {segment_on!r}")
    if gain_shrink is not None:
        if premap is not None:
            raise InputError("gain_shrink and premap: one amplitude at a time")
        gain_shrink = check.positive(gain_shrink, "gain_shrink")
    check_mappings(rest, rough, fine, tris, names)
    topology = cached_topology(tris, n_v)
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
    membership = jnp.asarray(region_membership(reg, tris, n_v, n_reg), dtype)
    method = PaperMethod(rest=jnp.asarray(rest), rough_train=jnp.asarray(rough), fine_train=jnp.asarray(fine),
                         regions=jnp.asarray(reg), membership=membership,
                         topology=topology, bounds=bounds, blend=blend, gain_shrink=gain_shrink, premap=premap)
    if gain_shrink is not None or premap is not None:  # amplified rough shapes must stay invertible
        check_mappings(rest, np.asarray(method.amplify(method.rough_train)), fine, tris, names)
    levels_arr = np.stack(per_level) if per_level else np.zeros((0, len(tris)), np.int32)
    return PaperFit(method, np.asarray(kept), levels_arr)


def as_region_method(model) -> PaperMethod:
    """The region-coefficient method of ``model``: a :class:`PaperMethod` itself, or a fitted
    ``ctjax.CharacterTransfer``'s ``region_method`` (what its ``coefficients=`` act on)."""
    if isinstance(model, PaperMethod):
        return model
    method = getattr(model, "region_method", None)
    if isinstance(method, PaperMethod):
        return method
    raise InputError(f"expected a PaperMethod or a fitted CharacterTransfer, got {type(model).__name__}")
