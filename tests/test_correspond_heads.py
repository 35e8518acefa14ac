"""Whole heads across topologies on small generated heads: markers on the skin only, every other part
finds its counterpart (carried, matched, registered), and DT through the correspondence keeps the
parts as the source moves them.

The head: a bumpy patch (the skin, 13 x 13 vertices) with two eyes (icospheres) and a tooth (a box)
behind it. The character: the same head under a smooth non-linear map ``warp``, with the skin on a
7 x 7 grid, the eyes as UV spheres and the tooth subdivided (no part shares the source's topology).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_mesh, smooth_field
from scipy.spatial import cKDTree

import ctjax
from ctjax._pipelines.correspond import (
    closest_point_on_triangles,
    correspond,
    deformation_transfer_corresponded,
    parts_summary,
)

trimesh = pytest.importorskip("trimesh")

EYES = {"eye_left": np.array([0.45, 0.4]), "eye_right": np.array([-0.45, 0.4])}
TOOTH = np.array([0.0, -0.45])
R_EYE = 0.12


def warp(p):
    """The character's shape: a smooth non-linear map of the source's."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([1.15 * x + 0.03 * y**2, 0.95 * y + 0.02 * x, 1.25 * z + 0.05 * x], 1)


def skin_z(xy):
    return 0.3 * np.exp(-np.sum(xy**2))


def eye_centre(xy):
    return np.array([*xy, skin_z(xy) - 0.16])


def assemble(pieces):
    """``[(name, verts, tris)]`` → one mesh and its per-vertex part names."""
    verts, tris, names, off = [], [], [], 0
    for name, v, t in pieces:
        verts.append(v)
        tris.append(np.asarray(t) + off)
        names += [name] * len(v)
        off += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int64), np.array(names)


def source_head(parts=("eye_left", "eye_right", "tooth")):
    skin, skin_t = grid_mesh(13)
    pieces = [("skin", skin, skin_t)]
    ico = trimesh.creation.icosphere(subdivisions=2, radius=R_EYE)
    for name in parts:
        if name in EYES:
            pieces.append((name, np.asarray(ico.vertices) + eye_centre(EYES[name]), ico.faces))
        elif name == "tooth":
            box = trimesh.creation.box(extents=(0.16, 0.08, 0.08))
            pieces.append((name, np.asarray(box.vertices) + eye_centre(TOOTH) + [0, 0, 0.06], box.faces))
    return assemble(pieces)


def character_head(parts=("eye_right", "tooth", "eye_left"), extra=False):
    """The warped head in another topology; the parts in another order than the source's (so that
    matching by index would swap the eyes); ``extra``: also a part the source lacks (a tongue)."""
    skin, skin_t = grid_mesh(7)
    pieces = [("skin", warp(skin), skin_t)]
    uv = trimesh.creation.uv_sphere(radius=R_EYE, count=[10, 14])
    for name in parts:
        if name in EYES:
            pieces.append((name, warp(np.asarray(uv.vertices) + eye_centre(EYES[name])), uv.faces))
        elif name == "tooth":
            box = trimesh.creation.box(extents=(0.16, 0.08, 0.08))
            v, f = trimesh.remesh.subdivide(box.vertices, box.faces)
            pieces.append((name, warp(np.asarray(v) + eye_centre(TOOTH) + [0, 0, 0.06]), f))
    if extra:
        tongue = trimesh.creation.box(extents=(0.3, 0.06, 0.1))
        pieces.append(("tongue", warp(np.asarray(tongue.vertices) + eye_centre(np.array([0.0, -0.7])) + [0, 0, 0.05]),
                       tongue.faces))
    return assemble(pieces)


def skin_markers():
    """Source skin vertex ``(2i, 2j)`` of the 13-grid is target skin vertex ``(i, j)`` of the 7-grid."""
    ij = [(i, j) for i in (1, 3, 5) for j in (1, 3, 5)]
    return np.array([[2 * i * 13 + 2 * j, i * 7 + j] for i, j in ij])


def surface_distance(points, verts, tris):
    """Distance of each point to the surface (every triangle tried: the parts are small)."""
    q, _ = closest_point_on_triangles(points[:, None], verts[tris][None])
    return np.sqrt(np.min(np.sum((q - points[:, None]) ** 2, -1), 1))


