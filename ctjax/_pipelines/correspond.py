"""Deformation Transfer across topologies: triangle correspondence from markers (Sumner & Popović 2004 §5).

The user gives marker pairs ``(source vertex, target vertex)``. The source rest mesh is deformed
towards the target in stages, each a sparse linear least squares in the source vertices and one
Sumner fourth vertex per triangle (docs/method.md §1), with the markers as hard constraints (their source
vertices are eliminated as known values, so they land exactly on their target vertices):

1. ``w_smooth · E_S + w_identity · E_I``: ``E_S = Σ_{i~j} ‖T_i − T_j‖²_F`` over triangles sharing an
   edge, ``E_I = Σ_i ‖T_i − I‖²_F``, ``T_i`` the deformation gradient of source triangle ``i``;
2. for each weight ``w_C`` of ``w_closest`` (``iterations`` times each), the same plus
   ``w_C · E_C``, ``E_C = Σ_v ‖x_v − c_v‖²``, ``c_v`` the *closest valid point*: the point of the target
   surface nearest to the deformed source vertex among the target triangles whose normal is within
   90° of the vertex's normal (vertices with no valid point among ``k_candidates`` candidate triangles
   get no term).

Paper values: ``w_smooth = 1``, ``w_identity = 0.001``, ``w_closest`` rising from 1 to 5000 in four
steps (here geometrically: 1, 17.1, 292, 5000). ``E_C`` has units of length², ``E_S`` and ``E_I`` none,
so both meshes are first divided by the target's mean edge length (``normalise=True``): the weights
then mean the same at any scale (a rig in metres or millimetres gives the same correspondence).

The three coordinates separate (row ``c`` of ``T_i`` only involves coordinate ``c`` of its four
vertices), so each stage is one sparse SPD system ``N x = r`` with three right-hand sides, assembled
from index arrays (no loop over triangles) and factorised once with SuperLU. Closest points come from
a ``scipy.spatial.cKDTree`` of the target triangle centroids (``k_candidates`` nearest, then the exact
point-triangle distance, vectorised).

Triangle correspondence (many-to-many): a pair ``(s, t)`` is kept when the centroids of the deformed
source triangle ``s`` and the target triangle ``t`` are closer than ``radius`` × the smallest height of
``t`` (``2·area / longest edge``) and their normals agree (< 90°). A target triangle with no such pair
gets the nearest source centroid with a compatible normal (the *fallback*; the nearest one at all if
none of the 16 nearest is compatible). Two flat triangles sharing an edge have centroids at least a
third of either's height apart, so ``radius < 1/3`` (default 0.25) makes identical meshes give the
identity correspondence; larger values average the source over a neighbourhood.

Each target vertex also gets a point of the deformed source (the closest valid point, as barycentric
weights on a source triangle): the default anchors of the transfer use it (below).

Deformation Transfer with a correspondence (:func:`deformation_transfer_corresponded`): each target
triangle takes the plain mean of the 3×3 gradients of its matched source triangles (Sumner's choice,
``average="mean"``), or ``average="polar"``: the rotation of the mean of their polar rotations
(projected back onto rotations by one more polar decomposition) times the mean of their stretches,
which does not shrink where matched triangles rotate differently. The solve is the same as the
same-topology DT (the target's :class:`~ctjax._solve.PoissonSystem`). Default anchors, per pose: the
target vertices whose corresponding source point is static, i.e. every source vertex with a non-zero
barycentric weight moves less than 1e-6 × the pose's largest source displacement, held at the target's
rest (none at all: the least-moving vertex); a connected component of the target without one is
placed by its attachment, as in the same-topology DT (:mod:`ctjax._solve.parts`). With identical
meshes this is exactly the same-topology rule (each target vertex's point is its own source vertex),
so the two transfers agree. (Anchoring the target vertices whose matched source *triangles* are all
static would erode the static set by one ring.)

Turned-over triangles: ``repair_flips=True`` re-solves the poses where the transfer turns a target
triangle over (normal > 90° from rest) while none of its matched source triangles turns over in the
pose (:mod:`ctjax._pipelines.flips`); counts on a remeshed ICT face are in docs/notes.md.

Meshes of several connected components (whole heads: docs/heads.md, "Parts across topologies"): the
source components with a marker are corresponded from the markers, each pulled onto the target
components its markers are on; every other source component is carried by its neighbourhood, matched
to the target component it overlaps (by part names too, where given) and registered without markers
(:mod:`ctjax._pipelines.counterparts`), and triangle pairs and vertex points are then looked for within
each matched pair. A source component with no counterpart is left out (``stats["dropped"]``); a target
component with none takes the source points of its nearest matched target vertices
(``stats["target_unmatched"]``), and the transfer places it by its attachment. Non-manifold edges are
accepted: the triangles around such an edge are chained in index order as neighbours for the
smoothness term.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import time
import types
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .._base import validate as check
from .._base.errors import InputError
from .._base.files import FileRuleError, max_file_bytes, npz_arrays, read_regular, write_atomic
from .._base.precision import default_dtype, numpy_boundary
from .._geometry.closest import closest_point_on_triangles, closest_valid_points  # noqa: F401  (re-exported)
from .._geometry.closest import components as _components
from .._geometry.closest import vertex_normals as _vertex_normals
from .._geometry.gradients import deformation_gradients, rest_inverse
from .._linalg.rotation import polar
from .._solve.parts import attachment
from .._solve.solve import solve
from .._solve.system import PoissonSystem
from .._solve.topology import Topology
from .counterparts import (
    MAX_COST,
    _size,
    attachment_levels,
    carry,
    component_names,
    join_level,
    match_level,
    register_affine,
    split_components,
)
from .flips import _face_normals

__all__ = ["Correspondence", "Coverage", "correspond", "deformation_transfer_corresponded", "parts_summary"]

MIN_MARKERS = 3
W_CLOSEST = tuple(float(w) for w in np.geomspace(1.0, 5000.0, 4))
AVERAGES = ("mean", "polar")
_D = np.array([[-1.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 1.0]])
_BARY_TOL = 1e-6  # barycentric weights below this are zero (a point on an edge or at a vertex)


# ---------------------------------------------------------------- small geometry (NumPy, vectorised)


def _mean_edge(verts: np.ndarray, tris: np.ndarray) -> float:
    p = verts[tris]
    return float(np.mean(np.linalg.norm(p - p[:, [1, 2, 0]], axis=2)))


def _edge_neighbours(tris: np.ndarray) -> np.ndarray:
    """Pairs ``(i, j)`` of triangles sharing an edge, ``(P, 2)``. Around a non-manifold edge the
    triangles are chained in index order."""
    e = np.sort(tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(tris)), 3)
    n_v = int(tris.max()) + 1
    key = e[:, 0].astype(np.int64) * n_v + e[:, 1]
    order = np.lexsort((owner, key))
    key, owner = key[order], owner[order]
    same = key[1:] == key[:-1]
    return np.stack([owner[:-1][same], owner[1:][same]], axis=1)


# ---------------------------------------------------------------- the Correspondence object


class Coverage(NamedTuple):
    """``fraction``: target triangles with a direct match (before the fallback); ``counts`` ``(Tt,)``:
    source triangles matched to each target triangle (fallback included, so every count is ≥ 1);
    ``direct`` ``(Tt,)`` bool."""

    fraction: float
    counts: np.ndarray
    direct: np.ndarray


def _readonly(a, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class Correspondence:
    """A many-to-many triangle correspondence between a source and a target mesh (immutable).

    - ``pairs`` ``(P, 2)`` int32: ``(source triangle, target triangle)``, sorted by target then source;
      every target triangle occurs at least once;
    - ``direct`` ``(Tt,)`` bool: the target triangle had a pair within ``radius`` (no fallback);
    - ``deformed_source`` ``(Vs, 3)``: the source rest deformed onto the target (last stage);
    - ``source_triangles`` ``(Ts, 3)``, ``target_rest`` ``(Vt, 3)``, ``target_triangles`` ``(Tt, 3)``;
    - ``vertex_triangle`` ``(Vt,)`` int32 and ``vertex_weights`` ``(Vt, 3)``: each target vertex's
      closest valid point on the deformed source, as barycentric weights on a source triangle;
    - ``markers`` ``(M, 2)`` int32 ``(source vertex, target vertex)``;
    - ``params`` and ``stats``: JSON-able mappings (the parameters used; timings, residuals, counts).
    """

    pairs: np.ndarray
    direct: np.ndarray
    deformed_source: np.ndarray
    source_triangles: np.ndarray
    target_rest: np.ndarray
    target_triangles: np.ndarray
    vertex_triangle: np.ndarray
    vertex_weights: np.ndarray
    markers: np.ndarray
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    stats: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    _ARRAYS = {"pairs": np.int32, "direct": bool, "deformed_source": np.float64, "source_triangles": np.int32,
               "target_rest": np.float64, "target_triangles": np.int32, "vertex_triangle": np.int32,
               "vertex_weights": np.float64, "markers": np.int32}

    def __post_init__(self):
        for name, dtype in self._ARRAYS.items():
            object.__setattr__(self, name, _readonly(getattr(self, name), dtype))
        for name in ("params", "stats"):
            object.__setattr__(self, name, types.MappingProxyType(json.loads(json.dumps(dict(getattr(self, name))))))
        n_s, n_t = len(self.source_triangles), len(self.target_triangles)
        p = self.pairs
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
            raise InputError(f"correspondence: pairs must have shape (P, 2), got {p.shape}")
        if p.min() < 0 or p[:, 0].max() >= n_s or p[:, 1].max() >= n_t:
            raise InputError("correspondence: a pair indexes a triangle outside the meshes")
        if np.bincount(p[:, 1], minlength=n_t).min() == 0:
            raise InputError("correspondence: a target triangle has no source triangle")
        if self.direct.shape != (n_t,) or self.vertex_triangle.shape != (len(self.target_rest),):
            raise InputError("correspondence: per-target arrays do not match the target mesh")
        if self.vertex_triangle.min() < 0 or self.vertex_triangle.max() >= n_s:
            raise InputError("correspondence: vertex_triangle indexes a triangle outside the source")

    @property
    def n_source_vertices(self) -> int:
        return len(self.deformed_source)

    def parts_summary(self) -> list[str]:
        """Lines naming what was matched (:func:`parts_summary`)."""
        return parts_summary(self)

    def coverage(self) -> Coverage:
        counts = np.bincount(self.pairs[:, 1], minlength=len(self.target_triangles))
        return Coverage(float(self.direct.mean()), counts, self.direct.copy())

    def save(self, path, *, force: bool = False) -> Path:
        """Write an ``.npz`` (no pickles), atomically: a temporary file in the same folder, then ``os.replace``.
        An existing file is replaced only with ``force=True`` (:class:`InputError` otherwise)."""
        path = Path(path)
        if not force and (path.exists() or path.is_symlink()):
            raise InputError(f"{path}: already exists; pass force=True to overwrite it")
        buf = io.BytesIO()
        arrays = {name: getattr(self, name) for name in self._ARRAYS}
        arrays["meta"] = np.array(json.dumps({"params": dict(self.params), "stats": dict(self.stats),
                                              "format": "ctjax.Correspondence/1"}))
        np.savez(buf, **arrays)
        return write_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> "Correspondence":
        """A correspondence written by :meth:`save`: a regular file of at most ``ctjax``'s file cap
        (``CTJAX_MAX_FILE_BYTES``), each array's header checked before it is read (no pickles)."""
        try:
            limit = max_file_bytes()
            raw = read_regular(path, limit=limit)
            data = npz_arrays(raw, limit=limit, spent=len(raw))
        except FileRuleError as e:
            raise InputError(f"{path}: cannot read a correspondence: {e}") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise InputError(f"{path}: cannot read a correspondence ({e})") from None
        missing = [k for k in (*cls._ARRAYS, "meta") if k not in data]
        if missing:
            raise InputError(f"{path}: not a ctjax correspondence (missing {', '.join(missing)})")
        meta = json.loads(str(data.pop("meta")))
        return cls(**data, params=meta.get("params", {}), stats=meta.get("stats", {}))

    def render(self, path, *, dpi: int = 110, panel_inches: float = 3.2) -> Path:
        """A front view (PNG, matplotlib Agg): the target shaded with the deformed source's edges over
        it and the markers (left), and the target coloured by coverage (right: blue = a direct match,
        orange = fallback)."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401  (Agg, headless)
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure

        from .._base.render import _GREY, _draw_mesh, _limits, _save

        tv, tt = self.target_rest, self.target_triangles
        sv, st = self.deformed_source, self.source_triangles
        limits = _limits([tv, sv])
        aspect = (limits[3] - limits[2]) / (limits[1] - limits[0])
        fig = Figure(figsize=(2 * panel_inches, panel_inches * aspect + 0.5), dpi=dpi)
        fig.patch.set_facecolor("white")
        ax = fig.add_subplot(1, 2, 1)
        _draw_mesh(ax, tv, tt, np.broadcast_to(_GREY, (len(tt), 3)), limits)
        front = _face_normals(sv, st)[:, 2] > 0
        e = np.unique(np.sort(st[front][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
        ax.add_collection(LineCollection(sv[e][:, :, :2], colors="tab:red", linewidths=0.15, alpha=0.7))
        m_s, m_t = sv[self.markers[:, 0]], tv[self.markers[:, 1]]
        ax.scatter(m_t[:, 0], m_t[:, 1], s=9, c="tab:blue", marker="o", zorder=3, label="target marker")
        ax.scatter(m_s[:, 0], m_s[:, 1], s=9, c="black", marker="x", zorder=4, linewidths=0.6, label="source marker")
        ax.set_title(f"deformed source (red) over target; {len(self.markers)} markers", fontsize=8)
        ax = fig.add_subplot(1, 2, 2)
        rgb = np.where(self.direct[:, None], [[0.35, 0.55, 0.85]], [[0.95, 0.55, 0.15]])
        _draw_mesh(ax, tv, tt, rgb, limits)
        cov = self.coverage()
        ax.set_title(f"coverage {100 * cov.fraction:.1f} % direct, {len(self.pairs)} pairs", fontsize=8)
        fig.subplots_adjust(left=0.01, right=0.99, top=0.9, bottom=0.01, wspace=0.03)
        return _save(fig, path)


# ---------------------------------------------------------------- input checks


def _check_markers(markers, n_source: int, n_target: int) -> tuple[np.ndarray, list[str]]:
    """Markers as ``(M, 2)`` int, with a label per marker for messages (``marker 3`` or ``marker 'nose'``)."""
    if isinstance(markers, Mapping):
        labels = [f"marker {k!r}" for k in markers]
        rows = list(markers.values())
    else:
        rows = markers
        labels = None
    try:
        m = np.asarray(rows)
    except (TypeError, ValueError) as e:
        raise InputError(f"markers: cannot read as (source vertex, target vertex) pairs ({e})") from None
    if m.size == 0:
        raise InputError(f"markers: none given; at least {MIN_MARKERS} (source vertex, target vertex) pairs are needed")
    if m.ndim != 2 or m.shape[1] != 2:
        raise InputError(f"markers: expected (source vertex, target vertex) pairs, shape (M, 2), got {m.shape}")
    if labels is None:
        labels = [f"marker {i}" for i in range(len(m))]
    if not np.issubdtype(m.dtype, np.integer):
        ok = np.issubdtype(m.dtype, np.floating) and np.all(np.isfinite(m)) and np.all(m == np.round(m))
        if not ok:
            raise InputError(f"markers: vertex ids must be integers, got dtype {m.dtype}")
    m = m.astype(np.int64)
    for col, n, what in ((0, n_source, "source"), (1, n_target, "target")):
        bad = (m[:, col] < 0) | (m[:, col] >= n)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"markers: {labels[i]} ({m[i, 0]}, {m[i, 1]}): {what} vertex {m[i, col]} is outside "
                             f"[0, {n})")
    for col, what, why in ((0, "source", "one vertex cannot be pinned to two places"),
                           (1, "target", "pinning two source vertices to one point collapses the mesh between them")):
        _, first, counts = np.unique(m[:, col], return_index=True, return_counts=True)
        if (counts > 1).any():
            v = int(m[first[np.argmax(counts > 1)], col])
            i, j = np.flatnonzero(m[:, col] == v)[:2]
            raise InputError(f"markers: {labels[i]} and {labels[j]} use the same {what} vertex {v} ({why})")
    if len(m) < MIN_MARKERS:
        raise InputError(f"markers: {len(m)} given, at least {MIN_MARKERS} needed (three non-collinear markers fix "
                         "the source's rotation, scale and position relative to the target)")
    return m, labels


def _check_spread(points: np.ndarray, what: str) -> None:
    s = np.linalg.svd(points - points.mean(0), compute_uv=False)
    if s[0] == 0 or s[1] <= 1e-6 * s[0]:
        raise InputError(f"markers: the {what} markers are all on one line (or one point); at least three "
                         "non-collinear markers are needed")


# ---------------------------------------------------------------- the staged least squares


def _frame_coefficients(rest: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """``a`` ``(T, 3, 4)``: row ``c`` of ``T_i`` is ``a_i · (x1, x2, x3, x4)_c`` (``T_i = Ẽ_i E_rest,i⁻¹``)."""
    p = rest[tris]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    e = np.stack([e1, e2, n / np.sqrt(np.linalg.norm(n, axis=1))[:, None]], axis=2)
    q = np.linalg.inv(e)
    return np.swapaxes(q, 1, 2) @ _D


def _rows_matrix(a: np.ndarray, cols: np.ndarray, n_unknowns: int) -> sp.csr_matrix:
    """Stack ``a`` ``(R, 3, 4)`` over their column ids ``cols`` ``(R, 4)``: a ``(3R, n)`` sparse matrix."""
    r = a.shape[0]
    rows = np.repeat(np.arange(3 * r), 4)
    c = np.repeat(cols, 3, axis=0).reshape(-1)
    return sp.csr_matrix((a.reshape(-1), (rows, c)), shape=(3 * r, n_unknowns))


def _splu(a: sp.spmatrix) -> spla.SuperLU:
    return spla.splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def correspond(source_rest, source_triangles, target_rest, target_triangles, markers, *, w_smooth: float = 1.0,
               w_identity: float = 0.001, w_closest: Sequence[float] = W_CLOSEST, iterations: int = 1,
               normalise: bool = True, radius: float = 0.25, k_candidates: int = 8,
               max_flipped: int = 0, source_parts=None, target_parts=None,
               max_part_cost: float = MAX_COST) -> Correspondence:
    """Triangle correspondence between two meshes of any topology, from marker pairs (Sumner & Popović
    2004 §5; see the module docstring for the method). Whole heads need markers on the main surface
    only: every other source component finds its target counterpart by itself (docs/heads.md).

    Args:
        source_rest: ``(Vs, 3)``; source_triangles: ``(Ts, 3)``; target_rest: ``(Vt, 3)``;
            target_triangles: ``(Tt, 3)``. Both counter-clockwise seen from outside.
        markers: ``(M, 2)`` ``(source vertex, target vertex)`` pairs, or a mapping name → pair;
            ``M ≥ 3``, not all on a line.
        w_smooth, w_identity: weights of the smoothness and identity terms (paper: 1 and 0.001).
        w_closest: the rising closest-point weights of stage 2 (paper: 1 → 5000 in four steps);
            ``()`` stops after stage 1.
        iterations: closest-point updates (and solves) per weight.
        normalise: measure lengths in target mean edge lengths (weights independent of the scale).
        radius: centroid distance for a direct pair, relative to the target triangle's smallest height.
        k_candidates: triangles (nearest centroids) searched for each closest valid point.
        max_flipped: stage-1 triangles allowed to fold (``det T_i ≤ 0``) before the markers are refused.
        source_parts, target_parts: optional ``(Vs,)`` / ``(Vt,)`` part name (or label) of each vertex
            (a rig's object names): a source component whose names occur in the target is matched
            only to target components sharing one.
        max_part_cost: the largest overlap cost (RMS distance / size) of a matched pair of parts.

    Where the source has several connected components, the ones with a marker are corresponded
    from the markers, each onto the target components its markers are on; the others are carried,
    matched and registered (:mod:`ctjax._pipelines.counterparts`). ``stats["parts"]`` lists every
    source component and its counterpart, ``stats["dropped"]`` the source components with none (left
    out of the correspondence), ``stats["target_unmatched"]`` the target components with no source
    counterpart (each target vertex there takes the source point of its nearest matched target
    vertex, so the transfer moves it with its attachment); :func:`parts_summary` writes them out.

    Raises:
        InputError: bad meshes; markers out of range, repeated, fewer than 3, collinear, or folding
            the deformation (the message names the markers nearest to the folded triangles); meshes
            whose normals never agree; part labels of the wrong length.
    """
    t_start = time.perf_counter()
    src, s_tris, tgt, t_tris, m, labels = _checked_meshes(source_rest, source_triangles, target_rest,
                                                          target_triangles, markers)
    s_labels = _part_labels(source_parts, len(src), "source_parts")
    t_labels = _part_labels(target_parts, len(tgt), "target_parts")
    params = {"w_smooth": check.positive(w_smooth, "w_smooth"), "w_identity": check.positive(w_identity, "w_identity"),
              "w_closest": [check.positive(w, "w_closest") for w in w_closest], "iterations": int(iterations),
              "normalise": bool(normalise), "unit": float(_mean_edge(tgt, t_tris) if normalise else 1.0),
              "radius": float(check.positive(radius, "radius")), "k_candidates": int(k_candidates),
              "max_flipped": int(max_flipped), "max_part_cost": float(check.positive(max_part_cost, "max_part_cost"))}
    if params["iterations"] < 1 or params["k_candidates"] < 1 or params["max_flipped"] < 0:
        raise InputError("iterations and k_candidates must be ≥ 1, max_flipped ≥ 0")
    unit, k_c = params["unit"], params["k_candidates"]
    n_sc, s_comp = _components(s_tris, len(src))
    n_tc, t_comp = _components(t_tris, len(tgt))
    s_parts, t_parts = split_components(s_tris, s_comp, n_sc, s_labels), split_components(t_tris, t_comp, n_tc,
                                                                                          t_labels)
    s_names, t_names = component_names(s_parts, s_labels), component_names(t_parts, t_labels)
    marked = [int(c) for c in np.unique(s_comp[m[:, 0]]) if s_parts[c].triangles.size]
    if not marked:
        raise InputError("markers: no marker is on a vertex that a source triangle uses")
    on = {c: [int(j) for j in np.unique(t_comp[m[s_comp[m[:, 0]] == c, 1]]) if t_parts[j].triangles.size]
          for c in marked}
    for c in marked:
        if not on[c]:
            first = int(m[s_comp[m[:, 0]] == c, 0][0])
            raise InputError(f"markers: the markers on source {s_names[c]} (vertex {first} among them) all pin it "
                             "to target vertices that no target triangle uses")

    # 1. the marked components (the skin), from the markers, each onto the target components its markers are on
    main_t = np.concatenate([s_parts[c].triangles for c in marked])
    used = np.zeros(len(src), bool)
    used[s_tris[main_t].reshape(-1)] = True
    ls = _StagedSystem.build(src / unit, s_tris[main_t], m[:, 0], tgt[m[:, 1]] / unit, used, params["w_smooth"],
                             params["w_identity"])
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    x = ls.solve(0.0, None, None)
    timings["stage1_s"] = time.perf_counter() - t0
    flipped = _check_folds(main_t[ls.folded(x)], src, s_tris, m, labels, params["max_flipped"])
    t0 = time.perf_counter()
    groups = [(s_parts[c].vertices, t_tris[np.concatenate([t_parts[j].triangles for j in on[c]])]) for c in marked]
    x, history = _closest_point_stages(ls, x, s_tris[main_t], tgt / unit, groups, used, params)
    timings["stage2_s"] = time.perf_counter() - t0
    deformed = x[:len(src)] * unit
    flipped_final = int(ls.folded(x).size)

    # 2. every other source component: carried, matched, registered
    t0 = time.perf_counter()
    real = np.array([p.triangles.size > 0 for p in s_parts])
    claimed = np.array([not p.triangles.size for p in t_parts])
    for c in marked:
        claimed[on[c]] = True
    by_markers = claimed.copy()
    placed = np.zeros(n_sc, bool)
    placed[marked] = True
    placed_v = np.zeros(len(src), bool)
    placed_v[np.concatenate([s_parts[c].vertices for c in marked])] = True
    counterpart: dict[int, int] = {}
    report = [{"source": s_names[c], "target": ", ".join(t_names[j] for j in on[c]), "how": "markers"}
              for c in marked]
    ids = np.flatnonzero(real)
    t_all = frozenset(np.unique(t_labels).tolist()) if t_labels is not None else frozenset()
    for level in attachment_levels(src, [s_parts[c] for c in ids], placed[ids]):
        level = [int(ids[i]) for i in level]
        at = np.flatnonzero(placed_v)
        carried = {c: carry(src, s_parts[c], at, deformed[at]) for c in level}
        found = match_level(carried, s_parts, tgt, t_parts, ~claimed, t_all, params["max_part_cost"])
        joined = join_level({c: carried[c] for c in level if c not in found}, s_parts, tgt, t_tris, t_parts,
                            ~by_markers & np.array([p.triangles.size > 0 for p in t_parts]), params["max_part_cost"])
        shared = {j for j, _ in joined.values()}  # target parts that take several source parts
        for c in level:
            pts = carried[c]
            if c in found or c in joined:
                j, cost = found[c] if c in found else joined[c]
                claimed[j] = True
                counterpart[c] = j
                # both ways where the two are alike in size; one way onto a target part much larger than
                # this one (a piece of it: sixteen teeth as one mesh)
                alike = _size(tgt[t_parts[j].vertices]) <= 1.25 * _size(pts)
                pts, steps = register_affine(pts, _local_triangles(s_parts[c], s_tris), tgt,
                                             t_tris[t_parts[j].triangles], both_ways=alike and j not in shared)
                pts, frac = _pull_part(pts, s_parts[c], s_tris, tgt, t_tris[t_parts[j].triangles], params)
                report.append({"source": s_names[c], "target": t_names[j], "how": "overlap" if c in found else "joined",
                               "cost": cost, "icp_steps": steps, "valid_fraction": frac})
            else:
                report.append({"source": s_names[c], "target": None, "how": "dropped"})
            deformed[s_parts[c].vertices] = pts
            placed_v[s_parts[c].vertices] = True
    timings["parts_s"] = time.perf_counter() - t0

    # 3. pairs and vertex points, group by group; leftover target components
    t0 = time.perf_counter()
    s_fn = _face_normals(deformed, s_tris)
    t_vn = _vertex_normals(tgt, t_tris)
    main_tree = cKDTree(deformed[s_tris[main_t]].mean(1))
    on_main, unmatched = _leftover_targets(tgt, t_vn, t_parts, claimed, deformed, s_tris[main_t], s_fn[main_t],
                                           main_tree, unit, k_c)
    groups_t = [(main_t, [j for c in marked for j in on[c]] + on_main)]
    for j in dict.fromkeys(counterpart.values()):  # a target part and all the source parts matched to it
        groups_t.append((np.concatenate([s_parts[c].triangles for c, jj in counterpart.items() if jj == j]), [j]))
    pairs, direct, v_tri, v_w, v_valid, n_fallback, n_incompatible = _group_pairs(
        groups_t, deformed, s_tris, s_fn, tgt, t_tris, t_vn, t_parts, params["radius"], k_c)
    timings["pairs_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    counts = np.bincount(pairs[:, 1], minlength=len(t_tris))
    dropped = [s_names[c] for c in np.flatnonzero(real) if c not in marked and c not in counterpart]
    stats = {**timings, "markers": int(len(m)), "flipped_stage1": int(flipped.size),
             "flipped_final": flipped_final, "closest_steps": history, "coverage": float(direct.mean()),
             "fallback": n_fallback, "fallback_incompatible": n_incompatible,
             "pairs": int(len(pairs)), "pairs_per_target_mean": float(counts.mean()),
             "pairs_per_target_max": int(counts.max()), "vertex_points_invalid": int((~v_valid).sum()),
             "marker_residual": float(np.abs(deformed[m[:, 0]] - tgt[m[:, 1]]).max()),
             "source_components": int(real.sum()), "target_components": int(sum(p.triangles.size > 0 for p in t_parts)),
             "parts": report, "dropped": dropped, "target_unmatched": [t_names[j] for j in unmatched],
             "target_on_main": [t_names[j] for j in on_main]}
    return Correspondence(pairs=pairs, direct=direct, deformed_source=deformed, source_triangles=s_tris,
                          target_rest=tgt, target_triangles=t_tris, vertex_triangle=v_tri, vertex_weights=v_w,
                          markers=m, params=params, stats=stats)


def _part_labels(parts, n: int, name: str) -> np.ndarray | None:
    """Per-vertex part names as a ``(n,)`` str array (``None`` stays ``None``)."""
    if parts is None:
        return None
    a = np.asarray(parts)
    if a.shape != (n,):
        raise InputError(f"{name}: expected one part name (or label) per vertex, shape ({n},), got {a.shape}")
    return a.astype(str)


def _local_triangles(part, s_tris) -> np.ndarray:
    """The part's triangles numbered over its own vertices."""
    local = np.full(int(s_tris.max()) + 1, -1)
    local[part.vertices] = np.arange(len(part.vertices))
    return local[s_tris[part.triangles]]


def _pull_part(points, part, s_tris, tgt, t_tris_part, params):
    """The closest-valid-point stages on one registered part (no markers): its vertices ``(n, 3)``
    pulled onto the target component ``t_tris_part``, and the fraction of them that found a valid
    point at the first step (below one half the registration is kept: the part's normals disagree
    with its counterpart's)."""
    unit = params["unit"]
    tris = _local_triangles(part, s_tris)
    n = len(part.vertices)
    if not params["w_closest"]:
        return points, 1.0
    try:
        check.rest_mesh(points, tris, "registered part")
    except InputError:
        return points, 0.0
    ls = _StagedSystem.build(points / unit, tris, np.zeros(0, np.int64), np.zeros((0, 3)), np.ones(n, bool),
                             params["w_smooth"], params["w_identity"])
    x = np.zeros((n + len(tris), 3))
    x[:n] = points / unit
    x, history = _closest_point_stages(ls, x, tris, tgt / unit, [(np.arange(n), t_tris_part)], np.ones(n, bool),
                                       params, strict=False)
    frac = history[0]["valid_fraction"] if history else 1.0
    return (points, frac) if x is None else (x[:n] * unit, frac)


def _leftover_targets(tgt, t_vn, t_parts, claimed, deformed, s_tris_main, s_fn_main, main_tree, unit, k):
    """The unclaimed target components that lie on the deformed main surface (their vertices all
    find a valid point there, RMS distance below a mean target edge): ``on_main``; the others:
    ``unmatched``."""
    on_main, unmatched = [], []
    for j in np.flatnonzero(~claimed):
        v = t_parts[j].vertices
        q, _, _, ok = closest_valid_points(tgt[v], t_vn[v], deformed, s_tris_main, s_fn_main, main_tree, k)
        rms = float(np.sqrt(np.mean(np.sum((q - tgt[v]) ** 2, 1))))
        (on_main if ok.mean() >= 0.9 and rms < unit else unmatched).append(int(j))
    return on_main, unmatched


def _group_pairs(groups, deformed, s_tris, s_fn, tgt, t_tris, t_vn, t_parts, radius, k):
    """Triangle pairs and vertex points within each group ``(source triangles, target components)``;
    target vertices and triangles in no group take those of their nearest grouped target vertex."""
    n_t, n_v = len(t_tris), len(tgt)
    direct = np.zeros(n_t, bool)
    v_tri, v_w, v_valid = np.full(n_v, -1), np.zeros((n_v, 3)), np.zeros(n_v, bool)
    all_pairs = []
    n_fallback = n_incompatible = 0
    cent = deformed[s_tris].mean(1)
    for sid, comps in groups:
        if not comps or not sid.size:
            continue
        tid = np.concatenate([t_parts[j].triangles for j in comps])
        vid = np.concatenate([t_parts[j].vertices for j in comps])
        tree = cKDTree(cent[sid])
        pr, d, nf, ni = _triangle_pairs(s_fn[sid], tree, tgt, t_tris[tid], radius, k)
        all_pairs.append(np.stack([sid[pr[:, 0]], tid[pr[:, 1]]], 1))
        direct[tid] = d
        n_fallback, n_incompatible = n_fallback + nf, n_incompatible + ni
        vt, vw, vv = _vertex_points(tgt[vid], t_vn[vid], deformed, s_tris[sid], s_fn[sid], tree, k)
        v_tri[vid], v_w[vid], v_valid[vid] = sid[vt], vw, vv
    rest = np.flatnonzero(v_tri < 0)
    if rest.size:  # target parts with no counterpart (and unused vertices): the point of the nearest grouped vertex
        have = np.flatnonzero(v_tri >= 0)
        near = have[cKDTree(tgt[have]).query(tgt[rest])[1]]
        v_tri[rest], v_w[rest] = v_tri[near], v_w[near]
    paired = np.zeros(n_t, bool)
    for p in all_pairs:
        paired[p[:, 1]] = True
    lone = np.flatnonzero(~paired)
    if lone.size:
        ps = v_tri[t_tris[lone]].reshape(-1)
        all_pairs.append(np.unique(np.stack([ps, np.repeat(lone, 3)], 1), axis=0))
    pairs = np.concatenate(all_pairs)
    pairs = pairs[np.lexsort((pairs[:, 0], pairs[:, 1]))]
    return pairs, direct, v_tri, v_w, v_valid, n_fallback, n_incompatible


def parts_summary(c: "Correspondence") -> list[str]:
    """Lines naming what the correspondence matched: each source part and its counterpart, the
    source parts dropped, the target parts placed by their attachment (empty for one component)."""
    st = c.stats
    if not st.get("parts") or st.get("source_components", 1) + st.get("target_components", 1) <= 2:
        return []
    lines = []
    for r in st["parts"]:
        if r["how"] == "markers":
            lines.append(f"{r['source']} -> {r['target']} (markers)")
        elif r["how"] == "joined":
            lines.append(f"{r['source']} -> {r['target']} (a piece of it, distance {r['cost']:.3f})")
        elif r["target"] is not None:
            lines.append(f"{r['source']} -> {r['target']} (overlap {r['cost']:.3f})")
    if st.get("dropped"):
        lines.append(f"dropped (no counterpart in the target): {_grouped(st['dropped'])}")
    if st.get("target_unmatched"):
        lines.append(f"target parts with no source counterpart (moved with their attachment): "
                     f"{_grouped(st['target_unmatched'])}")
    return lines


def _grouped(names) -> str:
    """``teeth #1, teeth #2, eyeball_left`` → ``teeth (2 components), eyeball_left``."""
    base: dict[str, int] = {}
    for n in names:
        b = n.split(" #")[0]
        base[b] = base.get(b, 0) + 1
    return ", ".join(b if k == 1 else f"{b} ({k} components)" for b, k in base.items())


def _checked_meshes(source_rest, source_triangles, target_rest, target_triangles, markers):
    """The two rest meshes (int64 triangles) and the markers, checked; with a label per marker."""
    src = check.vertices(source_rest, "source_rest")
    tgt = check.vertices(target_rest, "target_rest")
    s_tris = check.triangles(source_triangles, len(src), "source_triangles").astype(np.int64)
    t_tris = check.triangles(target_triangles, len(tgt), "target_triangles").astype(np.int64)
    check.rest_mesh(src, s_tris, "source_rest")
    check.rest_mesh(tgt, t_tris, "target_rest")
    m, labels = _check_markers(markers, len(src), len(tgt))
    _check_spread(src[m[:, 0]], "source")
    _check_spread(tgt[m[:, 1]], "target")
    return src, s_tris, tgt, t_tris, m, labels


@dataclasses.dataclass(frozen=True, eq=False)
class _StagedSystem:
    """The stages' least squares in the source vertices and fourth vertices (lengths normalised).

    Unknowns: ``Vs`` vertices then ``Ts`` fourth vertices, one column each (the coordinates share the
    matrix). ``base``/``r_base``: ``w_smooth E_S + w_identity E_I``; ``known``: the marker vertices
    (at their target points) and the unused source vertices (at rest), eliminated from the solve."""

    a: np.ndarray          # (Ts, 3, 4): row c of T_i is a_i · (x1, x2, x3, x4)_c
    cols: np.ndarray       # (Ts, 4): the unknowns of each triangle
    base: sp.csr_matrix
    r_base: np.ndarray
    known: np.ndarray
    known_val: np.ndarray
    free: np.ndarray
    n_s: int

    @classmethod
    def build(cls, src_n, s_tris, marker_vertices, marker_points, used, w_smooth, w_identity) -> "_StagedSystem":
        n_s, t_s = len(src_n), len(s_tris)
        n_unk = n_s + t_s
        a = _frame_coefficients(src_n, s_tris)  # (Ts, 3, 4)
        cols = np.concatenate([s_tris, n_s + np.arange(t_s)[:, None]], axis=1)
        nb = _edge_neighbours(s_tris)
        a_s = _rows_matrix(a[nb[:, 0]], cols[nb[:, 0]], n_unk) - _rows_matrix(a[nb[:, 1]], cols[nb[:, 1]], n_unk)
        a_i = _rows_matrix(a, cols, n_unk)
        b_i = np.tile(np.eye(3), (t_s, 1))  # (3 Ts, 3): row 3t+k, coordinate c: δ_kc
        base = (w_smooth * (a_s.T @ a_s) + w_identity * (a_i.T @ a_i)).tocsr()
        r_base = w_identity * (a_i.T @ b_i)
        known, known_val = marker_vertices, marker_points
        free = np.setdiff1d(np.arange(n_unk), known)
        fixed_vertex_free = np.setdiff1d(np.flatnonzero(~used), known)  # unused source vertices: keep at rest
        if fixed_vertex_free.size:
            known = np.concatenate([known, fixed_vertex_free])
            known_val = np.concatenate([known_val, src_n[fixed_vertex_free]])
            free = np.setdiff1d(free, fixed_vertex_free)
        return cls(a, cols, base, r_base, known, known_val, free, n_s)

    def solve(self, w_c: float, target_points: np.ndarray | None, mask: np.ndarray | None) -> np.ndarray:
        """One stage: ``(Vs + Ts, 3)``, with the closest-point term ``w_c Σ mask_v ‖x_v − target_v‖²``."""
        mat, rhs = self.base, self.r_base
        n_unk = mat.shape[0]
        if w_c > 0:
            d = np.zeros(n_unk)
            d[:self.n_s] = w_c * mask
            mat = mat + sp.diags(d)
            rhs = rhs.copy()
            rhs[:self.n_s] += w_c * mask[:, None] * target_points
        mat = mat.tocsr()
        free, known = self.free, self.known
        m_ff = mat[free][:, free]
        rhs_f = rhs[free] - mat[free][:, known] @ self.known_val
        x = np.empty((n_unk, 3))
        x[known] = self.known_val
        x[free] = _splu(m_ff).solve(np.ascontiguousarray(rhs_f))
        return x

    def folded(self, x: np.ndarray) -> np.ndarray:
        """The source triangles that ``x`` folds (``det T_i ≤ 0``)."""
        return np.flatnonzero(np.linalg.det(self.a @ x[self.cols]) <= 0)


def _check_folds(flipped: np.ndarray, src, s_tris, m, labels, max_flipped: int) -> np.ndarray:
    """Refuse markers that fold more than ``max_flipped`` triangles in stage 1, naming the markers
    nearest to the folds."""
    if flipped.size > max_flipped:
        cent = src[s_tris[flipped]].mean(1)
        _, near = cKDTree(src[m[:, 0]]).query(cent)
        ids, cnt = np.unique(near, return_counts=True)
        worst = ids[np.argsort(-cnt, kind="stable")][:3]
        named = ", ".join(f"{labels[i]} ({m[i, 0]} → {m[i, 1]})" for i in worst)
        raise InputError(f"markers: they fold the deformation: {flipped.size} source triangle(s) flip after stage 1 "
                         f"(first: triangle {int(flipped[0])}), nearest to {named}; check that these markers pair "
                         "the same features (left/right, upper/lower) on both meshes")
    return flipped


def _closest_point_stages(ls: _StagedSystem, x, s_tris, tgt_n, groups, used, params, strict: bool = True):
    """Stage 2: for each rising ``w_closest``, pull the source vertices to their closest valid points
    on the target (``iterations`` updates each); ``groups``: ``(source vertex ids, target triangles)``,
    each group's vertices looking on its own triangles only. Returns the last solution and one record
    per step; with ``strict=False`` a first step where fewer than half the vertices find a valid
    point returns ``(None, history)`` instead of raising."""
    n_s = ls.n_s
    prepared = [(ids, tt, _face_normals(tgt_n, tt), cKDTree(tgt_n[tt].mean(1))) for ids, tt in groups]
    history = []
    for w_c in params["w_closest"]:
        for _ in range(params["iterations"]):
            verts = x[:n_s]
            normals = _vertex_normals(verts, s_tris)
            q, valid = verts.copy(), np.zeros(n_s, bool)
            for ids, tt, fn, tree in prepared:
                q[ids], _, _, valid[ids] = closest_valid_points(verts[ids], normals[ids], tgt_n, tt, fn, tree,
                                                                params["k_candidates"])
            valid &= used
            frac = float(valid.sum() / max(used.sum(), 1))
            if not history and frac < 0.5:
                if not strict:
                    return None, [{"w_closest": w_c, "valid_fraction": frac, "mean_distance": float("nan")}]
                raise InputError(f"correspondence: only {100 * frac:.1f} % of the source vertices find a target point "
                                 "whose normal is within 90° of theirs after stage 1; the two meshes' windings may "
                                 "disagree (both must be counter-clockwise seen from outside), or the markers are "
                                 "wrong")
            x = ls.solve(w_c, q, valid.astype(np.float64))
            dist = np.linalg.norm(x[:n_s] - q, axis=1)[valid]
            history.append({"w_closest": w_c, "valid_fraction": frac,
                            "mean_distance": float(dist.mean() * params["unit"]) if dist.size else 0.0})
    return x, history


def _triangle_pairs(s_fn, s_tree, tgt, t_tris, radius: float, k_candidates: int):
    """Pairs ``(P, 2)`` (source, target) with centroids within ``radius`` × the target triangle's
    smallest height and normals within 90°, sorted by target then source; each unmatched target
    triangle gets the nearest compatible source centroid (the fallback). Also returns ``direct``
    ``(Tt,)``, the number of fallbacks and of fallbacks with no compatible candidate."""
    t_cent, t_fn = tgt[t_tris].mean(1), _face_normals(tgt, t_tris)
    p = tgt[t_tris]
    longest = np.linalg.norm(p - p[:, [1, 2, 0]], axis=2).max(1)
    r_t = radius * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) / longest
    near = cKDTree(t_cent).sparse_distance_matrix(s_tree, float(r_t.max()), output_type="ndarray")
    pt, ps = near["i"].astype(np.int64), near["j"].astype(np.int64)
    ok = (np.einsum("pc,pc->p", t_fn[pt], s_fn[ps]) > 0) & (near["v"] < r_t[pt])
    pt, ps = pt[ok], ps[ok]
    direct = np.bincount(pt, minlength=len(t_tris)) > 0
    missing = np.flatnonzero(~direct)
    n_incompatible = 0
    if missing.size:
        k = int(min(max(k_candidates, 16), len(s_fn)))
        _, cand = s_tree.query(t_cent[missing], k=k)
        cand = np.asarray(cand).reshape(len(missing), k)
        good = np.einsum("nkc,nc->nk", s_fn[cand], t_fn[missing]) > 0
        n_incompatible = int((~good.any(1)).sum())
        pick = np.where(good.any(1), np.argmax(good, axis=1), 0)
        ps = np.concatenate([ps, cand[np.arange(len(missing)), pick]])
        pt = np.concatenate([pt, missing])
    order = np.lexsort((ps, pt))
    return np.stack([ps[order], pt[order]], axis=1), direct, int(missing.size), n_incompatible


