"""Held-out training tasks built from a character's own training pairs, and their loss: the
training signal of every learned choice in ctjax (the default method's settings, the amplitude's
shrink, the learned coefficient estimator). Never a test shape."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["held_out_data", "task_loss"]


def held_out_data(rest, rough_train, fine_train, *, mixes_per_fold: int = 1, local_per_fold: int = 2, seed: int = 0,
                  low: float = 0.05, covered: bool = True):
    """The training signal of :func:`fit_estimator` and :func:`ctjax._stages.amplitude.learn_shrink`, built from
    the training pairs only: NumPy ``rest`` ``(V, 3)``, ``rough_train``/``fine_train`` ``(M, V, 3)``.

    Fold ``h`` holds training pair ``h`` out: its model uses the other pairs ``keep``, which do not
    cover expression ``h``, exactly the situation of a test shape the training set does not cover.
    Its inputs (rough) and targets (fine), ``(K, V, 3)`` each:

    - pair ``h`` itself at a random strength ``a``: ``X0 + a (R_h − X0)`` → ``X0 + a (F_h − X0)``;
    - ``mixes_per_fold`` mixes of pair ``h`` with the covered pairs;
    - ``local_per_fold`` *local pieces*: a pair's displacement times a smooth bump around one of
      its moving vertices (radius 15–40 % of the face), alternately of pair ``h`` (not covered) and
      of a covered pair (explained, but only locally, like one side of a two-sided training smile);
    - one mix of the covered pairs only (in the span: least squares is right there, and the
      estimator must not lose that).

    Strengths and mix weights are log-uniform in ``[low, 1]``: test shapes range from subtle to large.
    The fine counterpart of a mix of training shapes is the same mix of their fine shapes: a
    blendshape rig is linear in its weights (an artist's mix is a weighted sum by definition), and
    the rough side is (nearly) linear too, DT being a linear solve. A local piece is how artists
    split shapes (left/right halves with a smooth falloff), and its fine counterpart is the same
    piece of the fine shape. So the targets are targets of the rig, not outputs of the method (which
    would only teach the estimator its own errors).

    ``covered=False`` leaves out the inputs made of covered pairs only (the in-span mix and the
    covered local pieces; the random draws are the same, so the other inputs are too): those are
    in-sample for an estimate fitted per vertex to the kept pairs, like the gain of ``ctjax._stages.amplitude``,
    and would only reward fitting them more tightly.

    Returns a list of ``(keep, inputs, targets)``, one per training pair (``keep``: the indices of
    the pairs the fold's model uses).
    """
    rng = np.random.default_rng(seed)
    rest = np.asarray(rest)
    rough = np.asarray(rough_train) - rest
    fine = np.asarray(fine_train) - rest
    n = rough.shape[0]
    size = float(np.linalg.norm(rest.max(0) - rest.min(0)))

    def strength(shape=None):
        return np.exp(rng.uniform(np.log(low), 0.0, size=shape))

    def piece(j):
        move = np.linalg.norm(rough[j], axis=-1)
        centre = rest[rng.choice(len(rest), p=move / move.sum())]
        t = np.linalg.norm(rest - centre, axis=-1) / (rng.uniform(0.15, 0.4) * size)
        bump = (1.0 - np.minimum(t * t, 1.0)) ** 3
        a = strength()
        return a * bump[:, None] * rough[j], a * bump[:, None] * fine[j]

    folds = []
    for h in range(n):
        keep = np.array([j for j in range(n) if j != h])
        w = np.zeros((mixes_per_fold + 2, n))
        w[0, h] = strength()
        w[1:-1] = strength((mixes_per_fold, n))
        w[-1, keep] = strength(len(keep))
        xs = list(np.einsum("km,mvc->kvc", w, rough))
        ys = list(np.einsum("km,mvc->kvc", w, fine))
        for i in range(local_per_fold):
            dx, dy = piece(h if i % 2 == 0 else int(rng.choice(keep)))
            xs.append(dx)
            ys.append(dy)
        x, y = rest + np.stack(xs), rest + np.stack(ys)
        if not covered:  # pair h alone, its mixes with the others, and its own local pieces
            take = list(range(mixes_per_fold + 1)) + [mixes_per_fold + 2 + i for i in range(0, local_per_fold, 2)]
            x, y = x[take], y[take]
        folds.append((keep, x, y))
    return folds


def task_loss(ratio: Float[Array, " K"], worse_weight: float) -> Float[Array, ""]:
    """The training loss of :func:`fit_estimator` for one task: ``mean(r + worse_weight · max(r − 1, 0))``
    over its inputs' RMSE ratios to DT ``r``: the mean ratio, plus a hinge on doing worse than DT."""
    return jnp.mean(ratio + worse_weight * jax.nn.relu(ratio - 1.0))
