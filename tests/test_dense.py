"""``ctjax._linalg.dense``: small dense solves in XLA operations and one-matrix-at-a-time LAPACK inverses,
which keep jaxlib's batched LAPACK kernels from deadlocking XLA's CPU thread pool."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

import ctjax  # noqa: F401  (float64)
from ctjax._linalg import dense as dense
from ctjax._stages import coefficients as coef


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])  # up to 8 written out, 12: the loop form
def test_lu_solve_matches_numpy_and_needs_pivoting(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, n))
    if n > 1:
        a[0, 0] = 0.0  # no elimination without a row exchange survives this
        a[1, 1] = 1e-14
    b = rng.normal(size=n)
    lu, perm = dense.lu_factor(jnp.asarray(a))
    assert np.allclose(np.asarray(a)[np.asarray(perm)],
                       (np.tril(np.asarray(lu), -1) + np.eye(n)) @ np.triu(np.asarray(lu)), atol=1e-12)
    x = dense.lu_solve(lu, perm, jnp.asarray(b))
    xt = dense.lu_solve(lu, perm, jnp.asarray(b), transpose=True)
    cond = np.linalg.cond(a)
    assert np.allclose(x, np.linalg.solve(a, b), rtol=0, atol=1e-13 * cond)
    assert np.allclose(xt, np.linalg.solve(a.T, b), rtol=0, atol=1e-13 * cond)


@pytest.mark.parametrize("transpose", [False, True])
def test_lu_solve_takes_a_batch_in_its_written_out_range(transpose):
    """``(B, N, N)`` factors and ``(B, N)`` right-hand sides in one call equal the per-system solves
    (``vmap``) bit for bit, and NumPy's solve."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 5, 5))
    b = rng.normal(size=(6, 5))
    lu, perm = jax.vmap(dense.lu_factor)(jnp.asarray(a))
    x = np.asarray(dense.lu_solve(lu, perm, jnp.asarray(b), transpose=transpose))
    one = jax.vmap(lambda f, p, c: dense.lu_solve(f, p, c, transpose=transpose))(lu, perm, jnp.asarray(b))
    np.testing.assert_array_equal(x, np.asarray(one))
    ref = np.linalg.solve(np.swapaxes(a, 1, 2) if transpose else a, b[..., None])[..., 0]
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-13 * max(np.linalg.cond(m) for m in a))


@pytest.mark.slow
def test_solve_vmaps_and_differentiates():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 4, 4)) + 4 * np.eye(4)
    b = rng.normal(size=(7, 4))
    x = jax.jit(jax.vmap(dense.solve))(jnp.asarray(a), jnp.asarray(b))
    assert np.allclose(x, np.linalg.solve(a, b[..., None])[..., 0], atol=1e-13)
    f = lambda aa: jnp.sum(dense.solve(aa, jnp.asarray(b[0])) ** 2)  # noqa: E731
    g = jax.grad(f)(jnp.asarray(a[0]))
    e = np.zeros((4, 4))
    e[1, 2] = 1e-6
    fd = (f(jnp.asarray(a[0] + e)) - f(jnp.asarray(a[0] - e))) / 2e-6
    assert abs(float(g[1, 2]) - float(fd)) < 1e-7 * (1 + abs(float(fd)))


def test_plain_lu_is_a_lineax_solver_with_transpose():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 5))
    b = rng.normal(size=5)
    op = lx.MatrixLinearOperator(jnp.asarray(a))
    sol = lx.linear_solve(op, jnp.asarray(b), solver=dense.PlainLU())
    assert np.allclose(sol.value, np.linalg.solve(a, b), atol=1e-12)
    # reverse mode through linear_solve uses the solver's transpose: compare with lineax's own LU
    f = lambda bb, s: jnp.sum(jnp.sin(lx.linear_solve(op, bb, solver=s).value))  # noqa: E731
    g_plain = jax.grad(f)(jnp.asarray(b), dense.PlainLU())
    g_lu = jax.grad(f)(jnp.asarray(b), lx.LU())
    assert np.allclose(g_plain, g_lu, atol=1e-12)


