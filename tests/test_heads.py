"""Whole heads: meshes made of several connected components, some moving as a whole.

A generated "face" (a bumpy grid) with separate parts (icospheres): a tooth carried rigidly by a
moving lip, an eyeball that does not move, two identical teeth on two lips. The target is the source
scaled by ``S`` about the origin: its exact transfer is ``S ×`` the source pose (scaling does not
change deformation gradients, and the static vertices are held at the scaled rest), which gives
reference values for every part.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

import ctjax
from ctjax._solve.parts import attachment
from ctjax._solve.topology import Topology

S = 1.2


def _rotation(axis, deg):
    return trimesh.transformations.rotation_matrix(np.deg2rad(deg), axis)[:3, :3]


def _grid(n=14, size=4.0):
    u, v = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="xy")
    verts = np.stack([u.ravel(), v.ravel(), 0.3 * np.sin(u.ravel()) * np.cos(v.ravel())], 1)
    i = np.arange(n - 1)
    a = (i[None, :] + n * i[:, None]).ravel()
    tris = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return verts, tris


def _head(centres):
    """The grid plus one icosphere (radius 0.3) per centre: ``(verts, tris, part index per vertex)``."""
    verts, tris = _grid()
    part = [np.zeros(len(verts), int)]
    for i, c in enumerate(centres):
        s = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
        tris = np.concatenate([tris, s.faces + len(verts)])
        verts = np.concatenate([verts, s.vertices + c])
        part.append(np.full(len(s.vertices), i + 1))
    return verts, tris, np.concatenate(part)


def _lip(verts, centre, d, sigma=0.5):
    """A smooth bump of displacement ``d`` around ``centre`` (xy): zero (below 1e-6) far away."""
    r2 = ((verts[:, :2] - np.asarray(centre)[:2]) ** 2).sum(1)
    return np.exp(-r2 / sigma**2)[:, None] * np.asarray(d)


def _carry(verts, part, i, rot, move, pivot):
    """Move part ``i`` rigidly: rotation ``rot`` about ``pivot``, then ``move``."""
    out = verts.copy()
    m = part == i
    out[m] = (verts[m] - pivot) @ rot.T + pivot + move
    return out


def _procrustes(a, b):
    """Best rotation ``R`` with ``b ≈ a Rᵀ + t`` and the RMS residual."""
    ac, bc = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(ac.T @ bc)
    r = (u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt).T
    return r, np.sqrt(((ac @ r.T - bc) ** 2).sum(1).mean())


@pytest.fixture(scope="module")
def lip_scene():
    """A tooth under the lip at (2, 1), carried by it (rotated 20° and moved by ``D``), and an
    eyeball at (1, 3) that does not move."""
    tooth, eye = np.array([2.0, 1.0, -0.45]), np.array([1.0, 3.0, -0.45])
    verts, tris, part = _head([tooth, eye])
    d = np.array([0.0, -0.5, 0.15])
    rot = _rotation([1, 0, 0], 20.0)
    pose = verts + _lip(verts, tooth, d) * (part == 0)[:, None]
    pose = _carry(pose, part, 1, rot, d, tooth)
    return verts, tris, part, pose, rot, d


@pytest.mark.parametrize("solver", ["direct", pytest.param("cg", marks=pytest.mark.slow)])
def test_rigid_tooth_follows_the_lip_and_eyeball_stays(lip_scene, solver):
    verts, tris, part, pose, rot, d = lip_scene
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, solver=solver)
    exact = S * pose
    face, tooth, eye = part == 0, part == 1, part == 2
    # the face is exact (measured 2e-12 direct, 3e-9 CG)
    assert np.abs(out[face] - exact[face]).max() < 1e-7
    # the eyeball is still (measured 0 / 1e-12)
    assert np.abs(out[eye] - S * verts[eye]).max() < 1e-8
    # the tooth: rotated by exactly the source's rotation, and rigid (measured 1e-13 / 1e-9)
    r, res = _procrustes(S * verts[tooth], out[tooth])
    assert np.abs(r - rot).max() < 1e-7 and res < 1e-7
    # placed by its attachment: the rule's error is (S - 1) × the difference between the lip's motion
    # at the pairs and the tooth's own (its rotation about its centre), far below the error of copying
    # the source's displacements (the start x0)
    err = np.abs(out[tooth] - exact[tooth]).max()
    naive = np.abs(S * verts[tooth] + (pose - verts)[tooth] - exact[tooth]).max()
    # measured: 0.062 |D| (both solvers), the displacement copy 0.23 |D|
    assert err < 0.1 * np.linalg.norm(d) and err < 0.5 * naive


def test_part_with_no_motion_with_fixed_anchors_elsewhere(lip_scene):
    """Anchors given by hand on the face only: the still eyeball then has no anchor, and is placed by
    its attachment to the face (which does not move near it): still within rounding."""
    verts, tris, part, pose, _, _ = lip_scene
    fixed = np.flatnonzero((part == 0) & (np.abs(pose - verts).max(1) < 1e-9))
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, anchors=fixed, solver="direct")
    eye = part == 2
    assert np.abs(out[eye] - S * verts[eye]).max() < 1e-8  # measured 3e-15


@pytest.mark.parametrize("solver", ["direct", pytest.param("cg", marks=pytest.mark.slow)])
def test_two_identical_teeth_follow_their_own_lips(solver):
    c1, c2 = np.array([1.2, 1.0, -0.45]), np.array([2.8, 1.0, -0.45])
    verts, tris, part = _head([c1, c2])
    d1, d2 = np.array([0.0, -0.4, 0.0]), np.array([0.1, 0.3, 0.2])
    pose = verts + (_lip(verts, c1, d1, 0.4) + _lip(verts, c2, d2, 0.4)) * (part == 0)[:, None]
    pose = _carry(_carry(pose, part, 1, np.eye(3), d1, c1), part, 2, np.eye(3), d2, c2)
    att = attachment(verts, Topology.build(tris, len(verts)))
    assert att is not None and sorted(np.concatenate([np.asarray(c) for c in att.comp]).tolist()[::16]) == [1, 2]
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, solver=solver)
    exact = S * pose
    for i, d in ((1, d1), (2, d2)):
        m = part == i
        shift = (out[m] - S * verts[m]).mean(0)
        # each moves by its own lip's displacement (S·d here); measured 0.019 / 0.015 of |d|
        e = np.linalg.norm(shift - (exact[m] - S * verts[m]).mean(0))
        naive = np.linalg.norm((pose - verts)[m].mean(0) - (exact[m] - S * verts[m]).mean(0))
        # measured 0.069 / 0.073 |d| (both solvers), the displacement copy 0.20 |d|
        assert e < 0.1 * np.linalg.norm(d) and e < 0.5 * naive
        assert _procrustes(S * verts[m], out[m])[1] < 1e-7  # translated only: rigid


def test_dt_of_parts_of_as_many_vertices_does_not_depend_on_the_numbering():
    """Two sheets of 16 vertices each, the second's first row on the first's last (touching, not
    shared), each a component: which one roots the attachment tree, and which vertices pair, go by
    geometry, so DT of the same mesh numbered otherwise is the same DT renumbered (to rounding)."""
    g = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    sheet = np.c_[g, 0.1 * np.sin(g[:, 0] + 2 * g[:, 1])]
    idx = np.arange(16).reshape(4, 4)
    tri = np.concatenate([np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:]], -1).reshape(-1, 3),
                          np.stack([idx[:-1, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 3)])
    eye = sheet + [3.0, 0.0, 0.0]
    eye[:4, 2] = sheet[12:, 2]
    verts, tris = np.vstack([sheet, eye]), np.vstack([tri, tri + 16]).astype(np.int32)
    rng = np.random.default_rng(0)
    poses = verts[None] + rng.normal(0.0, 0.05, (2, 32, 3))
    char = verts * [1.1, 0.9, 1.0] + 0.01 * verts[:, :1] * [0.0, 0.0, 1.0]
    out = np.asarray(ctjax.deformation_transfer(verts, poses, char, tris))
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(32)
        inv = np.argsort(perm)
        got = np.asarray(ctjax.deformation_transfer(verts[perm], poses[:, perm], char[perm], inv[tris]))
        assert np.abs(got[:, inv] - out).max() < 1e-10, seed  # measured 2e-14 (2e-2 with the tree by numbering)

@pytest.mark.slow  # compiles a solve of its own: ~30 s on the shared 2-core box
def test_through_a_correspondence(lip_scene):
    verts, tris, part, pose, rot, d = lip_scene
    ids = [0, 13, 182, 195] + [int(np.flatnonzero(part == i)[k]) for i in (1, 2) for k in (0, 5, 9)]
    markers = [[v, v] for v in ids]
    corr = ctjax.correspond(verts, tris, S * verts, tris, markers)
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, correspondence=corr)
    exact = S * pose
    tooth, eye = part == 1, part == 2
    assert np.abs(out[eye] - S * verts[eye]).max() < 1e-8
    r, res = _procrustes(S * verts[tooth], out[tooth])
    # measured: rotation and rigidity 1e-15, placement 0.064 |D| (as without the correspondence)
    assert np.abs(r - rot).max() < 1e-8 and res < 1e-8
    assert np.abs(out[tooth] - exact[tooth]).max() < 0.1 * np.linalg.norm(d)


@pytest.mark.slow  # compiles CT with both solvers: minutes on the shared 2-core box
def test_character_transfer_keeps_a_floating_part_at_its_rough_place(lip_scene):
    """Training pairs with no style (fine = rough): CT reproduces its rough input, the carried tooth
    included (placed by the rough input's centroid)."""
    verts, tris, part, pose, rot, d = lip_scene
    rough_train = np.stack([pose, verts + 0.5 * (pose - verts)])
    inputs = np.stack([verts + 0.7 * (pose - verts)])
    regions = np.zeros(len(tris), np.int32)
    for solver in ("direct", "cg"):
        out, _ = ctjax.character_transfer(verts, tris, rough_train, rough_train, inputs, regions, solver=solver)
        # measured 1e-12 (direct) / 5e-9 (CG)
        assert np.abs(np.asarray(out[0]) - inputs[0]).max() < 1e-6


def test_regions_never_span_parts_that_do_not_touch():
    from ctjax._stages.segment import segment

    verts, tris, part = _head([np.array([2.0, 1.0, -0.45]), np.array([1.0, 3.0, -0.45])])
    rng = np.random.default_rng(0)
    disp = 0.1 * rng.standard_normal((2, len(verts), 3))
    regions, _ = segment(verts, tris, disp, levels=2)
    tri_part = part[tris[:, 0]]
    for r in np.unique(regions):
        assert len(np.unique(tri_part[regions == r])) == 1
    assert np.array_equal(np.unique(regions), np.arange(regions.max() + 1))
    # the face alone is still split in 2**2 regions, each sphere into at most 4
    assert len(np.unique(regions[tri_part == 0])) == 4 and len(np.unique(regions)) <= 12


def test_part_rmse_against_a_hand_computation():
    from ctjax._base.metrics import part_rmse

    rng = np.random.default_rng(1)
    a, b = rng.standard_normal((2, 3, 10, 3))
    labels = np.array([0, 0, 0, 2, 2, 2, 2, 0, 2, 2])
    got = part_rmse(a, b, labels)
    assert got.shape == (3, 3) and np.isnan(got[:, 1]).all()
    for k in range(3):
        for p in (0, 2):
            m = labels == p
            assert np.isclose(got[k, p], np.sqrt(np.mean(np.sum((a[k, m] - b[k, m]) ** 2, -1))), rtol=1e-13)


ICT_HEAD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict_facekit" / "ict_head.npz"

_ICT_SCRIPT = r"""
import numpy as np, sys
import ctjax
from ctjax._base.metrics import part_rmse
d = np.load(sys.argv[1])
x, tris, names = d["neutral"].astype(np.float64), d["triangles"], list(d["expression_names"])
char = x + 1.5 * d["identity_deltas"][0] - 1.0 * d["identity_deltas"][1]
js = [names.index(n) for n in ("jawOpen", "eyeBlink_L", "mouthSmile_L")]
deltas = d["expression_deltas"][js].astype(np.float64)
out = ctjax.deformation_transfer(x, x + deltas, char, tris)
parts, vp = list(d["part_names"]), d["vertex_part"]
err = part_rmse(out, char + deltas, vp, len(parts))
mot = part_rmse(deltas, 0 * deltas, vp, len(parts))
eyes = np.isin(vp, [parts.index("eyeball_left"), parts.index("eyeball_right")])
print(repr({"eyes": float(np.abs(out[:, eyes] - char[eyes]).max()),
            "face": float(err[0, parts.index("face")] / mot[0, parts.index("face")]),
            "teeth": float(err[0, parts.index("teeth")] / mot[0, parts.index("teeth")]),
            "gums": float(err[0, parts.index("gums_and_tongue")] / mot[0, parts.index("gums_and_tongue")]),
            "lashes": float(err[1, parts.index("eyelashes_left")] / mot[1, parts.index("eyelashes_left")])}))
"""


@pytest.mark.slow
def test_ict_head_dt_in_a_fresh_process():
    """The full ICT head (56 components; every lower tooth floats in jawOpen), in its own process."""
    if not ICT_HEAD.exists():
        pytest.skip(f"ICT head not found at {ICT_HEAD}")
    import ast
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    run = subprocess.run([sys.executable, "-c", _ICT_SCRIPT, str(ICT_HEAD)], capture_output=True, text=True,
                         timeout=300, env=env, cwd=root)
    assert run.returncode == 0, run.stderr[-2000:]
    got = ast.literal_eval(run.stdout.strip().splitlines()[-1])
    # measured: eyes 1e-12 cm; jawOpen ratios face 0.07, teeth 0.007, gums 0.05; eyeBlink_L lashes 0.03
    assert got["eyes"] < 1e-6
    assert got["face"] < 0.15
    assert got["teeth"] < 2 * got["face"] and got["gums"] < 2 * got["face"] and got["lashes"] < 2 * got["face"]


@pytest.mark.slow  # DT of 53 expressions on the full head: ~20 s on the shared 2-core box
def test_ict_eye_meshes_keep_within_twice_the_face_on_another_identity():
    """DT of the 53 ICT expressions onto another identity (8 modes scaled 1.08: the character where
    the eye meshes are farthest from the face when translated by their attachment): over all 53, every
    eye mesh's RMSE / RMS source motion is within 2x the face's, the teeth within the face's."""
    if not ICT_HEAD.exists():
        pytest.skip(f"ICT head not found at {ICT_HEAD}")
    d = np.load(ICT_HEAD)
    x, tris = d["neutral"].astype(np.float64), d["triangles"]
    weights = {0: 1.5, 1: -1.0, 2: 0.8, 3: 0.5, 4: 1.0, 5: -2.0, 6: 0.5, 7: 1.0}
    char = 1.08 * (x + sum(w * d["identity_deltas"][k].astype(np.float64) for k, w in weights.items()))
    deltas = d["expression_deltas"].astype(np.float64)
    out = ctjax.deformation_transfer(x, x + deltas, char, tris)
    parts, vp = [str(n) for n in d["part_names"]], d["vertex_part"]

    def ratio(name):  # RMSE over all 53 / RMS motion over all 53
        m = vp == parts.index(name)
        return np.sqrt(((out[:, m] - char[m] - deltas[:, m]) ** 2).sum(-1).mean() / (deltas[:, m] ** 2).sum(-1).mean())

    face = ratio("face")
    assert face < 0.1  # measured 0.062
    # measured / face: eye blend 0.03, occlusion 1.36 / 1.42, lacrimal 1.20 / 1.20, lashes 1.05 / 1.05;
    # translated by their attachment alone: 4.12, 2.01 / 1.78, 1.57 / 1.71, 1.56 / 1.53
    for side in ("left", "right"):
        for name in ("eye_blend", "eye_occlusion", "lacrimal_fluid", "eyelashes"):
            assert ratio(f"{name}_{side}") < 2 * face, name
        assert ratio(f"eye_blend_{side}") < 0.2 * face
    assert ratio("teeth") < face  # measured 0.30


@pytest.mark.slow  # compiles a solve of its own: ~30 s on the shared 2-core box
def test_example_based_rigging_on_a_head(lip_scene):
    """EBFR's solve on a head: with the exact example, the carried tooth stays rigid, rotated by the
    source's rotation, and the eyeball still."""
    from ctjax._research.ebfr import ebfr_blendshapes

    verts, tris, part, pose, rot, d = lip_scene
    out = np.asarray(ebfr_blendshapes(verts, pose[None], S * verts, tris, (S * pose)[None], np.ones((1, 1))))[0]
    tooth, eye = part == 1, part == 2
    assert np.abs(out[eye] - S * verts[eye]).max() < 1e-8  # measured
    r, res = _procrustes(S * verts[tooth], out[tooth])
    assert np.abs(r - rot).max() < 1e-6 and res < 1e-6  # measured
    assert np.abs(out[tooth] - S * pose[tooth]).max() < 0.1 * np.linalg.norm(d)


@pytest.mark.slow  # compiles the DT core and its derivative: minutes on the shared 2-core box
def test_gradient_through_a_floating_part_matches_finite_differences(lip_scene):
    """The placement is linear in the solution and the start for given riding weights, and the
    weights are smooth in the start: the derivative of a loss on the carried tooth (rotated about
    its centre, so it rides the lip with a weight below 1) with respect to the source pose matches
    central differences."""
    import jax
    import jax.numpy as jnp

    from ctjax._pipelines.ct import cached_topology
    from ctjax._pipelines.dt import dt_apply
    from ctjax._solve.system import PoissonSystem

    verts, tris, part, pose, _, _ = lip_scene
    topo = cached_topology(tris, len(verts))
    system = PoissonSystem.assemble(jnp.asarray(S * verts), topo, attachment=attachment(S * verts, topo))
    weight = jnp.sin(jnp.arange(len(verts) * 3.0)).reshape(-1, 3) * (part == 1)[:, None].astype(np.float64)

    def loss(p):
        x, _ = dt_apply(system, jnp.asarray(verts), p[None], jnp.asarray(S * verts), None, jnp.asarray(1.0), "direct")
        return jnp.sum(weight * x[0])

    p0 = jnp.asarray(pose)
    moving = np.abs(pose - verts).max(1) > 1e-3  # perturb only what moves: the static set stays the same
    direction = jnp.asarray(np.random.default_rng(2).standard_normal(pose.shape) * moving[:, None])
    g = float(jnp.sum(jax.grad(loss)(p0) * direction))
    h = 1e-5
    fd = (float(loss(p0 + h * direction)) - float(loss(p0 - h * direction))) / (2 * h)
    assert abs(g - fd) <= 1e-10 * max(abs(fd), 1.0)  # measured 6e-12 relative


@pytest.mark.slow  # compiles a fit and a CT solve: ~20 s on the shared 2-core box
def test_unmapped_transfer_skips_a_solve_that_returns_its_input(lip_scene):
    """``coefficients="none"`` (zero coefficients: identity mappings) returns the rough input without
    the solve, on a mesh with a floating part; the solve with the same zero coefficients by hand gives
    the same shapes and the same anchors (measured 1.6e-14 here, 1.8e-9 cm on the ICT head)."""
    verts, tris, part, pose, rot, d = lip_scene
    rough = np.stack([pose, verts + 0.5 * (pose - verts)])
    fine = rough + 0.05 * (rough - verts)  # a mild exaggeration
    model = ctjax.CharacterTransfer.fit(verts, tris, rough, fine, regions="single", method="paper")
    inputs = np.stack([verts + 0.7 * (pose - verts), pose])
    out, info = model.transfer(inputs, coefficients="none", return_info=True)
    np.testing.assert_array_equal(out, inputs)  # no map, no gain: the input itself
    zeros = np.zeros((model.n_regions, model.n_examples))
    ref, ref_info = model.transfer(inputs, coefficients=zeros, solver="direct", return_info=True)
    assert np.abs(out - ref).max() < 1e-10
    np.testing.assert_array_equal(np.asarray(info.anchors), np.asarray(ref_info.anchors))
    assert np.asarray(info.coefficients).shape == (2, model.n_regions, model.n_examples)
    assert not np.asarray(info.coefficients).any() and not np.asarray(info.solve.result).any()


# ---------------------------------------------------------------- speed work: the same values


def test_wide_rows_gather_sum_equals_the_full_table():
    """A padded table whose few long rows are summed apart (:class:`Wide`) gives the full table's sums
    and the same adjoint, for a gather along the first axis and along the last."""
    import jax
    import jax.numpy as jnp

    from ctjax._solve.topology import Wide, gather_sum, slot_sum

    rng = np.random.default_rng(4)
    n_rows, n_slots, n_values = 200, 12, 90
    counts = np.where(rng.random(n_rows) < 0.01, n_slots, rng.integers(1, 5, n_rows))  # a few long rows
    counts[[7, 100]] = n_slots
    used = np.arange(n_slots)[None] < counts[:, None]
    index = np.where(used, rng.integers(0, n_values, (n_rows, n_slots)), 0)
    weights = np.where(used, rng.standard_normal((n_rows, n_slots)), 0.0)  # padding: weight 0
    wide = Wide.of(counts, n_slots)
    assert wide.width == 4 and np.array_equal(np.asarray(wide.rows), np.flatnonzero(counts > 4))
    values = jnp.asarray(rng.standard_normal((n_values, 3)))
    idx, w = jnp.asarray(index, jnp.int32), jnp.asarray(weights)
    want = np.einsum("vs,vsc->vc", weights, np.asarray(values)[index])
    np.testing.assert_allclose(gather_sum(values, idx, w, wide=wide), want, rtol=1e-13, atol=1e-13)
    cot = jnp.asarray(rng.standard_normal((n_rows, 3)))
    g = jax.grad(lambda v: jnp.sum(cot * gather_sum(v, idx, w, wide=wide)))(values)
    g_full = jax.grad(lambda v: jnp.sum(cot * gather_sum(v, idx, w)))(values)
    np.testing.assert_allclose(g, g_full, rtol=1e-12, atol=1e-12)
    # along the last axis of a batch, unweighted, padding pointing at a zero entry
    flat = jnp.concatenate([jnp.asarray(rng.standard_normal((2, n_values))), jnp.zeros((2, 1))], axis=1)
    pad_idx = jnp.asarray(np.where(used, index, n_values), jnp.int32)
    got = slot_sum(lambda i: flat[..., i], pad_idx, None, wide, 0, axis=1)
    np.testing.assert_allclose(got, np.asarray(flat)[:, np.asarray(pad_idx)].sum(-1), rtol=1e-13, atol=1e-13)
    assert Wide.of(np.full(50, 6), 6).width == 6  # no long rows: the whole table


@pytest.mark.parametrize("riding", [True, False])
def test_placement_through_a_chain_of_floating_parts(riding):
    """A cap attached to a tooth that is attached to the face (a chain of two levels): the placement
    of :func:`place_floating` equals the rule applied level by level to every vertex (a NumPy
    transcription), for free and held components alike: each floating part's vertices moved by the
    attachment translation (the attached-to vertices as their own part is placed) and by the
    centroid's, blended by the riding weight (``riding=False``: the attachment's alone)."""
    import jax.numpy as jnp

    from ctjax._solve.parts import place_floating

    tooth, cap = np.array([2.0, 1.0, -0.45]), np.array([2.0, 1.0, -1.2])  # the cap is 0.75 below the tooth
    verts, tris, part = _head([tooth, cap])
    topo = Topology.build(tris, len(verts))
    att = attachment(verts, topo, riding=riding)
    labels = np.asarray(topo.components)
    assert len(att.p) == 2  # the cap hangs on the tooth, not the face
    assert set(labels[np.asarray(att.a[1])]) == {labels[part == 1][0]}
    assert np.all(np.asarray(att.near) == 1.0)  # no part shares a position with another: no stitch
    assert all(v.shape[0] == 0 for v in att.stitch_v)
    rng = np.random.default_rng(5)
    x = rng.standard_normal((3, len(verts), 3))
    # the start: the tooth carried with the face's motion at its pairs (riding it), the cap sliding
    x0 = verts + 0.3 * rng.standard_normal((3, len(verts), 3))
    x0[:, part != 2] = verts[part != 2] + rng.standard_normal((3, 1, 3)) + 0.01 * rng.standard_normal(
        (3, int((part != 2).sum()), 3))
    free = np.zeros((3, topo.n_components), bool)
    for k, parts_free in enumerate(([1, 2], [2], [0, 1, 2])):
        for i in parts_free:
            free[k, labels[part == i][0]] = True
    got = np.asarray(place_floating(jnp.asarray(x), jnp.asarray(x0), jnp.asarray(free), topo, att))
    want = x.copy()
    rides = []
    for k in range(3):
        c = att.root
        if free[k, c]:
            want[k, labels == c] += (x0[k, labels == c] - x[k, labels == c]).mean(0)
        for p, a, comp in zip(att.p, att.a, att.comp):
            p, a, comp = np.asarray(p), np.asarray(a), np.asarray(comp)
            for c in np.unique(comp):
                if free[k, c]:
                    m = comp == c
                    t = ((want[k, a[m]] - x0[k, a[m]]) - (x[k, p[m]] - x0[k, p[m]])).mean(0)
                    slip = (((x0[k, p[m]] - x0[k, a[m]]) - (verts[p[m]] - verts[a[m]])) ** 2).sum()
                    ride = float(np.clip(1 - slip / ((x0[k, p[m]] - verts[p[m]]) ** 2).sum(), 0, 1)) if riding else 1.0
                    rides.append(ride)
                    centroid = (x0[k, labels == c] - x[k, labels == c]).mean(0)
                    want[k, labels == c] += ride * t + (1 - ride) * centroid
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    if riding:  # the tooth rides the face (weight 1), the cap slides off the tooth (weight below 1)
        assert rides[0] > 0.99 and min(rides) < 0.5


def _plateau(verts, centre, d, inner=0.9, outer=1.6):
    """Displacement ``d`` within ``inner`` of ``centre`` (xy), tapering (cos²) to zero at ``outer``."""
    r = np.linalg.norm(verts[:, :2] - np.asarray(centre)[:2], axis=1)
    s = np.clip((r - inner) / (outer - inner), 0.0, 1.0)
    return (np.cos(0.5 * np.pi * s) ** 2)[:, None] * np.asarray(d)


def _dt_translated(verts, pose, target, tris):
    """DT with every floating part translated by its attachment alone (``riding=False``)."""
    import jax.numpy as jnp

    from ctjax._pipelines.ct import cached_topology
    from ctjax._pipelines.dt import dt_apply
    from ctjax._solve.system import PoissonSystem

    topo = cached_topology(tris, len(verts))
    system = PoissonSystem.assemble(jnp.asarray(target), topo, attachment=attachment(target, topo, riding=False))
    x, _ = dt_apply(system, jnp.asarray(verts), jnp.asarray(pose)[None], jnp.asarray(target), None,
                    jnp.asarray(1.0), "direct")
    return np.asarray(x[0])


def test_a_part_carried_with_the_surface_is_placed_by_its_attachment():
    """A tooth that the source moves exactly with the lip over it (a translation, the lip's plateau
    covering every attachment pair) rides it fully: placed as by its attachment alone, which on the
    scaled target is exact (``S ×`` the pose), and rigid."""
    tooth = np.array([2.0, 1.0, -0.45])
    verts, tris, part = _head([tooth])
    d = np.array([0.0, -0.4, 0.15])
    pose = verts + _plateau(verts, tooth, d) * (part == 0)[:, None]
    pose = _carry(pose, part, 1, np.eye(3), d, tooth)
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, solver="direct")
    m = part == 1
    assert np.abs(out - _dt_translated(verts, pose, S * verts, tris)).max() < 1e-12  # measured 0
    assert np.abs(out[m] - S * pose[m]).max() < 1e-9  # measured 3e-13
    assert _procrustes(S * verts[m], out[m])[1] < 1e-9


