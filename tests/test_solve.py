"""The direct vertex solve (qdldl ``LDLᵀ`` on the host) against a dense solve of the same system:
single-anchor inputs (the gauge shortcut), several multi-anchor patterns in one batch, a pattern met
again after another one, the factors kept for patterns that recur (and not for a batch solved once,
nor by a single gradient's adjoint solve), and a pool too small for the batch (still exact; all but one
pattern kept for the next call)."""

from __future__ import annotations

import hashlib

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


def assert_dense_solution(x, lmat: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """Each solved column ``x[k]`` equals the dense solve of ``(L + diag(a[k])) x = b[k]``."""
    for k in range(len(x)):
        want = np.linalg.solve(lmat + np.diag(a[k]), b[k])
        np.testing.assert_allclose(np.asarray(x[k]), want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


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
    for round_ in range(3):
        x, info = _direct.solve_direct(system, jnp.asarray(a), jnp.asarray(b))
        assert_dense_solution(x, lmat, a, b)
        assert float(np.max(info.residual)) < 1e-10
    # first call: the gauge, then each pattern once in the workspace (a new one, refactorised twice in
    # place); second call: each pattern recurs, so it gets a factor of its own; third: nothing
    assert [c is None for c in calls] == [True, True, False, False, True, True, True]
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
    """Five patterns through a pool of two factors, three calls: every solve still equals the dense
    one; the second call keeps two (the others refactorise the evicted slot in place), the third finds
    the first pattern kept (the slot rule keeps all but one of a cycling batch) and builds nothing."""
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
    host = (np.asarray(v) for v in (system.diag, system.offdiag, system.topology.neighbours))
    _direct._host_solve(*host, a[:1], b[:1])  # one factor, to size the pool
    f = list(_direct._FACTOR_CACHE.values())[-1]
    monkeypatch.setattr(_direct, "POOL_BYTES", 2 * f._work.nbytes)
    f._seen.clear()
    calls = count_factorisations(monkeypatch)
    for round_ in range(3):
        x, _ = _direct.solve_direct(system, jnp.asarray(a), jnp.asarray(b))
        assert_dense_solution(x, lmat, a, b)
    assert len(f._pool) == 2
    assert [c is None for c in calls] == [False] * 5 + [True, True, False, False, False] + [False] * 4
    assert hashlib.blake2b(a[0].tobytes(), digest_size=16).digest() in f._pool


def test_the_adjoint_solve_keeps_no_factor_and_a_loop_factorises_once(monkeypatch):
    """Gradients through the direct solve: the first one refactorises each pattern in the workspace for
    its forward and its adjoint solve (as a single gradient needs); the next forward meets them again
    and keeps a factor of each, which its adjoint solve reuses; a third gradient factorises nothing."""
    rest, tris = grid_mesh(6)
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(tris, len(rest)))
    n_v = len(rest)
    rng = np.random.default_rng(2)
    a = np.zeros((3, n_v))
    for k in range(3):
        a[k, rng.choice(n_v, 3 + k, replace=False)] = 1.0
    c = jnp.asarray(rng.normal(size=(3, n_v, 3)))
    lmat = dense_matrix(system)
    _direct._FACTOR_CACHE.clear()
    calls = count_factorisations(monkeypatch)
    loss = jax.jit(jax.value_and_grad(lambda bb: jnp.sum(c * _direct.solve_direct(system, jnp.asarray(a), bb)[0] ** 2)))
    bb = jnp.asarray(rng.normal(size=(3, n_v, 3)))
    for round_ in range(3):
        _, g = loss(bb)
        for k in range(3):
            m = lmat + np.diag(a[k])
            want = np.linalg.solve(m, 2 * np.asarray(c[k]) * np.linalg.solve(m, np.asarray(bb[k])))
            np.testing.assert_allclose(np.asarray(g[k]), want, rtol=1e-9, atol=1e-10 * np.abs(want).max())
    assert [r is None for r in calls] == [True] + [False] * 5 + [True] * 3