def part(verts, tris, names, name):
    v = np.flatnonzero(names == name)
    local = np.full(len(verts), -1)
    local[v] = np.arange(len(v))
    return v, local[tris[np.isin(tris[:, 0], v)]]


def procrustes(a, b):
    """Rotation taking ``a`` to ``b`` (centred) and the RMS residual over ``a``'s size."""
    ac, bc = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(bc.T @ ac)
    r = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    return r, np.sqrt(np.mean(np.sum((ac @ r.T - bc) ** 2, 1))) / np.linalg.norm(np.ptp(a, 0))


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


@pytest.fixture(scope="module")
def heads():
    src, s_tris, s_names = source_head()
    tgt, t_tris, t_names = character_head()
    return src, s_tris, s_names, tgt, t_tris, t_names


def jacobian(p):
    """``warp``'s Jacobian at ``p`` ``(3,)``."""
    return np.array([[1.15, 0.06 * p[1], 0.0], [0.02, 0.95, 0.0], [0.05, 0.0, 1.25]])


def angle(r):
    """The rotation angle of ``r``, from ``|r − I|`` (``2√2 sin(θ/2)``): well conditioned near 0, where
    the arccos of the trace is not (a trace off by one rounding reads as 1e-8)."""
    return float(2 * np.arcsin(min(np.linalg.norm(r - np.eye(3)) / (2 * np.sqrt(2)), 1.0)))


@pytest.mark.parametrize("named", [True, False])
def test_parts_land_on_their_counterparts(heads, named):
    """Markers on the skin only; the eyes (icospheres onto UV spheres) and the tooth (a box onto a
    subdivided box) land on their counterparts, also without part names (overlap alone), although
    the target lists its parts in another order."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    kw = dict(source_parts=s_names, target_parts=t_names) if named else {}
    c = correspond(src, s_tris, tgt, t_tris, skin_markers(), **kw)
    assert [p["how"] for p in c.stats["parts"]] == ["markers", "overlap", "overlap", "overlap"]
    assert c.stats["dropped"] == [] and c.stats["target_unmatched"] == []
    if named:
        assert {(p["source"], p["target"]) for p in c.stats["parts"]} == {(n, n) for n in ("skin", *EYES, "tooth")}
    for name, tol in (("eye_left", 0.012), ("eye_right", 0.012), ("tooth", 2e-4)):
        sv, _ = part(src, s_tris, s_names, name)
        tv, tt = part(tgt, t_tris, t_names, name)
        got = c.deformed_source[sv]
        assert surface_distance(got, tgt[tv], tt).max() < 1e-3, name  # on the counterpart (seen 2e-5)
        # where the warp puts it (seen: eyes 0.005 and 0.007, a sphere slides on a sphere; tooth 5e-5)
        assert np.abs(got - warp(src[sv])).max() < tol, name
    # every target triangle of a part is paired with source triangles of its counterpart only
    for name in (*EYES, "tooth"):
        t_ids = np.flatnonzero(t_names[t_tris[:, 0]] == name)
        s_of = s_names[s_tris[c.pairs[np.isin(c.pairs[:, 1], t_ids), 0], 0]]
        assert set(s_of) == {name}


def test_dt_keeps_still_eyes_still_and_the_tooth_rigid(heads):
    """A pose that moves the skin, turns and moves the tooth, and leaves the eyes still: the target's
    eyes stay exactly still, the tooth turns by the source's rotation, rigidly, and moves by about
    the warped translation (placed by its attachment and, as it turns against the skin, by its own
    motion)."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    c = correspond(src, s_tris, tgt, t_tris, skin_markers(), source_parts=s_names, target_parts=t_names)
    pose = src.copy()
    skin = s_names == "skin"
    pose[skin] += smooth_field(src[skin], np.random.default_rng(0), 0.05)
    sv, _ = part(src, s_tris, s_names, "tooth")
    rot, centre, d = rotation([1, 0.3, 0], 15), src[sv].mean(0), np.array([0.0, -0.05, 0.02])
    pose[sv] = (src[sv] - centre) @ rot.T + centre + d
    out, _, report = deformation_transfer_corresponded(src, pose[None], tgt, t_tris, c, repair_flips=True,
                                                       return_info=True)
    out = out[0]
    for name in EYES:
        tv, _ = part(tgt, t_tris, t_names, name)
        assert np.abs(out[tv] - tgt[tv]).max() <= 1e-6, name  # seen 2e-13
    tv, _ = part(tgt, t_tris, t_names, "tooth")
    r, residual = procrustes(tgt[tv], out[tv])
    assert residual < 1e-12  # seen 1.5e-15: every target triangle takes the source's rotation
    assert angle(r @ rot.T) < 1e-8
    want = jacobian(centre) @ d
    assert np.linalg.norm(out[tv].mean(0) - tgt[tv].mean(0) - want) < 0.25 * np.linalg.norm(d)  # seen 0.075
    assert report.after.sum() == 0


