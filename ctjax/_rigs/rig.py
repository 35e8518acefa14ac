"""The rig: a rest (neutral) mesh plus named blendshapes on the same topology.

A :class:`Rig` is what ctjax reads from and writes to disk (see ``ctjax._rigs.io``), and what the
pipeline sculpts. It is immutable: a frozen dataclass whose arrays are read-only NumPy copies, and
every "change" (:meth:`Rig.subset`, :meth:`Rig.with_shapes`) returns a new, re-validated Rig.

Conventions
-----------
* ``rest``: ``(V, 3)`` float64 positions of the neutral mesh.
* ``shapes``: ``(N, V, 3)`` float64 *absolute* positions of the N named shapes (not deltas; see
  :attr:`Rig.deltas`). ``names[i]`` names ``shapes[i]``; names are unique.
* ``polygons``: ``(P, K)`` int32, the mesh's own faces (quads stay quads), 0-based vertex ids,
  each row padded at the end with ``-1`` up to the widest polygon ``K``. A triangle in a quad mesh
  is ``(a, b, c, -1)``.
* ``triangles``: ``(T, 3)`` int32, derived from ``polygons`` by :func:`triangulate` and never given
  separately, so every part of ctjax splits quads the same way.

Triangle split convention (same as the ICT-FaceKit data README): a polygon ``(v0, v1, ..., vn-1)``
becomes the fan ``(v0, v1, v2), (v0, v2, v3), ..., (v0, vn-2, vn-1)`` from its *first* vertex, so a
quad ``(a, b, c, d)`` becomes ``(a, b, c), (a, c, d)`` (diagonal a–c). Triangles are stored in
polygon order, and the winding is the polygon's own.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .._base.errors import InputError

__all__ = ["Rig", "RigError", "triangulate"]


class RigError(InputError):
    """A rig (or a rig file) is malformed. The message names the file (when known) and the problem."""


def _fail(source: str | None, problem: str) -> RigError:
    return RigError(f"{source}: {problem}" if source else problem)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def triangulate(polygons: np.ndarray) -> np.ndarray:
    """Split polygons into triangles by a fan from each polygon's first vertex.

    Args:
        polygons: ``(P, K)`` int, 0-based vertex ids, rows padded at the end with ``-1``; each row
            has at least 3 valid entries.

    Returns:
        ``(T, 3)`` int32 triangles in polygon order: the quad ``(a, b, c, d)`` gives ``(a, b, c)``
        then ``(a, c, d)``; a triangle ``(a, b, c, -1)`` gives itself. ``T = sum(n_p - 2)``.
    """
    polygons = np.asarray(polygons)
    if polygons.ndim != 2 or polygons.shape[1] < 3:
        raise InputError(f"polygons must have shape (P, K>=3), got {polygons.shape}")
    first = np.broadcast_to(polygons[:, :1], polygons[:, 1:-1].shape)
    fans = np.stack([first, polygons[:, 1:-1], polygons[:, 2:]], axis=-1)  # (P, K-2, 3)
    keep = polygons[:, 2:] >= 0  # (P, K-2): fan triangle k exists when vertex k+2 does
    return np.ascontiguousarray(fans[keep], dtype=np.int32)


def pad_polygons(polygons: Sequence[Sequence[int]] | np.ndarray) -> np.ndarray:
    """Ragged polygons (a sequence of vertex-id sequences) as a ``(P, K)`` int array padded with -1.

    An array is returned unchanged (it is validated by the Rig).
    """
    if isinstance(polygons, np.ndarray):
        return polygons
    rows = [list(p) for p in polygons]
    width = max((len(r) for r in rows), default=3)
    out = np.full((len(rows), max(width, 3)), -1, dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def _check_polygons(polygons: np.ndarray, n_vertices: int, source: str | None) -> np.ndarray:
    """Validate ``(P, K)`` padded polygons; return them as int32. Raises RigError."""
    if polygons.ndim != 2 or polygons.shape[1] < 3:
        raise _fail(source, f"polygons must have shape (P, K>=3), got {polygons.shape}")
    if polygons.shape[0] == 0:
        raise _fail(source, "the mesh has no faces")
    if polygons.dtype.kind not in "iu":
        raise _fail(source, f"polygons must be integers, got dtype {polygons.dtype}")
    p = polygons.astype(np.int64)
    valid = p >= 0
    bad = ~valid & (p != -1)
    if bad.any():
        f, k = np.argwhere(bad)[0]
        raise _fail(source, f"face {f} has negative vertex index {p[f, k]} (only -1 padding allowed)")
    if (valid[:, 1:] & ~valid[:, :-1]).any():
        f = int(np.argwhere(valid[:, 1:] & ~valid[:, :-1])[0, 0])
        raise _fail(source, f"face {f} has -1 padding before its last vertex")
    counts = valid.sum(axis=1)
    if (counts < 3).any():
        f = int(np.argmax(counts < 3))
        raise _fail(source, f"face {f} has {counts[f]} vertices (at least 3 needed)")
    if (p >= n_vertices).any():
        f, k = np.argwhere(p >= n_vertices)[0]
        raise _fail(source, f"face {f} indexes vertex {p[f, k]} but the mesh has {n_vertices} vertices")
    s = np.sort(p, axis=1)
    rep = (s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)
    if rep.any():
        f, k = np.argwhere(rep)[0]
        raise _fail(source, f"face {f} repeats vertex {s[f, k + 1]} (degenerate face)")
    # Undirected edges v_k -> v_{k+1}, closing back to v_0 after the last valid vertex.
    nxt = np.concatenate([p[:, 1:], p[:, :1]], axis=1)
    nxt = np.where(nxt >= 0, nxt, p[:, :1])
    a, b = p[valid], nxt[valid]
    key = np.minimum(a, b) * n_vertices + np.maximum(a, b)
    uniq, count = np.unique(key, return_counts=True)
    if (count > 2).any():
        i = int(np.argmax(count > 2))
        e0, e1 = divmod(int(uniq[i]), n_vertices)
        raise _fail(source, f"edge ({e0}, {e1}) is shared by {count[i]} faces (non-manifold mesh)")
    return p.astype(np.int32)


def _check_positions(x: np.ndarray, shape: tuple[int, ...], what: str, source: str | None) -> np.ndarray:
    if x.dtype.kind not in "fiu":
        raise _fail(source, f"{what}: positions must be numbers, got dtype {x.dtype}")
    if x.shape != shape:
        raise _fail(source, f"{what}: expected shape {shape}, got {x.shape}")
    x = x.astype(np.float64)
    if not np.isfinite(x).all():
        idx = np.argwhere(~np.isfinite(x))[0]
        raise _fail(source, f"{what}: non-finite coordinate at index {tuple(int(i) for i in idx)}")
    return x


def _check_landmarks(landmarks: Any, n_vertices: int, source: str | None) -> Mapping[str, int]:
    if landmarks is None:
        items: list[tuple[Any, Any]] = []
    elif isinstance(landmarks, Mapping):
        items = list(landmarks.items())
    else:
        try:
            arr = np.asarray(landmarks)
        except (ValueError, TypeError):
            raise _fail(source, "landmarks must be a mapping or a (K,) int array") from None
        if arr.ndim != 1:
            raise _fail(source, f"landmarks must be a mapping or a (K,) array, got shape {arr.shape}")
        items = list(enumerate(arr.tolist()))
    out: dict[str, int] = {}
    for key, vid in items:
        if isinstance(vid, (bool, np.bool_)) or not isinstance(vid, (int, np.integer)):
            raise _fail(source, f"landmark {key!r}: vertex id must be an integer, got {vid!r}")
        if not 0 <= int(vid) < n_vertices:
            raise _fail(source, f"landmark {key!r}: vertex {vid} out of range [0, {n_vertices})")
        out[str(key)] = int(vid)
    if len(out) != len(items):
        raise _fail(source, "landmark names are not unique")
    return types.MappingProxyType(out)


def _check_names(names: Any, source: str | None) -> tuple[str, ...]:
    if isinstance(names, str):
        raise _fail(source, "names must be a sequence of strings, not one string")
    names = tuple(names)
    seen: set[str] = set()
    for name in names:
        if not isinstance(name, str):
            raise _fail(source, f"shape name {name!r} is not a string")
        if not name or name != name.strip() or not name.isprintable():
            raise _fail(source, f"shape name {name!r} is empty, has surrounding spaces or control characters")
        if name in seen:
            raise _fail(source, f"shape name {name!r} occurs twice")
        seen.add(name)
    return names


@dataclasses.dataclass(frozen=True, eq=False)
class Rig:
    """A rest mesh and named absolute shapes on one topology. Immutable and validated.

    Args:
        rest: ``(V, 3)`` rest (neutral) positions; stored as float64.
        polygons: ``(P, K)`` int with trailing ``-1`` padding, or a sequence of vertex-id sequences
            (quads, triangles, n-gons). Stored as the padded ``(P, K)`` int32 array.
        names: ``N`` unique shape names, in order.
        shapes: ``(N, V, 3)`` absolute shape positions (``None`` when ``N == 0``); float64.
        landmarks: optional landmark name → vertex id (a mapping; int keys become strings), or a
            ``(K,)`` int array (names ``"0"``… ``"K-1"``). Stored as a read-only mapping.
        source: where the rig came from (a path), used in error messages only.

    Attributes:
        triangles: ``(T, 3)`` int32, :func:`triangulate` of ``polygons`` (fan from each polygon's
            first vertex: quad ``(a, b, c, d)`` → ``(a, b, c), (a, c, d)``).

    Raises:
        RigError: wrong shapes or dtypes, non-finite positions, face indices out of range, a face
            with fewer than 3 or repeated vertices, an edge shared by more than two faces,
            duplicate or invalid names, landmarks out of range. The message names ``source``, the
            shape and the problem.
    """

    rest: np.ndarray
    polygons: np.ndarray
    names: tuple[str, ...] = ()
    shapes: np.ndarray | None = None
    landmarks: Mapping[str, int] | np.ndarray | None = None
    source: str | None = dataclasses.field(default=None, repr=False)
    triangles: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        src = None if self.source is None else str(self.source)
        rest = np.asarray(self.rest)
        if rest.ndim != 2 or rest.shape[1:] != (3,) or rest.shape[0] < 3:
            raise _fail(src, f"rest must have shape (V>=3, 3), got {rest.shape}")
        n_vertices = rest.shape[0]
        rest = _check_positions(rest, rest.shape, "rest", src)
        names = _check_names(self.names, src)
        shapes = np.zeros((0, n_vertices, 3)) if self.shapes is None else np.asarray(self.shapes)
        if shapes.ndim != 3 or shapes.shape[0] != len(names):
            raise _fail(src, f"shapes must have shape ({len(names)}, {n_vertices}, 3) for "
                             f"{len(names)} names, got {shapes.shape}")
        shapes = np.stack([_check_positions(s, rest.shape, f"shape {n!r}", src)
                           for n, s in zip(names, shapes)]) if names else np.zeros((0, n_vertices, 3))
        polygons = _check_polygons(pad_polygons(self.polygons), n_vertices, src)
        set_ = object.__setattr__
        set_(self, "source", src)
        set_(self, "rest", _readonly(rest))
        set_(self, "names", names)
        set_(self, "shapes", _readonly(shapes))
        set_(self, "polygons", _readonly(polygons))
        set_(self, "triangles", _readonly(triangulate(polygons)))
        set_(self, "landmarks", _check_landmarks(self.landmarks, n_vertices, src))

    def __len__(self) -> int:
        """The number of shapes ``N``."""
        return len(self.names)

    def __getitem__(self, name: str) -> np.ndarray:
        """The ``(V, 3)`` absolute positions of the shape called ``name`` (read-only)."""
        return self.shapes[self.index(name)]

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __repr__(self) -> str:
        shown = ", ".join(self.names[:4]) + (", ..." if len(self.names) > 4 else "")
        return (f"Rig(V={self.n_vertices}, P={len(self.polygons)}, T={len(self.triangles)}, "
                f"N={len(self)}: [{shown}])")

    @property
    def n_vertices(self) -> int:
        """The number of vertices ``V``."""
        return self.rest.shape[0]

    @property
    def deltas(self) -> np.ndarray:
        """``(N, V, 3)`` float64 ``shapes - rest`` (a new read-only array on each access)."""
        return _readonly(self.shapes - self.rest[None])

    def index(self, name: str) -> int:
        """Position of shape ``name`` in :attr:`names`; ``KeyError`` if there is none."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no shape named {name!r} (the rig has {len(self)} shapes)") from None

    def subset(self, names: Sequence[str]) -> Rig:
        """A new Rig with only the shapes ``names``, in that order (``KeyError`` for unknown names)."""
        idx = [self.index(n) for n in names]
        return dataclasses.replace(self, names=tuple(names), shapes=self.shapes[idx])

    def with_shapes(self, names: Sequence[str], shapes: np.ndarray) -> Rig:
        """A new Rig with the same rest, polygons and landmarks and these shapes instead of the old.

        Args:
            names: ``N'`` unique names.
            shapes: ``(N', V, 3)`` absolute positions.
        """
        return dataclasses.replace(self, names=tuple(names), shapes=shapes, source=None)
