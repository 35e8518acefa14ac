"""Polar decomposition, quaternions and SPD matrix functions (ctjax/_rotation.py).

Three kinds of test, after jaxlie:
- values against independent references (NumPy SVD, scipy's Rotation/Slerp, scipy.linalg.logm/expm),
  at random points and at the singular points common in faces (identity, repeated eigenvalues, θ = 0,
  θ = π, tiny angles);
- Jacobians compared three ways (jax.jacfwd, jax.jacrev, central finite differences) at those points,
  every entry finite;
- NaN regressions: the naive formulas (SVD polar, eigh log with JAX's eigh derivative, sin-ratio slerp,
  arccos angle) written here, shown to give NaN/inf exactly where ctjax's kernels stay finite.
"""

from __future__ import annotations

import warnings
from decimal import Decimal, getcontext

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

import ctjax  # noqa: F401  (float64 before anything touches JAX)
from ctjax._linalg.rotation import (
    polar,
    quat_exp,
    quat_from_matrix,
    quat_log,
    quat_mul,
    quat_to_matrix,
    spd_log,
    sym_exp,
)

EPS = np.finfo(np.float64).eps


def quat_pow(q, t):
    """``slerp(q_I, q, t) = q^t = exp(t · log q)``: the blend's power of a rotation, as the slerp
    blend computes it (``quat_exp`` of a weighted ``quat_log``)."""
    return quat_exp(t * quat_log(q))

SEAM = EPS ** 0.25  # |v| (quat_log) and |r| (quat_exp) where the kernels switch to their Taylor branch
assert jnp.zeros(()).dtype == jnp.float64


# ---------------------------------------------------------------- helpers (tests/_jac.py)


from _jac import _TRANSFORMS, _ad, check_jacobians, vm  # noqa: E402,F401  (shared with the other kernel tests)


def nonfinite_jacobians(f, xs, *args):
    """Per point: does jacfwd, resp. jacrev, of f have a non-finite entry (for the naive formulas)?"""
    jf, jr = (np.asarray(j).reshape(len(xs), -1) for j in _ad(f)(jnp.asarray(xs), *map(jnp.asarray, args)))
    return ~np.isfinite(jf).all(axis=1), ~np.isfinite(jr).all(axis=1)


def quat_of_polar(x):
    return quat_from_matrix(polar(x)[0])


def exp_of_log(s):
    return sym_exp(spd_log(s))


def log_of_exp(a):
    return spd_log(sym_exp(a))


def rotz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(axis, angle):
    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()


def random_rotations(n, seed):
    return Rotation.random(n, random_state=seed).as_matrix()


def random_spd(n, seed, spread=1.0):
    rng = np.random.default_rng(seed)
    q = random_rotations(n, seed + 1000)
    lam = np.exp(spread * rng.normal(size=(n, 3)))
    return np.einsum("nij,nj,nkj->nik", q, lam, q)


def svd_polar(g):
    """Reference polar factors from NumPy's SVD: ``R = U Vᵀ``, ``S = V Σ Vᵀ``."""
    u, s, vt = np.linalg.svd(g)
    return u @ vt, np.einsum("...ji,...j,...jk->...ik", vt, s, vt), s


def decimal_expm(a, digits=50):
    """exp of a 3×3 matrix in 50-digit decimal arithmetic (Taylor, 30 terms, after 2^-12 scaling)."""
    getcontext().prec = digits

    def mm(x, y):
        return [[sum(x[i][k] * y[k][j] for k in range(3)) for j in range(3)] for i in range(3)]

    b = [[Decimal(float(v)) / 4096 for v in row] for row in np.asarray(a)]
    e = [[Decimal(int(i == j)) for j in range(3)] for i in range(3)]
    term = [row[:] for row in e]
    for k in range(1, 30):
        term = [[v / k for v in row] for row in mm(term, b)]
        e = [[e[i][j] + term[i][j] for j in range(3)] for i in range(3)]
    for _ in range(12):
        e = mm(e, e)
    return np.array([[float(v) for v in row] for row in e])


def q_closed_pow(q, t):
    """``q^t`` for a unit quaternion with ``w ≥ 0``: ``(cos(tφ), sin(tφ) u)``, ``φ = atan2(|v|, w)``."""
    q = np.asarray(q, float)
    s = np.linalg.norm(q[1:])
    phi = np.arctan2(s, q[0])
    u = q[1:] / s if s > 0 else np.zeros(3)
    return np.concatenate([[np.cos(t * phi)], np.sin(t * phi) * u])


def unit_q_of_angle(axis, theta):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * axis])


