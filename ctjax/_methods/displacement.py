"""The character's displacement map: a per-vertex linear map of the rough motion, learned from the pairs.

The amplitude (``ctjax._stages.amplitude``) scales each vertex's rough displacement by a gain. A
character whose motion *turns* (a smile that goes up instead of sideways), or that bulges along the
normal where the human's skin slides, needs more than a gain: a 3×3 map of the displacement per
vertex, ``x ↦ rest + A_v (x − rest)``. With rough and fine training displacements ``r_m(v)``,
``f_m(v)`` it is the ridge regression of the fine motion on the rough one, shrunk toward the gain::

    A_v = (Σ_m f_m r_mᵀ + μ s² g_v I) (Σ_m r_m r_mᵀ + μ s² I)⁻¹,     s² = mean_v Σ_m ‖r_m(v)‖²
    g_v = (Σ_m ⟨r_m, f_m⟩ + κ s²) / (Σ_m ‖r_m‖² + κ s²)

where the sums over pairs are first smoothed over the mesh (``n`` one-ring averaging passes: the map
of a vertex also sees its neighbours' motion, so it is estimated from more directions than the
pairs move that one vertex in). ``κ`` (``gain_shrink``) shrinks the gain toward 1 (= DT) and ``μ``
(``map_shrink``; ``None``: no map, the gain alone) shrinks the map toward the gain: in a direction
no pair moves a vertex in, ``A_v`` is the gain (so an input the pairs say nothing about is
amplified like the amplitude, or left as DT where no pair moves at all). A blendshape rig is linear
in its weights, so a linear map of displacements is exact for mixes of expressions that share it.

The three settings are chosen from the training pairs only by :func:`learn_map` (held-out training
pairs, the tasks of :func:`ctjax._methods.heldout.held_out_data`), never from test shapes.

**The evidence rule** (``GatedSettings(evidence=True)``; on in the default, ``learn_default_map``). A
map fitted to the pairs says what the character does with the motions the pairs show; applied to
another motion at the same vertex (a sideways glance where the pairs only blink, a jaw that opens
where the pairs only puff the cheek outward) it extrapolates, and the held-out folds cannot catch
that, since no fold shows such an input. So per vertex and input the maps change only the share of
the motion the pairs give evidence for (:func:`evidence`): the part in the span of the pairs' own
motion at that vertex, the same way they move it (a wrinkle or a bulge is not odd in the motion) and
at least half as far. The rest of the motion is DT, except for a gain the skin shows
(:func:`extension`): where the pairs move the vertex in two directions, the gain both show; where
they show one, its gain scaled by how much the character's map is a gain wherever two directions
show (:func:`isotropy`: 1 for a gain, 0 for a stretch). **Own sculpts** (on in the default): an
input that is the pairs' own motion (their mix explains 98 % of it or more) gets back what the map
misses of their fine sculpts (:func:`own_sculpts`), so a training pair's rough shape gives its fine
shape. :func:`risk` says per input how much of its motion the pairs do not show: the shapes an
artist should check first.

Every function of arrays is pure JAX (jit-able, differentiable in the shapes); the smoothing runs
over a fixed one-ring adjacency (:func:`vertex_adjacency`, NumPy, from the triangle list).
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._base import validate as check
from .._base.errors import InputError
from .._linalg.mat3 import inv3
from .heldout import held_out_data, task_loss

__all__ = ["GatedMap", "GatedSettings", "MapSettings", "apply_map", "coverage", "displacement_map", "evidence",
           "explained", "extension", "isotropy", "learn_confidence", "learn_default_map", "learn_gated_map",
           "learn_map", "map_statistics", "motion_loss", "own_sculpts", "risk", "sparse_change", "tolerant_loss",
           "vertex_adjacency", "worse_floor"]


class MapSettings(NamedTuple):
    """The displacement map's settings: one-ring ``smoothing`` passes, ``gain_shrink`` κ > 0 and
    ``map_shrink`` μ > 0 (``None``: the gain alone, no map). See the module text."""

    smoothing: int
    gain_shrink: float
    map_shrink: float | None


#: the settings :func:`learn_map` chooses from (every combination)
GRID = {"smoothing": (0, 10, 20, 40), "gain_shrink": (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0),
        "map_shrink": (0.03, 0.1, 0.3, 1.0, 3.0, None)}


def vertex_adjacency(triangles: Int[Array, "T 3"], n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one-ring of every vertex, itself included, as ``(senders, receivers, 1 / ring size)``
    (NumPy; every edge of a triangle both ways, each pair once). A vertex in no triangle is its own
    only neighbour."""
    t = np.asarray(triangles, np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1], np.stack([np.arange(n_vertices)] * 2, 1)])
    e = np.unique(e, axis=0)
    size = np.bincount(e[:, 1], minlength=n_vertices).astype(np.float64)
    return e[:, 0].astype(np.int32), e[:, 1].astype(np.int32), 1.0 / size


def _smooth(values: Float[Array, "V C"], adjacency, passes: int) -> Float[Array, "V C"]:
    """``passes`` one-ring averages of per-vertex values."""
    send, recv, inv = (jnp.asarray(a) for a in adjacency)
    inv = inv.astype(values.dtype)

    def one(_, v):
        return jax.ops.segment_sum(v[send], recv, num_segments=v.shape[0]) * inv[:, None]

    return jax.lax.fori_loop(0, passes, one, values)


@functools.partial(jax.jit, static_argnames="passes")
def map_statistics(rest: Float[Array, "V 3"], rough: Float[Array, "M V 3"], fine: Float[Array, "M V 3"],
                   adjacency, passes: int) -> Float[Array, "M V 20"]:
    """Per pair and vertex, smoothed over ``passes`` one-ring averages: ``r rᵀ`` (9), ``f rᵀ`` (9),
    ``‖r‖²`` and ``⟨r, f⟩`` (displacements from ``rest``). Sums over pairs of these give the map; a
    held-out fold subtracts its pair's. ``adjacency``: :func:`vertex_adjacency` (as arrays)."""
    r = rough - rest[None]
    f = fine - rest[None]
    m, n_v = r.shape[:2]
    rr = jnp.einsum("mvi,mvj->mvij", r, r).reshape(m, n_v, 9)
    fr = jnp.einsum("mvi,mvj->mvij", f, r).reshape(m, n_v, 9)
    stats = jnp.concatenate([rr, fr, jnp.sum(r * r, -1)[..., None], jnp.sum(r * f, -1)[..., None]], -1)
    flat = jnp.moveaxis(stats, 0, 1).reshape(n_v, m * 20)
    return jnp.moveaxis(_smooth(flat, adjacency, passes).reshape(n_v, m, 20), 0, 1)


def map_from_statistics(stats: Float[Array, "V 20"], s2, gain_shrink, map_shrink) -> Float[Array, "V 3 3"]:
    """The map ``(V, 3, 3)`` from the statistics summed over the pairs (``s2``: see the module text)."""
    s2 = jnp.where(s2 > 0, s2, 1.0)  # nothing moves: the gain is 1 and the map the identity
    gain = (stats[:, 19] + gain_shrink * s2) / (stats[:, 18] + gain_shrink * s2)
    eye = jnp.eye(3, dtype=stats.dtype)
    if map_shrink is None:
        return gain[:, None, None] * eye[None]
    lam = map_shrink * s2
    rr = stats[:, :9].reshape(-1, 3, 3) + lam * eye[None]
    fr = stats[:, 9:18].reshape(-1, 3, 3) + (lam * gain)[:, None, None] * eye[None]
    return fr @ jax.vmap(inv3)(rr)  # RR + μ s² I is symmetric positive definite


