"""One mesh in two files matches: a joint weld of two exports, objects reordered, quads split along the
other diagonal, vertices renumbered, renumbered and welded otherwise at once; and a real mismatch named
object by object."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ctjax import Rig
from ctjax._cli.main import main as cli
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.match import match_rigs, mismatch_message, renumbering

sys.path.insert(0, str(Path(__file__).parent))
from _blender import sphere
from test_gltf import Scene, grid, soup

# ------------------------------------------------------------------------------------------
# A lid over an eye: one object, two sheets whose vertices touch without being shared


def lid_and_eye():
    """Two 4x4 grids in one object: the 'eye' sheet's first row lies exactly on the 'lid' sheet's
    last row, as separate vertices (coincident but not shared). Returns ``(verts, tris, lid, seam)``:
    ``(32, 3)``, ``(36, 3)``, the lid's vertex ids and the pairs ``(lid vertex, eye vertex)`` that
    coincide."""
    lv, lt = grid(4, 0)
    ev, et = grid(4, 1)
    ev = ev + [3.0, 0, 0]  # its first row (i = 0, x = 3) on the lid's last row (i = 3, x = 3)
    ev[:4, 2] = lv[12:, 2]
    verts = np.vstack([lv, ev])
    tris = np.vstack([lt, et + 16])
    return verts, tris, np.arange(16), np.stack([np.arange(12, 16), np.arange(16, 20)], 1)


def blink(verts: np.ndarray) -> np.ndarray:
    """A key that lowers the eye sheet only: the touching rows move apart."""
    d = np.zeros_like(verts)
    d[16:, 2] = -0.2 * (1 + verts[16:, 1])
    return d


def export(path: Path, verts, tris, keys=None, flat=False) -> Path:
    """The mesh as an exporter writes it: indexed (smooth) or one vertex per corner (flat shading)."""
    names = list(keys or {})
    deltas = [keys[n] for n in names]
    if flat:
        deltas = [d[tris.ravel()] for d in deltas]
        verts, tris = soup(verts, tris)
    s = Scene()
    s.node(name="eyes", mesh=s.mesh([s.prim(verts, tris, deltas)], names or None, name="EyesMesh"))
    return s.save(path)


def first_seen(tris: np.ndarray) -> np.ndarray:
    """Vertex ids in the order of their first corner: a welded flat file's vertex order."""
    flat = tris.ravel()
    return flat[np.sort(np.unique(flat, return_index=True)[1])]


@pytest.mark.parametrize("flat", [False, True])
def test_one_mesh_exported_twice_welds_jointly(tmp_path, flat):
    """The source (a key opens the seam) keeps the touching vertices apart; the character without
    keys would weld them, and another identity makes one more pair coincide. Matched, both rigs are
    the mesh as it was built: 32 vertices, its own triangles, each file's positions."""
    verts, tris, _, seam = lid_and_eye()
    char = verts * [1.1, 0.9, 1.2]
    char[0] = char[20]  # another shape puts a lid vertex on an eye vertex
    src_path = export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)}, flat=flat)
    char_path = export(tmp_path / "char.glb", char, tris, flat=flat)
    src, tgt = load_rig(src_path), load_rig(char_path)
    assert (src.n_vertices, tgt.n_vertices) == (32, 27)  # alone: the character welds 4 seam pairs and 1 more
    match = match_rigs(tgt, src)
    assert match is not None and match.how == "welded" and match.welded == (5, 0)
    order = first_seen(tris) if flat else np.arange(32)  # by first file vertex: the corners of a flat file
    np.testing.assert_array_equal(match.first.triangles, np.argsort(order)[tris])  # the built triangles
    np.testing.assert_array_equal(match.second.triangles, match.first.triangles)
    np.testing.assert_allclose(match.first.rest, char[order], atol=1e-6)  # float32 files
    np.testing.assert_allclose(match.second.rest, verts[order], atol=1e-6)
    np.testing.assert_allclose(match.second["blink"], (verts + blink(verts))[order], atol=1e-6)
    written = match.first.layout.parts[0].to_rig  # the writer expands the joint weld again
    assert written.shape == ((len(tris) * 3,) if flat else (32,)) and written.max() == 31
    assert "welded jointly" in match.describe("char.glb", "src.glb")


