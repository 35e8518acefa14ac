"""The character's amplitude: a per-vertex gain on the rough input's own motion, learned from the pairs.

A character's "own way of moving" has two parts. Some expressions move differently (a pull of a
neighbouring muscle, a different shape of the same motion): that is what the paper's mappings
``fine ∘ rough⁻¹`` carry, and they only know the expressions of the training pairs. And some parts
of the face move *more* (or less) than the human's for every expression: a gain on the rough
displacement, which the training pairs measure wherever they move, whatever the test expression.
The paper's per-region blend cannot express the second part for an expression the pairs do not
cover (a mapping amplifies its own pair's deformation, not the input's), so this module estimates it
separately and Character Transfer then works on the amplified shapes (``CharacterTransfer.fit(...,
gain=...)``: the mappings become ``fine ∘ amplified-rough⁻¹`` and carry only what the gain misses).

Per vertex ``v``, with rough and fine training displacements ``r_m(v)``, ``f_m(v)`` (from ``rest``),
the gain is the ridge regression of the fine displacement on the rough one, shrunk toward 1 (= DT)::

    g(v) = (Σ_m ⟨r_m(v), f_m(v)⟩ + k s²) / (Σ_m ‖r_m(v)‖² + k s²),      s² = mean_v Σ_m ‖r_m(v)‖²

and an input ``x`` becomes ``rest + g ⊙ (x − rest)``. ``k`` (``shrink``, no unit thanks to ``s²``)
says how much training motion a vertex needs before its gain departs from 1: where no pair moves,
``g = 1`` exactly; ``fine = rough`` gives ``g = 1`` everywhere; ``k → ∞`` is plain DT. A blendshape
rig is linear in its weights, so a gain on displacements is exact for mixes of expressions that
share it. :func:`learn_shrink` picks ``k`` from the training pairs only: by gradient, on held-out
tasks like the coefficient estimator's (each pair left out in turn, so that its motion must be
predicted from the gains of the others; only the inputs that move the held-out pair), with the same
hinge on doing worse than DT.

Every function is pure, jit-able and differentiable in all float arguments (the gain is a ratio of
sums with a positive denominator whenever ``k > 0``; no square root; the one guard, for training
pairs that do not move at all, keeps ``g = 1`` there with finite gradients).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def gain_field(rest: Float[Array, "V 3"], rough_train: Float[Array, "M V 3"], fine_train: Float[Array, "M V 3"],
               shrink) -> Float[Array, " V"]:
    """The per-vertex gain ``(V,)`` of the rough training displacements toward the fine ones, shrunk
    toward 1 by ``shrink`` (``k > 0``; see the module text). No pair moves at all: ``g = 1``."""
    r = rough_train - rest[None]
    f = fine_train - rest[None]
    num = jnp.einsum("mvc,mvc->v", r, f)
    den = jnp.einsum("mvc,mvc->v", r, r)
    s2 = jnp.mean(den)
    s2 = jnp.where(s2 > 0, s2, 1.0)  # nothing moves: num = den = 0 and g = k s² / k s² = 1
    prior = jnp.asarray(shrink, den.dtype) * s2
    return (num + prior) / (den + prior)


def amplify(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"],
            gain: Float[Array, " V"]) -> Float[Array, "*K V 3"]:
    """``rest + gain ⊙ (shapes − rest)``: each vertex's displacement scaled by its gain."""
    rest = jnp.broadcast_to(rest, shapes.shape)
    return rest + jnp.broadcast_to(gain[:, None], shapes.shape) * (shapes - rest)
