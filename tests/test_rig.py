"""The Rig type: triangulation convention, immutability, helpers and validation."""

import dataclasses

import numpy as np
import pytest

from ctjax._rigs.rig import Rig, RigError, triangulate

# Two quads sharing the edge 1-2, plus a triangle on edge 2-4 and a pentagon on edge 0-3.
REST = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0],
                 [-1, 0, 0], [-1, 1, 0], [-0.5, 2, 0]], dtype=float)
POLYGONS = [[0, 1, 2, 3], [1, 4, 5, 2], [0, 3, 8, 7, 6]]


def _rig(**kw):
    args = dict(rest=REST, polygons=POLYGONS, names=("b", "a"),
                shapes=REST[None] + np.arange(2.0)[:, None, None] + 1.0, source="rig.npz")
    args.update(kw)
    return Rig(**args)


def test_triangulate_fans_from_first_vertex_in_polygon_order():
    polys = np.array([[0, 1, 2, 3, -1], [4, 5, 6, -1, -1], [0, 1, 2, 3, 4]])
    assert triangulate(polys).tolist() == [
        [0, 1, 2], [0, 2, 3],          # quad (a, b, c, d) -> (a, b, c), (a, c, d)
        [4, 5, 6],                     # triangle kept
        [0, 1, 2], [0, 2, 3], [0, 3, 4],  # pentagon: fan from vertex 0
    ]
    assert triangulate(polys).dtype == np.int32


def test_fields_are_normalised_and_read_only():
    src = REST.astype(np.float32)
    rig = _rig(rest=src, landmarks=np.array([3, 5]))
    assert rig.rest.dtype == np.float64 and rig.shapes.dtype == np.float64
    assert rig.polygons.shape == (3, 5) and rig.polygons[0].tolist() == [0, 1, 2, 3, -1]
    assert rig.triangles.tolist() == triangulate(rig.polygons).tolist()
    assert dict(rig.landmarks) == {"0": 3, "1": 5}
    for a in (rig.rest, rig.shapes, rig.polygons, rig.triangles, rig.deltas):
        assert not a.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.names = ("x", "y")  # type: ignore[misc]
    with pytest.raises(TypeError):
        rig.landmarks["0"] = 1  # type: ignore[index]
    src[0, 0] = 99.0  # the rig holds a copy
    assert rig.rest[0, 0] == 0.0


def test_helpers():
    rig = _rig()
    assert len(rig) == 2 and "a" in rig and "z" not in rig
    np.testing.assert_array_equal(rig["a"], REST + 2.0)
    np.testing.assert_array_equal(rig.deltas[0], np.ones_like(REST))
    sub = rig.subset(["a"])
    assert sub.names == ("a",) and np.array_equal(sub["a"], rig["a"])
    new = rig.with_shapes(["x", "y", "z"], np.stack([REST] * 3))
    assert new.names == ("x", "y", "z") and np.array_equal(new.polygons, rig.polygons)
    assert rig.names == ("b", "a")  # unchanged
    with pytest.raises(KeyError, match="'nope'"):
        rig["nope"]
    with pytest.raises(KeyError):
        rig.subset(["a", "nope"])
    assert "N=2" in repr(rig)


def _nan_shape():
    s = np.stack([REST, REST])
    s[1, 4, 2] = np.nan
    return dict(shapes=s)


@pytest.mark.parametrize("kw, message", [
    (_nan_shape(), "shape 'a': non-finite"),
    (dict(rest=np.where(np.arange(9)[:, None] == 2, np.inf, REST)), "rest: non-finite"),
    (dict(names=("a", "a")), "'a' occurs twice"),
    (dict(names=("a", " b")), "surrounding spaces"),
    (dict(names=("a",)), "shapes must have shape"),
    (dict(shapes=np.zeros((2, 8, 3))), "expected shape (9, 3)"),
    (dict(rest=REST[:, :2]), "rest must have shape"),
    (dict(polygons=[[0, 1, 9]]), "indexes vertex 9"),
    (dict(polygons=[[0, 1, 1, 2]]), "repeats vertex 1"),
    (dict(polygons=[[0, 1]]), "face 0 has 2 vertices"),
    (dict(polygons=np.array([[0, 1]])), "polygons must have shape"),
    (dict(polygons=[[0, 1, 2, -1], [0, 1]]), "face 1 has 2 vertices"),
    (dict(polygons=np.array([[0, -1, 1, 2]])), "padding before"),
    (dict(polygons=np.array([[0, -2, 1]])), "negative vertex index"),
    (dict(polygons=np.array([[0.0, 1.0, 2.0]])), "must be integers"),
    (dict(polygons=np.zeros((0, 3), int)), "no faces"),
    (dict(polygons=[[0, 1, 2], [1, 0, 3], [0, 1, 4]]), "edge (0, 1) is shared by 3 faces"),
    (dict(landmarks={"tip": 9}), "landmark 'tip'"),
    (dict(landmarks={"tip": 1.5}), "must be an integer"),
])
def test_validation_names_source_and_problem(kw, message):
    with pytest.raises(RigError) as e:
        _rig(**kw)
    assert str(e.value).startswith("rig.npz: ")
    assert message in str(e.value)
    assert isinstance(e.value, ValueError)


