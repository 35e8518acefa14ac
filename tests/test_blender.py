"""Blender as a real client: scenes built in Blender (bpy), read by ctjax, transferred, written and
read back by Blender. FBX and .blend go through ctjax's Blender reader/writer; glTF through
Blender's own glTF exporter and importer. Skipped when bpy (``pip install "ctjax[blender]"``) is
not importable, except the test of the error that names the extra."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from _blender import KEYS, build_head, head_arrays, scene_state, shuffle_scene

from ctjax import RigError, deformation_transfer, load_rig, save_rig

#: bpy beside JAX in one process is sound (a pytest worker of the suite runs this file among
#: others): bpy's import maps about 300 regions and a scene round trip none more (measured), far
#: from the map limit that once crashed a long-lived worker (see tests/conftest.py).
HAVE_BPY = importlib.util.find_spec("bpy") is not None
needs_bpy = pytest.mark.skipif(not HAVE_BPY, reason='needs bpy (pip install "ctjax[blender]")')


class _Bpy:
    """The ``bpy`` module, imported on first use (so that only the worker that runs these tests
    loads Blender); a bpy that is installed but cannot be imported skips the test, saying why."""

    def __getattr__(self, name):
        try:
            import bpy as module
        except ImportError as e:  # e.g. its own requirements missing
            pytest.skip(f"bpy is installed but its import fails: {e}")
        return getattr(module, name)


bpy = _Bpy()

#: World positions pass through Blender's float32 (and, for FBX, its axis conversion): measured at most
#: 1.2e-7 on this head (coordinates up to ~2.5); 10x that.
F32 = 1.2e-6
VARIANTS = {"smooth": {}, "flat_uvs": dict(flat=True, uvs=True), "parented": dict(parented=True, uvs=True)}


def _write_scene(path, kind):
    if kind == "blend":
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
    else:
        bpy.ops.export_scene.fbx(filepath=str(path), use_mesh_modifiers=False, bake_anim=False,
                                 add_leaf_bones=False)


def _read_scene(path, kind):
    if kind == "blend":
        bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.import_scene.fbx(filepath=str(path))
    return scene_state(bpy)


def _transfer(rig, dt):
    """New shapes for ``rig``: a DT onto its rest from a stretched copy of it (a 'human' rig of another
    shape), or (``dt=False``, no JAX compile) a sculpt that makes every shape 1.5x stronger."""
    if not dt:
        return rig.with_shapes(rig.names, rig.rest + 1.5 * rig.deltas)
    stretch = np.array([1.15, 1.0, 0.9])
    poses = deformation_transfer(rig.rest * stretch, rig.shapes * stretch, rig.rest, rig.triangles)
    return rig.with_shapes(rig.names, np.asarray(poses))


def _assert_rig_is_scene(rig, state):
    """``rig`` (world space, parts = objects) holds exactly the scene's rest and keys."""
    assert set(rig.parts) == set(state)
    for name in rig.parts:
        idx, obj = rig.part_vertices(name), state[name]
        np.testing.assert_allclose(rig.rest[idx], obj["rest"], atol=F32)
        for key in rig.names:
            want = obj["keys"].get(key, obj["rest"])  # a key missing on an object: zero offsets there
            np.testing.assert_allclose(rig[key][idx], want, atol=F32, err_msg=f"{name}/{key}")