def test_a_weld_that_one_file_cannot_split_is_refused(tmp_path):
    """Where the second file shares a vertex between the two sheets, the first cannot split it: not
    one mesh up to welding, and no renumbering either: the mismatch is said."""
    verts, tris, _, seam = lid_and_eye()
    shared = tris.copy()
    shared[np.isin(shared, seam[:, 1])] = seam[np.searchsorted(seam[:, 1], shared[np.isin(shared, seam[:, 1])]), 0]
    src = load_rig(export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)}))
    other = load_rig(export(tmp_path / "other.glb", verts, shared, {"blink": blink(verts)}))
    assert match_rigs(other, src) is None


def test_quads_split_along_the_other_diagonal(tmp_path):
    """Another identity makes an exporter split two quads the other way: the same vertices, the
    first file's split used for both."""
    verts, tris, _, _ = lid_and_eye()
    other = tris.copy()
    for t in (0, 20):  # quads (a, b, c), (a, c, d) -> (a, b, d), (b, c, d)
        a, b, c = tris[t]
        d = tris[t + 1][2]
        other[t], other[t + 1] = (a, b, d), (b, c, d)
    src = load_rig(export(tmp_path / "src.glb", verts, other, {"blink": blink(verts)}))
    char = load_rig(export(tmp_path / "char.glb", verts * 1.1, tris))
    match = match_rigs(char, src)
    assert match is not None and match.retriangulated == 4
    np.testing.assert_array_equal(match.second.triangles, match.first.triangles)
    np.testing.assert_allclose(match.second.rest, src.rest[:32], atol=0)  # the vertices themselves unchanged
    assert "2 quad(s) split along the other diagonal" in match.describe("char.glb", "src.glb")


# ------------------------------------------------------------------------------------------
# Renumbered exports


def head_rig(scale: float = 1.0) -> Rig:
    """Three objects: a bumpy grid 'face', and two identical spheres 'eye_l' and 'eye_r' (meshes
    with symmetries: a sphere turns into itself), with two shapes."""
    fv, ft = grid(5, 3)
    ev, ef = sphere(3, 6, 0.4)
    ev = np.asarray(ev)
    et = np.array([[f[0], f[k], f[k + 1]] for f in ef for k in range(1, len(f) - 1)])
    verts = np.vstack([fv, ev + [1.0, 1.0, 1.0], ev + [3.0, 1.0, 1.0]]) * scale
    tris = np.vstack([ft, et + 25, et + 25 + len(ev)])
    part = np.repeat([0, 1, 2], [25, len(ev), len(ev)])
    rng = np.random.default_rng(0)
    shapes = verts[None] + rng.normal(scale=0.05, size=(2, len(verts), 3))
    return Rig(verts, tris, ("jawOpen", "blink"), shapes, parts=("face", "eye_l", "eye_r"), vertex_part=part)


def renumber(rig: Rig, seed: int = 1, objects=(2, 0, 1)):
    """``rig`` as another tool writes it: objects in another order, vertices permuted within them,
    triangles shuffled, each triangle's corners rotated. Returns it and ``inv``: old vertex ``v`` is
    its vertex ``inv[v]``."""
    rng = np.random.default_rng(seed)
    perm = np.concatenate([rng.permutation(np.flatnonzero(rig.vertex_part == k)) for k in objects])
    inv = np.argsort(perm)
    tris = inv[rig.triangles][rng.permutation(len(rig.triangles))]
    tris = np.stack([np.roll(t, r) for t, r in zip(tris, rng.integers(0, 3, len(tris)))])
    parts = tuple(rig.parts[k] for k in objects)
    labels = np.repeat(np.arange(len(objects)), [int((rig.vertex_part == k).sum()) for k in objects])
    return Rig(rig.rest[perm], tris, rig.names, rig.shapes[:, perm], parts=parts, vertex_part=labels), inv


