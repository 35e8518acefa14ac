"""Blending the mappings of one triangle (ctjax/_blend.py, METHOD.md §5), and the decomposition that
feeds it (ctjax/_mapping.decompose_one).

- values against a SciPy reference of eq. 8–10 (rotation vectors composed with scipy's Rotation,
  scipy.linalg.expm for the stretch);
- the invariants of METHOD.md §5/§7: zero weights → identity, one-hot → G_m, det G > 0 for any weights
  in the box (hypothesis), "log" order independent, "slerp" not (but equal to "log" on a shared axis),
  and a constructed case where the linear baseline folds a triangle (det ≤ 0);
- Jacobians w.r.t. w, rot_log and stretch_log, three ways, at identity mappings, zero and one-hot
  weights, repeated eigenvalues, half turns and tiny angles; and a naive blend (sin-ratio slerp,
  eigh log/exp) that is NaN at exactly those points.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import ctjax  # noqa: F401  (float64 before anything touches JAX)
from ctjax._linalg.rotation import quat_to_matrix
from ctjax._stages.blend import BLENDS, blend_one
from ctjax._stages.mapping import decompose_one

MMAX = 5  # every blend below is evaluated with 5 mappings; fewer are padded with zero weights (exact)

# ---------------------------------------------------------------- helpers (tests/_jac.py)

from _blend import blend_every  # noqa: E402
from _jac import _TRANSFORMS, _ad, check_jacobians, vm  # noqa: E402,F401  (shared with the other kernel tests)


def rot(axis, angle):
    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()


def random_mappings(m, seed, stretch=0.4, near_pi=False):
    """``m`` mappings R·S, det > 0: random rotations (optionally within 1e-3 of a half turn) × random SPD."""
    rng = np.random.default_rng(seed)
    if near_pi:
        axes = rng.normal(size=(m, 3))
        r = Rotation.from_rotvec((np.pi - rng.uniform(0, 1e-3, m))[:, None] * axes
                                 / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    else:
        r = Rotation.random(m, random_state=seed).as_matrix()
    return r @ random_spd(m, seed, stretch)


def random_spd(m, seed, stretch=0.4):
    rng = np.random.default_rng(seed + 104729)
    q = Rotation.random(m, random_state=seed + 7919).as_matrix()
    lam = np.exp(stretch * rng.normal(size=(m, 3)))
    return np.einsum("mij,mj,mkj->mik", q, lam, q)


def decompose(g):
    """ctjax's decompose_one on ``m ≤ MMAX`` mappings (padded, so that one compile serves every m)."""
    g = np.asarray(g, float)
    m = len(g)
    gp = np.concatenate([g, np.broadcast_to(np.eye(3), (MMAX - m, 3, 3))])
    rl, sl = (np.asarray(a)[:m] for a in vm(decompose_one)(jnp.asarray(gp)))
    return rl, sl


def basis_of(g):
    """(rot_log, stretch_log, g) of mappings ``(m, 3, 3)``, padded to MMAX with identities (zero logs)."""
    g = np.asarray(g, float)
    pad = MMAX - len(g)
    rl, sl = decompose(g)
    rl = np.concatenate([rl, np.zeros((pad, 3))])
    sl = np.concatenate([sl, np.zeros((pad, 3, 3))])
    g = np.concatenate([g, np.broadcast_to(np.eye(3), (pad, 3, 3))])
    return rl, sl, g


def pad_w(w):
    w = np.asarray(w, float)
    return np.concatenate([w, np.zeros(MMAX - len(w))])


def blend3(rl, sl, g, w):
    """The three modes at once, ``(3, 3, 3)``: slerp, log, linear."""
    return jnp.stack([blend_one(rl, sl, g, w, b) for b in BLENDS])


def run_blend(rl, sl, g, w):
    """One blend, three modes, through one compiled function: returns ``(3, 3, 3)``."""
    return np.asarray(vm(blend3)(*(jnp.asarray(a)[None] for a in (rl, sl, g, w))))[0]


