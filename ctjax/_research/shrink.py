"""Learning the amplitude's shrink ``k`` from the training pairs only, on held-out tasks
(:mod:`ctjax._stages.amplitude` has the gain itself)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .._base.errors import InputError
from .._methods.heldout import held_out_data, task_loss
from .._stages.amplitude import gain_field
from .learn import adam_step


def _held_out_loss(log_shrink, rest, folds, worse_weight):
    """The held-out loss of :func:`learn_shrink`: :func:`ctjax._methods.heldout.task_loss` over every held-out
    input, from per-input sufficient statistics (the amplified input's squared error is a quadratic
    in the gain: ``Σ_v g² ‖dx‖² − 2 g ⟨dx, dy⟩ + ‖dy‖²``), so a step costs two matrix-vector products
    per fold instead of a pass over every input's vertices."""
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

    The loss is the mean over the held-out tasks of :func:`ctjax._methods.heldout.held_out_data` (for every
    seed in ``seeds``: each training pair left out in turn, at random strengths, mixed with the
    others and cut into local pieces; ``covered=False``: only inputs that move the held-out pair,
    since the kept pairs' own motion is in-sample for a per-vertex fit) of
    :func:`ctjax._methods.heldout.task_loss`: the RMSE of the amplified input over the input's own (DT's)
    RMSE, plus ``worse_weight`` times the hinge on doing worse than DT. The held-out pair's gains
    come from the *other* pairs only, which is the situation of a test expression the training set
    does not cover. The tasks of one seed are few (a handful per pair) and their best ``k`` varies
    from seed to seed by a factor of ten or more on ``ict_style_v1`` (docs/notes.md), hence 40
    seeds by default.
    Adam on ``log k`` (one scalar; each step is a closed form per fold on per-input statistics, no
    vertex solve), best iterate kept. Needs two pairs or more.

    Returns ``k`` (a float), and with ``return_history`` the ``(loss, k)`` of every step.
    """
    rest = np.asarray(rest, np.float64)
    rough_train = np.asarray(rough_train, np.float64)
    fine_train = np.asarray(fine_train, np.float64)
    if rough_train.shape[0] < 2:
        raise InputError("learn_shrink: needs at least two training pairs (each is held out in turn)")
    per_seed = [held_out_data(rest, rough_train, fine_train, mixes_per_fold=mixes_per_fold,
                              local_per_fold=local_per_fold,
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
