"""Individual-expression mappings ``G = T_fine · T_rough⁻¹`` (docs/method.md §2) and their polar parts."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._base.errors import InputError
from .._geometry.gradients import frames
from .._linalg.mat3 import det3, inv3
from .._linalg.rotation import polar, quat_from_matrix, quat_log, spd_log


class MappingBasis(eqx.Module):
    """The M mappings of every triangle, decomposed once so that blending is cheap.

    - ``g``: ``(M, T, 3, 3)`` the mappings themselves (for the linear baseline);
    - ``rot_log``: ``(M, T, 3)`` half-angle axis vectors of their rotations (``quat_log``);
    - ``stretch_log``: ``(M, T, 3, 3)`` matrix logs of their SPD stretches.
    """

    g: Float[Array, "M T 3 3"]
    rot_log: Float[Array, "M T 3"]
    stretch_log: Float[Array, "M T 3 3"]


def mapping_one(e_rough: Float[Array, "3 3"], e_fine: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """``G = T_F T_R⁻¹ = (E_F E0⁻¹)(E_R E0⁻¹)⁻¹ = E_F E_R⁻¹`` for one triangle (the rest frame cancels)."""
    return e_fine @ inv3(e_rough)


def decompose_one(g: Float[Array, "3 3"]) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    r, s = polar(g)
    return quat_log(quat_from_matrix(r)), spd_log(s)


def mappings(rough: Float[Array, "M V 3"], fine: Float[Array, "M V 3"],
             tris: Int[Array, "T 3"]) -> Float[Array, "M T 3 3"]:
    return jax.vmap(jax.vmap(mapping_one))(frames(rough, tris), frames(fine, tris))


def decompose(g: Float[Array, "M T 3 3"]) -> MappingBasis:
    rot_log, stretch_log = jax.vmap(jax.vmap(decompose_one))(g)
    return MappingBasis(g=g, rot_log=rot_log, stretch_log=stretch_log)


@jax.jit
def _frame_dets(rough, fine, tris):
    det = jax.vmap(jax.vmap(det3))
    return det(frames(rough, tris)), det(frames(fine, tris))


def check_mappings(rest: np.ndarray, rough: np.ndarray, fine: np.ndarray, tris: np.ndarray, names=None) -> None:
    """Refuse training pairs whose mapping is undefined or not orientation-preserving, naming the
    example and the triangle.

    ``det G = det E_F / det E_R``. With Sumner's fourth vertex ``det E = |n|^(3/2) ≥ 0`` for every
    triangle, so a mapping can only fail to have ``det G > 0`` through a collapsed (zero-area)
    rough or fine triangle, which is what this catches. A triangle turned over between the rough and
    the fine shape (normals more than 90° apart) is *not* a reflection: its mapping is a proper
    rotation by up to π, which the blending handles (the ICT scenario's training pairs contain such
    triangles, at the eyelids)."""
    d_r, d_f = (np.asarray(a) for a in _frame_dets(jnp.asarray(rough), jnp.asarray(fine), jnp.asarray(tris)))
    e0 = frames(jnp.asarray(rest), jnp.asarray(tris))
    d0 = np.abs(np.asarray(jax.vmap(det3)(e0)))
    tol = 1e-12 * d0[None]  # relative to each rest triangle's own scale

    def label(m):
        return f"training example {m}" + (f" ({names[m]})" if names is not None else "")

    for what, d in (("rough", d_r), ("fine", d_f)):
        bad = ~(d > tol)
        if bad.any():
            m, i = (int(v) for v in np.argwhere(bad)[0])
            raise InputError(f"{what}_train: {label(m)}, triangle {i} has zero area, so its mapping "
                             f"{'is undefined' if what == 'rough' else 'has det G = 0 (not invertible)'} "
                             f"({int(bad.sum())} such triangles in all)")