def _training_s2(rest, rough) -> Float[Array, ""]:
    return jnp.mean(jnp.sum((rough - rest[None]) ** 2, axis=(0, -1)))


def _rmse(pred, truth):
    return jnp.sqrt(jnp.mean(jnp.sum((pred - truth) ** 2, -1), -1))


class GatedSettings(NamedTuple):
    """A gated pair of maps: ``low`` (chosen for safety) and ``high`` (chosen for accuracy), the
    ``high`` one used at a vertex only where the input moves it in a direction the training pairs
    move it in (coverage above ``threshold``, ramping over ``width``). See :func:`apply_map`. Both
    maps are then smoothed over ``field_passes`` one-ring averages (of the 3×3 fields). ``fallback``:
    ``"low"``, or ``"dt"`` for the identity in place of the low map (DT wherever the gate is shut; with
    an infinite threshold, DT everywhere; with ``-inf``, the high map everywhere). ``dead_zone`` δ ≥ 0:
    each field's change to the identity is then shrunk by δ (:func:`sparse_change`; 0: as it is).
    ``evidence``: the maps change only the part of the input's motion that the pairs' own motion at
    each vertex shows (:func:`evidence`), the rest is DT and the gain the skin shows; ``own_sculpts``:
    an input the pairs explain gets their residuals back (:func:`own_sculpts`), so a training pair's
    rough shape gives its fine shape. :func:`learn_default_map` turns both on; ``False``: the plain
    gated map."""

    low: MapSettings
    high: MapSettings
    threshold: float
    width: float = 0.2
    field_passes: int = 0
    fallback: str = "low"
    dead_zone: float = 0.0
    evidence: bool = False
    own_sculpts: bool = False


class GatedMap(NamedTuple):
    """The arrays of a :class:`GatedSettings` map: ``low``, ``high`` ``(V, 3, 3)``, ``rr`` ``(V, 3, 3)``,
    the smoothed ``Σ_m r_m r_mᵀ`` of the training pairs that measures coverage, and ``confidence``
    ``(V,)`` in ``[0, 1]`` (:func:`learn_confidence`; ``None``: 1 everywhere), how much of the map's
    change to DT each vertex keeps. With the evidence rule, ``pairs`` ``(M, V, 3)``: the training pairs'
    rough displacements (:func:`explained`); with the own sculpts, ``residual``: the pairs' rough
    displacements and their residuals ``(M, V, 3)`` each (a pair's fine displacement less the map's
    output for its rough one), and the one-ring ``adjacency`` (:func:`own_sculpts`)."""

    low: Array
    high: Array
    rr: Array
    threshold: Array
    width: Array
    confidence: Array | None = None
    pairs: Array | None = None
    residual: tuple | None = None
    adjacency: tuple | None = None


def _sparse_change_one(a: Float[Array, "3 3"], dead_zone) -> Float[Array, "3 3"]:
    """:func:`sparse_change` of one vertex's map."""
    d = a - jnp.eye(3, dtype=a.dtype)
    sq = jnp.sum(d * d) / 3.0
    ok = sq > 0  # the identity stays the identity (and its gradient finite: no norm of zero)
    norm = jnp.sqrt(jnp.where(ok, sq, 1.0))
    return jnp.eye(3, dtype=a.dtype) + d * jnp.where(ok, jax.nn.relu(1.0 - dead_zone / norm), 0.0)


def sparse_change(a: Float[Array, "V 3 3"], dead_zone) -> Float[Array, "V 3 3"]:
    """Each vertex's map with its change to the identity shrunk by ``dead_zone`` δ ≥ 0:
    ``I + (A − I) · max(0, 1 − δ / ‖A − I‖)``, ``‖D‖ = ‖D‖_F / √3`` (for a gain ``g I``: ``|g − 1|``, so a
    gain becomes ``1 + sign(g − 1) max(|g − 1| − δ, 0)``). It is the proximal step of a group lasso on
    ``A − I`` per vertex: the estimate of a *sparse* style, which changes the rough motion in some
    areas and leaves it as DT elsewhere. A map that changes the motion by less than δ is DT there: the
    few-percent changes that smoothing spreads from the styled areas, and that the pairs cannot tell
    from noise, are cut, while an input whose truth is DT (an expression the style leaves alone)
    then gets DT (``docs/design-notes.md`` has the measurements)."""
    return jax.vmap(_sparse_change_one, in_axes=(0, None))(a, dead_zone)


