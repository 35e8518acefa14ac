"""glTF 2.0 (``.glb`` / ``.gltf``) scenes as exporters write them, read into a Rig and written back.

Reading (:func:`load_gltf`)
    Every mesh with morph targets is a part (or, in a file without morph targets, every mesh: a
    character's neutral). A part is named after its node (the Blender object), else its mesh, and
    its vertices are its triangle primitives' vertices (modes 4, 5, 6; points and lines are kept
    in the file but not read) in world space: the node's transform through the whole hierarchy
    (``matrix`` or TRS; a skinned mesh where its joints place it in their bind pose).
    A node graph with a cycle or a node with two parents is an error, and so
    is a mesh instanced by two nodes (its shapes would have to agree twice). Shapes are ``POSITION
    + target POSITION`` (dense or sparse accessors; float, or normalised / integer per
    ``KHR_mesh_quantization``), named by ``mesh.extras.targetNames`` (else ``target_0``...) and
    matched by name across parts; a part without a shape has zero offsets there. Coincident
    vertices split by UV seams, hard edges or flat shading are welded (:mod:`ctjax._rigs.weld`, per
    part), vertices no triangle uses are left out, and degenerate triangles are dropped. A mirroring
    node transform (negative determinant) reverses the part's winding, so that the rig's faces
    face outward in world space.
Writing back (:func:`gltf_files` of a rig read from glTF)
    The input file itself, with only its morph targets replaced: each target's ``POSITION`` (the
    rig's offsets taken back to the mesh's own frame and expanded to the file's own split vertices)
    and, where the input has them, its ``NORMAL`` offsets (recomputed from the new shape). Nodes,
    names, transforms, materials, UVs, skins and animations are the input's. A part is written
    with the targets it had (those the rig still has) plus the rig's shapes that move it (all of
    them, as zeros, if that leaves none, so that it reads back as a part). Where that is the
    input's list, dense float targets are overwritten in place (the file's bytes change only there
    and in their ``min``/``max``; sparse or shared ones get new accessors, the old left unused);
    otherwise the part's targets are rebuilt (appended to the binary buffer) and ``targetNames``
    and the weights follow by name. The rig's shape order goes into the root's
    ``extras.ctjaxShapeNames`` where reading would order them otherwise. A rig whose rest was
    replaced after reading is refused. Several input buffers are packed into one: a ``.gltf`` read
    with its buffer in files is written with ``<stem>.bin`` beside it, else (and a ``.glb`` read and
    written as ``.gltf``) with a ``data:`` URI. Images inside the buffer stay there; image files at
    relative URIs are copied beside the output (those outside the input's folder are referenced).
Writing a rig from another format
    One node and mesh per part (one mesh for all parts if a polygon crosses parts, the parts then
    in ``mesh.extras.ctjaxParts``), float32 positions, uint32 indices, one morph target per shape,
    default weights 0, ``targetNames``; polygons and landmarks in ``mesh.extras.ctjaxPolygons`` /
    ``ctjaxLandmarks`` (mesh vertex ids) and ``ctjaxWeld: false`` so that the file reads back as
    the same rig (no welding). **Precision**: float32 storage, a round trip is exact to about 1e-6
    relative to the coordinates' size.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import os
import struct
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import numpy as np
from jaxtyping import Float, Int

from .common import fail
from .reading import Source
from .rig import STILL_TOLERANCE, Rig, triangulate

__all__ = ["GltfLayout", "gltf_files", "load_gltf"]

_FLOAT, _UINT32 = 5126, 5125
_COMPONENT = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_QUANTIZED = "KHR_mesh_quantization"
_COMPRESSED = ("KHR_draco_mesh_compression", "EXT_meshopt_compression")
_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER = 34962
#: The deepest node hierarchy read (rigs nest tens of levels; a deeper graph is refused, not walked).
MAX_NODE_DEPTH = 1000


# --------------------------------------------------------------------------------------------
# The container and validated access


def _container(data: bytes, path: Path) -> tuple[dict, bytes | None]:
    """The JSON document and the GLB binary chunk (``None`` for ``.gltf``) of a glTF file."""
    blob = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise fail(path, "not a valid glTF 2.0 file (GLB header truncated)")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2 or length > len(data):
            raise fail(path, f"not a valid glTF 2.0 file (GLB version {version}, {length} bytes declared, "
                             f"{len(data)} present: truncated?)")
        chunks, at = [], 12
        while at + 8 <= length:
            size, kind = struct.unpack_from("<II", data, at)
            if at + 8 + size > length:
                raise fail(path, f"not a valid glTF 2.0 file (chunk at byte {at} overruns the file: truncated?)")
            chunks.append((kind, data[at + 8:at + 8 + size]))
            at += 8 + size + (-size % 4 if at + 8 + size + (-size % 4) <= length else 0)
        if not chunks or chunks[0][0] != _JSON_CHUNK:
            raise fail(path, "not a valid glTF 2.0 file (the GLB has no JSON chunk)")
        text = chunks[0][1]
        blob = next((c for k, c in chunks[1:] if k == _BIN_CHUNK), None)
    else:
        text = data
    try:
        doc = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise fail(path, f"not a valid glTF 2.0 file (JSON: {e})") from None
    except RecursionError:
        raise fail(path, "not a valid glTF 2.0 file (JSON nested too deeply to read)") from None
    if not isinstance(doc, dict):
        raise fail(path, "not a valid glTF 2.0 file (the JSON is not an object)")
    return doc, blob


def _buffers(doc: dict, src: Source, blob: bytes | None) -> list[bytes]:
    """Each buffer's bytes, exactly its ``byteLength``: from the GLB binary chunk, a ``data:`` URI
    (both bounded by the file itself) or a regular file inside the folder (:class:`Source`)."""
    path = src.path
    raw = doc.get("buffers") or []
    if not isinstance(raw, list):
        raise fail(path, "buffers must be a list")
    out = []
    for i, buf in enumerate(raw):
        uri = buf.get("uri") if isinstance(buf, dict) else None
        length = buf.get("byteLength") if isinstance(buf, dict) else None
        if isinstance(length, bool) or not isinstance(length, int) or length < 0:
            raise fail(path, f"buffer {i}: byteLength is {length!r:.40}, not a non-negative integer (glTF requires it)")
        if uri is None:
            if i != 0 or blob is None:
                raise fail(path, f"buffer {i} has no uri and there is no GLB binary chunk for it")
            data, where = blob, "the GLB binary chunk"
        elif not isinstance(uri, str):
            raise fail(path, f"buffer {i}: uri must be a string")
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=False)
            except (IndexError, ValueError, binascii.Error):
                raise fail(path, f"buffer {i}: malformed data URI") from None
            where = "its data: URI"
        else:
            data = src.read(src.locate(uri, f"buffer {i} uri"), f"buffer {i}", length)
            where = ""
        if len(data) < length:
            raise fail(path, f"buffer {i}: byteLength {length} but {where} holds {len(data)} bytes (truncated?)")
        out.append(data if len(data) == length else data[:length])
    return out


def _check_images(doc: dict, src: Source) -> None:
    """Image files are not read, but they are copied or referenced when the rig is written: a file
    URI that leaves the folder (absolute, ``..``, a symlink) is refused like a buffer's. Web
    addresses, ``data:`` URIs and URIs ctjax cannot name a file by are left as they are."""
    if src.rules.allow_external:
        return
    for i, image in enumerate(doc.get("images") or [] if isinstance(doc.get("images"), list) else []):
        uri = image.get("uri") if isinstance(image, dict) else None
        if isinstance(uri, str) and uri and not uri.startswith("data:") and "://" not in uri \
                and "\0" not in unquote(uri):
            src.locate(uri, f"image {i} uri")


class _Doc:
    """Validated access to a parsed glTF document: every index, type and byte range is checked."""

    def __init__(self, doc: dict, buffers: list[bytes], path: Path, src: Source | None = None):
        self.doc, self.buffers, self.path = doc, buffers, path
        self.src = src if src is not None else Source(path)
        used = self.items(doc, "extensionsUsed") + self.items(doc, "extensionsRequired")
        self.quantized = _QUANTIZED in used
        for name in _COMPRESSED:
            if name in used:
                raise self.fail(f"uses {name}; ctjax cannot decode compressed meshes, export without compression")

    def fail(self, problem: str):
        return fail(self.path, problem)

    def items(self, obj: Any, key: str) -> list:
        value = obj.get(key) if isinstance(obj, dict) else None
        if value is None:
            return []
        if not isinstance(value, list):
            raise self.fail(f"{key} must be a list")
        return value

    def obj(self, value: Any, what: str) -> dict:
        if not isinstance(value, dict):
            raise self.fail(f"{what} must be a JSON object, got {value!r:.40}")
        return value

    def integer(self, value: Any, what: str, lo: int = 0, hi: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value >= hi):
            raise self.fail(f"{what} is {value!r:.40}, not an integer in [{lo}, {hi if hi is not None else '∞'})")
        return value

    def item(self, key: str, index: Any, what: str) -> dict:
        items = self.items(self.doc, key)
        return self.obj(items[self.integer(index, what, 0, len(items))], what)

    def view(self, index: Any, what: str) -> tuple[memoryview, int | None]:
        bv = self.item("bufferViews", index, f"{what}: bufferView")
        buf_index = self.integer(bv.get("buffer"), f"{what}: buffer", 0, len(self.buffers))
        buf = self.buffers[buf_index]
        start = self.integer(bv.get("byteOffset", 0), f"{what}: bufferView byteOffset")
        length = self.integer(bv.get("byteLength"), f"{what}: bufferView byteLength")
        if start + length > len(buf):
            raise self.fail(f"{what}: bufferView bytes [{start}, {start + length}) exceed buffer "
                            f"{buf_index} of {len(buf)} bytes (truncated?)")
        stride = bv.get("byteStride")
        stride = None if stride is None else self.integer(stride, f"{what}: byteStride", 1)
        return memoryview(buf)[start:start + length], stride

    def packed(self, data: memoryview, offset: int, dtype: np.dtype, count: int, width: int,
               stride: int | None, what: str) -> np.ndarray:
        elem = dtype.itemsize * width
        stride = elem if stride is None else stride
        if stride < elem:
            raise self.fail(f"{what}: byteStride {stride} is smaller than an element ({elem} bytes)")
        end = offset + stride * (count - 1) + elem if count else offset
        if end > len(data):
            raise self.fail(f"{what}: accessor out of range, needs {end} bytes but its bufferView has {len(data)}")
        if count == 0:
            return np.zeros((0, width), dtype)
        self.src.charge(count * elem, f"{what}: accessor of {count} elements")
        return np.ndarray((count, width), dtype, buffer=data, offset=offset, strides=(stride, dtype.itemsize)).copy()

    def accessor(self, index: Any, what: str, types: tuple[str, ...], ctypes: tuple[int, ...]) -> np.ndarray:
        """The accessor's elements, ``(count, width)`` in their own dtype, sparse substitutions applied."""
        acc = self.item("accessors", index, f"{what}: accessor")
        ctype, type_ = acc.get("componentType"), acc.get("type")
        if type_ not in types or ctype not in ctypes:
            raise self.fail(f"{what}: accessor {index} is {type_} of component type {ctype}; "
                            f"ctjax reads {'/'.join(types)} of {ctypes} here")
        dtype, width = np.dtype(_COMPONENT[ctype]), _WIDTH[type_]
        count = self.integer(acc.get("count"), f"{what}: accessor count", 1 if type_ != "SCALAR" else 0)
        if acc.get("bufferView") is None:
            self.src.charge(count * width * dtype.itemsize, f"{what}: accessor {index} of {count} elements")
            out = np.zeros((count, width), dtype)
        else:
            data, stride = self.view(acc.get("bufferView"), what)
            out = self.packed(data, self.integer(acc.get("byteOffset", 0), f"{what}: byteOffset"),
                              dtype, count, width, stride, what)
        if acc.get("sparse") is not None:
            self.sparse(self.obj(acc["sparse"], f"{what}: sparse"), out, what)
        if dtype.kind == "f" and not np.isfinite(out).all():
            raise self.fail(f"{what}: non-finite value (NaN or infinity) in accessor {index}")
        return out

    def sparse(self, sparse: dict, out: np.ndarray, what: str) -> None:
        n = self.integer(sparse.get("count"), f"{what}: sparse count", 1, len(out) + 1)
        idx, val = sparse.get("indices"), sparse.get("values")
        if not isinstance(idx, dict) or not isinstance(val, dict) or idx.get("componentType") not in (5121, 5123, 5125):
            raise self.fail(f"{what}: sparse accessor needs indices (unsigned ints) and values")
        data, _ = self.view(idx.get("bufferView"), f"{what} sparse indices")
        at = self.packed(data, self.integer(idx.get("byteOffset", 0), f"{what}: sparse byteOffset"),
                         np.dtype(_COMPONENT[idx["componentType"]]), n, 1, None, what)[:, 0].astype(np.int64)
        data, _ = self.view(val.get("bufferView"), f"{what} sparse values")
        values = self.packed(data, self.integer(val.get("byteOffset", 0), f"{what}: sparse byteOffset"),
                             out.dtype, n, out.shape[1], None, what)
        if at.size and int(at.max()) >= len(out):
            raise self.fail(f"{what}: sparse index {int(at.max())} out of range [0, {len(out)})")
        out[at] = values

    def vectors(self, index: Any, what: str, target: bool) -> Float[np.ndarray, "F 3"]:
        """A VEC3 position accessor as float64: float, or per KHR_mesh_quantization decoded."""
        ints = (5120, 5122) if target else (5120, 5121, 5122, 5123)
        raw = self.accessor(index, what, ("VEC3",), (_FLOAT, *ints))
        acc = self.item("accessors", index, what)
        if raw.dtype.kind == "f":
            return raw.astype(np.float64)
        if not self.quantized:
            raise self.fail(f"{what}: integer positions (component type {acc['componentType']}) need the "
                            f"{_QUANTIZED} extension, which the file does not declare")
        if acc.get("normalized"):
            return np.maximum(raw / _NORM[acc["componentType"]], -1.0)
        return raw.astype(np.float64)