def _vertex_points(points, normals, deformed, s_tris, s_fn, s_tree, k_candidates: int):
    """Each target vertex's (``points`` ``(N, 3)``, ``normals``) closest valid point on the deformed
    source: its triangle ``(N,)`` (a row of ``s_tris``), barycentric weights ``(N, 3)`` (tiny ones
    zeroed, renormalised) and whether it was valid."""
    _, v_tri, v_w, v_valid = closest_valid_points(points, normals, deformed, s_tris, s_fn, s_tree, k_candidates)
    v_w = np.where(v_w < _BARY_TOL, 0.0, v_w)
    v_w /= v_w.sum(1, keepdims=True)
    return v_tri, v_w, v_valid


# ---------------------------------------------------------------- Deformation Transfer through a correspondence


def _mean_gradients(t_src, pair_s, pair_t, pair_w, n_target: int, average: str):
    """Per-target gradients from per-source ones ``(T_s, 3, 3)`` (one pose)."""
    g = t_src[pair_s]
    if average == "mean":
        return jax.ops.segment_sum(pair_w[:, None, None] * g, pair_t, num_segments=n_target)
    r, s = jax.vmap(polar)(g)
    r_mean = jax.ops.segment_sum(pair_w[:, None, None] * r, pair_t, num_segments=n_target)
    s_mean = jax.ops.segment_sum(pair_w[:, None, None] * s, pair_t, num_segments=n_target)
    return jax.vmap(polar)(r_mean)[0] @ s_mean