def test_missing_and_extra_parts():
    """A target without the tooth and with a tongue the source lacks: the tooth is dropped and named,
    no target triangle is paired with it; the tongue takes its attachment's source points and moves
    with the skin it is attached to; the eyes still match and stay still."""
    src, s_tris, s_names = source_head()
    tgt, t_tris, t_names = character_head(parts=("eye_right", "eye_left"), extra=True)
    c = correspond(src, s_tris, tgt, t_tris, skin_markers(), source_parts=s_names, target_parts=t_names)
    assert c.stats["dropped"] == ["tooth"] and c.stats["target_unmatched"] == ["tongue"]
    lines = parts_summary(c)
    assert "dropped (no counterpart in the target): tooth" in lines
    assert "target parts with no source counterpart (moved with their attachment): tongue" in lines
    tooth_tris = np.flatnonzero(s_names[s_tris[:, 0]] == "tooth")
    assert not np.isin(c.pairs[:, 0], tooth_tris).any()
    # DT of a pose moving the lower skin (the tongue's attachment) down and forward, the rest still
    pose = src.copy()
    skin = s_names == "skin"
    y = src[skin, 1]
    pose[skin] += np.clip((-0.2 - y) / 0.4, 0, 1)[:, None] * [0.0, -0.06, 0.03]
    out = deformation_transfer_corresponded(src, pose, tgt, t_tris, c)
    tv, _ = part(tgt, t_tris, t_names, "tongue")
    sk, _ = part(tgt, t_tris, t_names, "skin")
    near = sk[np.unique(cKDTree(tgt[sk]).query(tgt[tv])[1])]
    moved, skin_moved = (out[tv] - tgt[tv]).mean(0), (out[near] - tgt[near]).mean(0)
    assert np.linalg.norm(skin_moved) > 0.03
    assert np.linalg.norm(moved - skin_moved) < 0.2 * np.linalg.norm(skin_moved)
    for name in EYES:
        ev, _ = part(tgt, t_tris, t_names, name)
        assert np.abs(out[ev] - tgt[ev]).max() <= 1e-6


def test_identical_eyes_do_not_swap(heads):
    """Two identical eyes, no part names, listed right-first in the target: the left eye's turn is
    transferred to the target's left eye, and the right one stays exactly still."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    c = correspond(src, s_tris, tgt, t_tris, skin_markers())
    sl, _ = part(src, s_tris, s_names, "eye_left")
    sr, _ = part(src, s_tris, s_names, "eye_right")
    assert np.allclose(src[sl] - src[sl].mean(0), src[sr] - src[sr].mean(0))  # identical parts
    pose = src.copy()
    rot = rotation([0, 1, 0], 10)
    pose[sl] = (src[sl] - src[sl].mean(0)) @ rot.T + src[sl].mean(0)
    out = deformation_transfer_corresponded(src, pose, tgt, t_tris, c)
    tl, _ = part(tgt, t_tris, t_names, "eye_left")
    tr, _ = part(tgt, t_tris, t_names, "eye_right")
    assert np.abs(out[tr] - tgt[tr]).max() <= 1e-6
    r, residual = procrustes(tgt[tl], out[tl])
    assert residual < 1e-9 and abs(angle(r) - np.radians(10)) < 1e-6


def test_markers_on_a_part_are_honoured(heads):
    """Markers on the tooth as well: it is corresponded from them (they land exactly), not matched."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    sv, _ = part(src, s_tris, s_names, "tooth")
    tv, _ = part(tgt, t_tris, t_names, "tooth")
    tooth = np.stack([sv[[0, 1, 2, 4]], tv[[0, 1, 2, 4]]], 1)  # the subdivided box keeps the corners first
    assert np.abs(warp(src[tooth[:, 0]]) - tgt[tooth[:, 1]]).max() < 1e-12
    c = correspond(src, s_tris, tgt, t_tris, np.concatenate([skin_markers(), tooth]), source_parts=s_names,
                   target_parts=t_names)
    assert np.abs(c.deformed_source[tooth[:, 0]] - tgt[tooth[:, 1]]).max() < 1e-9
    how = {p["source"]: p["how"] for p in c.stats["parts"]}
    assert how == {"skin": "markers", "tooth": "markers", "eye_left": "overlap", "eye_right": "overlap"}
    assert np.abs(c.deformed_source[sv] - warp(src[sv])).max() < 1e-3