def test_renumbered_export_is_matched_exactly():
    a = head_rig()
    b, inv = renumber(head_rig(scale=1.1))  # another shape too: nothing is matched by position
    order = renumbering(a, b.select_parts(a.parts)[0])
    assert order is not None
    match = match_rigs(a, b)
    assert match is not None and match.how == "renumbered"
    back = b.select_parts(a.parts)[1]  # b's vertices in a's object order
    np.testing.assert_array_equal(back[match.order], inv)  # a's vertex v is b's vertex inv[v]: exactly
    np.testing.assert_array_equal(match.second.triangles, a.triangles)
    np.testing.assert_allclose(match.second.rest, a.rest * 1.1, rtol=1e-15)
    np.testing.assert_allclose(match.second.shapes, head_rig(1.1).shapes, rtol=1e-15)
    assert "renumbered" in match.describe("a.npz", "b.npz")


def test_symmetric_parts_are_matched_to_themselves():
    """The two eyes are one mesh twice, and a sphere turns into itself: of the exact matches, the
    one that keeps every vertex at its own place is taken (the rest positions the same here)."""
    a = head_rig()
    b, inv = renumber(a, seed=5, objects=(0, 1, 2))
    match = match_rigs(a, b)
    assert match is not None
    np.testing.assert_array_equal(match.order, inv)
    np.testing.assert_array_equal(match.second.rest, a.rest)


def test_another_mesh_is_not_a_renumbering():
    a = head_rig()
    b, _ = renumber(a)
    flipped = b.triangles.copy()
    # one quad of the face split along its other diagonal: the same counts, other triangles
    t = next(i for i in range(len(flipped) - 1) if b.vertex_part[flipped[i][0]] == b.parts.index("face"))
    tri = np.sort(b.triangles, axis=1)
    share = [j for j in range(len(tri)) if j != t and len(set(tri[j]) & set(tri[t])) == 2
             and b.vertex_part[tri[j][0]] == b.parts.index("face")][0]
    quad = list(dict.fromkeys([*tri[t], *tri[share]]))
    common = sorted(set(tri[t]) & set(tri[share]))
    lone = [v for v in quad if v not in common]
    flipped[t], flipped[share] = [lone[0], lone[1], common[0]], [lone[1], lone[0], common[1]]
    other = Rig(b.rest, flipped, b.names, b.shapes, parts=b.parts, vertex_part=b.vertex_part)
    assert renumbering(a, other.select_parts(a.parts)[0]) is None
    assert match_rigs(a, other) is None
    line = mismatch_message(a, "a.npz", other, "b.npz")
    assert "same vertex and triangle counts" in line and "'face'" in line


def test_mismatch_names_the_object_and_its_counts():
    a = head_rig()
    keep = np.ones(len(a.triangles), bool)
    keep[np.flatnonzero(a.vertex_part[a.triangles[:, 0]] == 1)[0]] = False  # one triangle less on eye_l
    b = Rig(a.rest, a.triangles[keep], a.names, a.shapes, parts=a.parts, vertex_part=a.vertex_part)
    assert match_rigs(a, b) is None
    line = mismatch_message(a, "head.npz", b, "char.npz")
    n_eye = int((a.vertex_part == 1).sum())
    t_eye = int((a.vertex_part[a.triangles[:, 0]] == 1).sum())
    assert f"object 'eye_l' has {n_eye} vertices and {t_eye - 1} triangles in char.npz, {n_eye} and {t_eye} " \
           "in head.npz" in line
    assert "'face', 'eye_r' agree in counts" in line and "\n" not in line