@functools.partial(jax.jit, static_argnames=("solver", "average"))
def corresponded_dt_apply(system: PoissonSystem, source_triangles, pair_s, pair_t, pair_w, support, support_w,
                          source_rest, source_poses, target_rest, fixed_anchors, anchor_weight, *,
                          solver: str, average: str):
    """DT core through a correspondence (no input checks; jit/vmap/grad friendly).

    ``support`` ``(Vt, 3)`` source vertices of each target vertex's point, ``support_w`` ``(Vt, 3)``
    their barycentric weights (a component of the target without an anchor is placed by the solve:
    :mod:`ctjax._solve.parts`)."""
    t_out, a, p, x0 = corresponded_dt_system(system, source_triangles, pair_s, pair_t, pair_w, support, support_w,
                                             source_rest, source_poses, target_rest, fixed_anchors,
                                             anchor_weight, average=average)
    return solve(system, a, system.rhs(t_out) + a[..., None] * p, x0, solver)


@functools.partial(jax.jit, static_argnames=("average",))
def corresponded_dt_system(system: PoissonSystem, source_triangles, pair_s, pair_t, pair_w, support, support_w,
                           source_rest, source_poses, target_rest, fixed_anchors, anchor_weight, *, average: str):
    """What :func:`corresponded_dt_apply` solves: per pose the target gradients ``t_out`` ``(K, Tt, 3, 3)``,
    anchor weights ``(K, Vt)``, anchor positions ``(K, Vt, 3)`` and a start ``x0`` ``(K, Vt, 3)``."""
    n_t = system.topology.triangles.shape[0]
    n_v = target_rest.shape[0]
    t_src = deformation_gradients(rest_inverse(source_rest, source_triangles), source_poses, source_triangles)
    t_out = jax.vmap(lambda t: _mean_gradients(t, pair_s, pair_t, pair_w, n_t, average))(t_src)
    disp = source_poses - source_rest[None]  # (K, Vs, 3)
    x0 = target_rest[None] + jnp.einsum("vk,nvkc->nvc", support_w, disp[:, support])
    if fixed_anchors is None:
        norm = jnp.sqrt(jnp.sum(jax.lax.stop_gradient(disp) ** 2, axis=-1))  # (K, Vs)
        moving = jnp.max(jnp.where(support_w[None] > 0, norm[:, support], 0.0), axis=-1)  # (K, Vt)
        static = moving < 1e-6 * jnp.max(norm, axis=1, keepdims=True)
        ids = jnp.arange(n_v)

        def fallback(static_k, moving_k):  # no static vertex at all: the least-moving one (a component
            # without a static vertex is placed by the solve: ctjax._solve.parts)
            return static_k | (~jnp.any(static_k) & (ids == jnp.argmin(moving_k)))

        mask = jax.vmap(fallback)(static, moving)
    else:
        mask = jnp.broadcast_to(fixed_anchors, source_poses.shape[:1] + (n_v,))
    mask = mask | system.topology.orphans[None]
    a = anchor_weight * mask.astype(target_rest.dtype)
    p = jnp.broadcast_to(target_rest, x0.shape)
    return t_out, a, p, x0