@needs_bpy
@pytest.mark.parametrize("kind", ["fbx", "blend"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_blender_scene_round_trip(tmp_path, kind, variant, dt=False):
    build_head(bpy, **VARIANTS[variant])
    built = scene_state(bpy)
    src = tmp_path / f"head.{kind}"
    _write_scene(src, kind)
    before = _read_scene(src, kind)  # what Blender itself reads back from its own file
    rig = load_rig(src)
    assert rig.parts == tuple(sorted(built)) and rig.names == KEYS
    _assert_rig_is_scene(rig, before)
    np.testing.assert_array_equal(rig.deltas[rig.index("jawOpen"), rig.part_vertices("lashes")], 0.0)

    out = _transfer(rig, dt)
    assert np.abs(out.shapes - rig.shapes).max() > 1e-3  # the transfer changed the shapes
    dst = save_rig(out, tmp_path / f"out.{kind}")
    after = _read_scene(dst, kind)
    assert src.read_bytes() == (tmp_path / f"head.{kind}").read_bytes()  # the input is untouched
    assert set(after) == set(before)
    for name, obj in after.items():
        was = before[name]
        np.testing.assert_allclose(obj["matrix"], was["matrix"], atol=F32)
        assert (obj["parent"], obj["materials"], obj["uvs"], obj["smooth"]) == \
            (was["parent"], was["materials"], was["uvs"], was["smooth"])
        for layer, uv in was["uv_values"].items():
            np.testing.assert_array_equal(obj["uv_values"][layer], uv)  # the mesh itself is kept
        assert sorted(obj["keys"]) == sorted(was["keys"])  # lashes still without jawOpen
        np.testing.assert_allclose(obj["rest"], was["rest"], atol=F32)
    _assert_rig_is_scene(out, after)


@needs_bpy
@pytest.mark.parametrize("kind", ["fbx", "blend"])
def test_write_back_refuses_a_replaced_rest(tmp_path, kind):
    build_head(bpy, parented=True)
    _write_scene(tmp_path / f"head.{kind}", kind)
    rig = load_rig(tmp_path / f"head.{kind}")
    moved = dataclasses.replace(rig, rest=rig.rest * 1.01, shapes=rig.shapes * 1.01)
    with pytest.raises(RigError, match="rest differs from object 'eyes'"):
        save_rig(moved, tmp_path / f"out.{kind}")
    assert not (tmp_path / f"out.{kind}").exists()


@needs_bpy
def test_rig_without_blender_layout_becomes_a_new_scene(tmp_path):
    build_head(bpy)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "head.blend"))
    rig = load_rig(tmp_path / "head.blend")
    save_rig(rig, tmp_path / "head.npz")
    plain = load_rig(tmp_path / "head.npz")  # parts kept, no Blender layout
    assert plain.layout is None and plain.parts == rig.parts
    dst = save_rig(plain, tmp_path / "new.fbx")
    state = _read_scene(dst, "fbx")
    assert sorted(state) == sorted(rig.parts)
    for obj in state.values():
        np.testing.assert_allclose(obj["matrix"], np.eye(4), atol=F32)
    assert sorted(state["lashes"]["keys"]) == ["blink", "smile"]  # no key where the shape does not move it
    _assert_rig_is_scene(plain, state)


@needs_bpy
@pytest.mark.parametrize("kind, how", [("fbx", "header"), ("fbx", "truncated"), ("blend", "garbage"),
                                       ("blend", "truncated"), ("fbx", "no meshes")])
def test_unreadable_scene_is_a_one_line_error(tmp_path, kind, how):
    bad = tmp_path / f"broken.{kind}"
    if how == "no meshes":
        bpy.ops.wm.read_factory_settings(use_empty=True)
        _write_scene(bad, kind)
    elif how == "truncated":
        build_head(bpy)
        _write_scene(tmp_path / f"whole.{kind}", kind)
        data = (tmp_path / f"whole.{kind}").read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    else:
        bad.write_bytes(b"Kaydara FBX Binary  \x00\x1a\x00" + b"\x00" * 40 if kind == "fbx" else b"BLENDER?" * 9)
    with pytest.raises(RigError, match="broken") as e:
        load_rig(bad)
    assert str(e.value).startswith(str(bad)) and "\n" not in str(e.value)


def test_without_bpy_the_error_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "bpy", None)  # import bpy now raises ImportError
    path = tmp_path / "head.fbx"
    path.write_bytes(b"not read")
    with pytest.raises(RigError, match=r'head\.fbx.*pip install "ctjax\[blender\]"'):
        load_rig(path)


