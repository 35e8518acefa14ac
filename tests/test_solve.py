"""The direct vertex solve (qdldl ``LDLᵀ`` on the host) against a dense solve of the same system:
single-anchor inputs (the gauge shortcut), several multi-anchor patterns in one batch (one
factorisation redone in place per pattern), and a pattern met again after another one."""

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


def test_direct_solve_equals_dense_solve_for_every_anchor_pattern():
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
    x, info = _direct.solve_direct(system, jnp.asarray(a), jnp.asarray(b))
    for k in range(8):
        want = np.linalg.solve(lmat + np.diag(a[k]), b[k])
        np.testing.assert_allclose(np.asarray(x[k]), want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
    assert float(np.max(info.residual)) < 1e-10
    # the factorisations are kept to two per matrix (gauge + one workspace), however many patterns
    f = list(_direct._FACTOR_CACHE.values())[-1]
    assert f._gauge is not None and f._work is not None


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