# The mappings that matter most: the identity (repeated singular values, zero angle), a stretch with a
# repeated eigenvalue, half turns, tiny angles, and ordinary random ones.
SPECIAL_G = {
    "identity": np.eye(3),
    "diag(2,2,3)": np.diag([2.0, 2.0, 3.0]),
    "2·I": 2.0 * np.eye(3),
    "Rx(pi)": np.diag([1.0, -1.0, -1.0]),
    "R(pi) about (1,1,0)": axis_angle([1, 1, 0], np.pi),
    "R(pi-1e-6)": axis_angle([1, 2, 3], np.pi - 1e-6),
    "Rz(1e-9)": rotz(1e-9),
    "Rz(1e-9)·diag(2,2,3)": rotz(1e-9) @ np.diag([2.0, 2.0, 3.0]),
    "Rx(pi)·diag(2,2,3)": np.diag([1.0, -1.0, -1.0]) @ np.diag([2.0, 2.0, 3.0]),
    "random": random_rotations(1, 5)[0] @ random_spd(1, 6, 0.3)[0],
}


# ---------------------------------------------------------------- polar


def _polar_test_matrices():
    rng = np.random.default_rng(0)
    gs, names = [], []
    g = rng.normal(size=(40, 3, 3))
    g[np.linalg.det(g) < 0, :, 0] *= -1  # det > 0
    gs += list(g)
    names += [f"random {i}" for i in range(40)]
    for sv in [(1e3, 1.0, 1e-3), (1e6, 1.0, 1.0), (1.0, 1.0, 1e-6), (1.0, 1e-6, 1e-6), (1e-3, 1e-3, 1e3),
               (1e6, 1e3, 1.0)]:  # condition number 1e6
        for k in range(4):
            u, v = random_rotations(2, 100 * k + len(gs))
            gs.append(u @ np.diag(sv) @ v.T)
            names.append(f"sv={sv} #{k}")
    for k in range(5):  # near identity
        gs.append(np.eye(3) + 10.0 ** (-4 - 2 * k) * rng.normal(size=(3, 3)))
        names.append(f"I + 1e{-4 - 2 * k}·N")
    for name, gg in SPECIAL_G.items():
        gs.append(gg)
        names.append(name)
    return np.stack(gs), names


def test_polar_matches_svd_reference():
    g, names = _polar_test_matrices()
    r, s = (np.asarray(a) for a in vm(polar)(jnp.asarray(g)))
    r_ref, s_ref, sv = svd_polar(g)
    for i, name in enumerate(names):
        gn = np.linalg.norm(g[i], 2)
        np.testing.assert_allclose(r[i].T @ r[i], np.eye(3), atol=1e-12, err_msg=name)
        assert abs(np.linalg.det(r[i]) - 1.0) < 1e-12, name
        assert np.array_equal(s[i], s[i].T), name  # symmetric by construction
        assert np.linalg.eigvalsh(s[i]).min() > 0, name
        np.testing.assert_allclose(r[i] @ s[i], g[i], rtol=0, atol=1e-12 * gn, err_msg=name)
        # R is as well conditioned as the problem allows: dR ~ eps·σ1 / (σ2 + σ3) (Higham, ch. 8).
        r_tol = 20 * EPS * sv[i][0] / (sv[i][1] + sv[i][2]) + 1e-14
        np.testing.assert_allclose(r[i], r_ref[i], rtol=0, atol=r_tol, err_msg=name)
        np.testing.assert_allclose(s[i], s_ref[i], rtol=0, atol=1e-12 * gn, err_msg=name)


def test_polar_fixed_points():
    rots = random_rotations(20, 1)
    r, s = vm(polar)(jnp.asarray(rots))
    np.testing.assert_allclose(r, rots, atol=1e-15)
    np.testing.assert_allclose(s, np.broadcast_to(np.eye(3), s.shape), atol=1e-14)
    spd = random_spd(20, 2)
    r, s = vm(polar)(jnp.asarray(spd))
    np.testing.assert_allclose(r, np.broadcast_to(np.eye(3), r.shape), atol=1e-14)
    np.testing.assert_allclose(s, spd, rtol=1e-13, atol=1e-14)
    r, s = polar(jnp.eye(3))
    assert np.array_equal(r, np.eye(3)) and np.array_equal(s, np.eye(3))  # exact at the identity


# ---------------------------------------------------------------- quaternions


