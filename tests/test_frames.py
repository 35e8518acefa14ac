"""Deformation gradients (ctjax/_gradients.py) and mappings G = E_F E_R⁻¹ (ctjax/_mapping.py).

The fourth-vertex convention (docs/method.md §1: v4 = v1 + n / sqrt|n|) decides which maps are reproduced
exactly. For x ↦ A x + t the deformed edges are A e1, A e2, but the deformed fourth edge is built from the
*deformed* normal n' = (A e1) × (A e2) = cof(A) n, cof(A) = det(A) A⁻ᵀ, so

    T e1 = A e1,   T e2 = A e2,   T n̂ = cof(A) n̂ / sqrt|cof(A) n̂|      (n̂ = n / |n|).

T = A exactly when A is a similarity (rotation × uniform scale s > 0: cof(A) n̂ = s² Q n̂); for a general
A only the in-plane part is A's, and the normal goes to the deformed normal, scaled by |cof(A) n̂|^(1/2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ctjax  # noqa: F401  (float64 before anything touches JAX)
from ctjax._geometry.gradients import (
    deformation_gradients,
    frames,
    rest_inverse,
    triangle_frame,
)
from ctjax._linalg.mat3 import det3, inv3
from ctjax._stages.mapping import mapping_one

EPS = np.finfo(np.float64).eps

# ---------------------------------------------------------------- helpers (tests/_jac.py)

from _jac import _TRANSFORMS, _ad, check_jacobians, vm  # noqa: E402,F401  (shared with the other kernel tests)


def random_mesh(seed, n=7):
    """A jittered, bumpy, randomly rotated grid patch: n² vertices, 2(n−1)² well-shaped triangles."""
    rng = np.random.default_rng(seed)
    u = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(u, u, indexing="xy")
    pts = np.stack([x, y, 0.4 * np.sin(2 * x) * np.cos(y)], -1).reshape(-1, 3)
    pts[:, :2] += rng.uniform(-0.08, 0.08, size=(n * n, 2))
    pts = pts @ Rotation.random(random_state=seed).as_matrix().T + rng.normal(size=3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return pts, tris.astype(np.int32)


def frame_reference(v):
    """NumPy transcription of docs/method.md §1 for a batch of triangles ``(B, 3, 3)``."""
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    n = np.cross(e1, e2)
    v4 = v[:, 0] + n / np.sqrt(np.linalg.norm(n, axis=1))[:, None]
    return np.stack([e1, e2, v4 - v[:, 0]], axis=2)


def cofactor(a):
    return np.linalg.det(a) * np.linalg.inv(a).T


# ---------------------------------------------------------------- frames


def test_triangle_frame_matches_method():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(64, 3, 3)) * np.exp(rng.uniform(-3, 3, size=(64, 1, 1)))  # sizes 0.05 .. 20
    e = np.asarray(vm(triangle_frame)(jnp.asarray(v)))
    np.testing.assert_allclose(e, frame_reference(v), rtol=1e-13, atol=0)
    n = np.cross(e[:, :, 0], e[:, :, 1])
    c3 = e[:, :, 2]
    np.testing.assert_allclose(np.einsum("bi,bi->b", c3, e[:, :, 0]), 0, atol=1e-13 * np.abs(e).max() ** 2)
    np.testing.assert_allclose(np.einsum("bi,bi->b", c3, e[:, :, 1]), 0, atol=1e-13 * np.abs(e).max() ** 2)
    np.testing.assert_allclose(np.linalg.norm(c3, axis=1) ** 2, np.linalg.norm(n, axis=1), rtol=1e-13)
    # det E = |n|^(3/2) > 0: right-handed for every non-degenerate triangle
    d = np.asarray(vm(det3)(jnp.asarray(e)))
    np.testing.assert_allclose(d, np.linalg.norm(n, axis=1) ** 1.5, rtol=1e-12)
    np.testing.assert_allclose(d, np.linalg.det(e), rtol=1e-12)


def test_inv3_and_det3_match_numpy():
    """inv3 is the adjugate over the determinant: accurate to eps·cond for well-shaped frames, but its
    forward error is bounded by ~eps·σ1²/(σ2σ3) (cofactors computed with cancellation), not eps·σ1/σ3
    like LAPACK's: up to ~4000·eps·cond measured when two singular values are small."""
    rng = np.random.default_rng(1)
    q = Rotation.random(60, random_state=2).as_matrix()
    p = Rotation.random(60, random_state=3).as_matrix()
    sv = np.exp(rng.uniform(-7, 7, size=(60, 3)))  # condition numbers up to ~1e6
    a = np.concatenate([rng.normal(size=(40, 3, 3)), np.einsum("nij,nj,nkj->nik", q, sv, p)])
    inv = np.asarray(vm(inv3)(jnp.asarray(a)))
    ref = np.linalg.inv(a)
    s = np.linalg.svd(a, compute_uv=False)  # descending
    adj_bound = s[:, 0] ** 2 / (s[:, 1] * s[:, 2])
    for i in range(len(a)):
        tol = 4 * EPS * adj_bound[i] * np.abs(ref[i]).max()
        np.testing.assert_allclose(inv[i], ref[i], rtol=0, atol=tol, err_msg=f"sv={s[i]}")
    d = np.asarray(vm(det3)(jnp.asarray(a)))
    assert (np.abs(d - np.linalg.det(a)) <= 4 * EPS * adj_bound * np.abs(np.linalg.det(a)) + 0.0).all()
    assert np.array_equal(inv3(jnp.eye(3)), np.eye(3))
    # the frames of a real mesh are well conditioned: inv3 is as good as LAPACK there
    rest, tris = random_mesh(3)
    e = np.asarray(frames(jnp.asarray(rest), jnp.asarray(tris)))
    np.testing.assert_allclose(vm(inv3)(jnp.asarray(e)), np.linalg.inv(e), rtol=1e-13, atol=1e-13)