#: Blender's Z-up world to glTF's Y-up (what its glTF exporter and importer convert): (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def _assert_scene_is_rig_split(rig, state):
    """Like :func:`_assert_rig_is_scene` for a glTF rig (Y-up) and a Blender scene whose vertices are
    split (seams, flat faces): each scene vertex is matched to the rig vertex of its part at the same
    rest position."""
    from scipy.spatial import cKDTree

    assert set(rig.parts) == set(state)
    for name in rig.parts:
        idx, obj = rig.part_vertices(name), state[name]
        dist, near = cKDTree(rig.rest[idx]).query(obj["rest"] @ Z_UP_TO_Y_UP.T)
        assert dist.max() < F32, name
        for key in rig.names:
            want = rig[key][idx][near]
            got = obj["keys"].get(key, obj["rest"]) @ Z_UP_TO_Y_UP.T
            np.testing.assert_allclose(got, want, atol=F32, err_msg=f"{name}/{key}")


def _import_gltf(path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    return scene_state(bpy)


@needs_bpy
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_blender_gltf_round_trip(tmp_path, variant, dt=False):
    build_head(bpy, **VARIANTS[variant])
    src = tmp_path / "head.glb"
    bpy.ops.export_scene.gltf(filepath=str(src), export_format="GLB", export_morph=True)
    before = _import_gltf(src)  # Blender's own reading of its export: the split vertices
    rig = load_rig(src)
    assert set(rig.parts) == set(before) and rig.names == KEYS
    built_counts = {"head": 52, "mouth": 32, "eyes": 40, "lashes": 12}  # the Blender meshes' vertices
    assert {p: len(rig.part_vertices(p)) for p in rig.parts} == built_counts  # welded back
    _assert_scene_is_rig_split(rig, before)

    out = _transfer(rig, dt)
    dst = save_rig(out, tmp_path / "out.glb")
    after = _import_gltf(dst)
    assert set(after) == set(before)
    for name, obj in after.items():
        was = before[name]
        np.testing.assert_allclose(obj["matrix"], was["matrix"], atol=F32)
        assert (obj["parent"], obj["materials"], obj["uvs"], obj["smooth"]) == \
            (was["parent"], was["materials"], was["uvs"], was["smooth"])
        for layer, uv in was["uv_values"].items():  # the same split vertices and loops: exact
            np.testing.assert_array_equal(obj["uv_values"][layer], uv)
        # lashes still without jawOpen, also after a DT (whose offsets there are float noise, 8e-16)
        assert sorted(obj["keys"]) == sorted(was["keys"])
        np.testing.assert_allclose(obj["rest"], was["rest"], atol=F32)
    _assert_scene_is_rig_split(out, after)


def _textured(folder) -> None:
    """Every material of the scene gets one image texture (``folder/skin.png``) on its base colour."""
    img = bpy.data.images.new("skin", 8, 8)
    img.pixels.foreach_set(np.linspace(0, 1, 8 * 8 * 4, dtype=np.float32))
    img.filepath_raw, img.file_format = str(folder / "skin.png"), "PNG"
    img.save()
    for mat in bpy.data.materials:
        mat.use_nodes = True
        tex = mat.node_tree.nodes.new("ShaderNodeTexImage")
        tex.image = img
        mat.node_tree.links.new(tex.outputs["Color"], mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"])


@needs_bpy
def test_blender_gltf_separate_written_into_another_folder(tmp_path):
    """Blender's *glTF Separate* export (``.gltf`` + ``.bin`` + ``textures/``), written by ctjax into
    another folder, re-imports in Blender as the same scene, its texture found."""
    build_head(bpy, **VARIANTS["parented"])
    _textured(tmp_path)
    src = tmp_path / "head.gltf"
    bpy.ops.export_scene.gltf(filepath=str(src), export_format="GLTF_SEPARATE", export_morph=True,
                              export_texture_dir="textures")
    before = _import_gltf(src)
    pixels = np.array(bpy.data.images["skin"].pixels[:])
    rig = load_rig(src)
    out = _transfer(rig, dt=False)
    (tmp_path / "out").mkdir()
    dst = save_rig(out, tmp_path / "out" / "rough.gltf")
    assert sorted(p.name for p in dst.parent.iterdir()) == ["rough.bin", "rough.gltf", "textures"]
    after = _import_gltf(dst)
    assert set(after) == set(before)
    for name, obj in after.items():
        was = before[name]
        np.testing.assert_allclose(obj["matrix"], was["matrix"], atol=F32)
        assert (obj["parent"], obj["materials"], sorted(obj["keys"])) == \
            (was["parent"], was["materials"], sorted(was["keys"]))
        for layer, uv in was["uv_values"].items():
            np.testing.assert_array_equal(obj["uv_values"][layer], uv)
    image = bpy.data.images["skin"]
    assert tuple(image.size) == (8, 8) and np.array_equal(np.array(image.pixels[:]), pixels)  # the texture found
    _assert_scene_is_rig_split(out, after)


@needs_bpy
@pytest.mark.slow  # one JAX compile of the DT (~5 s of CPU)
def test_blender_dt_round_trips(tmp_path):
    """The same round trips with a real Deformation Transfer as the ctjax step, on the parented head."""
    for kind in ("fbx", "blend", "gltf"):
        (tmp_path / kind).mkdir()
    test_blender_scene_round_trip(tmp_path / "fbx", "fbx", "parented", dt=True)
    test_blender_scene_round_trip(tmp_path / "blend", "blend", "parented", dt=True)
    test_blender_gltf_round_trip(tmp_path / "gltf", "parented", dt=True)


@needs_bpy
@pytest.mark.slow  # a DT through the CLI (its own JAX compile)
def test_cli_dt_from_fbx_onto_a_blend_character(tmp_path, capfd):
    """``ctjax dt human.fbx character.blend -o out.blend``: the character (the same objects, no keys,
    another shape) gets the human's keys; its objects, transforms and materials stay; Blender's own
    chatter stays out of the terminal."""
    from ctjax._cli.main import main

    build_head(bpy, uvs=True, parented=True)
    _write_scene(tmp_path / "human.fbx", "fbx")
    for obj in bpy.context.scene.objects:
        obj.shape_key_clear()
        for v in obj.data.vertices:
            v.co.x *= 1.2
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "character.blend"))
    before = scene_state(bpy)
    capfd.readouterr()
    assert main(["dt", str(tmp_path / "human.fbx"), str(tmp_path / "character.blend"),
                 "-o", str(tmp_path / "out.blend")]) == 0
    printed = capfd.readouterr()
    assert "wrote" in printed.err + printed.out and "FBX" not in printed.out + printed.err
    after = _read_scene(tmp_path / "out.blend", "blend")
    assert set(after) == set(before)
    for name, obj in after.items():
        assert sorted(obj["keys"]) == sorted(set(KEYS) - ({"jawOpen"} if name == "lashes" else set()))
        np.testing.assert_allclose(obj["matrix"], before[name]["matrix"], atol=F32)
        np.testing.assert_allclose(obj["rest"], before[name]["rest"], atol=F32)
        assert (obj["parent"], obj["materials"]) == (before[name]["parent"], before[name]["materials"])
    out = load_rig(tmp_path / "out.blend")
    assert np.abs(out.deltas).max() > 0.05  # the keys moved the character