def _rotation_test_set():
    mats, names = [], []
    for name, r in [("identity", np.eye(3)), ("diag(1,-1,-1)", np.diag([1.0, -1, -1])),
                    ("diag(-1,1,-1)", np.diag([-1.0, 1, -1])), ("diag(-1,-1,1)", np.diag([-1.0, -1, 1]))]:
        mats.append(r)
        names.append(name)
    rng = np.random.default_rng(3)
    for theta in [np.pi, np.pi - 1e-12, np.pi - 1e-8, np.pi - 1e-4, np.pi - 0.1, 1e-9, 1e-6, 1e-3, 0.0]:
        for k, axis in enumerate([[1, 1, 0], [0, 1, 1], [1, 0, 1], rng.normal(size=3), rng.normal(size=3)]):
            mats.append(axis_angle(axis, theta))
            names.append(f"theta={theta!r} axis #{k}")
    mats += list(random_rotations(50, 4))
    names += [f"random {i}" for i in range(50)]
    return np.stack(mats), names


def test_quat_from_matrix_round_trip_and_reference():
    mats, names = _rotation_test_set()
    q = np.asarray(vm(quat_from_matrix)(jnp.asarray(mats)))
    back = np.asarray(vm(quat_to_matrix)(jnp.asarray(q)))
    ref = Rotation.from_matrix(mats).as_quat()[:, [3, 0, 1, 2]]  # xyzw -> wxyz
    for i, name in enumerate(names):
        assert q[i][0] >= 0.0, name
        assert abs(q[i] @ q[i] - 1.0) < 1e-15, name
        np.testing.assert_allclose(back[i], mats[i], atol=2e-15, err_msg=name)
        sign = 1.0 if q[i] @ ref[i] >= 0 else -1.0  # ±q at θ = π, where w = 0
        np.testing.assert_allclose(q[i], sign * ref[i], atol=2e-15, err_msg=name)
    # θ = π exactly: w is exactly 0 and the axis is the rotation's fixed axis.
    q_pi = np.asarray(quat_from_matrix(jnp.diag(jnp.array([1.0, -1, -1]))))
    np.testing.assert_array_equal(np.abs(q_pi), [0.0, 1.0, 0.0, 0.0])


_quat_to_matrix_jit = jax.jit(quat_to_matrix)
_quat_from_matrix_jit = jax.jit(quat_from_matrix)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: 1e-3 < np.linalg.norm(v)))
def test_quat_to_matrix_round_trip_hypothesis(v):
    q = np.asarray(v) / np.linalg.norm(v)
    r = np.asarray(_quat_to_matrix_jit(jnp.asarray(q)))
    np.testing.assert_allclose(r, Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), atol=1e-15)
    q2 = np.asarray(_quat_from_matrix_jit(jnp.asarray(r)))
    assert q2[0] >= 0.0
    # q and −q are one rotation: w ≥ 0 picks one, except at w ≈ 0 (θ ≈ π) where either is right
    np.testing.assert_allclose(q2, q if q2 @ q >= 0 else -q, atol=1e-14)
    if abs(q[0]) > 1e-12:
        assert np.sign(q2 @ q) == np.sign(q[0])
    np.testing.assert_allclose(_quat_to_matrix_jit(jnp.asarray(q2)), r, atol=2e-15)


def test_quat_mul_composes_rotations():
    a, b = random_rotations(2, 7)
    qa, qb = quat_from_matrix(jnp.asarray(a)), quat_from_matrix(jnp.asarray(b))
    np.testing.assert_allclose(quat_to_matrix(quat_mul(qa, qb)), a @ b, atol=1e-15)
    np.testing.assert_allclose(quat_mul(qa, jnp.array([1.0, 0, 0, 0])), qa, atol=0)


def _log_test_quaternions():
    rng = np.random.default_rng(8)
    qs, names = [np.array([1.0, 0, 0, 0])], ["identity"]
    for theta in [1e-12, 1e-9, 1e-6, 1e-4, 2 * np.arcsin(SEAM * (1 - 1e-3)), 2 * np.arcsin(SEAM * (1 + 1e-3)), 1e-2,
                  1.0, 3.0, np.pi - 1e-8, np.pi]:
        qs.append(unit_q_of_angle(rng.normal(size=3), theta))
        names.append(f"theta={theta!r}")
    v = rng.normal(size=(20, 4))
    v[:, 0] = np.abs(v[:, 0])
    qs += list(v / np.linalg.norm(v, axis=1, keepdims=True))
    names += [f"random {i}" for i in range(20)]
    return np.stack(qs), names