# ------------------------------------------------------------------------------------------
# The command line


def test_info_says_whether_two_files_match(tmp_path, capsys):
    a = head_rig()
    b, _ = renumber(head_rig(1.1))
    save_rig(a, tmp_path / "a.npz")
    save_rig(b, tmp_path / "b.npz")
    assert cli(["info", str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1].startswith(f"{tmp_path / 'b.npz'} matches {tmp_path / 'a.npz'}: one mesh, ")
    assert "renumbered" in out.splitlines()[-1]
    assert cli(["info", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["match"]["matches"] and info["match"]["renumbered"] and len(info["files"]) == 2
    keep = np.arange(len(a.triangles)) != 0
    save_rig(Rig(a.rest, a.triangles[keep], parts=a.parts, vertex_part=a.vertex_part), tmp_path / "c.npz")
    assert cli(["info", str(tmp_path / "a.npz"), str(tmp_path / "c.npz")]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "is not the same mesh" in last and "object 'face' has 25 vertices and 31 triangles" in last


def test_info_says_two_exports_weld_jointly(tmp_path, capsys):
    verts, tris, _, _ = lid_and_eye()
    src = export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)})
    char = export(tmp_path / "char.glb", verts * 1.1, tris, flat=True)
    assert cli(["info", str(char), str(src), "--json"]) == 0
    match = json.loads(capsys.readouterr().out)["match"]
    assert match["matches"] and match["how"] == "welded" and match["welded"] == [4, 0] and match["vertices"] == 32
    assert match["line"] == (f"{src} matches {char}: one mesh, welded jointly (a vertex pair is welded only where both "
                             f"files weld it: 4 vertices more in {char}, 0 in {src}); 32 vertices")


@pytest.mark.slow  # two JAX compilations of the DT and of the fit
def test_cli_dt_and_transfer_on_renumbered_files(tmp_path):
    """``ctjax dt`` from a renumbered source gives the DT of the arrays; ``ctjax transfer`` with a
    renumbered fine rig keeps its sculpts on the rough rig's vertices."""
    from ctjax import deformation_transfer

    a = head_rig()
    char = head_rig(1.1)
    src, inv = renumber(a)
    save_rig(src, tmp_path / "src.npz")
    save_rig(Rig(char.rest, char.polygons, parts=char.parts, vertex_part=char.vertex_part), tmp_path / "char.npz")
    assert cli(["-q", "dt", str(tmp_path / "src.npz"), str(tmp_path / "char.npz"),
                "-o", str(tmp_path / "rough.npz")]) == 0
    rough = load_rig(tmp_path / "rough.npz")
    want = np.asarray(deformation_transfer(a.rest, a.shapes, char.rest, char.triangles))
    np.testing.assert_allclose(rough.shapes, want, atol=1e-9)
    fine = rough.subset(["jawOpen"])
    fine = fine.with_shapes(fine.names, fine.shapes + 0.01 * (fine.shapes - fine.rest[None]))
    sculpt, inv2 = renumber(fine, seed=3)
    save_rig(sculpt, tmp_path / "fine.npz")
    assert cli(["-q", "transfer", str(tmp_path / "rough.npz"), "--fine", str(tmp_path / "fine.npz"),
                "-o", str(tmp_path / "out.npz"), "--regions", "single", "--method", "paper"]) == 0
    out = load_rig(tmp_path / "out.npz")
    np.testing.assert_allclose(out["jawOpen"], fine["jawOpen"], atol=1e-12)  # the sculpt, on rough's vertices
    assert np.abs(out["blink"] - rough["blink"]).max() > 0  # sculpted from the rough shape


def test_flat_exports_whose_corners_do_not_line_up_are_not_welded_jointly(tmp_path):
    """Two flat-shaded exports with the triangles in another order: corner by corner they pair
    unrelated vertices (a joint weld would be a triangle soup, 3x the vertices: refused), and the
    welded meshes are matched by renumbering instead."""
    from ctjax._rigs.match import joint_weld

    verts, tris, _, _ = lid_and_eye()
    keys = {"blink": blink(verts)}
    a = load_rig(export(tmp_path / "a.glb", verts, tris, keys, flat=True))
    b = load_rig(export(tmp_path / "b.glb", verts * 1.1, np.roll(tris, 5, axis=0), keys, flat=True))
    assert joint_weld(a, b) is None
    match = match_rigs(a, b)
    assert match is not None and match.how == "renumbered"
    np.testing.assert_allclose(match.second.rest, a.rest * 1.1, atol=1e-6)


# ------------------------------------------------------------------------------------------
# Renumbered and welded otherwise


def shuffled(verts, tris, seed: int = 2):
    """The mesh as another tool numbers it: vertices permuted, triangles shuffled, corners rotated.
    Returns ``(verts, tris, perm)``: its vertex ``i`` is vertex ``perm[i]`` of the mesh."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(verts))
    out = np.argsort(perm)[tris][rng.permutation(len(tris))]
    out = np.stack([np.roll(t, r) for t, r in zip(out, rng.integers(0, 3, len(out)))])
    return verts[perm], out, perm


@pytest.mark.parametrize("flat", [False, True])
def test_renumbered_and_welded_otherwise_is_matched(tmp_path, flat):
    """The source keeps the touching rows apart (its key opens them); the character, another shape
    without keys and numbered by another tool, welds them: matched by a joint weld through the
    renumbering, each vertex of the character on the same vertex of the mesh as the source's."""
    verts, tris, _, _ = lid_and_eye()
    char_verts, char_tris, perm = shuffled(verts * [1.1, 0.9, 1.2], tris)
    src = load_rig(export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)}, flat=flat))
    char = load_rig(export(tmp_path / "char.glb", char_verts, char_tris, flat=flat))
    assert (src.n_vertices, char.n_vertices) == (32, 28)
    match = match_rigs(char, src)
    assert match is not None and match.how == "welded, renumbered" and match.welded == (4, 0)
    assert match.first.n_vertices == 32
    np.testing.assert_array_equal(match.second.triangles, match.first.triangles)
    # the same vertex of the mesh in both: the character's position is the source's, scaled
    np.testing.assert_allclose(match.first.rest, match.second.rest * [1.1, 0.9, 1.2], atol=1e-6)
    moved = match.second["blink"] - match.second.rest
    for v in range(32):  # each matched vertex's key offset is that of the mesh vertex at its position
        k = np.flatnonzero(np.abs(verts - match.second.rest[v]).max(axis=1) < 1e-6)
        assert any(np.abs(blink(verts)[i] - moved[v]).max() < 1e-6 for i in k)
    line = match.describe("char.glb", "src.glb")
    assert "welded jointly" in line and "its vertices renumbered" in line and "\n" not in line
    back = match_rigs(src, char)  # the other way round: the character gains the 4 vertices
    assert back is not None and back.how == "welded, renumbered" and back.welded == (0, 4)