def test_bad_part_labels(heads):
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    with pytest.raises(ctjax.InputError, match=r"source_parts: expected one part name .*shape \(%d,\)" % len(src)):
        correspond(src, s_tris, tgt, t_tris, skin_markers(), source_parts=s_names[:-1])


def test_cli_dt_with_face_landmarks_and_info(tmp_path, capsys):
    """``ctjax dt head.glb character.glb --markers landmarks``: the character's objects have their own
    topology and lack the tooth; the landmarks are on the skin only. The tooth is named as dropped,
    the eyes stay still, and ``ctjax info`` on the saved correspondence lists the matched parts."""
    from ctjax._cli import main as cli
    from ctjax._rigs.io import load_rig, save_rig
    from ctjax._rigs.rig import Rig

    src, s_tris, s_names = source_head()
    tgt, t_tris, t_names = character_head(parts=("eye_right", "eye_left"))
    marks = skin_markers()
    pose = src.copy()
    skin = s_names == "skin"
    pose[skin] += smooth_field(src[skin], np.random.default_rng(1), 0.05)
    sv, _ = part(src, s_tris, s_names, "eye_left")
    pose[sv] = (src[sv] - src[sv].mean(0)) @ rotation([0, 1, 0], 8).T + src[sv].mean(0)
    parts_of = lambda names: (tuple(dict.fromkeys(names)), [list(dict.fromkeys(names)).index(n) for n in names])  # noqa: E731
    sp, svp = parts_of(s_names)
    tp, tvp = parts_of(t_names)
    save_rig(Rig(src, s_tris, ("look",), pose[None], landmarks={f"m{i}": int(a) for i, (a, _) in enumerate(marks)},
                 parts=sp, vertex_part=svp), tmp_path / "head.glb")
    save_rig(Rig(tgt, t_tris, landmarks={f"m{i}": int(b) for i, (_, b) in enumerate(marks)}, parts=tp,
                 vertex_part=tvp), tmp_path / "character.glb")
    capsys.readouterr()
    assert cli.main(["dt", str(tmp_path / "head.glb"), str(tmp_path / "character.glb"), "--markers", "landmarks",
                     "-o", str(tmp_path / "rough.glb"), "--save-correspondence", str(tmp_path / "c.npz")]) == 0
    err = capsys.readouterr().err
    assert "ctjax: dropped (no counterpart in the target): tooth" in err
    assert "3 source parts matched to their counterparts, 1 by the markers" in err
    rough = load_rig(tmp_path / "rough.glb")
    back = np.asarray(rough.parts)[rough.vertex_part]
    out = rough.shapes[0]
    right = back == "eye_right"
    assert right.sum() == (t_names == "eye_right").sum() and np.abs(out[right] - rough.rest[right]).max() <= 1e-6
    left = back == "eye_left"
    r, residual = procrustes(rough.rest[left], out[left])
    assert residual < 1e-5 and abs(angle(r) - np.radians(8)) < 1e-4  # glTF stores float32
    assert cli.main(["info", str(tmp_path / "c.npz")]) == 0
    text = capsys.readouterr().out
    for line in ("skin -> skin (markers)", "eye_left -> eye_left (overlap", "eye_right -> eye_right (overlap",
                 "dropped (no counterpart in the target): tooth"):
        assert line in text, text


