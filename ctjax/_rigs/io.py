"""Reading and writing rigs: OBJ, glTF 2.0 (.glb/.gltf), .npz, FBX/.blend, USD and ICT-FaceKit FaceXModel.

:func:`load_rig` picks the format from the path: a folder by its content, a file by its extension.
:func:`save_rig` picks it from the extension (no extension: an OBJ folder). A rig keeps its parts
(objects) in every format; readers order the vertices part by part (a file of one part keeps its
vertex order exactly), and quads stay quads wherever the format can say so.

Formats
-------
OBJ folder (read and write; :mod:`ctjax._rigs.obj`)
    ``neutral.obj`` (the rest mesh) plus ``<name>.obj`` per shape, every file with the same vertex
    count and the same face list. Shape order: the names listed in ``shapes.txt`` (one per line,
    blank lines and ``#`` comments ignored; ``.obj`` files not listed are ignored), or, without a
    ``shapes.txt``, all other ``*.obj`` files sorted by name (Python ``sorted``, code-point order,
    so ``Z`` sorts before ``a``). ctjax always writes ``shapes.txt``, so its order survives.
    Optional ``landmarks.json``: ``{"name": vertex_id, ...}`` (ids in the files' vertex order).
    ``f`` accepts ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn`` and negative, relative indices. ``o`` /
    ``g`` groups are parts; a rig read from OBJ is written back with the neutral's own lines
    (``vt``, ``vn``, groups, materials and its ``.mtl`` files kept), only the ``v`` lines changed.
    Positions are written with :func:`repr`, so float64 values round-trip exactly.
A single ``.obj`` file (read and write)
    A rest mesh with no shapes (e.g. a character's neutral); landmarks are not stored.
glTF 2.0 ``.glb`` / ``.gltf`` (read and write; :mod:`ctjax._rigs.gltf`)
    Multi-object scenes as exporters write them: one part per mesh with morph targets (or every
    mesh, in a file without any), node transforms applied, split vertices welded; a rig read from
    glTF is written back into the same file with only its morph targets replaced (a ``.gltf`` with
    its ``.bin`` and the textures it references beside it, never over an input). **Precision**:
    float32 storage, a round trip is exact to about 1e-6 relative to the coordinates' size.
``.npz`` (read and write)
    Arrays ``rest`` (V, 3), ``polygons`` (P, K) int padded with -1, ``triangles`` (T, 3) int
    (written for other tools; checked against the polygons when read), ``names`` (N,) str,
    ``shapes`` (N, V, 3) absolute positions, optional ``landmarks`` (K,) int with
    ``landmark_names`` (K,) str, ``parts`` (P,) str and ``vertex_part`` (V,) int. Also read: the
    ICT layout of ``shared/data/ict_facekit/*.npz`` (``neutral``, ``triangles``, ``polygons``,
    ``expression_names``, ``expression_deltas``, ``landmarks``, ``landmark_ids``, ``part_names``,
    ``vertex_part``); its identity modes are not part of a rig and are ignored.
FBX ``.fbx`` (binary) and Blender ``.blend`` (read and write; :mod:`ctjax._rigs.blender`)
    Through Blender's own importers and exporters (``pip install "ctjax[blender]"``): one part per
    mesh object, world space, shape keys as shapes; a rig read from one is written back into the
    same scene with only its shape keys replaced. float32 in the file.
USD ``.usd`` / ``.usda`` / ``.usdc`` (read and write; :mod:`ctjax._rigs.usd`)
    UsdSkel blend shapes through usd-core (``pip install "ctjax[usd]"``): one part per ``Mesh``
    prim, sparse ``pointIndices``; a rig read from USD is written back into its (flattened) stage
    with only the blend shapes replaced. float32 in the file.
ICT-FaceKit ``FaceXModel`` folder (read only)
    ``generic_neutral_mesh.obj`` plus one OBJ per name in ``vertex_indices.json["expressions"]``,
    landmarks from ``"idx_to_landmark_verts"`` (named by their position, ``"0"``…``"67"``), cropped
    to a face area: ``"narrow"`` (vertices [0:6705], polygons [0:6559]), ``"full"`` ([0:9408],
    [0:9229]) or ``"all"`` (the whole model, no crop). ``face_area`` applies to this format only.

Reading files from others (:mod:`ctjax._rigs.reading`, ``docs/files-from-others.md``): a file that
an input names (a glTF buffer or image, an ``.mtl``, a USD layer, the files of a rig folder) must
be inside the input's folder unless ``allow_external=True``; only regular files are read, each
to its declared length; and what one file declares (its size, the files it names, the arrays it
declares) is capped, 4 GiB by default (``max_file_bytes``, ``CTJAX_MAX_FILE_BYTES``).

Writing is atomic: the output is written to a hidden temporary sibling and renamed into place
(for a folder that replaces another, the old one is moved aside first and deleted after). An
existing output is replaced only with ``force=True``, and a folder only if it is an OBJ rig folder
(it has a ``neutral.obj``). Inputs are never modified. Every problem with a file raises
:class:`~ctjax._rigs.rig.RigError` naming the file.
"""

