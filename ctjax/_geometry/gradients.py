"""Deformation gradients (Sumner & Popović 2004): docs/method.md §1.

Kernels are written for one triangle and vmapped over triangles (and, by callers, over shapes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._linalg import soa
from .._linalg.mat3 import inv3


def triangle_frame(v: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Edge matrix ``E = [v2 - v1, v3 - v1, v4 - v1]`` (edges as columns) of one triangle.

    ``v``: shape ``(3, 3)``, rows are the vertices ``v1, v2, v3``. The fourth vertex is
    ``v4 = v1 + n / sqrt(|n|)`` with ``n = (v2 - v1) × (v3 - v1)``, written as ``n · (n·n)^(-1/4)``
    with a safe branch: for a zero-area triangle the third column is 0 (no NaN, finite gradients).
    Rest meshes are checked for zero-area triangles before this is called.
    """
    e1 = v[1] - v[0]
    e2 = v[2] - v[0]
    n = jnp.cross(e1, e2)
    return jnp.stack([e1, e2, n * _normal_scale(n @ n)], axis=1)


def _normal_scale(nn: Float[Array, "*B"]) -> Float[Array, "*B"]:
    """``nn^(-1/4)`` (so that ``n · scale = n / sqrt(|n|)``), 0 where ``nn`` is 0: finite values and
    gradients for zero-area triangles. Written 1/sqrt(sqrt(nn)), not nn ** -0.25: the derivative of the
    power is formed as nn ** -1.25, which overflows to inf for nn below ~1e-247 (float64) / ~1e-31
    (float32) although the product is finite."""
    ok = nn > jnp.finfo(nn.dtype).tiny
    return jnp.where(ok, 1.0 / jnp.sqrt(jnp.sqrt(jnp.where(ok, nn, 1.0))), 0.0)


def frames(verts: Float[Array, "*K V 3"], tris: Int[Array, "T 3"]) -> Float[Array, "*K T 3 3"]:
    """Edge matrices of every triangle, for one mesh or a batch of meshes."""
    if verts.ndim == 3:
        return jax.vmap(frames, in_axes=(0, None))(verts, tris)
    return jax.vmap(triangle_frame)(verts[tris])


def rest_inverse(rest: Float[Array, "V 3"], tris: Int[Array, "T 3"]) -> Float[Array, "T 3 3"]:
    """``E_rest⁻¹`` per triangle (the rest mesh has been checked for zero-area triangles)."""
    return jax.vmap(inv3)(frames(rest, tris))


def deformation_gradients(rest_inv: Float[Array, "T 3 3"], verts: Float[Array, "*K V 3"],
                          tris: Int[Array, "T 3"]) -> Float[Array, "*K T 3 3"]:
    """``T = E_def · E_rest⁻¹`` per triangle: the gradient taking the rest triangle to ``verts``'."""
    return frames(verts, tris) @ rest_inv


def deformation_gradient_components(rest_inv: soa.Mat3, verts: Float[Array, "*K V 3"],
                                    tris: Int[Array, "T 3"]) -> soa.Mat3:
    """:func:`deformation_gradients` as component arrays ``T[i][j]``, each ``(*K, T)`` (the batched
    path; see ``ctjax._linalg.soa``; ``rest_inv`` split likewise). Same formula as :func:`triangle_frame`,
    entry by entry."""
    xs = [verts[..., c] for c in range(3)]  # (*K, V) each
    p = [[x[..., tris[:, k]] for x in xs] for k in range(3)]  # p[corner][coordinate]: (*K, T)
    e1 = [p[1][c] - p[0][c] for c in range(3)]
    e2 = [p[2][c] - p[0][c] for c in range(3)]
    n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
    scale = _normal_scale(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    frame = tuple((e1[c], e2[c], n[c] * scale) for c in range(3))  # rows = coordinates, columns = edges
    return soa.matmul(frame, rest_inv)
