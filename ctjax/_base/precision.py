"""Process-wide set-up that must happen before JAX starts: float64 and one XLA scheduler flag.

ctjax computes in float64 by default because the vertex solve and the 1e-6-relative anchor rule are
sensitive to float32 rounding (see METHOD.md §6). Importing ctjax therefore turns on JAX's
``jax_enable_x64`` for the whole process (JAX's default dtype stays float32 for arrays you create
with ``jnp.array(python_float)`` only when x64 is off; with it on, Python floats become float64).
Set ``CTJAX_ENABLE_X64=0`` before importing ctjax to leave JAX's setting alone; ctjax then computes
in float32 and says so in ``ctjax.default_dtype()``.

Two XLA:CPU flags, against hangs seen with jaxlib 0.10 on a 2-core CPU:

- ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: a probe once saw a jitted pipeline of
  vmapped 3x3 kernels hang, and this made it go away.
- ``--xla_cpu_multi_thread_eigen=false``: a deadlock, caught with ``gdb``: jaxlib's batched LAPACK
  kernels (the ``eigh`` of the stretch logs, the ``inv`` of CG's coarse matrices, the LU of the
  coefficient solves) split a large batch into tasks on XLA's intra-op thread pool and *block* a pool
  thread until they finish (``ParallelBatchMap``). When two such kernels run at once on a 2-thread
  pool, both threads wait for tasks that no thread is left to run. Seen: ``jax.grad`` of the pure
  pipeline with the CG solver hung in 4 of 5 runs (all threads idle in ``futex`` waits, the two pool
  threads inside ``LuDecomposition`` / ``EigenvalueDecompositionSymmetric``); with this flag, 0 of 5
  (same script, same machine).
  The flag does not stop that mechanism everywhere: with 2 simulated CPU devices it hung every run
  (each device's program in a batched ``getrf``), so the transfer's programs no longer contain a
  batched LAPACK call at all (``ctjax/_dense.py``; ``docs/scale.md``), nor does the mapping fit
  (its 3x3 ``eigh`` is a Jacobi solver in XLA operations since session 4). The flag stays: the EBFR
  solve (``jax.scipy.linalg.cho_solve`` under ``vmap``) and users' own code still call batched LAPACK.

When JAX has not been imported yet and the installed jaxlib is a version known to understand these
flags, ctjax adds them to ``XLA_FLAGS`` (unless the user already set them; ``CTJAX_XLA_FLAGS=0``
adds none). An unknown flag aborts XLA, hence the version gate.
"""

from __future__ import annotations

import os
import sys
from importlib import metadata

_FLAGS = (("--xla_cpu_enable_concurrency_optimized_scheduler", "false"), ("--xla_cpu_multi_thread_eigen", "false"))


def _jaxlib_version() -> tuple[int, ...] | None:
    try:
        text = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return None
    parts = []
    for p in text.split(".")[:3]:
        digits = "".join(ch for ch in p if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def _set_xla_flags() -> None:
    if "jax" in sys.modules or os.environ.get("CTJAX_XLA_FLAGS", "1") == "0":
        return
    version = _jaxlib_version()
    # The flag exists in XLA's CPU backend from jaxlib 0.4.32 through (at least) 0.10.x.
    if version is None or not ((0, 4, 32) <= version < (0, 11, 0)):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for name, value in _FLAGS:
        if name not in flags:
            flags = (flags + f" {name}={value}").strip()
    os.environ["XLA_FLAGS"] = flags


_set_xla_flags()

import jax  # noqa: E402

X64 = os.environ.get("CTJAX_ENABLE_X64", "1") != "0"
if X64:
    jax.config.update("jax_enable_x64", True)


def default_dtype():
    """The float dtype ctjax computes in: float64 unless ``CTJAX_ENABLE_X64=0``."""
    import numpy as np

    return np.float64 if jax.config.jax_enable_x64 else np.float32
