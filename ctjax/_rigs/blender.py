"""FBX and ``.blend`` rigs through Blender itself (the ``bpy`` module, ``pip install "ctjax[blender]"``).

Reading (:func:`load_blender_rig`) opens the file in Blender's own importer (FBX) or loader
(``.blend``), in this process. Every mesh object is a part, in name order; its vertices are the
object's own (Blender meshes are not split at seams or hard edges), moved to world space by the
object's ``matrix_world`` (parents included). The shapes are the union of the objects' shape-key
names (the reference key, usually ``Basis``, is the rest), in the key order of the object with the
most keys, then of the others; an object without a key of that name has zero offsets there.
Modifiers are not applied. FBX is binary FBX (Blender's importer does not read ASCII FBX).

Writing (:func:`blender_rig_bytes`) of a rig read from an FBX or ``.blend`` file reopens that file
and replaces only the shape keys: every object keeps its name, transform, mesh, UVs and
materials; each gets a key per shape of the rig (one it did not have before only where the shape
moves it), keys the rig does not hold are removed, and key positions are the rig's world positions
taken back to the object's local space. A rig from any other source is written as a new scene,
one object per part, at the origin. Blender stores float32, so positions round-trip to float32
rounding.

Blender runs in process and keeps one scene: every read or write replaces the ``bpy`` module's
current scene (do not call these from inside an interactive Blender instance with unsaved work).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import io
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .rig import Rig, RigError

__all__ = ["BlenderLayout", "blender_rig_bytes", "load_blender_rig"]

#: The FBX exporter's settings: mesh data as stored (no modifiers, so shape keys survive), no
#: animation bake or leaf bones that the importer would not have put there.
_FBX_EXPORT = dict(use_selection=False, use_mesh_modifiers=False, bake_anim=False, add_leaf_bones=False,
                   use_custom_props=True)


@dataclasses.dataclass(frozen=True)
class BlenderLayout:
    """What the FBX / ``.blend`` writer needs to write a rig back into the file it came from.

    Attributes:
        kind: ``"fbx"`` or ``"blend"``.
        source: the path of the file read.
        objects: the mesh objects' names, one per part, in part order.
        n_vertices: each object's vertex count.
        keys: the shape-key names each object had (reference key excluded).
    """

    kind: str
    source: str
    objects: tuple[str, ...]
    n_vertices: tuple[int, ...]
    keys: tuple[tuple[str, ...], ...]


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Blender's own chatter (its import banner, "FBX export starting...", "Read blend:") silenced:
    it prints from C (file descriptors 1 and 2) and from Python (``sys.stdout``/``sys.stderr``).
    Its errors still reach us as exceptions."""
    libc = ctypes.CDLL(None)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        libc.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def _bpy(path: Path | str) -> Any:
    """The ``bpy`` module, or a RigError naming the file and the extra to install."""
    try:
        with _quiet():
            import bpy
    except ImportError as e:
        raise RigError(f"{path}: FBX and .blend files are read and written through Blender's Python module "
                       f"bpy, which is not installed ({e}); install it with: pip install \"ctjax[blender]\" "
                       "(Python 3.11)") from None
    return bpy


def _open_scene(bpy: Any, path: Path, kind: str) -> None:
    """Replace Blender's current scene by the file at ``path`` (FBX imported into an empty scene)."""
    if not path.is_file():
        raise RigError(f"{path}: no such file")
    try:
        with _quiet():
            if kind == "blend":
                bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
            else:
                bpy.ops.wm.read_factory_settings(use_empty=True)
                bpy.ops.import_scene.fbx(filepath=str(path))
    except (RuntimeError, ValueError, TypeError, AttributeError) as e:  # Blender reports bad files as these
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RigError(f"{path}: Blender cannot read it as {'a .blend' if kind == 'blend' else 'an FBX'} file "
                       f"({first})") from None


def _mesh_objects(bpy: Any) -> list[Any]:
    return sorted((o for o in bpy.context.scene.objects if o.type == "MESH"), key=lambda o: o.name)


def _world(matrix: Any) -> np.ndarray:
    return np.array([list(row) for row in matrix], dtype=np.float64)  # (4, 4)