# ------------------------------------------------------------------------------------------
# One mesh exported twice: the source with keys, the character reshaped without keys


#: The character: the head scaled per axis (another shape; the same mesh).
STRETCH = (1.2, 0.95, 1.1)


def _arrays(stretch=(1.0, 1.0, 1.0)):
    """The head with lids as built (:func:`_blender.head_arrays`), all objects in one mesh, glTF's
    Y-up: rest ``(V, 3)``, keys ``{name: (V, 3)}`` (zero on objects without the key), triangles, and
    each object's first vertex."""
    parts = head_arrays(lids=True, triangles=True, stretch=stretch)
    starts, rest, tris = {}, [], []
    for name, (verts, faces, _) in parts.items():
        starts[name] = sum(len(r) for r in rest)
        tris.append(np.asarray(faces) + starts[name])
        rest.append(verts)
    rest = np.concatenate(rest)
    keys = {k: np.concatenate([p[2].get(k, np.zeros_like(p[0])) for p in parts.values()]) for k in KEYS}
    poses = {k: (rest + d) @ Z_UP_TO_Y_UP.T for k, d in keys.items()}
    return rest @ Z_UP_TO_Y_UP.T, poses, np.concatenate(tris), starts


def _corner_keys(state, starts, names):
    """A re-imported scene's keys per triangle corner, in the arrays' vertex ids: ``{key: (V, 3)}``
    filled at every vertex some corner uses (Blender's faces are the file's triangles, in order)."""
    parts = head_arrays(lids=True, triangles=True)
    n = sum(len(p[0]) for p in parts.values())
    out = {k: np.full((n, 3), np.nan) for k in ("rest", *names)}
    for name, (_, faces, _) in parts.items():
        obj = state[name]
        assert len(obj["faces"]) == len(faces), name
        blender = np.asarray(obj["faces"])  # (T, 3) Blender vertex ids
        ours = np.asarray(faces) + starts[name]
        for k in out:
            x = obj["rest"] if k == "rest" else obj["keys"].get(k, obj["rest"])
            out[k][ours.ravel()] = (x @ Z_UP_TO_Y_UP.T)[blender.ravel()]
    return out


