"""Polar decomposition, quaternions and SPD matrix functions, with stable values *and gradients*
at the points that are common in faces: identity mappings (repeated eigenvalues, zero angle),
half turns, zero weights. Every kernel is for one matrix; vmap it.

Conventions: quaternions are ``wxyz``, shape ``(4,)``, unit, on the short arc (``w ≥ 0``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .dense import eigh3
from .mat3 import det3, inv3

# ---------------------------------------------------------------- polar decomposition


def polar(g: Float[Array, "3 3"], iterations: int = 12) -> tuple[Float[Array, "3 3"], Float[Array, "3 3"]]:
    """``G = R S`` with ``R`` a rotation (``det = +1`` when ``det G > 0``) and ``S`` symmetric positive
    definite, by Higham's scaled Newton iteration ``X ← (γX + (γX)^{-T}) / 2``, ``γ = |det X|^{-1/3}``.

    Unlike an SVD, the iteration has finite, exact derivatives at repeated singular values (the
    identity is a fixed point). A fixed number of iterations keeps it jit/vmap friendly; 12 reach
    machine precision for condition numbers far beyond any face mapping.

    The derivative is the polar decomposition's own, in closed form (not the iterations'): with
    ``M = Rᵀ dG``, ``dR = R [ω]×`` and ``dS = M − [ω]× S``, where ``(tr(S) I − S) ω = axial(M − Mᵀ)``
    (``S [ω]× + [ω]× S = [(tr(S) I − S) ω]×``; ``tr(S) I − S`` has the eigenvalues ``σ_i + σ_j > 0``).
    The reverse pass then stores nothing of the iterations and runs one 3×3 solve.
    """
    return _polar(g, iterations)


def _polar_iterations(g, iterations):
    def step(_, x):
        gamma = jnp.abs(det3(x)) ** (-1.0 / 3.0)
        y = gamma * x
        return 0.5 * (y + inv3(y).T)

    r = jax.lax.fori_loop(0, iterations, step, g)
    s = r.T @ g
    return r, 0.5 * (s + s.T)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _polar(g, iterations):
    return _polar_iterations(g, iterations)


@_polar.defjvp
def _polar_jvp(iterations, primals, tangents):
    (g,), (dg,) = primals, tangents
    r, s = _polar_iterations(g, iterations)
    m = r.T @ dg
    k = m - m.T
    omega = inv3(jnp.trace(s) * jnp.eye(3, dtype=s.dtype) - s) @ jnp.stack([k[2, 1], k[0, 2], k[1, 0]])
    zero = jnp.zeros_like(omega[0])
    cross = jnp.stack([jnp.stack([zero, -omega[2], omega[1]]), jnp.stack([omega[2], zero, -omega[0]]),
                       jnp.stack([-omega[1], omega[0], zero])])
    ds = m - cross @ s
    return (r, s), (r @ cross, 0.5 * (ds + ds.T))


# ---------------------------------------------------------------- quaternions


def quat_from_matrix(r: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Unit quaternion (wxyz, ``w ≥ 0``) of a rotation matrix, by Shepperd's method: the branch with
    the largest pivot is taken, and the other branches get a safe square-root argument so that
    reverse-mode gradients never see NaN."""
    t = jnp.trace(r)
    pivots = jnp.stack([t, r[0, 0], r[1, 1], r[2, 2]])
    k = jnp.argmax(pivots)
    args = jnp.stack([1.0 + t,
                      1.0 + r[0, 0] - r[1, 1] - r[2, 2],
                      1.0 - r[0, 0] + r[1, 1] - r[2, 2],
                      1.0 - r[0, 0] - r[1, 1] + r[2, 2]])
    chosen = jnp.arange(4) == k
    s = 2.0 * jnp.sqrt(jnp.where(chosen, args, 1.0))  # (4,)
    q0 = jnp.stack([0.25 * s[0], (r[2, 1] - r[1, 2]) / s[0], (r[0, 2] - r[2, 0]) / s[0], (r[1, 0] - r[0, 1]) / s[0]])
    q1 = jnp.stack([(r[2, 1] - r[1, 2]) / s[1], 0.25 * s[1], (r[0, 1] + r[1, 0]) / s[1], (r[0, 2] + r[2, 0]) / s[1]])
    q2 = jnp.stack([(r[0, 2] - r[2, 0]) / s[2], (r[0, 1] + r[1, 0]) / s[2], 0.25 * s[2], (r[1, 2] + r[2, 1]) / s[2]])
    q3 = jnp.stack([(r[1, 0] - r[0, 1]) / s[3], (r[0, 2] + r[2, 0]) / s[3], (r[1, 2] + r[2, 1]) / s[3], 0.25 * s[3]])
    q = jnp.select(list(chosen), [q0, q1, q2, q3])
    q = q / jnp.sqrt(q @ q)
    return jnp.where(q[0] < 0, -q, q)