def test_quat_log_exp_inverse():
    qs, names = _log_test_quaternions()
    r = np.asarray(vm(quat_log)(jnp.asarray(qs)))
    back = np.asarray(vm(quat_exp)(jnp.asarray(r)))
    for i, name in enumerate(names):
        # closed form: r = φ u, φ = atan2(|v|, w) half the rotation angle
        s = np.linalg.norm(qs[i][1:])
        expect = np.arctan2(s, qs[i][0]) * qs[i][1:] / s if s > 0 else np.zeros(3)
        np.testing.assert_allclose(r[i], expect, rtol=1e-14, atol=1e-16, err_msg=name)
        np.testing.assert_allclose(back[i], qs[i], atol=4e-16, err_msg=name)
    # the other way: half-angle vectors with |r| ≤ π/2 (short arc), including 0 and the Taylor seam
    rng = np.random.default_rng(9)
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    norms = np.concatenate([[0.0, 1e-12, 1e-9, SEAM * (1 - 1e-3), SEAM * (1 + 1e-3), np.pi / 2],
                            rng.uniform(0, np.pi / 2, 24)])
    rv = d * norms[:, None]
    q = np.asarray(vm(quat_exp)(jnp.asarray(rv)))
    expect = np.concatenate([np.cos(norms)[:, None], np.sin(norms)[:, None] * d], axis=1)
    np.testing.assert_allclose(q, expect, atol=4e-16)
    assert (q[:, 0] >= -4e-16).all()
    np.testing.assert_allclose(vm(quat_log)(jnp.asarray(q)), rv, rtol=1e-14, atol=1e-16)


def test_quat_pow_matches_scipy_slerp_and_closed_form():
    rng = np.random.default_rng(10)
    qs, names = _log_test_quaternions()
    ts = np.concatenate([[0.0, 1.0, 0.5, 1e-9], rng.uniform(0, 1, len(qs) - 4)])
    p = np.asarray(vm(quat_pow)(jnp.asarray(qs), jnp.asarray(ts)))
    for i, name in enumerate(names):
        np.testing.assert_allclose(p[i], q_closed_pow(qs[i], ts[i]), atol=2e-16, err_msg=name)
        theta = 2 * np.arctan2(np.linalg.norm(qs[i][1:]), qs[i][0])
        if theta < np.pi - 1e-6:  # at θ = π scipy's arc direction is a free choice
            rots = Rotation.from_quat(np.stack([[0, 0, 0, 1.0], qs[i][[1, 2, 3, 0]]]))
            ref = Slerp([0.0, 1.0], rots)([ts[i]]).as_matrix()[0]
            np.testing.assert_allclose(quat_to_matrix(jnp.asarray(p[i])), ref, atol=1e-14, err_msg=name)
    # endpoints, exactly
    q0 = vm(quat_pow)(jnp.asarray(qs), jnp.zeros(len(qs)))
    np.testing.assert_array_equal(q0, np.broadcast_to([1.0, 0, 0, 0], q0.shape))
    q1 = vm(quat_pow)(jnp.asarray(qs), jnp.ones(len(qs)))
    np.testing.assert_allclose(q1, qs, atol=4e-16)
    # one-parameter subgroup: q^a ⊗ q^b = q^(a+b)
    a, b = rng.uniform(-1, 1, len(qs)), rng.uniform(-1, 1, len(qs))
    qa = vm(quat_pow)(jnp.asarray(qs), jnp.asarray(a))
    qb = vm(quat_pow)(jnp.asarray(qs), jnp.asarray(b))
    np.testing.assert_allclose(vm(quat_mul)(qa, qb), vm(quat_pow)(jnp.asarray(qs), jnp.asarray(a + b)),
                               atol=1e-15)


# ---------------------------------------------------------------- SPD log / symmetric exp


def _spd_test_set():
    mats, names = [], []
    for name, s in [("identity", np.eye(3)), ("diag(2,2,3)", np.diag([2.0, 2, 3])), ("3·I", 3 * np.eye(3)),
                    ("diag(2,2+1e-9,3)", np.diag([2.0, 2 + 1e-9, 3])), ("diag(1e-3,1,1e3)", np.diag([1e-3, 1, 1e3])),
                    # either side of the divided differences' Taylor seam (relative gap 1e-4)
                    ("diag(2,2(1+9e-5),3)", np.diag([2.0, 2 * (1 + 9e-5), 3])),
                    ("diag(2,2(1+1.1e-4),3)", np.diag([2.0, 2 * (1 + 1.1e-4), 3]))]:
        mats.append(s)
        names.append(name)
    q = random_rotations(4, 11)
    for k in range(4):  # repeated eigenvalues in a random basis
        mats.append(q[k] @ np.diag([0.5, 0.5, 4.0]) @ q[k].T)
        names.append(f"Q diag(.5,.5,4) Qᵀ #{k}")
    mats += list(random_spd(20, 12))
    names += [f"random {i}" for i in range(20)]
    mats += list(random_spd(5, 13, spread=3.0))
    names += [f"wide random {i}" for i in range(5)]
    return np.stack(mats), names