def reference_blend(rl, sl, g, w):
    """Eq. 8–10 in SciPy: R = Π_m Rot(2 w_m r_m) (m = 1 leftmost), S = expm(Σ w_m log S_m), and the
    order-free R = Rot(2 Σ w_m r_m) and linear I + Σ w_m (G_m − I). rot_log is the half-angle vector."""
    r_slerp = Rotation.identity()
    for m in range(len(w)):
        r_slerp = r_slerp * Rotation.from_rotvec(2 * w[m] * rl[m])
    r_log = Rotation.from_rotvec(2 * np.einsum("m,mi->i", w, rl))
    s = scipy.linalg.expm(np.einsum("m,mij->ij", w, sl))
    lin = np.eye(3) + np.einsum("m,mij->ij", w, g - np.eye(3))
    return np.stack([r_slerp.as_matrix() @ s, r_log.as_matrix() @ s, lin])


# ---------------------------------------------------------------- the decomposition that feeds the blend


def test_decompose_one_reconstructs_the_mapping():
    special = np.stack([np.eye(3), np.diag([2.0, 2, 3]), np.diag([1.0, -1, -1]), rot([1, 1, 0], np.pi) * 1.5,
                        rot([0, 0, 1], 1e-9) @ np.diag([2.0, 2, 3]), rot([1, 2, 3], np.pi - 1e-7)])
    g = np.concatenate([special, random_mappings(30, 1), random_mappings(10, 2, near_pi=True)])
    rl, sl = (np.asarray(a) for a in vm(decompose_one)(jnp.asarray(g)))
    assert np.array_equal(rl[0], np.zeros(3)) and np.array_equal(sl[0], np.zeros((3, 3)))  # identity: exact
    assert (np.linalg.norm(rl, axis=1) <= np.pi / 2 + 1e-15).all()  # short arc
    np.testing.assert_allclose(sl, np.swapaxes(sl, 1, 2), atol=1e-15)
    back = Rotation.from_rotvec(2 * rl).as_matrix() @ np.stack([scipy.linalg.expm(x) for x in sl])
    np.testing.assert_allclose(back, g, rtol=0, atol=1e-12 * np.abs(g).max())
    # the rotation part against scipy (half-angle vectors: rotvec / 2, up to the sign ambiguity at θ = π)
    u, _, vt = np.linalg.svd(g)
    ref = Rotation.from_matrix(u @ vt).as_rotvec() / 2
    flip = np.linalg.norm(ref, axis=1) > np.pi / 2 - 1e-6
    err = np.minimum(np.linalg.norm(rl - ref, axis=1), np.where(flip, np.linalg.norm(rl + ref, axis=1), np.inf))
    assert (err < 1e-9).all()


# ---------------------------------------------------------------- values and invariants


def test_blend_matches_scipy_reference():
    rng = np.random.default_rng(3)
    for k in range(6):
        m = 1 + k % MMAX
        g = random_mappings(m, 10 + k, near_pi=(k == 5))
        rl, sl, gp = basis_of(g)
        w = pad_w(rng.uniform(0, 1, m))
        out = run_blend(rl, sl, gp, w)
        np.testing.assert_allclose(out, reference_blend(rl, sl, gp, w), rtol=0, atol=1e-12 * np.abs(out).max())


def test_padding_with_zero_weights_is_exact():
    """The other tests pad to 5 mappings with zero weights; that must not change the blend at all."""
    g = random_mappings(2, 4)
    rl, sl, gp = basis_of(g)
    w = np.array([0.3, 0.8])
    short = np.asarray(jax.jit(blend3)(jnp.asarray(rl[:2]), jnp.asarray(sl[:2]), jnp.asarray(gp[:2]), jnp.asarray(w)))
    np.testing.assert_allclose(run_blend(rl, sl, gp, pad_w(w)), short, rtol=0, atol=1e-15)


def test_zero_weights_give_the_identity_exactly():
    for k, g in enumerate([random_mappings(MMAX, 5), random_mappings(MMAX, 6, near_pi=True),
                           np.stack([np.diag([1.0, -1, -1]), np.diag([2.0, 2, 3])] + 3 * [np.eye(3)])]):
        rl, sl, gp = basis_of(g)
        out = run_blend(rl, sl, gp, np.zeros(MMAX))
        assert np.array_equal(out, np.broadcast_to(np.eye(3), (3, 3, 3))), f"set {k}"


