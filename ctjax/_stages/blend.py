"""Blending the mappings of one triangle with one weight per training example (docs/method.md §5).

``blend="slerp"`` (the paper, after Kaji et al. 2012)::

    R = Π_m slerp(q_I, q_m, w_m)   (m = 1 leftmost)      S = exp(Σ_m w_m log S_m)      G = R S

``blend="log"``: the order-independent rotation blend ``R = exp(Σ_m w_m log R_m)``, same ``S``.
``blend="linear"``: naive element-wise ``G = I + Σ_m w_m (G_m − I)``, a comparison baseline only
(it can collapse or flip triangles). Zero weights give the identity in every mode.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._base.errors import InputError
from .._linalg import soa
from .._linalg.rotation import quat_exp, quat_mul, quat_to_matrix, sym_exp

BLENDS = ("slerp", "log", "linear")


def blend_one(rot_log: Float[Array, "M 3"], stretch_log: Float[Array, "M 3 3"], g: Float[Array, "M 3 3"],
              w: Float[Array, " M"], blend: str = "slerp") -> Float[Array, "3 3"]:
    """The blended mapping of one triangle. ``w``: shape ``(M,)``; vmap over triangles and shapes."""
    if blend not in BLENDS:
        raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
    if blend == "linear":
        eye = jnp.eye(3, dtype=g.dtype)
        return eye + jnp.einsum("m,mij->ij", w, g - eye[None])
    return _rotation_one(rot_log, w, blend) @ sym_exp(jnp.einsum("m,mij->ij", w, stretch_log))


def _rotation_one(rot_log: Float[Array, "M 3"], w: Float[Array, " M"], blend: str) -> Float[Array, "3 3"]:
    if blend == "slerp":
        qs = jax.vmap(quat_exp)(w[:, None] * rot_log)  # (M, 4): q_m^{w_m}
        q = qs[0]
        for m in range(1, qs.shape[0]):
            q = quat_mul(q, qs[m])
    else:
        q = quat_exp(jnp.einsum("m,mi->i", w, rot_log))
    return quat_to_matrix(q)


# ---------------------------------------------------------------- batched path, structure of arrays
# The per-triangle kernels above are the reference. For a whole batch, the same formulas are written
# on component arrays (each a contiguous (..., T) array; see ctjax._linalg.soa) instead of vmapping over tiny
# trailing axes of size 3 or 4, which XLA's CPU backend vectorises poorly. Tests check both agree.


def _small_soa(x2):
    return x2 < jnp.sqrt(jnp.finfo(x2.dtype).eps)


def _quat_exp_soa(rx, ry, rz):
    t2 = rx * rx + ry * ry + rz * rz
    small = _small_soa(t2)
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    c = jnp.where(small, 1.0 - t2 / 2.0, jnp.cos(t))
    k = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    return c, k * rx, k * ry, k * rz


def _wsum(wm, comp):
    """``Σ_m wm[m] · comp[m]``: explicit sums (an einsum over the small M axis becomes a slow batched
    dot on CPU)."""
    out = wm[0] * comp[0]
    for m in range(1, len(wm)):
        out = out + wm[m] * comp[m]
    return out


def _quat_mul_soa(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


# cos t and sin(t)/t as polynomials in u = t² (their Taylor series, 16 terms: truncation below 1e-17
# for u ≤ π², i.e. |t| ≤ π; 8 terms: below 1e-18 for u ≤ 1/4, |t| ≤ 1/2, where a face's blended rotations
# usually are). XLA's CPU backend computes float64 cos and sin element by element through library calls;
# these polynomials are a few vectorised multiply-adds and need no square root of u.
_TRIG_TERMS = 16
_COS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(_TRIG_TERMS))
_SINC = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(_TRIG_TERMS))
_TRIG_MAX_U = math.pi**2
_SHORT_TERMS = 8
_SHORT_MAX_U = 0.25


def _horner(u, coeffs):
    out = coeffs[-1] * jnp.ones_like(u)
    for ck in coeffs[-2::-1]:
        out = out * u + ck
    return out


_DSINC = tuple(k * c for k, c in enumerate(_SINC))[1:]  # d/du of the sin(t)/t series


def _quat_pow_soa(w, r, r2, terms=_TRIG_TERMS):
    """``q^w = quat_exp(w r)`` for the unit quaternion of half-angle axis vector ``r`` (components
    ``(..., T)``, ``r2 = |r|²``): ``(cos t, sin(t)/t · w r)``, ``t = |w r|``, by the polynomials in
    ``u = w² |r|²`` (``terms`` of each series: 16 valid for ``u ≤ π²``, 8 for ``u ≤ 1/4``)."""
    return _quat_pow_poly(terms, w, r[0], r[1], r[2], r2)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _quat_pow_poly(terms, w, rx, ry, rz, r2):
    u = (w * w) * r2
    k = w * _horner(u, _SINC[:terms])
    return _horner(u, _COS[:terms]), k * rx, k * ry, k * rz


@_quat_pow_poly.defjvp
def _quat_pow_poly_jvp(terms, primals, tangents):
    """Written out: ``d cos(√u)/du = −sinc/2`` and the series of ``d sinc/du``, so that the reverse pass
    keeps a few arrays instead of every Horner step."""
    with jax.numpy_rank_promotion("allow"):  # (T,) basis entries meet (..., T) weights (blend_components)
        return _quat_pow_poly_tangents(terms, primals, tangents)


def _quat_pow_poly_tangents(terms, primals, tangents):
    w, rx, ry, rz, r2 = primals
    dw, drx, dry, drz, dr2 = tangents
    u = (w * w) * r2
    sinc = _horner(u, _SINC[:terms])
    k = w * sinc
    du = 2.0 * w * r2 * dw + (w * w) * dr2
    dk = sinc * dw + w * _horner(u, _DSINC[:terms - 1]) * du
    out = (_horner(u, _COS[:terms]), k * rx, k * ry, k * rz)
    return out, (-0.5 * sinc * du, dk * rx + k * drx, dk * ry + k * dry, dk * rz + k * drz)


def _rotation_soa(rot_c, wm, blend, rot_stacked=None, rot_sq=None) -> soa.Mat3:
    """Rotation of the blended quaternion per triangle; ``rot_c[m][i]`` ``(T,)`` components of the
    rotation logs (``rot_stacked``: the same as one ``(M, 3, T)`` array, when at hand; ``rot_sq``:
    their squared norms ``|r_m|²``, M arrays ``(T,)``), ``wm`` M arrays ``(..., T)``.

    Slerp: when every ``|w_m r_m| ≤ π`` (always with weights in ``[-2, 2]``: a rotation log's
    half angle is at most π/2), each ``q_m^{w_m}`` comes from the polynomials of :func:`_quat_pow_soa`
    (their 8-term form when every ``|w_m r_m| ≤ 1/2``)
    and the product is written out, with its partial products materialised (an
    ``optimization_barrier``: XLA would otherwise fuse the chain into each of the rotation's 9
    entries and compute it 9 times). Otherwise ``cos``/``sin`` themselves, and the product as a loop
    over the examples (not unrolled, for the same reason)."""
    if blend == "log":
        q = _quat_exp_soa(*(_wsum(wm, [r[i] for r in rot_c]) for i in range(3)))
    else:
        def exact():
            q = _quat_exp_soa(*(wm[0] * rot_c[0][i] for i in range(3)))
            if len(wm) > 1:
                rot = jnp.stack([jnp.stack(r) for r in rot_c[1:]]) if rot_stacked is None else rot_stacked[1:]

                def times(q, xs):  # q ← q · q_m^{w_m}
                    w, r = xs
                    return _quat_mul_soa(q, _quat_exp_soa(*(w * r[i] for i in range(3)))), None

                q, _ = jax.lax.scan(times, q, (jnp.stack(wm[1:]), rot))
            return q

        def polynomial(terms):
            def run():
                q = jax.lax.optimization_barrier(_quat_pow_soa(wm[0], rot_c[0], r2[0], terms))
                for m in range(1, len(wm)):  # q ← q · q_m^{w_m}
                    q = jax.lax.optimization_barrier(_quat_mul_soa(q, _quat_pow_soa(wm[m], rot_c[m], r2[m], terms)))
                return q
            return run

        r2 = [r[0] * r[0] + r[1] * r[1] + r[2] * r[2] for r in rot_c] if rot_sq is None else rot_sq
        u_max = jax.lax.stop_gradient(jnp.max(jnp.stack([jnp.max((w * w) * s) for w, s in zip(wm, r2)])))
        branch = jnp.where(u_max <= _SHORT_MAX_U, 0, jnp.where(u_max <= _TRIG_MAX_U, 1, 2))
        q = jax.lax.switch(branch, (polynomial(_SHORT_TERMS), polynomial(_TRIG_TERMS), exact))
    qw, qx, qy, qz = q
    inv = 1.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
    return ((1 - 2 * (qy * qy + qz * qz) * inv, 2 * (qx * qy - qw * qz) * inv, 2 * (qx * qz + qw * qy) * inv),
            (2 * (qx * qy + qw * qz) * inv, 1 - 2 * (qx * qx + qz * qz) * inv, 2 * (qy * qz - qw * qx) * inv),
            (2 * (qx * qz - qw * qy) * inv, 2 * (qy * qz + qw * qx) * inv, 1 - 2 * (qx * qx + qy * qy) * inv))


def _sym_mul(a, b):
    """Product of two *commuting* symmetric matrices as 6-tuples (xx, yy, zz, xy, xz, yz); the
    product is then symmetric. Every product inside :func:`_sym_exp_soa` is of polynomials in one
    matrix, so they commute."""
    axx, ayy, azz, axy, axz, ayz = a
    bxx, byy, bzz, bxy, bxz, byz = b
    return (axx * bxx + axy * bxy + axz * bxz, axy * bxy + ayy * byy + ayz * byz, axz * bxz + ayz * byz + azz * bzz,
            axx * bxy + axy * byy + axz * byz, axx * bxz + axy * byz + axz * bzz, axy * bxz + ayy * byz + ayz * bzz)


def _sym_inv(a):
    """Inverse of symmetric matrices as 6-tuples, by the adjugate."""
    xx, yy, zz, xy, xz, yz = a
    cxx, cyy, czz = yy * zz - yz * yz, xx * zz - xz * xz, xx * yy - xy * xy
    cxy, cxz, cyz = xz * yz - xy * zz, xy * yz - xz * yy, xy * xz - xx * yz
    inv = 1.0 / (xx * cxx + xy * cxy + xz * cxz)
    return cxx * inv, cyy * inv, czz * inv, cxy * inv, cxz * inv, cyz * inv


# the [5/5] Padé approximant of exp: p(b) / p(−b), p(x) = Σ_k _PADE[k] x^k
_PADE = (30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0)


def _sym_exp_soa(a, max_squarings: int = 10) -> soa.Mat3:
    """``exp`` of symmetric matrices given as 6-tuples of ``(..., T)`` arrays, in structure-of-arrays
    form, by scaling and squaring: each matrix scaled by its own ``2^-s`` to ``‖b‖_F ≤ 1/4`` (as
    :func:`~ctjax._linalg.rotation.sym_exp`), the [5/5] Padé approximant ``(V − U)⁻¹ (V + U)`` (``U``,
    ``V`` the odd and even parts of its numerator; for a symmetric ``b`` its error is the scalar
    approximant's on each eigenvalue, below 1e-16 for ``|λ| ≤ 1/4``): four products instead of a
    Taylor polynomial's ten, and the number of squarings shared by the batch: the loop runs only to
    the batch's largest ``s`` (a ``cond`` on an unbatched count skips the rest; under a caller's
    ``vmap`` it becomes a select, still correct). Every intermediate is materialised
    (``optimization_barrier``): XLA would otherwise fuse each one into its several consumers and
    compute it again in each.

    Its derivative is written out (``custom_jvp``, :func:`_sym_exp_jvp`): one Fréchet derivative,
    instead of the derivative of every step of the Padé inverse."""
    shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in a))
    xx, yy, zz, xy, xz, yz = _sym_exp_6(tuple(jnp.broadcast_to(c, shape) for c in a), max_squarings)
    return ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))


def _exp_scaling(a, max_squarings):
    """The squarings ``s`` of each matrix and the batch's largest, ``n`` (no gradient)."""
    axx, ayy, azz, axy, axz, ayz = a
    nrm = jax.lax.stop_gradient(jnp.sqrt(axx**2 + ayy**2 + azz**2 + 2 * (axy**2 + axz**2 + ayz**2)))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(nrm, 1e-300) / 0.25)), 0, max_squarings)
    return s, jnp.max(s)