# --------------------------------------------------------------------------------------------
# The node hierarchy


def _local_matrix(g: _Doc, node: dict, i: int) -> Float[np.ndarray, "4 4"]:
    what = f"node {i} ({node.get('name', '')!r})"

    def numbers(key: str, n: int, default: list[float]) -> np.ndarray:
        value = node.get(key, default)
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != (n,) or not np.isfinite(arr).all():
            raise g.fail(f"{what}: {key} must be {n} finite numbers, got {value!r:.60}")
        return arr

    if "matrix" in node:
        return numbers("matrix", 16, []).reshape(4, 4).T  # glTF stores column-major
    t = numbers("translation", 3, [0.0, 0.0, 0.0])
    x, y, z, w = numbers("rotation", 4, [0.0, 0.0, 0.0, 1.0])
    s = numbers("scale", 3, [1.0, 1.0, 1.0])
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    if norm < 1e-12:
        raise g.fail(f"{what}: rotation is the zero quaternion")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def _world_matrices(g: _Doc) -> dict[int, np.ndarray]:
    """Each node's world matrix (parents' transforms applied); a cycle or a second parent is an error."""
    nodes = [g.obj(n, f"node {i}") for i, n in enumerate(g.items(g.doc, "nodes"))]
    parent: dict[int, int] = {}
    for i, node in enumerate(nodes):
        for c in g.items(node, "children"):
            c = g.integer(c, f"node {i} child", 0, len(nodes))
            if c in parent or c == i:
                raise g.fail(f"node graph: node {c} has two parents ({parent.get(c, i)} and {i}) or is its own "
                             "child; glTF nodes form a tree")
            parent[c] = i
    world: dict[int, np.ndarray] = {}
    stack = [(i, np.eye(4), 1) for i in range(len(nodes)) if i not in parent]
    while stack:  # iterative: a deep graph never reaches Python's recursion limit
        i, above, depth = stack.pop()
        if depth > MAX_NODE_DEPTH:
            raise g.fail(f"node graph is deeper than {MAX_NODE_DEPTH} levels (at node {i}); ctjax reads node "
                         f"hierarchies up to {MAX_NODE_DEPTH} levels deep")
        world[i] = above @ _local_matrix(g, nodes[i], i)
        stack.extend((g.integer(c, f"node {i} child"), world[i], depth + 1) for c in g.items(nodes[i], "children"))
    if len(world) < len(nodes):
        stuck = min(set(range(len(nodes))) - set(world))
        raise g.fail(f"node graph has a cycle through node {stuck} ({nodes[stuck].get('name', '')!r})")
    return world


