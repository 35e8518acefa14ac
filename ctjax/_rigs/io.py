"""Reading and writing rigs: OBJ folders, glTF 2.0 (.glb/.gltf), .npz and ICT-FaceKit FaceXModel.

:func:`load_rig` picks the format from the path: a folder by its content, a file by its extension.
:func:`save_rig` picks it from the extension (no extension: an OBJ folder). Vertex order is kept
exactly in every format, and quads stay quads wherever the format can say so.

Formats
-------
OBJ folder (read and write)
    ``neutral.obj`` (the rest mesh) plus ``<name>.obj`` per shape, every file with the same vertex
    count and the same face list. Shape order: the names listed in ``shapes.txt`` (one per line,
    blank lines and ``#`` comments ignored; ``.obj`` files not listed are ignored), or, without a
    ``shapes.txt``, all other ``*.obj`` files sorted by name (Python ``sorted``, code-point order,
    so ``Z`` sorts before ``a``). ctjax always writes ``shapes.txt``, so its order survives.
    Optional ``landmarks.json``: ``{"name": vertex_id, ...}``. Only ``v`` and ``f`` lines are read
    (``f`` accepts ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn`` and negative, relative indices); ``vt``,
    ``vn``, groups and materials are ignored and not written. Positions are written with
    :func:`repr`, so float64 values round-trip exactly.
A single ``.obj`` file (read and write)
    A rest mesh with no shapes (e.g. a character's neutral); landmarks are not stored.
glTF 2.0 ``.glb`` (read and write) / ``.gltf`` (read)
    The one mesh that has morph targets; its primitives (triangles mode) are concatenated in order.
    Shapes are ``POSITION + target POSITION`` (dense or sparse accessors); names come from
    ``mesh.extras.targetNames`` (the Blender convention), else ``target_0``, ``target_1``...
    Node transforms are not applied. Written as one triangle primitive with float32 ``POSITION``
    (min/max set, as the spec requires), uint32 indices, one morph target per shape holding its
    float32 delta, default weights 0. **Precision**: float32 storage, so a round trip is exact
    to about 1e-6 relative to the coordinates' size, not to float64. glTF cannot hold polygons:
    ctjax stores them in ``mesh.extras.ctjaxPolygons`` (rows padded with -1) and landmarks in
    ``mesh.extras.ctjaxLandmarks``; other tools see the triangles. On reading, the stored
    polygons are used only if their fan split equals the file's triangles, else the triangles
    are the polygons. ``.gltf`` buffers may be ``data:`` URIs or files next to the ``.gltf``.
``.npz`` (read and write)
    Arrays ``rest`` (V, 3), ``polygons`` (P, K) int padded with -1, ``triangles`` (T, 3) int
    (written for other tools; checked against the polygons when read), ``names`` (N,) str,
    ``shapes`` (N, V, 3) absolute positions, optional ``landmarks`` (K,) int with
    ``landmark_names`` (K,) str. Also read: the ICT layout of ``shared/data/ict_facekit/*.npz``
    (``neutral``, ``triangles``, ``polygons``, ``expression_names``, ``expression_deltas``,
    ``landmarks``, ``landmark_ids``); its identity modes are not part of a rig and are ignored.
ICT-FaceKit ``FaceXModel`` folder (read only)
    ``generic_neutral_mesh.obj`` plus one OBJ per name in ``vertex_indices.json["expressions"]``,
    landmarks from ``"idx_to_landmark_verts"`` (named by their position, ``"0"``…``"67"``), cropped
    to a face area: ``"narrow"`` (vertices [0:6705], polygons [0:6559]), ``"full"`` ([0:9408],
    [0:9229]) or ``"all"`` (the whole model, no crop). ``face_area`` applies to this format only.

Writing is atomic: the output is written to a hidden temporary sibling and renamed into place
(for a folder that replaces another, the old one is moved aside first and deleted after). An
existing output is replaced only with ``force=True``, and a folder only if it is an OBJ rig folder
(it has a ``neutral.obj``). Inputs are never modified. Every problem with a file raises
:class:`~ctjax._rigs.rig.RigError` naming the file.
"""