def _export_pair(tmp_path, **variant):
    """``src.glb`` (the head with lids, keys) and ``char.glb`` (reshaped, no keys), Blender's exporter."""
    build_head(bpy, lids=True, triangles=True, **variant)
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "src.glb"), export_format="GLB", export_morph=True)
    build_head(bpy, lids=True, triangles=True, stretch=STRETCH, keys=False, **variant)
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "char.glb"), export_format="GLB")
    return tmp_path / "src.glb", tmp_path / "char.glb"


@needs_bpy
@pytest.mark.parametrize("variant", ["smooth", "flat_uvs"])
def test_one_mesh_exported_twice_matches_itself(tmp_path, variant, capsys):
    """Alone, each file welds the lids' rims otherwise (the source's blink opens them, the character
    has no keys); matched, both are the mesh Blender was given, and ``ctjax info`` says so."""
    from ctjax._rigs.match import match_rigs

    src_path, char_path = _export_pair(tmp_path, **VARIANTS[variant])
    src, char = load_rig(src_path), load_rig(char_path)
    built = {name: len(p[0]) for name, p in head_arrays(lids=True).items()}
    assert {p: len(src.part_vertices(p)) for p in src.parts} == built
    assert len(char.part_vertices("eyes")) == built["eyes"] - 2 * 6  # alone it welds the rims to the eyes
    match = match_rigs(char, src)
    assert match is not None and match.welded == (12, 0)
    assert {p: len(match.first.part_vertices(p)) for p in match.first.parts} == built
    np.testing.assert_array_equal(match.first.triangles, match.second.triangles)
    from ctjax._cli.main import main

    capsys.readouterr()
    assert main(["info", str(char_path), str(src_path)]) == 0
    assert f"{src_path} matches {char_path}: one mesh, welded jointly" in capsys.readouterr().out


