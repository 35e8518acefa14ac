"""Checks at the public boundary (NumPy, before anything is traced).

Each function returns a clean NumPy array or raises :class:`InputError` naming what is wrong.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import InputError


def _first_bad(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def real(x, name: str, dtype: npt.DTypeLike = np.float64) -> np.ndarray:
    """``x`` as a ``dtype`` array; refused unless its values are real numbers (floats or integers: not
    complex, whose imaginary part would be dropped, nor strings, booleans or objects)."""
    try:
        raw = np.asarray(x)
        if raw.dtype.kind not in "fiu":
            raise InputError(f"{name}: expected real numbers, got dtype {raw.dtype}")
        return raw.astype(dtype, copy=False)
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{name}: cannot read as a float array ({e})") from None


def vertices(x, name: str, *, n_vertices: int | None = None, batched: bool | None = False,
             dtype: npt.DTypeLike = np.float64) -> np.ndarray:
    """Check an array of positions: shape ``(V, 3)`` (``batched=False``), ``(K, V, 3)`` (``True``) or
    either (``None``); finite; ``V == n_vertices`` when given."""
    a = real(x, name, dtype)
    ok_ndim = {False: (2,), True: (3,), None: (2, 3)}[batched]
    if a.ndim not in ok_ndim or a.shape[-1] != 3:
        want = {False: "(V, 3)", True: "(K, V, 3)", None: "(V, 3) or (K, V, 3)"}[batched]
        raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    if n_vertices is not None and a.shape[-2] != n_vertices:
        raise InputError(f"{name}: has {a.shape[-2]} vertices, expected {n_vertices} (same as the rest mesh)")
    if a.ndim == 3 and a.shape[0] == 0:
        raise InputError(f"{name}: the batch is empty (K = 0)")
    bad = ~np.isfinite(a)
    if bad.any():
        idx = _first_bad(bad)
        where = f"shape {idx[0]}, vertex {idx[1]}" if a.ndim == 3 else f"vertex {idx[0]}"
        raise InputError(f"{name}: non-finite value at {where} ({int(bad.any(-1).sum())} vertices affected)")
    return a


def _integers(a: np.ndarray, name: str, what: str) -> np.ndarray:
    """Integer arrays as they are; whole-valued finite floats converted; anything else refused."""
    if np.issubdtype(a.dtype, np.integer):
        return a
    if np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
        return a.astype(np.int64)
    raise InputError(f"{name}: expected integer {what}, got dtype {a.dtype}")


def triangles(tris, n_vertices: int, name: str = "triangles") -> np.ndarray:
    """Check a triangle list: integer ``(T, 3)``, indices in ``[0, V)``, three distinct vertices each."""
    t = np.asarray(tris)
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] == 0:
        raise InputError(f"{name}: expected a non-empty integer array of shape (T, 3), got {t.shape}")
    t = _integers(t, name, "vertex indices")
    out = (t < 0) | (t >= n_vertices)  # before the cast to int32, which would wrap 2**32 + i to i
    if out.any():
        i, j = _first_bad(out)
        raise InputError(f"{name}: triangle {i} has vertex index {int(t[i, j])}, outside [0, {n_vertices})")
    t = t.astype(np.int32)
    rep = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])
    if rep.any():
        i = int(np.argmax(rep))
        raise InputError(f"{name}: triangle {i} repeats a vertex {t[i].tolist()}")
    return t


def degenerate_triangles(verts: np.ndarray, tris: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Indices of triangles whose area is zero or negligible: ``2·area < tol · (longest edge)²``."""
    v = verts[tris]
    e1, e2, e3 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], v[:, 2] - v[:, 1]
    twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest2 = np.max(np.stack([(e * e).sum(1) for e in (e1, e2, e3)]), axis=0)
    return np.flatnonzero(~(twice_area > tol * longest2))


def rest_mesh(rest: np.ndarray, tris: np.ndarray, name: str, *, drop_degenerate: bool = False, tol: float = 1e-12):
    """Refuse (or, with ``drop_degenerate``, drop) zero-area triangles of a rest mesh.

    Returns ``(triangles_kept, kept_index)``; ``kept_index`` maps kept triangles to the input list."""
    bad = degenerate_triangles(rest, tris, tol)
    keep = np.ones(len(tris), bool)
    if bad.size:
        if not drop_degenerate:
            shown = ", ".join(str(int(i)) for i in bad[:10]) + (" ..." if bad.size > 10 else "")
            raise InputError(
                f"{name}: {bad.size} zero-area triangle(s) in the rest mesh (triangle {shown}); "
                "fix the mesh or pass drop_degenerate=True")
        keep[bad] = False
        if not keep.any():
            raise InputError(f"{name}: every triangle is degenerate")
    return tris[keep], np.flatnonzero(keep)


def bounds(b) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in b)
    except (TypeError, ValueError):
        raise InputError(f"bounds: expected (lo, hi), got {b!r}") from None
    if not (np.isfinite(lo) or lo == -np.inf) or not (np.isfinite(hi) or hi == np.inf) or np.isnan(lo) or np.isnan(hi):
        raise InputError(f"bounds: must be numbers, got {b!r}")
    if lo > hi:
        raise InputError(f"bounds: lo = {lo} is greater than hi = {hi}")
    return lo, hi


def regions(r, n_triangles: int) -> tuple[np.ndarray, int]:
    """Check a region array: ``(T,)`` integers ``0..R-1``, every region non-empty. Returns ``(r, R)``."""
    a = np.asarray(r)
    if a.ndim != 1 or a.shape[0] != n_triangles:
        raise InputError(f"regions: expected one region id per triangle, shape ({n_triangles},), got {a.shape}")
    a = _integers(a, "regions", "ids")
    if a.min() < 0:
        raise InputError(f"regions: triangle {int(np.argmin(a))} has negative region id {int(a.min())}")
    n = int(a.max()) + 1
    counts = np.bincount(a, minlength=n)
    if (counts == 0).any():
        empty = np.flatnonzero(counts == 0)
        raise InputError(f"regions: region {int(empty[0])} has no triangles (and so no vertices); "
                         f"ids must be 0..R-1 with every region used ({empty.size} empty)")
    return a.astype(np.int32), n


def anchors(a, n_vertices: int, name: str = "anchors") -> np.ndarray:
    """A fixed anchor set: vertex indices ``(A,)`` or a boolean mask ``(V,)``. Returns a bool mask."""
    arr = np.asarray(a)
    if arr.dtype == bool:
        if arr.shape != (n_vertices,):
            raise InputError(f"{name}: a boolean mask must have shape ({n_vertices},), got {arr.shape}")
        mask = arr.copy()
    else:
        arr = arr.reshape(-1)
        if not np.issubdtype(arr.dtype, np.integer):
            raise InputError(f"{name}: expected vertex indices or a boolean mask, got dtype {arr.dtype}")
        bad = (arr < 0) | (arr >= n_vertices)
        if bad.any():
            raise InputError(f"{name}: vertex index {int(arr[np.argmax(bad)])} is outside [0, {n_vertices})")
        mask = np.zeros(n_vertices, bool)
        mask[arr] = True
    if not mask.any():
        raise InputError(f"{name}: the anchor set is empty; at least one vertex must be anchored "
                         "(translation is otherwise free)")
    return mask


def positive(x, name: str) -> float:
    v = float(x)
    if not (np.isfinite(v) and v > 0):
        raise InputError(f"{name}: must be a positive finite number, got {x!r}")
    return v
