"""The precision ctjax computes in, scoped: nothing here changes the process.

Importing ctjax leaves JAX's configuration and ``XLA_FLAGS`` as they are. The functions that take
NumPy arrays (``CharacterTransfer.fit``, ``model.transfer`` on NumPy, ``deformation_transfer``,
``correspond``, ``ExampleBasedRigging.fit``, the CLI, the demo) are wrapped in :func:`numpy_boundary`:
each call runs under ``jax.enable_x64(True)`` (JAX's scoped switch, thread-local) and computes in
float64, then returns to the caller's setting. Inside ``with ctjax.precision("float32"):`` they
compute in float32 instead and leave JAX's setting alone.

The pure JAX functions (``character_transfer``, ``ebfr_blendshapes``, ``model.transfer`` on JAX
arrays, the kernels) follow the dtype of the arrays they are given, like equinox or optimistix. To
give them float64 arrays, turn x64 on yourself (``jax.config.update("jax_enable_x64", True)`` or
``with jax.enable_x64(True):``). A vertex solve traced in float32 warns with a
:class:`Float32SolveWarning` unless the float32 was asked for with :func:`precision`.

Float32 is not recommended for the vertex solve: on the ICT face (6.7K vertices) a float32 transfer
lands about 0.02 cm from the float64 result with the direct solver and 0.3 cm with CG (whose
convergence check can then only ask for a relative residual of ~1e-4), against 1e-6 cm between the
two solvers in float64. The 1e-6-relative static-anchor rule (METHOD.md §6) also sits near float32's
rounding.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import warnings

_PRECISION: contextvars.ContextVar[str | None] = contextvars.ContextVar("ctjax_precision", default=None)
_NAMES = ("float32", "float64")


class Float32SolveWarning(UserWarning):
    """A vertex solve (or a method's transfer) was traced in a dtype narrower than float64 without
    ``ctjax.precision("float32")``."""


@contextlib.contextmanager
def precision(dtype):
    """``with ctjax.precision("float32"):`` (or ``"float64"``, the default): the dtype the NumPy-boundary
    functions compute in inside the block (a context variable: per thread and per asyncio task).
    Also usable as a decorator. Float32 there also silences :class:`Float32SolveWarning`."""
    import numpy as np  # here, not at import: the CLI's --help imports this module and no NumPy

    name = np.dtype(dtype).name
    if name not in _NAMES:
        from .errors import InputError

        raise InputError(f"precision: expected 'float32' or 'float64', got {dtype!r}")
    token = _PRECISION.set(name)
    try:
        yield
    finally:
        _PRECISION.reset(token)


def default_dtype():
    """The float dtype the NumPy-boundary functions compute in: ``np.float64`` unless inside
    ``ctjax.precision("float32")``."""
    import numpy as np

    return np.float32 if _PRECISION.get() == "float32" else np.float64


def numpy_boundary(fn):
    """Decorator for a function that takes NumPy arrays: run it under ``jax.enable_x64(True)`` (scoped:
    the caller's setting is back when it returns), or as it is inside ``ctjax.precision("float32")``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if _PRECISION.get() == "float32":
            return fn(*args, **kwargs)
        import jax

        with jax.enable_x64(True):
            return fn(*args, **kwargs)

    return wrapper


def warn_if_narrow(dtype, what: str, *, solve: bool = True) -> None:
    """At trace time: warn that ``what`` (a vertex solve; ``solve=False``: a computation without one)
    runs in ``dtype`` when that is narrower than float64 and float32 was not asked for with :func:`precision`."""
    import numpy as np

    dtype = np.dtype(dtype)
    if dtype.itemsize >= 8 or _PRECISION.get() == "float32":
        return
    expect = ("expect results about 1e-3 to 1e-2 of the mesh size off the float64 answer (0.02 cm direct, "
              "0.3 cm CG on a 15 cm face)" if solve else "expect results about 1e-7 of the mesh size off "
              "the float64 answer (float32 rounding, no solve)")
    warnings.warn(
        f"{what} in {dtype.name}: {expect}. For float64, pass float64 arrays with x64 "
        "on (jax.config.update('jax_enable_x64', True) or `with jax.enable_x64(True):`); to accept "
        "float32, run inside ctjax.precision('float32')", Float32SolveWarning, stacklevel=3)
