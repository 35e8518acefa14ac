"""The invariants of docs/method.md on a small generated mesh, and the public API's behaviour."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Toy, smooth_field

import ctjax


@pytest.fixture(scope="module")
def model(toy):
    return ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, method="paper")


@pytest.mark.slow
def test_dt_onto_source_reproduces_poses(toy):
    """Invariant 1: DT onto the source itself reproduces every source pose (to solver tolerance)."""
    for solver in ("direct", "cg"):
        out = ctjax.deformation_transfer(toy.rest, toy.rough_train, toy.rest, toy.tris, solver=solver)
        np.testing.assert_allclose(out, toy.rough_train, atol=1e-7)


def test_dt_single_pose_shape_and_anchor_hold(toy):
    pose = toy.rest.copy()
    pose[:40] += smooth_field(toy.rest, np.random.default_rng(3))[:40]  # vertices >= 40 stay still
    out = ctjax.deformation_transfer(toy.rest, pose, toy.rest * 1.5, toy.tris)
    assert out.shape == pose.shape
    # the static vertices are anchors held at the target's rest positions (measured drift 3e-15)
    drift = np.linalg.norm(out[60:] - 1.5 * toy.rest[60:], axis=1)
    assert drift.max() < 3e-14


@pytest.mark.slow
def test_identity_training_gives_input_back(toy):
    """Invariant 2: F_m = R_m for all m → every mapping is the identity, output = rough input."""
    m = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.rough_train, method="paper")
    np.testing.assert_allclose(np.asarray(m.basis.g), np.broadcast_to(np.eye(3), m.basis.g.shape), atol=1e-12)
    for solver in ("direct", "cg"):
        out = m.transfer(toy.inputs, solver=solver)
        np.testing.assert_allclose(out, toy.inputs, atol=1e-7)


def test_training_input_gives_one_hot_and_fine(model, toy):
    """Invariant 3: input Y = R_m → coefficients one-hot at m and output F_m."""
    out, info = model.transfer(toy.rough_train, return_info=True)
    c = np.asarray(info.coefficients)  # (M, R, M)
    # regions where the training displacements are independent (full-rank B_r)
    memb = np.asarray(model.membership) > 0
    disp = toy.rough_disp
    full = [r for r in range(model.n_regions)
            if np.linalg.matrix_rank(disp[:, memb[r]].reshape(len(disp), -1), tol=1e-9) == len(disp)]
    assert len(full) >= 12
    eye = np.eye(toy.rough_train.shape[0])
    for r in full:
        np.testing.assert_allclose(c[:, r], eye, atol=1e-8)
    np.testing.assert_allclose(out, toy.fine_train, atol=1e-6)


@pytest.mark.slow
def test_zero_weights_give_input(model, toy):
    """Invariant 4: zero weights → identity mappings → output = input, in every blend mode."""
    zero = np.zeros((model.n_regions, model.n_examples))
    for blend in ("slerp", "log", "linear"):
        out = model.transfer(toy.inputs, coefficients=zero, blend=blend)
        np.testing.assert_allclose(out, toy.inputs, atol=1e-7)


def test_zero_input_gives_zero_weights(model, toy):
    _, info = model.transfer(toy.rest, return_info=True)
    np.testing.assert_array_equal(np.asarray(info.coefficients), 0.0)


def test_regions_default_sixteen_deterministic(toy):
    """Invariant 5: every triangle has one region; deterministic; 16 by default."""
    a = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, method="paper")
    b = ctjax.CharacterTransfer.fit(toy.rest.copy(), toy.tris.copy(), toy.rough_train.copy(), toy.fine_train.copy(),
                                    method="paper")
    ra, rb = np.asarray(a.regions), np.asarray(b.regions)
    assert ra.shape == (len(toy.tris),)
    np.testing.assert_array_equal(ra, rb)
    assert sorted(np.unique(ra)) == list(range(16))
    assert np.asarray(a.region_levels).shape == (4, len(toy.tris))
    # each level refines the previous one
    lv = np.asarray(a.region_levels)
    for lev in range(1, 4):
        for r in np.unique(lv[lev]):
            assert len(np.unique(lv[lev - 1][lv[lev] == r])) == 1


def test_regions_options(model, toy):
    from ctjax._stages.segment import segment

    single = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, regions="single",
                                         method="paper")
    assert single.n_regions == 1
    np.testing.assert_array_equal(np.asarray(single.regions), 0)
    # one level is the first split of the default 4-level tree
    two = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, levels=1, method="paper")
    np.testing.assert_array_equal(np.asarray(two.regions), np.asarray(model.region_levels)[0])
    assert two.n_regions == 2 and np.asarray(two.region_levels).shape == (1, len(toy.tris))
    # segment_on="rough": the tree of the rough displacements, not of the fine ones (a different tree here)
    rough_seg = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, segment_on="rough",
                                            method="paper")
    want, _ = segment(toy.rest, toy.tris, toy.rough_train - toy.rest, levels=4, lambdas=(1, 2, 3, 4))
    np.testing.assert_array_equal(np.asarray(rough_seg.regions), np.asarray(want))
    assert not np.array_equal(np.asarray(rough_seg.regions), np.asarray(model.regions))
    # lambdas reach the segmentation: geometry weights of zero give the feature-only tree
    flat = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, levels=2, lambdas=(0, 0),
                                       method="paper")
    want, _ = segment(toy.rest, toy.tris, toy.fine_train - toy.rest, levels=2, lambdas=(0, 0))
    np.testing.assert_array_equal(np.asarray(flat.regions), np.asarray(want))
    hand = (toy.rest[toy.tris].mean(1)[:, 0] > 0).astype(int)
    m = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, regions=hand, method="paper")
    np.testing.assert_array_equal(np.asarray(m.regions), hand)


def test_blended_mappings_have_positive_det(model, toy):
    """Invariant 6: det G > 0 for every blended mapping, for any weights in the box."""
    from _blend import blend_every

    rng = np.random.default_rng(1)
    for _ in range(5):
        w = jnp.asarray(rng.uniform(0, 1, size=(len(toy.tris), model.n_examples)))
        g = blend_every(model.basis.rot_log, model.basis.stretch_log, model.basis.g, w, "slerp")
        assert np.all(np.linalg.det(np.asarray(g)) > 0)


@pytest.mark.slow
def test_solvers_agree(model, toy):
    a = model.transfer(toy.inputs, solver="direct")
    b = model.transfer(toy.inputs, solver="cg")
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_single_input_shape_and_info(model, toy):
    out, info = model.transfer(toy.inputs[0], return_info=True)
    assert out.shape == toy.inputs[0].shape
    assert info.coefficients.shape == (1, model.n_regions, model.n_examples)
    assert info.anchors.shape == (1, len(toy.rest))
    assert bool(np.asarray(info.anchors).any())


@pytest.mark.slow
def test_fixed_anchors_are_held(model, toy):
    idx = np.array([0, 5, 77])
    out = model.transfer(toy.inputs, anchors=idx, anchor_weight=1e6)
    np.testing.assert_allclose(out[:, idx], toy.inputs[:, idx], atol=1e-4)


@pytest.mark.slow
def test_pure_function_matches_model(model, toy):
    out_model = model.transfer(toy.inputs, solver="cg")
    out, info = ctjax.character_transfer(toy.rest, toy.tris, toy.rough_train, toy.fine_train, toy.inputs,
                                         np.asarray(model.regions))
    np.testing.assert_allclose(np.asarray(out), out_model, atol=1e-7)


@pytest.mark.slow
def test_pure_function_promotes_a_float32_rest(model, toy):
    """A float32 rest (data stored as float32, like the benchmark scenario) with float64 shapes: the
    pure function computes in float64, as with a float64 rest of the same values, eager and under jit
    (it used to assemble and solve the vertex system in float32: outputs off by ~1e-2 on the ICT face)."""
    rest32 = toy.rest.astype(np.float32)
    regions = np.asarray(model.regions)

    def run(rest):
        return ctjax.character_transfer(rest, toy.tris, toy.rough_train, toy.fine_train, toy.inputs, regions,
                                        solver="cg")[0]  # CG: the larger error (direct was off too)

    want = np.asarray(run(rest32.astype(np.float64)))
    got = run(rest32)
    assert got.dtype == np.float64
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda r: run(r))(rest32)), want, rtol=0, atol=1e-9)
    # every array float32: the caller's dtype is kept, and the float32 solve says so
    f32 = [a.astype(np.float32) for a in (toy.rough_train, toy.fine_train, toy.inputs)]
    with pytest.warns(ctjax.Float32SolveWarning, match="runs in float32"):
        out32 = ctjax.character_transfer(rest32, toy.tris, *f32, regions, solver="direct")[0]
    assert out32.dtype == np.float32


@pytest.mark.slow
def test_ct_beats_dt_on_toy_style():
    """With a consistent style (fine = rough + a fixed smooth exaggeration scaled by the weights),
    CT recovers much of it: its error is below the rough input's."""
    t = Toy(seed=4)
    rng = np.random.default_rng(9)
    w = rng.uniform(0, 1, size=(6, t.rough_disp.shape[0]))
    rough = t.rest + np.einsum("km,mvc->kvc", w, t.rough_disp)
    truth = rough + np.einsum("km,mvc->kvc", w, t.style)
    m = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions="single", method="paper")
    out = m.transfer(rough)

    def rmse(a):
        return np.sqrt(((a - truth) ** 2).sum(-1).mean())

    assert rmse(out) < 0.5 * rmse(rough)