def _checked_transfer_meshes(source_rest, source_poses, target_rest, target_triangles, c, dtype):
    """The source rest and poses and the target rest and triangles, checked against the correspondence
    ``c`` (the poses keep their shape: ``(Vs, 3)`` or ``(K, Vs, 3)``)."""
    if not isinstance(c, Correspondence):
        raise InputError(f"correspondence: expected a ctjax Correspondence, got {type(c).__name__}")
    src_rest = check.vertices(source_rest, "source_rest", n_vertices=c.n_source_vertices, dtype=dtype)
    poses = check.vertices(source_poses, "source_poses", n_vertices=c.n_source_vertices, batched=None, dtype=dtype)
    n_v = len(c.target_rest)
    tgt_rest = check.vertices(target_rest, "target_rest", n_vertices=n_v, dtype=dtype)
    tris = check.triangles(target_triangles, n_v, "target_triangles")
    if tris.shape != c.target_triangles.shape or not np.array_equal(tris, c.target_triangles):
        raise InputError(f"target_triangles: not the triangles the correspondence was built for ({len(tris)} here, "
                         f"{len(c.target_triangles)} there)")
    check.rest_mesh(tgt_rest, tris, "target_rest")
    check.rest_mesh(src_rest, c.source_triangles, "source_rest")
    return src_rest, poses, tgt_rest, tris


