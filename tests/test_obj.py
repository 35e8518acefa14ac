"""OBJ with groups: o/g groups become parts; vt, vn, groups and materials survive a round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import mutated_lines, rig_or_one_line_error
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig

# Two objects as Blender writes them: a quad strip "Head" (6 vertices) and a triangle "Mouth" (3),
# UVs and normals on every corner, a material library and smoothing groups.
HEAD = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0.5]])
MOUTH = np.array([[0, -1, 0.25], [1, -1, 0.25], [0.5, -1.5, 0.25]])
BLENDER = """# Blender 4.5
mtllib head.mtl
o Head
{head}
vt 0.0 0.0
vt 1.0 0.0
vt 1.0 1.0
vt 0.0 1.0
vn 0.0 0.0 1.0
s 1
usemtl Skin
f 1/1/1 2/2/1 5/3/1 4/4/1
f 2/1/1 3/2/1 6/3/1 5/4/1
o Mouth
{mouth}
vn 0.0 0.0 1.0
usemtl Lips
f 7/1/2 8/2/2 9/3/2
"""
MTL = b"newmtl Skin\nKd 0.8 0.6 0.5\nnewmtl Lips\nKd 0.7 0.2 0.2\n"


def vlines(x: np.ndarray) -> str:
    return "\n".join(f"v {a!r} {b!r} {c!r}" for a, b, c in x.tolist())


def blender_obj(folder: Path) -> Path:
    folder.mkdir(exist_ok=True)
    (folder / "head.mtl").write_bytes(MTL)
    path = folder / "character.obj"
    path.write_text(BLENDER.format(head=vlines(HEAD), mouth=vlines(MOUTH)))
    return path


def test_objects_become_parts(tmp_path):
    rig = load_rig(blender_obj(tmp_path))
    assert rig.parts == ("Head", "Mouth") and rig.vertex_part.tolist() == [0] * 6 + [1] * 3
    np.testing.assert_array_equal(rig.rest, np.vstack([HEAD, MOUTH]))
    assert rig.polygons.tolist() == [[0, 1, 4, 3], [1, 2, 5, 4], [6, 7, 8, -1]]


def test_groups_interleaved_vertices_sorted_part_by_part(tmp_path):
    """Maya's g groups, a vertex of the second group listed among the first's: parts are contiguous."""
    text = ("g default\nv 0 0 0\nv 1 0 0\nv 9 9 9\nv 0 1 0\ng pCube1\nf 1 2 4\n"
            "g pSphere1\nv 8 8 9\nv 8 9 9\nf 3 5 6\n")
    (tmp_path / "maya.obj").write_text(text)
    rig = load_rig(tmp_path / "maya.obj")
    assert rig.parts == ("pCube1", "pSphere1")  # groups without faces hold no part
    np.testing.assert_array_equal(rig.rest, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [9, 9, 9], [8, 8, 9], [8, 9, 9]])
    assert rig.polygons.tolist() == [[0, 1, 2], [3, 4, 5]] and rig.vertex_part.tolist() == [0, 0, 0, 1, 1, 1]
    save_rig(rig, tmp_path / "again.obj")  # written back in the file's own vertex order and groups
    assert _same_numbers(tmp_path / "again.obj", text)


def _same_numbers(path: Path, text: str) -> bool:
    """The file has the lines of ``text``, its ``v`` lines compared as numbers."""
    def norm(line: str) -> list:
        tok = line.split()
        return [tok[0], *map(float, tok[1:])] if tok and tok[0] == "v" else tok
    return [norm(x) for x in path.read_text().splitlines()] == [norm(x) for x in text.splitlines()]


def test_groups_sharing_vertices_are_one_part(tmp_path):
    (tmp_path / "shared.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\ng a\nf 1 2 3\ng b\nf 2 4 3\n")
    rig = load_rig(tmp_path / "shared.obj")
    assert rig.parts == ("a+b",) and rig.n_vertices == 4


def test_folder_round_trip_keeps_the_files_own_lines_and_materials(tmp_path):
    neutral = load_rig(blender_obj(tmp_path / "in"))
    rng = np.random.default_rng(0)
    shapes = neutral.rest[None] + rng.normal(size=(2, neutral.n_vertices, 3))
    rig = neutral.with_shapes(["jawOpen", "smile"], shapes)
    save_rig(rig, tmp_path / "out")
    src = (tmp_path / "in" / "character.obj").read_text().splitlines()
    for name, x in [("neutral", neutral.rest), ("jawOpen", shapes[0]), ("smile", shapes[1])]:
        out = (tmp_path / "out" / f"{name}.obj").read_text().splitlines()
        assert len(out) == len(src)
        assert [a for a in out if not a.startswith("v ")] == [a for a in src if not a.startswith("v ")]
        vs = np.array([[float(t) for t in a.split()[1:]] for a in out if a.startswith("v ")])
        np.testing.assert_array_equal(vs, x)  # file order == rig order here; repr floats are exact
    assert (tmp_path / "out" / "head.mtl").read_bytes() == MTL
    back = load_rig(tmp_path / "out")
    assert back.parts == rig.parts and back.names == rig.names
    np.testing.assert_array_equal(back.shapes, rig.shapes)
    np.testing.assert_array_equal(back.polygons, rig.polygons)


def test_parts_written_as_objects_from_another_format(tmp_path):
    """A rig with parts but no OBJ layout (here from .npz) is written with one `o` per part."""
    rig = load_rig(blender_obj(tmp_path / "in"))
    rig = Rig(rig.rest, rig.polygons, ("a",), rig.rest[None] + 1.0, parts=rig.parts, vertex_part=rig.vertex_part)
    save_rig(rig, tmp_path / "rig.npz")
    save_rig(load_rig(tmp_path / "rig.npz"), tmp_path / "out")
    text = (tmp_path / "out" / "neutral.obj").read_text()
    assert "o Head\n" in text and "o Mouth\n" in text
    back = load_rig(tmp_path / "out")
    assert back.parts == ("Head", "Mouth") and back.vertex_part.tolist() == rig.vertex_part.tolist()
    np.testing.assert_array_equal(back.shapes, rig.shapes)


@pytest.mark.parametrize("text, problem", [
    ("o A\nv 0 0 0\nv 1 0 0\nf 1 2 3\n", "face indexes vertex 3 but the file has 2 vertices"),
    ("o A\nv 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "line 2: non-finite vertex coordinate"),
    ("o A\nv 0 0 0\nv 1 0 0\nv 0 1\n", "line 4: a vertex needs 3 numbers"),
])
def test_malformed_grouped_obj(tmp_path, text, problem):
    from ctjax._rigs.rig import RigError

    (tmp_path / "bad.obj").write_text(text)
    with pytest.raises(RigError, match=problem) as e:
        load_rig(tmp_path / "bad.obj")
    assert str(e.value).startswith(f"{tmp_path / 'bad.obj'}: ") and "\n" not in str(e.value)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_grouped_obj_gives_rig_or_one_line_error(tmp_path, data):
    """Lines deleted, duplicated or cut short in a Blender-style OBJ with objects, UVs and materials."""
    lines = mutated_lines(data, BLENDER.format(head=vlines(HEAD), mouth=vlines(MOUTH)).splitlines(), max_edits=4)
    rig = rig_or_one_line_error(tmp_path / "fuzz.obj", lines)
    if rig is None:
        return
    out = tmp_path / "out"
    save_rig(rig.with_shapes(["a"], rig.rest[None] + 1.0), out, force=True)
    back = load_rig(out)
    np.testing.assert_array_equal(back.shapes, rig.rest[None] + 1.0)
    assert back.parts == rig.parts