def _coords(collection: Any, n: int) -> np.ndarray:
    """``(n, 3)`` float64 of a Blender ``co`` collection (vertices or key-block points)."""
    flat = np.empty(3 * n, dtype=np.float32)
    collection.foreach_get("co", flat)
    return flat.reshape(n, 3).astype(np.float64)


def _polygons(mesh: Any) -> list[np.ndarray]:
    starts = np.empty(len(mesh.polygons), dtype=np.int32)
    totals = np.empty(len(mesh.polygons), dtype=np.int32)
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    mesh.polygons.foreach_get("loop_total", totals)
    mesh.loops.foreach_get("vertex_index", loops)
    return [loops[s:s + t] for s, t in zip(starts.tolist(), totals.tolist())]


def _object_keys(obj: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """An object's local rest ``(V, 3)`` and its shape keys by name (absolute local positions)."""
    mesh = obj.data
    n = len(mesh.vertices)
    keys = mesh.shape_keys
    if keys is None or not len(keys.key_blocks):
        return _coords(mesh.vertices, n), {}
    ref = keys.reference_key
    return _coords(ref.data, n), {kb.name: _coords(kb.data, n) for kb in keys.key_blocks if kb.name != ref.name}


def _transform(m: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ m[:3, :3].T + m[:3, 3]


def load_blender_rig(path: str | os.PathLike) -> Rig:
    """Read an ``.fbx`` or ``.blend`` scene through Blender as a Rig with one part per mesh object.

    Returns:
        A :class:`~ctjax._rigs.rig.Rig`: ``rest`` ``(V, 3)`` world positions, parts concatenated
        in object-name order, ``shapes`` ``(N, V, 3)`` over the union of key names, ``layout`` a
        :class:`BlenderLayout` for writing back.

    Raises:
        RigError: bpy not installed (naming the extra), a file Blender cannot read, a scene
            without mesh objects, or malformed geometry; the message names the file.
    """
    path = Path(path)
    kind = "blend" if path.suffix.lower() == ".blend" else "fbx"
    bpy = _bpy(path)
    _open_scene(bpy, path, kind)
    objects = _mesh_objects(bpy)
    if not objects:
        raise RigError(f"{path}: the scene has no mesh objects")
    rests, keys, polygons, offset = [], [], [], 0
    for obj in objects:
        m = _world(obj.matrix_world)
        rest, shapes = _object_keys(obj)
        rests.append(_transform(m, rest))
        keys.append({name: _transform(m, s) for name, s in shapes.items()})
        polygons += [p + offset for p in _polygons(obj.data)]
        offset += len(rest)
    names = list(dict.fromkeys(name for k in sorted(keys, key=len, reverse=True) for name in k))
    rest = np.concatenate(rests)
    shapes = np.stack([np.concatenate([k.get(n, r) for k, r in zip(keys, rests)]) for n in names]) \
        if names else None
    layout = BlenderLayout(kind, str(path), tuple(o.name for o in objects), tuple(len(r) for r in rests),
                           tuple(tuple(k) for k in keys))
    vertex_part = np.repeat(np.arange(len(objects), dtype=np.int32), [len(r) for r in rests])
    return Rig(rest, polygons, names, shapes, source=str(path), parts=layout.objects, vertex_part=vertex_part,
               layout=layout)


def _part_slices(rig: Rig) -> list[np.ndarray]:
    """Each part's vertex ids, in part order."""
    vp = np.zeros(rig.n_vertices, np.int32) if rig.vertex_part is None else np.asarray(rig.vertex_part)
    return [np.flatnonzero(vp == p) for p in range(len(rig.parts))]


def _write_keys(obj: Any, rest_world: np.ndarray, shapes: dict[str, np.ndarray], had: tuple[str, ...],
                where: Path) -> None:
    """Set ``obj``'s shape keys to ``shapes`` (name → ``(V, 3)`` world positions), keeping its rest."""
    m = _world(obj.matrix_world)
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise RigError(f"{where}: object {obj.name!r} has a singular transform; its shapes cannot be written")
    inv = np.linalg.inv(m)
    extent = float(np.ptp(rest_world, axis=0).max()) if len(rest_world) else 0.0
    keep = {n: s for n, s in shapes.items()
            if n in had or np.abs(s - rest_world).max(initial=0.0) > 1e-7 * max(extent, 1e-30)}
    blocks = obj.data.shape_keys
    if blocks is not None:
        ref = blocks.reference_key.name
        for kb in [kb for kb in blocks.key_blocks if kb.name != ref and kb.name not in keep]:
            obj.shape_key_remove(kb)
    if keep and obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    for name, world in keep.items():
        blocks = obj.data.shape_keys.key_blocks
        kb = blocks.get(name) or obj.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", _transform(inv, world).astype(np.float32).ravel())
    obj.data.update()


def _write_back(bpy: Any, rig: Rig, layout: BlenderLayout, where: Path) -> None:
    _open_scene(bpy, Path(layout.source), layout.kind)
    by_name = {o.name: o for o in _mesh_objects(bpy)}
    slices = _part_slices(rig)
    if tuple(rig.parts) != layout.objects:
        raise RigError(f"{where}: the rig's parts {list(rig.parts)} are not the objects of {layout.source}")
    for name, n, had, idx in zip(layout.objects, layout.n_vertices, layout.keys, slices):
        obj = by_name.get(name)
        if obj is None or len(obj.data.vertices) != n or len(idx) != n:
            raise RigError(f"{where}: object {name!r} of {layout.source} changed since it was read "
                           "(missing, or another vertex count)")
        _check_rest(_transform(_world(obj.matrix_world), _object_keys(obj)[0]), rig, idx, name, where)
        _write_keys(obj, rig.rest[idx], {k: s[idx] for k, s in zip(rig.names, rig.shapes)}, had, where)


def _check_rest(file_rest: np.ndarray, rig: Rig, idx: np.ndarray, name: str, where: Path) -> None:
    """Writing back changes only shape keys: refuse a rig whose rest is not the file's (float32: 1e-7)."""
    moved = float(np.abs(file_rest - rig.rest[idx]).max(initial=0.0))
    if moved > 1e-5 * float(np.linalg.norm(np.ptp(rig.rest, axis=0))):
        raise RigError(f"{where}: the rig's rest differs from object {name!r}'s by up to {moved:.3g}; writing "
                       "back changes only the shape keys: save this rig to another format (.npz, an OBJ folder)")


def _new_scene(bpy: Any, rig: Rig) -> None:
    """A fresh scene with one mesh object per part of ``rig``, vertices at their world positions."""
    with _quiet():
        bpy.ops.wm.read_factory_settings(use_empty=True)
    for name in rig.parts:
        part, idx = rig.select_parts([name])
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(part.rest.tolist(), [], [row[row >= 0].tolist() for row in part.polygons])
        obj = bpy.data.objects.new(name, mesh)
        bpy.context.scene.collection.objects.link(obj)
        _write_keys(obj, part.rest, dict(zip(part.names, part.shapes)), (), Path(name))


def blender_rig_bytes(rig: Rig, path: Path) -> bytes:
    """The bytes of ``rig`` as an ``.fbx`` or ``.blend`` file (see the module docstring).

    Raises:
        RigError: bpy not installed, the source file of the rig's layout changed or unreadable,
            or a Blender export error; the message names ``path``.
    """
    kind = "blend" if path.suffix.lower() == ".blend" else "fbx"
    bpy = _bpy(path)
    layout = rig.layout
    if isinstance(layout, BlenderLayout):
        _write_back(bpy, rig, layout, path)
    else:
        _new_scene(bpy, rig)
    with tempfile.TemporaryDirectory(prefix="ctjax-blender-") as tmp:
        out = Path(tmp) / f"out.{kind}"
        try:
            with _quiet():
                if kind == "blend":
                    bpy.ops.wm.save_as_mainfile(filepath=str(out), copy=True, compress=True)
                else:
                    bpy.ops.export_scene.fbx(filepath=str(out), **_FBX_EXPORT)
        except RuntimeError as e:
            raise RigError(f"{path}: Blender could not write it ({str(e).strip().splitlines()[0]})") from None
        return out.read_bytes()
