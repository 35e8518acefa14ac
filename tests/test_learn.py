"""ctjax._research.learn: loss helpers (NumPy references, finite-difference gradients), the projected-Adam
upper bound (box respected, known coefficients recovered), and the learned estimator (the paper's
estimator as a special case; on a case with a known answer, learning from the training pairs
alone lowers the held-out error)."""

from __future__ import annotations

import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field

import ctjax
from ctjax._research import learn as L


class Case:
    """A small character whose right answer is known. Its artist restyles the three trained
    expressions (fine = rough + a style field) and leaves every other motion as DT makes it, so for
    an input the training pairs do not cover the truth is the input itself (coefficients 0), while
    least squares projects it onto the training examples and adds their styles."""

    def __init__(self, n=8, m=3, seed=0):
        rng = np.random.default_rng(seed)
        self.rest, self.tris = grid_mesh(n)
        rough = np.stack([smooth_field(self.rest, rng) for _ in range(m)])
        style = np.stack([smooth_field(self.rest, rng, 0.04) for _ in range(m)])
        self.rough_train = self.rest + rough
        self.fine_train = self.rough_train + style
        self.model = ctjax.CharacterTransfer.fit(self.rest, self.tris, self.rough_train, self.fine_train, levels=2)
        # held-out inputs: new motions (truth = the input)
        self.inputs = self.rest + np.stack([smooth_field(self.rest, rng) for _ in range(4)])


@pytest.fixture(scope="module")
def case():
    return Case()


def test_vertex_and_region_rmse_match_numpy(case):
    rng = np.random.default_rng(1)
    a = case.inputs
    b = a + 0.01 * rng.normal(size=a.shape)
    ref = np.sqrt(np.mean(np.sum((a - b) ** 2, -1), -1))
    np.testing.assert_allclose(L.vertex_rmse(jnp.asarray(a), jnp.asarray(b)), ref, rtol=1e-12)
    np.testing.assert_allclose(L.mean_rmse(jnp.asarray(a), jnp.asarray(b)), ref.mean(), rtol=1e-12)
    memb = np.asarray(case.model.membership)
    got = np.asarray(L.region_rmse(case.model.membership, jnp.asarray(a), jnp.asarray(b)))
    sq = np.sum((a - b) ** 2, -1)
    for r in range(memb.shape[0]):
        vs = memb[r] > 0
        np.testing.assert_allclose(got[:, r], np.sqrt(sq[:, vs].mean(-1)), rtol=1e-12)
    # a perfect prediction: zero error, finite (zero) gradient
    g = jax.grad(lambda x: L.mean_rmse(x, jnp.asarray(a)))(jnp.asarray(a))
    assert np.all(np.asarray(g) == 0.0)


@pytest.mark.slow
def test_pipeline_loss_gradient_matches_finite_differences(case):
    # the optimiser's own compiled loss and gradient (sum over shapes of the per-shape RMSE)
    model, x = case.model, jnp.asarray(case.inputs[:2])
    y = x + 0.02
    c = jnp.clip(L.least_squares_coefficients(model, x), 0.05, 0.95)  # interior: the loss is smooth there

    def loss(c_):
        return float(jnp.sum(L._rmse_and_grad(model, x, y, c_, None, "direct")[0]))

    e, g = L._rmse_and_grad(model, x, y, c, None, "direct")
    g = np.asarray(g)
    assert np.all(np.isfinite(g))
    rng = np.random.default_rng(2)
    eps = 1e-6
    for _ in range(2):
        v = rng.normal(size=c.shape)
        fd = (loss(c + eps * v) - loss(c - eps * v)) / (2 * eps)
        assert abs(fd - np.sum(g * v)) <= 1e-5 * abs(fd) + 1e-10


def test_optimise_recovers_known_coefficients_and_respects_the_box(case):
    model, x = case.model, jnp.asarray(case.inputs[:2])
    rng = np.random.default_rng(3)
    truth_c = rng.uniform(0.0, 1.0, size=(2, model.n_regions, model.n_examples))
    target, _ = model.transfer_jax(x, jnp.asarray(truth_c), solver="direct")
    c, hist = L.optimise_coefficients(model, x, target, steps=25, lr=0.08, return_history=True)
    assert c.shape == truth_c.shape
    assert np.all((np.asarray(c) >= 0.0) & (np.asarray(c) <= 1.0))
    best = hist.min(0)
    assert np.all(best <= hist[0])  # never worse than the start
    assert np.all(best < 0.2 * hist[0])
    # a target beyond the box (twice the full style): coefficients pinned at the top, never above
    full, _ = model.transfer_jax(x, jnp.ones_like(c), solver="direct")
    c2 = np.asarray(L.optimise_coefficients(model, x, x + 2.0 * (full - x), steps=15, lr=0.2))
    assert c2.max() <= 1.0 and c2.min() >= 0.0 and np.mean(c2 > 0.99) > 0.5