def test_renumbered_obj_against_a_glb_that_welds_more(tmp_path):
    """An OBJ keeps every vertex of the mesh (its reader welds nothing); a glb without keys welds the
    touching rows: the glb's vertices are split to the OBJ's, matched through the renumbering."""
    verts, tris, _, _ = lid_and_eye()
    obj_verts, obj_tris, perm = shuffled(verts * 1.1, tris, seed=4)
    save_rig(Rig(obj_verts, obj_tris), tmp_path / "char.obj")
    char = load_rig(tmp_path / "char.obj")
    glb = load_rig(export(tmp_path / "head.glb", verts, tris))
    assert (char.n_vertices, glb.n_vertices) == (32, 28)
    match = match_rigs(char, glb)
    assert match is not None and match.how == "welded, renumbered" and match.welded == (0, 4)
    np.testing.assert_array_equal(match.first.rest, char.rest)  # the OBJ itself, never split
    np.testing.assert_allclose(match.second.rest, obj_verts / 1.1, atol=1e-6)  # each vertex on its own


def test_renumbered_and_welded_otherwise_but_another_mesh_is_refused(tmp_path):
    """One triangle less in the renumbered character: not matched, the object's counts said."""
    verts, tris, _, _ = lid_and_eye()
    char_verts, char_tris, _ = shuffled(verts * 1.1, tris)
    src = load_rig(export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)}))
    char = load_rig(export(tmp_path / "char.glb", char_verts, char_tris[1:]))
    assert match_rigs(char, src) is None
    line = mismatch_message(char, "char.glb", src, "src.glb")
    assert "object 'eyes' has 32 vertices and 36 triangles in src.glb, 28 and 35 in char.glb" in line