# Parts: vertices 0-3 and 6-8 are the part "left" (quad 0 and the pentagon), 4-5 the part "right".
LABELS = np.array([0, 0, 0, 0, 1, 1, 0, 0, 0])


def test_parts_default_and_validated():
    rig = _rig()
    assert rig.parts == ("mesh",) and rig.vertex_part.dtype == np.int32
    assert rig.vertex_part.tolist() == [0] * len(REST) and not rig.vertex_part.flags.writeable
    parted = _rig(parts=["left", "right"], vertex_part=LABELS)
    assert parted.parts == ("left", "right") and parted.vertex_part.tolist() == LABELS.tolist()
    for kw, match in [(dict(parts=("a", "a"), vertex_part=LABELS), "'a' occurs twice"),
                      (dict(parts=("a", ""), vertex_part=LABELS), "part name ''"),
                      (dict(parts=(), vertex_part=None), "at least one part"),
                      (dict(parts=("a", "b"), vertex_part=LABELS * 2), "vertex 4 has part label 2"),
                      (dict(parts=("a", "b"), vertex_part=LABELS[:-1]), r"vertex_part must be a \(9,\)"),
                      (dict(parts=("a", "b"), vertex_part=LABELS - 1), "vertex 0 has part label -1")]:
        with pytest.raises(RigError, match=match):
            _rig(**kw)


def test_with_shapes_and_subset_keep_parts_and_layout():
    layout = ("opaque", 1)
    rig = _rig(parts=["left", "right"], vertex_part=LABELS, layout=layout)
    for other in (rig.subset(["a"]), rig.with_shapes(["x"], REST[None] + 1.0)):
        assert other.parts == rig.parts and other.layout is layout
        assert np.array_equal(other.vertex_part, LABELS)


def test_select_parts_renumbers_polygons_landmarks_and_inverts():
    rig = _rig(parts=["left", "right"], vertex_part=LABELS, landmarks={"p": 8, "q": 4}, layout="x")
    sub, index = rig.select_parts(["left"])
    assert index.tolist() == [0, 1, 2, 3, 6, 7, 8]
    np.testing.assert_array_equal(sub.rest, REST[index])
    np.testing.assert_array_equal(sub.shapes, rig.shapes[:, index])
    # The quad 1-4-5-2 crosses into "right" and is dropped; the pentagon 0 3 8 7 6 is renumbered.
    assert sub.polygons.tolist() == [[0, 1, 2, 3, -1], [0, 3, 6, 5, 4]]
    assert dict(sub.landmarks) == {"p": 6} and sub.parts == ("left",) and sub.layout is None
    assert sub.vertex_part.tolist() == [0] * 7
    both, b_index = rig.select_parts(["right", "left"])  # the parts in the order asked for
    assert both.parts == ("right", "left") and b_index.tolist() == [4, 5, 0, 1, 2, 3, 6, 7, 8]
    np.testing.assert_array_equal(both.rest, REST[b_index])
    assert both.vertex_part.tolist() == [0, 0] + [1] * 7 and len(both.polygons) == 3
    np.testing.assert_array_equal(b_index[both.polygons[1, :4]], POLYGONS[1])  # the same faces, renumbered
    back = rig.with_shapes_at(sub.names, sub.shapes + 0.5, index)
    np.testing.assert_array_equal(back.shapes[:, index], sub.shapes + 0.5)
    np.testing.assert_array_equal(back.shapes[:, [4, 5]], np.broadcast_to(REST[[4, 5]], (2, 2, 3)))
    assert back.layout == "x" and back.parts == rig.parts
    with pytest.raises(RigError, match="no part named 'eyes'"):
        rig.select_parts(["eyes"])
    with pytest.raises(RigError, match="hold no whole polygon"):
        rig.select_parts(["right"])