def test_one_hot_weights_give_the_mapping():
    g = np.concatenate([random_mappings(3, 7), np.stack([np.diag([1.0, -1, -1]) @ np.diag([2.0, 2, 3]),
                                                         rot([1, 2, 3], np.pi - 1e-4)])])
    rl, sl, gp = basis_of(g)
    for m in range(MMAX):
        out = run_blend(rl, sl, gp, np.eye(MMAX)[m])
        np.testing.assert_allclose(out[0], g[m], rtol=0, atol=1e-10, err_msg=f"slerp, m={m}")
        np.testing.assert_allclose(out[1], g[m], rtol=0, atol=1e-10, err_msg=f"log, m={m}")
        np.testing.assert_allclose(out[2], g[m], rtol=0, atol=1e-15, err_msg=f"linear, m={m}")


@settings(max_examples=40, deadline=None)
@given(m=st.integers(1, MMAX), seed=st.integers(0, 2**31), near_pi=st.booleans(),
       w=st.lists(st.floats(0.0, 1.0), min_size=MMAX, max_size=MMAX))
def test_det_positive_for_any_weights_in_the_box(m, seed, near_pi, w):
    """METHOD.md §7.6: det G > 0 in "slerp" and "log" for any weights in [0, 1]^M, M = 1..5, and G is
    a rotation times exp(Σ w log S) (GᵀG = S²)."""
    g = random_mappings(m, seed, stretch=0.6, near_pi=near_pi)
    rl, sl, gp = basis_of(g)
    w = pad_w(w[:m])
    out = run_blend(rl, sl, gp, w)
    assert np.isfinite(out).all()
    assert np.linalg.det(out[0]) > 0 and np.linalg.det(out[1]) > 0
    s = scipy.linalg.expm(np.einsum("m,mij->ij", w, sl))
    for k in (0, 1):
        np.testing.assert_allclose(out[k].T @ out[k], s @ s, rtol=0, atol=1e-12 * np.abs(s @ s).max())


def test_det_positive_at_the_corners_of_the_box():
    g = random_mappings(MMAX, 8, stretch=0.8)
    rl, sl, gp = basis_of(g)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * MMAX)).reshape(MMAX, -1).T  # 32 weight vectors
    for w in corners:
        assert (np.linalg.det(run_blend(rl, sl, gp, w)[:2]) > 0).all()


