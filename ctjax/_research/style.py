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
pairs, the tasks of :func:`ctjax._research.learn.held_out_data`), never from test shapes.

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

from .._base.errors import InputError
from .._linalg.mat3 import inv3
from .learn import held_out_data, task_loss

__all__ = ["MapSettings", "apply_map", "displacement_map", "learn_map", "map_statistics", "vertex_adjacency"]


class MapSettings(NamedTuple):
    """The displacement map's settings: one-ring ``smoothing`` passes, ``gain_shrink`` κ > 0 and
    ``map_shrink`` μ > 0 (``None``: the gain alone, no map). See the module text."""

    smoothing: int
    gain_shrink: float
    map_shrink: float | None


#: the settings :func:`learn_map` chooses from (every combination)
GRID = {"smoothing": (0, 5, 10, 20, 40), "gain_shrink": (0.1, 0.3, 1.0, 3.0),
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
    r = rough - rest
    f = fine - rest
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
        return gain[:, None, None] * eye
    lam = map_shrink * s2
    rr = stats[:, :9].reshape(-1, 3, 3) + lam * eye
    fr = stats[:, 9:18].reshape(-1, 3, 3) + (lam * gain)[:, None, None] * eye
    return fr @ jax.vmap(inv3)(rr)  # RR + μ s² I is symmetric positive definite


def _training_s2(rest, rough) -> Float[Array, ""]:
    return jnp.mean(jnp.sum((rough - rest) ** 2, axis=(0, -1)))


def displacement_map(rest: Float[Array, "V 3"], rough: Float[Array, "M V 3"], fine: Float[Array, "M V 3"],
                     adjacency, settings: MapSettings) -> Float[Array, "V 3 3"]:
    """The character's displacement map ``(V, 3, 3)`` from M training pairs (``adjacency``:
    :func:`vertex_adjacency`). Pairs whose fine shape equals the rough one give the identity."""
    stats = map_statistics(rest, rough, fine, adjacency, int(settings.smoothing))
    return map_from_statistics(jnp.sum(stats, 0), _training_s2(rest, rough), settings.gain_shrink, settings.map_shrink)


def apply_map(rest: Float[Array, "V 3"], shapes: Float[Array, "*K V 3"],
              a: Float[Array, "V 3 3"]) -> Float[Array, "*K V 3"]:
    """``rest + A_v (shapes − rest)`` per vertex."""
    return rest + jnp.einsum("vij,...vj->...vi", a, shapes - rest)


def _rmse(pred, truth):
    return jnp.sqrt(jnp.mean(jnp.sum((pred - truth) ** 2, -1), -1))


@jax.jit
def _fold_ratios(stats, s2, rest, x, y, dt, kappas, mus, gain_only) -> Float[Array, "C K"]:
    """RMSE ratios to DT ``(C, K)`` of one fold's held-out inputs under every combination ``C`` of
    settings (``gain_only``: the gain alone for that combination)."""

    def one(kappa, mu, only):
        mu = jnp.where(only, 1.0, mu)
        a = jnp.where(only, map_from_statistics(stats, s2, kappa, None), map_from_statistics(stats, s2, kappa, mu))
        return _rmse(apply_map(rest, x, a), y) / dt

    return jax.lax.map(lambda c: one(*c), (kappas, mus, gain_only))


def learn_map(rest, rough_train, fine_train, triangles, *, grid=None, seeds=tuple(range(5)), local_per_fold: int = 6,
              worse_weight: float = 30.0, return_scores: bool = False):
    """Choose the :class:`MapSettings` from the training pairs only (never from test shapes).

    Every combination of ``grid`` (default :data:`GRID`) is scored on held-out training pairs: pair
    ``h`` left out in turn, the map fitted to the others, and applied to the held-out inputs of
    :func:`ctjax._research.learn.held_out_data` (``covered=False``: pair ``h`` at random strengths,
    mixed with the others, and cut into ``local_per_fold`` local pieces; one draw per seed in
    ``seeds``). The score is :func:`ctjax._research.learn.task_loss`: the mean ratio of the mapped
    input's RMSE to the input's own (DT's), plus ``worse_weight`` times the hinge on doing worse than
    DT. The lowest score wins (ties: the first in grid order). Needs two pairs or more.

    Returns the settings, and with ``return_scores`` also a list of ``(score, mean ratio, settings)``
    for every combination, best first.
    """
    rest = jnp.asarray(rest, jnp.float64)
    rough = jnp.asarray(rough_train, jnp.float64)
    fine = jnp.asarray(fine_train, jnp.float64)
    n_m = rough.shape[0]
    if n_m < 2:
        raise InputError("learn_map: needs at least two training pairs (each is held out in turn)")
    grid = dict(GRID, **(grid or {}))
    adjacency = vertex_adjacency(triangles, rest.shape[0])
    per_seed = [held_out_data(np.asarray(rest), np.asarray(rough), np.asarray(fine), local_per_fold=local_per_fold,
                              seed=s, covered=False) for s in seeds]
    folds = []
    for h in range(n_m):
        keep = np.array([j for j in range(n_m) if j != h])
        x = jnp.asarray(np.concatenate([f[h][1] for f in per_seed]))
        y = jnp.asarray(np.concatenate([f[h][2] for f in per_seed]))
        dt = _rmse(x, y)
        ok = np.asarray(dt > 1e-12 * max(float(jnp.max(jnp.abs(x - rest))), 1e-300))
        if ok.any():
            folds.append((keep, x[ok], y[ok], dt[ok], _training_s2(rest, rough[keep])))
    if not folds:
        raise InputError("learn_map: every fine training shape equals its rough shape: no style to learn")
    combos = list(itertools.product(grid["gain_shrink"], grid["map_shrink"]))
    kappas = jnp.asarray([k for k, _ in combos], rest.dtype)
    mus = jnp.asarray([1.0 if m is None else m for _, m in combos], rest.dtype)
    gain_only = jnp.asarray([m is None for _, m in combos])
    scores = []
    for passes in grid["smoothing"]:
        stats = map_statistics(rest, rough, fine, adjacency, int(passes))
        ratios = jnp.concatenate([_fold_ratios(jnp.sum(stats[keep], 0), s2, rest, x, y, dt, kappas, mus, gain_only)
                                  for keep, x, y, dt, s2 in folds], axis=1)  # (combos, inputs)
        losses = jax.vmap(task_loss, in_axes=(0, None))(ratios, worse_weight)
        for (kappa, mu), loss, r in zip(combos, np.asarray(losses), np.asarray(jnp.mean(ratios, 1))):
            scores.append((float(loss), float(r), MapSettings(int(passes), kappa, mu)))
    best = min(range(len(scores)), key=lambda i: scores[i][0])
    order = sorted(range(len(scores)), key=lambda i: scores[i][0])
    return (scores[best][2], [scores[i] for i in order]) if return_scores else scores[best][2]
