"""Rig files: round trips between every format, third-party readers, malformed input, fuzzing."""

import base64
import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ctjax._rigs.io as rig_io
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig, RigError

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
NAMES = ("jawOpen", "browDown_L", "mouthSmile_R", "eyeBlink_L")  # deliberately not sorted
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def grid_rig(n: int = 5, names=NAMES, seed: int = 0) -> Rig:
    """An n x n vertex grid (cm scale) of quads, with one hexagon, one split quad, and vertices in
    a shuffled order plus one unused vertex on top of another (a merging reader would lose it)."""
    rng = np.random.default_rng(seed)
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    grid = np.c_[ij * 1.7 - 3.0, rng.normal(size=len(ij))]
    perm = rng.permutation(len(grid))  # vertex perm[k] of the file is grid vertex k
    inv = np.argsort(perm)
    v = lambda i, j: int(inv[i * n + j])  # noqa: E731
    quads = {(i, j): [v(i, j), v(i + 1, j), v(i + 1, j + 1), v(i, j + 1)]
             for i in range(n - 1) for j in range(n - 1)}
    polys = [[v(0, 0), v(1, 0), v(1, 1), v(1, 2), v(0, 2), v(0, 1)]]  # quads (0,0)+(0,1) merged
    a, b, c, d = quads[(2, 2)]
    polys += [[a, b, c], [a, c, d]]
    polys += [q for k, q in quads.items() if k not in {(0, 0), (0, 1), (2, 2)}]
    rest = np.vstack([grid[perm], grid[perm][:1]])
    shapes = rest[None] + rng.normal(scale=0.3, size=(len(names), len(rest), 3))
    return Rig(rest, polys, names, shapes, {"noseTip": v(2, 2), "chin": v(0, 2)})