def test_a_part_sliding_past_the_surface_keeps_its_own_motion():
    """A part that the source moves by ``d`` while the lip over it moves the other way (the slip
    larger than its own motion: the eye-blend meshes against the lids) does not ride the lip: it keeps
    the source's motion (the start ``x0``) instead of taking the lip's correction, and stays rigid."""
    tooth = np.array([2.0, 1.0, -0.45])
    verts, tris, part = _head([tooth])
    d, e = np.array([0.0, 0.2, 0.05]), np.array([0.0, -0.3, 0.1])
    pose = verts + _plateau(verts, tooth, e) * (part == 0)[:, None]
    pose = _carry(pose, part, 1, np.eye(3), d, tooth)
    out = ctjax.deformation_transfer(verts, pose, S * verts, tris, solver="direct")
    m = part == 1
    assert np.abs(out[m] - (S * verts[m] + d)).max() < 1e-9  # measured 2e-13
    assert _procrustes(S * verts[m], out[m])[1] < 1e-9
    # translated by the attachment alone it would take the lip's correction, (S - 1) e (measured 0.072)
    simple = _dt_translated(verts, pose, S * verts, tris)
    assert np.abs(simple[m] - (S * verts[m] + d) - (S - 1) * e).max() < 1e-9


def _stitched_strip(base):
    """A strip standing on the grid (6 columns × 4 rows, rows 0.15 apart in z) whose bottom row shares
    the positions of the grid vertices ``base`` (separate vertices): ``(verts, tris)``, bottom row first."""
    grid, _ = _grid()
    rows = [grid[base] + [0.0, 0.0, 0.15 * i] for i in range(4)]
    n = len(base)
    i = np.arange(n - 1)
    quads = [(r * n + i, r * n + i + 1, (r + 1) * n + i + 1, (r + 1) * n + i) for r in range(3)]
    tris = np.concatenate([np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, dd], 1)]) for a, b, c, dd in quads])
    return np.concatenate(rows), tris


