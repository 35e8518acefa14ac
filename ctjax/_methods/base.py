"""The method interface: a fitted transfer method is an ``equinox.Module`` with a pure transfer.

:class:`AbstractTransferMethod` is what every method is: the training pairs it was fitted on (array
fields, pytree leaves: ``jax.grad`` flows to them), and an abstract :meth:`~AbstractTransferMethod.transfer`
that maps a batch of rough inputs ``(K, V, 3)`` to sculpted shapes and its own info, jit-able,
vmap-able and differentiable, on JAX arrays only (no NumPy, no host checks: the public functions and
``ctjax.CharacterTransfer`` check first). The final methods are ``ctjax.PaperMethod`` (METHOD.md)
and ``ctjax.DisplacementMethod`` (the default); each has its own ``fit``.

Options that choose behaviour are checked here, once: :func:`coefficient_option` reads the
``coefficients=`` argument of a transfer into a :class:`CoefficientOption`, :func:`blend_option` the
``blend=`` argument (a :data:`Blend`).
"""

from __future__ import annotations

import abc
from collections import OrderedDict
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float

from .._base.errors import InputError

__all__ = ["AbstractEstimator", "AbstractTransferMethod", "Blend", "CoefficientOption", "blend_option", "cached",
           "coefficient_option", "is_jax", "is_traced", "widest_float"]


class AbstractTransferMethod(eqx.Module):
    """A fitted character-transfer method: the rest mesh ``rest`` ``(V, 3)`` and the M training
    pairs ``rough_train``, ``fine_train`` ``(M, V, 3)`` it learned from, and a pure :meth:`transfer`.

    Final subclasses: :class:`ctjax.PaperMethod` and :class:`ctjax.DisplacementMethod`."""

    rest: eqx.AbstractVar[Float[Array, "V 3"]]
    rough_train: eqx.AbstractVar[Float[Array, "M V 3"]]
    fine_train: eqx.AbstractVar[Float[Array, "M V 3"]]

    @abc.abstractmethod
    def transfer(self, rough_inputs: Float[Array, "K V 3"], **options) -> tuple[Float[Array, "K V 3"], Any]:
        """Sculpt rough inputs ``(K, V, 3)``: ``(outputs (K, V, 3), info)``, the info the method's own.
        Pure: JAX arrays in and out, jit-able and differentiable in the inputs and the method's arrays."""

    @abc.abstractmethod
    def restricted(self, keep) -> AbstractTransferMethod:
        """The method refitted on the training pairs ``keep`` only (its settings and structure kept):
        the held-out folds of a method's own learning."""

    @property
    def n_examples(self) -> int:
        """M, the number of training pairs."""
        return int(self.rough_train.shape[0])


class AbstractEstimator(eqx.Module):
    """Region coefficients ``(K, R, M)`` from a region method and its rough inputs (a learned estimator:
    ``ctjax.Estimator``). jit-able and differentiable in the estimator's parameters."""

    @abc.abstractmethod
    def coefficients(self, method, rough_inputs: Float[Array, "K V 3"]) -> Float[Array, "K R M"]:
        """Coefficients for ``method`` (a ``ctjax.PaperMethod`` or a fitted ``ctjax.CharacterTransfer``)."""


class CoefficientOption(NamedTuple):
    """A transfer's ``coefficients=`` argument, read: ``kind`` is ``"lsq"`` (the paper's per-region box
    least squares), ``"none"`` (no mapping), ``"learned"`` (the model's own estimator),
    ``"estimator"`` (``value``: an :class:`AbstractEstimator`) or ``"array"`` (``value``: coefficients
    ``(R, M)`` or ``(K, R, M)``, NumPy or JAX)."""

    kind: Literal["lsq", "none", "learned", "estimator", "array"]
    value: Any = None


#: the strings ``coefficients=`` accepts
COEFFICIENT_NAMES = ("lsq", "none", "learned")


def coefficient_option(coefficients, default: Literal["lsq", "none"] = "lsq") -> CoefficientOption:
    """``coefficients=`` as a :class:`CoefficientOption` (``None``: ``default``), or a clear ``InputError``."""
    if coefficients is None:
        return CoefficientOption(default)
    if isinstance(coefficients, CoefficientOption):
        return coefficients
    if isinstance(coefficients, str):
        if coefficients not in COEFFICIENT_NAMES:
            raise InputError(f"coefficients: expected None, 'lsq', 'learned', 'none', an Estimator or an array, "
                             f"got {coefficients!r}")
        return CoefficientOption(coefficients)
    if isinstance(coefficients, AbstractEstimator):
        return CoefficientOption("estimator", coefficients)
    return CoefficientOption("array", coefficients)


#: the blends of the mappings (``ctjax._stages.blend``): ``"slerp"`` (the paper), ``"log"``, ``"linear"``
Blend = Literal["slerp", "log", "linear"]


def blend_option(blend, default: Blend = "slerp") -> Blend:
    """``blend=`` checked (``None``: ``default``), or a clear ``InputError``."""
    from .._stages.blend import BLENDS

    blend = default if blend is None else blend
    if blend not in BLENDS:
        raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
    return blend


def is_jax(*trees) -> bool:
    """Whether any leaf of ``trees`` is a JAX array or a tracer (then a call takes the JAX path)."""
    return any(isinstance(a, (jax.Array, jax.core.Tracer)) for a in jax.tree.leaves(trees))


def is_traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is a tracer (inside ``jit``/``grad``/``vmap``)."""
    return any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(trees))


_CACHE: OrderedDict = OrderedDict()  # (tag, leaves' ids, statics) -> (the leaves, the value)
_CACHE_SIZE = 16


def cached(tag: str, fn, sources, statics: tuple = ()):
    """``fn(*sources)``: computed in the trace when any source is traced (so gradients with respect to
    the sources are true), else computed once per set of source arrays (by identity) and kept (the
    few most recent; a value first computed inside an outer trace is not kept). ``statics``: hashable
    settings that ``fn`` also depends on."""
    leaves = jax.tree.leaves(sources)
    if any(isinstance(a, jax.core.Tracer) for a in leaves):
        return fn(*sources)
    key = (tag, tuple(id(a) for a in leaves), statics)
    hit = _CACHE.get(key)
    if hit is not None and len(hit[0]) == len(leaves) and all(a is b for a, b in zip(hit[0], leaves)):
        _CACHE.move_to_end(key)
        return hit[1]
    value = fn(*sources)
    if is_traced(value):  # computed inside an outer trace (jit of a closure over the method): not kept
        return value
    _CACHE[key] = (leaves, value)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return value


def widest_float(*arrays):
    """The widest float dtype among ``arrays`` (NumPy or JAX; integer arrays and ``None`` do not count),
    as JAX canonicalises it (float32 with x64 off, without JAX's truncation warning)."""
    dtypes = [np.dtype(a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype) for a in arrays if a is not None]
    floats = [d for d in dtypes if np.issubdtype(d, np.floating)]
    dtype = np.result_type(*floats) if floats else np.dtype(np.float64)
    return jax.dtypes.canonicalize_dtype(dtype)