from __future__ import annotations

import io
import os
import secrets
import shutil
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from .._base.files import FileRuleError, npz_arrays
from .common import fail
from .gltf import GltfLayout, gltf_files, load_gltf
from .obj import (
    NEUTRAL,
    check_file_name,
    load_obj_file,
    load_obj_folder,
    obj_folder_files,
    parse_obj,
    parse_shape_obj,
    single_obj_bytes,
)
from .reading import CAP_HINT, ReadPolicy, Source, policy
from .rig import Rig, RigError

__all__ = ["FACE_AREAS", "file_vertex_counts", "load_rig", "save_rig"]

#: ICT-FaceKit face areas as (vertex count, polygon count) prefixes of the full model.
FACE_AREAS: Mapping[str, tuple[int, int] | None] = {"narrow": (6706, 6560), "full": (9409, 9230), "all": None}

_NEUTRAL = NEUTRAL
_ICT_NEUTRAL = "generic_neutral_mesh.obj"
_ICT_CONFIG = "vertex_indices.json"


_fail = fail


# --------------------------------------------------------------------------------------------
# ICT-FaceKit FaceXModel


def _load_ict_folder(folder: Path, area: tuple[int, int] | None, src: Source) -> Rig:
    config_path = folder / _ICT_CONFIG
    config = src.json(config_path)
    names = config.get("expressions") if isinstance(config, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _fail(config_path, 'needs "expressions": a list of expression names')
    for name in names:
        check_file_name(name, config_path)
    neutral = folder / _ICT_NEUTRAL
    ict = parse_obj(neutral, src)
    rest, polygons = ict.verts, ict.polygons
    src.charge(len(names) * rest.size * 8, f"{len(names)} shapes of {len(rest)} vertices")
    shapes = np.asarray([parse_shape_obj(folder / f"{n}.obj", rest, polygons, neutral, src) for n in names])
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


def _load_npz(path: Path, src: Source | None = None) -> Rig:
    """An ``.npz`` rig; each member's ``.npy`` header is checked (plain dtype, shape times item size
    within the member and the cap) before the member is read, and nothing is unpickled."""
    src = src if src is not None else Source(path)
    data = src.read_self()
    try:
        arrays = npz_arrays(data, limit=src.rules.max_bytes, spent=src.declared)
    except FileRuleError as e:
        raise src.fail(f"{e}{f' ({CAP_HINT})' if 'over the cap' in str(e) else ''}") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise _fail(path, f"not a readable .npz archive ({type(e).__name__}: {e})") from None
    src.charge(sum(a.nbytes for a in arrays.values()), "its arrays")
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


def _load_blender(path: Path, src: Source) -> Rig:
    from .blender import load_blender_rig

    src.check_self()  # a regular file within the cap (Blender reads it)
    return load_blender_rig(path)


def _blender_bytes(rig: Rig, path: Path) -> bytes:
    from .blender import blender_rig_bytes

    return blender_rig_bytes(rig, path)


def _load_usd(path: Path, src: Source) -> Rig:
    from .usd import load_usd

    return load_usd(path, src)


def _usd_bytes(rig: Rig, path: Path) -> bytes:
    from .usd import usd_bytes

    return usd_bytes(rig, path)


# --------------------------------------------------------------------------------------------
# Dispatch and atomic writes


def _face_area(face_area: str) -> tuple[int, int] | None:
    if face_area not in FACE_AREAS:
        raise RigError(f"unknown ICT face area {face_area!r}; choose one of {sorted(FACE_AREAS)}")
    return FACE_AREAS[face_area]


def load_rig(path: str | os.PathLike, *, face_area: str = "narrow", allow_external: bool | None = None,
             max_file_bytes: int | None = None) -> Rig:
    """Read a rig from disk; the format comes from the path (see the module docstring).

    Args:
        path: an OBJ rig folder (``neutral.obj`` + ``<name>.obj``), an ICT-FaceKit ``FaceXModel``
            folder, or a ``.glb`` / ``.gltf`` / ``.npz`` / ``.obj`` / ``.fbx`` / ``.blend`` /
            ``.usd`` / ``.usda`` / ``.usdc`` file.
        face_area: for ICT ``FaceXModel`` folders only: ``"narrow"`` (6706 vertices, 6560
            polygons), ``"full"`` (9409, 9230) or ``"all"``.
        allow_external: also read files the rig file names outside its own folder (glTF buffers
            and images at absolute paths, ``..`` or symlinks leaving the folder; USD layers; the
            files of a rig folder). Default (``None``): the enclosing
            :func:`ctjax._rigs.reading.reading` block's choice, else ``False``: refused.
        max_file_bytes: the cap on the bytes one file declares (its size, the files it names, the
            arrays it declares). Default: the enclosing block's, else ``CTJAX_MAX_FILE_BYTES``,
            else 4 GiB.

    Returns:
        The :class:`~ctjax._rigs.rig.Rig`, with ``source`` set to ``path``.

    Raises:
        RigError: a missing path, an unknown extension or folder layout, malformed content, a
            file outside the folder, a device or FIFO, a file shorter than it declares, or over the
            cap; the message names the file and the rule.
    """
    path = Path(path)
    area = _face_area(face_area)
    rules = policy(allow_external, max_file_bytes)
    try:
        return _load(path, area, rules)
    except RecursionError:  # a reader outside ctjax (usd-core, numpy) nesting with the file
        raise _fail(path, "nested too deeply to read") from None
    except MemoryError:
        raise _fail(path, f"not enough memory to read it ({rules.max_bytes} bytes is the cap on what one file "
                          f"may declare: {CAP_HINT.replace('raise', 'lower')})") from None


def _load(path: Path, area: tuple[int, int] | None, rules: ReadPolicy) -> Rig:
    if path.is_dir():
        src = Source(path, rules, folder=True)
        if (path / _ICT_NEUTRAL).is_file() and (path / _ICT_CONFIG).is_file():
            return _load_ict_folder(path, area, src)
        if (path / _NEUTRAL).is_file():
            return load_obj_folder(path, src)
        raise _fail(path, f"folder has neither {_NEUTRAL} (an OBJ rig folder) nor {_ICT_NEUTRAL} and "
                          f"{_ICT_CONFIG} (an ICT-FaceKit FaceXModel folder)")
    if not path.exists() and not path.is_symlink():
        raise _fail(path, "no such file or folder")
    readers: dict[str, Callable[[Path, Source], Rig]] = {
        ".glb": load_gltf, ".gltf": load_gltf, ".npz": _load_npz, ".obj": load_obj_file,
        ".fbx": _load_blender, ".blend": _load_blender, ".usd": _load_usd, ".usda": _load_usd, ".usdc": _load_usd}
    suffix = path.suffix.lower()
    if suffix not in readers:
        raise _fail(path, f"unknown rig file extension {path.suffix!r}; ctjax reads {sorted(readers)} "
                          "files and OBJ / FaceXModel folders")
    return readers[suffix](path, Source(path, rules))


def file_vertex_counts(rig: Rig) -> tuple[int, ...] | None:
    """Each part's vertex count in the file the rig was read from, before welding; ``None`` when the
    rig holds no such layout (a format that does not split vertices, or a rig built in code)."""
    layout = rig.layout
    if isinstance(layout, GltfLayout) and layout.part_names == rig.parts and len(layout.parts) == len(rig.parts):
        return tuple(len(p.to_rig) for p in layout.parts)
    return None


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
        path: ``.glb``, ``.gltf`` (with ``<stem>.bin`` beside it when the rig was read from a
            ``.gltf`` with its buffer in a file), ``.npz``, ``.obj`` (rest mesh only, for a rig
            without shapes), or a path without extension for an OBJ rig folder (``neutral.obj``,
            ``<name>.obj``, ``shapes.txt`` and, with landmarks, ``landmarks.json``). The parent folder must exist.
        force: replace an existing output (a folder only if it is an OBJ rig folder).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        RigError: an unknown extension, an existing output without ``force``, names that cannot be
            file names (OBJ folder), a rig without shapes for ``.glb``, or a write error.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    writers: dict[str, Callable[[Rig, Path], bytes]] = {".npz": _npz_bytes, ".obj": single_obj_bytes,
                                                        ".fbx": _blender_bytes, ".blend": _blender_bytes,
                                                        ".usd": _usd_bytes, ".usda": _usd_bytes, ".usdc": _usd_bytes}
    if suffix in (".glb", ".gltf"):
        _write_files(gltf_files(rig, path), force)
        return path
    if suffix == "":
        content: bytes | dict[str, bytes] = obj_folder_files(rig, path)
    elif suffix in writers:
        content = writers[suffix](rig, path)
    else:
        known = sorted([*writers, ".glb", ".gltf"])
        raise _fail(path, f"unknown rig file extension {path.suffix!r}; ctjax writes {known} files "
                          "and OBJ folders (a path without extension)")
    _write_atomic(path, content, force)
    return path


def _write_files(files: dict[Path, bytes], force: bool) -> None:
    """Write a file and its companions (a ``.gltf``'s ``.bin``, its textures), each atomically, the
    companions first (those already there with the same bytes are left alone, their folders made);
    none is written if any exists without ``force``, and new companions are removed if a later write fails."""
    main, *companions = files
    same = {p for p in companions if p.is_file() and not p.is_symlink() and p.read_bytes() == files[p]}
    for path in files:
        if (path.exists() or path.is_symlink()) and not force and path not in same:
            raise _fail(path, "already exists; pass force=True to overwrite it")
    created = []
    try:
        for path in [*companions, main]:
            if path in same:
                continue
            existed = path.exists() or path.is_symlink()
            if path != main:
                path.parent.mkdir(parents=True, exist_ok=True)
            _write_atomic(path, files[path], force)
            if not existed:
                created.append(path)
    except BaseException:
        for path in created:
            _remove(path)
        raise