def _pade_parts(b):
    """``b²``, ``b⁴``, ``U``, ``V`` of the [5/5] Padé approximant at symmetric ``b`` (6-tuples)."""
    bar = jax.lax.optimization_barrier
    b2 = bar(_sym_mul(b, b))
    b4 = bar(_sym_mul(b2, b2))
    eye = (1.0, 1.0, 1.0, 0.0, 0.0, 0.0)
    p1 = tuple(_PADE[1] * e + _PADE[3] * y + _PADE[5] * z for e, y, z in zip(eye, b2, b4))
    u = bar(_sym_mul(b, p1))
    v = tuple(_PADE[0] * e + _PADE[2] * y + _PADE[4] * z for e, y, z in zip(eye, b2, b4))
    return b2, b4, p1, u, v


def _squarings(e, s, n, max_squarings, tangent=None):
    """``e`` squared ``s`` times (each matrix its own ``s``; the loop stops at the batch's ``n``); with
    ``tangent`` ``t``, also its derivative along the way: ``t ← e t + t e`` before each ``e ← e²``."""

    def step(carry, i):
        def sq(carry):
            e, t = carry
            e2 = _sym_mul(e, e)
            keep = i < s
            e_next = tuple(jnp.where(keep, x2, x) for x2, x in zip(e2, e))
            if t is None:
                return e_next, None
            t2 = tuple(2.0 * c for c in _sym_part(_gen_mul(e, t)))
            return e_next, tuple(jnp.where(keep, x2, x) for x2, x in zip(t2, t))
        return jax.lax.cond(i < n, sq, lambda c: c, carry), None

    (e, t), _ = jax.lax.scan(step, (e, tangent), jnp.arange(max_squarings).astype(s.dtype))
    return e, t


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _sym_exp_6(a, max_squarings):
    s, n = _exp_scaling(a, max_squarings)
    scale = 2.0 ** (-s)
    bar = jax.lax.optimization_barrier
    b = bar(tuple(c * scale for c in a))
    _, _, _, u, v = _pade_parts(b)
    den = bar(_sym_inv(tuple(x - y for x, y in zip(v, u))))
    e = bar(_sym_mul(den, tuple(x + y for x, y in zip(v, u))))
    return _squarings(e, s, n, max_squarings)[0]