def test_spd_log_matches_scipy_logm():
    mats, names = _spd_test_set()
    out = np.asarray(vm(spd_log)(jnp.asarray(mats)))
    for i, name in enumerate(names):
        with warnings.catch_warnings():  # scipy doubts itself on the wide ones ("may be inaccurate")
            warnings.simplefilter("ignore", RuntimeWarning)
            ref = np.real(scipy.linalg.logm(mats[i]))
        np.testing.assert_allclose(out[i], out[i].T, rtol=0, atol=1e-15 * max(1.0, np.abs(ref).max()), err_msg=name)
        # the small eigenvalues carry absolute error ~eps·λmax, so log's error grows with cond(S)
        tol = 1e-13 * max(1.0, np.abs(ref).max()) + 10 * EPS * np.linalg.cond(mats[i])
        np.testing.assert_allclose(out[i], ref, rtol=0, atol=tol, err_msg=name)
    assert np.array_equal(spd_log(jnp.eye(3)), np.zeros((3, 3)))
    # backward error against an independent 50-digit exp: exp(spd_log(S)) = S
    for i, name in enumerate(names):
        np.testing.assert_allclose(decimal_expm(out[i]), mats[i], rtol=0, atol=1e-13 * np.abs(mats[i]).max(),
                                   err_msg=name)


def _sym_test_set():
    rng = np.random.default_rng(14)
    mats, names = [np.zeros((3, 3)), np.diag([np.log(2.0), np.log(2.0), np.log(3.0)]), 1e-12 * np.eye(3),
                   np.diag([5.0, 5.0, -5.0])], ["zero", "log diag(2,2,3)", "1e-12·I", "diag(5,5,-5)"]
    for nrm in [1e-8, 1e-3, 0.1, 0.25, 0.2500001, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0]:
        a = rng.normal(size=(3, 3))
        a = a + a.T
        mats.append(nrm * a / np.linalg.norm(a))
        names.append(f"|A|_F={nrm}")
    q = random_rotations(3, 15)
    for k in range(3):
        mats.append(q[k] @ np.diag([-7.0, -7.0, 12.0]) @ q[k].T)
        names.append(f"Q diag(-7,-7,12) Qᵀ #{k}")
    return np.stack(mats), names


def test_sym_exp_matches_scipy_expm():
    mats, names = _sym_test_set()
    out = np.asarray(vm(sym_exp)(jnp.asarray(mats)))
    for i, name in enumerate(names):
        exact = decimal_expm(mats[i])
        # relative to the largest entry; measured ≤ 7e-15 up to ‖A‖ = 20
        np.testing.assert_allclose(out[i], exact, rtol=0, atol=5e-14 * np.abs(exact).max(), err_msg=name)
        # scipy's Padé expm is itself off by up to 1.1e-12 (relative) at ‖A‖_F = 20
        ref = scipy.linalg.expm(mats[i])
        np.testing.assert_allclose(out[i], ref, rtol=0, atol=1e-11 * np.abs(ref).max(), err_msg=name)
    assert np.array_equal(sym_exp(jnp.zeros((3, 3))), np.eye(3))


def test_sym_exp_and_spd_log_are_inverse():
    mats, names = _spd_test_set()
    back = np.asarray(vm(exp_of_log)(jnp.asarray(mats)))
    for i, name in enumerate(names):
        np.testing.assert_allclose(back[i], mats[i], rtol=0, atol=1e-12 * np.abs(mats[i]).max(), err_msg=name)
    a, names = _sym_test_set()
    back = np.asarray(vm(log_of_exp)(jnp.asarray(a)))
    for i, name in enumerate(names):
        cond = np.exp(np.ptp(np.linalg.eigvalsh(a[i])))  # cond(exp A): the log of it loses eps·cond
        tol = 1e-12 * max(1.0, np.abs(a[i]).max()) + 10 * EPS * cond
        np.testing.assert_allclose(back[i], a[i], rtol=0, atol=tol, err_msg=name)


# ---------------------------------------------------------------- Jacobians, three ways
# One batched check per kernel, over the singular points (compiles dominate the run time).

PERM9 = np.eye(9).reshape(3, 3, 3, 3).transpose(1, 0, 2, 3).reshape(9, 9)  # vec(dG) -> vec(dGᵀ)


def _stack(d):
    return np.stack(list(d.values())), list(d)


def polar_flat(x):
    r, s = polar(x)
    return jnp.concatenate([r.ravel(), s.ravel()])