def test_markers_on_unused_target_vertices(heads):
    """Markers whose target vertices no triangle uses cannot place their component: a clear error."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    tgt2 = np.concatenate([tgt, tgt[:9] + [0.0, 0.0, 5.0]])  # nine loose vertices, in no triangle
    marks = skin_markers().copy()
    marks[:, 1] = len(tgt) + np.arange(9)
    with pytest.raises(ctjax.InputError, match="no target triangle uses"):
        correspond(src, s_tris, tgt2, t_tris, marks)


def test_teeth_as_one_mesh():
    """Two teeth in the source, one mesh spanning both in the character (same part name): one matches
    it, the other joins it, each registered onto it one way only (so that neither is stretched over
    both), its triangles take theirs, and when the source turns the two together the character's mesh
    turns rigidly with them. Without names nothing joins (one matches, the other is dropped)."""
    skin, skin_t = grid_mesh(13)
    box = trimesh.creation.box(extents=(0.16, 0.08, 0.08))
    base = eye_centre(TOOTH) + [0, 0, 0.06]
    src, s_tris, s_names = assemble([("skin", skin, skin_t),
                                     ("teeth", np.asarray(box.vertices) + base - [0.085, 0, 0], box.faces),
                                     ("teeth", np.asarray(box.vertices) + base + [0.085, 0, 0], box.faces)])
    long = trimesh.creation.box(extents=(0.33, 0.08, 0.08))
    v, f = trimesh.remesh.subdivide(long.vertices, long.faces)
    t_skin, t_skin_t = grid_mesh(7)
    tgt, t_tris, t_names = assemble([("skin", warp(t_skin), t_skin_t), ("teeth", warp(np.asarray(v) + base), f)])
    c = correspond(src, s_tris, tgt, t_tris, skin_markers(), source_parts=s_names, target_parts=t_names)
    assert sorted(p["how"] for p in c.stats["parts"]) == ["joined", "markers", "overlap"]
    assert c.stats["dropped"] == []
    for k in (1, 2):  # each tooth lands on its own end of the long one
        sv = np.flatnonzero(s_names == "teeth")[(k - 1) * 8:k * 8]
        # seen 0.012 and 0.014, where the carry put them (0.017): a piece may slide along its counterpart
        assert np.abs(c.deformed_source[sv] - warp(src[sv])).max() < 0.02, k
    tooth_t = np.flatnonzero(t_names[t_tris[:, 0]] == "teeth")
    paired = c.pairs[np.isin(c.pairs[:, 1], tooth_t), 0]
    assert set(s_names[s_tris[paired, 0]]) == {"teeth"}
    n_s, s_comp = ctjax._pipelines.correspond._components(s_tris, len(src))
    assert set(s_comp[s_tris[paired, 0]]) == {1, 2}  # both source teeth feed the one mesh
    sv = np.flatnonzero(s_names == "teeth")
    pose = src.copy()
    rot, centre = rotation([1, 0, 0.2], 12), src[sv].mean(0)
    pose[sv] = (src[sv] - centre) @ rot.T + centre + [0.0, -0.04, 0.0]
    out = deformation_transfer_corresponded(src, pose, tgt, t_tris, c)
    tv = np.flatnonzero(t_names == "teeth")
    r, residual = procrustes(tgt[tv], out[tv])
    assert residual < 1e-9 and angle(r @ rot.T) < 1e-6
    bare = correspond(src, s_tris, tgt, t_tris, skin_markers())
    assert sorted(p["how"] for p in bare.stats["parts"]) in (["dropped", "markers", "overlap"],
                                                              ["dropped", "dropped", "markers"])


def test_names_against_positions_never_swap(heads):
    """A character naming its eyes the other way round: the names forbid the right match and the
    overlap forbids the swapped one, so both eyes are dropped and named (and left to their
    attachment on the target), never swapped."""
    src, s_tris, s_names, tgt, t_tris, t_names = heads
    swapped = t_names.copy()
    swapped[t_names == "eye_left"], swapped[t_names == "eye_right"] = "eye_right", "eye_left"
    c = correspond(src, s_tris, tgt, t_tris, skin_markers(), source_parts=s_names, target_parts=swapped)
    assert sorted(c.stats["dropped"]) == ["eye_left", "eye_right"]
    assert sorted(c.stats["target_unmatched"]) == ["eye_left", "eye_right"]
    eye_tris = np.flatnonzero(np.isin(s_names[s_tris[:, 0]], list(EYES)))
    assert not np.isin(c.pairs[:, 0], eye_tris).any()