def _mesh_world(g: _Doc, node: int | None, world: dict[int, np.ndarray]) -> Float[np.ndarray, "4 4"]:
    """Where a mesh's vertices go: its node's world matrix, or, for a skinned mesh (which its joints
    place, not its node: glTF 2.0, 3.7.3.3), its first joint's world matrix times that joint's
    inverse bind matrix (the same for every joint when the skeleton is in its bind pose)."""
    if node is None:
        return np.eye(4)
    skin = g.items(g.doc, "nodes")[node].get("skin")
    if skin is None:
        return world[node]
    skin = g.item("skins", skin, f"node {node} skin")
    joints = g.items(skin, "joints")
    if not joints:
        raise g.fail(f"node {node} skin has no joints")
    joint = g.integer(joints[0], f"node {node} skin joint", 0, len(world))
    inverse_bind = np.eye(4)
    if skin.get("inverseBindMatrices") is not None:
        ibm = g.accessor(skin["inverseBindMatrices"], f"node {node} skin inverseBindMatrices", ("MAT4",), (_FLOAT,))
        inverse_bind = ibm[0].astype(np.float64).reshape(4, 4).T  # column-major
    return world[joint] @ inverse_bind


def _mesh_nodes(g: _Doc) -> dict[int, int]:
    """The node of each mesh that a node uses; a mesh used by two nodes is an error naming it."""
    meshes = g.items(g.doc, "meshes")
    owner: dict[int, int] = {}
    for i, node in enumerate(g.items(g.doc, "nodes")):
        if g.obj(node, f"node {i}").get("mesh") is None:
            continue
        m = g.integer(node["mesh"], f"node {i} mesh", 0, len(meshes))
        if m in owner:
            name = meshes[m].get("name", "") if isinstance(meshes[m], dict) else ""
            raise g.fail(f"mesh {m} ({name!r}) is instanced by two nodes ({owner[m]} and {i}); ctjax needs one "
                         "object per mesh (make the instances single-user before exporting)")
        owner[m] = i
    return owner


# --------------------------------------------------------------------------------------------
# Reading meshes


