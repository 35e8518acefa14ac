"""USD rigs (UsdSkel blend shapes) through usd-core: ctjax's files open with usd-core's own reader and
pass its validation; files built here with the USD API (two meshes under transforms, sparse
pointIndices, a shape missing on one mesh) read as the rig they describe; malformed files give a
one-line RigError naming the file. Skipped without usd-core (``pip install "ctjax[usd]"``), except
the test of the error that names the extra."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from _blender import key_offsets, sphere, torus
from conftest import mutated_lines, rig_or_one_line_error
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctjax import RigError, load_rig, save_rig
from ctjax._rigs.rig import Rig

try:
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdValidation, Vt
except ImportError:
    Usd = None

needs_usd = pytest.mark.skipif(Usd is None, reason='usd-core not installed (pip install "ctjax[usd]")')

#: USD stores float32 points and offsets: measured at most 5e-8 on these meshes (coordinates up to
#: ~2); 10x that.
F32 = 5e-7


def _two_part_rig():
    hv, hf = sphere()
    mv, mf = torus()
    rest = np.concatenate([hv, mv])
    faces = hf + [[i + len(hv) for i in f] for f in mf]
    shapes = [np.concatenate([hv + key_offsets(k, "head", hv), mv + key_offsets(k, "mouth", mv)])
              for k in ("jawOpen", "smile")]
    return Rig(rest, faces, ["jawOpen", "smile"], np.stack(shapes), parts=("head", "mouth"),
               vertex_part=np.repeat([0, 1], [len(hv), len(mv)]))


def _validation_errors(stage):
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return [f"{e.GetName()}: {e.GetMessage()}" for e in UsdValidation.ValidationContext(validators).Validate(stage)]


def _usd_shapes(stage, mesh_path):
    """name → (pointIndices or None, offsets) of a mesh, read with the UsdSkel API directly."""
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath(mesh_path))
    out = {}
    for name, target in zip(binding.GetBlendShapesAttr().Get(), binding.GetBlendShapeTargetsRel().GetTargets()):
        shape = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
        idx = shape.GetPointIndicesAttr().Get()
        out[str(name)] = (None if idx is None else np.asarray(idx), np.asarray(shape.GetOffsetsAttr().Get()))
    return out


@needs_usd
def test_validation_catches_a_bad_stage():
    """The check below can fail: usd-core's validators flag a blend shape without SkelBindingAPI."""
    stage = Usd.Stage.CreateInMemory()
    mesh = UsdGeom.Mesh.Define(stage, "/m")
    mesh.GetPrim().CreateAttribute("skel:blendShapes", Sdf.ValueTypeNames.TokenArray).Set(["a"])
    assert any("SkelBindingAPI" in e for e in _validation_errors(stage))


@needs_usd
@pytest.mark.parametrize("ext", [".usda", ".usdc", ".usd"])
def test_round_trip_opens_and_validates_in_usd_core(tmp_path, ext):
    rig = _two_part_rig()
    path = save_rig(rig, tmp_path / f"rig{ext}")
    stage = Usd.Stage.Open(str(path))
    assert _validation_errors(stage) == []
    assert [p.GetName() for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)] == ["head", "mouth"]
    for name in rig.parts:
        idx = rig.part_vertices(name)
        shapes = _usd_shapes(stage, f"/Root/{name}")
        assert list(shapes) == list(rig.names)
        for key, (points, offsets) in shapes.items():
            want = rig.deltas[rig.index(key)][idx]
            moved = np.flatnonzero(np.abs(want).max(axis=1) > 0)
            np.testing.assert_array_equal(points, moved)  # sparse: only the points the shape moves
            np.testing.assert_allclose(offsets, want[moved], atol=F32)
    back = load_rig(path)
    assert back.parts == rig.parts and back.names == rig.names
    np.testing.assert_array_equal(back.vertex_part, rig.vertex_part)
    np.testing.assert_array_equal(back.polygons, rig.polygons)
    np.testing.assert_allclose(back.shapes, rig.shapes, atol=F32)


