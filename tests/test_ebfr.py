"""Example-Based Facial Rigging (ctjax._research.ebfr): invariants, a brute-force check of the batched
blendshape step, the exact weight step, gradients against finite differences, and the scenario."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ICT_NARROW, grid_mesh
from scipy.optimize import lsq_linear

import ctjax
from ctjax._base.errors import InputError
from ctjax._research import ebfr as E


def _bump(rest, centre, radius, rng, amp=0.15):
    """A smooth displacement that is exactly zero outside a disc (so static anchors exist)."""
    r = np.linalg.norm(rest[:, :2] - np.asarray(centre), axis=1) / radius
    window = np.clip(1.0 - r**2, 0.0, None) ** 2
    return amp * window[:, None] * rng.normal(size=3)


class Rig:
    """A small template rig (n shapes with disjoint supports), a different target and examples."""

    def __init__(self, n_grid=8, seed=0):
        rng = np.random.default_rng(seed)
        self.a0, self.tris = grid_mesh(n_grid)
        centres = [(-0.5, -0.5), (0.5, -0.5), (0.0, 0.5)]
        self.deltas = np.stack([_bump(self.a0, c, 0.6, rng) for c in centres])
        self.shapes = self.a0 + self.deltas
        x, y = self.a0[:, 0], self.a0[:, 1]
        self.b0 = self.a0 * np.array([1.1, 0.9, 1.3]) + 0.05 * np.stack([x * y, x**2, np.sin(2 * y)], -1)
        style = np.stack([_bump(self.a0, c, 0.7, rng, 0.05) for c in centres])
        self.alpha = np.array([[1.0, 0.0, 0.3], [0.2, 0.8, 0.0]])
        self.examples = self.b0 + np.einsum("mn,nvc->mvc", self.alpha, self.deltas * 1.2 + style)


@pytest.fixture(scope="module")
def rig():
    return Rig()


# ---------------------------------------------------------------- the blendshape step, brute force


def _sumner_frames(v, tris):
    p = v[..., tris, :]
    e1, e2 = p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]
    n = np.cross(e1, e2)
    n = n / np.sqrt(np.linalg.norm(n, axis=-1, keepdims=True))
    return np.stack([e1, e2, n], axis=-1)


def test_blendshape_step_matches_dense_least_squares(rig):
    """Step 1 of every triangle and shape at once, against one dense least squares over all
    n·T·9 unknowns built from NumPy frames (no Woodbury, no batching)."""
    tris = rig.tris[:12]
    beta, kappa, theta = 0.3, 0.1, 2.0
    rng = np.random.default_rng(3)
    alpha = rng.uniform(0, 1, size=(2, 3))
    ex = rig.examples + 0.01 * rng.normal(size=rig.examples.shape)
    m_b0 = _sumner_frames(rig.b0, tris)
    d = _sumner_frames(ex, tris) - m_b0
    dev = _sumner_frames(rig.shapes, tris) @ np.linalg.inv(_sumner_frames(rig.a0, tris)) - np.eye(3)
    p = dev @ m_b0  # M*_A - M_B0 = M_(A0+A) M_A0^-1 M_B0 - M_B0
    x = np.linalg.norm(dev, axis=(-2, -1))
    w = ((1 + x) / (kappa + x)) ** theta
    n, t = p.shape[:2]
    rows, rhs = [], []
    idx = lambda i, tt: (i * t + tt) * 9  # noqa: E731
    for tt in range(t):
        for j in range(alpha.shape[0]):
            r = np.zeros((9, n * t * 9))
            for i in range(n):
                r[:, idx(i, tt):idx(i, tt) + 9] = alpha[j, i] * np.eye(9)
            rows.append(r)
            rhs.append(d[j, tt].reshape(9))
        for i in range(n):
            r = np.zeros((9, n * t * 9))
            r[:, idx(i, tt):idx(i, tt) + 9] = np.sqrt(beta * w[i, tt]) * np.eye(9)
            rows.append(r)
            rhs.append(np.sqrt(beta * w[i, tt]) * p[i, tt].reshape(9))
    ref = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0].reshape(n, t, 3, 3)

    @jax.jit
    def batched(a0, shapes, m_b0, tris, d, alpha):
        pj, wj = E.prior_terms(a0, shapes, m_b0, tris, kappa, theta)
        return pj, wj, E.blendshape_step(d, pj, wj, alpha, beta)

    pj, wj, got = batched(*(jnp.asarray(v) for v in (rig.a0, rig.shapes, m_b0, tris, d, alpha)))
    np.testing.assert_allclose(np.asarray(pj), p, atol=1e-13)
    np.testing.assert_allclose(np.asarray(wj), w, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-12)


def test_weight_step_exact():
    """Step 2 against an independent formulation: BVLS on the stacked (data; √γ·I) system."""
    rng = np.random.default_rng(1)
    disp = rng.normal(size=(4, 30, 3))
    true = np.array([[1.3, 0.5, -0.2, 0.7], [0.1, 0.0, 0.9, 0.4]])
    targets = np.einsum("mn,nvc->mvc", true, disp) + 0.1 * rng.normal(size=(2, 30, 3))
    prior = rng.uniform(0, 1, size=(2, 4))
    for gamma in (0.0, 0.3):
        got = E.weight_step(disp, targets, prior, gamma)
        for j in range(2):
            e = np.sqrt(np.sum(targets[j] ** 2))
            a = np.concatenate([disp.reshape(4, -1).T / e, np.sqrt(gamma) * np.eye(4)])
            b = np.concatenate([targets[j].reshape(-1) / e, np.sqrt(gamma) * prior[j]])
            ref = lsq_linear(a, b, bounds=(0, 1), method="bvls", tol=1e-15).x
            np.testing.assert_allclose(got[j], ref, atol=1e-9)
        assert np.all((got >= 0) & (got <= 1))
    # a zero example keeps its (clipped) prior
    z = E.weight_step(disp, np.zeros((1, 30, 3)), np.array([[1.5, 0.5, -1, 0.2]]), 0.3)
    np.testing.assert_array_equal(z, [[1.0, 0.5, 0.0, 0.2]])


# ---------------------------------------------------------------- invariants


@pytest.mark.parametrize("known", [True, False])
def test_template_poses_on_identical_target_reproduce_the_template(rig, known):
    """Target = template, examples = the template's own poses (one-hot, and a two-hot mix of
    shapes with disjoint supports): the output is the template's blendshapes and the weights stay."""
    alpha = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    examples = rig.a0 + np.einsum("mn,nvc->mvc", alpha, rig.deltas)
    model = E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.a0, rig.tris, examples, alpha, known_weights=known,
                                      solver="direct")
    np.testing.assert_allclose(model.blendshapes, rig.shapes, atol=1e-9)
    np.testing.assert_allclose(model.weights, alpha, atol=1e-9)
    np.testing.assert_allclose(model.residuals[-1], 0.0, atol=1e-9)