@_sym_exp_6.defjvp
def _sym_exp_jvp(max_squarings, primals, tangents):
    """The derivative written out: the Fréchet derivative of the computed function (Al-Mohy & Higham
    2009), the Padé approximant's at ``b = 2^-s A`` along ``2^-s dA``, then each squaring's
    ``t ← e t + t e``. Its products are of non-commuting matrices, so they are general 3×3 products
    whose symmetric part is kept (the result is symmetric)."""
    (a,), (da,) = primals, tangents
    with jax.numpy_rank_promotion("allow"):
        s, n = _exp_scaling(a, max_squarings)
        scale = 2.0 ** (-s)
        bar = jax.lax.optimization_barrier
        b = bar(tuple(x * scale for x in a))
        c = tuple(x * scale for x in da)
        b2, b4, p1, u, v = _pade_parts(b)
        den = bar(_sym_inv(tuple(x - y for x, y in zip(v, u))))
        r = bar(_sym_mul(den, tuple(x + y for x, y in zip(v, u))))
        d2 = tuple(2.0 * x for x in _sym_part(_gen_mul(b, c)))  # d(b²) = b c + c b
        d4 = tuple(2.0 * x for x in _sym_part(_gen_mul(b2, d2)))  # d(b⁴) = b² d2 + d2 b²
        dp1 = tuple(_PADE[3] * y + _PADE[5] * z for y, z in zip(d2, d4))
        du = tuple(x + y for x, y in zip(_sym_part(_gen_mul(c, p1)), _sym_part(_gen_mul(b, dp1))))
        dv = tuple(_PADE[2] * y + _PADE[4] * z for y, z in zip(d2, d4))
        dq_r = _gen_mul(tuple(x - y for x, y in zip(dv, du)), r)  # d(V − U) r
        dp = _full(tuple(x + y for x, y in zip(dv, du)))
        dr = _sym_part(_gen_mul(den, tuple(tuple(dp[i][j] - dq_r[i][j] for j in range(3)) for i in range(3))))
        return _squarings(r, s, n, max_squarings, tangent=dr)