def assert_same_rig(a: Rig, b: Rig, rtol: float = 0.0) -> None:
    scale = np.abs(np.concatenate([a.rest[None], a.shapes])).max()
    np.testing.assert_allclose(b.rest, a.rest, rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(b.shapes, a.shapes, rtol=0, atol=rtol * scale)
    assert b.names == a.names
    np.testing.assert_array_equal(b.polygons, a.polygons)
    np.testing.assert_array_equal(b.triangles, a.triangles)
    assert dict(b.landmarks) == dict(a.landmarks)


# ------------------------------------------------------------------------------------------
# Round trips


def test_round_trip_obj_folder_glb_npz_obj_folder(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig")
    from_obj = load_rig(tmp_path / "rig")
    assert_same_rig(rig, from_obj)  # OBJ keeps float64 exactly (repr floats)
    assert (tmp_path / "rig" / "shapes.txt").read_text().split() == list(NAMES)
    save_rig(from_obj, tmp_path / "rig.glb")
    from_glb = load_rig(tmp_path / "rig.glb")
    assert_same_rig(rig, from_glb, rtol=1e-6)  # float32 storage
    save_rig(from_glb, tmp_path / "rig.npz")
    from_npz = load_rig(tmp_path / "rig.npz")
    assert_same_rig(from_glb, from_npz)  # npz is exact
    save_rig(from_npz, tmp_path / "again")
    assert_same_rig(rig, load_rig(tmp_path / "again"), rtol=1e-6)
    assert from_npz.source == str(tmp_path / "rig.npz")


def test_obj_folder_without_manifest_is_sorted_by_name(tmp_path):
    save_rig(grid_rig(), tmp_path / "rig")
    (tmp_path / "rig" / "shapes.txt").unlink()
    (tmp_path / "rig" / "notes.txt").write_text("ignored")
    rig = load_rig(tmp_path / "rig")
    assert rig.names == tuple(sorted(NAMES))
    np.testing.assert_array_equal(rig["jawOpen"], grid_rig()["jawOpen"])


def test_obj_manifest_selects_and_orders(tmp_path):
    save_rig(grid_rig(), tmp_path / "rig")
    (tmp_path / "rig" / "shapes.txt").write_text("# chosen\neyeBlink_L\n\n jawOpen \n")
    assert load_rig(tmp_path / "rig").names == ("eyeBlink_L", "jawOpen")


def test_obj_reader_accepts_common_face_forms(tmp_path):
    (tmp_path / "m.obj").write_text(
        "# comment\nmtllib m.mtl\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0 0.5 0.5 0.5\nv 0 1 0\n"
        "vt 0 0\nvt 1 0\nvn 0 0 1\ng group\nusemtl skin\ns off\n"
        "f 1/1/1 2/2/1 3//1 4/1\nv 2 0 0\nv 2 1 0  # trailing comment\nf -5 -2 -1 -4\nl 1 2\n"
    )
    rig = load_rig(tmp_path / "m.obj")
    assert len(rig) == 0 and rig.n_vertices == 6
    assert rig.polygons.tolist() == [[0, 1, 2, 3], [1, 4, 5, 2]]
    np.testing.assert_array_equal(rig.rest[5], [2, 1, 0])


def test_single_obj_round_trip_and_refuses_shapes(tmp_path):
    rig = grid_rig(names=())
    save_rig(rig, tmp_path / "neutral.obj")
    assert_same_rig(Rig(rig.rest, rig.polygons), load_rig(tmp_path / "neutral.obj"))  # no landmarks in OBJ
    with pytest.raises(RigError, match="single .obj"):
        save_rig(grid_rig(), tmp_path / "other.obj")


def test_glb_reads_in_pygltflib_and_trimesh(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig.glb")
    doc = pygltflib.GLTF2.load(str(tmp_path / "rig.glb"))
    (mesh,) = doc.meshes
    (prim,) = mesh.primitives
    assert len(prim.targets) == len(NAMES) and mesh.extras["targetNames"] == list(NAMES)
    assert mesh.weights == [0.0] * len(NAMES)
    for t in prim.targets:
        acc = doc.accessors[t["POSITION"]]
        assert acc.componentType == pygltflib.FLOAT and acc.min and acc.max
    assert doc.accessors[prim.indices].componentType == pygltflib.UNSIGNED_INT
    mesh_tm = trimesh.load(tmp_path / "rig.glb", process=False, force="mesh")
    assert isinstance(mesh_tm, trimesh.Trimesh)
    assert len(mesh_tm.vertices) == rig.n_vertices and len(mesh_tm.faces) == len(rig.triangles)
    np.testing.assert_allclose(mesh_tm.vertices, rig.rest, atol=1e-6)  # same order, nothing merged


def test_gltf_with_embedded_and_external_buffers(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig.glb")
    doc = pygltflib.GLTF2.load(str(tmp_path / "rig.glb"))
    blob = doc.binary_blob()
    doc.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    (tmp_path / "embedded.gltf").write_text(doc.gltf_to_json())
    assert_same_rig(rig, load_rig(tmp_path / "embedded.gltf"), rtol=1e-6)
    doc.buffers[0].uri = "rig%20data.bin"
    (tmp_path / "rig data.bin").write_bytes(blob)
    (tmp_path / "external.gltf").write_text(doc.gltf_to_json())
    assert_same_rig(rig, load_rig(tmp_path / "external.gltf"), rtol=1e-6)


def test_glb_from_other_tools_sparse_targets_no_extras(tmp_path):
    """A GLB another tool might write: sparse morph target, no targetNames, no ctjax extras."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    tris = np.array([0, 1, 2, 0, 2, 3], np.uint32)
    sparse_idx = np.array([2], np.uint32)
    sparse_val = np.array([[0, 0, 0.5]], np.float32)
    blob = rest.tobytes() + tris.tobytes() + sparse_idx.tobytes() + sparse_val.tobytes()
    offs = np.cumsum([0, 48, 24, 4, 12])
    gl = pygltflib
    doc = gl.GLTF2(
        scenes=[gl.Scene(nodes=[0])], nodes=[gl.Node(mesh=0)],
        meshes=[gl.Mesh(primitives=[gl.Primitive(attributes=gl.Attributes(POSITION=0), indices=1,
                                                 targets=[{"POSITION": 2}])])],
        bufferViews=[gl.BufferView(buffer=0, byteOffset=int(offs[k]), byteLength=int(offs[k + 1] - offs[k]))
                     for k in range(4)],
        accessors=[
            gl.Accessor(bufferView=0, componentType=gl.FLOAT, count=4, type="VEC3", min=[0, 0, 0], max=[1, 1, 0]),
            gl.Accessor(bufferView=1, componentType=gl.UNSIGNED_INT, count=6, type="SCALAR"),
            gl.Accessor(componentType=gl.FLOAT, count=4, type="VEC3", min=[0, 0, 0], max=[0, 0, 0.5],
                        sparse=gl.Sparse(count=1, indices=gl.AccessorSparseIndices(bufferView=2, componentType=5125),
                                         values=gl.AccessorSparseValues(bufferView=3))),
        ],
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    doc.set_binary_blob(blob)
    doc.save_binary(str(tmp_path / "other.glb"))
    rig = load_rig(tmp_path / "other.glb")
    assert rig.names == ("target_0",)
    assert rig.polygons.tolist() == [[0, 1, 2], [0, 2, 3]]  # no ctjaxPolygons: the triangles
    expected = np.zeros((4, 3))
    expected[2, 2] = 0.5
    np.testing.assert_array_equal(rig.deltas[0], expected)


def test_glb_edited_triangles_fall_back_from_stored_polygons(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig.glb")
    doc = pygltflib.GLTF2.load(str(tmp_path / "rig.glb"))
    doc.meshes[0].extras["ctjaxPolygons"] = doc.meshes[0].extras["ctjaxPolygons"][::-1]
    doc.save_binary(str(tmp_path / "edited.glb"))
    loaded = load_rig(tmp_path / "edited.glb")
    np.testing.assert_array_equal(loaded.polygons, rig.triangles)


def test_npz_layout_is_documented_arrays(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig.npz")
    with np.load(tmp_path / "rig.npz") as z:
        assert set(z.files) == {"rest", "polygons", "triangles", "names", "shapes", "landmarks", "landmark_names"}
        assert z["names"].tolist() == list(NAMES) and z["shapes"].shape == (4, rig.n_vertices, 3)


@pytest.mark.parametrize("area", ["narrow", "full"])
def test_ict_npz_loads_and_round_trips_through_glb(tmp_path, area):
    path = SHARED / "data" / "ict_facekit" / f"ict_{area}_face.npz"
    if not path.exists():
        pytest.skip(f"{path} not available")
    rig = load_rig(path)
    assert len(rig) == 53 and rig.names[0] == "browDown_L" and "jawOpen" in rig
    assert rig.polygons.shape[1] == 4 and len(rig.triangles) == 2 * len(rig.polygons)
    assert len(rig.landmarks) == 68
    with np.load(path) as z:
        np.testing.assert_array_equal(rig.triangles, z["triangles"])
        i = list(z["expression_names"]).index("jawOpen")
        np.testing.assert_allclose(rig["jawOpen"], z["neutral"] + z["expression_deltas"][i], atol=1e-5)
    save_rig(rig, tmp_path / "ict.glb")
    assert_same_rig(rig, load_rig(tmp_path / "ict.glb"), rtol=1e-6)


# ------------------------------------------------------------------------------------------
# ICT-FaceKit FaceXModel folder (synthetic, same layout)


def _tube(cols: int = 80, rows: int = 86):
    """A tube of quads: ``rows`` rings of ``cols`` vertices; the first 6560 quads (82 rings of
    quads) use only the first 6640 vertices, so the "narrow" crop is a valid mesh."""
    k = np.arange(rows * cols)
    ang = 2 * np.pi * (k % cols) / cols
    verts = np.c_[np.cos(ang), np.sin(ang), k // cols * 0.1]
    quads = [[r * cols + c, r * cols + (c + 1) % cols, (r + 1) * cols + (c + 1) % cols, (r + 1) * cols + c]
             for r in range(rows - 1) for c in range(cols)]
    return verts, quads


def _write_ict_obj(path: Path, verts, quads):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in verts.tolist()] + ["vt 0.5 0.5", "usemtl skin"]
    lines += ["f " + " ".join(f"{i + 1}/1" for i in q) for q in quads]
    path.write_text("\n".join(lines) + "\n")


def _ict_folder(root: Path, quads_order=lambda q: q) -> tuple[Path, np.ndarray, dict]:
    folder = root / "FaceXModel"
    folder.mkdir()
    verts, quads = _tube()
    quads = quads_order(quads)
    _write_ict_obj(folder / "generic_neutral_mesh.obj", verts, quads)
    shapes = {}
    for s, name in enumerate(["jawOpen", "eyeBlink_L", "mouthClose"]):
        shapes[name] = verts + np.array([0.0, 0.0, 0.01 * (s + 1)]) * (np.arange(len(verts))[:, None] % 7)
        _write_ict_obj(folder / f"{name}.obj", shapes[name], quads)
    _write_ict_obj(folder / "PupilDilate_L.obj", verts, quads)  # not listed: ignored
    config = {"expressions": list(shapes), "idx_to_landmark_verts": [5, 6700, 6800]}
    (folder / "vertex_indices.json").write_text(json.dumps(config))
    return folder, verts, shapes


def test_ict_folder_reader_crops_face_areas(tmp_path):
    folder, verts, shapes = _ict_folder(tmp_path)
    narrow = load_rig(folder)  # default face_area="narrow"
    assert narrow.names == ("jawOpen", "eyeBlink_L", "mouthClose")
    assert narrow.n_vertices == 6706 and len(narrow.polygons) == 6560 and narrow.polygons.shape[1] == 4
    np.testing.assert_array_equal(narrow["eyeBlink_L"], shapes["eyeBlink_L"][:6706])
    assert dict(narrow.landmarks) == {"0": 5, "1": 6700}
    whole = load_rig(folder, face_area="all")
    assert whole.n_vertices == len(verts) and dict(whole.landmarks) == {"0": 5, "1": 6700, "2": 6800}
    np.testing.assert_array_equal(whole.rest, verts)
    with pytest.raises(RigError, match="generic_neutral_mesh.obj: has 6880 vertices"):
        load_rig(folder, face_area="full")
    with pytest.raises(RigError, match="unknown ICT face area"):
        load_rig(folder, face_area="wide")


def test_ict_folder_crop_must_not_cut_polygons(tmp_path):
    folder, _, _ = _ict_folder(tmp_path, quads_order=lambda q: q[::-1])
    with pytest.raises(RigError, match=r"generic_neutral_mesh.obj: a polygon of the face area uses vertex"):
        load_rig(folder)


def test_ict_folder_missing_expression(tmp_path):
    folder, _, _ = _ict_folder(tmp_path)
    (folder / "mouthClose.obj").unlink()
    with pytest.raises(RigError, match=r"mouthClose.obj: no such file"):
        load_rig(folder)


# ------------------------------------------------------------------------------------------
# Writing: atomic, no silent overwrite, inputs untouched


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_no_overwrite_without_force_and_no_temp_files(tmp_path):
    rig = grid_rig()
    for name in ["rig", "rig.glb", "rig.npz"]:
        save_rig(rig, tmp_path / name)
        before = _snapshot(tmp_path)
        with pytest.raises(RigError, match=f"{name}: already exists"):
            save_rig(rig.subset(["jawOpen"]), tmp_path / name)
        assert _snapshot(tmp_path) == before
        save_rig(rig.subset(["jawOpen"]), tmp_path / name, force=True)
        assert load_rig(tmp_path / name).names == ("jawOpen",)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig", "rig.glb", "rig.npz"]
    assert sorted(p.name for p in (tmp_path / "rig").iterdir()) == ["jawOpen.obj", "landmarks.json",
                                                                    "neutral.obj", "shapes.txt"]


def test_loading_never_modifies_inputs(tmp_path):
    rig = grid_rig()
    for name in ["rig", "rig.glb", "rig.npz"]:
        save_rig(rig, tmp_path / name)
    before = _snapshot(tmp_path)
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    for name in ["rig", "rig.glb", "rig.npz"]:
        load_rig(tmp_path / name)
    assert _snapshot(tmp_path) == before
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == mtimes


def test_force_does_not_replace_foreign_folder_or_folder_with_file(tmp_path):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "me.jpg").write_bytes(b"\xff")
    with pytest.raises(RigError, match="photos: is a folder without neutral.obj"):
        save_rig(grid_rig(), tmp_path / "photos", force=True)
    (tmp_path / "x.npz").mkdir()
    with pytest.raises(RigError, match="x.npz: is a folder"):
        save_rig(grid_rig(), tmp_path / "x.npz", force=True)
    assert (tmp_path / "photos" / "me.jpg").exists()


def test_failed_write_leaves_old_output_and_no_debris(tmp_path, monkeypatch):
    rig = grid_rig()
    save_rig(rig, tmp_path / "rig")
    save_rig(rig, tmp_path / "rig.glb")
    before = _snapshot(tmp_path)
    calls = []

    def flaky(path, data):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        with open(path, "wb") as f:
            f.write(data)

    monkeypatch.setattr(rig_io, "_write_file", flaky)
    with pytest.raises(RigError, match="rig: cannot write .No space left"):
        save_rig(rig.subset(["jawOpen"]), tmp_path / "rig", force=True)
    calls.clear()
    calls.append("first")
    with pytest.raises(RigError, match="rig.glb: cannot write"):
        save_rig(rig, tmp_path / "rig.glb", force=True)
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig", "rig.glb"]


@pytest.mark.parametrize("names, message", [
    (("a/b",), "'a/b' cannot be an OBJ file name"),
    (("neutral",), "'neutral' cannot be"),
    (("jawOpen", "JawOpen"), "differ only in case"),
])
def test_obj_folder_refuses_unsafe_names(tmp_path, names, message):
    rig = grid_rig(names=names)
    with pytest.raises(RigError, match=message):
        save_rig(rig, tmp_path / "rig")
    assert not list(tmp_path.iterdir())


def test_save_errors(tmp_path):
    with pytest.raises(RigError, match=r"rig.ply: unknown rig file extension"):
        save_rig(grid_rig(), tmp_path / "rig.ply")
    with pytest.raises(RigError, match=r"rig.glb: the rig has no shapes"):
        save_rig(grid_rig(names=()), tmp_path / "rig.glb")
    with pytest.raises(RigError, match=r"parent folder .* does not exist"):
        save_rig(grid_rig(), tmp_path / "nope" / "rig.npz")


# ------------------------------------------------------------------------------------------
# Malformed input: RigError naming the file


def _obj_folder(tmp_path: Path) -> Path:
    save_rig(grid_rig(), tmp_path / "rig")
    return tmp_path / "rig"


def _edit(path: Path, fn) -> None:
    path.write_text(fn(path.read_text()))


def _lines(text: str, keep) -> str:
    return "\n".join(line for line in text.splitlines() if keep(line)) + "\n"


def case_truncated_mid_vertex(tmp_path):
    folder = _obj_folder(tmp_path)
    text = (folder / "neutral.obj").read_text()
    (folder / "neutral.obj").write_text(text[: text.index("\nf ") - 25])
    return folder, "neutral.obj", "a vertex needs 3 numbers|no faces"


def case_truncated_shape(tmp_path):
    folder = _obj_folder(tmp_path)
    text = (folder / "jawOpen.obj").read_text()
    (folder / "jawOpen.obj").write_text(text[: len(text) // 2])
    return folder, "jawOpen.obj", "vertex needs 3 numbers|no faces|vertices but neutral.obj"


def case_truncated_faces(tmp_path):
    folder = _obj_folder(tmp_path)
    text = (folder / "eyeBlink_L.obj").read_text()
    (folder / "eyeBlink_L.obj").write_text(text[: text.rindex("\nf ")] + "\nf 1 2")
    return folder, "eyeBlink_L.obj", "line .*: a face needs at least 3 vertices"


def case_face_beyond_vertices(tmp_path):
    folder = _obj_folder(tmp_path)
    _edit(folder / "neutral.obj", lambda t: t + "f 1 2 999\n")
    return folder, "neutral.obj", "face indexes vertex 999 but the file has 26 vertices"


def case_negative_index_before_start(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nf -1 -2 -3\n")
    return tmp_path / "m.obj", "m.obj", "index -3 is invalid"


def case_nan_coordinate(tmp_path):
    folder = _obj_folder(tmp_path)
    _edit(folder / "mouthSmile_R.obj", lambda t: t.replace("\nv ", "\nv nan ", 1).replace("nan  ", "nan "))
    return folder, "mouthSmile_R.obj", "non-finite vertex coordinate"


def case_non_manifold(tmp_path):
    (tmp_path / "fin.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n")
    return tmp_path / "fin.obj", "fin.obj", r"edge \(0, 1\) is shared by 3 faces"


def case_repeated_vertex(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 2 3\n")
    return tmp_path / "m.obj", "m.obj", "repeats vertex"


def case_shape_vertex_count(tmp_path):
    folder = _obj_folder(tmp_path)
    _edit(folder / "jawOpen.obj", lambda t: t.replace("\nf ", "\nv 0 0 0\nf ", 1))
    return folder, "jawOpen.obj", "has 27 vertices but neutral.obj has 26"


def case_shape_faces(tmp_path):
    folder = _obj_folder(tmp_path)
    _edit(folder / "jawOpen.obj", lambda t: _lines(t, lambda s: s != t.splitlines()[-1]))
    return folder, "jawOpen.obj", "has 15 faces but neutral.obj has 16"


def case_shape_face_order(tmp_path):
    folder = _obj_folder(tmp_path)
    lines = (folder / "jawOpen.obj").read_text().splitlines()
    lines[-1], lines[-2] = lines[-2], lines[-1]
    (folder / "jawOpen.obj").write_text("\n".join(lines) + "\n")
    return folder, "jawOpen.obj", "face list differs from neutral.obj .first difference: face 14"


def case_manifest_missing_shape(tmp_path):
    folder = _obj_folder(tmp_path)
    (folder / "shapes.txt").write_text("jawOpen\ncheekPuff\n")
    return folder, "cheekPuff.obj", "no such file"


def case_manifest_escapes_folder(tmp_path):
    folder = _obj_folder(tmp_path)
    (folder / "shapes.txt").write_text("../rig/jawOpen\n")
    return folder, "shapes.txt", "cannot be an OBJ file name"


def case_bad_landmarks(tmp_path):
    folder = _obj_folder(tmp_path)
    (folder / "landmarks.json").write_text('{"tip": 500}')
    return folder, "rig", "landmark 'tip': vertex 500 out of range"


def case_glb_without_morph_targets(tmp_path):
    mesh = trimesh.Trimesh(grid_rig().rest, grid_rig().triangles, process=False)
    mesh.export(tmp_path / "plain.glb")
    return tmp_path / "plain.glb", "plain.glb", "has no morph targets"


def case_glb_garbage(tmp_path):
    # fixed bytes, not os.urandom: random garbage took different parser paths from run to run
    garbage = np.random.default_rng(7).integers(0, 256, 64, dtype=np.uint8).tobytes()
    (tmp_path / "x.glb").write_bytes(b"glTF" + garbage)
    return tmp_path / "x.glb", "x.glb", "not a valid glTF"


def case_glb_truncated(tmp_path):
    save_rig(grid_rig(), tmp_path / "x.glb")
    data = (tmp_path / "x.glb").read_bytes()
    (tmp_path / "x.glb").write_bytes(data[:-200])
    return tmp_path / "x.glb", "x.glb", "exceed buffer|not a valid glTF"


def case_glb_nan(tmp_path):
    rig = grid_rig()
    save_rig(rig, tmp_path / "x.glb")
    data = bytearray((tmp_path / "x.glb").read_bytes())
    rest = rig.rest.astype("<f4").tobytes()
    at = bytes(data).index(rest)
    data[at:at + 4] = struct.pack("<f", float("nan"))
    (tmp_path / "x.glb").write_bytes(bytes(data))
    return tmp_path / "x.glb", "x.glb", "POSITION: non-finite value"


def case_gltf_missing_bin(tmp_path):
    save_rig(grid_rig(), tmp_path / "x.glb")
    doc = pygltflib.GLTF2.load(str(tmp_path / "x.glb"))
    doc.buffers[0].uri = "missing.bin"
    (tmp_path / "x.gltf").write_text(doc.gltf_to_json())
    return tmp_path / "x.gltf", "missing.bin", "no such file"


def case_unknown_extension(tmp_path):
    (tmp_path / "rig.fbx").write_bytes(b"Kaydara FBX Binary")
    return tmp_path / "rig.fbx", "rig.fbx", "unknown rig file extension"


def case_missing_file(tmp_path):
    return tmp_path / "nope.glb", "nope.glb", "no such file or folder"


def case_missing_folder(tmp_path):
    return tmp_path / "nope", "nope", "no such file or folder"


def case_folder_without_rig(tmp_path):
    (tmp_path / "empty").mkdir()
    return tmp_path / "empty", "empty", "folder has neither neutral.obj"


def case_npz_garbage(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"PK\x03\x04" + b"\0" * 40)
    return tmp_path / "x.npz", "x.npz", "not a readable .npz"


def case_npz_unknown_layout(tmp_path):
    np.savez(tmp_path / "x.npz", vertices=np.zeros((3, 3)))
    return tmp_path / "x.npz", "x.npz", "unknown .npz layout"


def case_npz_nan(tmp_path):
    rig = grid_rig()
    shapes = np.array(rig.shapes)
    shapes[2, 7, 1] = np.nan
    np.savez(tmp_path / "x.npz", rest=rig.rest, polygons=rig.polygons, names=np.array(rig.names), shapes=shapes)
    return tmp_path / "x.npz", "x.npz", "shape 'mouthSmile_R': non-finite"


def case_npz_bad_triangles(tmp_path):
    rig = grid_rig()
    np.savez(tmp_path / "x.npz", rest=rig.rest, polygons=rig.polygons, triangles=rig.triangles[::-1],
             names=np.array(rig.names), shapes=rig.shapes)
    return tmp_path / "x.npz", "x.npz", "triangles are not the polygons split"


def case_npy_not_npz(tmp_path):
    with open(tmp_path / "x.npz", "wb") as f:
        np.save(f, np.zeros(3))
    return tmp_path / "x.npz", "x.npz", "single .npy array"


def case_ict_bad_json(tmp_path):
    folder, _, _ = _ict_folder(tmp_path)
    (folder / "vertex_indices.json").write_text('{"expressions": ')
    return folder, "vertex_indices.json", "not valid JSON"


MALFORMED = [v for k, v in sorted(globals().items()) if k.startswith("case_")]


@pytest.mark.parametrize("case", MALFORMED, ids=[c.__name__[5:] for c in MALFORMED])
def test_malformed_input_raises_rig_error_naming_the_file(tmp_path, case):
    path, names, problem = case(tmp_path)
    with pytest.raises(RigError, match=problem) as e:
        load_rig(path)
    assert names in str(e.value), str(e.value)
    assert str(e.value).startswith(str(tmp_path)), str(e.value)


# ------------------------------------------------------------------------------------------
# Fuzzing: every input gives a Rig or a RigError, nothing else


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    rig = grid_rig(n=4, names=("jawOpen", "eyeBlink_L"))
    save_rig(rig, root / "valid")
    save_rig(rig, root / "valid.glb")
    return root


def _load_or_rig_error(path: Path) -> None:
    try:
        assert isinstance(load_rig(path), Rig)
    except RigError as e:
        assert str(path) in str(e) or str(path.parent) in str(e)


def _mutate(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["truncate", "flip", "delete_lines", "splice"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if kind == "flip":
        out = bytearray(data)
        for at in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8)):
            out[at] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "delete_lines":
        lines = data.split(b"\n")
        drop = set(draw(st.lists(st.integers(0, len(lines) - 1), min_size=1, max_size=5)))
        return b"\n".join(line for i, line in enumerate(lines) if i not in drop)
    at = draw(st.integers(0, len(data)))
    return data[:at] + draw(st.binary(max_size=32)) + data[at:]


@FUZZ
@given(data=st.binary(max_size=400))
def test_fuzz_obj_random_bytes(fuzz_dir, data):
    (fuzz_dir / "random.obj").write_bytes(data)
    _load_or_rig_error(fuzz_dir / "random.obj")


@FUZZ
@given(st.data(), st.sampled_from(["neutral.obj", "jawOpen.obj"]))
def test_fuzz_obj_mutated(fuzz_dir, data, which):
    folder = fuzz_dir / "mutated"
    folder.mkdir(exist_ok=True)
    for p in (fuzz_dir / "valid").iterdir():
        (folder / p.name).write_bytes(p.read_bytes())
    original = (folder / which).read_bytes()
    (folder / which).write_bytes(_mutate(original, data.draw))
    _load_or_rig_error(folder)


@FUZZ
@given(data=st.binary(max_size=400), magic=st.booleans())
def test_fuzz_glb_random_bytes(fuzz_dir, data, magic):
    head = b"glTF" + struct.pack("<II", 2, len(data) + 12) if magic else b""
    (fuzz_dir / "random.glb").write_bytes(head + data)
    _load_or_rig_error(fuzz_dir / "random.glb")


@FUZZ
@given(st.data())
def test_fuzz_glb_mutated_bytes(fuzz_dir, data):
    original = (fuzz_dir / "valid.glb").read_bytes()
    (fuzz_dir / "mutated.glb").write_bytes(_mutate(original, data.draw))
    _load_or_rig_error(fuzz_dir / "mutated.glb")


_JSON_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.integers(-(2**40), 2**40), st.floats(allow_nan=False),
    st.text(max_size=5), st.lists(st.integers(-2, 5), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _json_paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(node, list) and len(node) < 50:
        for i, v in enumerate(node):
            yield from _json_paths(v, prefix + (i,))


@FUZZ
@given(st.data())
def test_fuzz_glb_mutated_json(fuzz_dir, data):
    """Structure-aware: replace or delete one value of the GLB's JSON, keep the binary chunk."""
    raw = (fuzz_dir / "valid.glb").read_bytes()
    json_len = struct.unpack("<I", raw[12:16])[0]
    doc = json.loads(raw[20:20 + json_len])
    bin_chunk = raw[20 + json_len:]
    paths = [p for p in _json_paths(doc) if p]
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        node = doc
        try:
            for key in path[:-1]:
                node = node[key]
            if data.draw(st.booleans()) and isinstance(node, dict):
                node.pop(path[-1], None)
            else:
                node[path[-1]] = data.draw(_JSON_VALUES)
        except (KeyError, IndexError, TypeError):
            pass  # an earlier mutation removed the path
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    glb = b"glTF" + struct.pack("<II", 2, 20 + len(text) + len(bin_chunk)) + struct.pack("<I", len(text)) + b"JSON"
    (fuzz_dir / "mutated_json.glb").write_bytes(glb + text + bin_chunk)
    _load_or_rig_error(fuzz_dir / "mutated_json.glb")