@pytest.mark.parametrize("opening", [0.0, 0.08])
def test_a_part_stitched_to_the_surface_keeps_to_it(opening):
    """A strip whose bottom row shares the positions of a row of the surface (the lashes or occlusion
    meshes on the lid margin), moved by the source with the surface under it (``opening``: and off
    it, as a key opens a seam), onto a target stretched and bent (so that DT's strip and surface
    disagree at the seam): its shared vertices keep exactly the source's relation to the surface's
    solved positions (together, or opened by the source's amount), its farthest row keeps the
    source's motion on average; the closeness weight is 1 on the shared row and 0 on the farthest,
    whatever the scale."""
    grid, grid_tris = _grid()
    base = 14 * 5 + np.arange(4, 10)  # row 5, columns 4-9
    strip, strip_tris = _stitched_strip(base)
    verts = np.concatenate([grid, strip])
    tris = np.concatenate([grid_tris, strip_tris + len(grid)])
    centre, d = grid[base].mean(0), np.array([0.1, -0.3, 0.2])
    disp = _lip(verts[:len(grid)], centre, d, sigma=0.8)
    opened = np.array([0.0, 0.5, -1.0]) * opening
    pose = verts + np.concatenate([disp, np.tile(disp[base], (4, 1)) + opened])  # each column with its base
    topo = Topology.build(tris, len(verts))
    near = np.asarray(attachment(S * verts, topo).near)[len(grid):].reshape(4, len(base))
    assert np.allclose(near[0], 1.0) and np.allclose(near[3], 0.0) and np.all(np.diff(near, axis=0) < 0)
    assert np.allclose(near, np.asarray(attachment(verts, topo).near)[len(grid):].reshape(4, -1), rtol=0, atol=1e-12)
    target = verts * [1.0, 1.3, 1.0] + np.c_[np.zeros((len(verts), 2)), 0.15 * (verts[:, 0] - 2) ** 2]
    out = ctjax.deformation_transfer(verts, pose, target, tris, solver="direct")
    shared = len(grid) + np.arange(len(base))
    gap = np.abs(out[shared] - out[base] - opened).max()
    assert gap < 1e-12 * np.linalg.norm(d)  # measured 0
    top = len(grid) + 3 * len(base) + np.arange(len(base))
    start = target + (pose - verts)
    # the farthest row keeps the source's motion on average (measured 5e-16 |d|)
    assert np.linalg.norm((out[top] - start[top]).mean(0)) < 1e-9 * np.linalg.norm(d)
    # translated as a whole by its attachment, the strip takes the surface's correction there too
    # (0.13 |d|) and leaves its shared row off the surface by the strip's own DT shape (0.018 |d|)
    simple = _dt_translated(verts, pose, target, tris)
    assert np.linalg.norm((simple[top] - start[top]).mean(0)) > 0.1 * np.linalg.norm(d)
    assert np.abs(simple[shared] - simple[base] - opened).max() > 0.01 * np.linalg.norm(d)


