"""ctjax._stages.amplitude and ``CharacterTransfer.fit(gain=...)``: the per-vertex amplitude against a NumPy ridge
regression; its fixed points (no motion, fine = rough, k → ∞) with finite gradients there; gradients
against finite differences; learning the shrink on held-out pairs recovers a known amplitude; the
model amplifies every rough shape before its mappings, refits the gain on held-out pairs, and refuses
bad options."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field

import ctjax
from ctjax._research import learn as L
from ctjax._research.shrink import learn_shrink
from ctjax._stages import amplitude as G


def numpy_gain(rest, rough, fine, k):
    """Per vertex: argmin_g Σ_m ‖f_m − g r_m‖² + k s² (g − 1)², by lstsq on the stacked rows."""
    r, f = rough - rest, fine - rest
    s2 = np.mean(np.sum(r * r, axis=(0, 2)))
    out = np.empty(len(rest))
    for v in range(len(rest)):
        a = np.concatenate([r[:, v].ravel(), [np.sqrt(k * s2)]])
        b = np.concatenate([f[:, v].ravel(), [np.sqrt(k * s2)]])
        out[v] = np.linalg.lstsq(a[:, None], b, rcond=None)[0][0]
    return out


class Amplitude:
    """A character whose style is a known amplitude: every expression, trained or not, moves
    ``gamma(v)`` times as far as its DT (``gamma`` 1.0-1.5, smooth). Training expressions are local
    (each moves one part of the patch), so the gain is known where they move and must be guessed
    elsewhere; test inputs are new expressions over the same parts."""

    def __init__(self, n=9, seed=0):
        rng = np.random.default_rng(seed)
        self.rest, self.tris = grid_mesh(n)
        x, y = self.rest[:, 0], self.rest[:, 1]
        self.gamma = 1.25 + 0.25 * np.tanh(2 * x)  # (V,)
        centres = [(-0.5, 0.0), (0.5, 0.0), (0.0, 0.5)]

        def local(c):
            bump = np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / 0.15)[:, None]
            return bump * smooth_field(self.rest, rng, 0.15)

        rough = np.stack([local(c) for c in centres])
        self.rough_train = self.rest + rough
        self.fine_train = self.rest + self.gamma[None, :, None] * rough
        tests = np.stack([local(centres[i % 3]) for i in range(6)])
        self.inputs = self.rest + tests
        self.truth = self.rest + self.gamma[None, :, None] * tests


@pytest.fixture(scope="module")
def amp():
    return Amplitude()


def test_gain_field_is_the_per_vertex_ridge_regression(amp):
    rng = np.random.default_rng(1)
    fine = amp.fine_train + 0.01 * rng.normal(size=amp.fine_train.shape)  # not an exact gain
    for k in (0.01, 0.3, 5.0):
        got = np.asarray(G.gain_field(jnp.asarray(amp.rest), jnp.asarray(amp.rough_train), jnp.asarray(fine), k))
        np.testing.assert_allclose(got, numpy_gain(amp.rest, amp.rough_train, fine, k), rtol=1e-12, atol=1e-12)
    # amplify scales each vertex's displacement, and is linear in the shape (mixes of expressions)
    g = G.gain_field(jnp.asarray(amp.rest), jnp.asarray(amp.rough_train), jnp.asarray(fine), 0.3)
    a = np.asarray(G.amplify(jnp.asarray(amp.rest), jnp.asarray(amp.inputs), g))
    np.testing.assert_allclose(a - amp.rest, np.asarray(g)[None, :, None] * (amp.inputs - amp.rest), atol=1e-15)
    mix = amp.rest + 0.3 * (amp.inputs[0] - amp.rest) + 0.7 * (amp.inputs[1] - amp.rest)
    am = np.asarray(G.amplify(jnp.asarray(amp.rest), jnp.asarray(mix), g))
    np.testing.assert_allclose(am, amp.rest + 0.3 * (a[0] - amp.rest) + 0.7 * (a[1] - amp.rest), atol=1e-14)


def test_gain_fixed_points_and_finite_gradients_there(amp):
    rest, rough = jnp.asarray(amp.rest), jnp.asarray(amp.rough_train)
    # fine = rough: exactly 1 everywhere, for any shrink
    np.testing.assert_array_equal(np.asarray(G.gain_field(rest, rough, rough, 0.3)), 1.0)
    # a vertex no pair moves (the still strip y < -0.8 of every field): exactly 1
    still = amp.rest[:, 1] < -0.8
    g = np.asarray(G.gain_field(rest, rough, jnp.asarray(amp.fine_train), 0.3))
    assert still.any() and np.all(g[still] == 1.0)
    # a moving vertex: the character's amplitude, shrunk toward 1; k -> large: DT
    moving = np.linalg.norm(amp.rough_train - amp.rest, axis=-1).max(0) > 0.05
    g_small = np.asarray(G.gain_field(rest, rough, jnp.asarray(amp.fine_train), 1e-6))
    np.testing.assert_allclose(g_small[moving], amp.gamma[moving], rtol=1e-4)
    assert np.all(np.abs(g - 1.0) <= np.abs(g_small - 1.0) + 1e-12)
    g_big = np.asarray(G.gain_field(rest, rough, jnp.asarray(amp.fine_train), 1e9))
    np.testing.assert_allclose(g_big, 1.0, atol=1e-8)
    # nothing moves at all: 1, and every gradient finite

    def f(r, fi, k):
        return jnp.sum(G.gain_field(rest, r, fi, k) ** 2)

    for r_, f_ in ((jnp.broadcast_to(rest, rough.shape), jnp.broadcast_to(rest, rough.shape)), (rough, rough)):
        np.testing.assert_array_equal(np.asarray(G.gain_field(rest, r_, f_, 0.3)), 1.0)
        grads = jax.grad(f, argnums=(0, 1, 2))(r_, f_, 0.3)
        assert all(np.all(np.isfinite(np.asarray(gr))) for gr in grads)


def test_gain_gradients_match_finite_differences(amp):
    rest, rough, fine = (jnp.asarray(a) for a in (amp.rest, amp.rough_train, amp.fine_train))
    w = jnp.asarray(np.random.default_rng(2).normal(size=amp.rest.shape[0]))

    def loss(log_k, fi, r):
        return jnp.sum(w * G.gain_field(rest, r, fi, jnp.exp(log_k)))

    p = jnp.asarray(np.log(0.3))
    g_k, g_f, g_r = jax.grad(loss, argnums=(0, 1, 2))(p, fine, rough)
    eps = 1e-6
    fd = (loss(p + eps, fine, rough) - loss(p - eps, fine, rough)) / (2 * eps)
    np.testing.assert_allclose(float(g_k), float(fd), rtol=1e-6)
    rng = np.random.default_rng(3)
    for arg, grad in ((1, g_f), (2, g_r)):
        v = jnp.asarray(rng.normal(size=fine.shape))
        args = [p, fine, rough]
        up, dn = list(args), list(args)
        up[arg], dn[arg] = args[arg] + eps * v, args[arg] - eps * v
        fd = (loss(*up) - loss(*dn)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(grad * v)), float(fd), rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_learned_shrink_recovers_the_amplitude_on_held_out_pairs(amp):
    k, hist = learn_shrink(amp.rest, amp.rough_train, amp.fine_train, seeds=(0, 1), steps=30, return_history=True)
    losses = [h[0] for h in hist]
    best = int(np.argmin(losses))
    assert k == hist[best][1]  # the best iterate is the one returned
    assert losses[best] < 0.75 * losses[0], losses  # measured 0.730 of the start (k = 1)
    g = G.gain_field(jnp.asarray(amp.rest), jnp.asarray(amp.rough_train), jnp.asarray(amp.fine_train), k)
    out = G.amplify(jnp.asarray(amp.rest), jnp.asarray(amp.inputs), g)
    e = np.asarray(L.vertex_rmse(out, jnp.asarray(amp.truth)))
    e_dt = np.asarray(L.vertex_rmse(jnp.asarray(amp.inputs), jnp.asarray(amp.truth)))
    assert np.all(e < 0.5 * e_dt), e / e_dt  # every test input: less than half of DT's error
    # the paper's method on the same data transfers the pairs' styles, not the amplitude, and does worse
    model = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train, amp.fine_train, regions="single")
    e_ct = np.asarray(L.vertex_rmse(jnp.asarray(model.transfer(amp.inputs)), jnp.asarray(amp.truth)))
    assert e.mean() < 0.5 * e_ct.mean(), (e.mean(), e_ct.mean())
    with pytest.raises(ctjax.InputError, match="two training pairs"):
        learn_shrink(amp.rest, amp.rough_train[:1], amp.fine_train[:1])
    with pytest.raises(ctjax.InputError, match="no style to learn"):  # fine = rough: no ratio to DT anywhere
        learn_shrink(amp.rest, amp.rough_train, amp.rough_train, seeds=(0,))


def test_held_out_data_without_covered_inputs_keeps_the_held_out_pairs_own(amp):
    """``covered=False`` drops exactly the inputs made of kept pairs only (same draws otherwise): what
    is left moves the held-out pair wherever it moves, and the in-span mix is gone."""
    kw = dict(mixes_per_fold=1, local_per_fold=4, seed=3)
    full = L.held_out_data(amp.rest, amp.rough_train, amp.fine_train, **kw)
    part = L.held_out_data(amp.rest, amp.rough_train, amp.fine_train, covered=False, **kw)
    for h, ((keep, x, y), (keep2, x2, y2)) in enumerate(zip(full, part)):
        np.testing.assert_array_equal(keep, keep2)
        take = [0, 1, 3, 5]  # pair h, its mix with the others, its local pieces 0 and 2
        np.testing.assert_array_equal(x2, x[take])
        np.testing.assert_array_equal(y2, y[take])
        # every kept input moves along pair h's own motion more than any dropped one (the in-span mix
        # and the kept pairs' pieces touch it only through the tails of their bumps)
        r_h = amp.rough_train[h] - amp.rest
        along = np.array([abs(np.sum((xi - amp.rest) * r_h)) for xi in x])
        dropped = [i for i in range(len(x)) if i not in take]
        assert along[take].min() > along[dropped].max(), along


@pytest.mark.slow
def test_model_with_gain_amplifies_before_its_mappings(amp):
    k = 0.2
    model = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train, amp.fine_train, regions="single", gain=k)
    g = G.gain_field(jnp.asarray(amp.rest), jnp.asarray(amp.rough_train), jnp.asarray(amp.fine_train), k)
    np.testing.assert_allclose(np.asarray(model.gain), np.asarray(g), atol=1e-15)
    assert model.gain_shrink == k
    np.testing.assert_allclose(np.asarray(model.rough_train), amp.rough_train)  # stored as given
    # it is CT on the amplified shapes: same as a plain model fitted to amplified rough training shapes
    amplified = np.asarray(model.amplify(jnp.asarray(amp.rough_train)))
    plain = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amplified, amp.fine_train, regions="single")
    x_amp = np.asarray(model.amplify(jnp.asarray(amp.inputs)))
    out, info = model.transfer(amp.inputs, return_info=True)
    ref, rinfo = plain.transfer(x_amp, return_info=True)
    np.testing.assert_allclose(out, ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(info.coefficients), np.asarray(rinfo.coefficients), atol=1e-9)
    # coefficients 0 (no mapping): the amplified input itself; the training pairs: their fine shapes
    zero = np.zeros((len(amp.inputs), model.n_regions, model.n_examples))
    np.testing.assert_allclose(model.transfer(amp.inputs, coefficients=zero), x_amp, atol=1e-8)
    np.testing.assert_allclose(model.transfer(amp.rough_train), amp.fine_train, atol=1e-6)
    # the estimators see the amplified shapes too
    np.testing.assert_allclose(np.asarray(L.least_squares_coefficients(model, jnp.asarray(amp.inputs))),
                               np.asarray(info.coefficients), atol=1e-9)
    est = L.Estimator.least_squares()
    np.testing.assert_allclose(model.transfer(amp.inputs, coefficients=est), out, atol=1e-9)


@pytest.mark.slow
def test_restricted_model_refits_the_gain_to_the_kept_pairs(amp):
    model = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train, amp.fine_train, regions="single", gain=0.2)
    sub = model.restricted([0, 2])
    ref = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train[[0, 2]], amp.fine_train[[0, 2]],
                                      regions="single", gain=0.2)
    np.testing.assert_allclose(np.asarray(sub.gain), np.asarray(ref.gain), atol=1e-15)
    assert not np.allclose(np.asarray(sub.gain), np.asarray(model.gain))  # pair 1's part of the face: back to 1
    np.testing.assert_allclose(sub.transfer(amp.inputs), ref.transfer(amp.inputs), atol=1e-9)
    # without a gain, restricting is slicing
    plain = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train, amp.fine_train, regions="single")
    ref = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train[[0, 2]], amp.fine_train[[0, 2]],
                                      regions="single")
    np.testing.assert_allclose(plain.restricted([0, 2]).transfer(amp.inputs), ref.transfer(amp.inputs), atol=1e-9)


def test_fit_gain_learned_and_bad_options(amp):
    args = (amp.rest, amp.tris, amp.rough_train, amp.fine_train)
    opts = dict(seeds=(0,), steps=5)
    model = ctjax.CharacterTransfer.fit(*args, regions="single", gain="learned", gain_options=opts)
    assert model.gain_shrink == pytest.approx(learn_shrink(amp.rest, amp.rough_train, amp.fine_train, **opts))
    for bad, msg in (("auto", "expected None, 'learned'"), (-1.0, "positive"), (float("nan"), "positive"),
                     (0.0, "positive"), ([1, 2], "expected None, 'learned'")):
        with pytest.raises(ctjax.InputError, match=msg):
            ctjax.CharacterTransfer.fit(*args, regions="single", gain=bad)
    with pytest.raises(ctjax.InputError, match="gain_options"):
        ctjax.CharacterTransfer.fit(*args, regions="single", gain=0.5, gain_options=opts)
    with pytest.raises(ctjax.InputError, match="gain_options"):
        ctjax.CharacterTransfer.fit(*args, regions="single", gain_options=opts)


@pytest.mark.slow
def test_pure_function_with_gain_is_the_model(amp):
    """``character_transfer(gain_shrink=k)`` is ``fit(gain=k)`` + ``transfer`` (its gradient in ``k``
    is the gain field's, checked above, composed with the pipeline's, checked in test_grad.py)."""
    regions = np.zeros(len(amp.tris), np.int32)
    args = (amp.rest, amp.tris, amp.rough_train, amp.fine_train, amp.inputs[:2], regions)
    out, _ = ctjax.character_transfer(*args, gain_shrink=0.2, solver="direct")
    model = ctjax.CharacterTransfer.fit(amp.rest, amp.tris, amp.rough_train, amp.fine_train, regions="single", gain=0.2)
    np.testing.assert_allclose(np.asarray(out), model.transfer(amp.inputs[:2], solver="direct"), atol=1e-8)
    for bad in (-1.0, 0.0, float("inf"), [0.1, 0.2]):
        with pytest.raises(ctjax.InputError, match="gain_shrink"):
            ctjax.character_transfer(*args, gain_shrink=bad, solver="direct")
