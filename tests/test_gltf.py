"""glTF scenes as exporters write them: several meshes under a node hierarchy, split vertices,
several primitives, sparse and quantised accessors; and the result written back into the file."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib as gl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import RigError

# ------------------------------------------------------------------------------------------
# Building files


class Scene:
    """A glTF file under construction: arrays packed into one binary buffer, pygltflib objects."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[gl.BufferView] = []
        self.accessors: list[gl.Accessor] = []
        self.meshes: list[gl.Mesh] = []
        self.nodes: list[gl.Node] = []
        self.extensions: list[str] = []
        self.skins: list[gl.Skin] = []

    def view(self, array: np.ndarray) -> int:
        data = np.ascontiguousarray(array).tobytes()
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        self.views.append(gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data)))
        self.blob.extend(data)
        return len(self.views) - 1

    def data(self, array: np.ndarray, ctype: int = gl.FLOAT, type_: str = "VEC3", normalized: bool = False) -> int:
        dtype = {gl.FLOAT: "<f4", gl.UNSIGNED_INT: "<u4", gl.UNSIGNED_SHORT: "<u2", gl.SHORT: "<i2"}[ctype]
        array = np.asarray(array).astype(dtype)
        acc = gl.Accessor(bufferView=self.view(array), componentType=ctype, count=len(array), type=type_,
                          normalized=normalized or None)
        if type_ == "VEC3":
            acc.min, acc.max = array.min(axis=0).tolist(), array.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def sparse(self, count: int, at: np.ndarray, values: np.ndarray) -> int:
        """A sparse float VEC3 accessor of ``count`` zeros with ``values`` at ``at``."""
        acc = gl.Accessor(componentType=gl.FLOAT, count=count, type="VEC3", min=[-1e3] * 3, max=[1e3] * 3,
                          sparse=gl.Sparse(count=len(at), indices=gl.AccessorSparseIndices(
                              bufferView=self.view(np.asarray(at, "<u4")), componentType=gl.UNSIGNED_INT),
                              values=gl.AccessorSparseValues(bufferView=self.view(np.asarray(values, "<f4")))))
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def prim(self, rest, tris, deltas=(), normals=False, sparse=False) -> gl.Primitive:
        attrs = gl.Attributes(POSITION=self.data(rest))
        targets = []
        for d in deltas:
            if sparse:
                moved = np.flatnonzero(np.abs(d).max(axis=1) > 0)
                targets.append({"POSITION": self.sparse(len(rest), moved, d[moved])})
            else:
                targets.append({"POSITION": self.data(d)})
        if normals:
            attrs.NORMAL = self.data(_normals(rest, tris))
            for t, d in zip(targets, deltas):
                t["NORMAL"] = self.data(_normals(rest + d, tris) - _normals(rest, tris))
        return gl.Primitive(attributes=attrs, indices=self.data(np.ravel(tris), gl.UNSIGNED_INT, "SCALAR"),
                            targets=targets or None, mode=gl.TRIANGLES)

    def mesh(self, prims, names=None, name=None) -> int:
        extras = {"targetNames": list(names)} if names else {}
        weights = [0.0] * len(names) if names else None
        self.meshes.append(gl.Mesh(name=name, primitives=prims, extras=extras, weights=weights))
        return len(self.meshes) - 1

    def node(self, **kw) -> int:
        self.nodes.append(gl.Node(**kw))
        return len(self.nodes) - 1

    def save(self, path: Path, roots=None) -> Path:
        children = {c for n in self.nodes for c in (n.children or [])}
        roots = [i for i in range(len(self.nodes)) if i not in children] if roots is None else roots
        doc = gl.GLTF2(scene=0, scenes=[gl.Scene(nodes=roots)], nodes=self.nodes, meshes=self.meshes,
                       accessors=self.accessors, bufferViews=self.views, buffers=[gl.Buffer(byteLength=len(self.blob))],
                       extensionsUsed=self.extensions or [], extensionsRequired=self.extensions or [],
                       skins=self.skins)
        doc.set_binary_blob(bytes(self.blob))
        doc.save_binary(str(path))
        return path


