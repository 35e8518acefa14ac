"""3×3 matrices in structure-of-arrays form: a nested tuple ``m[i][j]`` of equally shaped component
arrays ``(..., T)``, one per matrix entry.

The per-triangle kernels (one ``(3, 3)`` matrix, vmapped) are the reference. For a whole mesh the
batched path keeps each entry as its own contiguous array instead: XLA's CPU backend vectorises
element-wise work on such arrays, while ``(..., T, 3, 3)`` arrays with trailing axes of size 3 cost
it scalar loops, slow batched ``dot``s of 3×3 blocks, and (for ``stack``) a recomputation of the
whole fused producer per entry (timings in docs/notes.md). Tests check the two paths agree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

Mat3 = tuple  # tuple[tuple[Array, Array, Array], ...]: rows of entries, all of one shape


def split(a: Float[Array, "*B 3 3"]) -> Mat3:
    """``(..., 3, 3)`` → ``m[i][j]`` of shape ``(...)``."""
    return tuple(tuple(a[..., i, j] for j in range(3)) for i in range(3))


def join(m: Mat3) -> Float[Array, "*B 3 3"]:
    """``m[i][j]`` → ``(..., 3, 3)``."""
    return jnp.stack([jnp.stack(row, -1) for row in m], -2)


def matmul(a: Mat3, b: Mat3) -> Mat3:
    """``a @ b`` entry by entry (the entries broadcast against each other, by design: a ``(T,)``
    entry meets a ``(K, T)`` one)."""
    with jax.numpy_rank_promotion("allow"):
        return tuple(tuple(a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3))
                     for i in range(3))