def _full(x):
    """A symmetric 6-tuple as a :data:`~ctjax._linalg.soa.Mat3`."""
    xx, yy, zz, xy, xz, yz = x
    return ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))


def _gen_mul(x, y):
    """``x @ y`` of two matrices, each a symmetric 6-tuple or a :data:`~ctjax._linalg.soa.Mat3`."""
    x = _full(x) if len(x) == 6 else x
    y = _full(y) if len(y) == 6 else y
    return soa.matmul(x, y)


def _sym_part(m):
    """``(m + mᵀ) / 2`` of a :data:`~ctjax._linalg.soa.Mat3` as a 6-tuple."""
    return (m[0][0], m[1][1], m[2][2], 0.5 * (m[0][1] + m[1][0]), 0.5 * (m[0][2] + m[2][0]),
            0.5 * (m[1][2] + m[2][1]))


_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


class BasisComponents(NamedTuple):
    """A :class:`~ctjax._stages.mapping.MappingBasis` split into ``(T,)`` component arrays, once, outside
    any loop over inputs: ``rot[m][i]``, ``stretch[m][k]`` (k over xx, yy, zz, xy, xz, yz), ``g[m]``
    (a :data:`~ctjax._linalg.soa.Mat3`). Slicing inside a ``lax.map`` body instead makes the reverse pass
    pad every slice's cotangent back to the full ``(M, T, 3, 3)`` array on every step."""

    rot: tuple
    stretch: tuple
    g: tuple
    rot_stacked: Array | None = None  # (M, 3, T): ``rot`` as one array, for the slerp's loop
    rot_sq: tuple | None = None  # ``|rot[m]|²`` (T,) each: the slerp's polynomials take them