def _normals(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, by a plain loop (the reference for the writer's)."""
    out = np.zeros_like(x)
    for a, b, c in tris:
        n = np.cross(x[b] - x[a], x[c] - x[a])
        out[[a, b, c]] += n
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(length > 0, out / np.where(length > 0, length, 1), 0)


def grid(n: int, seed: int):
    """An n x n bumpy grid in the xy plane facing +z: vertices (n*n, 3) and triangles."""
    rng = np.random.default_rng(seed)
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2).astype(float)
    verts = np.c_[ij, 0.1 * rng.normal(size=len(ij))]
    q = [(i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1) for i in range(n - 1) for j in range(n - 1)]
    tris = np.array([t for a, b, c, d in q for t in ((a, b, c), (a, c, d))])
    return verts, tris


def soup(verts, tris):
    """The flat-shaded export of a mesh: every triangle has its own three vertices."""
    return verts[tris.ravel()], np.arange(tris.size).reshape(-1, 3)


def trs(t=(0, 0, 0), r=(0, 0, 0, 1), s=(1, 1, 1)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(r).as_matrix() @ np.diag(s)
    m[:3, 3] = t
    return m


def world(m: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ m[:3, :3].T + m[:3, 3]


ROOT = {"translation": [1.0, 2.0, -3.0],
        "rotation": Rotation.from_euler("xyz", [30, -20, 50], degrees=True).as_quat().tolist(),
            "scale": [2.0, 2.0, 2.0]}
HEAD = trs(t=(0.5, 0, 0), r=Rotation.from_euler("z", 90, degrees=True).as_quat(), s=(1, 1.5, 1))
MOUTH = {"translation": [0.0, -1.0, 0.2], "scale": [0.5, 0.5, 0.5]}


def two_object_scene(tmp_path: Path, normals: bool = False, sparse: bool = True):
    """A flat-shaded 'head' (one mesh, two primitives) and a smooth sparse-target 'mouth' under a
    three-level hierarchy; returns the file and what a correct reader must produce."""
    rng = np.random.default_rng(1)
    hv, ht = grid(4, 0)
    mv, mt = grid(3, 1)
    h_delta = rng.normal(scale=0.2, size=(2, len(hv), 3))  # head: jawOpen, smile
    m_delta = np.zeros((2, len(mv), 3))  # mouth: smile, pucker (another order, and only some vertices move)
    m_delta[:, [1, 4, 7]] = rng.normal(scale=0.2, size=(2, 3, 3))
    s = Scene()
    sv, st = soup(hv, ht)
    half = len(st) // 2 * 3  # two primitives, each its own soup: seams inside and between them
    prims = [s.prim(sv[:half], st[: len(st) // 2], [d[ht.ravel()][:half] for d in h_delta], normals=normals),
             s.prim(sv[half:], st[len(st) // 2:] - half, [d[ht.ravel()][half:] for d in h_delta], normals=normals)]
    head_mesh = s.mesh(prims, ["jawOpen", "smile"], name="HeadMesh")
    mouth_mesh = s.mesh([s.prim(mv, mt, m_delta, sparse=sparse)], ["smile", "pucker"], name="MouthMesh")
    mouth = s.node(name="mouth", mesh=mouth_mesh, **MOUTH)
    head = s.node(name="head", mesh=head_mesh, matrix=HEAD.T.ravel().tolist(), children=[mouth])
    s.node(name="root", children=[head], **ROOT)
    s.node(name="camera-ish")  # a node without a mesh
    path = s.save(tmp_path / "scene.glb")
    m_root = trs(ROOT["translation"], ROOT["rotation"], ROOT["scale"])
    m_head = m_root @ HEAD
    m_mouth = m_head @ trs(MOUTH["translation"], s=MOUTH["scale"])
    flat = ht.ravel()
    order = flat[np.sort(np.unique(flat, return_index=True)[1])]  # welded vertices: by first copy in the file
    hv, h_delta = hv[order], h_delta[:, order]
    expect = {
        "rest": np.vstack([world(m_head, hv), world(m_mouth, mv)]),
        "jawOpen": np.vstack([world(m_head, hv + h_delta[0]), world(m_mouth, mv)]),
        "smile": np.vstack([world(m_head, hv + h_delta[1]), world(m_mouth, mv + m_delta[0])]),
        "pucker": np.vstack([world(m_head, hv), world(m_mouth, mv + m_delta[1])]),
        "head_file": len(sv), "head": len(hv), "mouth": len(mv), "m_head": m_head, "m_mouth": m_mouth,
    }
    return path, expect


# ------------------------------------------------------------------------------------------
# Reading


def test_multi_object_hierarchy_welded_against_numpy_world_positions(tmp_path):
    path, ex = two_object_scene(tmp_path)
    rig = load_rig(path)
    assert rig.parts == ("head", "mouth")  # node names (the Blender objects), not mesh names
    assert rig.names == ("jawOpen", "smile", "pucker")  # matched by name, first appearance order
    assert rig.n_vertices == ex["head"] + ex["mouth"]  # 54 soup vertices welded back to 16
    assert rig.layout.n_file_vertices == ex["head_file"] + ex["mouth"]
    assert rig.vertex_part.tolist() == [0] * ex["head"] + [1] * ex["mouth"]
    # float32 storage of local positions ~1, then the transforms: measured max error 4e-8
    np.testing.assert_allclose(rig.rest, ex["rest"], atol=5e-7)
    for name in rig.names:
        np.testing.assert_allclose(rig[name], ex[name], atol=5e-7)
    assert len(rig.triangles) == 2 * 9 + 2 * 4  # welded: a connected grid again, nothing dropped
    edges = np.sort(rig.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    def interior(n: int) -> int:  # all edges of an n x n triangulated grid minus its boundary
        return 2 * n * (n - 1) + (n - 1) ** 2 - 4 * (n - 1)

    assert (count == 2).sum() == interior(4) + interior(3)  # welded: the head's soup is a grid again


def test_welding_keeps_coincident_vertices_that_move_apart(tmp_path):
    """Lips that touch at rest: two vertices on one spot, different offsets, stay two."""
    v, t = grid(3, 2)
    v = np.vstack([v, v[4:5]])  # vertex 9 on top of vertex 4
    t = np.where(t == 4, 9, t)
    t[:3] = np.where(t[:3] == 9, 4, t[:3])  # the first three triangles use 4, the rest 9
    d = np.zeros((2, len(v), 3))
    d[0, 9, 2] = 0.3  # shape 0 separates them
    s = Scene()
    s.node(name="lips", mesh=s.mesh([s.prim(v, t, d)], ["open", "still"]))
    rig = load_rig(s.save(tmp_path / "lips.glb"))
    assert rig.n_vertices == 10
    d[0, 9, 2] = 0.0  # the same file where no shape separates them: welded
    s = Scene()
    s.node(name="lips", mesh=s.mesh([s.prim(v, t, d)], ["open", "still"]))
    assert load_rig(s.save(tmp_path / "closed.glb")).n_vertices == 9


def test_welding_never_joins_surfaces_that_only_touch(tmp_path):
    """Three fins meeting at one edge (a weld would give that edge three faces) stay apart there,
    while a fourth quad split from the first along another edge is welded to it."""
    edge = np.array([[0, 0, 0], [0, 1, 0.0]])
    fins = [np.vstack([edge, edge[::-1] + off]) for off in ([1, 0, 0], [-1, 0, 0.3], [0, 0, 1])]
    fourth = np.vstack([fins[0][2:][::-1], fins[0][2:][::-1] + [1, 0, 0]])[[0, 2, 3, 1]]
    v = np.vstack(fins + [fourth])
    quads = np.arange(16).reshape(4, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    s = Scene()
    s.node(name="fins", mesh=s.mesh([s.prim(v, tris, [np.zeros_like(v)])], ["rest"]))
    rig = load_rig(s.save(tmp_path / "fins.glb"))
    assert rig.n_vertices == 14  # 16 file vertices; only the fourth quad's two copies welded
    assert rig.layout.n_file_vertices == 16


def test_mirrored_node_reverses_winding(tmp_path):
    v, t = grid(3, 3)
    s = Scene()
    s.node(name="mirrored", mesh=s.mesh([s.prim(v, t, [np.ones_like(v)])], ["up"]), scale=[-1.0, 1.0, 1.0])
    rig = load_rig(s.save(tmp_path / "mirror.glb"))
    x = rig.rest
    n = np.cross(x[rig.triangles[:, 1]] - x[rig.triangles[:, 0]], x[rig.triangles[:, 2]] - x[rig.triangles[:, 0]])
    assert (n[:, 2] > 0).all()  # still faces +z in world space, as a renderer shows it
    np.testing.assert_allclose(rig.deltas[0], np.tile([-1.0, 1.0, 1.0], (len(v), 1)), atol=1e-7)


def test_skinned_mesh_placed_by_its_joints_not_its_node(tmp_path):
    """glTF 2.0 3.7.3.3: the joints place a skinned mesh (joint world x inverse bind matrix)."""
    v, t = grid(3, 5)
    s = Scene()
    joint = s.node(name="bone", translation=[0.0, 5.0, 0.0])
    ibm = np.linalg.inv(trs(t=(0.0, 5.0, 0.0)) @ trs(s=(2.0, 2.0, 2.0)))  # bound when the bone was scaled 2x
    s.accessors.append(gl.Accessor(bufferView=s.view(ibm.T.astype("<f4")), componentType=gl.FLOAT, count=1,
                                   type="MAT4"))
    s.skins = [gl.Skin(joints=[joint]), gl.Skin(joints=[joint], inverseBindMatrices=len(s.accessors) - 1)]
    for name, skin in [("no_ibm", 0), ("ibm", 1), ("plain", None)]:
        s.node(name=name, mesh=s.mesh([s.prim(v, t, [np.ones_like(v)])], ["a"]), skin=skin, translation=[9.0, 0, 0])
    rig = load_rig(s.save(tmp_path / "skin.glb"))
    np.testing.assert_allclose(rig.rest[rig.part_vertices("no_ibm")], v + [0, 5.0, 0], atol=1e-6)
    np.testing.assert_allclose(rig.rest[rig.part_vertices("ibm")], v / 2.0 + [0, 2.5, 0], atol=1e-6)  # T5 S½ T-5
    np.testing.assert_allclose(rig.rest[rig.part_vertices("plain")], v + [9.0, 0, 0], atol=1e-6)


def test_quantized_positions_decoded_with_the_extension_only(tmp_path):
    v, t = grid(3, 4)
    q = np.round(v / 4.0 * 32767).astype(np.int16)  # normalised int16, the node scales back by 4
    d = np.zeros_like(v)
    d[4] = [0.0, 0.0, 0.5]

    def scene(extension: bool) -> Path:
        s = Scene()
        prim = gl.Primitive(attributes=gl.Attributes(POSITION=s.data(q, gl.SHORT, normalized=True)),
                            indices=s.data(t.ravel(), gl.UNSIGNED_INT, "SCALAR"), targets=[{"POSITION": s.data(d)}])
        s.node(name="q", mesh=s.mesh([prim], ["lift"]), scale=[4.0, 4.0, 4.0])
        s.extensions = ["KHR_mesh_quantization"] if extension else []
        return s.save(tmp_path / f"q{int(extension)}.glb")

    rig = load_rig(scene(True))
    np.testing.assert_allclose(rig.rest, q / 32767 * 4.0, atol=1e-12)
    np.testing.assert_allclose(rig.deltas[0][4], [0.0, 0.0, 2.0], atol=1e-6)
    with pytest.raises(RigError, match=r"q0.glb: .*POSITION: integer positions .* KHR_mesh_quantization"):
        load_rig(scene(False))


def test_strip_mode_and_mesh_without_node(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 2, 0], [1, 2, 0.0]])
    s = Scene()
    prim = gl.Primitive(attributes=gl.Attributes(POSITION=s.data(v)),
                        indices=s.data(np.arange(6), gl.UNSIGNED_INT, "SCALAR"),
                        targets=[{"POSITION": s.data(np.ones_like(v))}], mode=gl.TRIANGLE_STRIP)
    s.mesh([prim], ["a"], name="strip")
    rig = load_rig(s.save(tmp_path / "strip.glb", roots=[]))
    assert rig.parts == ("strip",)
    assert rig.triangles.tolist() == [[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]]  # strip winding kept


# ------------------------------------------------------------------------------------------
# Writing back


def _glb_parts(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n]), data[28 + n:]


def _decode(doc: dict, blob: bytes, index: int) -> np.ndarray:
    """A float VEC3 accessor's values, dense or sparse (zeros plus the sparse rows)."""
    acc = doc["accessors"][index]

    def at(view: int, offset: int, dtype: str, count: int) -> np.ndarray:
        return np.frombuffer(blob, dtype, count, doc["bufferViews"][view].get("byteOffset", 0) + offset)

    out = np.zeros((acc["count"], 3), np.float32)
    if "bufferView" in acc:
        out[:] = at(acc["bufferView"], acc.get("byteOffset", 0), "<f4", acc["count"] * 3).reshape(-1, 3)
    if "sparse" in acc:
        sp = acc["sparse"]
        dtype = {5121: "<u1", 5123: "<u2", 5125: "<u4"}[sp["indices"]["componentType"]]
        rows = at(sp["indices"]["bufferView"], sp["indices"].get("byteOffset", 0), dtype, sp["count"])
        out[rows] = at(sp["values"]["bufferView"], sp["values"].get("byteOffset", 0), "<f4", sp["count"] * 3
                       ).reshape(-1, 3)
    return out


def _moved(rig, scale=0.05, seed=6):
    """The rig's shapes with noise where a part has the shape in the file (two_object_scene)."""
    has = {"head": {"jawOpen", "smile"}, "mouth": {"smile", "pucker"}}
    mask = np.array([[n in has[rig.parts[p]] for p in rig.vertex_part] for n in rig.names])
    noise = np.random.default_rng(seed).normal(scale=scale, size=rig.shapes.shape)
    return rig.shapes + noise * mask[..., None]


def test_write_back_is_byte_identical_outside_the_targets(tmp_path):
    path, ex = two_object_scene(tmp_path, normals=True, sparse=False)
    rig = load_rig(path)
    moved = _moved(rig)
    save_rig(rig.with_shapes(rig.names, moved), tmp_path / "out.glb")
    doc_in, bin_in = _glb_parts(path)
    doc_out, bin_out = _glb_parts(tmp_path / "out.glb")
    assert len(bin_out) == len(bin_in)  # dense float targets: overwritten in place, nothing appended
    changed = {t[k] for mesh in doc_in["meshes"] for prim in mesh["primitives"] for t in prim.get("targets", [])
               for k in ("POSITION", "NORMAL") if k in t and doc_in["accessors"][t[k]].get("bufferView") is not None}
    def without_bounds(a: dict) -> dict:
        return {k: v for k, v in a.items() if k not in ("min", "max")}

    for i, (a, b) in enumerate(zip(doc_in["accessors"], doc_out["accessors"], strict=True)):
        assert (without_bounds(a) == without_bounds(b)) if i in changed else (a == b)
    rest_in, rest_out = ({k: v for k, v in d.items() if k != "accessors"} for d in (doc_in, doc_out))
    assert rest_in == rest_out  # everything but the accessors, compared above
    diff = np.flatnonzero(np.frombuffer(bin_in, np.uint8) != np.frombuffer(bin_out, np.uint8))
    spans = [(bv["byteOffset"], bv["byteOffset"] + bv["byteLength"])
             for bv in (doc_in["bufferViews"][doc_in["accessors"][i]["bufferView"]] for i in changed)]
    assert diff.size and all(any(lo <= at < hi for lo, hi in spans) for at in diff)
    # The head's new offsets in its own frame, expanded to its split vertices; normals recomputed per primitive.
    part = rig.layout.parts[0]
    lin = ex["m_head"][:3, :3]
    for prim_in, prim_out, p in zip(doc_in["meshes"][0]["primitives"], doc_out["meshes"][0]["primitives"], part.prims):
        ids = part.to_rig[p.start:p.start + p.count]
        rest_local = _decode(doc_in, bin_in, prim_in["attributes"]["POSITION"])
        for j, t in enumerate(prim_out["targets"]):
            local = (moved[j, ids] - rig.rest[ids]) @ np.linalg.inv(lin).T
            # float32 storage: measured 1.5e-8 (positions) and 8e-8 (unit normals)
            np.testing.assert_allclose(_decode(doc_out, bin_out, t["POSITION"]), local, atol=2e-7)
            want = _normals(rest_local + local, p.triangles) - _normals(rest_local, p.triangles)
            np.testing.assert_allclose(_decode(doc_out, bin_out, t["NORMAL"]), want, atol=1e-6)
    back = load_rig(tmp_path / "out.glb")
    assert back.parts == rig.parts and back.names == rig.names
    np.testing.assert_allclose(back.shapes, moved, atol=5e-7)  # float32 round trip: measured 3e-8


def test_write_back_adds_a_shape_only_where_it_moves(tmp_path):
    path, _ex = two_object_scene(tmp_path)
    rig = load_rig(path)
    moved = _moved(rig)
    mouth = rig.part_vertices("mouth")
    moved[0, mouth] += [0.0, -0.3, 0.0]  # jawOpen now moves the mouth too
    save_rig(rig.with_shapes(rig.names, moved), tmp_path / "out.glb")
    doc_in, bin_in = _glb_parts(path)
    doc_out, bin_out = _glb_parts(tmp_path / "out.glb")
    assert doc_out["meshes"][0]["extras"] == doc_in["meshes"][0]["extras"]  # the head: in place
    assert doc_out["meshes"][1]["extras"]["targetNames"] == ["smile", "pucker", "jawOpen"]
    assert doc_out["meshes"][1]["weights"] == [0.0] * 3
    assert bin_out[:len(bin_in)] != bin_in and len(bin_out) > len(bin_in)
    back = load_rig(tmp_path / "out.glb")
    np.testing.assert_allclose(back.shapes, moved, atol=5e-7)


def _face_and_eye(tmp_path: Path) -> Path:
    """A 'face' (12 x 12 grid) whose targets a, b each move 10 vertices, stored sparsely as Blender's
    exporter does, and an 'eye' (3 x 3) with a dense target a that moves 3 of its vertices."""
    s = Scene()
    fv, ft = grid(12, 4)
    ev, et = grid(3, 5)
    fd = np.zeros((2, len(fv), 3))
    fd[0, 10:20] = 0.3
    fd[1, 100:110] = -0.2
    ed = np.zeros((1, len(ev), 3))
    ed[0, [2, 5, 8]] = [0.0, 0.1, 0.0]
    s.node(name="face", mesh=s.mesh([s.prim(fv, ft, fd, sparse=True)], ["a", "b"]))
    s.node(name="eye", mesh=s.mesh([s.prim(ev + [0, 0, 1], et, ed)], ["a"]), translation=[0.0, 0.0, 0.5])
    return s.save(tmp_path / "face.glb")


def test_write_back_writes_exact_zeros_where_a_part_does_not_move(tmp_path):
    """Offsets of float-rounding size (what a solve leaves where a part does not move) are written as
    exact zeros: no new target for them, sparse targets (the input's convention) stay sparse with
    only the moving vertices, dense ones get zeros in place; an offset above the tolerance is kept."""
    path = _face_and_eye(tmp_path)
    rig = load_rig(path)
    size = np.linalg.norm(np.ptp(rig.rest, axis=0))
    moved = rig.shapes + np.random.default_rng(3).uniform(-1e-13, 1e-13, rig.shapes.shape) * size  # a DT: 8e-16
    face = rig.part_vertices("face")
    moved[1, face[0]] += [1e-6 * size, 0.0, 0.0]  # 10x STILL_TOLERANCE: a real (tiny) motion, kept
    save_rig(rig.with_shapes(rig.names, moved), tmp_path / "out.glb")
    doc_in, bin_in = _glb_parts(path)
    doc, blob = _glb_parts(tmp_path / "out.glb")
    assert [m["extras"]["targetNames"] for m in doc["meshes"]] == [["a", "b"], ["a"]]  # no b on the eye
    assert len(doc["meshes"][1]["primitives"][0]["targets"]) == 1
    for mesh_in, mesh in zip(doc_in["meshes"], doc["meshes"]):
        for j, (t_in, t) in enumerate(zip(mesh_in["primitives"][0]["targets"], mesh["primitives"][0]["targets"])):
            was, got = _decode(doc_in, bin_in, t_in["POSITION"]), _decode(doc, blob, t["POSITION"])
            moving = was.any(axis=1)
            moving[0] |= mesh is doc["meshes"][0] and j == 1
            assert np.all(got[~moving] == 0.0) and np.all(got[moving] != 0.0)  # exact zeros, not 1e-13
            acc = doc["accessors"][t["POSITION"]]
            if "sparse" in doc_in["accessors"][t_in["POSITION"]]:
                assert "bufferView" not in acc and acc["sparse"]["count"] == moving.sum()  # only those rows
            else:
                assert t["POSITION"] == t_in["POSITION"] and "sparse" not in acc  # in place
    back = load_rig(tmp_path / "out.glb")
    np.testing.assert_allclose(back.shapes, moved, atol=5e-7)  # float32 round trip: measured 3e-8
    assert back.deltas[1, face[0], 0] == pytest.approx(1e-6 * size, rel=1e-5)  # float32: measured 6e-7


def test_sparse_target_of_a_still_part_is_one_stored_zero(tmp_path):
    """A part that keeps a target which no longer moves it gets Blender's exporter's form of an
    all-zero target: a sparse accessor with one zero row; it reads back as zeros."""
    path = _face_and_eye(tmp_path)
    rig = load_rig(path)
    shapes = rig.shapes.copy()
    face = rig.part_vertices("face")
    shapes[rig.index("b"), face] = rig.rest[face]
    save_rig(rig.with_shapes(rig.names, shapes), tmp_path / "out.glb")
    doc, blob = _glb_parts(tmp_path / "out.glb")
    index = doc["meshes"][0]["primitives"][0]["targets"][1]["POSITION"]
    acc = doc["accessors"][index]
    assert acc["sparse"]["count"] == 1 and acc["min"] == acc["max"] == [0.0, 0.0, 0.0]
    assert np.all(_decode(doc, blob, index) == 0.0)
    np.testing.assert_allclose(load_rig(tmp_path / "out.glb").shapes, shapes, atol=5e-7)


def test_write_back_new_names_onto_a_character_without_targets(tmp_path):
    """What `ctjax dt head.glb character.glb` does: the same objects, shapes added to each."""
    s = Scene()
    hv, ht = grid(4, 0)
    mv, mt = grid(3, 1)
    sv, st = soup(hv, ht)
    mouth = s.node(name="mouth", mesh=s.mesh([s.prim(mv, mt, normals=True)], name="M"), **MOUTH)
    s.node(name="head", mesh=s.mesh([s.prim(sv, st, normals=True)], name="H"), children=[mouth], **ROOT)
    char = load_rig(s.save(tmp_path / "character.glb"))
    assert len(char) == 0 and char.parts == ("mouth", "head") and char.n_vertices == 9 + 16
    shapes = char.rest[None] + np.random.default_rng(2).normal(scale=0.1, size=(3, char.n_vertices, 3))
    save_rig(char.with_shapes(["a", "b", "c"], shapes), tmp_path / "out.glb")
    doc_in, _ = _glb_parts(tmp_path / "character.glb")
    doc_out, _ = _glb_parts(tmp_path / "out.glb")
    assert doc_out["nodes"] == doc_in["nodes"]
    for mesh in doc_out["meshes"]:
        assert mesh["extras"]["targetNames"] == ["a", "b", "c"] and mesh["weights"] == [0.0] * 3
        assert [set(t) for t in mesh["primitives"][0]["targets"]] == [{"POSITION", "NORMAL"}] * 3
    back = load_rig(tmp_path / "out.glb")
    assert back.parts == char.parts and back.names == ("a", "b", "c")
    np.testing.assert_allclose(back.shapes, shapes, atol=5e-7)


def test_fresh_glb_keeps_parts_as_objects(tmp_path):
    path, _ = two_object_scene(tmp_path)
    rig = load_rig(path)
    save_rig(rig, tmp_path / "rig.npz")
    from_npz = load_rig(tmp_path / "rig.npz")  # no layout: written fresh, one node per part
    save_rig(from_npz, tmp_path / "fresh.glb")
    doc, _ = _glb_parts(tmp_path / "fresh.glb")
    assert [n["name"] for n in doc["nodes"]] == ["head", "mouth"]
    back = load_rig(tmp_path / "fresh.glb")
    assert back.parts == rig.parts and back.vertex_part.tolist() == rig.vertex_part.tolist()
    np.testing.assert_allclose(back.shapes, rig.shapes, atol=5e-7)
    np.testing.assert_array_equal(back.polygons, rig.polygons)
    save_rig(from_npz, tmp_path / "fresh.gltf")  # embedded .gltf
    np.testing.assert_allclose(load_rig(tmp_path / "fresh.gltf").shapes, rig.shapes, atol=5e-7)


# ------------------------------------------------------------------------------------------
# Malformed files: one-line RigError naming the file


def _edit_json(path: Path, fn) -> Path:
    doc, blob = _glb_parts(path)
    fn(doc)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    out = path.with_name("bad.glb")
    out.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks)
    return out


def _set(doc, keys, value):
    for k in keys[:-1]:
        doc = doc[k]
    doc[keys[-1]] = value


def bad_truncated(path):
    out = path.with_name("bad.glb")
    out.write_bytes(path.read_bytes()[:-300])
    return out, "truncated"


def bad_truncated_bin_of_gltf(path):
    doc, blob = _glb_parts(path)
    doc["buffers"][0]["uri"] = "bad.bin"
    path.with_name("bad.bin").write_bytes(blob[:-100])
    out = path.with_name("bad.gltf")
    out.write_text(json.dumps(doc))
    return out, r"buffer 0 .*bad\.bin.* shorter than the \d+ declared \(truncated\?\)"


def bad_accessor_out_of_range(path):
    return _edit_json(path, lambda d: _set(d, ["accessors", 0, "count"], 10_000)), "accessor out of range"


def bad_accessor_index(path):
    return _edit_json(path, lambda d: _set(d, ["meshes", 0, "primitives", 0, "attributes", "POSITION"], 99)), \
        "POSITION: accessor is 99"


def bad_mismatched_targets(path):
    return _edit_json(path, lambda d: d["meshes"][0]["primitives"][1]["targets"].pop()), \
        "primitive 1: has 1 morph targets but primitive 0 has 2"


def bad_target_names(path):
    return _edit_json(path, lambda d: _set(d, ["meshes", 1, "extras", "targetNames"], ["one"])), \
        "targetNames must list 2"


def bad_nan_position(path):
    doc, _ = _glb_parts(path)
    at = doc["bufferViews"][doc["accessors"][0]["bufferView"]]["byteOffset"]
    out = _edit_json(path, lambda d: None)
    data = bytearray(out.read_bytes())
    n = struct.unpack_from("<I", data, 12)[0]
    data[28 + n + at:28 + n + at + 4] = struct.pack("<f", float("nan"))
    out.write_bytes(bytes(data))
    return out, "POSITION: non-finite value"


def bad_cycle(path):
    return _edit_json(path, lambda d: _set(d, ["nodes", 0, "children"], [2])), "node graph has a cycle through node 0"


def bad_two_parents(path):
    return _edit_json(path, lambda d: _set(d, ["nodes", 3, "children"], [0])), "node 0 has two parents"


def bad_instanced(path):
    return _edit_json(path, lambda d: _set(d, ["nodes", 3, "mesh"], 0)), \
        r"mesh 0 \('HeadMesh'\) is instanced by two nodes"


def bad_singular_transform(path):
    return _edit_json(path, lambda d: _set(d, ["nodes", 2, "scale"], [1.0, 0.0, 1.0])), "transform is singular"


def bad_index(path):
    def edit(d):
        acc = d["accessors"][d["meshes"][1]["primitives"][0]["indices"]]
        acc["byteOffset"], acc["count"] = 0, 3
        d["bufferViews"][acc["bufferView"]] = {"buffer": 0, "byteOffset": 0, "byteLength": 12}  # floats as indices
    return _edit_json(path, edit), "index .* out of range|not whole triangles"


def bad_compressed(path):
    return _edit_json(path, lambda d: _set(d, ["extensionsRequired"], ["KHR_draco_mesh_compression"])), \
        "KHR_draco_mesh_compression"


BAD = [v for k, v in sorted(globals().items()) if k.startswith("bad_")]


@pytest.mark.parametrize("case", BAD, ids=[c.__name__[4:] for c in BAD])
def test_malformed_gltf_one_line_error_naming_the_file(tmp_path, case):
    path, _ = two_object_scene(tmp_path, sparse=False)
    bad, problem = case(path)
    with pytest.raises(RigError, match=problem) as e:
        load_rig(bad)
    message = str(e.value)
    assert message.startswith(f"{bad}: ") and "\n" not in message, message


_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-3, 40), st.floats(allow_nan=True), st.text(max_size=4),
                    st.lists(st.integers(-2, 5), max_size=4),
                    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list) and len(node) < 20:
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path, _ = two_object_scene(tmp_path_factory.mktemp("scene"), normals=True)
    return path


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_multi_object_json_gives_rig_or_one_line_rig_error(scene_file, data):
    """Structure-aware: replace or delete values of the scene's JSON; read, and write back what reads."""
    def edit(doc):
        paths = [p for p in _paths(doc) if p]
        for _ in range(data.draw(st.integers(1, 3))):
            node, path = doc, data.draw(st.sampled_from(paths))
            try:
                for key in path[:-1]:
                    node = node[key]
                if data.draw(st.booleans()) and isinstance(node, dict):
                    node.pop(path[-1], None)
                else:
                    node[path[-1]] = data.draw(_VALUES)
            except (KeyError, IndexError, TypeError):
                pass
    bad = _edit_json(scene_file, edit)
    try:
        rig = load_rig(bad)
    except RigError as e:
        assert str(e).startswith(f"{bad}: ") and "\n" not in str(e), str(e)
        return
    out = bad.with_name("fuzz_out.glb")
    save_rig(rig.with_shapes(rig.names, rig.shapes + 0.01), out, force=True)
    np.testing.assert_allclose(load_rig(out).shapes, rig.shapes + 0.01, atol=1e-4)


def test_write_back_refuses_a_replaced_rest(tmp_path):
    import dataclasses

    path, _ = two_object_scene(tmp_path)
    rig = load_rig(path)
    moved = dataclasses.replace(rig, rest=rig.rest + [0.0, 0.0, 0.01])  # keeps the layout
    with pytest.raises(RigError, match="rest differs from the file's by up to 0.01"):
        save_rig(moved, tmp_path / "out.glb")
    assert not (tmp_path / "out.glb").exists()


def test_gltf_with_external_buffers_written_back_as_one_glb_buffer(tmp_path):
    """A .gltf whose morph targets sit in a second .bin: the output GLB packs both buffers into one."""
    path, _ = two_object_scene(tmp_path, sparse=False)
    doc, blob = _glb_parts(path)
    views = doc["bufferViews"]
    cut = min((bv["byteOffset"] for bv in views), key=lambda o: abs(o - len(blob) // 2))  # a view's start
    second = [bv for bv in views if bv["byteOffset"] >= cut]
    for bv in second:
        bv["buffer"], bv["byteOffset"] = 1, bv["byteOffset"] - cut
    doc["buffers"] = [{"uri": "a.bin", "byteLength": cut}, {"uri": "b.bin", "byteLength": len(blob) - cut}]
    (tmp_path / "a.bin").write_bytes(blob[:cut])
    (tmp_path / "b.bin").write_bytes(blob[cut:])
    (tmp_path / "split.gltf").write_text(json.dumps(doc))
    rig = load_rig(tmp_path / "split.gltf")
    np.testing.assert_array_equal(rig.shapes, load_rig(path).shapes)
    moved = _moved(rig)
    save_rig(rig.with_shapes(rig.names, moved), tmp_path / "out.glb")
    out_doc, _ = _glb_parts(tmp_path / "out.glb")
    assert len(out_doc["buffers"]) == 1 and "uri" not in out_doc["buffers"][0]
    assert {bv["buffer"] for bv in out_doc["bufferViews"]} == {0}
    np.testing.assert_allclose(load_rig(tmp_path / "out.glb").shapes, moved, atol=5e-7)
    save_rig(rig.with_shapes(rig.names, moved), tmp_path / "out.gltf")  # embedded .gltf
    np.testing.assert_allclose(load_rig(tmp_path / "out.gltf").shapes, moved, atol=5e-7)


def _textured_gltf(tmp_path: Path) -> Path:
    """``src/scene.gltf`` (JSON) + ``src/scene.bin`` + textures in ``src/tex/`` by relative URIs,
    as exporters write a "glTF Separate" scene: the two-object scene with a textured material."""
    from PIL import Image

    glb, _ = two_object_scene(tmp_path, normals=True)
    doc, blob = _glb_parts(glb)
    src = tmp_path / "src"
    (src / "tex").mkdir(parents=True)
    Image.new("RGB", (4, 4), (200, 120, 90)).save(src / "tex" / "skin_1.png")
    Image.new("RGB", (2, 2), (250, 250, 250)).save(src / "tex" / "eye white.png")
    blob = bytearray(blob)
    for mesh in doc["meshes"]:  # UVs: the texture's coordinates
        for prim in mesh["primitives"]:
            count = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
            uv = np.random.default_rng(count).uniform(size=(count, 2)).astype("<f4")
            blob.extend(b"\0" * (-len(blob) % 4))
            doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": uv.nbytes})
            blob.extend(uv.tobytes())
            doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                                     "count": count, "type": "VEC2"})
            prim["attributes"]["TEXCOORD_0"] = len(doc["accessors"]) - 1
            prim["material"] = 0
    doc["buffers"] = [{"uri": "scene.bin", "byteLength": len(blob)}]
    doc["images"] = [{"uri": "tex/skin_1.png"}, {"uri": "tex/eye%20white.png"}]  # (URIs are %-quoted)
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    (src / "scene.bin").write_bytes(blob)
    (src / "scene.gltf").write_text(json.dumps(doc))
    return src / "scene.gltf"


def _inputs(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_separate_gltf_written_elsewhere_keeps_its_bin_and_texture_valid(tmp_path):
    """A .gltf with an external .bin and textures: written into another folder, the output is
    ``result.gltf`` + ``result.bin`` there and the textures copied under the same relative URIs, so
    that a third-party reader (trimesh) resolves the buffer, the texture and the UVs; the inputs
    are untouched."""
    import trimesh

    path = _textured_gltf(tmp_path)
    before, doc_in = _inputs(path.parent), json.loads(path.read_text())
    rig = load_rig(path)
    moved = _moved(rig)
    out = tmp_path / "out" / "deeper"
    out.mkdir(parents=True)
    save_rig(rig.with_shapes(rig.names, moved), out / "result.gltf")
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert written == ["result.bin", "result.gltf", "tex", "tex/eye white.png", "tex/skin_1.png"]  # no temp files
    doc = json.loads((out / "result.gltf").read_text())
    assert doc["buffers"] == [{"uri": "result.bin", "byteLength": (out / "result.bin").stat().st_size}]
    assert doc["images"] == doc_in["images"]
    assert all((out / "tex" / n).read_bytes() == before[f"tex/{n}"] for n in ("skin_1.png", "eye white.png"))
    assert _inputs(path.parent) == before
    back = load_rig(out / "result.gltf")
    assert back.parts == rig.parts and back.names == rig.names
    np.testing.assert_allclose(back.shapes, moved, atol=5e-7)  # float32 round trip: measured 3e-8
    scene = trimesh.load(out / "result.gltf", force="scene")
    geoms = list(scene.geometry.values())
    assert len(geoms) == 3 and all(g.visual.material.baseColorTexture.size == (4, 4) for g in geoms)  # 3 primitives
    uvs = [g.visual.uv for g in trimesh.load(path, force="scene").geometry.values()]
    assert all(np.array_equal(g.visual.uv, uv) for g, uv in zip(geoms, uvs))  # the UVs kept
    # Into the input's own folder under another name: the image URI stays as it was.
    save_rig(rig.with_shapes(rig.names, moved), path.with_name("edited.gltf"))
    assert json.loads(path.with_name("edited.gltf").read_text())["images"] == doc_in["images"]
    # As .glb into the same folder: the buffer goes into the GLB; the textures there already match.
    save_rig(rig.with_shapes(rig.names, moved), out / "result.glb")
    assert _glb_parts(out / "result.glb")[0]["images"] == doc_in["images"]
    # A texture outside the input's folder is refused by default; allowed, it is referenced from
    # the output's folder, not copied.
    doc_in["images"][1]["uri"] = "../shared%20tex/eye.png"
    (tmp_path / "shared tex").mkdir()
    (tmp_path / "shared tex" / "eye.png").write_bytes(before["tex/eye white.png"])
    path.write_text(json.dumps(doc_in))
    with pytest.raises(RigError, match=r"image 1 uri '\.\./shared%20tex/eye\.png' is outside the folder.*"
                                       r"--allow-external-files"):
        load_rig(path)
    save_rig(load_rig(path, allow_external=True), out / "other.gltf")
    assert json.loads((out / "other.gltf").read_text())["images"][1] == {"uri": "../../shared%20tex/eye.png"}


def test_separate_gltf_never_overwrites_its_inputs_or_an_output(tmp_path):
    path = _textured_gltf(tmp_path)
    before = _inputs(path.parent)
    rig = load_rig(path)
    # out.gltf beside the input whose buffer is scene.bin: fine; scene.gltf itself with force: the
    # companion scene.bin is the input's buffer, refused (force or not), nothing written.
    for force in (False, True):
        with pytest.raises(RigError, match=r"scene\.gltf: its scene\.bin would overwrite a file of the input"):
            save_rig(rig, path, force=force)
    assert _inputs(path.parent) == before
    (tmp_path / "o.bin").write_bytes(b"someone else's")
    with pytest.raises(RigError, match=r"o\.bin: already exists"):
        save_rig(rig, tmp_path / "o.gltf")
    assert not (tmp_path / "o.gltf").exists() and (tmp_path / "o.bin").read_bytes() == b"someone else's"
    assert not (tmp_path / "tex").exists()  # nothing written: the textures neither
    (tmp_path / "o.bin").unlink()
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "skin_1.png").write_bytes(b"another texture")
    with pytest.raises(RigError, match=r"skin_1\.png: already exists"):
        save_rig(rig, tmp_path / "o.gltf")
    assert not (tmp_path / "o.gltf").exists() and not (tmp_path / "o.bin").exists()
    assert (tmp_path / "tex" / "skin_1.png").read_bytes() == b"another texture"
    save_rig(rig, tmp_path / "o.gltf", force=True)
    np.testing.assert_allclose(load_rig(tmp_path / "o.gltf").shapes, rig.shapes, atol=5e-7)


def test_odd_image_uris_are_kept_as_they_are(tmp_path):
    """Image URIs ctjax cannot resolve to a file (a NUL byte, a web address, a missing file) are
    no error: written elsewhere, the first two stay as they were, a missing file is referenced."""
    path = _textured_gltf(tmp_path)
    doc = json.loads(path.read_text())
    doc["images"] = [{"uri": "a%00b.png"}, {"uri": "https://example.com/t.png"}, {"uri": "gone.png"}]
    path.write_text(json.dumps(doc))
    (tmp_path / "out").mkdir()
    save_rig(load_rig(path), tmp_path / "out" / "o.gltf")
    images = json.loads((tmp_path / "out" / "o.gltf").read_text())["images"]
    assert images == [{"uri": "a%00b.png"}, {"uri": "https://example.com/t.png"}, {"uri": "../src/gone.png"}]