@dataclasses.dataclass(frozen=True, eq=False)
class _Prim:
    """A triangle primitive of a part: its index in the mesh, first vertex in the part, vertex count,
    and ``(T, 3)`` triangles in its own vertex ids (strips and fans expanded)."""

    index: int
    start: int
    count: int
    triangles: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class _Part:
    """One mesh of the file as a part of the rig: where its vertices went, and its node's frame."""

    mesh: int
    linear: np.ndarray  # (3, 3) the world transform's linear part (deltas transform by it)
    offset: np.ndarray  # (3,) its translation
    to_rig: np.ndarray  # (F,) each file vertex's rig vertex, -1 if not in the rig
    prims: tuple[_Prim, ...]
    target_names: tuple[str, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class GltfLayout:
    """What :func:`gltf_files` needs to write a rig back into the glTF file it was read from."""

    source: str
    document: str  # the input's JSON text
    buffers: tuple[bytes, ...]
    parts: tuple[_Part, ...]
    part_names: tuple[str, ...]
    n_vertices: int  # rig vertices

    @property
    def n_file_vertices(self) -> int:
        """The number of vertices the file's parts hold (before welding)."""
        return sum(len(p.to_rig) for p in self.parts)


def _triangles(g: _Doc, prim: dict, n: int, what: str) -> np.ndarray | None:
    """``(T, 3)`` triangles of a primitive in modes 4 (list), 5 (strip), 6 (fan); None for others."""
    mode = prim.get("mode", 4)
    if mode not in (0, 1, 2, 3, 4, 5, 6):
        raise g.fail(f"{what}: unknown mode {mode!r}")
    if mode < 4:
        return None
    if prim.get("indices") is None:
        idx = np.arange(n, dtype=np.int64)
    else:
        idx = g.accessor(prim["indices"], f"{what} indices", ("SCALAR",), (5121, 5123, _UINT32))[:, 0].astype(np.int64)
    if idx.size and int(idx.max()) >= n:
        raise g.fail(f"{what}: index {int(idx.max())} out of range for its {n} vertices")
    if mode == 4:
        if idx.size % 3:
            raise g.fail(f"{what}: {idx.size} indices are not whole triangles")
        return idx.reshape(-1, 3)
    k = np.arange(max(len(idx) - 2, 0))
    if mode == 5:  # strip: every other triangle reversed to keep the winding
        odd = (k % 2).astype(bool)
        return np.stack([idx[k], np.where(odd, idx[k + 2], idx[k + 1]), np.where(odd, idx[k + 1], idx[k + 2])], -1)
    return np.stack([np.full_like(k, idx[0]) if len(idx) else k, idx[k + 1], idx[k + 2]], -1)


def _target_names(g: _Doc, mesh: dict, n_targets: int, what: str) -> tuple[str, ...]:
    extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
    names = extras.get("targetNames", [f"target_{j}" for j in range(n_targets)])
    if (not isinstance(names, list) or len(names) != n_targets or not all(isinstance(n, str) for n in names)
            or len(set(names)) != len(names)):
        raise g.fail(f"{what}: mesh.extras.targetNames must list {n_targets} distinct names, got {names!r:.80}")
    return tuple(names)


def _read_mesh(g: _Doc, m: int) -> tuple[np.ndarray, np.ndarray, list[_Prim], tuple[str, ...]]:
    """A mesh's local positions ``(F, 3)``, target offsets ``(N, F, 3)``, triangle primitives, names."""
    mesh = g.item("meshes", m, f"mesh {m}")
    what = f"mesh {m} ({mesh.get('name', '')!r})"
    prims = [g.obj(p, f"{what} primitive") for p in g.items(mesh, "primitives")]
    if not prims:
        raise g.fail(f"{what} has no primitives")
    n_targets = len(g.items(prims[0], "targets"))
    names = _target_names(g, mesh, n_targets, what)
    rest, deltas, out, start = [], [], [], 0
    for k, prim in enumerate(prims):
        pw = f"{what} primitive {k}"
        targets = g.items(prim, "targets")
        if len(targets) != n_targets:
            raise g.fail(f"{pw}: has {len(targets)} morph targets but primitive 0 has {n_targets} "
                         "(mismatched target counts)")
        pos = g.vectors(g.obj(prim.get("attributes"), f"{pw} attributes").get("POSITION"), f"{pw} POSITION", False)
        tri = _triangles(g, prim, len(pos), pw)
        if tri is None:
            continue
        g.src.charge(n_targets * pos.size * 8, f"{pw}: {n_targets} morph targets of {len(pos)} positions")
        d = np.zeros((n_targets, *pos.shape))
        for j, t in enumerate(targets):
            if g.obj(t, f"{pw} target {j}").get("POSITION") is not None:
                dj = g.vectors(t["POSITION"], f"{pw} target {j} POSITION", True)
                if len(dj) != len(pos):
                    raise g.fail(f"{pw}: target {j} has {len(dj)} positions, the primitive has {len(pos)}")
                d[j] = dj
        rest.append(pos)
        deltas.append(d)
        out.append(_Prim(k, start, len(pos), _readonly(tri)))
        start += len(pos)
    if not out:
        raise g.fail(f"{what} has no triangle primitives")
    return np.concatenate(rest), np.concatenate(deltas, axis=1), out, names


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def _part_name(g: _Doc, m: int, node: int | None, taken: set[str]) -> str:
    mesh = g.item("meshes", m, f"mesh {m}")
    named = g.items(g.doc, "nodes")[node].get("name") if node is not None else None
    name = next((n for n in (named, mesh.get("name")) if isinstance(n, str) and n.strip() and n.isprintable()),
                f"mesh_{m}")
    return name if name not in taken else f"{name}#{m}"


def _stored_polygons(extras: dict, triangles: np.ndarray) -> np.ndarray:
    """``extras.ctjaxPolygons`` if its fan split is exactly ``triangles``, else ``triangles`` as polygons."""
    try:
        polygons = np.array(extras.get("ctjaxPolygons"), dtype=np.int64)
    except (ValueError, TypeError, OverflowError):
        return triangles
    if polygons.ndim != 2 or polygons.shape[1] < 3 or polygons.shape[0] == 0:
        return triangles
    if polygons.max() >= triangles.max() + 1 or ((polygons < 0) & (polygons != -1)).any():
        return triangles
    try:
        split = triangulate(polygons)
    except ValueError:
        return triangles
    return polygons if np.array_equal(split, triangles) else triangles


def _map_polygons(polygons: np.ndarray, to_rig: np.ndarray, mirrored: bool) -> np.ndarray:
    """Polygons in rig ids (-1 padding kept); those that welding collapsed are dropped."""
    mapped = np.where(polygons >= 0, to_rig[np.maximum(polygons, 0)], -1)
    s = np.sort(mapped, axis=1)
    keep = ~((s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)).any(axis=1)
    mapped = mapped[keep]
    if mirrored:  # reverse the winding, keeping the first vertex (and so the fan split's diagonals)
        n = (mapped >= 0).sum(axis=1)
        cols = np.arange(mapped.shape[1])[None]
        src = np.where((cols > 0) & (cols < n[:, None]), n[:, None] - cols, cols)
        mapped = np.take_along_axis(mapped, src, axis=1)
    return mapped


@dataclasses.dataclass
class _ReadPart:
    name: str
    rest: np.ndarray  # (W, 3) world, welded
    deltas: dict[str, np.ndarray]  # name -> (W, 3) world
    polygons: np.ndarray  # rig-local ids (0-based in this part)
    landmarks: dict[str, int]
    layout: _Part
    labels: tuple[tuple[str, ...], np.ndarray] | None  # ctjaxParts of a ctjax single-mesh file


def _apply(linear: Float[np.ndarray, "3 3"], x: Float[np.ndarray, "... 3"]) -> Float[np.ndarray, "... 3"]:
    """``x @ linear.T`` (einsum: BLAS is slow on (millions, 3) @ (3, 3)); ``x`` itself for the identity."""
    return x if np.array_equal(linear, np.eye(3)) else np.einsum("...j,ij->...i", x, linear)


def _read_part(g: _Doc, m: int, node: int | None, world: np.ndarray, name: str) -> _ReadPart:
    rest, deltas, prims, names = _read_mesh(g, m)
    mesh = g.item("meshes", m, f"mesh {m}")
    extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
    linear = world[:3, :3]
    det = float(np.linalg.det(linear))
    if not abs(det) > 1e-12 * np.linalg.norm(linear) ** 3:  # relative: a zero scale on some axis
        raise g.fail(f"mesh {m} ({name!r}): its node's transform is singular (determinant {det:g})")
    w_rest = _apply(linear, rest) + world[:3, 3]
    w_deltas = _apply(linear, deltas)
    tris = np.concatenate([p.triangles + p.start for p in prims])
    from .weld import WELD_TOLERANCE, overshared_vertices, unweld, weld_map  # SciPy: once a mesh was read

    exact = extras.get("ctjaxWeld") is False
    used = np.ones(len(rest), bool) if exact else np.bincount(tris.ravel(), minlength=len(rest)) > 0
    to_rig, n_weld = weld_map(w_rest, w_deltas, used, 0.0 if exact else WELD_TOLERANCE)
    stored = _stored_polygons(extras, tris)
    polygons = _map_polygons(stored, to_rig, det < 0)
    for _ in range(4):  # welding must not join surfaces that only touch
        touching = overshared_vertices(polygons) if len(polygons) else np.zeros(0, np.int64)
        if exact or not touching.size:
            break
        to_rig, n_weld = unweld(to_rig, touching)
        polygons = _map_polygons(stored, to_rig, det < 0)
    first = np.flatnonzero(to_rig >= 0)
    first = first[np.unique(to_rig[first], return_index=True)[1]]  # one file vertex per rig vertex
    marks = extras.get("ctjaxLandmarks")
    landmarks = {}
    if isinstance(marks, dict):
        landmarks = {str(k): int(to_rig[v]) for k, v in marks.items()
                     if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < len(rest) and to_rig[v] >= 0}
    layout = _Part(m, _readonly(linear), _readonly(world[:3, 3]), _readonly(to_rig), tuple(prims), names)
    return _ReadPart(name, w_rest[first], {n: w_deltas[j][first] for j, n in enumerate(names)}, polygons,
                     landmarks, layout, _stored_parts(extras, n_weld) if exact else None)


def _stored_parts(extras: dict, n: int) -> tuple[tuple[str, ...], np.ndarray] | None:
    parts = extras.get("ctjaxParts")
    if not isinstance(parts, dict):
        return None
    names, labels = parts.get("names"), parts.get("vertexPart")
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names) or not isinstance(labels, list):
        return None
    labels = np.array(labels) if all(isinstance(v, int) and not isinstance(v, bool) for v in labels) else None
    if labels is None or labels.shape != (n,):
        return None
    return tuple(names), labels