from __future__ import annotations

import io
import json
import os
import secrets
import shutil
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from .common import fail, read_bytes, read_json
from .gltf import gltf_bytes, load_gltf
from .rig import Rig, RigError

__all__ = ["FACE_AREAS", "load_rig", "save_rig"]

#: ICT-FaceKit face areas as (vertex count, polygon count) prefixes of the full model.
FACE_AREAS: Mapping[str, tuple[int, int] | None] = {"narrow": (6706, 6560), "full": (9409, 9230), "all": None}

_MANIFEST = "shapes.txt"
_LANDMARKS = "landmarks.json"
_NEUTRAL = "neutral.obj"
_ICT_NEUTRAL = "generic_neutral_mesh.obj"
_ICT_CONFIG = "vertex_indices.json"


_fail, _read_bytes, _read_json = fail, read_bytes, read_json


# --------------------------------------------------------------------------------------------
# OBJ


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` float64 and polygons ``(P, K)`` int64 (-1 padded) of an OBJ file.

    One pass collects the tokens of ``v`` and ``f`` lines; NumPy converts them in bulk, and only
    when that fails are the tokens re-read one by one to name the offending line.
    """
    text = _read_bytes(path).decode("utf-8", errors="replace")
    v_tok: list[list[str]] = []
    v_line: list[int] = []
    f_tok: list[list[str]] = []
    f_line: list[int] = []
    f_base: list[int] = []  # vertices defined before each face, for negative (relative) indices
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = (line.split("#", 1)[0] if "#" in line else line).split()
        if not tok:
            continue
        if tok[0] == "v":
            if len(tok) < 4:
                raise _fail(path, f"line {lineno}: a vertex needs 3 numbers, got {line.strip()[:60]!r}")
            v_tok.append(tok[1:4])
            v_line.append(lineno)
        elif tok[0] == "f":
            if len(tok) < 4:
                raise _fail(path, f"line {lineno}: a face needs at least 3 vertices, got {line.strip()[:60]!r}")
            f_tok.append([t.partition("/")[0] for t in tok[1:]] if "/" in line else tok[1:])
            f_line.append(lineno)
            f_base.append(len(v_tok))
    if not f_tok:
        raise _fail(path, "no faces (f lines)")
    try:
        verts = np.array(v_tok, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise _bad_token(v_tok, v_line, float, path, "a vertex needs 3 numbers, got") from None
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise _fail(path, f"line {v_line[int(np.argmax(bad))]}: non-finite vertex coordinate")
    counts = np.fromiter(map(len, f_tok), dtype=np.int64, count=len(f_tok))
    try:
        flat = np.array([t for row in f_tok for t in row], dtype=np.int64)
    except (ValueError, OverflowError):
        raise _bad_token(f_tok, f_line, int, path, "bad face vertex") from None
    face = np.repeat(np.arange(len(f_tok)), counts)
    base = np.repeat(np.asarray(f_base, dtype=np.int64), counts)
    idx = np.where(flat > 0, flat - 1, base + flat)
    bad = (flat == 0) | (idx < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise _fail(path, f"line {f_line[face[k]]}: face vertex index {flat[k]} is invalid here")
    if (idx >= len(verts)).any():
        k = int(np.argmax(idx >= len(verts)))
        raise _fail(path, f"line {f_line[face[k]]}: face indexes vertex {idx[k] + 1} but the file has "
                          f"{len(verts)} vertices (truncated?)")
    polygons = np.full((len(f_tok), max(int(counts.max()), 3)), -1, dtype=np.int64)
    polygons[face, np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)] = idx
    return verts, polygons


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
                return _fail(path, f"line {lineno}: {problem} {t[:30]!r}")
    return _fail(path, f"{problem}: numbers NumPy cannot read")


def _parse_shape_obj(path: Path, rest: np.ndarray, polygons: np.ndarray, neutral: Path) -> np.ndarray:
    """The ``(V, 3)`` vertices of a shape OBJ that must match ``neutral``'s vertex count and faces."""
    verts, faces = _parse_obj(path)
    if verts.shape != rest.shape:
        raise _fail(path, f"has {len(verts)} vertices but {neutral.name} has {len(rest)}")
    if faces.shape != polygons.shape or not np.array_equal(faces, polygons):
        if len(faces) != len(polygons):
            raise _fail(path, f"has {len(faces)} faces but {neutral.name} has {len(polygons)}")
        width = min(faces.shape[1], polygons.shape[1])
        diff = np.flatnonzero((faces[:, :width] != polygons[:, :width]).any(axis=1))
        where = f"face {diff[0]}" if diff.size else "face sizes"
        raise _fail(path, f"face list differs from {neutral.name} (first difference: {where})")
    return verts


def _obj_text(positions: np.ndarray, faces_text: str) -> bytes:
    """OBJ bytes for ``(V, 3)`` positions (exact ``repr`` floats) followed by the ``f`` lines."""
    vs = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in positions.tolist())
    return ("# written by ctjax\n" + vs + faces_text).encode("utf-8")


def _faces_text(polygons: np.ndarray) -> str:
    return "".join("f " + " ".join(str(i + 1) for i in row if i >= 0) + "\n" for row in polygons.tolist())


def _check_file_name(name: str, where: Path | str) -> None:
    if any(c in name for c in '/\\:*?"<>|\0') or name.startswith(".") or name.lower() == "neutral":
        raise _fail(where, f"shape name {name!r} cannot be an OBJ file name in a rig folder")


def _load_obj_file(path: Path) -> Rig:
    verts, polygons = _parse_obj(path)
    return Rig(verts, polygons, source=str(path))


def _load_obj_folder(folder: Path) -> Rig:
    neutral = folder / _NEUTRAL
    rest, polygons = _parse_obj(neutral)
    manifest = folder / _MANIFEST
    if manifest.exists():
        lines = _read_bytes(manifest).decode("utf-8", errors="replace").splitlines()
        names = [s.strip() for s in lines if s.strip() and not s.strip().startswith("#")]
        for name in names:
            _check_file_name(name, manifest)
    else:
        names = sorted(p.stem for p in folder.glob("*.obj") if p.name != _NEUTRAL and p.is_file())
    shapes = [_parse_shape_obj(folder / f"{n}.obj", rest, polygons, neutral) for n in names]
    landmarks = None
    if (folder / _LANDMARKS).exists():
        landmarks = _read_json(folder / _LANDMARKS)
        if not isinstance(landmarks, dict):
            raise _fail(folder / _LANDMARKS, "must be a JSON object {name: vertex id}")
    return Rig(rest, polygons, names, np.asarray(shapes).reshape(len(names), *rest.shape),
               landmarks, source=str(folder))


def _obj_folder_files(rig: Rig, path: Path) -> dict[str, bytes]:
    lowered: dict[str, str] = {}
    for name in rig.names:
        _check_file_name(name, path)
        if name.lower() in lowered:
            raise _fail(path, f"shape names {lowered[name.lower()]!r} and {name!r} differ only in case; "
                              "their OBJ files would collide on case-insensitive file systems")
        lowered[name.lower()] = name
    faces = _faces_text(rig.polygons)
    files = {_NEUTRAL: _obj_text(rig.rest, faces)}
    files.update({f"{n}.obj": _obj_text(s, faces) for n, s in zip(rig.names, rig.shapes)})
    files[_MANIFEST] = "".join(f"{n}\n" for n in rig.names).encode("utf-8")
    if rig.landmarks:
        files[_LANDMARKS] = json.dumps(dict(rig.landmarks), indent=1).encode("utf-8")
    return files


def _single_obj_bytes(rig: Rig, path: Path) -> bytes:
    if len(rig):
        raise _fail(path, f"a single .obj holds only the rest mesh, but the rig has {len(rig)} shapes; "
                          "save to a folder (a path without extension) instead")
    return _obj_text(rig.rest, _faces_text(rig.polygons))


# --------------------------------------------------------------------------------------------
# ICT-FaceKit FaceXModel


def _load_ict_folder(folder: Path, area: tuple[int, int] | None) -> Rig:
    config_path = folder / _ICT_CONFIG
    config = _read_json(config_path)
    names = config.get("expressions") if isinstance(config, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _fail(config_path, 'needs "expressions": a list of expression names')
    for name in names:
        _check_file_name(name, config_path)
    neutral = folder / _ICT_NEUTRAL
    rest, polygons = _parse_obj(neutral)
    shapes = np.asarray([_parse_shape_obj(folder / f"{n}.obj", rest, polygons, neutral) for n in names])
    shapes = shapes.reshape(len(names), *rest.shape)
    marks = config.get("idx_to_landmark_verts", [])
    if not isinstance(marks, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                              for v in marks):
        raise _fail(config_path, '"idx_to_landmark_verts" must be a list of vertex ids')
    n_v, n_p = area if area is not None else (len(rest), len(polygons))
    if len(rest) < n_v or len(polygons) < n_p:
        raise _fail(neutral, f"has {len(rest)} vertices and {len(polygons)} polygons, fewer than the "
                             f"face area's {n_v} and {n_p}")
    polygons = polygons[:n_p]
    if polygons.max() >= n_v:
        raise _fail(neutral, f"a polygon of the face area uses vertex {polygons.max()}, outside [0, {n_v})")
    width = int((polygons >= 0).sum(axis=1).max())
    landmarks = {str(k): v for k, v in enumerate(marks) if v < n_v}
    return Rig(rest[:n_v], polygons[:, :width], names, shapes[:, :n_v], landmarks, source=str(folder))


# --------------------------------------------------------------------------------------------
# NPZ


def _load_npz(path: Path) -> Rig:
    try:  # our own file handle: np.load leaks its own when the zip is malformed
        with open(path, "rb") as f:
            archive = np.load(f, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise _fail(path, "holds a single .npy array, not an .npz archive")
            with archive:
                arrays = {k: archive[k] for k in archive.files}
    except RigError:
        raise
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise _fail(path, f"not a readable .npz archive ({type(e).__name__}: {e})") from None
    if "rest" in arrays:
        rest, names_key, shapes = arrays["rest"], "names", arrays.get("shapes")
        marks, mark_names = arrays.get("landmarks"), arrays.get("landmark_names")
    elif "neutral" in arrays and "expression_deltas" in arrays:
        rest, names_key = arrays["neutral"], "expression_names"
        deltas = arrays["expression_deltas"]
        if deltas.dtype.kind != "f" or rest.dtype.kind != "f" or deltas.shape[1:] != rest.shape:
            raise _fail(path, f"expression_deltas {deltas.shape} {deltas.dtype} do not fit neutral "
                              f"{rest.shape} {rest.dtype}")
        shapes = rest.astype(np.float64)[None] + deltas.astype(np.float64)
        marks, mark_names = arrays.get("landmarks"), arrays.get("landmark_ids")
    else:
        raise _fail(path, f"unknown .npz layout (arrays: {sorted(arrays)}); expected rest/polygons/names/"
                          "shapes, or the ICT layout neutral/expression_names/expression_deltas")
    names = arrays.get(names_key, np.zeros(0, dtype=str))
    if names.ndim != 1 or (names.size and names.dtype.kind != "U"):
        raise _fail(path, f"{names_key} must be a (N,) string array, got {names.shape} {names.dtype}")
    triangles, polygons = arrays.get("triangles"), arrays.get("polygons")
    if polygons is None and triangles is None:
        raise _fail(path, "has neither polygons nor triangles")
    landmarks = None
    if marks is not None:
        if mark_names is None:
            mark_names = np.arange(len(marks))
        if marks.ndim != 1 or mark_names.shape != marks.shape or marks.dtype.kind not in "iu":
            raise _fail(path, "landmarks must be a (K,) int array with (K,) landmark names")
        landmarks = dict(zip((str(k) for k in mark_names.tolist()), marks.tolist()))
    parts, vertex_part = _npz_parts(arrays, path)
    rig = Rig(rest, triangles if polygons is None else polygons, tuple(str(n) for n in names), shapes,
              landmarks, source=str(path), parts=parts, vertex_part=vertex_part)
    if triangles is not None and not np.array_equal(np.asarray(triangles), rig.triangles):
        raise _fail(path, "triangles are not the polygons split by a fan from each polygon's first vertex")
    return rig


def _npz_parts(arrays: Mapping[str, np.ndarray], path: Path) -> tuple[tuple[str, ...], np.ndarray | None]:
    """Part names and per-vertex labels: ``parts``/``vertex_part`` (ctjax) or ``part_names`` (ICT)."""
    names = arrays.get("parts", arrays.get("part_names"))
    labels = arrays.get("vertex_part")
    if names is None and labels is None:
        return ("mesh",), None
    if names is None or labels is None or names.ndim != 1 or names.dtype.kind != "U":
        raise _fail(path, "parts need both a (P,) string array of part names and a (V,) int vertex_part")
    return tuple(str(n) for n in names.tolist()), labels


def _npz_bytes(rig: Rig, path: Path) -> bytes:
    arrays = {"rest": rig.rest, "polygons": rig.polygons, "triangles": rig.triangles,
              "names": np.array(rig.names, dtype=str), "shapes": rig.shapes,
              "parts": np.array(rig.parts, dtype=str), "vertex_part": rig.vertex_part}
    if rig.landmarks:
        arrays["landmarks"] = np.array(list(rig.landmarks.values()), dtype=np.int32)
        arrays["landmark_names"] = np.array(list(rig.landmarks), dtype=str)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# FBX and .blend through Blender (ctjax._rigs.blender, bpy), USD (ctjax._rigs.usd, usd-core): optional extras


def _load_blender(path: Path) -> Rig:
    from .blender import load_blender_rig

    return load_blender_rig(path)


def _blender_bytes(rig: Rig, path: Path) -> bytes:
    from .blender import blender_rig_bytes

    return blender_rig_bytes(rig, path)


def _load_usd(path: Path) -> Rig:
    from .usd import load_usd

    return load_usd(path)


def _usd_bytes(rig: Rig, path: Path) -> bytes:
    from .usd import usd_bytes

    return usd_bytes(rig, path)


# --------------------------------------------------------------------------------------------
# Dispatch and atomic writes


def _face_area(face_area: str) -> tuple[int, int] | None:
    if face_area not in FACE_AREAS:
        raise RigError(f"unknown ICT face area {face_area!r}; choose one of {sorted(FACE_AREAS)}")
    return FACE_AREAS[face_area]


def load_rig(path: str | os.PathLike, *, face_area: str = "narrow") -> Rig:
    """Read a rig from disk; the format comes from the path (see the module docstring).

    Args:
        path: an OBJ rig folder (``neutral.obj`` + ``<name>.obj``), an ICT-FaceKit ``FaceXModel``
            folder, or a ``.glb`` / ``.gltf`` / ``.npz`` / ``.obj`` file.
        face_area: for ICT ``FaceXModel`` folders only: ``"narrow"`` (6706 vertices, 6560
            polygons), ``"full"`` (9409, 9230) or ``"all"``.

    Returns:
        The :class:`~ctjax._rigs.rig.Rig`, with ``source`` set to ``path``.

    Raises:
        RigError: a missing path, an unknown extension or folder layout, or malformed content;
            the message names the file and the problem.
    """
    path = Path(path)
    area = _face_area(face_area)
    if path.is_dir():
        if (path / _ICT_NEUTRAL).is_file() and (path / _ICT_CONFIG).is_file():
            return _load_ict_folder(path, area)
        if (path / _NEUTRAL).is_file():
            return _load_obj_folder(path)
        raise _fail(path, f"folder has neither {_NEUTRAL} (an OBJ rig folder) nor {_ICT_NEUTRAL} and "
                          f"{_ICT_CONFIG} (an ICT-FaceKit FaceXModel folder)")
    if not path.exists():
        raise _fail(path, "no such file or folder")
    readers: dict[str, Callable[[Path], Rig]] = {
        ".glb": load_gltf, ".gltf": load_gltf, ".npz": _load_npz, ".obj": _load_obj_file,
        ".fbx": _load_blender, ".blend": _load_blender, ".usd": _load_usd, ".usda": _load_usd, ".usdc": _load_usd}
    suffix = path.suffix.lower()
    if suffix not in readers:
        raise _fail(path, f"unknown rig file extension {path.suffix!r}; ctjax reads {sorted(readers)} "
                          "files and OBJ / FaceXModel folders")
    return readers[suffix](path)


def _sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")


def _write_file(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _write_atomic(path: Path, content: bytes | dict[str, bytes], force: bool) -> None:
    """Write a file (``bytes``) or a folder (file name → bytes) at ``path`` via a temporary sibling."""
    folder = isinstance(content, dict)
    if not path.parent.is_dir():
        raise _fail(path, f"parent folder {path.parent} does not exist")
    if path.exists() or path.is_symlink():
        if not force:
            raise _fail(path, "already exists; pass force=True to overwrite it")
        if path.is_dir() and not folder:
            raise _fail(path, "is a folder; not replacing it with a file")
        if path.is_dir() and not (path / _NEUTRAL).is_file():
            raise _fail(path, f"is a folder without {_NEUTRAL}, not an OBJ rig folder; not replacing it")
    tmp = _sibling(path)
    try:
        if folder:
            os.mkdir(tmp)
            for name, data in content.items():
                _write_file(tmp / name, data)
        else:
            _write_file(tmp, content)
        if folder and (path.exists() or path.is_symlink()):
            old = _sibling(path)
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            _remove(old)
        else:
            os.replace(tmp, path)
    except OSError as e:
        raise _fail(path, f"cannot write ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            _remove(tmp)


def save_rig(rig: Rig, path: str | os.PathLike, *, force: bool = False) -> Path:
    """Write ``rig`` to ``path`` atomically; the format comes from the extension.

    Args:
        rig: the rig.
        path: ``.glb``, ``.npz``, ``.obj`` (rest mesh only, for a rig without shapes), or a path
            without extension for an OBJ rig folder (``neutral.obj``, ``<name>.obj``, ``shapes.txt``
            and, with landmarks, ``landmarks.json``). The parent folder must exist.
        force: replace an existing output (a folder only if it is an OBJ rig folder).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        RigError: an unknown extension, an existing output without ``force``, names that cannot be
            file names (OBJ folder), a rig without shapes for ``.glb``, or a write error.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    writers: dict[str, Callable[[Rig, Path], bytes]] = {".glb": gltf_bytes, ".gltf": gltf_bytes, ".npz": _npz_bytes,
                                                        ".obj": _single_obj_bytes, ".fbx": _blender_bytes,
                                                        ".blend": _blender_bytes, ".usd": _usd_bytes,
                                                        ".usda": _usd_bytes, ".usdc": _usd_bytes}
    if suffix == "":
        content: bytes | dict[str, bytes] = _obj_folder_files(rig, path)
    elif suffix in writers:
        content = writers[suffix](rig, path)
    else:
        raise _fail(path, f"unknown rig file extension {path.suffix!r}; ctjax writes {sorted(writers)} "
                          "files and OBJ folders (a path without extension)")
    _write_atomic(path, content, force)
    return path
