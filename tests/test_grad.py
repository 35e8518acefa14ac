"""Invariant 7: gradients of a scalar of the output w.r.t. coefficients, rough inputs, fine and rough
training shapes and rest positions are finite and agree with central finite differences (float64),
at identity mappings, zero weights, one-hot weights, active bounds and repeated eigenvalues."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Toy

import ctjax

EPS = 1e-6


def directional_check(f, x, rng, n_dirs=2, rtol=2e-5, mask=None):
    """Compare ``grad f(x) · v`` with the central difference along random directions ``v``."""
    x = jnp.asarray(x)
    val, g = jax.value_and_grad(f)(x)
    g = np.asarray(g)
    assert np.all(np.isfinite(g)), "gradient has non-finite entries"
    for _ in range(n_dirs):
        v = rng.normal(size=x.shape)
        if mask is not None:
            v = v * mask
        fd = (float(f(x + EPS * v)) - float(f(x - EPS * v))) / (2 * EPS)
        an = float(np.sum(g * v))
        assert abs(an - fd) <= rtol * (abs(fd) + abs(an)) + 1e-9, (an, fd)
    return g


@pytest.fixture(scope="module")
def setup():
    t = Toy(n=9, m=3, k=2, seed=2)
    regions = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, levels=2).regions
    target = t.inputs + 0.01
    weights = np.random.default_rng(0).normal(size=t.inputs.shape)
    return t, np.asarray(regions), target, weights


def make_loss(t, regions, weights, solver="direct", **kw):
    def run(rest=t.rest, rough_train=t.rough_train, fine_train=t.fine_train, inputs=t.inputs, coefficients=None):
        out, _ = ctjax.character_transfer(rest, t.tris, rough_train, fine_train, inputs, regions,
                                          coefficients=coefficients, solver=solver, **kw)
        return jnp.sum(out * weights)
    return run


@pytest.mark.parametrize("point", ["generic", "zero", "one_hot"])
@pytest.mark.slow
def test_grad_coefficients(setup, point):
    t, regions, _, weights = setup
    r, m = regions.max() + 1, t.rough_train.shape[0]
    rng = np.random.default_rng(1)
    c = {"generic": rng.uniform(0.2, 0.8, (2, r, m)), "zero": np.zeros((2, r, m)),
         "one_hot": np.broadcast_to(np.eye(m)[1], (2, r, m)).copy()}[point]
    run = make_loss(t, regions, weights)
    directional_check(lambda c: run(coefficients=c), c, rng)


@pytest.mark.parametrize("solver", ["direct", "cg"])
@pytest.mark.slow
def test_grad_inputs_with_lsq_coefficients(setup, solver):
    """Through the box least squares (some coefficients at active bounds) and the solve."""
    t, regions, _, weights = setup
    run = make_loss(t, regions, weights, solver=solver)
    # inputs whose weights leave the box [0, 1], so that some coefficients sit at active bounds
    w = np.array([[-0.4, 0.5, 1.3], [0.3, 1.6, -0.2]])
    inputs = t.rest + np.einsum("km,mvc->kvc", w, t.rough_disp)
    _, info = ctjax.character_transfer(t.rest, t.tris, t.rough_train, t.fine_train, inputs, regions)
    c = np.asarray(info.coefficients)
    assert ((c == 0) | (c == 1)).any() and ((c > 0) & (c < 1)).any(), "want both active and free coefficients"
    # perturb only the moving vertices, so the default (static-vertex) anchor set stays the same
    mask = (~np.asarray(info.anchors))[:, :, None].astype(float)
    # measured relative differences to the central differences: direct 6e-10, CG 5e-9
    rtol = 6e-9 if solver == "direct" else 5e-8
    directional_check(lambda y: run(inputs=y), inputs, np.random.default_rng(2), mask=mask, rtol=rtol)


def test_grad_active_bound_coefficient_is_clamped():
    """At an active bound the coefficient's derivative w.r.t. the input is zero; free ones are not."""
    from ctjax._stages.coefficients import box_lsq_one

    h = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    g = jnp.array([-1.0, 0.5])  # unconstrained solution has w0 < 0 → clamped at 0
    w, free, result = box_lsq_one(h, g, 0.0, 1.0)
    assert int(result) == 0  # the KKT root find converged
    assert float(w[0]) == 0.0 and 0 < float(w[1]) < 1
    jac = jax.jacobian(lambda g: box_lsq_one(h, g, 0.0, 1.0)[0])(g)
    np.testing.assert_allclose(np.asarray(jac), [[0.0, 0.0], [0.0, 1.0]], atol=1e-12)
    # finite differences agree
    for j in range(2):
        e = np.zeros(2)
        e[j] = EPS
        fd = (np.asarray(box_lsq_one(h, g + e, 0.0, 1.0)[0])
              - np.asarray(box_lsq_one(h, g - e, 0.0, 1.0)[0])) / (2 * EPS)
        np.testing.assert_allclose(fd, np.asarray(jac)[:, j], atol=1e-8)