def test_scale_and_translation_invariance(rig):
    """Scaling every input by 10 scales the blendshapes by 10 (same weights, same RMSE/scale);
    translating the target and its examples translates the output."""
    kw = dict(iterations=3, solver="direct")
    base = E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha, **kw)
    big = E.ExampleBasedRigging.fit(10 * rig.a0, 10 * rig.shapes, 10 * rig.b0, rig.tris, 10 * rig.examples, rig.alpha,
                                    **kw)
    np.testing.assert_allclose(big.blendshapes, 10 * base.blendshapes, rtol=0, atol=1e-9)
    np.testing.assert_allclose(big.weights, base.weights, atol=1e-10)
    truth = rig.b0 + 1.2 * rig.deltas
    rmse = lambda x, s: np.sqrt(np.mean(np.sum((x - s * truth) ** 2, -1))) / s  # noqa: E731
    assert abs(rmse(big.blendshapes, 10) - rmse(base.blendshapes, 1)) < 1e-10
    c = np.array([3.0, -1.0, 2.0])
    moved = E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0 + c, rig.tris, rig.examples + c, rig.alpha, **kw)
    np.testing.assert_allclose(moved.blendshapes, base.blendshapes + c, atol=1e-9)
    assert not np.allclose(base.weights, rig.alpha)  # the weight step did something


