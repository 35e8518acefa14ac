"""The batched, structure-of-arrays blend (the pipeline's path) equals the one-triangle reference
kernel, for every mode, batch shape and at the singular points (zero weights, identity mappings)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _blend import blend_every
from scipy.spatial.transform import Rotation

from ctjax._linalg import soa
from ctjax._linalg.rotation import sym_exp
from ctjax._stages.blend import _SYM, _sym_exp_soa, blend_one
from ctjax._stages.mapping import decompose


def random_mappings(rng, m, t):
    rot = Rotation.random(m * t, random_state=rng.integers(1 << 31)).as_matrix().reshape(m, t, 3, 3)
    a = rng.normal(size=(m, t, 3, 3)) * 0.3
    spd = np.einsum("mtij,mtkj->mtik", a, a) + np.eye(3)
    g = rot @ spd
    g[:, 0] = np.eye(3)  # identity mappings in triangle 0
    return jnp.asarray(g)


@pytest.mark.parametrize("blend", ["slerp", "log", "linear"])
def test_batched_blend_equals_per_triangle_kernel(blend):
    rng = np.random.default_rng(0)
    m, t = 4, 7
    basis = decompose(random_mappings(rng, m, t))
    w = rng.uniform(0, 1, size=(2, 3, t, m))
    w[0, 0] = 0.0  # zero weights
    w[1, 2, :, :] = np.eye(m)[1]  # one-hot
    w = jnp.asarray(w)
    # each side compiled as one program (op by op, their dispatch took most of this test's time)
    got = jax.jit(blend_every, static_argnums=4)(basis.rot_log, basis.stretch_log, basis.g, w, blend)
    one = jax.vmap(lambda r, s, g, ww: blend_one(r, s, g, ww, blend), in_axes=(1, 1, 1, 0))
    want = jax.jit(jax.vmap(jax.vmap(lambda ww: one(basis.rot_log, basis.stretch_log, basis.g, ww))))(w)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-12)
    np.testing.assert_allclose(np.asarray(got[0, 0]), np.broadcast_to(np.eye(3), (t, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(np.asarray(got[1, 2]), np.asarray(basis.g[1]), atol=1e-10)


def test_batched_slerp_beyond_the_polynomials_range():
    """Weights so large that some ``|w r|`` exceed π (hand-set coefficients; the polynomials of the
    slerp hold to π) take the cos/sin path, and agree with the kernel there too; at weights up to 2
    (every ``|w r| ≤ π``) the 16-term polynomials, and at weights up to 0.2 (every ``|w r| ≤ 1/2``)
    the 8-term ones agree to rounding."""
    rng = np.random.default_rng(4)
    m, t = 3, 6
    basis = decompose(random_mappings(rng, m, t))
    big = float(np.max(np.linalg.norm(np.asarray(basis.rot_log), axis=-1)))
    assert big > 0.5  # so that weights of 7 push |w r| past π
    one = jax.vmap(lambda r, s, g, ww: blend_one(r, s, g, ww), in_axes=(1, 1, 1, 0))
    for scale in (0.2, 2.0, 7.0):  # every |w r| ≤ 1/2 (the 8-term series), ≤ π (16 terms), beyond π
        w = jnp.asarray(rng.uniform(-scale, scale, size=(1, t, m)))
        got = jax.jit(blend_every, static_argnums=4)(basis.rot_log, basis.stretch_log, basis.g, w, "slerp")
        want = jax.jit(jax.vmap(lambda ww: one(basis.rot_log, basis.stretch_log, basis.g, ww)))(w)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-11)


@pytest.mark.slow
def test_batched_blend_gradient_matches_kernel():
    rng = np.random.default_rng(1)
    basis = decompose(random_mappings(rng, 3, 5))
    w = jnp.asarray(rng.uniform(0, 1, size=(5, 3)))
    w = w.at[0].set(0.0)
    c = jnp.asarray(rng.normal(size=(5, 3, 3)))
    f_all = lambda w: jnp.sum(blend_every(basis.rot_log, basis.stretch_log, basis.g, w) * c)  # noqa: E731
    one = jax.vmap(lambda r, s, g, ww: blend_one(r, s, g, ww), in_axes=(1, 1, 1, 0))
    f_one = lambda w: jnp.sum(one(basis.rot_log, basis.stretch_log, basis.g, w) * c)  # noqa: E731
    g_all, g_one = jax.jit(jax.grad(f_all))(w), jax.jit(jax.grad(f_one))(w)
    assert np.all(np.isfinite(np.asarray(g_all)))
    np.testing.assert_allclose(np.asarray(g_all), np.asarray(g_one), atol=1e-11)


def test_slerp_gradient_on_the_short_series_matches_kernel():
    """Small weights (every ``|w r| ≤ 1/2``: the 8-term series and its derivative's 7 terms): the
    batched blend's gradient equals the kernel's, zero weights included."""
    rng = np.random.default_rng(6)
    basis = decompose(random_mappings(rng, 3, 5))
    w = jnp.asarray(rng.uniform(0, 0.3, size=(5, 3))).at[0].set(0.0)
    c = jnp.asarray(rng.normal(size=(5, 3, 3)))
    f_all = lambda w: jnp.sum(blend_every(basis.rot_log, basis.stretch_log, basis.g, w) * c)  # noqa: E731
    one = jax.vmap(lambda r, s, g, ww: blend_one(r, s, g, ww), in_axes=(1, 1, 1, 0))
    f_one = lambda w: jnp.sum(one(basis.rot_log, basis.stretch_log, basis.g, w) * c)  # noqa: E731
    g_all, g_one = jax.jit(jax.grad(f_all))(w), jax.jit(jax.grad(f_one))(w)
    np.testing.assert_allclose(np.asarray(g_all), np.asarray(g_one), atol=1e-12)


def test_component_sym_exp_derivative():
    """The batched exp's written-out derivative (the Fréchet derivative of the Padé approximant and its
    squarings) against the one-matrix kernel's derivative (autodiff of its Taylor loop) and against
    central differences, forward and reverse mode, at the points that matter: zero, a repeated
    eigenvalue (a multiple of the identity, and two equal of three), a reflection-like negative
    eigenvalue, tiny norms and norms that need several squarings."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(24, 3, 3)) * np.logspace(-10, 1.1, 24)[:, None, None]
    a = a + np.swapaxes(a, 1, 2)
    a[0] = 0.0
    a[1] = 0.3 * np.eye(3)
    a[2] = np.diag([0.7, 0.7, -1.5])
    a = jnp.asarray(a)
    da = rng.normal(size=a.shape)
    da = jnp.asarray(da + np.swapaxes(da, 1, 2))

    def batched(x):
        return soa.join(_sym_exp_soa(tuple(x[:, i, j] for i, j in _SYM)))

    got_val, got = jax.jvp(batched, (a,), (da,))
    _, want = jax.jvp(jax.vmap(sym_exp), (a,), (da,))
    scale = np.maximum(1.0, np.abs(np.asarray(want)).max(axis=(1, 2)))[:, None, None]
    np.testing.assert_allclose(np.asarray(got) / scale, np.asarray(want) / scale, atol=1e-12)
    h = 1e-6
    fd = (batched(a + h * da) - batched(a - h * da)) / (2 * h)
    np.testing.assert_allclose(np.asarray(got) / scale, np.asarray(fd) / scale, atol=1e-7)
    # reverse mode: ⟨ct, J da⟩ = ⟨Jᵀ ct, da⟩ (the cotangent read on the symmetric input)
    ct = jnp.asarray(rng.normal(size=a.shape))
    _, vjp = jax.vjp(batched, a)
    (back,) = vjp(ct)
    lhs, rhs = float(jnp.sum(ct * got)), float(jnp.sum(back * da))
    assert abs(lhs - rhs) <= 1e-12 * abs(lhs)
    assert np.all(np.isfinite(np.asarray(back))) and np.all(np.isfinite(np.asarray(got_val)))