def test_least_squares_estimator_is_the_papers(case):
    model, x = case.model, jnp.asarray(case.inputs)
    got = eqx.filter_jit(L.Estimator.coefficients)(L.Estimator.least_squares(), model, x)
    _, info = model.transfer_jax(x, solver="direct")
    np.testing.assert_allclose(got, info.coefficients, atol=1e-9)


@pytest.mark.slow
def test_learned_estimator_beats_least_squares_on_held_out_inputs(case):
    model = case.model
    x = jnp.asarray(case.inputs)
    est, hist = L.fit_estimator(model, steps=6, lr=0.3, return_history=True)
    losses = [h[0] for h in hist]
    best = int(np.argmin(losses))
    assert float(est.ridge) == hist[best][1]  # the best iterate is the one returned
    assert losses[best] < 0.94 * losses[0], losses  # measured 0.931 of the start (best at step 3 of 6)
    c = eqx.filter_jit(L.Estimator.coefficients)(est, model, x)
    assert np.all((np.asarray(c) >= 0.0) & (np.asarray(c) <= 1.0))
    out_learned, _ = model.transfer_jax(x, c, solver="direct")
    out_lsq, _ = model.transfer_jax(x, solver="direct")
    e_learned = float(L.mean_rmse(out_learned, x))  # truth: the input itself
    e_lsq = float(L.mean_rmse(out_lsq, x))
    assert e_lsq > 1e-4  # least squares does add spurious styles here
    assert e_learned < 0.7 * e_lsq, (e_learned, e_lsq)
    # still exact on the training pairs themselves (their own motion is fully explained)
    y, _ = model.transfer_jax(model.rough_train, est.coefficients(model, model.rough_train), solver="direct")
    assert float(L.mean_rmse(y, model.fine_train)) < 0.25 * float(L.mean_rmse(model.rough_train, model.fine_train))


def test_task_loss_is_the_mean_ratio_plus_the_hinge_on_worse_than_dt():
    r = jnp.asarray([0.5, 1.0, 1.2, 2.0])
    np.testing.assert_allclose(float(L.task_loss(r, 0.0)), 1.175)
    np.testing.assert_allclose(float(L.task_loss(r, 30.0)), 1.175 + 30.0 * (0.2 + 1.0) / 4)
    g = jax.grad(lambda q: L.task_loss(q, 30.0))(r)
    np.testing.assert_allclose(np.asarray(g), [0.25, 0.25, 31 / 4, 31 / 4])  # at r = 1: the mean's slope only


@pytest.mark.slow
def test_model_learned_option_matches_estimator(case):
    """Applying a learned estimator through the model equals applying it by hand.

    ``CharacterTransfer.learn_estimator`` + ``transfer(coefficients="learned")`` equals applying
    the estimator by hand; ``"lsq"`` equals the default; a model without an estimator refuses. (The
    held-out tasks have the shapes of the test above: the compiled training step is reused.)"""
    import ctjax
    from ctjax._research.learn import Estimator

    model = case.model
    t = types.SimpleNamespace(inputs=np.asarray(case.inputs))
    with pytest.raises(ctjax.InputError, match="no estimator"):
        model.transfer(t.inputs, coefficients="learned")
    np.testing.assert_allclose(model.transfer(t.inputs, coefficients="lsq"), model.transfer(t.inputs), atol=1e-12)
    learned = model.learn_estimator(steps=1)
    assert isinstance(learned.estimator, Estimator)
    # pooled seeds: the loss is the mean over every seed's tasks (same sizes: the mean of the seeds' losses)
    start = [L.fit_estimator(model, steps=0, seed=s, return_history=True)[1][0][0] for s in (0, 3)]
    pooled = L.fit_estimator(model, steps=0, seeds=(0, 3), return_history=True)[1][0][0]
    np.testing.assert_allclose(pooled, np.mean(start), rtol=1e-12)
    assert abs(start[0] - start[1]) > 1e-6  # the seeds do draw different tasks
    by_hand = np.asarray(learned.estimator.coefficients(learned, jnp.asarray(t.inputs)))
    out, info = learned.transfer(t.inputs, coefficients="learned", return_info=True)
    np.testing.assert_allclose(np.asarray(info.coefficients), by_hand, atol=1e-12)
    np.testing.assert_allclose(out, learned.transfer(t.inputs, coefficients=by_hand), atol=1e-9)
