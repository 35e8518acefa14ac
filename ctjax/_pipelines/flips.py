"""Turned-over triangles in a transfer's result: detection, and a repair by reweighted re-solves.

A triangle of a result is *turned over* when its normal points more than 90° away from its rest
normal (``n · n_rest ≤ 0``; a collapsed triangle counts). Some of those are the expression's own:
the source turns the matched triangle over too (the inner lips at ``jawOpen`` or ``mouthRollLower``
on the ICT face). The others the transfer made: Deformation Transfer's least squares trades a
triangle against its neighbours, and where the neighbours' gradients disagree (a lip roll spanned by
a coarse target triangle, or a character whose lips are shaped otherwise) it can fold a triangle that
no source triangle folds. :func:`repair_flips` removes those:

1. a triangle whose *own target gradient* ``G`` already turns it over (its transported normal
   ``cof(G) n_rest`` is more than 90° from ``n_rest``, although none of its source triangles turns
   over; it happens where a coarse target triangle's normal differs from its source triangles' and
   they rotate by nearly 90°) gets ``G ← R G``, ``R`` the smallest rotation that brings the
   transported normal back to ``max_angle`` (80° by default) from the rest normal;
2. every triangle turned over in the current result, and not by its source, has its weight in the
   least squares ``Σ_t w_t ‖T_t(x) − G_t‖²`` multiplied by ``factor``; the pose is solved again;
3. repeated until no such triangle is left, or ``rounds`` times.

Only poses with such triangles are re-solved, one at a time, with the transfer's own solver (the
direct one on CPU; the weights scale the system unevenly, which CG pays for in steps). The result is the
minimiser of a reweighted Deformation Transfer energy, so it stays close to the plain transfer
(measured on a remeshed ICT face: docs/notes.md).
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._solve.solve import check_solve, resolve_solver, solve
from .._solve.system import PoissonSystem
from .._solve.topology import Topology

__all__ = ["FlipReport", "repair_flips", "turned_over"]


def _face_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unit normals ``(*K, T, 3)`` (zero for a collapsed triangle)."""
    v = np.asarray(verts, np.float64)
    e1 = v[..., tris[:, 1], :] - v[..., tris[:, 0], :]
    e2 = v[..., tris[:, 2], :] - v[..., tris[:, 0], :]
    n = np.cross(e1, e2)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)


def turned_over(verts, rest, tris) -> np.ndarray:
    """``(*K, T)`` bool: the triangles of ``verts`` ``(*K, V, 3)`` whose normal is more than 90° from
    their normal in ``rest`` ``(V, 3)`` (collapsed ones included)."""
    tris = np.asarray(tris, np.int64)
    return np.sum(_face_normals(verts, tris) * _face_normals(rest, tris), axis=-1) <= 0


def _cofactor(g: np.ndarray) -> np.ndarray:
    """``cof(G) = det(G) G⁻ᵀ`` for ``(T, 3, 3)``, written out (finite for singular ``G``)."""
    c = np.empty_like(g)
    for i in range(3):
        for j in range(3):
            i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
            c[:, i, j] = g[:, i1, j1] * g[:, i2, j2] - g[:, i1, j2] * g[:, i2, j1]
    return c