@pytest.mark.parametrize("identity", [False, True])
@pytest.mark.slow
def test_grad_fine_training(setup, identity):
    """W.r.t. fine shapes, including F = R (identity mappings: repeated eigenvalues, zero angles)."""
    t, regions, _, weights = setup
    run = make_loss(t, regions, weights)
    fine = t.rough_train if identity else t.fine_train
    directional_check(lambda f: run(fine_train=f), fine, np.random.default_rng(3))


@pytest.mark.slow
def test_grad_rough_training_and_rest(setup):
    t, regions, _, weights = setup
    run = make_loss(t, regions, weights)
    directional_check(lambda r: run(rough_train=r), t.rough_train, np.random.default_rng(4))
    # moving the rest mesh changes every displacement, hence the default static-vertex anchor set:
    # hold a fixed set (the bottom row, static in every shape) for the finite differences
    run_fixed = make_loss(t, regions, weights, anchors=np.arange(9))
    directional_check(lambda x: run_fixed(rest=x), t.rest, np.random.default_rng(6), rtol=1e-4)


@pytest.mark.slow
def test_grad_model_fields(setup):
    """The model is a pytree: gradients reach its array leaves (here the rough training shapes
    used by the least squares) and are finite."""
    t, regions, _, weights = setup
    model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions=regions)

    def loss(m):
        out, _ = m.transfer_jax(jnp.asarray(t.inputs), solver="direct")
        return jnp.sum(out * weights)

    g = np.asarray(eqx.filter_grad(loss)(model).rough_train)
    assert np.abs(g).max() > 0
    # against central differences of the model with its rough training shapes moved along v
    def with_rough(r):
        return loss(eqx.tree_at(lambda m: m.rough_train, model, r))
    g_fd = directional_check(with_rough, np.asarray(model.rough_train), np.random.default_rng(7))
    np.testing.assert_allclose(g, g_fd, rtol=1e-12, atol=1e-15)  # filter_grad reaches the same leaf gradient


@pytest.mark.slow
def test_grad_through_jit_and_vmap_over_coefficient_sets(setup):
    t, regions, _, weights = setup
    model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions=regions)
    r, m = model.n_regions, model.n_examples
    sets = jnp.asarray(np.random.default_rng(8).uniform(0, 1, (3, 2, r, m)))

    @jax.jit
    def losses(cs):
        return jax.vmap(lambda c: jnp.sum(model.transfer_jax(jnp.asarray(t.inputs), c, solver="cg")[0] * weights))(cs)

    vals = np.asarray(losses(sets))
    singles = [float(jnp.sum(model.transfer_jax(jnp.asarray(t.inputs), sets[i],
                                                solver="cg")[0] * weights)) for i in range(3)]
    np.testing.assert_allclose(vals, singles, rtol=1e-8)
    g = np.asarray(jax.grad(lambda cs: jnp.sum(losses(cs)))(sets))
    # each set's gradient, taken alone without jit or vmap
    for i in range(3):
        one = jax.grad(lambda c: jnp.sum(model.transfer_jax(jnp.asarray(t.inputs), c, solver="cg")[0] * weights))(
            sets[i])
        np.testing.assert_allclose(g[i], np.asarray(one), rtol=0, atol=3e-14 * np.abs(g[i]).max())  # measured 2.9e-15