def test_frames_batch_and_rest_inverse():
    rest, tris = random_mesh(4)
    rng = np.random.default_rng(4)
    shapes = rest + 0.05 * rng.normal(size=(3,) + rest.shape)
    e = np.asarray(frames(jnp.asarray(rest), jnp.asarray(tris)))
    assert e.shape == (len(tris), 3, 3)
    np.testing.assert_allclose(e, frame_reference(rest[tris]), rtol=1e-13, atol=1e-15)
    eb = np.asarray(frames(jnp.asarray(shapes), jnp.asarray(tris)))
    assert eb.shape == (3, len(tris), 3, 3)
    for k in range(3):
        np.testing.assert_allclose(eb[k], frame_reference(shapes[k][tris]), rtol=1e-13, atol=1e-15)
    ri = np.asarray(rest_inverse(jnp.asarray(rest), jnp.asarray(tris)))
    np.testing.assert_allclose(ri @ e, np.broadcast_to(np.eye(3), e.shape), atol=1e-13)
    # the gradient from the rest mesh to itself is the identity, for one mesh and for a batch
    t0 = np.asarray(deformation_gradients(jnp.asarray(ri), jnp.asarray(rest), jnp.asarray(tris)))
    np.testing.assert_allclose(t0, np.broadcast_to(np.eye(3), t0.shape), atol=1e-13)
    tb = np.asarray(deformation_gradients(jnp.asarray(ri), jnp.asarray(shapes), jnp.asarray(tris)))
    np.testing.assert_allclose(tb, eb @ ri, atol=1e-14)


# ---------------------------------------------------------------- affine maps and the fourth vertex


def test_similarities_are_reproduced_exactly():
    """x ↦ s Q x + t (rotation × uniform scale, any translation): T = s Q on every triangle."""
    rest, tris = random_mesh(5)
    ri = rest_inverse(jnp.asarray(rest), jnp.asarray(tris))
    rng = np.random.default_rng(5)
    qs = Rotation.random(6, random_state=6).as_matrix()
    qs[0] = np.eye(3)
    qs[1] = np.diag([1.0, -1.0, -1.0])  # half turn
    scales = np.array([1.0, 0.5, 3.0, 1e-3, 1e3, 1.7])
    a = scales[:, None, None] * qs
    posed = np.einsum("kij,vj->kvi", a, rest) + rng.normal(size=(6, 1, 3)) * 10
    t = np.asarray(deformation_gradients(ri, jnp.asarray(posed), jnp.asarray(tris)))
    edge = np.linalg.norm(rest[tris[:, 1]] - rest[tris[:, 0]], axis=1).min()
    for k in range(6):
        # edges are differences of translated positions: rounding eps·|x| on edges of length s·edge
        tol = 1e-13 * scales[k] + 20 * EPS * np.abs(posed[k]).max() / edge
        np.testing.assert_allclose(t[k], np.broadcast_to(a[k], t[k].shape), rtol=0, atol=tol,
                                   err_msg=f"similarity {k}")