@numpy_boundary
def deformation_transfer_corresponded(source_rest, source_poses, target_rest, target_triangles,
                                      correspondence: Correspondence, *, anchors=None, anchor_weight=1.0,
                                      solver="auto", average="mean", return_info=False, repair_flips=False):
    """Deformation Transfer through a triangle :class:`Correspondence` (meshes of any topology).

    ``source_rest`` ``(Vs, 3)`` (its triangles are the correspondence's), ``source_poses`` ``(K, Vs, 3)`` or
    ``(Vs, 3)``, ``target_rest`` ``(Vt, 3)``, ``target_triangles`` ``(Tt, 3)`` (those the correspondence was
    built for). Returns the target poses ``(K, Vt, 3)`` (or ``(Vt, 3)``) as NumPy.

    Each target triangle takes the mean of its matched source triangles' gradients (``average="mean"``,
    Sumner's) or a rotation/stretch mean (``"polar"``). Anchors default, per pose, to the target vertices
    whose source point is static (module docstring), held at the target's rest; ``anchors`` (indices or a
    ``(Vt,)`` mask) fixes one set for every pose.

    ``repair_flips=True``: the triangles the transfer turns over (normal > 90° from the target's rest)
    while none of their matched source triangles turns over in the pose are repaired (:mod:`ctjax._pipelines.flips`);
    ``return_info`` then returns ``(poses, info, flip_report)``.
    """
    from .._solve.solve import check_solve, resolve_solver

    c = correspondence
    dtype = default_dtype()
    src_rest, poses, tgt_rest, tris = _checked_transfer_meshes(source_rest, source_poses, target_rest,
                                                               target_triangles, c, dtype)
    single = poses.ndim == 2
    poses = poses[None] if single else poses
    n_v = len(c.target_rest)
    if average not in AVERAGES:
        raise InputError(f"average must be one of {AVERAGES}, got {average!r}")
    fixed = None if anchors is None else jnp.asarray(check.anchors(anchors, n_v))
    weight = check.positive(anchor_weight, "anchor_weight")
    solver = resolve_solver(solver)
    counts = np.bincount(c.pairs[:, 1], minlength=len(tris))
    pair_w = 1.0 / counts[c.pairs[:, 1]]
    topo = Topology.build(tris, n_v)
    system = PoissonSystem.assemble(jnp.asarray(tgt_rest), topo, attachment=attachment(tgt_rest, topo))
    support = c.source_triangles[c.vertex_triangle]
    args = (system, jnp.asarray(c.source_triangles), jnp.asarray(c.pairs[:, 0]), jnp.asarray(c.pairs[:, 1]),
            jnp.asarray(pair_w, dtype), jnp.asarray(support), jnp.asarray(c.vertex_weights, dtype),
            jnp.asarray(src_rest), jnp.asarray(poses), jnp.asarray(tgt_rest), fixed,
            jnp.asarray(weight, dtype))
    x, info = corresponded_dt_apply(*args, solver=solver, average=average)
    check_solve(info, "deformation_transfer_corresponded")
    out = np.asarray(x)
    report = None
    if repair_flips:
        from .flips import finish_repair, turned_over

        t_out, a, p, _ = corresponded_dt_system(*args, average=average)
        src_flipped = turned_over(poses, src_rest, c.source_triangles)  # (K, Ts)
        by_source = np.stack([np.bincount(c.pairs[:, 1], weights=fl[c.pairs[:, 0]], minlength=len(tris)) > 0
                              for fl in src_flipped])
        out, report = finish_repair(tgt_rest, system, t_out, a, p, out, by_source,
                                    "deformation_transfer_corresponded", solver)
    out = out[0] if single else out
    if not return_info:
        return out
    return (out, info, report) if repair_flips else (out, info)