def decomposition_flat(x, q_ref):
    """``R, S = polar(G)``, ``q(R)`` and ``log q``, flattened: one function so one compile covers all.

    On the short arc (w ≥ 0) the quaternion jumps to −q where w crosses 0 (θ = π), so central FD would
    straddle a jump there; multiplying by the sign against a fixed ``q_ref`` (the point's own q) follows
    the smooth branch, which is the one the kernel differentiates."""
    r, s = polar(x)
    q = quat_from_matrix(r)
    q = q * jnp.sign(q @ q_ref)
    return jnp.concatenate([r.ravel(), s.ravel(), q, quat_log(q)])


def _decomposition_points():
    g, names = _stack(SPECIAL_G)
    return g, np.asarray(vm(quat_of_polar)(jnp.asarray(g))), names


def test_polar_and_quaternion_jacobians():
    """polar, quat_from_matrix∘polar and quat_log∘quat_from_matrix∘polar (= decompose_one's rotation)."""
    g, q_ref, names = _decomposition_points()
    jf = check_jacobians(decomposition_flat, g, q_ref, names=names)
    # at the identity the derivative is known in closed form: dR = skew(dG), dS = sym(dG), dq = (0, ½ axial(dR))
    j = jf[names.index("identity")].reshape(25, 9)
    np.testing.assert_allclose(j[:9], 0.5 * (np.eye(9) - PERM9), atol=1e-15)
    np.testing.assert_allclose(j[9:18], 0.5 * (np.eye(9) + PERM9), atol=1e-15)
    skew = 0.5 * (np.eye(9) - PERM9)
    axial = np.zeros((3, 9))
    axial[0, 7], axial[1, 2], axial[2, 3] = 1.0, 1.0, 1.0  # (R21, R02, R10) of a skew matrix
    np.testing.assert_allclose(j[18], 0.0, atol=1e-15)
    np.testing.assert_allclose(j[19:22], 0.5 * axial @ skew, atol=1e-15)
    np.testing.assert_allclose(j[22:25], 0.5 * axial @ skew, atol=1e-15)


def quaternion_kernels(x):
    """``x = [q (4), t, r (3)]`` ↦ ``[quat_log(q), quat_exp(r), quat_pow(q, t)]``: one function, one compile,
    for the Jacobians of all three (the cross blocks are zero and checked as such)."""
    q, t, r = x[:4], x[4], x[5:]
    return jnp.concatenate([quat_log(q), quat_exp(r), quat_pow(q, t)])