def test_riding_placement_gradients_match_finite_differences():
    """The placement with riding weights strictly between 0 and 1 (a tooth that slides a little on
    the face, a cap that slides on the tooth) is differentiable in the start ``x0`` and the solution:
    directional derivatives match central differences, and are finite where a part rides fully."""
    import jax
    import jax.numpy as jnp

    from ctjax._solve.parts import place_floating, riding_weights

    tooth, cap = np.array([2.0, 1.0, -0.45]), np.array([2.0, 1.0, -1.2])
    verts, tris, part = _head([tooth, cap])
    topo = Topology.build(tris, len(verts))
    att = attachment(verts, topo)
    labels = np.asarray(topo.components)
    rng = np.random.default_rng(7)
    x = jnp.asarray(verts + 0.1 * rng.standard_normal((2, len(verts), 3)))
    u = 0.2 * rng.standard_normal((2, 1, 3))
    x0 = np.asarray(verts + u + 0.1 * rng.standard_normal((2, len(verts), 3)))
    x0[1, part < 2] = verts[part < 2] + u[1]  # input 1: the tooth moved exactly with the face
    x0[0, part == 2] += 0.15 * rng.standard_normal(3)  # the cap slides on the tooth
    x0[1, part == 2] = verts[part == 2] + 2 * u[1]  # by as much as the tooth moves: weight 3/4
    x0 = jnp.asarray(x0)
    free = jnp.asarray(np.isin(np.arange(topo.n_components), labels[part > 0])[None].repeat(2, 0))
    comps = [labels[part == 1][0], labels[part == 2][0]]
    ride = np.asarray(riding_weights(x0, att, topo.n_components))[:, comps]
    assert np.all((ride[0] > 0.05) & (ride[0] < 0.999)) and np.isclose(ride[1, 1], 0.75)  # inside
    assert ride[1, 0] == 1.0
    cot = jnp.asarray(rng.standard_normal(x.shape))
    loss = lambda xx, s: jnp.sum(cot * place_floating(xx, s, free, topo, att))  # noqa: E731
    gx, g0 = jax.grad(loss, argnums=(0, 1))(x, x0)
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(g0))
    h = 1e-6
    for _ in range(3):
        dx, d0 = (jnp.asarray(rng.standard_normal(x.shape)) for _ in range(2))
        fd = (loss(x + h * dx, x0 + h * d0) - loss(x - h * dx, x0 - h * d0)) / (2 * h)
        g = jnp.sum(gx * dx) + jnp.sum(g0 * d0)
        assert abs(float(g - fd)) <= 1e-8 * max(abs(float(fd)), 1.0)