def _rig_meshes(g: _Doc) -> list[int]:
    """The meshes that become parts: those with morph targets, else every mesh with triangles."""
    meshes = g.items(g.doc, "meshes")
    morphed = [m for m, mesh in enumerate(meshes)
               if any(g.items(p, "targets") for p in g.items(g.obj(mesh, f"mesh {m}"), "primitives"))]
    if morphed:
        return morphed
    plain = [m for m, mesh in enumerate(meshes)
             if any(isinstance(p, dict) and p.get("mode", 4) in (4, 5, 6) for p in g.items(mesh, "primitives"))]
    if not plain:
        raise g.fail(f"has no triangle meshes (and no morph targets, in {len(meshes)} meshes)")
    return plain


def load_gltf(path: Path, source: Source | None = None) -> Rig:
    """Read a ``.glb`` / ``.gltf`` scene as a :class:`Rig` with one part per mesh (see the module doc).

    ``source``: the reading rules (:mod:`ctjax._rigs.reading`; default: those in force): buffers
    and images inside the file's folder, buffers read to their ``byteLength`` from regular files,
    and a cap on the bytes the file declares."""
    path = Path(path)
    src = source if source is not None else Source(path)
    doc, blob = _container(src.read_self(), path)
    buffers = _buffers(doc, src, blob)
    _check_images(doc, src)
    g = _Doc(doc, buffers, path, src)
    world = _world_matrices(g)
    owner = _mesh_nodes(g)
    read: list[_ReadPart] = []
    for m in _rig_meshes(g):
        node = owner.get(m)
        name = _part_name(g, m, node, {r.name for r in read})
        read.append(_read_part(g, m, node, _mesh_world(g, node, world), name))
    return _assemble(read, doc, buffers, path, src)


def _assemble(read: list[_ReadPart], doc: dict, buffers: list[bytes], path: Path, src: Source) -> Rig:
    names = list(dict.fromkeys(n for r in read for n in r.deltas))
    src.charge(len(names) * sum(r.rest.size for r in read) * 8, f"{len(names)} shapes of {len(read)} parts")
    stored = doc.get("extras", {}).get("ctjaxShapeNames") if isinstance(doc.get("extras"), dict) else None
    if isinstance(stored, list) and sorted(map(str, stored)) == sorted(names) and len(set(stored)) == len(stored):
        names = [str(n) for n in stored]  # the order of the rig that ctjax wrote
    starts = np.cumsum([0] + [len(r.rest) for r in read])
    rest = np.concatenate([r.rest for r in read])
    shapes = np.broadcast_to(rest, (len(names), *rest.shape)).copy()
    width = max(r.polygons.shape[1] for r in read)
    polygons, landmarks, parts = [], {}, []
    for r, s in zip(read, starts):
        for j, n in enumerate(names):
            if n in r.deltas:
                shapes[j, s:s + len(r.rest)] += r.deltas[n]
        pad = np.full((len(r.polygons), width), -1, np.int64)
        pad[:, :r.polygons.shape[1]] = np.where(r.polygons >= 0, r.polygons + s, -1)
        polygons.append(pad)
        landmarks.update({k: v + int(s) for k, v in r.landmarks.items() if k not in landmarks})
        parts.append(dataclasses.replace(r.layout, to_rig=_readonly(np.where(r.layout.to_rig >= 0,
                                                                             r.layout.to_rig + s, -1))))
    part_names = tuple(r.name for r in read)
    vertex_part = np.repeat(np.arange(len(read)), np.diff(starts))
    if len(read) == 1 and read[0].labels is not None:
        part_names, vertex_part = read[0].labels
    layout = GltfLayout(str(path), json.dumps(doc), tuple(buffers), tuple(parts), part_names, len(rest))
    return Rig(rest, np.concatenate(polygons), names, shapes, landmarks, source=str(path),
               parts=part_names, vertex_part=vertex_part, layout=layout)


# --------------------------------------------------------------------------------------------
# Writing