def _quaternion_points():
    """(q, t, r) at t ∈ {0, 1, 1/2, 1e-9, 0.73} × q ∈ (identity, tiny angles, the Taylor seam, θ = π
    (w = 0), random), r ∈ (0, 1e-12, 1e-9, the seam, |r| = π/2, random)."""
    qs, qnames = _log_test_quaternions()
    ts = np.array([0.0, 1.0, 0.5, 1e-9, 0.73])
    rng = np.random.default_rng(16)
    d = rng.normal(size=(10, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    norms = np.array([0.0, 1e-12, 1e-9, 1e-6, 1.2e-4, 1.3e-4, 0.3, 1.0, np.pi / 2, 2.5])
    rs = d * norms[:, None]
    x = [np.concatenate([q, [t], rs[(i + j) % len(rs)]]) for i, t in enumerate(ts) for j, q in enumerate(qs)]
    names = [f"t={t}, q: {qn}, |r|={norms[(i + j) % len(rs)]}" for i, t in enumerate(ts) for j, qn in enumerate(qnames)]
    return np.stack(x), names


def test_quaternion_jacobians():
    """quat_log w.r.t. q, quat_exp w.r.t. r, quat_pow w.r.t. q and t (t = 0 and t = 1 included)."""
    x, names = _quaternion_points()
    jf = check_jacobians(quaternion_kernels, x, names=names)
    np.testing.assert_array_equal(jf[:, :3, 4:], 0.0)  # log depends on q only
    np.testing.assert_array_equal(jf[:, 3:7, :5], 0.0)  # exp on r only
    np.testing.assert_array_equal(jf[:, 7:, 5:], 0.0)  # pow on (q, t) only
    # at t = 0, d(q^t)/dt = (0, log q) and d(q^t)/dq = 0
    t0 = x[:, 4] == 0.0
    np.testing.assert_allclose(jf[t0, 8:, 4], vm(quat_log)(jnp.asarray(x[t0, :4])), atol=1e-15)
    np.testing.assert_array_equal(jf[t0, 7, 4], 0.0)
    np.testing.assert_array_equal(jf[t0, 7:, :4], 0.0)


def spd_kernels(x):
    """``x = [S (9), A (9)]`` ↦ ``[spd_log(S), sym_exp(A)]``: one compile for both Jacobians."""
    return jnp.concatenate([spd_log(x[:9].reshape(3, 3)).ravel(), sym_exp(x[9:].reshape(3, 3)).ravel()])


def _spd_jacobian_points():
    """S: identity, repeated and near-repeated eigenvalues, random; A: 0, log diag(2,2,3), norms to 20."""
    mats, names = _spd_test_set()
    keep = [i for i, n in enumerate(names) if "1e3" not in n and "wide" not in n]
    mats, names = mats[keep], [names[i] for i in keep]
    a, anames = _sym_test_set()
    n = max(len(mats), len(a))
    x = np.stack([np.concatenate([mats[i % len(mats)].ravel(), a[i % len(a)].ravel()]) for i in range(n)])
    return x, [f"S: {names[i % len(mats)]}, A: {anames[i % len(a)]}" for i in range(n)], names


def test_spd_log_and_sym_exp_jacobians():
    x, names, snames = _spd_jacobian_points()
    jf = check_jacobians(spd_kernels, x, names=names)
    # Daleckii–Krein at the identity: dlog = sym(dS); and dexp at 0 is the identity map
    np.testing.assert_allclose(jf[snames.index("identity"), :9, :9], 0.5 * (np.eye(9) + PERM9), atol=1e-15)
    np.testing.assert_allclose(jf[0, 9:, 9:], np.eye(9), atol=1e-15)  # A = 0 at point 0
    # Daleckii–Krein in closed form at every diagonal S: d log(S)_ij / dS_ij = ½ (log λi − log λj)/(λi − λj)
    # (½: the tangent is symmetrised), 1/λi on the diagonal; the difference quotient is exact here in
    # float64 to ~eps/gap, and the kernel's Taylor branch must match it on both sides of its seam
    for p in range(len(x)):
        sm = x[p, :9].reshape(3, 3)
        if np.count_nonzero(sm - np.diag(np.diag(sm))):
            continue
        lam = np.diag(sm)
        for i in range(3):
            for j in range(3):
                if lam[i] == lam[j]:
                    expect = 1.0 / lam[i] * (1.0 if i == j else 0.5)
                else:
                    expect = 0.5 * (np.log(lam[i]) - np.log(lam[j])) / (lam[i] - lam[j])
                gap = abs(lam[i] - lam[j]) / lam[j] if lam[i] != lam[j] else 1.0
                np.testing.assert_allclose(jf[p, 3 * i + j, 3 * i + j], expect, rtol=1e-12 + 1e-15 / gap,
                                           err_msg=f"{names[p]}, ({i},{j})")


# ---------------------------------------------------------------- NaN regressions: the naive formulas


def naive_polar_svd(g):
    u, s, vt = jnp.linalg.svd(g)
    return jnp.concatenate([(u @ vt).ravel(), (vt.T @ (s[:, None] * vt)).ravel()])


def naive_log_eigh(s):
    lam, u = jnp.linalg.eigh(s)  # JAX's own eigh derivative: 1/(λi − λj) terms
    return (u * jnp.log(lam)[None, :]) @ u.T


def naive_slerp_from_identity(q, t):
    theta = jnp.arccos(jnp.clip(q[0], -1.0, 1.0))  # angle between q_I and q (half the rotation angle)
    q_i = jnp.array([1.0, 0.0, 0.0, 0.0])
    return (jnp.sin((1 - t) * theta) * q_i + jnp.sin(t * theta) * q) / jnp.sin(theta)


def naive_slerp_flat(x):
    return naive_slerp_from_identity(x[:4], x[4])


def naive_angle(q):
    return 2.0 * jnp.arccos(q[0])


REPEATED_SV = ["identity", "diag(2,2,3)", "2·I", "Rx(pi)", "R(pi) about (1,1,0)", "Rz(1e-9)",
               "Rz(1e-9)·diag(2,2,3)", "Rx(pi)·diag(2,2,3)"]


def test_nan_regression_polar():
    """Each of these G has a repeated singular value (every rotation does: all ones), where the SVD's
    derivative divides by σi² − σj²: the naive SVD polar has NaN/inf Jacobians in both modes there, while
    ctjax's Newton iteration is finite and FD-exact at the very same points."""
    g, q_ref, names = _decomposition_points()
    np.testing.assert_allclose(vm(naive_polar_svd)(jnp.asarray(g)), vm(polar_flat)(jnp.asarray(g)),
                               atol=1e-13)  # same values
    bad_f, bad_r = nonfinite_jacobians(naive_polar_svd, g)
    for i, name in enumerate(names):
        expect = name in REPEATED_SV
        assert bad_f[i] == expect and bad_r[i] == expect, name
    jf = check_jacobians(decomposition_flat, g, q_ref, names=names)
    # where the singular values are distinct the naive derivative is right, and equals ctjax's
    i = names.index("random")
    jn = np.asarray(_ad(naive_polar_svd)(jnp.asarray(g))[0])[i]
    np.testing.assert_allclose(jn, jf[i][:18], rtol=1e-8, atol=1e-10)


def test_nan_regression_spd_log():
    """eigh's own derivative has 1/(λi − λj): NaN wherever two eigenvalues are exactly equal (the identity,
    diag(2,2,3), 3·I). spd_log's Daleckii–Krein JVP is finite and FD-exact at the same points."""
    x, names, snames = _spd_jacobian_points()
    mats = x[:, :9].reshape(-1, 3, 3)
    np.testing.assert_allclose(vm(naive_log_eigh)(jnp.asarray(mats)), vm(spd_log)(jnp.asarray(mats)), atol=1e-14)
    bad_f, bad_r = nonfinite_jacobians(naive_log_eigh, mats)
    lam = np.asarray(jnp.linalg.eigh(jnp.asarray(mats))[0])
    tie = (np.diff(lam, axis=1) == 0).any(axis=1)  # eigenvalues equal *as computed*
    for n in ("identity", "diag(2,2,3)", "3·I"):
        assert tie[snames.index(n)], n
    np.testing.assert_array_equal(bad_f, tie)
    np.testing.assert_array_equal(bad_r, tie)
    jf = check_jacobians(spd_kernels, x, names=names)[:, :9, :9]
    # the naive one is right where the eigenvalues are well separated
    jn = np.asarray(_ad(naive_log_eigh)(jnp.asarray(mats))[0]).reshape(-1, 9, 9)
    sep = np.diff(lam, axis=1).min(axis=1) > 1e-3
    np.testing.assert_allclose(jn[sep], jf[sep], atol=1e-10)
    # a repeated eigenvalue in a random basis is split by rounding (~1e-16), so eigh's derivative is
    # finite there, and silently wrong: O(0.1) off the FD-exact Daleckii–Krein one
    for i, name in enumerate(snames):
        if name.startswith("Q diag(.5,.5,4)"):
            assert bad_f[i] or np.abs(jn[i] - jf[i]).max() > 1e-2, name


def test_nan_regression_slerp_at_zero_angle():
    """The sin-ratio slerp is 0/0 at θ = 0: its *value* is already NaN there (and so is every derivative),
    for every t. Tiny angles (1e-12, 1e-9) are no better: cos(θ/2) rounds to 1, so θ is 0 again.
    quat_pow is finite and FD-exact at the same points (same batch as test_quaternion_jacobians)."""
    x, names = _quaternion_points()
    zero = x[:, 0] == 1.0
    assert zero[[i for i, n in enumerate(names) if "q: identity," in n or "q: theta=1e-09," in n]].all()
    assert len({t for t in x[zero, 4]}) == 5  # at every t
    vals = np.asarray(vm(naive_slerp_flat)(jnp.asarray(x[:, :5])))
    np.testing.assert_array_equal(~np.isfinite(vals).all(axis=1), zero)
    bad_f, bad_r = nonfinite_jacobians(naive_slerp_flat, x[:, :5])
    np.testing.assert_array_equal(bad_f, zero)
    np.testing.assert_array_equal(bad_r, zero)
    check_jacobians(quaternion_kernels, x, names=names)
    # elsewhere (up to θ = π) the naive slerp has the right value
    ours = np.asarray(vm(quaternion_kernels)(jnp.asarray(x)))[:, 7:]
    np.testing.assert_allclose(vals[~zero], ours[~zero], atol=1e-9)


def test_nan_regression_arccos_angle():
    """``2 arccos(w)`` has derivative −2/sqrt(1 − w²): −inf at the identity (jacfwd's other columns are
    NaN, 0·inf), and at the tiny angles where w rounds to 1. The atan2-based quat_log is finite and
    FD-exact there (same batch as test_quaternion_jacobians)."""
    x, names = _quaternion_points()
    qs = x[:, :4]
    one = qs[:, 0] == 1.0
    assert (vm(naive_angle)(jnp.asarray(qs))[one] == 0.0).all()
    bad_f, bad_r = nonfinite_jacobians(naive_angle, qs)
    np.testing.assert_array_equal(bad_f, one)
    np.testing.assert_array_equal(bad_r, one)
    check_jacobians(quaternion_kernels, x, names=names)
