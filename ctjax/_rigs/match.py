"""Two rigs of one mesh matched: a joint weld of two exports, and a renumbering of the vertices.

Two files of one mesh need not hold the same vertex list. An exporter splits vertices (seams, flat
shading) and a reader welds them back (:mod:`ctjax._rigs.weld`), but that weld is decided by each
file's own positions and shapes, so one mesh can weld differently in two files (a pair that a key
moves apart in one file and not in the other; a pair that another identity makes coincide). Another
tool may also number the vertices, corners or objects in another order. :func:`match_rigs` finds
the correspondence, exactly and combinatorially (never by nearest positions):

1. **The same triangles**: nothing to do.
2. **A joint weld**: both rigs were read from glTF files whose objects (by name) hold the same
   number of triangles. The files' own triangles are compared corner by corner: a corner of one
   file is the same corner of the other. Two corners are one vertex where *both* rigs welded them,
   and a file vertex is never split. The rigs are rebuilt on that weld, and then hold the same
   triangles. Refused (the rigs kept) when a file vertex of one file would have to be split, or
   when the joint weld has more than :data:`JOINT_WELD_LIMIT` more vertices than the finer of the
   two welds (two different meshes, each a triangle soup, would pass the first test).
3. **A renumbering**: the triangle lists agree up to a permutation of the vertices (any triangle
   order, corner rotation or winding, object order). Found by colour refinement (1-dimensional
   Weisfeiler-Lehman on the vertex graph), then grown from a seed triangle over the triangle
   adjacency, component by component. Where a mesh has symmetries (a sphere turns into itself), of
   its equally exact matches the one whose rest positions lie closest is taken (pieces largest
   first; from the second on, the first rig's positions moved by the affine map that best takes
   the pieces matched so far onto the second's, so a character scaled or reshaped as a whole
   keeps each of two identical strands on its own).
4. **A joint weld through a renumbering**: the files are numbered otherwise *and* welded otherwise
   (one keeps apart a pair that a key moves apart, the other has no keys and welds it). Each rig
   is welded by its own rest positions alone, every coincident pair made one; those coarse meshes,
   where they are one mesh up to a renumbering (3), pair each triangle of one file with one of the
   other, corner by corner, and the joint weld of 2 is taken on those corners. A glTF rig is split
   into its file vertices where the other file keeps a pair apart; a rig of any other format (an
   OBJ keeps every vertex of the mesh) is never split. Then renumbered as in 3
   (:func:`renumbered_joint_weld`). Not matched where the coarse meshes differ: another identity
   that makes other vertex pairs coincide, with the vertices numbered otherwise.

Otherwise the rigs do not match, and :func:`mismatch_message` says where, object by object.
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque

import numpy as np
from jaxtyping import Int
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .gltf import GltfLayout, _map_polygons, _readonly, _stored_polygons
from .rig import Rig

__all__ = ["JOINT_WELD_LIMIT", "Match", "joint_weld", "match_rigs", "mismatch_message", "renumbered_joint_weld",
           "renumbering"]

#: A joint weld is taken only where it has at most this fraction more vertices than the finer of the
#: two rigs' own welds (the ICT head exported with keys and as another identity without: 2 more than
#: 26,700, also flat-shaded).
JOINT_WELD_LIMIT = 0.01

#: Seed candidates tried per component where a mesh's symmetries leave several exact matches.
SEED_CANDIDATES = 24


@dataclasses.dataclass(frozen=True, eq=False)
class Match:
    """How two rigs were matched (:func:`match_rigs`).

    Attributes:
        first: the first rig (rebuilt on the joint weld where there was one).
        second: the second rig on the first's topology: the same triangles and vertex order (its
            positions and shapes renumbered; its layout kept only when it was not renumbered).
        how: ``"same"``, ``"reordered"`` (objects in another order), ``"welded"`` (a joint weld),
            ``"renumbered"`` or ``"welded, renumbered"`` (a joint weld, then renumbered; rules 2 or 4).
        welded: vertices each rig gained by the joint weld ``(first, second)``.
        order: ``(V,)`` int64 where ``how`` includes renumbered: ``second`` vertex ``v`` is vertex
            ``order[v]`` of the second rig as given (rebuilt on the joint weld where there was one);
            else ``None``.
        retriangulated: triangles of quads the second file split along the other diagonal (the
            first's split is used for both).
    """

    first: Rig
    second: Rig
    how: str
    welded: tuple[int, int] = (0, 0)
    order: np.ndarray | None = None
    retriangulated: int = 0

    def describe(self, first: str, second: str) -> str:
        """One line for the user: how ``second`` (its path) was matched to ``first``."""
        if self.how == "same":
            return f"{second} matches {first}: the same mesh ({self.first.n_vertices:,} vertices, the same triangles)"
        said = []
        if self.how == "reordered":
            said.append("the same objects in another order")
        if self.welded != (0, 0) or self.how.startswith("welded"):
            said.append(f"welded jointly (a vertex pair is welded only where both files weld it: "
                        f"{self.welded[0]} vertices more in {first}, {self.welded[1]} in {second})")
        if self.retriangulated:
            said.append(f"{self.retriangulated // 2} quad(s) split along the other diagonal in {second} "
                        f"({first}'s split is used)")
        if self.order is not None:
            said.append(f"its vertices renumbered to those of {first} (the same triangles, numbered in another order)")
        return f"{second} matches {first}: one mesh, " + "; ".join(said) + f"; {self.first.n_vertices:,} vertices"


def same_topology(a: Rig, b: Rig) -> bool:
    """The same vertex count and the same triangles in the same order."""
    return a.n_vertices == b.n_vertices and np.array_equal(a.triangles, b.triangles)


def match_rigs(a: Rig, b: Rig) -> Match | None:
    """Match ``b`` to ``a`` (see the module docstring); ``None`` where they do not match.

    Returns:
        A :class:`Match` whose ``second`` has ``first``'s triangles and vertex order.
    """
    if same_topology(a, b):
        return Match(a, b, "same")
    given_a, given_b = a, b
    welded = joint_weld(a, b)
    how, gained = "", (0, 0)
    if welded is not None:
        a2, b2 = welded
        gained = (a2.n_vertices - a.n_vertices, b2.n_vertices - b.n_vertices)
        a, b, how = a2, b2, "welded"
    if a.parts != b.parts and sorted(a.parts) == sorted(b.parts):
        b = b.select_parts(a.parts)[0]  # objects in another order: the first's order
    if same_topology(a, b):
        return Match(a, b, how or "reordered", gained)
    split = retriangulated(a, b)
    if split is not None:
        return Match(a, on_topology(b, a), how or "retriangulated", gained, retriangulated=split)
    order = renumbering(a, b)
    if order is None and welded is None:
        rewelded = _renumbered_joint_weld(given_a, given_b)
        if rewelded is not None:
            a, b, order = rewelded
            gained = (a.n_vertices - given_a.n_vertices, b.n_vertices - given_b.n_vertices)
            if a.parts != b.parts and sorted(a.parts) == sorted(b.parts):
                b, index = b.select_parts(a.parts)
                order = None if order is None else np.argsort(index)[order]
            if order is None or not _renumbers(a, b, order):
                order = renumbering(a, b)
            how = "welded"
    if order is None:
        return None
    return Match(a, renumbered(b, a, order), f"{how}, renumbered" if how else "renumbered", gained, order)


def _renumbers(a: Rig, b: Rig, order: np.ndarray) -> bool:
    """Whether ``order`` turns ``b``'s triangles into ``a``'s (as sets of vertex triples)."""
    if a.n_vertices != b.n_vertices or len(a.triangles) != len(b.triangles):
        return False
    mapped, want = np.sort(order[a.triangles], axis=1), np.sort(b.triangles, axis=1)
    return np.array_equal(mapped[np.lexsort(mapped.T[::-1])], want[np.lexsort(want.T[::-1])])


def retriangulated(a: Rig, b: Rig) -> int | None:
    """The number of triangles ``b`` splits otherwise than ``a`` on the same vertices, or ``None``.

    Accepted only where the triangles that differ pair up, in each rig, into quads (two triangles
    sharing an edge) and both rigs have the same quads: a quad split along its other diagonal."""
    if a.n_vertices != b.n_vertices or len(a.triangles) != len(b.triangles) or a.parts != b.parts \
            or not np.array_equal(a.vertex_part, b.vertex_part):
        return None
    sa, sb = np.sort(a.triangles, axis=1), np.sort(b.triangles, axis=1)
    n = a.n_vertices
    ka = (sa[:, 0].astype(np.int64) * n + sa[:, 1]) * n + sa[:, 2]
    kb = (sb[:, 0].astype(np.int64) * n + sb[:, 1]) * n + sb[:, 2]
    only_a, only_b = sa[~np.isin(ka, kb)], sb[~np.isin(kb, ka)]
    if len(only_a) != len(only_b) or len(only_a) % 2:
        return None
    qa, qb = _quads(only_a), _quads(only_b)
    if qa is None or qb is None or qa != qb:
        return None
    return len(only_a)


def _quads(tris: np.ndarray) -> list[tuple[int, ...]] | None:
    """The triangles paired into quads (each sharing an edge with exactly one other of them): the
    sorted list of the quads' sorted vertex sets, or ``None`` where they do not pair so."""
    by_edge: dict[tuple[int, int], list[int]] = {}
    for t, (x, y, z) in enumerate(tris.tolist()):
        for e in ((x, y), (y, z), (x, z)):
            by_edge.setdefault(e, []).append(t)
    partner: dict[int, set[int]] = {t: set() for t in range(len(tris))}
    for ts in by_edge.values():
        if len(ts) == 2:
            partner[ts[0]].add(ts[1])
            partner[ts[1]].add(ts[0])
    quads = []
    for t, ps in partner.items():
        if len(ps) != 1:
            return None
        (u,) = ps
        if partner[u] != {t}:
            return None
        if t < u:
            quads.append(tuple(sorted(set(tris[t].tolist()) | set(tris[u].tolist()))))
    return sorted(quads)


def on_topology(b: Rig, a: Rig) -> Rig:
    """``b``'s positions and shapes on ``a``'s polygons (the same vertices, split otherwise)."""
    return Rig(b.rest, a.polygons, b.names, b.shapes, b.landmarks, source=b.source, parts=a.parts,
               vertex_part=a.vertex_part)


def renumbered(b: Rig, a: Rig, order: np.ndarray) -> Rig:
    """``b``'s positions and shapes on ``a``'s topology: vertex ``v`` is ``b``'s vertex ``order[v]``."""
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    marks = {k: int(inverse[v]) for k, v in b.landmarks.items()}
    return Rig(b.rest[order], a.polygons, b.names, b.shapes[:, order], marks, source=b.source, parts=a.parts,
               vertex_part=a.vertex_part)


# --------------------------------------------------------------------------------------------
# The joint weld


def _corners(rig: Rig) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Per part of a glTF rig: its file triangles ``(T, 3)`` and each file vertex's rig vertex."""
    layout = rig.layout
    if not isinstance(layout, GltfLayout) or layout.part_names != rig.parts or len(layout.parts) != len(rig.parts):
        return None
    return [(np.concatenate([p.triangles + p.start for p in part.prims]), part.to_rig) for part in layout.parts]


def joint_weld(a: Rig, b: Rig) -> tuple[Rig, Rig] | None:
    """Both glTF rigs rebuilt on their joint weld (the module docstring's rule 2), or ``None``.

    Objects are paired by name; an object without a partner, or with another triangle count,
    keeps its own weld. ``None`` when no object changes, when the rigs were not both read from
    glTF, or when the weld cannot be joint (a file vertex would split, or the welds disagree at
    more than :data:`JOINT_WELD_LIMIT` of the vertices).
    """
    ca, cb = _corners(a), _corners(b)
    if ca is None or cb is None:
        return None
    maps_a: list[np.ndarray | None] = [None] * len(a.parts)
    maps_b: list[np.ndarray | None] = [None] * len(b.parts)
    for i, name in enumerate(a.parts):
        if name not in b.parts:
            continue
        j = b.parts.index(name)
        (ta, ra), (tb, rb) = ca[i], cb[j]
        if ta.shape != tb.shape:
            continue
        joint = _joint_part(ta, ra, tb, rb)
        if joint is None:
            return None
        maps_a[i], maps_b[j] = joint
    if all(m is None for m in maps_a):
        return None
    a2, b2 = _rewelded(a, maps_a), _rewelded(b, maps_b)
    finer = max(a.n_vertices, b.n_vertices)
    if max(a2.n_vertices, b2.n_vertices) - finer > JOINT_WELD_LIMIT * finer:
        return None  # the joint weld splits far more than either file: not one mesh (two triangle soups)
    if a2.n_vertices == a.n_vertices and b2.n_vertices == b.n_vertices and same_topology(a, a2) \
            and same_topology(b, b2):
        return None
    return a2, b2


def _joint_part(ta: Int[np.ndarray, "T 3"], ra: Int[np.ndarray, " F"], tb: Int[np.ndarray, "T 3"],
                rb: Int[np.ndarray, " G"], aligned: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """The joint weld of one object: each file vertex's joint vertex, in file ``a`` and ``b``.

    Corner ``(t, k)`` of one file is corner ``(t, k)`` of the other, except where an exporter split a
    quad along its other diagonal (a few corners of that quad then pair two of its vertices). Each
    corner pairs a rig vertex of ``a`` with one of ``b``; a pair seen less often than another pair
    of its ``a`` vertex *and* than another pair of its ``b`` vertex is such a crossed corner and is
    left out. The joint vertices are the remaining distinct pairs, each file vertex on one of them,
    numbered by their first file vertex in ``a``. ``None`` where a file vertex would fall on two
    joint vertices, or a joint vertex has no file vertex in one file. ``aligned``: the corners are
    known to pair exactly (put in line through a renumbering): no corner is taken as crossed.
    """
    if (ra[ta] < 0).any() or (rb[tb] < 0).any():
        return None
    if not aligned:
        tb = _uncrossed(ra[ta], ta, rb[tb], tb)
    pa, pb = ra[ta.ravel()], rb[tb.ravel()]  # each corner's rig vertex
    pairs, pid, count = np.unique(np.stack([pa, pb], axis=1), axis=0, return_inverse=True, return_counts=True)
    pid = pid.ravel()
    best_a = np.zeros(pa.max() + 1, dtype=np.int64)
    best_b = np.zeros(pb.max() + 1, dtype=np.int64)
    np.maximum.at(best_a, pairs[:, 0], count)
    np.maximum.at(best_b, pairs[:, 1], count)
    kept = (count >= best_a[pairs[:, 0]]) | (count >= best_b[pairs[:, 1]]) | aligned
    sure = kept[pid]  # the corners not taken as crossed
    out = []
    for side, (tri, rig_map) in enumerate(((ta, ra), (tb, rb))):
        file_v = tri.ravel()
        per_file = np.full(len(rig_map), -1, dtype=np.int64)
        per_file[file_v[sure]] = pid[sure]
        if not np.array_equal(per_file[file_v[sure]], pid[sure]):  # a file vertex on two joint vertices
            return None
        for f in np.unique(file_v[per_file[file_v] < 0]):  # only crossed corners: its rig vertex's one pair
            options = np.flatnonzero(kept & (pairs[:, side] == rig_map[f]))
            if len(options) != 1:
                return None
            per_file[f] = options[0]
        out.append(per_file)
    used_a, used_b = np.unique(out[0][out[0] >= 0]), np.unique(out[1][out[1] >= 0])
    if not np.array_equal(used_a, used_b):
        return None
    first = np.full(len(pairs), np.iinfo(np.int64).max)
    np.minimum.at(first, out[0][out[0] >= 0], np.flatnonzero(out[0] >= 0))
    rank = np.full(len(pairs), -1, dtype=np.int64)
    rank[used_a[np.argsort(first[used_a], kind="stable")]] = np.arange(len(used_a))
    return tuple(np.where(m >= 0, rank[np.maximum(m, 0)], -1) for m in out)  # type: ignore[return-value]


def renumbered_joint_weld(a: Rig, b: Rig) -> tuple[Rig, Rig] | None:
    """Both rigs rebuilt on their joint weld where their triangles are in another order (the module
    docstring's rule 4), or ``None``.

    The two rigs are first welded each by its own rest positions alone (every coincident pair of
    vertices of an object made one, as a file without keys welds; surfaces that would then only
    touch along an edge of three faces kept apart, as the readers do), and those coarse meshes
    matched by a renumbering (:func:`renumbering`). That pairs each triangle of one file with one of
    the other, corner by corner; the joint weld is then rule 2's, on those corners. A rig read from
    glTF can be split into its file vertices; any other rig (OBJ, USD, ``.npz``, built in code)
    is its own file: its vertices are never split.

    ``None`` when neither rig was read from glTF, when the coarse meshes are not one mesh up to a
    renumbering (another identity making other pairs coincide), when an object of one rig has no
    partner in the other (by name; two rigs of one object each are paired whatever the names),
    when a file vertex would split, when the joint weld has more than :data:`JOINT_WELD_LIMIT`
    more vertices than the finer rig, or when it changes nothing.
    """
    welded = _renumbered_joint_weld(a, b)
    return None if welded is None else welded[:2]


def _renumbered_joint_weld(a: Rig, b: Rig) -> tuple[Rig, Rig, np.ndarray | None] | None:
    """:func:`renumbered_joint_weld`, and the renumbering it found: ``a2``'s vertex ``v`` is ``b2``'s
    vertex ``order[v]`` (``None`` where a vertex on no triangle leaves it open)."""
    if not (isinstance(a.layout, GltfLayout) or isinstance(b.layout, GltfLayout)):
        return None
    if sorted(a.parts) == sorted(b.parts):
        partner_part = [b.parts.index(name) for name in a.parts]
    elif len(a.parts) == len(b.parts) == 1:
        partner_part = [0]  # one object each, named otherwise (an OBJ without groups is 'mesh')
    else:
        return None
    fa, fb = _file_corners(a), _file_corners(b)
    if fa is None or fb is None or any((r[t] < 0).any() for t, r in [*fa, *fb]):
        return None
    coarse_a, coarse_b = _coarse(a, fa), _coarse(b, fb)
    if coarse_a is None or coarse_b is None or len(coarse_a[1]) != len(coarse_b[1]):
        return None
    (ta, rest_a), (tb, rest_b) = coarse_a, coarse_b  # each file corner's coarse vertex, their positions
    if len(ta) != len(tb):
        return None
    order = _renumbering(ta, rest_a, tb, rest_b, len(rest_a))
    if order is None:
        return None
    mapped = order[ta]  # a's triangles in b's coarse numbering
    ka, kb = np.sort(mapped, axis=1), np.sort(tb, axis=1)
    ia, ib = np.lexsort(ka.T[::-1]), np.lexsort(kb.T[::-1])
    if not np.array_equal(ka[ia], kb[ib]):
        return None
    partner = np.empty(len(ta), dtype=np.int64)
    partner[ia] = ib  # a's file triangle t is b's file triangle partner[t]
    col = np.take_along_axis(np.argsort(tb[partner], axis=1), np.argsort(np.argsort(mapped, axis=1), axis=1), axis=1)
    if not np.array_equal(np.take_along_axis(tb[partner], col, axis=1), mapped):
        return None  # two triangles on the same three coarse vertices, or a degenerate one
    part_b = np.repeat(np.arange(len(fb)), [len(t) for t, _ in fb])
    local_b = np.concatenate([t for t, _ in fb])
    maps_a: list[np.ndarray | None] = [None] * len(a.parts)
    maps_b: list[np.ndarray | None] = [None] * len(b.parts)
    start = 0
    for i, (t_a, r_a) in enumerate(fa):
        rows = np.arange(start, start + len(t_a))
        start += len(t_a)
        j = partner_part[i]
        if (part_b[partner[rows]] != j).any():
            return None  # a triangle matched into another object
        t_b = np.take_along_axis(local_b[partner[rows]], col[rows], axis=1)
        joint = _joint_part(t_a, r_a, t_b, fb[j][1], aligned=True)
        if joint is None:
            return None
        maps_a[i], maps_b[j] = joint
    a2, b2 = _rebuilt(a, maps_a), _rebuilt(b, maps_b)
    if a2 is None or b2 is None:
        return None
    finer = max(a.n_vertices, b.n_vertices)
    if max(a2.n_vertices, b2.n_vertices) - finer > JOINT_WELD_LIMIT * finer:
        return None
    if same_topology(a, a2) and same_topology(b, b2):
        return None
    keys = [_joint_keys(r, maps, pairing) for r, maps, pairing in
            ((a2, maps_a, range(len(a.parts))), (b2, maps_b, np.argsort(partner_part)))]
    return a2, b2, _by_key(*keys)


def _joint_keys(rig: Rig, maps: list[np.ndarray | None], pairing) -> np.ndarray | None:
    """``(V,)`` each vertex of a rig rebuilt by :func:`_rebuilt` as ``pair * V + joint id`` (``pair``:
    its object's index in the pairing, the same in both rigs), or ``None`` where one is on no triangle."""
    keys = np.full(rig.n_vertices, -1, dtype=np.int64)
    glb = isinstance(rig.layout, GltfLayout)
    for k, joint in enumerate(maps):
        ids = np.flatnonzero(rig.vertex_part == k)
        if joint is None or len(ids) != (int(joint.max()) + 1 if glb else len(joint)):
            return None
        keys[ids] = int(pairing[k]) * rig.n_vertices + (np.arange(len(ids)) if glb else joint)
    return None if (keys < 0).any() else keys


def _by_key(ka: np.ndarray | None, kb: np.ndarray | None) -> np.ndarray | None:
    """The vertex of ``b`` with each vertex of ``a``'s key, or ``None`` where they are not the same keys."""
    if ka is None or kb is None or len(ka) != len(kb):
        return None
    sb = np.argsort(kb)
    at = np.searchsorted(kb[sb], ka)
    if (at >= len(kb)).any() or not np.array_equal(kb[sb[np.minimum(at, len(kb) - 1)]], ka):
        return None
    return sb[at]


def _file_corners(rig: Rig) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """:func:`_corners` for a glTF rig; for any other, each part's own triangles (in part-local ids)
    and its vertices (the rig is its own file)."""
    corners = _corners(rig)
    if corners is not None:
        return corners
    part = np.asarray(rig.vertex_part)
    label = part[rig.triangles]
    if (label != label[:, :1]).any():
        return None
    out = []
    for k in range(len(rig.parts)):
        ids = np.flatnonzero(part == k)
        out.append((np.searchsorted(ids, rig.triangles[label[:, 0] == k]), ids))
    return out


def _coarse(rig: Rig, corners: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """The rig's file as its reader would weld it without shapes: each object's file vertices welded
    by their rest positions alone, then unwelded where that joins surfaces along an edge of three or
    more faces (as the reader does). Returns ``(T, 3)`` each file corner's coarse vertex (the
    objects' triangles one after the other) and ``(C, 3)`` the coarse vertices' positions; ``None``
    where a triangle collapses."""
    from .weld import overshared_vertices, unweld, weld_map

    tris, rests, start = [], [], 0
    for t, to_rig in corners:
        used = np.zeros(len(to_rig), dtype=bool)
        used[t.ravel()] = True
        rest = rig.rest[np.maximum(to_rig, 0)]
        label, n = weld_map(rest, np.zeros((0, len(rest), 3)), used)
        for _ in range(4):
            touching = overshared_vertices(label[t])
            if not touching.size:
                break
            label, n = unweld(label, touching)
        first = np.flatnonzero(label >= 0)
        first = first[np.unique(label[first], return_index=True)[1]]  # one file vertex per coarse vertex
        tris.append(label[t] + start)
        rests.append(rest[first])
        start += n
    tris_all = np.concatenate(tris)
    s = np.sort(tris_all, axis=1)
    if (s[:, 1:] == s[:, :-1]).any():
        return None
    return tris_all, np.concatenate(rests)


def _rebuilt(rig: Rig, maps: list[np.ndarray | None]) -> Rig | None:
    """A glTF rig rebuilt on the joint weld ``maps`` (:func:`_rewelded`); any other rig itself, where the
    joint weld keeps its vertices (``None`` where it would split one)."""
    if isinstance(rig.layout, GltfLayout):
        return _rewelded(rig, maps)
    for k, joint in enumerate(maps):
        if joint is not None and int(joint.max()) + 1 != int((rig.vertex_part == k).sum()):
            return None
    return rig


def _quad(t0: list[int], t1: list[int]) -> list[int] | None:
    """The boundary cycle ``(u, s1, w, s2)`` of two triangles sharing an edge ``{s1, s2}`` (``u``,
    ``w`` their other corners), in the first one's winding; ``None`` unless they share one edge."""
    shared = [v for v in t0 if v in t1]
    if len(shared) != 2 or len(set(t0) | set(t1)) != 4:
        return None
    k = next(i for i, v in enumerate(t0) if v not in shared)
    u, s1, s2 = t0[k], t0[(k + 1) % 3], t0[(k + 2) % 3]
    return [u, s1, next(v for v in t1 if v not in shared), s2]


def _uncrossed(ca: Int[np.ndarray, "T 3"], ta: Int[np.ndarray, "T 3"], cb: Int[np.ndarray, "T 3"],
               tb: Int[np.ndarray, "T 3"]) -> Int[np.ndarray, "T 3"]:
    """``tb`` with the corners of each quad that file ``b`` split along the other diagonal put in
    line with file ``a``'s: consecutive triangles ``t, t + 1`` that form a quad in both files, but
    whose shared edge sits at other corners, are taken as one quad and its four vertices paired by
    the rotation of ``b``'s boundary cycle onto ``a``'s that keeps most corners (at least 4 of 6).
    ``ca``, ``cb``: the corners' rig vertices; ``ta``, ``tb``: their file vertices."""
    if len(ca) < 2:
        return tb
    share_a = ca[:-1, :, None] == ca[1:, None, :]  # (T-1, 3, 3)
    share_b = cb[:-1, :, None] == cb[1:, None, :]
    two = (share_a.sum(axis=(1, 2)) == 2) & (share_b.sum(axis=(1, 2)) == 2)
    crossed = np.flatnonzero(two & (share_a != share_b).any(axis=(1, 2)))
    if not len(crossed):
        return tb
    tb = tb.copy()
    done = set()
    for t in crossed.tolist():
        if t in done or t - 1 in done:
            continue
        qa = _quad(ca[t].tolist(), ca[t + 1].tolist())
        qb = _quad(cb[t].tolist(), cb[t + 1].tolist())
        if qa is None or qb is None:
            continue
        corners_a, corners_b = ca[t:t + 2].ravel().tolist(), cb[t:t + 2].ravel().tolist()
        scores = [sum(qb[(qa.index(x) + r) % 4] == y for x, y in zip(corners_a, corners_b)) for r in range(4)]
        r = int(np.argmax(scores))
        if scores[r] < 4:
            continue
        file_b = dict(zip(corners_b, tb[t:t + 2].ravel().tolist()))  # b's rig vertex -> its file vertex here
        tb[t:t + 2] = np.array([file_b[qb[(qa.index(x) + r) % 4]] for x in corners_a]).reshape(2, 3)
        done.add(t)
    return tb


def _rewelded(rig: Rig, maps: list[np.ndarray | None]) -> Rig:
    """``rig`` (read from glTF) rebuilt with part ``k``'s file vertices welded by ``maps[k]``
    (part-local joint ids; ``None``: the part's own weld)."""
    layout: GltfLayout = rig.layout
    doc = json.loads(layout.document)
    rest, shapes, polygons, vertex_part, parts, marks = [], [], [], [], [], {}
    start = 0
    for k, part in enumerate(layout.parts):
        own = part.to_rig
        joint = maps[k]
        if joint is None:
            ids = np.flatnonzero(rig.vertex_part == k)
            joint = np.where(own >= 0, own - ids[0], -1) if len(ids) else own
        n = int(joint.max()) + 1
        # each joint vertex's rig vertex: the rig vertex of any of its file vertices
        source = np.zeros(n, dtype=np.int64)
        used = joint >= 0
        source[joint[used]] = own[used]
        rest.append(rig.rest[source])
        shapes.append(rig.shapes[:, source])
        mesh = doc["meshes"][part.mesh]
        extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
        tris = np.concatenate([p.triangles + p.start for p in part.prims])
        poly = _map_polygons(_stored_polygons(extras, tris), joint, float(np.linalg.det(part.linear)) < 0)
        polygons.append(np.where(poly >= 0, poly + start, -1))
        vertex_part.append(np.full(n, k, dtype=np.int64))
        for name, v in rig.landmarks.items():
            hit = np.flatnonzero(source == v)
            if hit.size:
                marks[name] = int(hit[0]) + start
        parts.append(dataclasses.replace(part, to_rig=_readonly(np.where(used, joint + start, -1))))
        start += n
    width = max(p.shape[1] for p in polygons)
    polygons = [np.pad(p, ((0, 0), (0, width - p.shape[1])), constant_values=-1) for p in polygons]
    new_layout = dataclasses.replace(layout, parts=tuple(parts), n_vertices=start)
    return Rig(np.concatenate(rest), np.concatenate(polygons), rig.names, np.concatenate(shapes, axis=1), marks,
               source=rig.source, parts=rig.parts, vertex_part=np.concatenate(vertex_part), layout=new_layout)


# --------------------------------------------------------------------------------------------
# Renumbering


def _edges(tris: np.ndarray, n: int) -> np.ndarray:
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    e = np.sort(e, axis=1)
    return np.unique(e[:, 0].astype(np.int64) * n + e[:, 1], return_index=False)


def _colours(tris_a: np.ndarray, tris_b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Colour refinement of the vertex graphs of both meshes on one palette: ``(V,)`` ints each, or
    ``None`` as soon as the two meshes' colour counts differ (then no renumbering can exist).

    A vertex's colour starts as its (edge count, triangle count) and is refined, until the number
    of colours stops growing, by the multiset of its neighbours' colours (hashed as a sum of one
    random 64-bit word per colour)."""
    rng = np.random.default_rng(0)
    graphs, start = [], []
    for tris in (tris_a, tris_b):
        key = _edges(tris, n)
        i, j = np.concatenate([key // n, key % n]), np.concatenate([key % n, key // n])
        order = np.argsort(i, kind="stable")
        i, j = i[order], j[order]
        heads, starts = np.unique(i, return_index=True)
        graphs.append((j, heads, starts))
        start.append(np.bincount(i, minlength=n) * (3 * len(tris) + 1) + np.bincount(tris.ravel(), minlength=n))
    c = np.unique(np.concatenate(start), return_inverse=True)[1].ravel()
    count = int(c.max()) + 1
    while True:
        if not np.array_equal(np.bincount(c[:n], minlength=count), np.bincount(c[n:], minlength=count)):
            return None
        r = rng.integers(0, 2**63, size=count, dtype=np.uint64)
        sums = []
        for k, (j, heads, starts) in enumerate(graphs):
            s = np.zeros(n, dtype=np.uint64)
            s[heads] = np.add.reduceat(r[c[k * n + j]], starts)
            sums.append(s)
        with np.errstate(over="ignore"):
            key = c.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + np.concatenate(sums)
        new = np.unique(key, return_inverse=True)[1].ravel()
        if int(new.max()) + 1 == count:
            return c[:n], c[n:]
        c, count = new, int(new.max()) + 1


class _Mesh:
    """A triangle mesh's adjacency for the matcher: triangles at each vertex and on each edge."""

    def __init__(self, tris: np.ndarray, n: int):
        self.tris = tris.tolist()
        self.n = n
        self.edge: dict[int, list[int]] = {}
        for t, (x, y, z) in enumerate(self.tris):
            for u, v in ((x, y), (y, z), (z, x)):
                self.edge.setdefault(min(u, v) * n + max(u, v), []).append(t)
        self.at = [[] for _ in range(n)]
        for t, tri in enumerate(self.tris):
            for v in tri:
                self.at[v].append(t)

    def across(self, t: int, u: int, v: int) -> int:
        """The other triangle on edge ``(u, v)`` than ``t``, or -1."""
        for s in self.edge.get(min(u, v) * self.n + max(u, v), ()):
            if s != t:
                return s
        return -1


def renumbering(a: Rig, b: Rig) -> np.ndarray | None:
    """A vertex renumbering that turns ``b``'s triangles into ``a``'s (as sets of vertex triples):
    ``(V,)`` int64 ``order`` with ``a``'s vertex ``v`` being ``b``'s vertex ``order[v]``, or ``None``.

    Exact and combinatorial; among the equally exact matches of a symmetric component, the one whose
    rest positions lie closest (summed squared distance, after the affine map of the pieces matched
    before it) is taken.
    """
    if a.n_vertices != b.n_vertices:
        return None
    return _renumbering(a.triangles, a.rest, b.triangles, b.rest, a.n_vertices)


def _renumbering(tris_a: Int[np.ndarray, "T 3"], rest_a: np.ndarray, tris_b: Int[np.ndarray, "T 3"],
                 rest_b: np.ndarray, n: int) -> np.ndarray | None:
    """:func:`renumbering` on arrays: two meshes of ``n`` vertices each."""
    if len(tris_a) != len(tris_b):
        return None
    colours = _colours(tris_a, tris_b, n)
    if colours is None:
        return None
    ca, cb = colours
    ma, mb = _Mesh(tris_a, n), _Mesh(tris_b, n)
    frequency = np.bincount(ca)
    ncomp, comp = _triangle_components(tris_a)
    sigma: dict[int, int] = {}
    taken: set[int] = set()
    placed = rest_a  # a's positions brought onto b's by the affine map of the pieces matched so far
    for c in np.argsort(-np.bincount(comp, minlength=ncomp), kind="stable"):
        tris = np.flatnonzero(comp == c)
        verts = np.unique(tris_a[tris])
        seed = int(verts[np.lexsort((verts, frequency[ca[verts]]))[0]])
        best, best_cost = None, np.inf
        ta = int(next(t for t in tris if seed in ma.tris[t]))
        for tb, start in _seeds(ma, mb, ta, seed, ca, cb, sigma, taken, placed, rest_b):
            grown = _grow(ma, mb, ta, tb, {**sigma, **start}, ca, cb, taken, len(tris))
            if grown is None:
                continue
            va = np.fromiter((v for v in grown if v not in sigma), np.int64)
            cost = float(((placed[va] - rest_b[[grown[v] for v in va]]) ** 2).sum())
            if cost < best_cost:
                best, best_cost = grown, cost
        if best is None:
            return None
        sigma = best
        taken = set(sigma.values())
        placed = _placed(rest_a, rest_b, sigma)
    unused_a = [v for v in range(n) if v not in sigma]
    unused_b = [w for w in range(n) if w not in taken]
    if len(unused_a) != len(unused_b):
        return None
    sigma.update(zip(unused_a, unused_b))
    order = np.array([sigma[v] for v in range(n)], dtype=np.int64)
    mapped = np.sort(order[tris_a], axis=1)  # a's triangles in b's numbering
    want = np.sort(tris_b, axis=1)
    if not np.array_equal(mapped[np.lexsort(mapped.T[::-1])], want[np.lexsort(want.T[::-1])]):
        return None
    return order


def _placed(rest_a: np.ndarray, rest_b: np.ndarray, sigma: dict[int, int]) -> np.ndarray:
    """``rest_a`` moved by the affine map that best takes the matched vertices (``sigma``: a's vertex ->
    b's) onto b's positions (least squares), so that of the exact matches of a later, symmetric piece
    (lash strands of one mesh side by side) the nearest is taken on a shape scaled or reshaped as a
    whole; ``rest_a`` itself where the matched vertices span no volume."""
    va = np.fromiter(sigma.keys(), np.int64)
    vb = np.fromiter(sigma.values(), np.int64)
    x = np.concatenate([rest_a[va], np.ones((len(va), 1))], axis=1)
    if len(va) < 4 or np.linalg.matrix_rank(x) < 4:
        return rest_a
    fit = np.linalg.lstsq(x, rest_b[vb], rcond=None)[0]
    return np.concatenate([rest_a, np.ones((len(rest_a), 1))], axis=1) @ fit


def _grow(ma: _Mesh, mb: _Mesh, ta: int, tb: int, sigma: dict[int, int], ca, cb, taken: set[int],
          size: int) -> dict[int, int] | None:
    """Extend the vertex map ``sigma`` (a's vertex -> b's) from the matched triangles ``ta`` -> ``tb``
    over the triangle adjacency (edges); ``None`` on a contradiction or when fewer than ``size``
    triangles are reached. ``taken``: b's vertices matched before (by other components)."""
    back = {w: v for v, w in sigma.items()}
    seen = {ta}
    queue = deque([(ta, tb)])
    while queue:
        t, s = queue.popleft()
        tri = ma.tris[t]
        for k in range(3):
            u, v = tri[k], tri[(k + 1) % 3]
            t2 = ma.across(t, u, v)
            s2 = mb.across(s, sigma[u], sigma[v])
            if (t2 < 0) != (s2 < 0):
                return None
            if t2 < 0 or t2 in seen:
                continue
            z = next(x for x in ma.tris[t2] if x != u and x != v)
            w = next(x for x in mb.tris[s2] if x != sigma[u] and x != sigma[v])
            if z in sigma or w in back:
                if sigma.get(z) != w or back.get(w) != z:
                    return None
            else:
                if ca[z] != cb[w] or w in taken:
                    return None
                sigma[z], back[w] = w, z
            seen.add(t2)
            queue.append((t2, s2))
    return sigma if len(seen) == size else None


def _triangle_components(tris: np.ndarray) -> tuple[int, np.ndarray]:
    """Components of the triangles joined across shared edges: ``(count, (T,) label)``."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1).astype(np.int64)
    t = np.tile(np.arange(len(tris)), 3)
    _, edge = np.unique(e, axis=0, return_inverse=True)
    edge = edge.ravel()
    graph = coo_matrix((np.ones(len(t)), (t, edge)), shape=(len(tris), edge.max() + 1)).tocsr()
    return connected_components(graph @ graph.T, directed=False)


def _seeds(ma: _Mesh, mb: _Mesh, ta: int, seed: int, ca, cb, sigma: dict[int, int], taken: set[int], rest_a,
           rest_b):
    """Candidate starts ``(tb, start)`` for the triangle ``ta`` at ``seed`` in ``a``: each triangle of ``b``
    at a vertex of the seed's colour (the seed's match, where it has one) with corners of the same
    colours, nearest first, at most :data:`SEED_CANDIDATES`."""
    tri = ma.tris[ta]
    k = tri.index(seed)
    x, y = tri[(k + 1) % 3], tri[(k + 2) % 3]
    found = []
    candidates = [sigma[seed]] if seed in sigma else [int(w) for w in np.flatnonzero(cb == ca[seed]) if w not in taken]
    for w in candidates:
        for s in mb.at[w]:
            other = [v for v in mb.tris[s] if v != w]
            for p, q in (other, other[::-1]):
                if cb[p] != ca[x] or cb[q] != ca[y]:
                    continue
                start = {seed: w, x: p, y: q}
                if any(sigma.get(v, u) != u or (u in taken and sigma.get(v) != u) for v, u in start.items()):
                    continue
                d = float(((rest_a[[seed, x, y]] - rest_b[[w, p, q]]) ** 2).sum())
                found.append((d, s, start))
    found.sort(key=lambda f: f[0])
    return [(s, start) for _, s, start in found[:SEED_CANDIDATES]]


# --------------------------------------------------------------------------------------------
# Saying why two rigs do not match


def _part_counts(rig: Rig) -> list[tuple[str, int, int]]:
    first = rig.vertex_part[rig.triangles[:, 0]]
    return [(name, int((rig.vertex_part == k).sum()), int((first == k).sum())) for k, name in enumerate(rig.parts)]


def mismatch_message(a: Rig, a_path: str, b: Rig, b_path: str) -> str:
    """Why ``b`` does not match ``a``, object by object, in an artist's words (one line)."""
    pa, pb = _part_counts(a), _part_counts(b)
    if [p[0] for p in pa] != [p[0] for p in pb] and sorted(p[0] for p in pa) == sorted(p[0] for p in pb):
        pb = sorted(pb, key=lambda p: [q[0] for q in pa].index(p[0]))
    by_name = {p[0]: p for p in pb}
    paired = [(p, by_name[p[0]]) for p in pa if p[0] in by_name]
    if not paired and len(pa) == len(pb):
        paired = list(zip(pa, pb))  # objects named otherwise: paired in order
    differ, agree = [], []
    for (na, va, ta), (nb, vb, tb) in paired:
        label = f"'{na}'" if na == nb else f"'{nb}' (paired with '{na}')"
        if (va, ta) != (vb, tb):
            differ.append(f"object {label} has {vb:,} vertices and {tb:,} triangles in {b_path}, {va:,} and {ta:,} "
                          f"in {a_path}")
        else:
            agree.append(label)
    lone_a = [p[0] for p in pa if p[0] not in {q[0] for q, _ in paired}]
    lone_b = [p[0] for p in pb if p[0] not in {q[0] for _, q in paired}]
    said = list(differ)
    if lone_b:
        said.append(f"{b_path} has objects {a_path} has not: {', '.join(repr(n) for n in lone_b)}")
    if lone_a:
        said.append(f"{a_path} has objects {b_path} has not: {', '.join(repr(n) for n in lone_a)}")
    if not said:
        said.append(f"every object has the same vertex and triangle counts ({', '.join(agree)}), but the triangles "
                    "connect the vertices otherwise (another mesh, or quads split along other diagonals)")
    elif agree:
        said.append(f"{', '.join(agree)} agree{'s' if len(agree) == 1 else ''} in counts")
    return (f"is not the same mesh as {a_path}, nor a renumbering of it: " + "; ".join(said)
            + f" (in all: {b.n_vertices:,} vertices and {len(b.triangles):,} triangles here, "
              f"{a.n_vertices:,} and {len(a.triangles):,} there)")
