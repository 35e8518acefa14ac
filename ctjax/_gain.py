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

import time

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["amplify", "gain_field", "learn_shrink"]


def gain_field(rest: Float[Array, "V 3"], rough_train: Float[Array, "M V 3"], fine_train: Float[Array, "M V 3"],
               shrink) -> Float[Array, " V"]:
    """The per-vertex gain ``(V,)`` of the rough training displacements toward the fine ones, shrunk
    toward 1 by ``shrink`` (``k > 0``; see the module text). No pair moves at all: ``g = 1``."""
    r = rough_train - rest
    f = fine_train - rest
    num = jnp.einsum("mvc,mvc->v", r, f)
    den = jnp.einsum("mvc,mvc->v", r, r)
    s2 = jnp.mean(den)
    s2 = jnp.where(s2 > 0, s2, 1.0)  # nothing moves: num = den = 0 and g = k s² / k s² = 1
    prior = jnp.asarray(shrink, den.dtype) * s2
    return (num + prior) / (den + prior)


def amplify(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"], gain: Float[Array, " V"]) -> Float[Array, "*K V 3"]:
    """``rest + gain ⊙ (shapes − rest)``: each vertex's displacement scaled by its gain."""
    return rest + gain[:, None] * (shapes - rest)


def _held_out_loss(log_shrink, rest, folds, worse_weight):
    """The held-out loss of :func:`learn_shrink`: :func:`ctjax._learn.task_loss` over every held-out
    input, from per-input sufficient statistics (the amplified input's squared error is a quadratic
    in the gain: ``Σ_v g² ‖dx‖² − 2 g ⟨dx, dy⟩ + ‖dy‖²``), so a step costs two matrix-vector products
    per fold instead of a pass over every input's vertices."""
    from ._learn import task_loss

    ratios = []
    for rough_keep, fine_keep, a, b, c, dt in folds:
        g = gain_field(rest, rough_keep, fine_keep, jnp.exp(log_shrink))
        msq = jnp.maximum(a @ (g * g) - 2.0 * (b @ g) + c, 0.0) / g.shape[0]
        safe = jnp.where(msq > 0, msq, 1.0)  # a perfect prediction: ratio 0 with a finite gradient
        ratios.append(jnp.where(msq > 0, jnp.sqrt(safe), 0.0) / dt)
    return task_loss(jnp.concatenate(ratios), worse_weight)


_held_out_value_and_grad = jax.jit(jax.value_and_grad(_held_out_loss))


def learn_shrink(rest, rough_train, fine_train, *, steps: int = 60, lr: float = 0.1, init: float = 1.0,
                 worse_weight: float = 30.0, seeds=tuple(range(40)), mixes_per_fold: int = 1, local_per_fold: int = 6,
                 verbose: bool = False, return_history: bool = False):
    """Learn the gain's ``shrink`` from the training pairs only (never from test shapes).

    The loss is the mean over the held-out tasks of :func:`ctjax._learn.held_out_data` (for every
    seed in ``seeds``: each training pair left out in turn, at random strengths, mixed with the
    others and cut into local pieces; ``covered=False``: only inputs that move the held-out pair,
    since the kept pairs' own motion is in-sample for a per-vertex fit) of
    :func:`ctjax._learn.task_loss`: the RMSE of the amplified input over the input's own (DT's)
    RMSE, plus ``worse_weight`` times the hinge on doing worse than DT. The held-out pair's gains
    come from the *other* pairs only, which is the situation of a test expression the training set
    does not cover. The tasks of one seed are few (a handful per pair) and their best ``k`` varies
    from seed to seed by a factor of ten or more (measured on ``ict_style_v1``: 0.03 to 3), hence 40
    seeds by default (three disjoint sets of 40 gave 2.2, 2.1 and 1.1, where the loss is flat).
    Adam on ``log k`` (one scalar; each step is a closed form per fold on per-input statistics, no
    vertex solve), best iterate kept. Needs two pairs or more.

    Returns ``k`` (a float), and with ``return_history`` the ``(loss, k)`` of every step.
    """
    from ._errors import InputError
    from ._learn import adam_step, held_out_data

    rest = np.asarray(rest, np.float64)
    rough_train = np.asarray(rough_train, np.float64)
    fine_train = np.asarray(fine_train, np.float64)
    if rough_train.shape[0] < 2:
        raise InputError("learn_shrink: needs at least two training pairs (each is held out in turn)")
    per_seed = [held_out_data(rest, rough_train, fine_train, mixes_per_fold=mixes_per_fold, local_per_fold=local_per_fold,
                              seed=seed, covered=False) for seed in seeds]
    folds = []
    for h, (keep, _, _) in enumerate(per_seed[0]):  # fold h: pair h held out, every seed's inputs together
        dx = np.concatenate([f[h][1] for f in per_seed]) - rest  # (N, V, 3)
        dy = np.concatenate([f[h][2] for f in per_seed]) - rest
        dt = np.sqrt(np.mean(np.sum((dx - dy) ** 2, -1), -1))
        informative = dt > 1e-12 * max(float(np.abs(dx).max()), 1e-300)  # fine = rough: no ratio to DT
        if not informative.any():
            continue
        dx, dy, dt = dx[informative], dy[informative], dt[informative]
        folds.append(tuple(jnp.asarray(v) for v in (rough_train[keep], fine_train[keep], np.sum(dx * dx, -1),
                                                     np.sum(dx * dy, -1), np.sum(dy * dy, (-2, -1)), dt)))
    if not folds:
        raise InputError("learn_shrink: every fine training shape equals its rough shape: no style to learn")
    folds = tuple(folds)
    rest_j = jnp.asarray(rest)
    weight = jnp.asarray(worse_weight, rest_j.dtype)
    p = jnp.asarray(np.log(init), rest_j.dtype)
    mu = nu = jnp.zeros_like(p)
    best, best_loss, history = float(init), np.inf, []
    for t in range(steps + 1):
        t0 = time.perf_counter()
        v, grad = _held_out_value_and_grad(p, rest_j, folds, weight)
        total = float(v)
        k = float(np.exp(p))
        history.append((total, k))
        if verbose:
            print(f"step {t:3d}  loss {total:.4f}  shrink {k:.4g}  ({time.perf_counter() - t0:.3f} s)", flush=True)
        if total < best_loss:
            best, best_loss = k, total
        if t == steps:
            break
        step, mu, nu = adam_step(grad, mu, nu, t, lr)
        p = p - step
    return (best, history) if return_history else best
