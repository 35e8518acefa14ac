"""OBJ: a single mesh file, and the OBJ rig folder (``neutral.obj`` + ``<name>.obj`` per shape).

Groups become parts: the ``o`` names (Blender's objects), or, in a file without ``o`` lines, the
``g`` names (Maya's); a face belongs to the group named last before it, faces before any group to
``default``, and a vertex to the group of its faces (groups that share a vertex are one part, named
``a+b``; a vertex no face uses, to the group named before its ``v`` line). A file without groups is
one part, ``mesh``, and keeps its vertex order exactly; with groups the rig's vertices are the
file's sorted part by part (stable).

The rig's layout (:class:`ObjLayout`) keeps the file's own lines, so that writing a rig read from
OBJ back to OBJ changes only the ``v`` lines: ``vt``, ``vn``, groups, smoothing, ``usemtl`` and
``mtllib`` survive, and the ``.mtl`` files named by ``mtllib`` (read next to the OBJ when present)
are written into an output folder. Positions are written with :func:`repr`, so float64 values
round-trip exactly. Shape files in a rig folder must have the neutral's vertex count and face
list; only their ``v`` lines are read. ``vn`` lines are the neutral's in every shape file.
"""

from __future__ import annotations

import dataclasses
import json
import types
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .common import fail
from .reading import Source
from .rig import DEFAULT_PART, Rig, RigError

__all__ = ["LANDMARKS", "MANIFEST", "NEUTRAL", "ObjLayout", "check_file_name", "load_obj_file", "load_obj_folder",
           "obj_folder_files", "parse_obj", "parse_shape_obj", "single_obj_bytes"]

MANIFEST = "shapes.txt"
LANDMARKS = "landmarks.json"
NEUTRAL = "neutral.obj"
_PARSE_COST = 24  # bytes held per byte of OBJ text while it is parsed (measured: 21, a 15 MB file peaks at 325 MB)


