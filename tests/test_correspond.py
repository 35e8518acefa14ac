"""Deformation Transfer across topologies: Sumner & Popović 2004 §5 correspondence from markers.

- identical meshes: the correspondence is the identity and DT through it is the same-topology DT;
- a remeshed ICT character (no vertex, no triangle shared): DT through the correspondence against the
  same-topology DT resampled onto the remeshed surface (barycentric), under 5 % of the eye-corner distance;
- bad markers and meshes give clear errors; save/load/coverage/render.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import SCENARIO, grid_mesh, smooth_field
from scipy.spatial import cKDTree

import ctjax
from ctjax._pipelines.correspond import (
    Correspondence,
    _face_normals,
    _vertex_normals,
    closest_point_on_triangles,
    closest_valid_points,
    correspond,
    deformation_transfer_corresponded,
)


def remesh(verts, tris, n_triangles=10000, smooth=3):
    """The same surface with another topology: midpoint subdivision (trimesh), quadric decimation to
    about ``n_triangles`` (fast-simplification), a few tangential smoothing steps projected back onto the
    surface (no vertex stays on an original vertex), every vertex pulled 2 % towards the centre of the
    original triangle it lies on. Triangles whose normal agrees with none of the surface nearby are
    dropped. Returns ``(verts, tris, face (V,), bary (V, 3), dropped)``: vertex ``i`` is
    ``bary[i] @ verts[tris[face[i]]]``, exactly on the original surface."""
    fast_simplification = pytest.importorskip("fast_simplification")
    import trimesh

    verts, tris = np.asarray(verts, np.float64), np.asarray(tris, np.int64)
    fn = _face_normals(verts, tris)
    tree = cKDTree(verts[tris].mean(1))

    def project(p, normals):
        q, face, bary, _ = closest_valid_points(p, normals, verts, tris, fn, tree, 16)
        return q, face, bary

    def flipped(p, f):
        _, _, _, ok = closest_valid_points(p[f].mean(1), _face_normals(p, f), verts, tris, fn, tree, 16)
        return ~ok

    v, f = trimesh.remesh.subdivide(verts, tris)
    v, f = fast_simplification.simplify(v, f, 1 - n_triangles / len(f))
    f = f.astype(np.int64)
    v, face, bary = project(v, _vertex_normals(v, f))
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    u, cnt = np.unique(e, axis=0, return_counts=True)
    n, isb = len(v), cnt == 1
    onb = np.zeros(n, bool)
    onb[u[isb].ravel()] = True
    i, j = u[:, 0], u[:, 1]  # a boundary vertex averages its boundary neighbours only
    src = np.r_[i[~onb[i] | isb], j[~onb[j] | isb]]
    dst = np.r_[j[~onb[i] | isb], i[~onb[j] | isb]]
    a = sp.csr_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    a = sp.diags(1 / np.maximum(np.asarray(a.sum(1)).ravel(), 1)) @ a
    for _ in range(smooth):
        vn = _vertex_normals(v, f)
        step = 0.5 * (a @ v - v)
        step -= np.sum(step * vn, 1, keepdims=True) * vn
        q, face_q, bary_q = project(v + step, vn)
        revert = np.zeros(n, bool)
        revert[f[flipped(q, f)].ravel()] = True
        v = np.where(revert[:, None], v, q)
        face, bary = np.where(revert, face, face_q), np.where(revert[:, None], bary, bary_q)
    bary = 0.98 * bary + 0.02 / 3
    v = np.einsum("vk,vkc->vc", bary, verts[tris[face]])
    bad = flipped(v, f)
    f = f[~bad]
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    new = np.cumsum(used) - 1
    return v[used], new[f].astype(np.int32), face[used], bary[used], int(bad.sum())


def introduced_flips(outs, target_rest, target_tris, poses, source_rest, source_tris, pairs):
    """Per pose: target triangles turned by more than 90° from rest while none of their matched source
    triangles is (a flip the transfer made, not one the source has)."""
    res = []
    for o, p in zip(outs, poses):
        inv_t = ctjax.turned_over(o, target_rest, target_tris)
        inv_s = ctjax.turned_over(p, source_rest, source_tris)
        none_s = np.bincount(pairs[:, 1], weights=inv_s[pairs[:, 0]], minlength=len(target_tris)) == 0
        res.append(int((inv_t & none_s).sum()))
    return np.array(res)


def reversed_against_reference(outs, references, tris):
    """Per pose: triangles whose normal points away (> 90°) from the same triangle's normal in the
    reference result (the same-topology DT resampled onto this mesh): a fold the correspondence made.
    Unlike a test against the rest normal, a triangle that the expression itself turns by about 90°
    (the inner lips at jawOpen) counts only if the two results disagree about its side."""
    return np.array([int(np.sum(np.sum(_face_normals(o, tris) * _face_normals(r, tris), 1) <= 0))
                     for o, r in zip(outs, references)])


def away_from_reference_surface(outs, reference_poses, reference_tris, face, tris):
    """Per pose: triangles of the result facing away (> 90°) from the reference surface under *each*
    of their three corners (``face``: the original-topology triangle each corner was sampled from;
    ``reference_poses``: the same-topology DT on that topology). Unlike
    :func:`reversed_against_reference`, this does not count a triangle that the barycentric
    resampling of the reference folds itself, where its corners lie on surfaces turned apart."""
    res = []
    for o, r in zip(outs, reference_poses):
        dots = np.einsum("fc,fkc->fk", _face_normals(o, tris), _face_normals(r, reference_tris)[face[tris]])
        res.append(int(np.sum(np.all(dots <= 0, axis=1))))
    return np.array(res)


def grid_markers(n):
    idx = np.arange(n * n).reshape(n, n)
    m = [idx[1, 1], idx[1, -2], idx[-2, 1], idx[-2, -2], idx[n // 2, n // 2]]
    return np.stack([m, m], 1)


# ---------------------------------------------------------------- small pieces


def test_closest_point_on_triangle_matches_dense_search():
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(200, 3, 3))
    p = rng.normal(size=(200, 3)) * 2
    q, bary = closest_point_on_triangles(p, tri)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1)
    # dense barycentric sampling never beats it
    s = np.linspace(0, 1, 60)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    w = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], 1)
    samples = np.einsum("sk,tkc->tsc", w, tri)
    best = np.min(np.linalg.norm(samples - p[:, None], axis=2), axis=1)
    assert np.all(np.linalg.norm(q - p, axis=1) <= best + 1e-12)


@pytest.mark.slow
def test_identity_on_a_grid_and_dt_equals_same_topology():
    rest, tris = grid_mesh(10)
    c = correspond(rest, tris, rest, tris, grid_markers(10))
    assert np.array_equal(c.pairs, np.stack([np.arange(len(tris))] * 2, 1))
    assert np.abs(c.deformed_source - rest).max() < 1e-9
    assert c.coverage().fraction == 1.0
    rng = np.random.default_rng(1)
    poses = np.stack([rest + smooth_field(rest, rng) for _ in range(3)])
    target = rest * [1.2, 0.9, 1.5] + [0.1, 0, 0]
    c2 = correspond(rest, tris, target, tris, grid_markers(10))
    assert np.array_equal(c2.pairs, c.pairs)
    want = ctjax.deformation_transfer(rest, poses, target, tris)
    got = deformation_transfer_corresponded(rest, poses, target, tris, c2)
    assert np.abs(got - want).max() < 1e-6
    one = deformation_transfer_corresponded(rest, poses[0], target, tris, c2, average="polar")
    assert np.abs(one - want[0]).max() < 1e-6  # one source triangle each: the polar mean is the gradient


def test_save_load_render(tmp_path):
    rest, tris = grid_mesh(8)
    target = rest + [0.0, 0.0, 0.05]
    c = correspond(rest, tris, target, tris, grid_markers(8), w_closest=(1.0, 100.0))
    path = c.save(tmp_path / "c.npz")
    d = Correspondence.load(path)
    for name in Correspondence._ARRAYS:
        assert np.array_equal(getattr(c, name), getattr(d, name)), name
    assert dict(d.params) == dict(c.params) and d.params["w_closest"] == [1.0, 100.0]
    assert not list(tmp_path.glob(".*tmp"))
    # an existing file is never overwritten unless asked: refused untouched, then replaced with force=True
    before = path.read_bytes()
    other = dataclasses.replace(c, params={**c.params, "w_closest": [2.0]})
    with pytest.raises(ctjax.InputError, match="already exists"):
        other.save(path)
    assert path.read_bytes() == before
    other.save(path, force=True)
    assert Correspondence.load(path).params["w_closest"] == [2.0]
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ValueError):
        c.pairs[0, 0] = 1  # read-only
    cov = c.coverage()
    assert cov.counts.shape == (len(tris),) and cov.counts.min() >= 1
    png = c.render(tmp_path / "c.png")
    assert png.stat().st_size > 5000
    with pytest.raises(ctjax.InputError, match="cannot read"):
        Correspondence.load(tmp_path / "missing.npz")


def test_load_refuses_hostile_files(tmp_path, monkeypatch):
    """A correspondence file is read as any other: a regular file under the cap, no pickled objects,
    each array's declared size checked first; each refusal is an InputError naming the file."""
    rest, tris = grid_mesh(8)
    c = correspond(rest, tris, rest + [0.0, 0.0, 0.05], tris, grid_markers(8), w_closest=(1.0, 100.0))
    path = c.save(tmp_path / "c.npz")
    monkeypatch.setenv("CTJAX_MAX_FILE_BYTES", str(path.stat().st_size - 1))
    with pytest.raises(ctjax.InputError, match=r"c\.npz: cannot read a correspondence: .*over the cap"):
        Correspondence.load(path)
    monkeypatch.delenv("CTJAX_MAX_FILE_BYTES")
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, pairs=np.array([object()], dtype=object))
    with pytest.raises(ctjax.InputError, match="pickled.npz: cannot read a correspondence"):
        Correspondence.load(pickled)
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(ctjax.InputError, match="dir.npz: cannot read a correspondence: is a folder"):
        Correspondence.load(tmp_path / "dir.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ctjax.InputError, match="junk.npz: cannot read a correspondence"):
        Correspondence.load(tmp_path / "junk.npz")


# ---------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def grid():
    return grid_mesh(10)


@pytest.mark.parametrize("markers, message", [
    ([[0, 0], [9, 9], [99, 100]], "marker 2 .*target vertex 100 is outside"),
    ([[0, 0], [9, 9], [-1, 5]], "marker 2 .*source vertex -1 is outside"),
    ([[0, 0], [9, 9], [0, 50]], "marker 0 and marker 2 use the same source vertex 0"),
    ([[0, 0], [9, 9], [50, 9]], "marker 1 and marker 2 use the same target vertex 9"),
    ([[0, 0], [9, 9]], "2 given, at least 3"),
    ([], "none given"),
    ([[0, 1, 2]], r"shape \(M, 2\)"),
    ([[0.5, 1], [2, 3], [4, 5]], "integers"),
])
def test_bad_markers(grid, markers, message):
    rest, tris = grid
    with pytest.raises(ctjax.InputError, match=message):
        correspond(rest, tris, rest, tris, markers)


def test_named_markers_in_messages(grid):
    rest, tris = grid
    flat, flat_tris = grid_mesh(10, bump=0.0)
    with pytest.raises(ctjax.InputError, match="on one line"):
        correspond(flat, flat_tris, flat, flat_tris, [[0, 0], [1, 1], [2, 2]])
    with pytest.raises(ctjax.InputError, match="marker 'chin'"):
        correspond(rest, tris, rest, tris, {"a": (0, 0), "b": (9, 9), "chin": (55, 1000)})


def test_folding_markers_are_refused(grid):
    rest, tris = grid
    idx = np.arange(100).reshape(10, 10)
    m = grid_markers(10)
    swapped = m.copy()
    swapped[:, 1] = [idx[1, -2], idx[1, 1], idx[-2, -2], idx[-2, 1], idx[5, 5]]  # left/right mirrored
    with pytest.raises(ctjax.InputError, match="fold the deformation.*nearest to marker"):
        correspond(rest, tris, rest, tris, swapped)


def test_meshes(grid):
    rest, tris = grid
    # two copies side by side, markers on the first only: the second finds its counterpart by itself
    # (carried, matched, registered): the identity again, on a target stretched by 10 % within 5e-4
    two = np.concatenate([rest, rest + [3.0, 0, 0]])
    two_t = np.concatenate([tris, tris + len(rest)])
    c0 = correspond(two, two_t, two, two_t, grid_markers(10))
    assert np.array_equal(c0.pairs[:, 0], c0.pairs[:, 1]) and np.abs(c0.deformed_source - two).max() < 1e-9
    assert [p["how"] for p in c0.stats["parts"]] == ["markers", "overlap"] and c0.stats["dropped"] == []
    c0 = correspond(two, two_t, two * [1.1, 1, 1], two_t, grid_markers(10))
    assert np.array_equal(c0.pairs[:, 0], c0.pairs[:, 1])
    assert np.abs(c0.deformed_source - two * [1.1, 1, 1]).max() < 5e-4  # seen 3.3e-4
    # with markers on both, each copy is pulled onto the target copy its markers are on
    m = np.concatenate([grid_markers(10), grid_markers(10) + len(rest)])
    c = correspond(two, two_t, two, two_t, m)
    assert np.array_equal(c.pairs[:, 0], c.pairs[:, 1]) and len(c.pairs) == len(two_t)
    rng = np.random.default_rng(2)
    pose = two + np.concatenate([smooth_field(rest, rng), smooth_field(rest, rng)])
    got = deformation_transfer_corresponded(two, pose, two, two_t, c)
    assert np.abs(got - pose).max() < 1e-6
    # reversed winding of the target: the normals never agree
    with pytest.raises(ctjax.InputError, match="windings may disagree"):
        correspond(rest, tris, rest + [0, 0, 0.01], tris[:, ::-1], grid_markers(10))
    # the correspondence belongs to its target
    c1 = correspond(rest, tris, rest, tris, grid_markers(10))
    with pytest.raises(ctjax.InputError, match="not the triangles the correspondence was built for"):
        deformation_transfer_corresponded(rest, rest, rest, tris[::-1], c1)
    with pytest.raises(ctjax.InputError, match="source_poses"):
        deformation_transfer_corresponded(rest, rest[:-1], rest, tris, c1)


# ---------------------------------------------------------------- the ICT character, remeshed


@pytest.mark.slow
def test_ict_character_remeshed():
    if not SCENARIO.exists():
        pytest.skip(f"{SCENARIO} not present")
    d = np.load(SCENARIO)
    src, tris = d["source_rest"].astype(np.float64), d["triangles"].astype(np.int64)
    rest, lm = d["rest"].astype(np.float64), d["landmarks"]
    q, f, face, bary, _ = remesh(rest, tris)
    # nothing shared: no vertex on an original vertex, no triangle with the original's corners
    assert cKDTree(rest).query(q)[0].min() > 1e-4
    assert 9000 < len(f) < 10500
    _, near = cKDTree(q).query(rest[lm])
    _, first = np.unique(near, return_index=True)  # two lip landmarks may share the nearest vertex
    first = np.sort(first)
    c = correspond(src, tris, q, f, np.stack([lm[first], near[first]], 1))
    # stage 1 folds nothing; pulled onto the coarser target, a handful of the 13120 source triangles
    # fold in the tight lip and eye corners (seen: 3)
    assert c.stats["flipped_stage1"] == 0 and c.stats["flipped_final"] <= 13
    assert c.stats["closest_steps"][-1]["mean_distance"] < 1e-3
    cov = c.coverage()
    assert cov.counts.min() >= 1 and 0.1 < cov.fraction <= 1.0
    names = [str(n) for n in d["test_names"]]
    pick = [names.index(f"single:{n}") for n in ("jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L")]
    poses = d["source_test"][pick].astype(np.float64)
    same = ctjax.deformation_transfer(src, poses, rest, tris)
    truth = np.einsum("vk,nvkc->nvc", bary, same[:, tris[face]])
    out = deformation_transfer_corresponded(src, poses, q, f, c)
    rmse = np.sqrt(np.mean(np.sum((out - truth) ** 2, -1), -1))
    eye = np.linalg.norm(rest[lm[39]] - rest[lm[42]])
    assert rmse.mean() < 0.035 * eye, rmse / eye  # measured 0.35 % of the eye distance (issue #20)
    # Triangles turned over (> 90° from rest) where none of their source triangles is: the same-topology
    # DT also makes a few on this character, in the inner lips, where triangles already turn by about
    # 90° (seen: corresponded 10, 0, 0, 0 of 10K; same-topology 4, 1, 3, 0 of 13K; 75 and 82 over the 52
    # expressions). Bound them at 0.2 % of the triangles per pose.
    flips = introduced_flips(out, q, f, poses, src, tris, c.pairs)
    flips_same = introduced_flips(same, rest, tris, poses, src, tris, np.stack([np.arange(len(tris))] * 2, 1))
    assert flips.max() <= 0.002 * len(f), (flips, flips_same)
    # Against the reference itself: triangles of the corresponded result facing away from the same
    # triangle of the resampled same-topology DT (seen: 3, 0, 0, 0; 48 over the 52 expressions, all in
    # the lips, where the resampled reference is itself folded tightly). Same bound.
    assert reversed_against_reference(out, truth, f).max() <= 0.002 * len(f)
    # Against the reference surface under all three corners (seen: 10 over the 52 expressions, max 2;
    # the resampled reference itself: 8, max 1): at most 5 per pose (0.05 %).
    assert away_from_reference_surface(out, same, tris, face, f).max() <= 5
    assert away_from_reference_surface(truth, same, tris, face, f).max() <= 5
    # With the flip repair (ctjax._pipelines.flips), no triangle is turned over that its source does not turn
    # over, on either transfer, and the result moves little (seen over the 52 expressions: 75 → 0 and
    # 72 → 0; mean RMSE against the plain reference 0.01089 → 0.01123 cm)
    fixed, _, rep = deformation_transfer_corresponded(src, poses, q, f, c, repair_flips=True, return_info=True)
    assert introduced_flips(fixed, q, f, poses, src, tris, c.pairs).sum() == 0
    assert rep.after.sum() == 0 and np.array_equal(rep.before, flips)
    fixed_same = ctjax.deformation_transfer(src, poses, rest, tris, repair_flips=True)
    same = np.stack([np.arange(len(tris))] * 2, 1)
    assert introduced_flips(fixed_same, rest, tris, poses, src, tris, same).sum() == 0
    rmse_fixed = np.sqrt(np.mean(np.sum((fixed - truth) ** 2, -1), -1))
    assert rmse_fixed.mean() < 0.05 * eye and rmse_fixed.mean() < 1.1 * rmse.mean(), (rmse_fixed, rmse)
