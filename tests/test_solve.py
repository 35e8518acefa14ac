"""The direct vertex solve (qdldl ``LDLᵀ`` on the host) against a dense solve of the same system:
single-anchor inputs (the gauge shortcut), several multi-anchor patterns in one batch, a pattern met
again after another one (its factor kept, not refactorised), the adjoint solve reusing the forward's
factors, and a pool too small for the batch (still exact; all but one pattern kept for the next call)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from conftest import grid_mesh

from ctjax._pipelines.ct import cached_topology
from ctjax._solve import direct as _direct
from ctjax._solve.system import PoissonSystem


def dense_matrix(system: PoissonSystem) -> np.ndarray:
    n_v = system.diag.shape[0]
    return np.stack([np.asarray(system.matvec(jnp.zeros(n_v), jnp.asarray(e))) for e in np.eye(n_v)], 1)


def test_direct_solve_equals_dense_solve_for_every_anchor_pattern(monkeypatch):
    rest, tris = grid_mesh(9)
    rng = np.random.default_rng(5)
    rest = rest + 0.05 * rng.normal(size=rest.shape)
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(tris, len(rest)))
    lmat = dense_matrix(system)
    n_v = len(rest)
    patterns = [rng.choice(n_v, k, replace=False) for k in (2, 7, 3)]
    masks = []
    for k in range(8):
        a = np.zeros(n_v)
        if k < 3:
            a[rng.integers(n_v)] = rng.uniform(0.5, 2.0)  # single anchors, each its own vertex and weight
        else:
            a[patterns[(k - 3) % 3]] = 1.5  # patterns 0, 1, 2, 0, 1: met again after another one
        masks.append(a)
    a = np.stack(masks)
    b = rng.normal(size=(8, n_v, 3))
    _direct._FACTOR_CACHE.clear()
    calls = count_factorisations(monkeypatch)
    for _ in range(2):  # the second call finds every factor kept
        x, info = _direct.solve_direct(system, jnp.asarray(a), jnp.asarray(b))
        for k in range(8):
            want = np.linalg.solve(lmat + np.diag(a[k]), b[k])
            np.testing.assert_allclose(np.asarray(x[k]), want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        assert float(np.max(info.residual)) < 1e-10
        assert len(calls) == 4  # the gauge and the 3 patterns, each once
    f = list(_direct._FACTOR_CACHE.values())[-1]
    assert f._gauge is not None and len(f._pool) == 3


def count_factorisations(monkeypatch) -> list:
    """Record every numeric factorisation the direct solve makes (its ``reuse`` argument: None for a
    new factor, else the workspace refactorised in place)."""
    calls = []
    real = _direct._factorise

    def counted(u, reuse=None):
        calls.append(reuse)
        return real(u, reuse)

    monkeypatch.setattr(_direct, "_factorise", counted)
    return calls


def test_a_pool_smaller_than_the_batch_stays_exact_and_keeps_all_but_one(monkeypatch):
    """Five patterns through a pool of two factors: every solve still equals the dense one; the
    second call finds the first pattern kept (the pool's slot rule) and refactorises the other four
    in place, never building a new factor."""
    rest, tris = grid_mesh(7)
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(tris, len(rest)))
    lmat = dense_matrix(system)
    n_v = len(rest)
    rng = np.random.default_rng(11)
    a = np.zeros((5, n_v))
    for k in range(5):
        a[k, rng.choice(n_v, 2 + k, replace=False)] = 1.0
    b = rng.normal(size=(5, n_v, 3))
    _direct._FACTOR_CACHE.clear()
    _direct._host_solve(*(np.asarray(v) for v in (system.diag, system.offdiag, system.topology.neighbours)),
                        a[:1], b[:1])  # one factor built, to size the pool
    f = list(_direct._FACTOR_CACHE.values())[-1]
    monkeypatch.setattr(_direct, "POOL_BYTES", 2 * f._pool[a[0].tobytes()][0].nbytes)
    f._pool.clear()
    calls = count_factorisations(monkeypatch)
    for round_ in range(2):
        x, _ = _direct.solve_direct(system, jnp.asarray(a), jnp.asarray(b))
        for k in range(5):
            want = np.linalg.solve(lmat + np.diag(a[k]), b[k])
            np.testing.assert_allclose(np.asarray(x[k]), want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        assert len(f._pool) == 2
    assert [c is None for c in calls] == [True, True, False, False, False] + [False] * 4
    assert a[0].tobytes() in f._pool


def test_the_adjoint_solve_reuses_the_forward_factors(monkeypatch):
    """A gradient through the direct solve: the cotangent solve has the forward's anchor patterns and
    factorises nothing more."""
    rest, tris = grid_mesh(6)
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(tris, len(rest)))
    n_v = len(rest)
    rng = np.random.default_rng(2)
    a = np.zeros((3, n_v))
    for k in range(3):
        a[k, rng.choice(n_v, 3 + k, replace=False)] = 1.0
    c = jnp.asarray(rng.normal(size=(3, n_v, 3)))
    _direct._FACTOR_CACHE.clear()
    calls = count_factorisations(monkeypatch)
    loss = lambda bb: jnp.sum(c * _direct.solve_direct(system, jnp.asarray(a), bb)[0] ** 2)  # noqa: E731
    g = jax.grad(loss)(jnp.asarray(rng.normal(size=(3, n_v, 3))))
    assert bool(jnp.all(jnp.isfinite(g)))
    assert len(calls) == 3


def test_direct_solve_gradient_is_the_transposed_solve():
    rest, tris = grid_mesh(6)
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(tris, len(rest)))
    n_v = len(rest)
    rng = np.random.default_rng(1)
    a = np.zeros((2, n_v))
    a[0, 3] = 1.0
    a[1, [0, 5, 9]] = 2.0
    c = jnp.asarray(rng.normal(size=(2, n_v, 3)))
    lmat = dense_matrix(system)
    loss = lambda bb: jnp.sum(c * _direct.solve_direct(system, jnp.asarray(a), bb)[0])  # noqa: E731
    g = jax.grad(loss)(jnp.asarray(rng.normal(size=(2, n_v, 3))))
    for k in range(2):
        np.testing.assert_allclose(np.asarray(g[k]), np.linalg.solve(lmat + np.diag(a[k]), np.asarray(c[k])),
                                   rtol=1e-9, atol=1e-10)