@needs_bpy
@pytest.mark.slow  # two CLI runs (a DT and a fit: their JAX compiles), three Blender round trips
@pytest.mark.parametrize("variant", ["smooth", "flat_uvs"])
def test_dt_and_transfer_of_one_mesh_exported_twice_equal_the_api_on_the_arrays(tmp_path, variant):
    """``ctjax dt src.glb char.glb``, re-imported into Blender, is the library's DT of the arrays
    Blender was given; then ``ctjax transfer`` with sculpts re-exported from Blender is the
    library's Character Transfer of those arrays."""
    from ctjax import CharacterTransfer
    from ctjax._cli.main import main

    src_path, char_path = _export_pair(tmp_path, **VARIANTS[variant])
    rest, poses, tris, starts = _arrays()
    char_rest = _arrays(STRETCH)[0]
    want = np.asarray(deformation_transfer(rest, np.stack([poses[k] for k in KEYS]), char_rest, tris))
    assert main(["-q", "dt", str(src_path), str(char_path), "-o", str(tmp_path / "rough.glb")]) == 0
    rough = _corner_keys(_import_gltf(tmp_path / "rough.glb"), starts, KEYS)
    np.testing.assert_allclose(rough["rest"], char_rest, atol=F32)  # the corners are the arrays' vertices
    for j, key in enumerate(KEYS):
        np.testing.assert_allclose(rough[key], want[j], atol=F32, err_msg=key)  # float32 files: measured 1.3e-7

    # sculpts: jawOpen and smile made 1.3x stronger in Blender, exported alone without blink
    for obj in bpy.context.scene.objects:
        if obj.type != "MESH" or obj.data.shape_keys is None:
            continue
        blocks = obj.data.shape_keys.key_blocks
        base = np.array([v.co[:] for v in obj.data.shape_keys.reference_key.data])
        for kb in list(blocks):
            if kb.name == "blink":
                obj.shape_key_remove(kb)
            elif kb.name in ("jawOpen", "smile"):
                co = np.array([v.co[:] for v in kb.data])
                kb.data.foreach_set("co", (base + 1.3 * (co - base)).astype(np.float32).ravel())
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "sculpts.glb"), export_format="GLB", export_morph=True)
    assert main(["-q", "transfer", str(tmp_path / "rough.glb"), "--fine", str(tmp_path / "sculpts.glb"),
                 "-o", str(tmp_path / "rig.glb"), "--method", "paper", "--regions", "single"]) == 0
    train = ["jawOpen", "smile"]
    fine = np.stack([char_rest + 1.3 * (want[KEYS.index(k)] - char_rest) for k in train])
    model = CharacterTransfer.fit(char_rest, tris, want[[KEYS.index(k) for k in train]], fine, regions="single",
                                  method="paper")
    blink = np.asarray(model.transfer(want[KEYS.index("blink")][None]))[0]
    rig = _corner_keys(_import_gltf(tmp_path / "rig.glb"), starts, KEYS)
    np.testing.assert_allclose(rig["blink"], blink, atol=F32)
    for j, key in enumerate(train):
        np.testing.assert_allclose(rig[key], fine[j], atol=F32, err_msg=key)  # the artist's sculpts kept


@needs_bpy
@pytest.mark.slow  # a DT through the CLI (its JAX compile)
def test_dt_onto_a_renumbered_obj_export_equals_the_api(tmp_path, capfd):
    """The character's vertices and faces put in a random order in Blender and written as OBJ (another
    exporter, another order): ``ctjax dt`` says it renumbered, and gives the library's DT of the arrays."""
    from scipy.spatial import cKDTree

    from ctjax._cli.main import main

    build_head(bpy, triangles=True)
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "src.glb"), export_format="GLB", export_morph=True)
    build_head(bpy, triangles=True, stretch=STRETCH, keys=False)
    shuffle_scene(bpy)
    bpy.ops.wm.obj_export(filepath=str(tmp_path / "char.obj"), export_materials=False, export_uv=False,
                          export_normals=False)
    capfd.readouterr()
    assert main(["dt", str(tmp_path / "src.glb"), str(tmp_path / "char.obj"), "-o", str(tmp_path / "rough.npz")]) == 0
    assert "renumbered" in capfd.readouterr().err
    out = load_rig(tmp_path / "rough.npz")
    parts = head_arrays(triangles=True)
    rest = np.concatenate([p[0] for p in parts.values()])
    tris = np.concatenate([np.asarray(p[1]) + sum(len(q[0]) for q in list(parts.values())[:i])
                           for i, p in enumerate(parts.values())])
    keys = np.stack([rest + np.concatenate([p[2].get(k, np.zeros_like(p[0])) for p in parts.values()]) for k in KEYS])
    char = rest * np.asarray(STRETCH)
    want = np.asarray(deformation_transfer(rest @ Z_UP_TO_Y_UP.T, keys @ Z_UP_TO_Y_UP.T, char @ Z_UP_TO_Y_UP.T, tris))
    dist, near = cKDTree(out.rest).query(char @ Z_UP_TO_Y_UP.T)  # the test's oracle: positions are distinct here
    assert dist.max() < F32 and len(set(near.tolist())) == len(rest)
    for j, key in enumerate(KEYS):
        np.testing.assert_allclose(out[key][near], want[j], atol=5e-6, err_msg=key)  # OBJ's 6 decimals: 5.9e-7