def basis_components(rot_log: Float[Array, "M T 3"], stretch_log: Float[Array, "M T 3 3"],
                     g: Float[Array, "M T 3 3"]) -> BasisComponents:
    n_m = rot_log.shape[0]
    return BasisComponents(rot=tuple(tuple(rot_log[m, :, i] for i in range(3)) for m in range(n_m)),
                           stretch=tuple(tuple(stretch_log[m, :, i, j] for i, j in _SYM) for m in range(n_m)),
                           g=tuple(soa.split(g[m]) for m in range(n_m)), rot_stacked=jnp.swapaxes(rot_log, 1, 2),
                           rot_sq=tuple(jnp.sum(rot_log[m] * rot_log[m], axis=-1) for m in range(n_m)))


def blend_components(basis: BasisComponents, wm, blend: str = "slerp") -> soa.Mat3:
    """The blended mapping of every triangle as component arrays: ``wm`` is a sequence of M weight
    arrays ``(..., T)`` (``wm[m][..., i]``: example m's weight at triangle i); returns ``G[i][j]``,
    each ``(..., T)``. Same values as :func:`blend_one` per triangle. The component arrays broadcast
    against each other by design (a ``(T,)`` basis entry meets ``(..., T)`` weights)."""
    if blend not in BLENDS:
        raise InputError(f"blend must be one of {BLENDS}, got {blend!r}")
    with jax.numpy_rank_promotion("allow"):
        return _blend_components(basis, wm, blend)


def _blend_components(basis: BasisComponents, wm, blend: str) -> soa.Mat3:
    n_m = len(wm)
    if blend == "linear":
        return tuple(tuple((1.0 if i == j else 0.0) + _wsum(wm, [basis.g[m][i][j] - (1.0 if i == j else 0.0)
                                                                  for m in range(n_m)])
                           for j in range(3)) for i in range(3))
    r = _rotation_soa(basis.rot, wm, blend, basis.rot_stacked, basis.rot_sq)
    a = tuple(_wsum(wm, [basis.stretch[m][k] for m in range(n_m)]) for k in range(6))
    return soa.matmul(r, _sym_exp_soa(a))