def quat_to_matrix(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """Rotation matrix of a quaternion (normalised first)."""
    q = q / jnp.sqrt(q @ q)
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_mul(a: Float[Array, "4"], b: Float[Array, "4"]) -> Float[Array, "4"]:
    """Hamilton product ``a ⊗ b`` (rotation ``b`` first, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def _small(x2: Float[Array, ""]) -> Float[Array, ""]:
    # Threshold on a squared angle below which the Taylor branch is used: sqrt(eps) of the dtype
    # (1.5e-8 for float64, 3.5e-4 for float32); the truncation error is then O(eps).
    return x2 < jnp.sqrt(jnp.finfo(x2.dtype).eps)


def quat_log(q: Float[Array, "4"]) -> Float[Array, "3"]:
    """Half-angle axis vector ``r = (θ/2) u`` of a unit quaternion on the short arc (``w ≥ 0``).

    ``r = atan2(|v|, w) / |v| · v``, with the Taylor branch ``(1 + |v|²/6) v`` near the identity
    (and a safe input in the unused branch), so the gradient is finite at θ = 0; at θ = π
    (``w = 0``) the formula is regular."""
    w, v = q[0], q[1:]
    s2 = v @ v
    small = _small(s2)
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    big = jnp.arctan2(s, w) / s
    return jnp.where(small, 1.0 + s2 / 6.0, big) * v


def quat_exp(r: Float[Array, "3"]) -> Float[Array, "4"]:
    """Unit quaternion ``(cos|r|, sin|r|/|r| · r)``: inverse of :func:`quat_log`, Taylor near 0."""
    t2 = r @ r
    small = _small(t2)
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    c = jnp.where(small, 1.0 - t2 / 2.0, jnp.cos(t))
    k = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    return jnp.concatenate([c[None], k * r])


# ---------------------------------------------------------------- SPD matrix functions


def _divided_log(lam: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """First divided differences ``(log λi - log λj) / (λi - λj)``, ``1/λi`` on (near-)ties."""
    li, lj = lam[:, None], lam[None, :]
    x = (li - lj) / lj
    small = jnp.abs(x) < 1e-4
    xs = jnp.where(small, 1.0, x)
    g = jnp.where(small, 1.0 - x / 2.0 + x * x / 3.0, jnp.log1p(xs) / xs)
    return g / lj


@jax.custom_jvp
def spd_log(s: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Matrix logarithm of a symmetric positive definite matrix, by an eigendecomposition (Jacobi,
    :func:`ctjax._linalg.dense.eigh3`: XLA operations, faster than LAPACK's batched ``eigh`` at these
    sizes, and no LAPACK call that could block XLA's CPU thread pool).

    The derivative is the Daleckii–Krein formula ``dlog S = U (L ∘ (Uᵀ dS U)) Uᵀ`` with the divided
    differences ``L`` written stably at repeated eigenvalues. Differentiating ``eigh`` itself gives
    ``1/(λi − λj)`` terms, NaN at the identity, which is the most common mapping in a face."""
    lam, u = eigh3(s)
    return (u * jnp.log(lam)[None, :]) @ u.T


@spd_log.defjvp
def _spd_log_jvp(primals, tangents):
    (s,), (ds,) = primals, tangents
    lam, u = eigh3(s)
    out = (u * jnp.log(lam)[None, :]) @ u.T
    ds = 0.5 * (ds + ds.T)
    inner = u.T @ ds @ u
    return out, u @ (_divided_log(lam) * inner) @ u.T


def sym_exp(a: Float[Array, "3 3"], max_squarings: int = 10) -> Float[Array, "3 3"]:
    """Matrix exponential by scaling and squaring with a degree-12 Taylor polynomial.

    Pure arithmetic (no eigendecomposition), so values and derivatives are exact at ``a = 0`` and at
    repeated eigenvalues. The scaling ``2^-s`` brings ``‖a‖_F`` under 1/4 (truncation error < 1e-17);
    ``s`` is capped at ``max_squarings`` (``‖a‖`` up to 256: a stretch of e^256 is not a face)."""
    nrm = jax.lax.stop_gradient(jnp.sqrt(jnp.sum(a * a)))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(nrm, 1e-300) / 0.25)), 0, max_squarings)
    b = a * 2.0 ** (-s)
    eye = jnp.eye(3, dtype=a.dtype)
    e = eye
    for k in range(12, 0, -1):  # Horner: I + b/1 (I + b/2 (I + ...))
        e = eye + (b @ e) / k

    def square(i, e):
        return jnp.where(i < s, e @ e, e)

    return jax.lax.fori_loop(0, max_squarings, square, e)