def test_info_and_dt_on_a_renumbered_pair_welded_otherwise(tmp_path, capsys):
    """``ctjax info`` says both in one line; ``ctjax dt`` gives the DT of the mesh's arrays."""
    from ctjax import deformation_transfer

    verts, tris, _, _ = lid_and_eye()
    char_verts, char_tris, perm = shuffled(verts * [1.1, 0.9, 1.2], tris)
    src = export(tmp_path / "src.glb", verts, tris, {"blink": blink(verts)})
    char = export(tmp_path / "char.glb", char_verts, char_tris)
    assert cli(["info", str(char), str(src), "--json"]) == 0
    match = json.loads(capsys.readouterr().out)["match"]
    assert match["matches"] and match["how"] == "welded, renumbered" and match["renumbered"]
    assert match["line"] == (f"{src} matches {char}: one mesh, welded jointly (a vertex pair is welded only where both "
                             f"files weld it: 4 vertices more in {char}, 0 in {src}); its vertices renumbered to "
                             f"those of {char} (the same triangles, numbered in another order); 32 vertices")
    assert cli(["-q", "dt", str(src), str(char), "-o", str(tmp_path / "out.glb")]) == 0
    out = load_rig(tmp_path / "out.glb")
    # the arrays in the character's numbering: its vertex i is the mesh's vertex perm[i]
    want = np.asarray(deformation_transfer(verts[perm], (verts + blink(verts))[perm][None], char_verts, char_tris))
    assert out.n_vertices == 32
    np.testing.assert_allclose(out.rest, char_verts, atol=1e-6)  # the character's file, in its own order
    np.testing.assert_allclose(out["blink"], want[0], atol=1e-5)  # float32 files


def test_identical_strands_are_matched_to_themselves_on_a_reshaped_character():
    """Two strands of one mesh side by side in one object (lashes), on a character scaled by 1.15:
    each strand lies nearer the other strand's place than its own, yet the affine map of the face
    (matched first) brings the head onto the character, and each strand is matched to itself."""
    fv, ft = grid(6, 3)
    sv, st = grid(3, 7)
    sv = 0.2 * sv
    verts = np.vstack([fv, sv + [-3.0, 1.0, 0.0], sv + [-2.3, 1.0, 0.0]])
    tris = np.vstack([ft, st + 36, st + 45])
    part = np.repeat([0, 1], [36, 18])
    a = Rig(verts, tris, parts=("face", "lashes"), vertex_part=part)
    b, inv = renumber(Rig(verts * 1.15, tris, parts=("face", "lashes"), vertex_part=part), seed=6, objects=(1, 0))
    near = np.abs(verts[36:45] - 1.15 * verts[45:]).max() < np.abs(verts[36:45] - 1.15 * verts[36:45]).max()
    assert near  # by position alone, the first strand would go to the second
    match = match_rigs(a, b)
    assert match is not None and match.how == "renumbered"
    np.testing.assert_array_equal(b.select_parts(a.parts)[1][match.order], inv)
    np.testing.assert_allclose(match.second.rest, verts * 1.15, rtol=1e-15)