def test_drop_degenerate(toy):
    rest = toy.rest.copy()
    tris = np.concatenate([toy.tris, [[0, 1, 2]]])  # collinear vertices 0, 1, 2 of the first grid row
    rest[2] = rest[0] + 2 * (rest[1] - rest[0])
    with pytest.raises(ctjax.InputError, match=f"triangle {len(toy.tris)}"):
        ctjax.CharacterTransfer.fit(rest, tris, toy.rough_train, toy.fine_train, method="paper")
    m = ctjax.CharacterTransfer.fit(rest, tris, toy.rough_train, toy.fine_train, drop_degenerate=True, method="paper")
    np.testing.assert_array_equal(np.asarray(m.triangles), toy.tris)
    np.testing.assert_array_equal(np.asarray(m.kept_triangles), np.arange(len(toy.tris)))
    # the same model as on the mesh without the degenerate triangle (vertex 2 moved along the row only:
    # shapes given relative to the moved rest)
    shift = rest - toy.rest
    clean = ctjax.CharacterTransfer.fit(rest, toy.tris, toy.rough_train, toy.fine_train, method="paper")
    np.testing.assert_array_equal(np.asarray(m.regions), np.asarray(clean.regions))
    np.testing.assert_allclose(m.transfer(toy.inputs + shift), clean.transfer(toy.inputs + shift), rtol=0, atol=1e-12)
    # deformation_transfer(drop_degenerate=True): the output of the clean mesh
    poses = toy.rough_train + shift
    with pytest.raises(ctjax.InputError, match=f"triangle {len(toy.tris)}"):
        ctjax.deformation_transfer(rest, poses, 1.5 * rest, tris)
    got = ctjax.deformation_transfer(rest, poses, 1.5 * rest, tris, drop_degenerate=True)
    want = ctjax.deformation_transfer(rest, poses, 1.5 * rest, toy.tris)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_float32_on_request():
    """Inside ``ctjax.precision("float32")`` the model is fitted and applied in float32 (CG too: its
    convergence check allows float32's rounding); results stay close to float64 on a small mesh."""
    t = Toy(n=8, m=2, k=2, seed=5)
    with ctjax.precision("float32"):
        m = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, levels=1, method="paper")
        out32 = m.transfer(t.inputs, solver="cg")
    assert m.rest.dtype == np.float32 and out32.dtype == np.float32
    m64 = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, levels=1, method="paper")
    out64 = m64.transfer(t.inputs)
    np.testing.assert_allclose(out32, out64, atol=1e-3)