def _api_stage(path):
    """Two meshes under transformed Xforms, written with the USD API: ``face`` with a sparse and a
    dense shape, ``teeth`` with only the sparse one."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    root = UsdSkel.Root.Define(stage, "/Char")
    stage.SetDefaultPrim(root.GetPrim())
    xf = UsdGeom.Xform.Define(stage, "/Char/Head")
    xf.AddTranslateOp().Set(Gf.Vec3d(0.0, 1.5, 0.2))
    xf.AddRotateXYZOp().Set(Gf.Vec3f(20.0, 0.0, 10.0))
    xf.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    meshes = {}
    for name, (verts, faces) in {"face": sphere(), "teeth": torus()}.items():
        mesh = UsdGeom.Mesh.Define(stage, f"/Char/Head/{name}")
        mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(verts.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr().Set([len(f) for f in faces])
        mesh.CreateFaceVertexIndicesAttr().Set([i for f in faces for i in f])
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        keys = ["jawOpen", "smile"] if name == "face" else ["jawOpen"]
        for key in keys:
            shape = UsdSkel.BlendShape.Define(stage, f"/Char/Head/{name}/{key}")
            d = key_offsets(key, "head", verts).astype(np.float32)
            if key == "jawOpen":
                moved = np.flatnonzero(np.abs(d).max(axis=1) > 0)
                shape.CreateOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(d[moved]))
                shape.CreatePointIndicesAttr().Set(Vt.IntArray.FromNumpy(moved.astype(np.int32)))
            else:
                shape.CreateOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(d))
                shape.CreateNormalOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(np.zeros_like(d)))
        binding.CreateBlendShapesAttr().Set(keys)
        binding.CreateBlendShapeTargetsRel().SetTargets([Sdf.Path(f"/Char/Head/{name}/{k}") for k in keys])
        meshes[name] = verts
    stage.GetRootLayer().Save()
    return meshes, np.array(xf.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))


@needs_usd
def test_file_built_with_the_usd_api(tmp_path):
    meshes, m = _api_stage(tmp_path / "char.usda")
    rig = load_rig(tmp_path / "char.usda")
    assert rig.parts == ("face", "teeth") and rig.names == ("jawOpen", "smile")
    for name, verts in meshes.items():
        idx = rig.part_vertices(name)
        world = verts.astype(np.float32) @ m[:3, :3] + m[3, :3]  # USD's row vectors
        np.testing.assert_allclose(rig.rest[idx], world, atol=F32 * 4)
        d = key_offsets("jawOpen", "head", verts).astype(np.float32) @ m[:3, :3]
        np.testing.assert_allclose(rig.deltas[0][idx], d, atol=F32 * 4)
    np.testing.assert_array_equal(rig.deltas[1][rig.part_vertices("teeth")], 0.0)  # no smile on teeth

    out = rig.with_shapes(rig.names, rig.rest + 1.5 * rig.deltas)  # a sculpt: every shape 1.5x
    dst = save_rig(out, tmp_path / "out.usdc")
    stage = Usd.Stage.Open(str(dst))
    assert _validation_errors(stage) == []  # every usd-core validator, as for the input
    head = UsdGeom.Xform(stage.GetPrimAtPath("/Char/Head"))
    np.testing.assert_allclose(np.array(head.ComputeLocalToWorldTransform(Usd.TimeCode.Default())), m)
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert list(_usd_shapes(stage, "/Char/Head/teeth")) == ["jawOpen"]  # smile does not move the teeth
    smile = UsdSkel.BlendShape(stage.GetPrimAtPath("/Char/Head/face/smile"))
    assert not smile.GetNormalOffsetsAttr().HasAuthoredValue()  # the old normals no longer match
    back = load_rig(dst)
    np.testing.assert_allclose(back.shapes, out.shapes, atol=F32 * 4)
    assert (tmp_path / "char.usda").read_text().count("BlendShape") == 3  # the input is untouched


def _malformed(path, how):
    _api_stage(path)
    stage = Usd.Stage.Open(str(path))
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath("/Char/Head/face/jawOpen"))
    if how == "missing offsets":
        shape.GetOffsetsAttr().Clear()
    elif how == "index out of range":
        idx = np.array(shape.GetPointIndicesAttr().Get())
        idx[-1] = 10_000
        shape.GetPointIndicesAttr().Set(Vt.IntArray.FromNumpy(idx))
    elif how == "mismatched counts":
        shape.GetPointIndicesAttr().Set(Vt.IntArray([0, 1]))
    elif how == "mismatched targets":
        UsdSkel.BindingAPI(stage.GetPrimAtPath("/Char/Head/face")).GetBlendShapesAttr().Set(["a", "b", "c"])
    elif how == "nan":
        offsets = np.array(shape.GetOffsetsAttr().Get())
        offsets[0, 1] = np.nan
        shape.GetOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(offsets))
    elif how == "face index out of range":
        UsdGeom.Mesh(stage.GetPrimAtPath("/Char/Head/teeth")).GetFaceVertexIndicesAttr().Set([0, 1, 999])
        UsdGeom.Mesh(stage.GetPrimAtPath("/Char/Head/teeth")).GetFaceVertexCountsAttr().Set([3])
    stage.GetRootLayer().Save()


@needs_usd
@pytest.mark.parametrize("how, message", [
    ("missing offsets", "offsets is missing"),
    ("index out of range", r"pointIndices .*outside \[0, 52\)"),
    ("mismatched counts", "offsets but 2 pointIndices"),
    ("mismatched targets", "lists 3 names but skel:blendShapeTargets 2"),
    ("nan", "non-finite"),
    ("face index out of range", r"point 999 outside \[0, 32\)"),
])
def test_malformed_usd_is_a_one_line_error(tmp_path, how, message):
    path = tmp_path / f"bad_{how.replace(' ', '_')}.usda"
    _malformed(path, how)
    with pytest.raises(RigError, match=message) as e:
        load_rig(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


@needs_usd
def test_write_back_refuses_a_replaced_rest(tmp_path):
    _api_stage(tmp_path / "char.usda")
    rig = load_rig(tmp_path / "char.usda")
    moved = dataclasses.replace(rig, rest=rig.rest * 1.01, shapes=rig.shapes * 1.01)
    with pytest.raises(RigError, match="rest differs from mesh /Char/Head/face"):
        save_rig(moved, tmp_path / "out.usda")
    assert not (tmp_path / "out.usda").exists()


@needs_usd
def test_instanced_mesh_is_an_error(tmp_path):
    meshes, _ = _api_stage(tmp_path / "char.usda")
    stage = Usd.Stage.Open(str(tmp_path / "char.usda"))
    for name in ("A", "B"):
        xf = UsdGeom.Xform.Define(stage, f"/Char/{name}")
        xf.GetPrim().GetReferences().AddInternalReference("/Char/Head")
        xf.GetPrim().SetInstanceable(True)
    stage.GetRootLayer().Save()
    with pytest.raises(RigError, match="inside an instance") as e:
        load_rig(tmp_path / "char.usda")
    assert "\n" not in str(e.value)


@needs_usd
def test_not_usd_is_a_one_line_error(tmp_path):
    path = tmp_path / "junk.usdc"
    path.write_bytes(b"PXR-USDC" + b"\xff" * 64)
    with pytest.raises(RigError, match="junk.usdc") as e:
        load_rig(path)
    assert "\n" not in str(e.value)


def test_without_usd_core_the_error_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pxr", None)
    path = tmp_path / "rig.usda"
    path.write_text("#usda 1.0\n")
    with pytest.raises(RigError, match=r'rig\.usda.*pip install "ctjax\[usd\]"'):
        load_rig(path)



@pytest.fixture(scope="module")
def usda_seed(tmp_path_factory):
    """The fuzz seed: ctjax's .usda of the two-part rig (meshes, blend shapes, pointIndices)."""
    return save_rig(_two_part_rig(), tmp_path_factory.mktemp("seed") / "seed.usda").read_text()


@needs_usd
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_usda_gives_rig_or_one_line_error(tmp_path, usda_seed, data):
    """Lines deleted, duplicated, cut short or swapped in a two-mesh blend-shape .usda: a rig (which
    writes back and reads again) or a one-line RigError naming the file, never another exception."""
    rig = rig_or_one_line_error(tmp_path / "fuzz.usda", mutated_lines(data, usda_seed.splitlines(), max_edits=3))
    if rig is None:
        return
    sculpt = rig.rest + 1.5 * rig.deltas
    out = save_rig(rig.with_shapes(rig.names, sculpt), tmp_path / "out.usda", force=True)
    np.testing.assert_allclose(load_rig(out).shapes, sculpt, atol=F32 * 4)