def test_inv_each_inverts_and_calls_lapack_one_matrix_at_a_time():
    rng = np.random.default_rng(2)
    m = rng.normal(size=(3, 6, 9, 9))
    m = m @ np.swapaxes(m, -1, -2) + np.eye(9)
    fn = jax.jit(jax.vmap(dense.inv_each))
    assert np.allclose(fn(jnp.asarray(m)), np.linalg.inv(m), atol=1e-12)
    text = fn.lower(jnp.asarray(m)).as_text()
    calls = [ln for ln in text.splitlines() if "lapack_dgetrf_ffi" in ln and "custom_call" in ln]
    assert calls, "expected a LAPACK getrf call"
    for ln in calls:  # every getrf operand is one 9x9 matrix: nothing for jaxlib to split over its pool
        operand_types = re.findall(r"tensor<([0-9x]+)xf64>", ln)
        assert operand_types and all(t == "9x9" for t in operand_types), ln


@pytest.mark.slow
def test_box_least_squares_has_no_lapack_call_and_matches_lineax_lu(monkeypatch):
    rng = np.random.default_rng(3)
    b = rng.normal(size=(5, 4, 40))
    h = jnp.asarray(np.einsum("rmi,rni->rmn", b, b))
    g = jnp.asarray(rng.normal(size=(6, 5, 4)) * 3)
    fn = lambda hh, gg: coef.region_coefficients(hh, gg, (0.0, 1.0))  # noqa: E731
    text = jax.jit(fn).lower(h, g).as_text()
    assert "lapack" not in text
    loss = lambda hh, gg: jnp.sum(fn(hh, gg) ** 2 * jnp.arange(1.0, 5.0)[None, None])  # noqa: E731
    w, grads = fn(h, g), jax.grad(loss, argnums=(0, 1))(h, g)
    monkeypatch.setattr(coef.dense, "PlainLU", lx.LU)
    monkeypatch.setattr(coef.dense, "solve", jnp.linalg.solve)
    w_lu, grads_lu = fn(h, g), jax.grad(loss, argnums=(0, 1))(h, g)
    assert np.allclose(w, w_lu, atol=1e-12)
    assert np.any((np.asarray(w) == 0) | (np.asarray(w) == 1)) and np.any((w > 0) & (w < 1))  # both kinds
    for a, b_ in zip(grads, grads_lu):
        assert np.allclose(a, b_, atol=1e-10)


@pytest.mark.parametrize("spectrum", ["random", (1.0, 1.0, 1.0), (1.0, 1.0, 2.0), (1e-4, 1.0, 1e4),
                                      (1.0, 1.0 + 1e-12, 3.0)])
def test_eigh3_decomposes_at_ties_and_spreads(spectrum):
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(500, 3, 3)))
    if spectrum == "random":
        a = rng.normal(size=(500, 3, 3))
        s = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)
    else:
        s = np.einsum("nij,j,nkj->nik", q, np.asarray(spectrum), q)
    lam, u = jax.jit(jax.vmap(dense.eigh3))(jnp.asarray(s))
    lam, u = np.asarray(lam), np.asarray(u)
    scale = np.abs(s).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(np.einsum("nij,nj,nkj->nik", u, lam, u) - s) <= 1e-13 * scale)
    assert np.allclose(np.einsum("nji,njk->nik", u, u), np.eye(3), atol=1e-13)
    assert np.all(np.abs(np.sort(lam, 1) - np.linalg.eigvalsh(s)) <= 1e-13 * scale[:, :, 0])


def test_eigh3_is_exact_on_diagonal_matrices_and_has_no_lapack_call():
    d = jnp.diag(jnp.array([3.0, 1.0, 2.0]))
    lam, u = dense.eigh3(d)
    assert np.array_equal(np.asarray(lam), [3.0, 1.0, 2.0]) and np.array_equal(np.asarray(u), np.eye(3))
    assert "lapack" not in jax.jit(jax.vmap(dense.eigh3)).lower(jnp.zeros((4, 3, 3))).as_text()