def test_stitched_placement_gradients_match_finite_differences():
    """The stitch (a strip sharing a row of positions with the surface, riding it) is linear in the
    solution and the start: directional derivatives of the placement match central differences."""
    import jax
    import jax.numpy as jnp

    from ctjax._solve.parts import place_floating

    grid, grid_tris = _grid()
    base = 14 * 5 + np.arange(4, 10)
    strip, strip_tris = _stitched_strip(base)
    verts = np.concatenate([grid, strip])
    tris = np.concatenate([grid_tris, strip_tris + len(grid)])
    topo = Topology.build(tris, len(verts))
    att = attachment(verts, topo)
    assert sum(v.shape[0] for v in att.stitch_v) == len(strip)  # every strip vertex is stitched
    rng = np.random.default_rng(3)
    x = jnp.asarray(verts + 0.05 * rng.standard_normal((2, len(verts), 3)))
    x0 = jnp.asarray(verts + 0.2 * rng.standard_normal((2, 1, 3)) + 0.03 * rng.standard_normal((2, len(verts), 3)))
    assert np.asarray(topo.components)[len(grid)] == 1  # the strip: component 1, floating
    free = jnp.asarray(np.array([[False, True]] * 2))
    cot = jnp.asarray(rng.standard_normal(x.shape))
    loss = lambda xx, s: jnp.sum(cot * place_floating(xx, s, free, topo, att))  # noqa: E731
    gx, g0 = jax.grad(loss, argnums=(0, 1))(x, x0)
    h = 1e-6
    for _ in range(3):
        dx, d0 = (jnp.asarray(rng.standard_normal(x.shape)) for _ in range(2))
        fd = (loss(x + h * dx, x0 + h * d0) - loss(x - h * dx, x0 - h * d0)) / (2 * h)
        assert abs(float(jnp.sum(gx * dx) + jnp.sum(g0 * d0) - fd)) <= 1e-8 * max(abs(float(fd)), 1.0)