def test_linear_blend_can_fold_a_triangle_where_slerp_and_log_cannot():
    """G1 = Rz(π)·diag(1,1,2), G2 = Rx(π)·diag(3,1,1), both det > 0, blended ½/½: the linear baseline
    gives ½·diag(2,−2,1), det = −½ (a reflected triangle); "slerp" and "log" stay det > 0."""
    g = np.stack([np.diag([-1.0, -1, 1]) @ np.diag([1.0, 1, 2]), np.diag([1.0, -1, -1]) @ np.diag([3.0, 1, 1])])
    assert (np.linalg.det(g) > 0).all()
    rl, sl, gp = basis_of(g)
    out = run_blend(rl, sl, gp, pad_w([0.5, 0.5]))
    np.testing.assert_allclose(out[2], np.diag([1.0, -1.0, 0.5]), atol=1e-15)
    assert np.linalg.det(out[2]) < 0
    assert np.linalg.det(out[0]) > 0 and np.linalg.det(out[1]) > 0
    # one half turn at weight ½: the linear blend collapses the triangle (det = 0); slerp gives the quarter turn
    rl, sl, gp = basis_of(np.diag([-1.0, -1, 1])[None])
    out = run_blend(rl, sl, gp, pad_w([0.5]))
    assert abs(np.linalg.det(out[2])) < 1e-15
    np.testing.assert_allclose(out[0], rot([0, 0, 1], np.pi / 2), atol=1e-15)
    # two opposite rotations Rz(±179°) at ½/½ do NOT fold the linear blend (det = cos²179° > 0): it gives
    # ≈ a half turn, diag(cos, cos, 1), where slerp gives the identity (the rotations cancel)
    a = np.deg2rad(179.0)
    rl, sl, gp = basis_of(np.stack([rot([0, 0, 1], a), rot([0, 0, 1], -a)]))
    out = run_blend(rl, sl, gp, pad_w([0.5, 0.5]))
    np.testing.assert_allclose(out[2], np.diag([np.cos(a), np.cos(a), 1.0]), atol=1e-15)
    assert np.linalg.det(out[2]) > 0
    np.testing.assert_allclose(out[0], np.eye(3), atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(m=st.integers(2, MMAX), seed=st.integers(0, 2**31), perm_seed=st.integers(0, 1000),
       w=st.lists(st.floats(0.0, 1.0), min_size=MMAX, max_size=MMAX))
def test_log_blend_is_order_independent(m, seed, perm_seed, w):
    g = random_mappings(m, seed)
    perm = np.random.default_rng(perm_seed).permutation(m)
    rl, sl, gp = basis_of(g)
    rl2, sl2, gp2 = basis_of(g[perm])
    w = np.asarray(w[:m])
    a = run_blend(rl, sl, gp, pad_w(w))
    b = run_blend(rl2, sl2, gp2, pad_w(w[perm]))
    np.testing.assert_allclose(b[1], a[1], rtol=0, atol=1e-13 * np.abs(a[1]).max())  # log
    np.testing.assert_allclose(b[2], a[2], rtol=0, atol=1e-13 * np.abs(a[2]).max())  # linear, trivially


def test_slerp_blend_depends_on_the_order():
    g = np.stack([rot([1, 0, 0], np.pi / 2), rot([0, 1, 0], np.pi / 2)])
    rl, sl, gp = basis_of(g)
    a = run_blend(rl, sl, gp, pad_w([0.5, 0.5]))
    rl2, sl2, gp2 = basis_of(g[::-1])
    b = run_blend(rl2, sl2, gp2, pad_w([0.5, 0.5]))
    assert np.abs(a[0] - b[0]).max() > 0.05  # the quaternion product does not commute
    np.testing.assert_allclose(a[1], b[1], atol=1e-15)
    # q1^½ q2^½ in that order, checked against scipy
    expect = (Rotation.from_rotvec([np.pi / 4, 0, 0]) * Rotation.from_rotvec([0, np.pi / 4, 0])).as_matrix()
    np.testing.assert_allclose(a[0], expect, atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(m=st.integers(1, MMAX), seed=st.integers(0, 2**31),
       w=st.lists(st.floats(0.0, 1.0), min_size=MMAX, max_size=MMAX))
def test_slerp_equals_log_when_rotations_share_an_axis(m, seed, w):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    angles = rng.uniform(-np.pi + 1e-6, np.pi - 1e-6, m)
    g = np.stack([rot(axis, a) for a in angles]) @ random_spd(m, seed, 0.6)
    rl, sl, gp = basis_of(g)
    out = run_blend(rl, sl, gp, pad_w(w[:m]))
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-12 * np.abs(out[1]).max())


@jax.jit
def blend_all3(rl, sl, g, w):
    return jnp.stack([blend_every(rl, sl, g, w, b) for b in BLENDS])


def test_component_blend_is_blend_one_per_triangle():
    rng = np.random.default_rng(9)
    t = 6
    g = random_mappings(MMAX * t, 11).reshape(t, MMAX, 3, 3)
    bases = [basis_of(g[i]) for i in range(t)]
    rl, sl = np.stack([b[0] for b in bases], axis=1), np.stack([b[1] for b in bases], axis=1)  # (M, T, ...)
    w = rng.uniform(0, 1, size=(t, MMAX))
    out = np.asarray(blend_all3(jnp.asarray(rl), jnp.asarray(sl), jnp.asarray(np.swapaxes(g, 0, 1)), jnp.asarray(w)))
    assert out.shape == (3, t, 3, 3)
    for i in range(t):
        np.testing.assert_allclose(out[:, i], run_blend(*bases[i], w[i]), rtol=0, atol=1e-14)


def test_unknown_blend_is_refused():
    rl, sl, gp = basis_of(np.eye(3)[None])
    with pytest.raises(ValueError, match="blend must be one of"):
        blend_one(jnp.asarray(rl), jnp.asarray(sl), jnp.asarray(gp), jnp.zeros(MMAX), "nlerp")


# ---------------------------------------------------------------- Jacobians, three ways

JM = 3  # mappings in the Jacobian checks: x = [w (3), rot_log (9), stretch_log (27)]


def blend_flat(x, g):
    w, rl, sl = x[:JM], x[JM:4 * JM].reshape(JM, 3), x[4 * JM:].reshape(JM, 3, 3)
    return blend3(rl, sl, g, w).ravel()


def _jacobian_points():
    rng = np.random.default_rng(12)

    def basis(g):
        return (*decompose(g), np.asarray(g))

    eye = np.broadcast_to(np.eye(3), (JM, 3, 3)).copy()
    rand = random_mappings(JM, 13)
    half = np.stack([np.diag([1.0, -1, -1]), rot([1, 1, 0], np.pi) @ np.diag([2.0, 2, 3]), rot([1, 2, 3], np.pi)])
    tiny = np.stack([rot(a, 1e-9) for a in ([1, 0, 0], [0, 1, 1], [1, 2, 3])])
    rep = np.stack([np.diag([2.0, 2, 3]), rot([0, 0, 1], 1e-9) @ np.diag([2.0, 2, 3]), 2 * np.eye(3)])
    cases = {
        "identity mappings, mixed w": (eye, [0.3, 0.5, 0.2]),
        "identity mappings, zero w": (eye, [0.0, 0.0, 0.0]),
        "identity mappings, w = 1": (eye, [1.0, 1.0, 1.0]),
        "random, zero w": (rand, [0.0, 0.0, 0.0]),
        "random, one-hot first": (rand, [1.0, 0.0, 0.0]),
        "random, one-hot last": (rand, [0.0, 0.0, 1.0]),
        "random, mixed w": (rand, rng.uniform(0, 1, 3)),
        "half turns, w=(1, .5, 0)": (half, [1.0, 0.5, 0.0]),
        "half turns, zero w": (half, [0.0, 0.0, 0.0]),
        "tiny angles, w=.5": (tiny, [0.5, 0.5, 0.5]),
        "tiny angles, one-hot": (tiny, [0.0, 1.0, 0.0]),
        "repeated eigenvalues, w=.5": (rep, [0.5, 0.5, 0.5]),
        "repeated eigenvalues, zero w": (rep, [0.0, 0.0, 0.0]),
    }
    xs, gs = [], []
    for g, w in cases.values():
        rl, sl, g = basis(g)
        xs.append(np.concatenate([np.asarray(w, float), rl.ravel(), sl.ravel()]))
        gs.append(g)
    return np.stack(xs), np.stack(gs), list(cases)


@pytest.mark.slow
def test_blend_jacobians():
    """w.r.t. w, rot_log and stretch_log at once, for all three modes."""
    xs, gs, names = _jacobian_points()
    jf = check_jacobians(blend_flat, xs, gs, names=names)
    # zero weights: dG/dw_m = (skew of 2 r_m) + L_m in slerp and log (the derivative of exp at 0)
    i = names.index("random, zero w")
    jw = jf[i].reshape(3, 3, 3, -1)[..., :JM]  # (mode, 3, 3, m)
    rl = xs[i, JM:4 * JM].reshape(JM, 3)
    sl = xs[i, 4 * JM:].reshape(JM, 3, 3)
    for m in range(JM):
        x, y, z = 2 * rl[m]
        expect = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]]) + sl[m]
        np.testing.assert_allclose(jw[0, ..., m], expect, atol=1e-13)
        np.testing.assert_allclose(jw[1, ..., m], expect, atol=1e-13)
        np.testing.assert_allclose(jw[2, ..., m], gs[i, m] - np.eye(3), atol=1e-15)