def _accessor_refs(doc: dict) -> dict[int, int]:
    """How many places in the document use each accessor (in-place writes need a single user)."""
    refs: dict[int, int] = {}

    def count(value: Any) -> None:
        if isinstance(value, int) and not isinstance(value, bool):
            refs[value] = refs.get(value, 0) + 1

    for mesh in doc.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            count(prim.get("indices"))
            for attrs in [prim.get("attributes") or {}, *(prim.get("targets") or [])]:
                for v in attrs.values():
                    count(v)
    for skin in doc.get("skins") or []:
        count(skin.get("inverseBindMatrices"))
    for anim in doc.get("animations") or []:
        for s in anim.get("samplers") or []:
            count(s.get("input"))
            count(s.get("output"))
    return refs


class _Writer:
    """Accessors written into one growing binary buffer: in place where the input allows, else appended."""

    def __init__(self, doc: dict, blob: bytearray):
        self.doc, self.blob, self.refs = doc, blob, _accessor_refs(doc)
        self.doc.setdefault("accessors", [])
        self.doc.setdefault("bufferViews", [])

    def view(self, data: np.ndarray, target: int | None) -> int:
        """A new buffer view holding ``data``'s bytes (4-byte aligned), its index."""
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        bv = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": data.nbytes}
        self.doc["bufferViews"].append(bv if target is None else {**bv, "target": target})
        self.blob.extend(data.tobytes())
        return len(self.doc["bufferViews"]) - 1

    def new(self, values: np.ndarray, bounds: bool, sparse: bool = False) -> int:
        """A new float VEC3 accessor; with ``sparse``, as a sparse accessor (only the non-zero rows,
        at least one) when that is smaller, the rule of Blender's glTF exporter for shape keys."""
        data = np.ascontiguousarray(values, dtype="<f4")
        acc: dict[str, Any] = {"componentType": _FLOAT, "count": len(data), "type": "VEC3"}
        rows = np.flatnonzero(data.any(axis=1)) if sparse else None
        if rows is not None and not rows.size and len(data):
            rows = np.zeros(1, np.int64)  # all zero: one stored zero (an empty sparse is poorly supported)
        top = int(rows[-1]) if rows is not None and rows.size else 0
        itype = 5121 if top <= 255 else 5123 if top <= 65535 else _UINT32
        isize = {5121: 1, 5123: 2, _UINT32: 4}[itype]
        if rows is not None and rows.size and rows.size * (isize + 12) + 234 < data.nbytes:
            idx = self.view(rows.astype(np.dtype(_COMPONENT[itype])), None)
            acc["sparse"] = {"count": int(rows.size), "indices": {"bufferView": idx, "componentType": itype},
                             "values": {"bufferView": self.view(data[rows], None)}}
        else:
            acc["bufferView"] = self.view(data, _ARRAY_BUFFER)
        if bounds:
            acc["min"], acc["max"] = data.min(axis=0).tolist(), data.max(axis=0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def put(self, index: Any, values: np.ndarray, bounds: bool, sparse: bool = False) -> int:
        """Write ``values`` into accessor ``index`` if it is a dense float VEC3 used once, else a new one
        (sparse where it saves space if ``sparse``)."""
        accs = self.doc["accessors"]
        acc = accs[index] if isinstance(index, int) and 0 <= index < len(accs) else None
        if (acc is None or self.refs.get(index) != 1 or acc.get("componentType") != _FLOAT or acc.get("type") != "VEC3"
                or acc.get("bufferView") is None or acc.get("sparse") is not None or acc.get("count") != len(values)):
            return self.new(values, bounds, sparse)
        bv = self.doc["bufferViews"][acc["bufferView"]]
        start = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = bv.get("byteStride", 12)
        view = np.ndarray((len(values), 3), "<f4", buffer=self.blob, offset=start, strides=(stride, 4))
        view[...] = values
        data = np.array(view)
        del view  # release the buffer before it grows
        if bounds or "min" in acc:
            acc["min"], acc["max"] = data.min(axis=0).tolist(), data.max(axis=0).tolist()
        return index


def _merged_buffers(doc: dict, buffers: tuple[bytes, ...]) -> bytearray:
    """All buffers as one (4-byte aligned), the buffer views renumbered into it."""
    blob, base = bytearray(), []
    for b in buffers:
        blob.extend(b"\0" * (-len(blob) % 4))
        base.append(len(blob))
        blob.extend(b)
    for bv in doc.get("bufferViews") or []:
        bv["byteOffset"] = bv.get("byteOffset", 0) + base[bv["buffer"]]
        bv["buffer"] = 0
    first = dict((doc.get("buffers") or [{}])[0])
    first.pop("uri", None)
    doc["buffers"] = [first] if buffers else []
    return blob


def _vertex_normals(x: Float[np.ndarray, "N F 3"], tris: Int[np.ndarray, "T 3"]) -> Float[np.ndarray, "N F 3"]:
    """Area-weighted unit vertex normals of each of N meshes (0 for a vertex no triangle uses)."""
    from scipy.sparse import csr_matrix

    fn = np.cross(x[:, tris[:, 1]] - x[:, tris[:, 0]], x[:, tris[:, 2]] - x[:, tris[:, 0]])  # (N, T, 3)
    incidence = csr_matrix((np.ones(tris.size), (tris.ravel(), np.repeat(np.arange(len(tris)), 3))),
                           shape=(x.shape[1], len(tris)))
    vn = np.stack([incidence @ f for f in fn])
    length = np.linalg.norm(vn, axis=-1, keepdims=True)
    return np.divide(vn, length, out=np.zeros_like(vn), where=length > 0)


def _normal_offsets(rest: np.ndarray, deltas: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """``(N, F, 3)`` morph-target normal offsets: the new shapes' vertex normals minus the rest's."""
    n = _vertex_normals(np.concatenate([rest[None], rest[None] + deltas]), tris)
    return n[1:] - n[:1]


def _local_offsets(g: _Doc, rig: Rig, part: _Part) -> tuple[np.ndarray, np.ndarray]:
    """The part's rest ``(F, 3)`` and the rig's offsets ``(N, F, 3)`` in the mesh's frame, per file vertex.

    File vertices the rig left out (used by no triangle) keep their input offsets for names the
    input had, else 0.
    """
    rest, old, _, _ = _read_mesh(g, part.mesh)
    mapped = part.to_rig >= 0
    ids = part.to_rig[mapped]
    moved = np.abs(_apply(part.linear, rest[mapped]) + part.offset - rig.rest[ids]).max(initial=0.0)
    size = float(np.linalg.norm(np.ptp(rig.rest, axis=0)))
    if moved > 1e-5 * size:  # float32 storage: 1e-7; a rig whose rest was replaced after reading
        raise fail(g.path, f"the rig's rest differs from the file's by up to {moved:.3g}: writing back changes "
                           "only the shape keys; save this rig to another format (.npz, an OBJ folder)")
    local = np.zeros((len(rig), len(rest), 3))
    local[:, mapped] = _apply(np.linalg.inv(part.linear), _still_zeroed(rig.shapes[:, ids] - rig.rest[ids], size))
    for j, name in enumerate(rig.names):
        if name in part.target_names:
            local[j, ~mapped] = old[part.target_names.index(name)][~mapped]
    return rest, local


def _still_zeroed(offsets: Float[np.ndarray, "N F 3"], size: float) -> Float[np.ndarray, "N F 3"]:
    """``offsets`` with every vertex offset below :data:`STILL_TOLERANCE` times ``size`` (the rig's
    bounding-box diagonal) set to exactly 0: where a part does not move, a solve leaves offsets of
    float rounding size (about 1e-15 of the mesh), which would otherwise be written as data."""
    still = np.abs(offsets).max(axis=-1, keepdims=True) <= STILL_TOLERANCE * size
    return np.where(still, 0.0, offsets)


def _retarget_weights(obj: dict, old: tuple[str, ...], new: tuple[str, ...]) -> None:
    if "weights" in obj or not old:
        weights = obj.get("weights") if isinstance(obj.get("weights"), list) else []
        before = {n: float(v) for n, v in zip(old, weights) if isinstance(v, (int, float)) and not isinstance(v, bool)}
        obj["weights"] = [before.get(n, 0.0) for n in new]


def _part_names(rig: Rig, part: _Part, local: np.ndarray) -> tuple[str, ...]:
    """The targets a part is written with: the input's (those the rig still has), then the rig's
    other shapes that move this part (a non-zero offset after :func:`_still_zeroed`); all of the
    rig's if that leaves none."""
    kept = [n for n in part.target_names if n in rig.names]
    moving = local.reshape(len(rig), -1).any(axis=1)
    added = [n for j, n in enumerate(rig.names) if n not in part.target_names and moving[j]]
    if not kept and not added:  # a part must keep some target, or a reader would not see it as a part
        return rig.names
    return tuple(kept + added)


def _write_part(g: _Doc, w: _Writer, rig: Rig, part: _Part) -> None:
    mesh = w.doc["meshes"][part.mesh]
    rest, local = _local_offsets(g, rig, part)
    names = _part_names(rig, part, local)
    local = local[[rig.names.index(n) for n in names]]
    same = names == part.target_names
    prims = mesh["primitives"]
    targets = [t for p in prims for t in (p.get("targets") or []) if isinstance(t, dict)]
    had_normals = any("NORMAL" in t for t in targets)
    accessors = w.doc["accessors"]
    sparse = any(isinstance(t.get(k), int) and 0 <= t[k] < len(accessors) and "sparse" in accessors[t[k]]
                 for t in targets for k in ("POSITION", "NORMAL"))  # the exporter's convention: keep it
    for p in part.prims:
        prim, sl = prims[p.index], slice(p.start, p.start + p.count)
        normals = had_normals or (not part.target_names and "NORMAL" in (prim.get("attributes") or {}))
        nd = _normal_offsets(rest[sl], local[:, sl], p.triangles) if normals and names else None
        if same:
            for j, t in enumerate(prim.get("targets") or []):
                t["POSITION"] = w.put(t.get("POSITION"), local[j, sl], True, sparse)
                if "NORMAL" in t and nd is not None:
                    t["NORMAL"] = w.put(t["NORMAL"], nd[j], False, sparse)
        else:
            prim["targets"] = [{"POSITION": w.new(local[j, sl], True, sparse),
                                **({"NORMAL": w.new(nd[j], False, sparse)} if nd is not None else {})}
                               for j in range(len(names))]
    if not same:
        _retarget_mesh(w, part, mesh, names)


def _retarget_mesh(w: _Writer, part: _Part, mesh: dict, names: tuple[str, ...]) -> None:
    """After a part's targets were rebuilt: the other primitives, the weights and targetNames follow."""
    read = {p.index for p in part.prims}
    for k, prim in enumerate(mesh["primitives"]):  # points and lines: every primitive needs as many targets
        if k not in read:
            count = w.doc["accessors"][prim["attributes"]["POSITION"]]["count"]
            zero = w.new(np.zeros((count, 3)), True) if names else None
            prim["targets"] = [{"POSITION": zero} for _ in names]
        if not prim.get("targets"):
            prim.pop("targets", None)
    _retarget_weights(mesh, part.target_names, names)
    for node in w.doc.get("nodes") or []:
        if node.get("mesh") == part.mesh and "weights" in node:
            _retarget_weights(node, part.target_names, names)
    if not isinstance(mesh.get("extras"), dict):
        mesh["extras"] = {}
    mesh["extras"]["targetNames"] = list(names)
    if not names:
        mesh.pop("weights", None)


def _write_back(rig: Rig, layout: GltfLayout, path: Path) -> tuple[dict, bytearray]:
    doc = json.loads(layout.document)
    blob = _merged_buffers(doc, layout.buffers)
    g = _Doc(json.loads(json.dumps(doc)), [bytes(blob)], Path(layout.source))
    w = _Writer(doc, blob)
    for part in layout.parts:
        _write_part(g, w, rig, part)
    _keep_name_order(doc, layout, rig.names)
    return doc, blob


def _keep_name_order(doc: dict, layout: GltfLayout, names: tuple[str, ...]) -> None:
    """Where reading would order the shapes otherwise (first appearance, part by part), the rig's
    order goes into the root's ``extras.ctjaxShapeNames``."""
    meshes = doc["meshes"]
    seen = dict.fromkeys(n for p in layout.parts for n in (meshes[p.mesh].get("extras") or {}).get("targetNames", []))
    extras = doc.get("extras")
    if tuple(seen) == names:
        if isinstance(extras, dict):
            extras.pop("ctjaxShapeNames", None)
    else:
        doc["extras"] = {**(extras if isinstance(extras, dict) else {}), "ctjaxShapeNames": list(names)}


def _serialize(doc: dict, blob: bytearray, gltf: bool, bin_uri: str | None = None) -> bytes:
    """The ``.glb`` bytes, or the ``.gltf`` JSON with the buffer at ``bin_uri`` (else a ``data:`` URI)."""
    if doc.get("buffers"):
        doc["buffers"][0]["byteLength"] = len(blob)
        if gltf:
            embedded = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
            doc["buffers"][0]["uri"] = bin_uri or embedded
    text = json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if gltf:
        return text
    text += b" " * (-len(text) % 4)
    data = bytes(blob) + b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(text), _JSON_CHUNK) + text
    if data:
        chunks += struct.pack("<II", len(data), _BIN_CHUNK) + data
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks


def _file_uri(uri: Any) -> bool:
    """A relative file URI (not ``data:``, not ``scheme://``, not absolute, no NUL byte)."""
    return isinstance(uri, str) and bool(uri) and not uri.startswith("data:") and "://" not in uri \
        and "\0" not in unquote(uri) and not Path(unquote(uri)).is_absolute()


def _input_files(layout: GltfLayout) -> set[Path]:
    """The files a glTF input is made of: the file itself, its buffers' and images' files."""
    doc, src = json.loads(layout.document), Path(layout.source)
    uris = [b.get("uri") for b in doc.get("buffers") or [] if isinstance(b, dict)]
    uris += [im.get("uri") for im in doc.get("images") or [] if isinstance(im, dict)]
    return {src.resolve()} | {(src.parent / unquote(u)).resolve() for u in uris if _file_uri(u)}


def _images(doc: dict, source: Path, path: Path) -> dict[Path, bytes]:
    """The input's image files that ``path``'s folder needs: an image at a relative URI inside the
    input's folder is copied to the same URI beside ``path``; one outside it (``../``) or missing
    stays where it is, its URI rewritten to reach it from ``path``'s folder."""
    src, dst = source.resolve().parent, path.resolve().parent
    reader = Source(source)
    copies: dict[Path, bytes] = {}
    if src == dst:
        return copies
    for image in doc.get("images") or []:
        if not (isinstance(image, dict) and _file_uri(image.get("uri"))):
            continue
        target = (src / unquote(image["uri"])).resolve()
        if target.is_relative_to(src) and target.is_file():
            copies[dst / target.relative_to(src)] = reader.read(target, "image")
            continue
        try:
            image["uri"] = quote(Path(os.path.relpath(target, dst)).as_posix())
        except ValueError:  # another drive (Windows): no relative path exists
            image["uri"] = target.as_uri()
    return copies


def _groups(rig: Rig) -> list[tuple[str, np.ndarray]]:
    """The meshes of a fresh file: one per part with vertices, or all in one if a polygon crosses parts."""
    p = rig.polygons
    labels = np.where(p >= 0, rig.vertex_part[np.maximum(p, 0)], -1)
    crossing = ((labels != labels[:, :1]) & (labels >= 0)).any()
    if crossing or len(rig.parts) == 1:
        return [(rig.parts[0] if len(rig.parts) == 1 else "rig", np.arange(rig.n_vertices))]
    return [(name, rig.part_vertices(name)) for name in rig.parts if rig.part_vertices(name).size]


def _fresh_mesh(rig: Rig, w: _Writer, name: str, vs: np.ndarray, single: bool) -> dict:
    local = np.full(rig.n_vertices, -1, np.int64)
    local[vs] = np.arange(len(vs))
    polys = rig.polygons[(np.where(rig.polygons >= 0, local[np.maximum(rig.polygons, 0)], 0) >= 0).all(axis=1)]
    polys = np.where(polys >= 0, local[np.maximum(polys, 0)], -1)
    tris = triangulate(polys).astype("<u4").ravel()
    w.blob.extend(b"\0" * (-len(w.blob) % 4))
    w.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(w.blob), "byteLength": tris.nbytes, "target": 34963})
    w.blob.extend(tris.tobytes())
    w.doc["accessors"].append({"bufferView": len(w.doc["bufferViews"]) - 1, "componentType": _UINT32,
                               "count": len(tris), "type": "SCALAR"})
    indices = len(w.doc["accessors"]) - 1
    prim = {"attributes": {"POSITION": w.new(rig.rest[vs], True)}, "indices": indices, "mode": 4}
    if len(rig):
        prim["targets"] = [{"POSITION": w.new(d[vs], True)} for d in rig.deltas]
    extras: dict[str, Any] = {"targetNames": list(rig.names), "ctjaxPolygons": polys.tolist(), "ctjaxWeld": False}
    marks = {k: int(local[v]) for k, v in rig.landmarks.items() if local[v] >= 0}
    if marks:
        extras["ctjaxLandmarks"] = marks
    if single and len(rig.parts) > 1:
        extras["ctjaxParts"] = {"names": list(rig.parts), "vertexPart": rig.vertex_part.tolist()}
    mesh = {"name": name, "primitives": [prim], "extras": extras}
    if len(rig):
        mesh["weights"] = [0.0] * len(rig)
    return mesh