ICT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict_facekit" / "ict_head.npz"


@needs_bpy
@pytest.mark.slow  # the ICT head (26,719 vertices) built and exported three times, and a DT of it through the CLI
@pytest.mark.skipif(not ICT.exists(), reason="needs ../shared/data/ict_facekit/ict_head.npz")
def test_ict_head_exported_twice_matches_and_dt_runs(tmp_path, capfd):
    """The ICT head built in Blender as four objects and exported with keys, without keys, and as
    another identity without keys: each pair is one mesh (alone they weld 26,700, 26,698 and 26,673
    vertices), and ``ctjax dt`` onto the other identity gives ICT's own expression there (its
    expressions do not depend on identity) within DT's error."""
    from _blender import build_ict_head

    from ctjax._cli.main import main

    d = np.load(ICT)
    names = [str(n) for n in d["expression_names"]]
    neutral = d["neutral"].astype(np.float64)
    keys = {k: d["expression_deltas"][names.index(k)].astype(np.float64) for k in ("jawOpen", "mouthSmile_L")}
    identity = {0: 1.5, 1: -1.0, 2: 0.8, 3: 0.5, 4: 1.0, 5: -2.0, 6: 0.5, 7: 1.0}
    char = (neutral + sum(w * d["identity_deltas"][k].astype(np.float64) for k, w in identity.items())) * 1.08
    for name, rest, with_keys in (("src", neutral, keys), ("nokeys", neutral, {}), ("char", char, {})):
        build_ict_head(bpy, d, rest, with_keys)
        bpy.ops.export_scene.gltf(filepath=str(tmp_path / f"{name}.glb"), export_format="GLB",
                                  export_morph=bool(with_keys))
    counts = [load_rig(tmp_path / f"{n}.glb").n_vertices for n in ("src", "nokeys", "char")]
    assert counts[0] != counts[1] != counts[2]  # alone, each file welds otherwise
    capfd.readouterr()
    for other in ("nokeys", "char"):
        assert main(["info", str(tmp_path / "src.glb"), str(tmp_path / f"{other}.glb")]) == 0
        assert "matches" in capfd.readouterr().out.splitlines()[-1]
    assert main(["-q", "dt", str(tmp_path / "src.glb"), str(tmp_path / "char.glb"),
                 "-o", str(tmp_path / "out.glb")]) == 0
    out = load_rig(tmp_path / "out.glb")
    from scipy.spatial import cKDTree

    world = (char + [0.0, 1.0, 2.0]) @ Z_UP_TO_Y_UP.T
    dist, near = cKDTree(out.rest).query(world)
    assert dist.max() < 1e-4  # cm: float32 on a 40 cm head
    face = d["vertex_part"] == [str(p) for p in d["part_names"]].index("face")
    for key, delta in keys.items():
        got = out[key][near] - out.rest[near]
        err = np.sqrt(((got - delta @ Z_UP_TO_Y_UP.T)[face] ** 2).sum(1).mean())
        motion = np.sqrt((delta[face] ** 2).sum(1).mean())
        assert err < 0.1 * motion, key  # DT's own error on another identity (measured below 0.05)