# ---------------------------------------------------------------- NaN regression: a naive blend


def naive_slerp_from_identity(q, t):
    theta = jnp.arccos(jnp.clip(q[0], -1.0, 1.0))
    q_i = jnp.array([1.0, 0.0, 0.0, 0.0])
    return (jnp.sin((1 - t) * theta) * q_i + jnp.sin(t * theta) * q) / jnp.sin(theta)


def naive_eigh_fn(a, fn):
    lam, u = jnp.linalg.eigh(a)
    return (u * fn(lam)[None, :]) @ u.T


def naive_blend(w, q, s):
    """Eq. 8–10 written the obvious way: sin-ratio slerp from q_I, eigh-based log and exp of the stretch."""
    qq = jax.vmap(naive_slerp_from_identity)(q, w)
    out = qq[0]
    for m in range(1, len(w)):
        aw, ax, ay, az = out
        bw, bx, by, bz = qq[m]
        out = jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
    logs = jax.vmap(lambda x: naive_eigh_fn(x, jnp.log))(s)
    return (quat_to_matrix(out) @ naive_eigh_fn(jnp.einsum("m,mij->ij", w, logs), jnp.exp)).ravel()


@pytest.mark.slow
def test_nan_regression_naive_blend():
    """The naive blend is NaN in *value* wherever a rotation is the identity to rounding (slerp's 0/0:
    identity mappings, tiny angles, pure stretches), and has NaN w-gradients (eigh's derivative) wherever
    Σ w log S has a repeated eigenvalue: zero weights (Σ = 0), identity stretches, diag(2,2,3). ctjax's
    blend is finite and FD-exact at all of them (same batch as test_blend_jacobians)."""
    xs, gs, names = _jacobian_points()
    w, rl, sl = xs[:, :JM], xs[:, JM:4 * JM].reshape(-1, JM, 3), xs[:, 4 * JM:].reshape(-1, JM, 3, 3)
    q = Rotation.from_rotvec(2 * rl.reshape(-1, 3)).as_quat()[:, [3, 0, 1, 2]].reshape(-1, JM, 4)
    q[np.linalg.norm(rl, axis=2) == 0] = [1.0, 0, 0, 0]
    s = np.stack([scipy.linalg.expm(x) for x in sl.reshape(-1, 3, 3)]).reshape(sl.shape)
    args = (jnp.asarray(w), jnp.asarray(q), jnp.asarray(s))
    vals = np.asarray(vm(naive_blend)(*args))
    bad_f = ~np.isfinite(np.asarray(_ad(naive_blend)(*args)[0]).reshape(len(xs), -1)).all(axis=1)
    bad_r = ~np.isfinite(np.asarray(_ad(naive_blend)(*args)[1]).reshape(len(xs), -1)).all(axis=1)
    value_nan = (q[:, :, 0] == 1.0).any(axis=1)
    lam = np.asarray(jnp.linalg.eigh(jnp.asarray(np.einsum("bm,bmij->bij", w, sl)))[0])
    # a tie to rounding: the stretch logs come from an eigendecomposition, which leaves ~1e-17 noise
    # off the diagonal where two eigenvalues are equal
    tie = (np.diff(lam, axis=1) <= 1e-14 * np.maximum(1.0, np.abs(lam).max(axis=1, keepdims=True))).any(axis=1)
    for key in ("identity mappings", "zero w", "repeated eigenvalues", "tiny angles"):
        assert all((value_nan | tie)[i] for i, n in enumerate(names) if key in n), key
    ours = np.stack([reference_blend(rl[i], sl[i], gs[i], w[i])[0].ravel() for i in range(len(xs))])
    np.testing.assert_array_equal(~np.isfinite(vals).all(axis=1), value_nan)
    np.testing.assert_allclose(vals[~value_nan], ours[~value_nan], atol=1e-12)
    np.testing.assert_array_equal(bad_f, value_nan | tie)
    np.testing.assert_array_equal(bad_r, value_nan | tie)
    check_jacobians(blend_flat, xs, gs, names=names)