def coverage(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"],
             rr: Float[Array, "V 3 3"]) -> Float[Array, "*K V"]:
    """Per vertex, how much of the input's displacement ``r`` lies where the training pairs move it:
    ``rᵀ RR r / (‖r‖² tr RR)`` in ``[0, 1]`` (1: along the only direction the pairs move the vertex
    in; 0: a vertex no pair moves, or a motion orthogonal to theirs; 0 where ``r = 0``)."""
    r = shapes - jnp.broadcast_to(rest, shapes.shape)
    num = jnp.einsum("...vi,vij,...vj->...v", r, rr, r)
    den = jnp.sum(r * r, -1) * jnp.trace(rr, axis1=-2, axis2=-1)[(None,) * (r.ndim - 2)]
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def apply_map(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"], a) -> Float[Array, "*K V 3"]:
    """``rest + A_v (shapes − rest)`` per vertex, ``a`` ``(V, 3, 3)``. With a :class:`GatedMap`:
    ``rest + A_low r + c (A_high − A_low) r``, the gate ``c = clip((coverage − threshold) / width, 0, 1)``
    per vertex and input (:func:`coverage`): where the pairs say nothing about the input's motion,
    the safe map (which is the gain there, and the identity, DT, where no pair moves). With a
    ``confidence`` ``w`` ``(V,)``: ``x + w_v (gated(x) − x)``, DT where ``w = 0``.

    With the evidence rule (``pairs``), each map's change is weighted per vertex and input by the
    evidence the pairs' own motion gives for it (:func:`evidence`): ``r + w (A r − r)``, plus ``(1 − w)``
    times the gain that map carries to a motion the pairs do not show (:func:`extension`).
    With ``residual``, :func:`own_sculpts` is added."""
    rest = jnp.broadcast_to(rest, shapes.shape)
    if not isinstance(a, GatedMap):
        return rest + jnp.einsum("vij,...vj->...vi", a, shapes - rest)
    r = shapes - rest
    low = jnp.einsum("vij,...vj->...vi", a.low, r)
    high = jnp.einsum("vij,...vj->...vi", a.high, r)
    if a.pairs is not None:
        low, high = _evidenced(r, low, high, evidence(r, a.pairs), extension(a.low, a.rr), extension(a.high, a.rr))
    change = _gated(low, high, coverage(rest, shapes, a.rr), a.threshold, a.width) - r
    if a.confidence is not None:
        change = jnp.broadcast_to(a.confidence[:, None], change.shape) * change
    out = shapes + change
    if a.residual is not None:
        pairs, residual = a.residual
        out = out + own_sculpts(r, pairs, residual, a.adjacency)
    return out


#: the evidence rule (:func:`explained`, :func:`evidence`): the ridge, relative to the pairs' motion at a vertex, below
#: which a direction counts as not shown; :func:`evidence`: along a direction the pairs move a vertex in,
#: the pairs' motion with the input's sign over the input's, squared, from which the input's motion
#: there counts whole (0.25: the pairs move the vertex at least half as far)
EXPLAIN_RIDGE = 0.02
EVIDENCE_REACH = 0.25


def explained(r: Float[Array, "*K V 3"], pairs: Float[Array, "M V 3"]) -> Float[Array, "*K V 3"]:
    """Per vertex, the part of each input displacement ``r`` in the span of the training pairs' own
    rough displacements ``pairs`` at that vertex: ``(1 + ε) RR (RR + ε tr(RR) I)⁻¹ r`` with
    ``RR = Σ_m r_m r_mᵀ`` (unsmoothed: this vertex's own motion) and ``ε = EXPLAIN_RIDGE``: a direction
    the pairs move the vertex in with eigenvalue ``λ`` is kept by ``(1 + ε) λ / (λ + ε tr)`` (whole for
    a vertex moved along one line, 0.98 for two equal directions, nothing across them; 0 where no pair
    moves the vertex). Sign-blind: a linear map of the motion holds for its reverse too. Pure."""
    rr = jnp.einsum("mvi,mvj->vij", pairs, pairs)
    tr = jnp.trace(rr, axis1=-2, axis2=-1)
    ok = tr > 0
    eye = jnp.eye(3, dtype=r.dtype)
    reg = rr + (EXPLAIN_RIDGE * jnp.where(ok, tr, 1.0))[:, None, None] * eye[None]
    # symmetric (RR and its resolvent commute); times 1 + ε, so that a vertex the pairs move along one line
    # keeps that motion whole (eigen-weights (1 + ε) λ / (λ + ε tr) lie in [0, 1])
    proj = jnp.where(ok[:, None, None], (1.0 + EXPLAIN_RIDGE) * rr @ jax.vmap(inv3)(reg), 0.0)
    return jnp.einsum("vij,...vj->...vi", proj, r)


#: :func:`extension`: the share of the main direction's motion a second direction needs to count whole;
#: the least change of gain (``g − 1``) along the larger of the two for a vertex to measure the
#: character's isotropy; the power of the isotropy that scales the gain carried across one direction
EXTEND_RATIO = 0.25
ISOTROPY_MIN_CHANGE = 0.02
ISOTROPY_POWER = 1.0


def _direction_gains(a: Float[Array, "V 3 3"], rr: Float[Array, "V 3 3"]):
    """Per vertex: the map's gain changes ``g_1 − 1``, ``g_2 − 1`` along the two main directions of the
    pairs' motion ``rr``, the second direction's weight ``w_2`` in ``[0, 1]`` and whether any pair moves
    the vertex (directions from ``eigh``, without gradient)."""
    lam, vec = jnp.linalg.eigh(jax.lax.stop_gradient(rr))  # ascending
    e1, e2 = vec[..., :, 2], vec[..., :, 1]
    g1 = jnp.einsum("vi,vij,vj->v", e1, a, e1) - 1.0
    g2 = jnp.einsum("vi,vij,vj->v", e2, a, e2) - 1.0
    ok = lam[:, 2] > 0
    w2 = jnp.where(ok, jnp.clip(lam[:, 1] / (EXTEND_RATIO * jnp.where(ok, lam[:, 2], 1.0)), 0.0, 1.0), 0.0)
    return g1, g2, w2, ok, lam[:, 2]


def isotropy(a: Float[Array, "V 3 3"], rr: Float[Array, "V 3 3"]) -> Float[Array, ""]:
    """How much the map is a gain where the pairs show two directions: over the vertices whose second
    direction counts whole (:func:`extension`) and whose map changes the gain by
    ``ISOTROPY_MIN_CHANGE`` or more along either, ``1 − |g_1 − g_2| / max(|g_1 − 1|, |g_2 − 1|)``
    (clipped to ``[0, 1]``), averaged with the main direction's motion as the weight: 1 for a skin that
    moves by one gain every way it is seen to move, 0 for one stretched one way only (and where no
    vertex shows two directions). Pure."""
    g1, g2, w2, ok, lam1 = _direction_gains(a, rr)
    big = jnp.maximum(jnp.abs(g1), jnp.abs(g2))
    sel = ok & (w2 >= 1.0) & (big > ISOTROPY_MIN_CHANGE)
    iso = jnp.clip(1.0 - jnp.abs(g1 - g2) / jnp.where(big > 0, big, 1.0), 0.0, 1.0)
    wt = jnp.where(sel, lam1, 0.0)
    total = jnp.sum(wt)
    return jnp.where(total > 0, jnp.sum(wt * iso) / jnp.where(total > 0, total, 1.0), 0.0)


def extension(a: Float[Array, "V 3 3"], rr: Float[Array, "V 3 3"]) -> Float[Array, " V"]:
    """Per vertex, the gain change ``g − 1`` that the map carries to a motion the pairs do not show
    there (:func:`evidence`'s rest), from the map's gains along the two main directions of the pairs'
    motion ``rr`` (eigenvectors of ``Σ r rᵀ``). Where the second direction holds at least
    ``EXTEND_RATIO`` of the first's motion: of the two gains the one closer to 1, or 1 (no change: DT)
    if they differ in sign (a skin that moves 1.3× in every direction the pairs show moves so in the
    others; one stretched one way and shrunk the other keeps DT across). Where the pairs show one
    direction only, nothing at the vertex tells a gain from a stretch: the main direction's gain change
    times the character's :func:`isotropy` to the power ``ISOTROPY_POWER`` (what the vertices that show
    two directions say about the skin). Where no pair moves the vertex: the mean of the map's diagonal
    less 1. Pure."""
    g1, g2, w2, ok, _ = _direction_gains(a, rr)
    g2 = w2 * g2
    two = jnp.where((g1 * g2 > 0) & ok, jnp.sign(g1) * jnp.minimum(jnp.abs(g1), jnp.abs(g2)), 0.0)
    one = isotropy(a, rr) ** ISOTROPY_POWER * g1
    mean = jnp.trace(a, axis1=-2, axis2=-1) / 3.0 - 1.0
    return jnp.where(ok, jnp.where(w2 >= 1.0, two, one), mean)


def evidence(r: Float[Array, "*K V 3"], pairs: Float[Array, "M V 3"]) -> Float[Array, "*K V"]:
    """Per input and vertex, the share ``w`` in ``[0, 1]`` of the map's change that the pairs' own
    motion gives evidence for (:func:`apply_map`: ``x + w (map(x) − x)``, DT where ``w = 0``): the share
    of the input's motion ``r`` that the pairs show at that vertex, direction by direction. Along each
    main direction ``d_i`` of the pairs' motion there (eigenvectors of ``RR = Σ_m r_m r_mᵀ``, unsmoothed)
    the input's component ``c_i = ⟨r, d_i⟩`` counts by ``min(ρ_i, clip(λ_i^± / (EVIDENCE_REACH c_i²), 0, 1))``:
    ``ρ_i`` the span's weight of :func:`explained` (nothing across the pairs' motion), ``λ_i^±`` the
    pairs' motion along ``d_i`` *with the input's sign* (``Σ_m max(±⟨r_m, d_i⟩, 0)²``). So a motion counts
    as shown where the pairs move the vertex the same way and at least ``√EVIDENCE_REACH`` (half) as far;
    a motion against theirs, or far beyond it, is not: skin that folds outward when the cheek puffs
    need not fold inward when the jaw opens (a wrinkle or a bulge is not odd in the motion), and a map
    learned from a small motion says little about a large one. ``w = Σ_i c_i² weight_i / ‖r‖²``; 0 where
    ``r = 0`` or no pair moves the vertex. A share of the change, not a split of the motion: per vertex
    the output lies between DT and the map's. Pure (the directions carry no gradient)."""
    rr = jnp.einsum("mvi,mvj->vij", pairs, pairs)
    _, vec = jnp.linalg.eigh(jax.lax.stop_gradient(rr))  # (V, 3, 3), columns: directions only (no gradient)
    pc = jnp.einsum("vid,mvi->mvd", vec, pairs)  # the pairs' components along the directions (M, V, 3)
    plus, minus = jnp.sum(jax.nn.relu(pc) ** 2, 0), jnp.sum(jax.nn.relu(-pc) ** 2, 0)  # (V, 3)
    lam = plus + minus  # the eigenvalues of RR
    tr = jnp.sum(lam, -1)
    ok = tr > 0
    span = jnp.where(ok[:, None], (1.0 + EXPLAIN_RIDGE) * lam / (lam + EXPLAIN_RIDGE * jnp.where(ok, tr, 1.0)[:, None]),
                     0.0)
    c = jnp.einsum("vid,...vi->...vd", vec, r)
    c2 = c * c
    moved = c2 > 0
    plus, minus, span = (jnp.broadcast_to(a, c.shape) for a in (plus, minus, span))
    same = jnp.where(c >= 0, plus, minus)
    reach = jnp.where(moved, jnp.clip(same / (EVIDENCE_REACH * jnp.where(moved, c2, 1.0)), 0.0, 1.0), 1.0)
    n2 = jnp.sum(r * r, -1)
    okr = n2 > 0
    share = jnp.sum(c2 * jnp.minimum(span, reach), -1) / jnp.where(okr, n2, 1.0)
    return jnp.where(okr, jnp.clip(share, 0.0, 1.0), 0.0)


_EVIDENCE_JIT = jax.jit(evidence)


#: :func:`own_sculpts`: the ridge of the pairs' weights (relative), the exponent of the explanation,
#: the one-ring passes that smooth the local fit, and the share of the input's motion the pairs' mix
#: must explain for any residual to come back (from there to 1 the residuals ramp in)
OWN_RIDGE = 1e-10
OWN_POWER = 4.0
OWN_PASSES = 2
OWN_EXPLAINED = 0.98


def own_sculpts(r: Float[Array, "*K V 3"], pairs: Float[Array, "M V 3"], residual: Float[Array, "M V 3"],
                adjacency) -> Float[Array, "*K V 3"]:
    """The training pairs' residuals ``ρ_m = f_m − D(r_m)`` (what the map ``D`` misses of each fine
    sculpt) added back where an input is the pairs' own motion: with ``α`` the least-squares weights
    of the input displacement ``r`` on the pairs' rough displacements (over the whole mesh; a negative
    one set to 0, as a blendshape mix weighs its shapes), ``Q`` the fraction of ``‖r‖²`` they explain,
    ``q = clip((Q − OWN_EXPLAINED) / (1 − OWN_EXPLAINED), 0, 1)`` and ``τ_v`` the fraction they explain
    around vertex ``v`` (``OWN_PASSES`` one-ring averages of the squared misfit and of ``‖r‖²``; 1 where
    neither moves), ``(q τ_v)^OWN_POWER Σ_m α_m ρ_m(v)``. An input equal to a training pair's rough
    shape (or a mix of them) has ``Q = τ = 1`` and gets its fine shape back; an input the pairs explain
    only in part gets nothing: a residual can be anything the artist sculpted into that pose (a
    squint carried by a smile), and another expression that shares 94 % of a pair's motion need not
    share it. Pure."""
    k_shape = r.shape[:-2]
    x = r.reshape(-1, *r.shape[-2:])
    gram = jnp.einsum("mvc,nvc->mn", pairs, pairs)
    n_m = gram.shape[0]
    eye = jnp.eye(n_m, dtype=r.dtype)
    ridge = OWN_RIDGE * jnp.trace(gram) / n_m
    alpha = jnp.linalg.solve(gram + jnp.where(ridge > 0, ridge, 1.0) * eye, jnp.einsum("mvc,kvc->mk", pairs, x)).T
    # a blendshape mix weighs its shapes non-negatively: a motion against a pair's (jawLeft for a trained
    # jawRight) is not that pair's, and must not get its sculpt subtracted
    alpha = jnp.maximum(alpha, 0.0)
    misfit = x - jnp.einsum("km,mvc->kvc", alpha, pairs)
    e2, n2 = jnp.sum(misfit * misfit, -1), jnp.sum(x * x, -1)  # (K, V)
    total = jnp.sum(n2, -1)
    ok = total > 0
    q = jnp.where(ok, jnp.clip(1.0 - jnp.sum(e2, -1) / jnp.where(ok, total, 1.0), 0.0, 1.0), 0.0)
    q = jnp.clip((q - OWN_EXPLAINED) / (1.0 - OWN_EXPLAINED), 0.0, 1.0)
    sm = _smooth(jnp.concatenate([e2, n2]).T, tuple(jnp.asarray(a) for a in adjacency), OWN_PASSES).T
    e2s, n2s = sm[: x.shape[0]], sm[x.shape[0]:]
    has = n2s > 0
    tau = jnp.where(has, jnp.clip(1.0 - e2s / jnp.where(has, n2s, 1.0), 0.0, 1.0), jnp.where(e2s > 0, 0.0, 1.0))
    weight = (jnp.broadcast_to(q[:, None], tau.shape) * tau) ** OWN_POWER
    out = weight[..., None] * jnp.einsum("km,mvc->kvc", alpha, residual)
    return out.reshape(*k_shape, *r.shape[-2:])


def risk(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"], a) -> Float[Array, " *K"]:
    """Per input, how far it leaves what the training pairs show: the fraction of its motion
    ``Σ_v ‖r_v‖² (1 − w_v) / Σ_v ‖r_v‖²`` in ``[0, 1]`` that the pairs' own motion does not show at each
    vertex (:func:`evidence` ``w``: in their span, their way and half as far; 0 for an input that does
    not move; the pairs' motion as the evidence rule or the own sculpts hold it). A :class:`GatedMap`
    without either: the share outside the pairs' coverage, ``1 − Σ c_v ‖r_v‖² / Σ ‖r_v‖²``
    (:func:`coverage`); a plain map: 0. The shapes an artist should look at first are those of
    highest risk."""
    r = shapes - jnp.broadcast_to(rest, shapes.shape)
    n2 = jnp.sum(r * r, -1)
    pairs = None
    if isinstance(a, GatedMap):  # the pairs' rough motion: the evidence rule's, or the own sculpts'
        pairs = a.pairs if a.pairs is not None else None if a.residual is None else a.residual[0]
    if pairs is not None:
        miss = n2 * (1.0 - evidence(r, pairs))
    elif isinstance(a, GatedMap):
        miss = (1.0 - coverage(rest, shapes, a.rr)) * n2
    else:
        miss = jnp.zeros_like(n2)
    total = jnp.sum(n2, -1)
    ok = total > 0
    return jnp.where(ok, jnp.sum(miss, -1) / jnp.where(ok, total, 1.0), 0.0)


def _evidenced(r, low, high, w, ext_low, ext_high):
    """The two maps' displacements under the evidence rule: ``r + w (A r − r) + (1 − w) ext r`` each
    (:func:`extension` of that map: the gain every direction the pairs move the vertex in shows)."""
    w = w[..., None]
    el, eh = (jnp.broadcast_to(e[:, None], r.shape) for e in (ext_low, ext_high))
    return r + w * (low - r) + (1.0 - w) * el * r, r + w * (high - r) + (1.0 - w) * eh * r


def _gated(low: Float[Array, "*K V 3"], high: Float[Array, "*K V 3"], cov: Float[Array, "*K V"], threshold,
           width) -> Float[Array, "*K V 3"]:
    """The gated displacement ``low + c (high − low)`` (:func:`_gate`)."""
    return low + _gate(cov, threshold, width)[..., None] * (high - low)


def _gate(cov: Float[Array, "*K V"], threshold, width) -> Float[Array, "*K V"]:
    """The gate ``c = clip((cov − threshold) / width, 0, 1)`` of :func:`apply_map`."""
    return jnp.clip((cov - threshold) / width, 0.0, 1.0)


def displacement_map(rest: Float[Array, "V 3"], rough: Float[Array, "M V 3"], fine: Float[Array, "M V 3"],
                     adjacency, settings, confidence: Float[Array, " V"] | None = None):
    """The character's displacement map ``(V, 3, 3)`` from M training pairs (``adjacency``:
    :func:`vertex_adjacency`); a :class:`GatedMap` for :class:`GatedSettings` (with ``confidence``
    ``(V,)``, :func:`learn_confidence`, if given; with the pairs' rough displacements for the evidence
    rule and their residuals for the own sculpts, as the settings say). Pairs whose fine shape equals
    the rough one give the identity."""
    if isinstance(settings, GatedSettings):
        if settings.fallback not in ("low", "dt"):
            raise InputError(f"GatedSettings.fallback: expected 'low' or 'dt', got {settings.fallback!r}")
        adjacency = tuple(jnp.asarray(a) for a in adjacency)
        gm = _gated_map(rest, rough, fine, adjacency, settings)
        if confidence is not None:
            gm = gm._replace(confidence=jnp.asarray(confidence, rest.dtype))
        if settings.evidence:
            gm = gm._replace(pairs=rough - rest[None])
        if settings.own_sculpts:  # each pair's residual under the map as it is (apply_map of its rough shape)
            gm = gm._replace(adjacency=adjacency)
            gm = gm._replace(residual=(rough - rest[None], fine - apply_map(rest, rough, gm)))
        return gm
    stats = map_statistics(rest, rough, fine, adjacency, int(settings.smoothing))
    return map_from_statistics(jnp.sum(stats, 0), _training_s2(rest, rough), settings.gain_shrink, settings.map_shrink)


@functools.partial(jax.jit, static_argnames="settings")
def _gated_map(rest, rough, fine, adjacency, settings: GatedSettings) -> GatedMap:
    """:func:`displacement_map` of :class:`GatedSettings`."""
    low, high, rr = _raw_gated(rest, rough, fine, adjacency, settings.low, settings.high)
    return _finish_gated(low, high, rr, adjacency, passes=int(settings.field_passes), fallback=settings.fallback,
                         threshold=jnp.asarray(settings.threshold, rest.dtype),
                         width=jnp.asarray(settings.width, rest.dtype),
                         dead_zone=jnp.asarray(settings.dead_zone, rest.dtype))


def _raw_gated(rest, rough, fine, adjacency, low: MapSettings, high: MapSettings):
    """The two maps before their fields are smoothed, and the coverage statistics ``rr`` (the
    smoothed ``Σ r rᵀ`` of the high map's statistics; each smoothing's statistics computed once)."""
    stats = {p: jnp.sum(map_statistics(rest, rough, fine, adjacency, p), 0)
             for p in dict.fromkeys((int(low.smoothing), int(high.smoothing)))}
    s2 = _training_s2(rest, rough)
    a_low, a_high = (map_from_statistics(stats[int(m.smoothing)], s2, m.gain_shrink, m.map_shrink) for m in (low, high))
    return a_low, a_high, stats[int(high.smoothing)][:, :9].reshape(-1, 3, 3)


@functools.partial(jax.jit, static_argnames=("passes", "fallback"))
def _finish_gated(low, high, rr, adjacency, passes: int, fallback: str, threshold, width, dead_zone) -> GatedMap:
    """The :class:`GatedMap` of :func:`_raw_gated`'s arrays: fields smoothed, the fallback applied,
    then the dead zone (:func:`sparse_change`)."""
    low, high = (_smooth(a.reshape(-1, 9), adjacency, passes).reshape(-1, 3, 3) for a in (low, high))
    if fallback == "dt":
        low = jnp.broadcast_to(jnp.eye(3, dtype=low.dtype), low.shape)
    return GatedMap(sparse_change(low, dead_zone), sparse_change(high, dead_zone), rr, threshold, width)


@jax.jit
def _fold_errors(stats, s2, rest, x, y, kappas, mus, gain_only) -> Float[Array, "C K"]:
    """RMSE ``(C, K)`` of one fold's held-out inputs under every combination ``C`` of settings
    (``gain_only``: the gain alone for that combination)."""

    def one(kappa, mu, only):
        mu = jnp.where(only, 1.0, mu)
        a = jnp.where(only, map_from_statistics(stats, s2, kappa, None), map_from_statistics(stats, s2, kappa, mu))
        return _rmse(apply_map(rest, x, a), y)

    return jax.lax.map(lambda c: one(*c), (kappas, mus, gain_only))


def motion_loss(err: Float[Array, " K"], dt: Float[Array, " K"], worse_weight: float) -> Float[Array, ""]:
    """``Σ (e + worse_weight · max(e − d, 0)) / Σ d`` over inputs: the error summed over inputs (large
    motions count more) relative to DT's, plus a hinge on doing worse than DT."""
    return jnp.sum(err + worse_weight * jax.nn.relu(err - dt)) / jnp.sum(dt)


def _folds(rest, rough, fine, seeds, local_per_fold):
    """The held-out folds ``(keep, inputs, targets, DT's RMSE, own)`` (inputs that move, see :func:`learn_map`);
    ``own`` ``(K,)`` bool: the input is made of the held-out pair alone (its scaled copy or a local
    piece of it), not a mix with the kept pairs, whose part of a mix is in-sample for a per-vertex map."""
    n_m = rough.shape[0]
    per_seed = [held_out_data(np.asarray(rest), np.asarray(rough), np.asarray(fine), local_per_fold=local_per_fold,
                              seed=s, covered=False) for s in seeds]
    folds = []
    for h in range(n_m):
        keep = np.array([j for j in range(n_m) if j != h])
        x = jnp.asarray(np.concatenate([f[h][1] for f in per_seed]))
        y = jnp.asarray(np.concatenate([f[h][2] for f in per_seed]))
        own = np.concatenate([np.arange(len(f[h][1])) != 1 for f in per_seed])  # input 1 of a draw: the mix
        dt = _rmse(x, y)
        ok = np.asarray(dt > 1e-12 * max(float(jnp.max(jnp.abs(x - rest[None]))), 1e-300))
        if ok.any():
            folds.append((keep, x[ok], y[ok], dt[ok], own[ok]))
    if not folds:
        raise InputError("learn_map: every fine training shape equals its rough shape: no style to learn")
    return folds


def _errors(rest, rough, fine, adjacency, folds, grid):
    """``(settings, err)``: every combination of ``grid`` in grid order, and the held-out inputs' RMSE
    under each ``(C, K)`` (the inputs of all ``folds`` in turn)."""
    combos = list(itertools.product(grid["gain_shrink"], grid["map_shrink"]))
    kappas = jnp.asarray([k for k, _ in combos], rest.dtype)
    mus = jnp.asarray([1.0 if m is None else m for _, m in combos], rest.dtype)
    gain_only = jnp.asarray([m is None for _, m in combos])
    settings, errs = [], []
    for passes in grid["smoothing"]:
        stats = map_statistics(rest, rough, fine, adjacency, int(passes))
        errs.append(jnp.concatenate([_fold_errors(jnp.sum(stats[keep], 0), _training_s2(rest, rough[keep]), rest, x, y,
                                                  kappas, mus, gain_only) for keep, x, y, *_ in folds], axis=1))
        settings += [MapSettings(int(passes), kappa, mu) for kappa, mu in combos]
    return settings, jnp.concatenate(errs)


def _scores(settings, err, dt, loss, worse_weight):
    """``[(score, mean ratio to DT, MapSettings)]`` per combination (grid order)."""
    losses = jax.vmap(_LOSSES[loss], in_axes=(0, None, None))(err, dt, worse_weight)
    ratios = np.asarray(jnp.mean(err / dt[None], 1))
    return [(float(v), float(r), s) for v, r, s in zip(np.asarray(losses), ratios, settings)]


#: the weight of the hinge on doing worse than DT in the learners' scores
WORSE_WEIGHT = 30.0
#: :func:`tolerant_loss`: how much worse than DT an input may be, and the weight of doing worse below that
WORSE_TOLERANCE = 0.05
SLIGHT_WEIGHT = 10.0
#: :func:`learn_gated_map` keeps DT unless a map's score is below ``1 − MIN_GAIN`` (DT scores 1)
MIN_GAIN = 0.02
#: :func:`worse_floor`: an input counts as worse than DT only by more than this fraction of the rig's
#: bounding-box diagonal too (1e-3 cm on the ICT face, whose diagonal is 25.47 cm)
WORSE_FLOOR = 1e-3 / 25.47


def worse_floor(rest) -> float:
    """The error above DT's below which no input counts as worse, for a rig of ``rest``'s size:
    ``WORSE_FLOOR`` times the diagonal of its bounding box (1e-3 cm on the ICT face)."""
    rest = np.asarray(rest)
    return float(WORSE_FLOOR * np.linalg.norm(rest.max(0) - rest.min(0))) if rest.size else 0.0


def tolerant_loss(err: Float[Array, " K"], dt: Float[Array, " K"], slight_weight: float = SLIGHT_WEIGHT,
                  floor=0.0) -> Float[Array, ""]:
    """``mean(r) + slight_weight · mean(max(r − 1, 0))`` over the ratios ``r = e / d`` to DT, and ``inf``
    if any input is worse than DT by more than ``WORSE_TOLERANCE`` (5 %) **and** by more than ``floor``
    (:func:`worse_floor`: 1e-3 cm on the ICT face; an input whose DT error is nil is not "worse" at 5 x a
    nil error): the score of :func:`learn_gated_map`'s choice. The promise
    that no input is more than 5 % worse than DT is a constraint on the held-out inputs, not a
    weighted hinge (a hinge lets inputs a percent or two worse than DT outweigh a mean gain ten times
    that), and below it doing worse costs ``slight_weight`` (10) per unit of ratio. Where the pairs
    share no style (each adds its own unrelated field), the maps that the folds score best still make
    some held-out input 5 % worse, and the constraint leaves DT."""
    r = err / dt
    worse = (r > 1.0 + WORSE_TOLERANCE) & (err - dt > floor)
    return jnp.where(jnp.any(worse), jnp.inf,
                     jnp.mean(r) + slight_weight * jnp.mean(jax.nn.relu(r - 1.0)))


#: the learners' scores of ``(err, DT's err, worse_weight)`` (the tolerant one has its own weights)
_LOSSES = {"ratio": lambda err, dt, w: task_loss(err / dt, w), "motion": motion_loss,
           "tolerant": lambda err, dt, w: tolerant_loss(err, dt)}


def _check_loss(where: str, argument: str, loss: str) -> None:
    """A clear ``InputError`` unless ``loss`` names one of :data:`_LOSSES`."""
    if loss not in _LOSSES:
        raise InputError(f"{where}: {argument} must be one of {sorted(_LOSSES)}, got {loss!r}")


def learn_map(rest, rough_train, fine_train, triangles, *, grid=None, seeds=tuple(range(5)), local_per_fold: int = 6,
              worse_weight: float = WORSE_WEIGHT, loss: str = "ratio", return_scores: bool = False):
    """Choose the :class:`MapSettings` from the training pairs only (never from test shapes).

    Every combination of ``grid`` (default :data:`GRID`) is scored on held-out training pairs: pair
    ``h`` left out in turn, the map fitted to the others, and applied to the held-out inputs of
    :func:`ctjax._methods.heldout.held_out_data` (``covered=False``: pair ``h`` at random strengths,
    mixed with the others, and cut into ``local_per_fold`` local pieces; one draw per seed in
    ``seeds``). The score, ``loss="ratio"``: :func:`ctjax._methods.heldout.task_loss`, the mean ratio
    of the mapped input's RMSE to the input's own (DT's), plus ``worse_weight`` times the hinge on
    doing worse than DT (every input counts the same: the safe choice); ``loss="motion"``:
    :func:`motion_loss` (large motions count more: the accurate choice). The lowest score wins
    (ties: the first in grid order). Needs two pairs or more.

    Returns the settings, and with ``return_scores`` also a list of ``(score, mean ratio, settings)``
    for every combination, best first.
    """
    _check_loss("learn_map", "loss", loss)
    rest, rough, fine, adjacency = _arrays(rest, rough_train, fine_train, triangles)
    folds = _folds(rest, rough, fine, seeds, local_per_fold)
    settings, err = _errors(rest, rough, fine, adjacency, folds, dict(GRID, **(grid or {})))
    scores = _scores(settings, err, jnp.concatenate([f[3] for f in folds]), loss, worse_weight)
    order = sorted(range(len(scores)), key=lambda i: scores[i][0])  # stable: ties keep grid order
    return (scores[order[0]][2], [scores[i] for i in order]) if return_scores else scores[order[0]][2]


def _arrays(rest, rough_train, fine_train, triangles):
    """The learners' inputs checked (a clear ``InputError`` naming the array) and as float64 arrays."""
    rest = check.vertices(rest, "rest", dtype=np.float64)
    n_v = rest.shape[0]
    triangles = check.triangles(triangles, n_v)
    rough = jnp.asarray(check.vertices(rough_train, "rough_train", n_vertices=n_v, batched=True, dtype=np.float64))
    fine = jnp.asarray(check.vertices(fine_train, "fine_train", n_vertices=n_v, batched=True, dtype=np.float64))
    if rough.shape != fine.shape:
        raise InputError(f"rough_train {rough.shape} and fine_train {fine.shape} differ in shape")
    rest = jnp.asarray(rest)
    if rough.shape[0] < 2:
        raise InputError("learn_map: needs at least two training pairs (each is held out in turn)")
    return rest, rough, fine, vertex_adjacency(triangles, rest.shape[0])


@jax.jit
def _gate_errors(gm: GatedMap, rest, x, y, thresholds, dead_zones, w=None) -> Float[Array, "D N K"]:
    """RMSE ``(D, N, K)`` of the inputs ``x`` under the gated map ``gm`` (no confidence, no own sculpts;
    the evidence rule if ``gm.pairs`` or its weights ``w``, :func:`evidence`, given, computed once for
    many maps) with each of D dead zones (:func:`sparse_change` of both fields) and N thresholds: with
    ``e = rest + low − y`` and ``h = high − low`` per vertex (the two maps' displacements), the squared
    error at gate ``c`` is ``‖e‖² + 2c ⟨e, h⟩ + c² ‖h‖²``, so each threshold costs a few operations per
    vertex (the coverage computed once)."""
    r = x - rest[None]
    if w is None and gm.pairs is not None:
        w = evidence(r, gm.pairs)
    cov = coverage(rest, x, gm.rr)

    def one(dead_zone):
        a_low, a_high = sparse_change(gm.low, dead_zone), sparse_change(gm.high, dead_zone)
        low, high = (jnp.einsum("vij,kvj->kvi", a, r) for a in (a_low, a_high))
        if w is not None:
            low, high = _evidenced(r, low, high, w, extension(a_low, gm.rr), extension(a_high, gm.rr))
        e, h = rest[None] + low - y, high - low
        ee, eh, hh = jnp.sum(e * e, -1), jnp.sum(e * h, -1), jnp.sum(h * h, -1)

        def at(t):
            c = _gate(cov, t, gm.width)
            return jnp.sqrt(jnp.maximum(jnp.mean(ee + c * (2.0 * eh + c * hh), -1), 0.0))

        return jax.vmap(at)(thresholds)

    return jax.lax.map(one, dead_zones)


#: the coverage thresholds :func:`learn_gated_map` chooses from (``-inf``: the accurate map alone,
#: ``inf``: the safe map alone)
THRESHOLDS = (-float("inf"), 0.0, 0.2, 0.35, 0.5, 0.7, float("inf"))
#: the smoothing passes of the maps' fields it chooses from
FIELD_PASSES = (0, 10, 20)
#: the dead zones (:func:`sparse_change`) it chooses from
DEAD_ZONES = (0.0, 0.01, 0.02, 0.05)


def learn_gated_map(rest, rough_train, fine_train, triangles, *, thresholds=THRESHOLDS, field_passes=FIELD_PASSES,
                    dead_zones=DEAD_ZONES, seeds=tuple(range(5)), local_per_fold: int = 6,
                    worse_weight: float = WORSE_WEIGHT, gate_loss: str = "tolerant", safe_map: bool = False,
                    evidence: bool = False, return_scores: bool = False):
    """The gated map that :func:`learn_default_map` (``fit(method="ctjax")``) starts from, learned
    from the training pairs only.

    The held-out folds of :func:`learn_map` hold two kinds of input: the held-out pair alone (scaled,
    or a local piece of it: *own* inputs) and its mixes with the kept pairs, whose kept part is
    in-sample for a map fitted per vertex to those pairs, so mixes reward a tight fit whether or not
    it carries over to a motion the pairs do not show. Hence two proposals of a ``(low, high)`` pair
    of maps, each two :func:`learn_map` choices (``low`` with ``loss="ratio"``: safe; ``high`` with
    ``loss="motion"``: accurate): one scored on every input, one on the own inputs only. The safe map
    is a gain (``map_shrink=None``; ``safe_map=True``: any setting, a 3×3 map too): a gain is a
    property of the skin, which carries over to expressions the pairs do not show, while a turn or a
    bulge belongs to the expression that shows it (a 3×3 safe map carries one expression's bulge onto
    another's motion: ``docs/design-notes.md``). Then the proposal, the gate's threshold
    (:func:`apply_map`; ``-inf``: the accurate map alone), the fields' smoothing, the fallback (the
    low map or DT) and the dead zone (:func:`sparse_change`) are
    chosen from ``proposals × field_passes × ("low", "dt") × dead_zones × thresholds`` on the own inputs
    only, with ``gate_loss`` (:func:`tolerant_loss`; ties: the first in that order). DT itself (an
    infinite threshold with the DT fallback; score 1) is one of the choices, and it is kept unless a
    map scores below ``1 − MIN_GAIN`` (0.98): where the held-out pairs say the maps do worse than DT,
    or better by less than 2 % (which, out of some 300 choices, selection alone can give on pairs that
    share no style), the model is DT. Returns a :class:`GatedSettings`; with ``return_scores`` also
    ``[(score, threshold, field passes, fallback, dead zone, low, high)]``.
    """
    _check_loss("learn_gated_map", "gate_loss", gate_loss)
    rest, rough, fine, adjacency = _arrays(rest, rough_train, fine_train, triangles)
    folds = _folds(rest, rough, fine, seeds, local_per_fold)
    settings, scores = _gated_choice(rest, rough, fine, adjacency, folds, thresholds, field_passes, dead_zones,
                                     worse_weight, gate_loss, safe_map, evidence)
    return (settings, scores) if return_scores else settings


def _gated_choice(rest, rough, fine, adjacency, folds, thresholds, field_passes, dead_zones, worse_weight, gate_loss,
                  safe_map, evidence=False, apply_evidence=None):
    """:func:`learn_gated_map` on its folds: ``(settings, scores)``; ``evidence``: the folds scored under
    the evidence rule, ``apply_evidence`` (default: the same): the settings' own."""
    settings, err = _errors(rest, rough, fine, adjacency, folds, GRID)
    dt = jnp.concatenate([f[3] for f in folds])
    own = np.concatenate([f[4] for f in folds])
    # the safe map is a gain unless safe_map (a turn or a bulge belongs to the expression that shows it)
    safe = np.array([i for i, s in enumerate(settings) if safe_map or s.map_shrink is None])
    proposals = []
    for take in (np.ones_like(own), own):
        low = min(_scores([settings[i] for i in safe], err[safe][:, take], dt[take], "ratio", worse_weight),
                  key=lambda s: s[0])[2]
        high = min(_scores(settings, err[:, take], dt[take], "motion", worse_weight), key=lambda s: s[0])[2]
        if (low, high) not in proposals:
            proposals.append((low, high))

    floor = worse_floor(rest)

    def score(e):
        if gate_loss == "tolerant":
            return float(tolerant_loss(e[own], dt[own], floor=floor))
        return float(_LOSSES[gate_loss](e[own], dt[own], worse_weight))

    # the evidence rule: each fold's inputs' evidenced motion (kept pairs), once for every map scored
    evidenced_inputs = ([_EVIDENCE_JIT(x - rest[None], rough[keep] - rest[None]) for keep, x, *_ in folds]
                        if evidence else None)
    scores = []
    for low, high in proposals:
        scores += _gate_scores(rest, rough, fine, adjacency, folds, low, high, thresholds, field_passes, dead_zones,
                               score, evidenced_inputs)
    # DT (the gate shut, DT's fallback) unless a map wins by MIN_GAIN; ties (to 12 digits: the same
    # outputs, e.g. either fallback with the gate open) go to the first
    fair = [s for s in scores if s[0] <= 1.0 - MIN_GAIN or (s[1] == np.inf and s[3] == "dt")]
    _, threshold, passes, fallback, dead_zone, low, high = min(fair, key=lambda s: round(s[0], 12))
    return GatedSettings(low, high, float(threshold), 0.2, passes, fallback, float(dead_zone),
                         evidence=evidence if apply_evidence is None else apply_evidence, own_sculpts=True), scores


def _gate_scores(rest, rough, fine, adjacency, folds, low, high, thresholds, field_passes, dead_zones, score,
                 evidence=None):
    """``[(score, threshold, field passes, fallback, dead zone, low, high)]`` of the gated maps of
    ``low`` and ``high`` on the held-out folds, ``score`` applied to the RMSE of all the folds' inputs
    (each fold's two maps computed once, then smoothed, cut and gated every way)."""
    adjacency = tuple(jnp.asarray(a) for a in adjacency)
    ts = jnp.asarray(thresholds, rest.dtype)
    dzs = jnp.asarray(dead_zones, rest.dtype)
    zero = jnp.asarray(0.0, rest.dtype)
    err = {}
    for i, (keep, x, y, *_) in enumerate(folds):
        p = None if evidence is None else evidence[i]
        raw = _raw_gated(rest, rough[keep], fine[keep], adjacency, low, high)
        for passes in field_passes:
            for fallback in ("low", "dt"):
                gm = _finish_gated(*raw, adjacency, passes=int(passes), fallback=fallback, threshold=ts[0],
                                   width=jnp.asarray(0.2, rest.dtype), dead_zone=zero)
                err.setdefault((int(passes), fallback), []).append(_gate_errors(gm, rest, x, y, ts, dzs, p))
    return [(score(e), t, passes, fallback, dz, low, high) for (passes, fallback), errs in err.items()
            for per_dz, dz in zip(jnp.concatenate(errs, axis=-1), dead_zones) for e, t in zip(per_dz, thresholds)]

#: :func:`learn_confidence`'s one-ring smoothing passes (the maps' largest statistics smoothing) and prior weight
CONFIDENCE_SMOOTHING = 40
CONFIDENCE_PRIOR = 1.0


def learn_confidence(rest, rough_train, fine_train, triangles, settings: GatedSettings, *, seeds=tuple(range(5)),
                     local_per_fold: int = 6, smoothing: int = CONFIDENCE_SMOOTHING,
                     prior: float = CONFIDENCE_PRIOR) -> np.ndarray:
    """Per vertex, how much of the gated map's change to DT the held-out training pairs support:
    ``(V,)`` in ``[0, 1]``, from the training pairs only (the folds of :func:`learn_gated_map`).

    On the own inputs of the folds (the held-out pair alone, scaled or a local piece: no in-sample
    part), with ``d = gated(x) − x`` the map's change (map fitted to the kept pairs) and ``y − x`` the
    change the target asks for, each input weighted by 1 / its DT error² (as the ratio score): the
    least-squares weight of the change per vertex, on statistics smoothed over ``smoothing`` one-ring
    passes and shrunk toward 1 (the map as chosen) by ``prior`` times the mean evidence::

        w_v = clip((Σ ⟨y − x, d⟩ + p) / (Σ ‖d‖² + p), 0, 1),     p = prior · mean_v Σ ‖d‖²

    So ``w = 0`` (DT) where the maps of the other pairs moved the held-out pair away from its fine
    shape, 1 where they moved it toward it, and 1 where no fold says anything (no held-out pair's
    motion changed there). Returns NumPy; pass it to :func:`displacement_map`.
    """
    rest, rough, fine, adjacency = _arrays(rest, rough_train, fine_train, triangles)
    folds = _folds(rest, rough, fine, seeds, local_per_fold)
    return _confidence(rest, rough, fine, adjacency, folds, settings, smoothing, prior)


def learn_default_map(rest, rough_train, fine_train, triangles, *, seeds=tuple(range(5)),
                      local_per_fold: int = 6, safe_map: bool = False, dead_zones=DEAD_ZONES,
                      gate_loss: str = "tolerant", evidence: bool = True) -> tuple[GatedSettings, np.ndarray]:
    """``fit(method="ctjax")``'s map: :func:`learn_gated_map` (``safe_map``, ``dead_zones`` and
    ``gate_loss`` as there) and then :func:`learn_confidence` of its settings, on the same held-out
    folds (built once), with the pairs' own sculpts (:func:`own_sculpts`) and, with ``evidence`` (the
    default), the evidence rule (:func:`evidence`) on the outputs. The folds score the maps without
    the rule: their inputs are a held-out pair's own motion, which the kept pairs do not show by
    construction, so under the rule nearly every fold input would be DT plus the gain and the folds
    would say little about the maps; the rule then guards the outputs against what the folds cannot
    see (a motion the pairs do not show at a vertex: across theirs, against it or far beyond it).
    Returns ``(settings, confidence (V,))``."""
    _check_loss("learn_default_map", "gate_loss", gate_loss)
    rest, rough, fine, adjacency = _arrays(rest, rough_train, fine_train, triangles)
    folds = _folds(rest, rough, fine, seeds, local_per_fold)
    settings, _ = _gated_choice(rest, rough, fine, adjacency, folds, THRESHOLDS, FIELD_PASSES, tuple(dead_zones),
                                 WORSE_WEIGHT, gate_loss, safe_map, False, bool(evidence))
    # the confidence on the same folds, scored like them (without the evidence rule)
    return settings, _confidence(rest, rough, fine, adjacency, folds, settings._replace(evidence=False),
                                 CONFIDENCE_SMOOTHING, CONFIDENCE_PRIOR)


def _confidence(rest, rough, fine, adjacency, folds, settings, smoothing, prior) -> np.ndarray:
    """:func:`learn_confidence` on its folds."""
    stats = jnp.zeros((rest.shape[0], 2), rest.dtype)
    for keep, x, y, dt, own in folds:
        d = apply_map(rest, x, displacement_map(rest, rough[keep], fine[keep], adjacency, settings)) - x
        w = jnp.asarray(own, rest.dtype) / dt**2
        stats = stats + jnp.stack([jnp.einsum("k,kvc,kvc->v", w, y - x, d), jnp.einsum("k,kvc,kvc->v", w, d, d)], -1)
    stats = _smooth(stats, tuple(jnp.asarray(a) for a in adjacency), int(smoothing))
    p = prior * jnp.mean(stats[:, 1])
    p = jnp.where(p > 0, p, 1.0)  # no fold's map changed anything: the map as chosen
    return np.asarray(jnp.clip((stats[:, 0] + p) / (stats[:, 1] + p), 0.0, 1.0))