def two_objects(path: Path, objects: dict, keys: bool) -> Path:
    """A file of several objects ``name -> (verts, tris, key offsets)``, with or without the key."""
    s = Scene()
    for name, (verts, tris, key) in objects.items():
        deltas = [key] if keys else []
        s.node(name=name, mesh=s.mesh([s.prim(verts, tris, deltas)], ["blink"] if keys else None, name=name))
    return s.save(path)


@pytest.mark.slow  # a JAX compilation of the DT (6 s on 2 cores)
def test_dt_on_objects_reordered_renumbered_and_welded_otherwise(tmp_path):
    """The character lists the objects in another order, numbers their vertices otherwise and, without
    keys, welds the touching rows: ``ctjax dt`` works on the shared objects, welds the whole files
    jointly, and gives the API's DT of the matched arrays."""
    from ctjax import deformation_transfer

    verts, tris, _, _ = lid_and_eye()
    fv, ft = grid(4, 5)
    fv = fv + [0.0, 5.0, 0.0]
    scale = np.array([1.1, 0.9, 1.2])
    ev2, et2, _ = shuffled(verts * scale, tris, seed=7)
    fv2, ft2, _ = shuffled(fv * scale, ft, seed=8)
    src = two_objects(tmp_path / "src.glb", {"face": (fv, ft, 0.1 * fv), "eyes": (verts, tris, blink(verts))}, True)
    char = two_objects(tmp_path / "char.glb", {"eyes": (ev2, et2, None), "face": (fv2, ft2, None)}, False)
    assert cli(["-q", "dt", str(src), str(char), "-o", str(tmp_path / "out.glb")]) == 0
    match = match_rigs(load_rig(char), load_rig(src))
    assert match is not None and match.how == "welded, renumbered" and match.welded == (4, 0)
    want = np.asarray(deformation_transfer(match.second.rest, match.second.shapes, match.first.rest,
                                           match.first.triangles))
    out = load_rig(tmp_path / "out.glb")
    assert out.parts == ("eyes", "face") and out.n_vertices == 48
    np.testing.assert_allclose(out.rest, match.first.rest, atol=0)  # the character's vertices, in its order
    np.testing.assert_allclose(out["blink"], want[0], atol=1e-5)  # float32 file


@pytest.mark.parametrize("flat", [False, True])
def test_blender_exports_renumbered_and_welded_otherwise(tmp_path, flat, capsys):
    """The head with lids exported from Blender with keys (the blink opens the lids' rims), and the
    character without keys after Blender's ``sort_elements`` put its vertices and faces in a random
    order (it welds the rims): matched, every object as built, and ``ctjax info`` says so."""
    bpy = pytest.importorskip("bpy")
    from _blender import build_head, head_arrays, shuffle_scene

    build_head(bpy, lids=True, triangles=True, flat=flat)
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "src.glb"), export_format="GLB", export_morph=True)
    build_head(bpy, lids=True, triangles=True, flat=flat, stretch=(1.2, 0.95, 1.1), keys=False)
    shuffle_scene(bpy)
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "char.glb"), export_format="GLB")
    src, char = load_rig(tmp_path / "src.glb"), load_rig(tmp_path / "char.glb")
    built = {name: len(p[0]) for name, p in head_arrays(lids=True).items()}
    assert len(char.part_vertices("eyes")) < built["eyes"]  # alone it welds the rims
    match = match_rigs(char, src)
    assert match is not None and match.how == "welded, renumbered" and match.welded == (12, 0)  # 2 rims of 6
    assert {p: len(match.first.part_vertices(p)) for p in match.first.parts} == built
    np.testing.assert_allclose(match.first.rest, match.second.rest * [1.2, 1.1, 0.95], atol=1e-6)  # glTF's Y-up
    assert cli(["info", str(tmp_path / "char.glb"), str(tmp_path / "src.glb")]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "welded jointly" in line and "its vertices renumbered" in line