def _tilt_back(g: np.ndarray, n_rest: np.ndarray, max_angle: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R G, moved)`` for gradients ``(T, 3, 3)``: where the transported normal ``cof(G) n_rest`` is
    farther than ``max_angle`` (radians) from ``n_rest`` (``moved``, ``(T,)`` bool), ``R`` is the
    smallest rotation taking it back to ``max_angle``; elsewhere ``R = I`` (``G`` unchanged)."""
    m = np.einsum("tij,tj->ti", _cofactor(g), n_rest)
    m_norm = np.linalg.norm(m, axis=1, keepdims=True)
    m = np.where(m_norm > 0, m / np.where(m_norm > 0, m_norm, 1.0), -n_rest)
    axis = np.cross(m, n_rest)
    s = np.linalg.norm(axis, axis=1)
    # m = −n exactly: any axis perpendicular to n
    other = np.where(np.abs(n_rest[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    perp = np.cross(n_rest, other)
    axis = np.where((s > 1e-12)[:, None], axis, perp)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cos = np.sum(m * n_rest, axis=1)
    moved = cos < np.cos(max_angle) - 1e-12
    phi = np.where(moved, np.arctan2(s, cos) - max_angle, 0.0)
    k = np.zeros_like(g)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    r = np.eye(3) + np.sin(phi)[:, None, None] * k + (1 - np.cos(phi))[:, None, None] * (k @ k)
    return r @ g, moved


class FlipReport(NamedTuple):
    """Per pose ``(K,)``: triangles the plain transfer turned over where the source did not
    (``before``), left after the repair (``after``), turned over by the source itself (``by_source``,
    never repaired), with the target gradient tilted back (``tilted``), and re-solves (``rounds``)."""

    before: np.ndarray
    after: np.ndarray
    by_source: np.ndarray
    tilted: np.ndarray
    rounds: np.ndarray


@functools.partial(jax.jit, static_argnames=("solver",))
def _weighted_solve(rest, topology: Topology, weights, t_out, anchor_w, anchor_pos, x_prev, attachment, solver):
    system = PoissonSystem.assemble(rest, topology, weights, attachment)
    rhs = system.rhs(t_out[None]) + anchor_w[None, :, None] * anchor_pos[None]
    x, info = solve(system, anchor_w[None], rhs, x_prev[None], solver)
    return x[0], info


def repair_flips(rest, topology: Topology, t_out, anchor_w, anchor_pos, x, by_source, *, rounds: int = 10,
                 factor: float = 4.0, max_angle_deg: float = 80.0, what: str = "repair_flips", attachment=None,
                 solver: str = "auto"):
    """Remove the triangles a Deformation Transfer turned over that its source does not (module docstring).

    Args:
        rest: the target rest ``(V, 3)``; ``topology``: its :class:`~ctjax._solve.Topology`.
        t_out: the target gradients ``(K, T, 3, 3)`` the transfer solved for.
        anchor_w, anchor_pos: ``(K, V)`` anchor weights and ``(K, V, 3)`` anchor positions, as solved.
        x: the transfer's result ``(K, V, 3)``.
        by_source: ``(K, T)`` bool, the triangles whose source triangles turn over in the pose (left alone).
        rounds, factor, max_angle_deg: the repair's loop (module docstring).
        what: the caller's name, for the error raised if a re-solve does not converge.
        solver: the re-solves' (``"auto"``: direct on CPU, CG on accelerators; ``"cg"``, ``"direct"``).
        attachment: how floating components are placed (:func:`ctjax._solve.parts.attachment`; ``None``:
            they keep their centroids from ``x``).
    Returns:
        ``(x, report)``: the repaired poses ``(K, V, 3)`` (NumPy; poses without such triangles unchanged)
        and a :class:`FlipReport`.
    """
    rest_np = np.asarray(rest, np.float64)
    tris = np.asarray(topology.triangles, np.int64)
    n_rest = _face_normals(rest_np, tris)
    x = np.array(x, dtype=np.float64)
    by_source = np.asarray(by_source, bool)
    k_poses = x.shape[0]
    before, after, tilted, used = (np.zeros(k_poses, np.int64) for _ in range(4))
    max_angle = np.deg2rad(max_angle_deg)
    rest_j = jnp.asarray(rest)
    solver = resolve_solver(solver)
    for k in range(k_poses):
        bad = turned_over(x[k], rest_np, tris) & ~by_source[k]
        before[k] = bad.sum()
        if not bad.any():
            continue
        g = np.array(t_out[k], dtype=np.float64)
        w = np.ones(len(tris))
        fixed_g = np.zeros(len(tris), bool)
        xk = x[k]
        for r in range(rounds):
            g[bad], moved = _tilt_back(g[bad], n_rest[bad], max_angle)
            fixed_g[np.flatnonzero(bad)[moved]] = True
            w[bad] *= factor
            xk_j, info = _weighted_solve(rest_j, topology, jnp.asarray(w, rest_j.dtype), jnp.asarray(g, rest_j.dtype),
                                         jnp.asarray(anchor_w[k]), jnp.asarray(anchor_pos[k]),
                                         jnp.asarray(xk, rest_j.dtype), attachment, solver)
            check_solve(info, f"{what} (flip repair of pose {k}, round {r + 1})")
            xk = np.asarray(xk_j)
            used[k] = r + 1
            bad = turned_over(xk, rest_np, tris) & ~by_source[k]
            if not bad.any():
                break
        x[k] = xk
        after[k] = bad.sum()
        tilted[k] = fixed_g.sum()
    report = FlipReport(before=before, after=after, by_source=by_source.sum(axis=1), tilted=tilted, rounds=used)
    return x, report


def finish_repair(rest, system, t_out, a, p, x, by_source, what: str, solver: str = "auto"):
    """Run :func:`ctjax._pipelines.flips.repair_flips` on a DT result and warn about what it could not repair."""
    out, report = repair_flips(rest, system.topology, t_out, a, p, x, by_source, what=what,
                               attachment=system.attachment, solver=solver)
    left = np.flatnonzero(report.after)
    if len(left):
        warnings.warn(f"{what}: triangles still turned over after the flip repair in pose(s) "
                      f"{left.tolist()[:10]} ({int(report.after.sum())} in all)", RuntimeWarning, stacklevel=3)
    return out, report

