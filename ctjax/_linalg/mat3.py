"""One 3×3 matrix: inverse and determinant (kernels for one matrix; vmap them)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def inv3(a: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Inverse of one 3×3 matrix by the adjugate (exact, cheap, differentiable). Caller checks det ≠ 0."""
    c0 = jnp.cross(a[:, 1], a[:, 2])
    c1 = jnp.cross(a[:, 2], a[:, 0])
    c2 = jnp.cross(a[:, 0], a[:, 1])
    det = a[:, 0] @ c0
    return jnp.stack([c0, c1, c2], axis=0) / det


def det3(a: Float[Array, "3 3"]) -> Float[Array, ""]:
    return a[:, 0] @ jnp.cross(a[:, 1], a[:, 2])