def test_general_affine_maps_reproduce_the_in_plane_part():
    """For a general A (det A > 0) T agrees with A on the triangle's plane, and sends the unit normal to
    cof(A) n̂ / sqrt|cof(A) n̂| (the deformed normal), not to A n̂: T ≠ A for a shear or a non-uniform scale."""
    rest, tris = random_mesh(7)
    ri = rest_inverse(jnp.asarray(rest), jnp.asarray(tris))
    rng = np.random.default_rng(7)
    maps = [np.array([[1.0, 0.6, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # shear
            np.diag([2.0, 0.5, 1.5]),  # non-uniform scale
            rng.normal(size=(3, 3))]
    if np.linalg.det(maps[2]) < 0:
        maps[2][:, 0] *= -1
    v = rest[tris]
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    nhat = np.cross(e1, e2)
    nhat /= np.linalg.norm(nhat, axis=1, keepdims=True)
    for k, a in enumerate(maps):
        posed = rest @ a.T + rng.normal(size=3)
        t = np.asarray(deformation_gradients(ri, jnp.asarray(posed), jnp.asarray(tris)))
        np.testing.assert_allclose(np.einsum("tij,tj->ti", t, e1), e1 @ a.T, atol=1e-12, err_msg=f"map {k}")
        np.testing.assert_allclose(np.einsum("tij,tj->ti", t, e2), e2 @ a.T, atol=1e-12, err_msg=f"map {k}")
        cn = nhat @ cofactor(a).T
        expect = cn / np.sqrt(np.linalg.norm(cn, axis=1, keepdims=True))
        np.testing.assert_allclose(np.einsum("tij,tj->ti", t, nhat), expect, atol=1e-12, err_msg=f"map {k}")
        assert (np.linalg.det(t) > 0).all()
        assert np.abs(t - a).max() > 1e-2, "T = A for a non-similarity: the fourth vertex is not n/sqrt|n|"


def test_gradients_are_invariant_to_uniform_scaling_of_rest_and_pose():
    """Scaling rest and posed meshes by c leaves T unchanged: the fourth edge n/sqrt|n| scales like the
    others (n/|n| or n would not)."""
    rest, tris = random_mesh(8)
    rng = np.random.default_rng(8)
    posed = rest + 0.1 * rng.normal(size=rest.shape)
    t1 = deformation_gradients(rest_inverse(jnp.asarray(rest), jnp.asarray(tris)), jnp.asarray(posed),
                               jnp.asarray(tris))
    for c in [1e-3, 7.0]:
        tc = deformation_gradients(rest_inverse(jnp.asarray(c * rest), jnp.asarray(tris)), jnp.asarray(c * posed),
                                   jnp.asarray(tris))
        np.testing.assert_allclose(tc, t1, rtol=0, atol=1e-10)


# ---------------------------------------------------------------- degenerate triangles


def frame_loss(v):
    e = triangle_frame(v)
    return jnp.sum(e * e) + jnp.sum(e)


def frame_derivatives(v):
    """The frame, jax.grad of a loss on it, jacfwd of that loss and jacrev of the frame (one compile)."""
    return triangle_frame(v), jax.grad(frame_loss)(v), jax.jacfwd(frame_loss)(v), jax.jacrev(triangle_frame)(v)


ZERO_AREA = np.stack([
    [[0.0, 0, 0], [1, 1, 1], [2, 2, 2]],  # collinear, cross product exactly 0
    [[0.3, 0.2, 0.1], [0.3, 0.2, 0.1], [0.3, 0.2, 0.1]],  # all three vertices coincide
    [[0.0, 0, 0], [1, 0, 0], [1, 0, 0]],  # two coincide
    [[0.1, 0.2, 0.3], [0.2, 0.4, 0.6], [0.3, 0.6, 0.9]],  # collinear up to rounding (|n| ~ 1e-17)
])
TINY_SCALES = np.array([1.0, 1e-10, 1e-30, 1e-60, 1e-62, 1e-65, 1e-70, 1e-75, 1e-77, 1e-80, 1e-160])
UNIT = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
DEGENERATE = np.concatenate([ZERO_AREA, UNIT[None] * TINY_SCALES[:, None, None]])  # one batch, one compile


def test_zero_area_triangle_gives_finite_frame_and_gradient():
    e, g_rev, g_fwd, j_rev = (np.asarray(a)[:len(ZERO_AREA)] for a in vm(frame_derivatives)(jnp.asarray(DEGENERATE)))
    tris = ZERO_AREA
    assert np.isfinite(e).all()
    np.testing.assert_array_equal(e[:3, :, 2], 0.0)  # the fourth edge vanishes
    np.testing.assert_array_equal(e[:, :, 0], tris[:, 1] - tris[:, 0])
    np.testing.assert_array_equal(e[:, :, 1], tris[:, 2] - tris[:, 0])
    assert np.abs(e[3, :, 2]).max() < 1e-8  # n / sqrt|n| with |n| ~ 1e-17
    assert np.isfinite(g_rev).all() and np.isfinite(g_fwd).all() and np.isfinite(j_rev).all()
    np.testing.assert_allclose(g_rev[:3], g_fwd[:3], atol=1e-12)
    # and through a whole mesh with one collapsed triangle: the gradient of a loss on T is finite
    rest, t = random_mesh(9)
    ri = rest_inverse(jnp.asarray(rest), jnp.asarray(t))
    posed = rest.copy()
    posed[t[0, 1]] = posed[t[0, 0]]  # collapse triangle 0 in the posed shape

    def loss(x):
        return jnp.sum(deformation_gradients(ri, x, jnp.asarray(t)) ** 2)

    g = jax.jit(jax.grad(loss))(jnp.asarray(posed))
    assert np.isfinite(np.asarray(g)).all()


def test_frame_gradients_finite_on_tiny_triangles():
    """Regression (fixed in triangle_frame): with ``(n·n) ** -0.25`` the derivative was formed as
    ``(n·n) ** -1.25``, inf for n·n below ~1e-247, so triangles of size 1e-62 .. 1e-75 had inf/NaN
    gradients (in float32 the band is n·n < 1e-31: edges of ~1e-8, rounding noise on a collapsed triangle)."""
    out = [np.asarray(a)[len(ZERO_AREA):] for a in vm(frame_derivatives)(jnp.asarray(DEGENERATE))]
    for a, what in zip(out, ["frame", "grad", "jacfwd", "jacrev"]):
        bad = ~np.isfinite(a.reshape(len(TINY_SCALES), -1)).all(axis=1)
        assert not bad.any(), f"{what} not finite at scales {TINY_SCALES[bad]}"


def test_frame_and_mapping_jacobians():
    rng = np.random.default_rng(10)
    v = rng.normal(size=(8, 3, 3))
    v[0] = [[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]
    v[1] = [[0.0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0]]  # small, not degenerate
    check_jacobians(triangle_frame, v)
    # G = E_F E_R⁻¹ w.r.t. the fine and the rough frame (identity mapping included)
    er = np.asarray(vm(triangle_frame)(jnp.asarray(v)))
    ef = er + 0.1 * rng.normal(size=er.shape)
    ef[0] = er[0]
    check_jacobians(mapping_flat, np.concatenate([er.reshape(-1, 9), ef.reshape(-1, 9)], axis=1))


def mapping_flat(x):
    """``x = [E_R (9), E_F (9)]`` ↦ ``G = E_F E_R⁻¹``: both Jacobians in one check."""
    return mapping_one(x[:9].reshape(3, 3), x[9:].reshape(3, 3)).ravel()


def test_mapping_one():
    rng = np.random.default_rng(11)
    er = rng.normal(size=(20, 3, 3)) + 2 * np.eye(3)
    ef = rng.normal(size=(20, 3, 3)) + 2 * np.eye(3)
    g = np.asarray(vm(mapping_one)(jnp.asarray(er), jnp.asarray(ef)))
    np.testing.assert_allclose(g @ er, ef, atol=1e-12 * np.abs(ef).max() * np.linalg.cond(er).max())
    gi = np.asarray(vm(mapping_one)(jnp.asarray(er), jnp.asarray(er)))
    np.testing.assert_allclose(gi, np.broadcast_to(np.eye(3), gi.shape), atol=1e-13)
    # the rest frame cancels: T_F T_R⁻¹ = E_F E_R⁻¹ for any rest frame E0
    e0 = rng.normal(size=(20, 3, 3)) + 2 * np.eye(3)
    tf, tr = ef @ np.linalg.inv(e0), er @ np.linalg.inv(e0)
    np.testing.assert_allclose(g, tf @ np.linalg.inv(tr), rtol=0, atol=1e-10)


@pytest.mark.parametrize("slots", [1, 7, 60])  # 60 > _UNROLL_MAX: the single-gather fallback
@pytest.mark.parametrize("weighted", [False, True])
def test_gather_sum_equals_the_dense_gather_and_differentiates(slots, weighted):
    from ctjax._solve.topology import _UNROLL_MAX, gather_sum

    assert (slots > _UNROLL_MAX) == (slots == 60)
    rng = np.random.default_rng(slots)
    values = jnp.asarray(rng.normal(size=(40, 5)))
    index = jnp.asarray(rng.integers(0, 40, size=(30, slots)), jnp.int32)
    weights = jnp.asarray(rng.normal(size=(30, slots))) if weighted else None
    want = jnp.sum((1.0 if weights is None else weights[:, :, None]) * values[index], axis=1)
    np.testing.assert_allclose(gather_sum(values, index, weights), want, rtol=1e-13, atol=1e-13)
    # the adjoint is a scatter-add: check it against the explicit one
    cot = jnp.asarray(rng.normal(size=(30, 5)))
    g = jax.grad(lambda v: jnp.sum(cot * gather_sum(v, index, weights)))(values)
    w = np.ones((30, slots)) if weights is None else np.asarray(weights)
    ref = np.zeros((40, 5))
    np.add.at(ref, np.asarray(index).reshape(-1), (w[:, :, None] * np.asarray(cot)[:, None, :]).reshape(-1, 5))
    np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-12)
