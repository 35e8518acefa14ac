"""``CharacterTransfer`` is a pytree that transforms: ``model.transfer`` on JAX arrays works under
``jax.grad``/``jit``/``vmap``, and gradients with respect to the model's own fields are true (equal
to the pure ``character_transfer``'s, and to central differences), because what derives from them
(system, mappings, gain) is recomputed from them in the trace."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Toy

import ctjax

EPS = 1e-6
N = 7
ANCHORS = np.arange(N)  # the bottom row: static in every shape (fixed, so that moving `rest` keeps them)


@pytest.fixture(scope="module")
def case():
    t = Toy(n=N, m=2, k=2, seed=2)
    model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, levels=1, method="paper")
    weights = jnp.asarray(np.random.default_rng(0).normal(size=t.inputs.shape))
    return t, model, weights


def _model_loss(m, x, weights, c=None):
    return jnp.sum(m.transfer(x, coefficients=c, anchors=ANCHORS) * weights)


# compiled once for the module (the pipeline's compiles dominate these tests' time); the model is an
# argument, so its derived arrays are recomputed inside the program
MODEL_LOSS = eqx.filter_jit(_model_loss)
MODEL_GRAD = eqx.filter_jit(eqx.filter_grad(_model_loss))
COEF_GRAD = eqx.filter_jit(jax.grad(lambda c, m, x, w: _model_loss(m, x, w, c)))


def _pure_grad(t, regions, weights, gain_shrink=None, c=None):
    """``jax.grad`` of the pure function w.r.t. ``(rest, rough_train, fine_train[, coefficients])``."""
    def loss(rest, rough, fine, c):
        out, _ = ctjax.character_transfer(rest, t.tris, rough, fine, jnp.asarray(t.inputs), regions,
                                          coefficients=c, anchors=ANCHORS, gain_shrink=gain_shrink)
        return jnp.sum(out * weights)
    arrays = tuple(jnp.asarray(a) for a in (t.rest, t.rough_train, t.fine_train))
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2) if c is None else 3))(*arrays, c)


@pytest.mark.slow
def test_grad_wrt_coefficients_equals_the_pure_function(case):
    t, model, weights = case
    c = jnp.asarray(np.random.default_rng(1).uniform(0.1, 0.9, (2, model.n_regions, model.n_examples)))
    g_model = COEF_GRAD(c, model, jnp.asarray(t.inputs), weights)
    g_pure = _pure_grad(t, np.asarray(model.regions), weights, c=c)
    assert np.abs(np.asarray(g_pure)).max() > 0
    np.testing.assert_allclose(np.asarray(g_model), np.asarray(g_pure), rtol=1e-10, atol=1e-12)  # same program


@pytest.mark.slow
@pytest.mark.parametrize("gain", [None, 0.5])
def test_grad_wrt_model_fields_equals_the_pure_function(case, gain):
    """``eqx.filter_grad`` w.r.t. the model: ``rest``, ``rough_train``, ``fine_train`` as the pure
    function's gradients w.r.t. the same arrays (with an amplitude gain too: recomputed in the trace)."""
    t, model, weights = case
    if gain is not None:
        model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions=model.regions,
                                            gain=gain, method="paper")
    g = MODEL_GRAD(model, jnp.asarray(t.inputs), weights)
    g_pure = _pure_grad(t, np.asarray(model.regions), weights, gain_shrink=gain)
    for name, ref in zip(("rest", "rough_train", "fine_train"), g_pure):
        got = np.asarray(getattr(g, name))
        assert np.abs(got).max() > 0, name
        np.testing.assert_allclose(got, np.asarray(ref), rtol=1e-8, atol=1e-10 * np.abs(np.asarray(ref)).max(),
                                   err_msg=name)
    assert np.all(np.asarray(g.membership) == 0)  # from the integer regions: marked non-differentiable


@pytest.mark.slow
@pytest.mark.parametrize("field", ["fine_train", "rough_train", "rest"])
def test_grad_wrt_model_fields_matches_finite_differences(case, field):
    """Central differences of the model moved along a random direction (``eqx.tree_at``: the derived
    arrays follow the moved field)."""
    t, model, weights = case
    x = jnp.asarray(t.inputs)
    g = np.asarray(getattr(MODEL_GRAD(model, x, weights), field))
    rng = np.random.default_rng(5)
    x0 = np.asarray(getattr(model, field))
    for _ in range(2):
        v = rng.normal(size=x0.shape)
        moved = [eqx.tree_at(lambda m: getattr(m, field), model, jnp.asarray(x0 + s * EPS * v)) for s in (1, -1)]
        fd = (float(MODEL_LOSS(moved[0], x, weights)) - float(MODEL_LOSS(moved[1], x, weights))) / (2 * EPS)
        an = float(np.sum(g * v))
        assert abs(an - fd) <= 1e-5 * (abs(an) + abs(fd)) + 1e-9, (field, an, fd)


@pytest.mark.slow
def test_jit_and_vmap_equal_eager(case):
    t, model, _ = case
    x = jnp.asarray(t.inputs)
    eager = np.asarray(model.transfer(x))
    np.testing.assert_allclose(eager, model.transfer(t.inputs), atol=1e-12)  # NumPy in: the same result
    np.testing.assert_allclose(np.asarray(jax.jit(lambda a: model.transfer(a))(x)), eager, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.vmap(model.transfer)(x)), eager, atol=1e-12)  # one (V, 3) each
    out, info = eqx.filter_jit(lambda m, a: m.transfer(a, return_info=True))(model, x)  # the model traced
    np.testing.assert_allclose(np.asarray(out), eager, atol=1e-12)
    assert info.coefficients.shape == (2, model.n_regions, model.n_examples)
    c = jnp.full((3, 2, model.n_regions, model.n_examples), 0.5) * jnp.arange(1.0, 4.0)[:, None, None, None] / 3
    outs = jax.vmap(lambda cc: model.transfer(x, coefficients=cc))(c)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(outs[i]), np.asarray(model.transfer(x, coefficients=c[i])), atol=1e-12)


@pytest.mark.slow
def test_jax_in_jax_out_numpy_in_numpy_out(case):
    t, model, _ = case
    assert isinstance(model.transfer(jnp.asarray(t.inputs)), jax.Array)
    assert isinstance(model.transfer(t.inputs), np.ndarray)
    with pytest.raises(ctjax.InputError, match="rough_inputs"):
        model.transfer(jnp.zeros((2, 5, 3)))
    with pytest.raises(ctjax.InputError, match="coefficients"):
        model.transfer(jnp.asarray(t.inputs), coefficients=jnp.zeros((7, 7)))


@pytest.mark.slow
def test_tree_at_on_a_source_changes_the_result(case):
    """No stale cache: a model with moved fine shapes transfers with the moved shapes (moved by more
    motion, not a translation, which leaves every deformation gradient as it was)."""
    t, model, _ = case
    fine = model.fine_train + 0.1 * (model.fine_train - model.rest[None])
    moved = eqx.tree_at(lambda m: m.fine_train, model, fine)
    refit = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, np.asarray(fine),
                                        regions=model.regions, method="paper")
    np.testing.assert_allclose(moved.transfer(t.inputs), refit.transfer(t.inputs), atol=1e-12)
    assert np.abs(moved.transfer(t.inputs) - model.transfer(t.inputs)).max() > 1e-4
