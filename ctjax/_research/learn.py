"""Learning region coefficients: losses, the per-test upper bound, and a learned estimator.

The paper's estimator (METHOD.md §4) fits each region's input displacement with the rough training
displacements. That is exact for inputs the training pairs span, but for an expression they do not
cover it returns whatever projection least squares finds, which can be worse than doing nothing.
This module gives the tools to measure and close that gap, all differentiable through the whole
pipeline (:meth:`CharacterTransfer.transfer` on JAX arrays):

- **losses**: :func:`vertex_rmse` (per shape), :func:`mean_rmse`, :func:`region_rmse` (per region);
- **upper bound**: :func:`optimise_coefficients` finds per-input coefficients in the box against
  known targets by projected Adam (written here: no new dependency), i.e. the best that per-region
  blending can do;
- **learned estimator**: :func:`fit_estimator` learns the few hyper-parameters of a regularised,
  region-smoothed least squares (:class:`Estimator`) from the training pairs only, by gradient on
  held-out training examples (:func:`held_out_data`, :func:`held_out_tasks`), with a hinge on doing
  worse than DT (:func:`task_loss`; see :func:`fit_estimator` for the design and the training signal).
  On a model with a gain (``ctjax._stages.amplitude``) it works on the amplified shapes, and its held-out folds
  refit the gain without the held-out pair.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._methods.base import AbstractEstimator
from .._methods.heldout import held_out_data, task_loss
from .._methods.paper import as_region_method

__all__ = [
    "Estimator",
    "fit_estimator",
    "held_out_data",
    "held_out_tasks",
    "mean_rmse",
    "optimise_coefficients",
    "region_rmse",
    "task_loss",
    "vertex_rmse",
]


# ---------------------------------------------------------------- losses


def vertex_rmse(pred: Float[Array, "*K V 3"], truth: Float[Array, "*K V 3"]) -> Float[Array, "*K"]:
    """Per-shape RMSE: ``sqrt(mean_v ‖pred_v − truth_v‖²)`` (the benchmark's measure), shape ``(*K,)``.

    The square root is guarded so the gradient is finite (zero) at a perfect prediction."""
    msq = jnp.mean(jnp.sum((pred - truth) ** 2, axis=-1), axis=-1)
    safe = jnp.where(msq > 0, msq, 1.0)
    return jnp.where(msq > 0, jnp.sqrt(safe), 0.0)


def mean_rmse(pred: Float[Array, "K V 3"], truth: Float[Array, "K V 3"]) -> Float[Array, ""]:
    """Mean over shapes of the per-shape RMSE (the benchmark's table entry)."""
    return jnp.mean(vertex_rmse(pred, truth))


def region_rmse(membership: Float[Array, "R V"], pred: Float[Array, "*K V 3"],
                truth: Float[Array, "*K V 3"]) -> Float[Array, "*K R"]:
    """Per-region RMSE ``(*K, R)``: the RMS vertex error over each region's vertex set
    (``membership`` is ``model.membership``; regions overlap at their borders)."""
    sq = jnp.sum((pred - truth) ** 2, axis=-1)  # (*K, V)
    msq = jnp.einsum("...v,rv->...r", sq, membership) / jnp.sum(membership, axis=-1)[(None,) * (sq.ndim - 1)]
    safe = jnp.where(msq > 0, msq, 1.0)
    return jnp.where(msq > 0, jnp.sqrt(safe), 0.0)


# ---------------------------------------------------------------- the optimiser


def adam_step(grads, mu, nu, t: int, lr: float, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-12):
    """One Adam update on a pytree (written here: no new dependency): ``(step, mu, nu)`` for step
    number ``t`` (0-based), the caller subtracting ``step`` from its parameters (and projecting them if
    it must). The optimiser of :func:`optimise_coefficients`, :func:`fit_estimator` and
    :func:`ctjax._stages.amplitude.learn_shrink`."""
    mu = jax.tree.map(lambda m_, g_: b1 * m_ + (1 - b1) * g_, mu, grads)
    nu = jax.tree.map(lambda n_, g_: b2 * n_ + (1 - b2) * g_**2, nu, grads)
    step = jax.tree.map(lambda m_, n_: lr * (m_ / (1 - b1 ** (t + 1))) / (jnp.sqrt(n_ / (1 - b2 ** (t + 1))) + eps),
                        mu, nu)
    return step, mu, nu


# ---------------------------------------------------------------- the upper bound: per-input coefficients


@eqx.filter_jit
def _rmse_and_grad(method, inputs, targets, coefficients, anchors, solver):
    method = as_region_method(method)

    def total(c):
        out, _ = method.transfer(inputs, c, anchors=anchors, solver=solver)
        e = vertex_rmse(out, targets)
        return jnp.sum(e), e

    (_, e), g = jax.value_and_grad(total, has_aux=True)(coefficients)
    return e, g


@eqx.filter_jit
def least_squares_coefficients(model, inputs: Float[Array, "K V 3"]) -> Float[Array, "K R M"]:
    """The paper's estimator (per-region box least squares), ``(K, R, M)``, as the pipeline computes it
    (``model``: a ``ctjax.PaperMethod`` or a fitted ``ctjax.CharacterTransfer``: its ``region_method``)."""
    return as_region_method(model).coefficients(inputs)


def optimise_coefficients(model, rough_inputs, targets, *, steps: int = 30, lr: float = 0.05, init=None,
                          solver: str = "auto", anchors=None, return_history: bool = False):
    """Per-input coefficients ``(K, R, M)`` of the paper's method (``method="paper"``; on a default
    model, its ``region_method``: the paper's mappings on top of the displacement map) in the box that
    minimise each input's RMSE against its target, by projected Adam through the whole pipeline: the
    upper bound of per-region blending.

    Each input's RMSE depends only on its own coefficients, so the sum over inputs is minimised
    shape by shape. Adam (β = 0.9, 0.999), then a projection onto the box after every step; the
    best iterate of each input is returned (projected Adam does not decrease monotonically).

    Args:
        model: a fitted :class:`ctjax.CharacterTransfer` (its ``region_method``) or a ``ctjax.PaperMethod``.
        rough_inputs, targets: ``(K, V, 3)``.
        steps: Adam steps (each one forward and one backward pass of the pipeline).
        lr: step size in coefficient units (the box is ``[0, 1]`` by default).
        init: ``(K, R, M)`` start; default the paper's least-squares coefficients.
        solver: ``"auto"`` (direct on CPU, CG on accelerators), ``"direct"`` or ``"cg"``, as in
            :meth:`CharacterTransfer.transfer`.
        anchors: ``None`` (each input's static vertices) or a ``(V,)`` bool mask.
        return_history: also return the ``(steps + 1, K)`` RMSE of every iterate.
    Returns:
        ``coefficients`` ``(K, R, M)`` (JAX), and with ``return_history`` the history (NumPy).
    """
    method = as_region_method(model)
    lo, hi = method.bounds
    x = jnp.asarray(rough_inputs, method.rest.dtype)
    y = jnp.asarray(targets, method.rest.dtype)
    fixed = None if anchors is None else jnp.asarray(anchors, bool)
    c = method.coefficients(x) if init is None else jnp.asarray(init, method.rest.dtype)
    c = jnp.clip(c, lo, hi)
    mu, nu = jnp.zeros_like(c), jnp.zeros_like(c)
    best_c, best_e, history = c, None, []
    for t in range(steps + 1):
        e, g = _rmse_and_grad(method, x, y, c, fixed, solver)
        history.append(np.asarray(e))
        if best_e is None:
            best_e = e
        else:
            better = e < best_e
            best_e = jnp.where(better, e, best_e)
            best_c = jnp.where(better[:, None, None], c, best_c)
        if t == steps:
            break
        step, mu, nu = adam_step(g, mu, nu, t, lr)
        c = jnp.clip(c - step, lo, hi)
    return (best_c, np.stack(history)) if return_history else best_c


# ---------------------------------------------------------------- the learned estimator


def region_adjacency(membership: Float[Array, "R V"]) -> Float[Array, "R R"]:
    """Row-normalised region adjacency ``(R, R)``: regions are neighbours when they share border
    vertices, weighted by how many; zero diagonal (an isolated region is its own only neighbour)."""
    shared = membership @ membership.T
    shared = shared * (1.0 - jnp.eye(shared.shape[0], dtype=shared.dtype))
    total = jnp.sum(shared, axis=-1, keepdims=True)
    isolated = jnp.eye(shared.shape[0], dtype=shared.dtype) * (total <= 0).astype(shared.dtype)
    return shared / jnp.where(total > 0, total, 1.0) + isolated


class Estimator(AbstractEstimator):
    """A regularised, region-smoothed least squares for the region coefficients (learned by
    :func:`fit_estimator`; the defaults below reproduce the paper's estimator up to 1e-15).

    For input ``k`` and region ``r`` with ``n_r`` vertices::

        u_kr = argmin_{lo ≤ u ≤ hi} ‖d_kr − B_r u‖² + λ_r ‖u − p·1‖²,     λ_r = exp(log_ridge) · n_r · s²
        c_kr = (1 − ‖d_kr − B_r u_kr‖² / ‖d_kr‖²) ** γ                     γ = exp(log_confidence)
        w_k  = (1 − β) c_k u_k + β · A (c_k u_k)                            β = sigmoid(smooth_logit)

    ``s²`` is the mean squared vertex displacement of the rough training examples (so ``log_ridge``
    has no unit): a training example that barely moves in a region (``‖B_r[:, m]‖² ≪ λ_r``) no
    longer gets a large coefficient just because it is small, and an input that moves little gets
    coefficients near ``p`` (near DT when ``p = 0``). ``A`` is :func:`region_adjacency`: the
    coefficients are pulled toward their neighbours' (a convex combination, so the box holds), so
    they change less abruptly across region borders. ``c_kr`` is a confidence: the fraction of the
    region's input motion that the training examples explain; an input they explain badly (an
    expression the training set does not cover) keeps less of its least-squares coefficients, which
    were a projection and not a match. ``p = lo + (hi − lo) · sigmoid(prior_logit)``; ``c u`` stays
    in the box when ``lo ≤ 0``.
    Every parameter is a scalar, so one estimator applies to models with any number of pairs
    (needed to learn it on held-out pairs).
    """

    log_ridge: Float[Array, ""]
    prior_logit: Float[Array, ""]
    smooth_logit: Float[Array, ""]
    log_confidence: Float[Array, ""]

    @classmethod
    def least_squares(cls) -> "Estimator":
        """The paper's estimator (no ridge, no smoothing)."""
        return cls(log_ridge=jnp.asarray(-80.0), prior_logit=jnp.asarray(-40.0), smooth_logit=jnp.asarray(-80.0),
                   log_confidence=jnp.asarray(-80.0))

    @property
    def confidence_power(self) -> Float[Array, ""]:
        return jnp.exp(self.log_confidence)

    @property
    def ridge(self) -> Float[Array, ""]:
        return jnp.exp(self.log_ridge)

    @property
    def smoothing(self) -> Float[Array, ""]:
        return jax.nn.sigmoid(self.smooth_logit)

    def prior(self, bounds) -> Float[Array, ""]:
        lo, hi = bounds
        return lo + (hi - lo) * jax.nn.sigmoid(self.prior_logit)

    def coefficients(self, model, rough_inputs: Float[Array, "K V 3"]) -> Float[Array, "K R M"]:
        """Coefficients ``(K, R, M)`` for ``model`` (a ``ctjax.PaperMethod``, or a fitted
        :class:`ctjax.CharacterTransfer`: its ``region_method``) and rough inputs ``(K, V, 3)``; pass
        them to ``model.transfer(rough_inputs, coefficients=...)``. jit-able, differentiable in the
        estimator's parameters, the method's arrays and the inputs."""
        from .._stages.coefficients import box_lsq_one, normal_equations

        model = as_region_method(model)
        lo, hi = model.bounds
        rough_train = model.amplify(model.rough_train)  # a model with a gain works on amplified shapes
        rough_inputs = model.amplify(rough_inputs)
        h, g = normal_equations(model.membership, model.rest, rough_train, rough_inputs)
        n_r = jnp.sum(model.membership, axis=-1)
        s2 = jnp.mean(jnp.sum((rough_train - model.rest[None]) ** 2, axis=-1))
        lam = self.ridge * n_r * s2  # (R,)
        m = h.shape[-1]
        h_reg = h + lam[:, None, None] * jnp.eye(m, dtype=h.dtype)[None]
        g_reg = g + (lam * self.prior(model.bounds))[None, :, None]
        solve = jax.vmap(jax.vmap(lambda hh, gg: box_lsq_one(hh, gg, lo, hi)[0]), in_axes=(None, 0))
        u = solve(h_reg, g_reg)  # (K, R, M)
        # explained fraction of the region's input motion, 1 − ‖d − B u‖² / ‖d‖², in [0, 1]
        d = rough_inputs - model.rest[None]
        dd = jnp.einsum("rv,kvc,kvc->kr", model.membership, d, d)
        resid = dd - 2.0 * jnp.einsum("krm,krm->kr", g, u) + jnp.einsum("krm,rmn,krn->kr", u, h, u)
        tiny = jnp.finfo(dd.dtype).tiny
        explained = jnp.clip(1.0 - resid / jnp.maximum(dd, tiny), 1e-12, 1.0)
        u = u * (explained**self.confidence_power)[..., None]
        adj = region_adjacency(model.membership)
        beta = self.smoothing
        return (1.0 - beta) * u + beta * jnp.einsum("rs,ksm->krm", adj, u)


def held_out_tasks(model, *, mixes_per_fold: int = 1, local_per_fold: int = 2, seed: int = 0, low: float = 0.05):
    """:func:`held_out_data` of ``model``'s training pairs, each fold with its method (the
    ``ctjax.PaperMethod`` of ``model``, ``restricted`` to the kept pairs: same regions; with a gain or
    a displacement map, refitted to the kept pairs only). Returns a list of ``(sub_method, inputs, targets)``."""
    model = as_region_method(model)
    folds = held_out_data(np.asarray(model.rest), np.asarray(model.rough_train), np.asarray(model.fine_train),
                          mixes_per_fold=mixes_per_fold, local_per_fold=local_per_fold, seed=seed, low=low)
    return [(model.restricted(keep), jnp.asarray(x), jnp.asarray(y)) for keep, x, y in folds]


@eqx.filter_jit
def _task_loss_and_grad(estimator, model, inputs, targets, solver, worse_weight):
    model = as_region_method(model)

    def loss(est):
        c = est.coefficients(model, inputs)
        out, _ = model.transfer(inputs, c, solver=solver)
        ratio = vertex_rmse(out, targets) / vertex_rmse(inputs, targets)
        return task_loss(ratio, worse_weight), ratio

    return eqx.filter_value_and_grad(loss, has_aux=True)(estimator)


def fit_estimator(model, *, steps: int = 20, lr: float = 0.3, init: Estimator | None = None,
                  mixes_per_fold: int = 1, local_per_fold: int = 6, worse_weight: float = 30.0, seed: int = 0,
                  seeds=None, solver: str = "auto", verbose: bool = False, return_history: bool = False):
    """Learn an :class:`Estimator` of the paper's region coefficients (``method="paper"``, or a default
    model's ``region_method``) for ``model`` from its training pairs only (never from test shapes).

    The loss (:func:`task_loss`) is the mean, over the held-out tasks of :func:`held_out_tasks` (each
    training pair in turn left out, mixed with the others and cut into local pieces), of the
    pipeline's RMSE divided by the rough input's (DT's) RMSE: ratios, so that small expressions count
    as much as large ones; plus ``worse_weight`` times the hinge ``max(ratio − 1, 0)``, because doing
    worse than the DT the user already has is what makes an estimator unusable. (On ``ict_style_v1``,
    ``worse_weight=0`` gave 0.797 × DT with 27 of 72 tests more than 5 % worse than DT, 30 gave
    0.803 × DT with none; see ``notebooks/03_learned_coefficients.ipynb``.) Hand-written Adam on the
    estimator's four scalar parameters, gradients through the whole pipeline (vertex solve, blend, and
    the box least squares' implicit adjoint).

    ``seed``: the random draws of the held-out tasks; ``seeds``: several, their tasks pooled (each step
    costs as many times more). One seed's tasks are few, and on ``ict_style_v1`` the learned confidence
    power lands near 5-8 (no test more than 5 % worse than DT) or near 1-1.7 (6-9 such tests, in the eye
    area) depending on the seed; pooling five seeds landed at 6.5 (none) and 2.4 (one), see
    ``benchmarks/learned.py``.

    Returns the estimator (and with ``return_history`` a list of ``(loss, ridge, prior, smoothing,
    confidence power)`` per step). ``init``: the starting estimator (default: ridge 1e-3, prior 0.02,
    smoothing 0.1, confidence power 1).
    """
    model = as_region_method(model)
    tasks = [t for s in ((seed,) if seeds is None else tuple(seeds))
             for t in held_out_tasks(model, mixes_per_fold=mixes_per_fold, local_per_fold=local_per_fold, seed=s)]
    weight = jnp.asarray(worse_weight, model.rest.dtype)  # an array: one compiled step for any weight
    est = init if init is not None else Estimator(log_ridge=jnp.asarray(np.log(1e-3)), prior_logit=jnp.asarray(-6.0),
                                                  smooth_logit=jnp.asarray(-2.2), log_confidence=jnp.asarray(0.0))
    params, static = eqx.partition(est, eqx.is_inexact_array)
    mu = jax.tree.map(jnp.zeros_like, params)
    nu = jax.tree.map(jnp.zeros_like, params)
    best, best_loss, history = est, np.inf, []
    for t in range(steps + 1):
        t0 = time.perf_counter()
        total, grads = 0.0, jax.tree.map(jnp.zeros_like, params)
        for sub, x, y in tasks:
            (v, _), g = _task_loss_and_grad(est, sub, x, y, solver, weight)
            total = total + float(v) / len(tasks)
            grads = jax.tree.map(lambda a, b: a + b / len(tasks), grads, eqx.filter(g, eqx.is_inexact_array))
        history.append((total, float(est.ridge), float(est.prior((0.0, 1.0))), float(est.smoothing),
                        float(est.confidence_power)))
        if verbose:
            print(f"step {t:3d}  loss {total:.4f}  ridge {history[-1][1]:.3g}  prior {history[-1][2]:.3f}  "
                  f"smoothing {history[-1][3]:.3f}  confidence power {history[-1][4]:.3f}  "
                  f"({time.perf_counter() - t0:.1f} s)", flush=True)
        if total < best_loss:
            best, best_loss = est, total
        if t == steps:
            break
        step, mu, nu = adam_step(grads, mu, nu, t, lr)
        params = jax.tree.map(lambda p, s_: p - s_, params, step)
        est = eqx.combine(params, static)
    return (best, history) if return_history else best
