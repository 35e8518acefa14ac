"""Invariant 7: gradients of a scalar of the output w.r.t. coefficients, rough inputs, fine and rough
training shapes and rest positions are finite and agree with central finite differences (float64),
at identity mappings, zero weights, one-hot weights, active bounds and repeated eigenvalues."""

from __future__ import annotations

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
    regions = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, levels=2, method="paper").regions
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


@pytest.mark.slow
def test_grad_inputs_with_lsq_coefficients_cg(setup):
    """Through the box least squares (some coefficients at active bounds) and the CG solve, with the
    default (static-vertex) anchors: the direct solve's twin is in ``test_grad_wrt_every_array``."""
    t, regions, _, weights = setup
    run = make_loss(t, regions, weights, solver="cg")
    inputs = _box_leaving_inputs(t)
    _, info = ctjax.character_transfer(t.rest, t.tris, t.rough_train, t.fine_train, inputs, regions)
    c = np.asarray(info.coefficients)
    assert ((c == 0) | (c == 1)).any() and ((c > 0) & (c < 1)).any(), "want both active and free coefficients"
    # perturb only the moving vertices, so the default (static-vertex) anchor set stays the same
    mask = (~np.asarray(info.anchors))[:, :, None].astype(float)
    # measured relative difference to the central differences: 5e-9
    directional_check(lambda y: run(inputs=y), inputs, np.random.default_rng(2), mask=mask, rtol=5e-8)


def _box_leaving_inputs(t):
    """Inputs whose weights leave the box [0, 1], so that some coefficients sit at active bounds."""
    w = np.array([[-0.4, 0.5, 1.3], [0.3, 1.6, -0.2]])
    return t.rest + np.einsum("km,mvc->kvc", w, t.rough_disp)


@pytest.fixture(scope="module")
def every_array(setup):
    """The loss and its gradient w.r.t. ``rest``, rough and fine training shapes and rough inputs, each
    compiled once for every check below: least squares coefficients (some at active bounds), the direct
    solve, and a fixed anchor set (the bottom row, static in every shape) so that moving ``rest`` or
    the inputs keeps it (the default anchors follow the displacements)."""
    t, regions, _, weights = setup
    inputs = _box_leaving_inputs(t)

    def loss(rest, rough, fine, x):
        out, _ = ctjax.character_transfer(rest, t.tris, rough, fine, x, regions, anchors=np.arange(9), solver="direct")
        return jnp.sum(out * weights)

    _, info = ctjax.character_transfer(t.rest, t.tris, t.rough_train, t.fine_train, inputs, regions,
                                       anchors=np.arange(9), solver="direct")
    c = np.asarray(info.coefficients)
    assert ((c == 0) | (c == 1)).any() and ((c > 0) & (c < 1)).any(), "want both active and free coefficients"
    args = tuple(jnp.asarray(a) for a in (t.rest, t.rough_train, t.fine_train, inputs))
    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3))), args


# measured |grad · v - FD| / |FD| along 2 random directions each: rest 1.1e-7, rough 1.0e-7, fine 3.8e-9,
# fine at F = R 2.4e-9, inputs 2.0e-9; the bound is rtol (|FD| + |grad · v|), about 10x those
@pytest.mark.slow
@pytest.mark.parametrize(("name", "rtol"), [("rest", 5e-7), ("rough_train", 5e-7), ("fine_train", 2e-8),
                                            ("fine_train_identity", 2e-8), ("inputs", 1e-8)])
def test_grad_wrt_every_array(every_array, name, rtol):
    """W.r.t. each array through the least squares and the direct solve; fine shapes also at F = R
    (identity mappings: repeated eigenvalues, zero angles)."""
    f, grad, args = every_array
    if name == "fine_train_identity":
        args = (args[0], args[1], args[1], args[3])
    i = {"rest": 0, "rough_train": 1, "fine_train": 2, "fine_train_identity": 2, "inputs": 3}[name]
    g = np.asarray(grad(*args)[i])
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    rng = np.random.default_rng(10 + i)
    for _ in range(2):
        v = rng.normal(size=g.shape)
        moved = [list(args) for _ in range(2)]
        moved[0][i], moved[1][i] = args[i] + EPS * v, args[i] - EPS * v
        fd = (float(f(*moved[0])) - float(f(*moved[1]))) / (2 * EPS)
        an = float(np.sum(g * v))
        assert abs(an - fd) <= rtol * (abs(fd) + abs(an)) + 1e-9, (name, an, fd, abs(an - fd) / abs(fd))


def test_grad_active_bound_coefficient_is_clamped():
    """At an active bound the coefficient's derivative w.r.t. the input is zero; free ones are not."""
    from ctjax._stages.coefficients import box_lsq_one

    h = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    g = jnp.array([-1.0, 0.5])  # unconstrained solution has w0 < 0 → clamped at 0
    solve = jax.jit(lambda g: box_lsq_one(h, g, 0.0, 1.0))  # compiled once (op by op it took seconds)
    w, free, result = solve(g)
    assert int(result) == 0  # the KKT root find converged
    assert float(w[0]) == 0.0 and 0 < float(w[1]) < 1
    jac = jax.jit(jax.jacobian(lambda g: solve(g)[0]))(g)
    np.testing.assert_allclose(np.asarray(jac), [[0.0, 0.0], [0.0, 1.0]], atol=1e-12)
    # finite differences agree
    for j in range(2):
        e = np.zeros(2)
        e[j] = EPS
        fd = (np.asarray(solve(g + e)[0]) - np.asarray(solve(g - e)[0])) / (2 * EPS)
        np.testing.assert_allclose(fd, np.asarray(jac)[:, j], atol=1e-8)


@pytest.mark.slow
def test_grad_through_jit_and_vmap_over_coefficient_sets(setup):
    t, regions, _, weights = setup
    model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions=regions, method="paper")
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