def _fresh(rig: Rig) -> tuple[dict, bytearray]:
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": "ctjax"}, "scene": 0,
                           "buffers": [{}], "bufferViews": [], "accessors": [], "meshes": [], "nodes": []}
    w = _Writer(doc, bytearray())
    groups = _groups(rig)
    for i, (name, vs) in enumerate(groups):
        doc["meshes"].append(_fresh_mesh(rig, w, name, vs, len(groups) == 1))
        doc["nodes"].append({"name": name, "mesh": i})
    doc["scenes"] = [{"nodes": list(range(len(groups)))}]
    return doc, w.blob


def gltf_files(rig: Rig, path: Path) -> dict[Path, bytes]:
    """The files that write ``rig`` at ``path`` (see the module doc), ``path``'s own first.

    A rig read from glTF (its layout) is written back into that file's own structure, with the
    image files its relative URIs need in ``path``'s folder (:func:`_images`); a ``.gltf`` read
    with its buffer in a file gets ``<stem>.bin`` beside ``path``. A RigError if one of these
    companions would replace a file of the input.
    Any other rig is written fresh, one node and mesh per part, a ``.gltf`` with an embedded buffer.
    """
    layout, gltf = rig.layout, path.suffix.lower() == ".gltf"
    if not (isinstance(layout, GltfLayout) and layout.n_vertices == rig.n_vertices and layout.part_names == rig.parts):
        return {path: _serialize(*_fresh(rig), gltf)}
    doc, blob = _write_back(rig, layout, path)
    files = _images(doc, Path(layout.source), path)
    buffers = json.loads(layout.document).get("buffers") or []
    bin_uri = None
    if gltf and any(isinstance(b, dict) and _file_uri(b.get("uri")) for b in buffers):
        files[path.with_suffix(".bin")] = bytes(blob)
        bin_uri = quote(path.with_suffix(".bin").name)
    inputs, folder = _input_files(layout), path.resolve().parent
    for companion in files:
        if not companion.resolve().is_relative_to(folder):  # e.g. a symlinked folder in the output's folder
            raise fail(path, f"its {companion.name} would be written outside its folder {folder} (at "
                             f"{companion.resolve()}); write to another folder")
        if companion.resolve() in inputs:
            raise fail(path, f"its {companion.name} would overwrite a file of the input {layout.source}; "
                             "write to another name or folder")
    return {path: _serialize(doc, blob, gltf, bin_uri), **files}