@dataclasses.dataclass(frozen=True, eq=False)
class ObjFile:
    """An OBJ file as read: positions ``(F, 3)``, polygons ``(P, K)`` (-1 padded, 0-based), and what
    the writer and the part split need: the lines, the ``v`` lines' indices and trailing tokens,
    each face's and each ``v`` line's group (-1: none), the group names and ``mtllib`` names."""

    verts: np.ndarray
    polygons: np.ndarray
    lines: tuple[str, ...]
    v_lines: np.ndarray
    v_suffix: tuple[str, ...]
    face_group: np.ndarray
    vertex_group: np.ndarray
    groups: tuple[str, ...]
    mtllibs: tuple[str, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class ObjLayout:
    """What the OBJ writers need to write a rig back in its file's own layout."""

    source: str
    lines: tuple[str, ...]
    v_lines: np.ndarray  # (F,) index into lines of each v line
    v_suffix: tuple[str, ...]  # tokens after x y z on each v line (w, vertex colours), with a leading space
    order: np.ndarray  # (F,) rig vertex i is file vertex order[i]
    parts: tuple[str, ...]
    materials: Mapping[str, bytes]  # .mtl file name -> bytes

    def text(self, positions: np.ndarray) -> bytes:
        """The file with its ``v`` lines set to ``positions`` (``(F, 3)`` in rig order)."""
        lines = list(self.lines)
        file_pos = np.empty_like(positions)
        file_pos[self.order] = positions
        for at, (x, y, z), rest in zip(self.v_lines.tolist(), file_pos.tolist(), self.v_suffix):
            lines[at] = f"v {x!r} {y!r} {z!r}{rest}"
        return ("\n".join(lines) + "\n").encode("utf-8")


class _Scan:
    """One pass over the lines: ``v`` / ``f`` tokens, and the group each belongs to."""

    def __init__(self, path: Path, lines: list[str]):
        self.v_tok: list[list[str]] = []
        self.v_at: list[int] = []
        self.v_suffix: list[str] = []
        self.f_tok: list[list[str]] = []
        self.f_at: list[int] = []
        self.f_base: list[int] = []  # vertices defined before each face, for negative (relative) indices
        self.kinds = {"o": {}, "g": {}}  # group names in order of appearance
        self.current = {"o": -1, "g": -1}
        self.f_group = {"o": [], "g": []}
        self.v_group = {"o": [], "g": []}
        self.mtllibs: list[str] = []
        for at, line in enumerate(lines):
            self.line(path, at, line)

    def line(self, path: Path, at: int, line: str) -> None:
        tok = (line.split("#", 1)[0] if "#" in line else line).split()
        if not tok:
            return
        head = tok[0]
        if head == "v":
            if len(tok) < 4:
                raise fail(path, f"line {at + 1}: a vertex needs 3 numbers, got {line.strip()[:60]!r}")
            self.v_tok.append(tok[1:4])
            self.v_at.append(at)
            self.v_suffix.append("".join(" " + t for t in tok[4:]))
            for k in "og":
                self.v_group[k].append(self.current[k])
        elif head == "f":
            if len(tok) < 4:
                raise fail(path, f"line {at + 1}: a face needs at least 3 vertices, got {line.strip()[:60]!r}")
            self.f_tok.append([t.partition("/")[0] for t in tok[1:]] if "/" in line else tok[1:])
            self.f_at.append(at)
            self.f_base.append(len(self.v_tok))
            for k in "og":
                self.f_group[k].append(self.current[k])
        elif head in ("o", "g"):
            name = " ".join(tok[1:]) or "default"
            self.current[head] = self.kinds[head].setdefault(name, len(self.kinds[head]))
        elif head == "mtllib":
            self.mtllibs.append(line.split("#", 1)[0].strip()[len("mtllib"):].strip())


def parse_obj(path: Path, source: Source | None = None) -> ObjFile:
    """Read an OBJ file (see :class:`ObjFile`); any malformed line is a RigError naming it.

    One pass collects the tokens of ``v`` and ``f`` lines; NumPy converts them in bulk, and only
    when that fails are the tokens re-read one by one to name the offending line. ``source``: the
    reading rules (:mod:`ctjax._rigs.reading`) of the file or the rig folder it belongs to.
    """
    src = source if source is not None else Source(path)
    data = src.read_member(path, "OBJ file")
    src.check_transient(_PARSE_COST * len(data), f"parsing its {len(data)} bytes of text")
    lines = data.decode("utf-8", errors="replace").splitlines()
    del data
    scan = _Scan(path, lines)
    if not scan.f_tok:
        raise fail(path, "no faces (f lines)")
    try:
        verts = np.array(scan.v_tok, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise _bad_token(scan.v_tok, [a + 1 for a in scan.v_at], float, path, "a vertex needs 3 numbers, got") from None
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise fail(path, f"line {scan.v_at[int(np.argmax(bad))] + 1}: non-finite vertex coordinate")
    polygons = _polygons(scan, len(verts), path, src)
    kind = "o" if scan.kinds["o"] else "g"
    return ObjFile(verts, polygons, tuple(lines), np.asarray(scan.v_at, dtype=np.int64), tuple(scan.v_suffix),
                   np.asarray(scan.f_group[kind], dtype=np.int64), np.asarray(scan.v_group[kind], dtype=np.int64),
                   tuple(scan.kinds[kind]), tuple(scan.mtllibs))


def _polygons(scan: _Scan, n_verts: int, path: Path, src: Source) -> np.ndarray:
    f_tok, f_line = scan.f_tok, [a + 1 for a in scan.f_at]
    counts = np.fromiter(map(len, f_tok), dtype=np.int64, count=len(f_tok))
    try:
        flat = np.array([t for row in f_tok for t in row], dtype=np.int64)
    except (ValueError, OverflowError):
        raise _bad_token(f_tok, f_line, int, path, "bad face vertex") from None
    face = np.repeat(np.arange(len(f_tok)), counts)
    base = np.repeat(np.asarray(scan.f_base, dtype=np.int64), counts)
    idx = np.where(flat > 0, flat - 1, base + flat)
    bad = (flat == 0) | (idx < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise fail(path, f"line {f_line[face[k]]}: face vertex index {flat[k]} is invalid here")
    if (idx >= n_verts).any():
        k = int(np.argmax(idx >= n_verts))
        raise fail(path, f"line {f_line[face[k]]}: face indexes vertex {idx[k] + 1} but the file has "
                         f"{n_verts} vertices (truncated?)")
    width = max(int(counts.max()), 3)
    src.charge(len(f_tok) * width * 8, f"{len(f_tok)} faces padded to the longest, {width} vertices")
    polygons = np.full((len(f_tok), width), -1, dtype=np.int64)
    polygons[face, np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)] = idx
    return polygons


def _bad_token(rows: list[list[str]], lines: list[int], convert: type, path: Path, problem: str) -> RigError:
    """The RigError for the first token in ``rows`` that ``convert`` (float or int64) rejects."""
    for row, lineno in zip(rows, lines):
        for t in row:
            try:
                value = convert(t)
                ok = convert is float or -(2**63) <= value < 2**63
            except ValueError:
                ok = False
            if not ok:
                return fail(path, f"line {lineno}: {problem} {t[:30]!r}")
    return fail(path, f"{problem}: numbers NumPy cannot read")


def check_file_name(name: str, where: Path | str) -> None:
    if any(c in name for c in '/\\:*?"<>|\0') or name.startswith(".") or name.lower() == "neutral":
        raise fail(where, f"shape name {name!r} cannot be an OBJ file name in a rig folder")


def parts_of(obj: ObjFile) -> tuple[tuple[str, ...], np.ndarray]:
    """Part names and ``(F,)`` labels per file vertex (see the module doc)."""
    from scipy.sparse import coo_matrix  # here: a file refused before this point never imports SciPy
    from scipy.sparse.csgraph import connected_components

    if not obj.groups:
        return (DEFAULT_PART,), np.zeros(len(obj.verts), dtype=np.int64)
    names = list(obj.groups)
    face_group = obj.face_group.copy()
    if (face_group < 0).any():
        face_group[face_group < 0] = len(names)
        names.append("default" if "default" not in names else "default#")
    p = obj.polygons
    corner_group = np.broadcast_to(face_group[:, None], p.shape)[p >= 0]
    corner_vertex = p[p >= 0]
    first = np.full(len(obj.verts), -1, dtype=np.int64)
    first[corner_vertex[::-1]] = corner_group[::-1]  # the group of the first face using each vertex
    graph = coo_matrix((np.ones(len(corner_vertex)), (first[corner_vertex], corner_group)),
                       shape=(len(names), len(names)))
    _, merged = connected_components(graph, directed=False)
    vertex_group = np.where(first >= 0, first, np.maximum(obj.vertex_group, 0))
    present = np.unique(merged[vertex_group])
    members = {m: [names[g] for g in range(len(names)) if merged[g] == m] for m in present}
    order = sorted(present, key=lambda m: min(g for g in range(len(names)) if merged[g] == m))
    label_of = np.full(merged.max() + 1, -1, dtype=np.int64)
    label_of[order] = np.arange(len(order))
    return tuple("+".join(members[m]) for m in order), label_of[merged[vertex_group]]


def _materials(obj: ObjFile, path: Path, src: Source) -> Mapping[str, bytes]:
    """The ``.mtl`` files named by ``mtllib`` by a plain file name (no folder: those stay lines,
    never read, as writing them beside an output could leave its folder) that are files beside the
    OBJ: inside its folder (a symlink leaving it is refused like any external file) and regular."""
    out = {}
    for name in obj.mtllibs:
        file = path.parent / name
        if name and Path(name).name == name and name not in (".", "..") and (file.exists() or file.is_symlink()):
            src.locate(name, "mtllib", path, quoted=False)
            if file.is_file():
                out[name] = src.read(file, "mtllib")
    return types.MappingProxyType(out)


def rig_order(obj: ObjFile, path: Path, src: Source | None = None) -> tuple[np.ndarray, tuple[str, ...], np.ndarray,
                                                                             ObjLayout]:
    """The rig's vertex order (file vertex of each rig vertex), parts, labels and layout."""
    parts, labels = parts_of(obj)
    order = np.argsort(labels, kind="stable")
    order.setflags(write=False)
    src = src if src is not None else Source(path)
    layout = ObjLayout(str(path), obj.lines, obj.v_lines, obj.v_suffix, order, parts, _materials(obj, path, src))
    return order, parts, labels[order], layout


def _renumber(polygons: np.ndarray, order: np.ndarray) -> np.ndarray:
    rank = np.empty(len(order) + 1, dtype=np.int64)
    rank[order] = np.arange(len(order))
    rank[-1] = -1
    return rank[polygons]


def parse_shape_obj(path: Path, rest: np.ndarray, polygons: np.ndarray, neutral: Path,
                    source: Source | None = None) -> np.ndarray:
    """The ``(V, 3)`` vertices (file order) of a shape OBJ that must match ``neutral``'s vertex count and faces."""
    shape = parse_obj(path, source)
    verts, faces = shape.verts, shape.polygons
    if verts.shape != rest.shape:
        raise fail(path, f"has {len(verts)} vertices but {neutral.name} has {len(rest)}")
    if faces.shape != polygons.shape or not np.array_equal(faces, polygons):
        if len(faces) != len(polygons):
            raise fail(path, f"has {len(faces)} faces but {neutral.name} has {len(polygons)}")
        width = min(faces.shape[1], polygons.shape[1])
        diff = np.flatnonzero((faces[:, :width] != polygons[:, :width]).any(axis=1))
        where = f"face {diff[0]}" if diff.size else "face sizes"
        raise fail(path, f"face list differs from {neutral.name} (first difference: {where})")
    return verts


def load_obj_file(path: Path, source: Source | None = None) -> Rig:
    """A single ``.obj``: a rest mesh without shapes, one part per group."""
    src = source if source is not None else Source(path)
    obj = parse_obj(path, src)
    order, parts, labels, layout = rig_order(obj, path, src)
    return Rig(obj.verts[order], _renumber(obj.polygons, order), source=str(path), parts=parts,
               vertex_part=labels, layout=layout)


def load_obj_folder(folder: Path, source: Source | None = None) -> Rig:
    """An OBJ rig folder: ``neutral.obj``, one OBJ per shape, ``shapes.txt``, ``landmarks.json``
    (every file inside the folder, unless ``source`` allows external files)."""
    src = source if source is not None else Source(folder, folder=True)
    neutral = folder / NEUTRAL
    obj = parse_obj(neutral, src)
    manifest = folder / MANIFEST
    if manifest.exists():
        lines = src.read_member(manifest, MANIFEST).decode("utf-8", errors="replace").splitlines()
        names = [s.strip() for s in lines if s.strip() and not s.strip().startswith("#")]
        for name in names:
            check_file_name(name, manifest)
    else:
        names = sorted(p.stem for p in folder.glob("*.obj") if p.name != NEUTRAL and p.is_file())
    src.charge(len(names) * obj.verts.size * 8, f"{len(names)} shapes of {len(obj.verts)} vertices")
    shapes = np.asarray([parse_shape_obj(folder / f"{n}.obj", obj.verts, obj.polygons, neutral, src) for n in names])
    order, parts, labels, layout = rig_order(obj, neutral, src)
    landmarks = None
    if (folder / LANDMARKS).exists():
        landmarks = src.json(folder / LANDMARKS)
        if not isinstance(landmarks, dict):
            raise fail(folder / LANDMARKS, "must be a JSON object {name: vertex id}")
        rank = np.argsort(order)
        landmarks = {k: int(rank[v]) if isinstance(v, int) and 0 <= v < len(rank) else v for k, v in landmarks.items()}
    return Rig(obj.verts[order], _renumber(obj.polygons, order), names,
               shapes.reshape(len(names), *obj.verts.shape)[:, order], landmarks, source=str(folder),
               parts=parts, vertex_part=labels, layout=dataclasses.replace(layout, source=str(folder)))


def _layout(rig: Rig) -> ObjLayout | None:
    layout = rig.layout
    if isinstance(layout, ObjLayout) and len(layout.order) == rig.n_vertices and layout.parts == rig.parts:
        return layout
    return None


def _obj_text(positions: np.ndarray, faces_text: str) -> bytes:
    """OBJ bytes for ``(V, 3)`` positions (exact ``repr`` floats) followed by the ``f`` lines."""
    vs = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in positions.tolist())
    return ("# written by ctjax\n" + vs + faces_text).encode("utf-8")


def _faces_text(rig: Rig) -> str:
    """The ``f`` lines, grouped per part under ``o <part>`` when the rig has parts and no polygon
    crosses two (a reader then finds the same parts)."""
    def lines(polygons: np.ndarray) -> str:
        return "".join("f " + " ".join(str(i + 1) for i in row if i >= 0) + "\n" for row in polygons.tolist())

    p = rig.polygons
    part = rig.vertex_part[p[:, 0]]
    labels = np.where(p >= 0, rig.vertex_part[np.maximum(p, 0)], part[:, None])
    if len(rig.parts) == 1 or (labels != part[:, None]).any():
        return lines(p)
    return "".join(f"o {name}\n" + lines(p[part == k]) for k, name in enumerate(rig.parts) if (part == k).any())


def obj_folder_files(rig: Rig, path: Path) -> dict[str, bytes]:
    """The files of an OBJ rig folder for ``rig`` (file name -> bytes)."""
    lowered: dict[str, str] = {}
    for name in rig.names:
        check_file_name(name, path)
        if name.lower() in lowered:
            raise fail(path, f"shape names {lowered[name.lower()]!r} and {name!r} differ only in case; "
                             "their OBJ files would collide on case-insensitive file systems")
        lowered[name.lower()] = name
    layout = _layout(rig)
    faces = None if layout is not None else _faces_text(rig)

    def text(positions: np.ndarray) -> bytes:
        return layout.text(positions) if layout is not None else _obj_text(positions, faces)

    order = layout.order if layout is not None else np.arange(rig.n_vertices)
    files = {NEUTRAL: text(rig.rest)}
    files.update({f"{n}.obj": text(s) for n, s in zip(rig.names, rig.shapes)})
    files[MANIFEST] = "".join(f"{n}\n" for n in rig.names).encode("utf-8")
    if rig.landmarks:
        files[LANDMARKS] = json.dumps({k: int(order[v]) for k, v in rig.landmarks.items()}, indent=1).encode("utf-8")
    for name, data in (layout.materials.items() if layout is not None else ()):
        if name.lower() not in {f.lower() for f in files}:
            files[name] = data
    return files


def single_obj_bytes(rig: Rig, path: Path) -> bytes:
    """A single ``.obj``: the rest mesh (a rig with shapes needs a folder)."""
    if len(rig):
        raise fail(path, f"a single .obj holds only the rest mesh, but the rig has {len(rig)} shapes; "
                         "save to a folder (a path without extension) instead")
    layout = _layout(rig)
    return layout.text(rig.rest) if layout is not None else _obj_text(rig.rest, _faces_text(rig))