def test_component_sym_exp_equals_sym_exp():
    """The blend's batched exp (component arrays, squarings shared by the batch) equals the one-matrix
    kernel, from 0 to norms that need several squarings."""
    rng = np.random.default_rng(2)
    a = rng.normal(size=(50, 3, 3)) * np.logspace(-12, 1.2, 50)[:, None, None]
    a = jnp.asarray(a + np.swapaxes(a, 1, 2))
    a = a.at[0].set(0.0)
    got = soa.join(_sym_exp_soa(tuple(a[:, i, j] for i, j in _SYM)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.vmap(sym_exp)(a)), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("blend", ["slerp", "log", "linear"])
@pytest.mark.slow
def test_blended_rhs_equals_the_matrix_path(blend):
    """The pipeline's right-hand side (component arrays, one input at a time) equals blend → 3×3
    products → ``rhs`` on ``(K, T, 3, 3)`` arrays, including a collapsed input triangle (zero third
    frame column, no NaN) and zero coefficients (identity mappings)."""
    from ctjax._demo.facegen import make_source_rig
    from ctjax._geometry.gradients import (
        deformation_gradient_components,
        deformation_gradients,
    )
    from ctjax._linalg.soa import join, split
    from ctjax._pipelines.ct import blended_rhs, cached_topology
    from ctjax._solve.system import PoissonSystem

    rng = np.random.default_rng(3)
    face = make_source_rig(resolution="coarse")
    rest, tris = jnp.asarray(face.rest), np.asarray(face.triangles)
    n_v, n_t, m, r = rest.shape[0], tris.shape[0], 3, 5
    system = PoissonSystem.assemble(rest, cached_topology(tris, n_v))
    rough = rest[None] + 0.05 * jnp.asarray(rng.normal(size=(m, n_v, 3)))
    fine = rough + 0.05 * jnp.asarray(rng.normal(size=(m, n_v, 3)))
    from ctjax._stages.mapping import decompose, mappings
    basis = decompose(mappings(rough, fine, jnp.asarray(tris)))
    regions = jnp.asarray(rng.integers(0, r, n_t))
    coef = rng.uniform(0, 1, (4, r, m))
    coef[1] = 0.0
    inputs = np.array(rest[None] + 0.05 * jnp.asarray(rng.normal(size=(4, n_v, 3))))
    inputs[2, tris[0]] = inputs[2, tris[0, 0]]  # triangle 0 collapsed to a point in input 2
    inputs, coef = jnp.asarray(inputs), jnp.asarray(coef)
    got = blended_rhs(system, basis, regions, coef, inputs, blend)
    g = blend_every(basis.rot_log, basis.stretch_log, basis.g, coef[:, regions, :], blend)
    t_in = deformation_gradients(system.rest_inv, inputs, jnp.asarray(tris))
    np.testing.assert_allclose(np.asarray(join(deformation_gradient_components(split(system.rest_inv), inputs,
                                                                                jnp.asarray(tris)))),
                               np.asarray(t_in), rtol=0, atol=1e-13)
    want = system.rhs(g @ t_in)
    assert np.all(np.isfinite(np.asarray(got)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12 * float(jnp.abs(want).max()))