def test_large_beta_is_deformation_transfer(rig):
    """β → ∞: every blendshape is its template prior, i.e. Deformation Transfer with the same
    anchors (the anchor weight 1 at unit RMS edge length is 1/h² in the mesh's units)."""
    out = np.asarray(E.ebfr_blendshapes(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha, beta=1e14))
    h = float(E.rms_edge(jnp.asarray(rig.b0), jnp.asarray(rig.tris)))
    dt = ctjax.deformation_transfer(rig.a0, rig.shapes, rig.b0, rig.tris, anchor_weight=1.0 / h**2, solver="direct")
    np.testing.assert_allclose(out, dt, atol=1e-9)


def test_fit_moves_towards_the_examples(rig):
    """The fitted rig reproduces the examples better than the transferred template (the prior)."""
    model = E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha, known_weights=True,
                                      solver="direct")
    prior = np.asarray(E.ebfr_blendshapes(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha, beta=1e14))
    r_fit = E.relative_residuals(model.blendshapes - rig.b0, rig.examples - rig.b0, rig.alpha)
    r_prior = E.relative_residuals(prior - rig.b0, rig.examples - rig.b0, rig.alpha)
    assert np.all(r_fit < 0.75 * r_prior), (r_fit, r_prior)
    np.testing.assert_allclose(model.evaluate(np.eye(3)), model.blendshapes)


def test_input_errors(rig):
    with pytest.raises(InputError, match="example_weights"):
        E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha[:, :2])
    with pytest.raises(InputError, match="known_weights"):
        E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, known_weights=True)
    with pytest.raises(InputError, match="examples"):
        E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples[:, :5], rig.alpha)


# ---------------------------------------------------------------- gradients


@pytest.mark.slow
def test_gradient_wrt_examples_matches_finite_differences(rig):
    """d(scalar of the fitted blendshapes)/d(examples), weights held fixed at the fitted values."""
    model = E.ExampleBasedRigging.fit(rig.a0, rig.shapes, rig.b0, rig.tris, rig.examples, rig.alpha, iterations=2,
                                      solver="direct")
    rng = np.random.default_rng(7)
    c = jnp.asarray(rng.normal(size=rig.shapes.shape))
    w = jnp.asarray(model.weights)

    def f(ex):
        return jnp.sum(c * E.ebfr_blendshapes(rig.a0, rig.shapes, rig.b0, rig.tris, ex, w, beta=model.betas[-1]))

    ex0 = jnp.asarray(rig.examples)
    np.testing.assert_allclose(np.asarray(E.ebfr_blendshapes(rig.a0, rig.shapes, rig.b0, rig.tris, ex0, w,
                                                             beta=model.betas[-1])), model.blendshapes, atol=1e-12)
    g = jax.grad(f)(ex0)
    assert np.all(np.isfinite(np.asarray(g)))
    for k in range(2):
        u = jnp.asarray(rng.normal(size=rig.examples.shape))
        eps = 1e-6
        fd = (f(ex0 + eps * u) - f(ex0 - eps * u)) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(g * u)), float(fd), rtol=1e-6)


# ---------------------------------------------------------------- the benchmark scenario


@pytest.mark.slow
def test_scenario_known_weights(scenario):
    if not ICT_NARROW.exists():
        pytest.skip("ICT data not found")
    pred = E.ebfr_method(scenario, known_weights=True)
    fine = scenario["fine_test"].astype(np.float64)
    rmse = np.sqrt(np.mean(np.sum((pred - fine) ** 2, -1), -1))
    assert pred.shape == fine.shape
    # measured: 0.82 of DT's mean RMSE (ict_style_v1)
    assert rmse.mean() < 0.86 * scenario["reference_rmse_dt"].mean(), rmse.mean() / scenario["reference_rmse_dt"].mean()


def test_scenario_refuses_another_template(scenario):
    if not ICT_NARROW.exists():
        pytest.skip("ICT data not found")
    bad = dict(scenario, source_rest=scenario["source_rest"] + 0.1)
    with pytest.raises(InputError, match="source_rest"):
        E.ebfr_method(bad)
