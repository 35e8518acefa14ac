"""The core's discrete rules and public options, each against a value worked out by hand or an
independent reference: the deterministic 2-means (its tie rules, an all-equal cluster, the relabelling
of region ids), the default anchor rule and its fallback, the coefficient box (SciPy's bounded least
squares, for the default box and ``bounds=``), and a region whose training shapes do not move."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import smooth_field
from scipy.optimize import lsq_linear

import ctjax
from ctjax._solve.system import static_anchors
from ctjax._stages.segment import segment, two_means

# ---------------------------------------------------------------- 2-means and the region tree


def test_two_means_ties_go_to_the_lowest_index_seed_and_to_cluster_0():
    """Worked by hand: the centroid is 0, points 0 and 1 tie as the farthest from it (seed c0 = point 0,
    the lowest index), c1 = point 1; points 2 and 3 are equally far from both seeds and stay in cluster
    0 (a point joins 1 only when strictly closer). Then c0 = 1/3, c1 = -1: stable."""
    p = np.array([[1.0], [-1.0], [0.0], [0.0]])
    np.testing.assert_array_equal(two_means(p), [0, 1, 0, 0])
    np.testing.assert_array_equal(two_means(p[[1, 0, 2, 3]]), [0, 1, 0, 0])  # the seeds follow the order


def test_two_means_lloyd_moves_points_between_clusters():
    """Worked by hand: seeds 0 (the farthest from the mean 6.02) and 10 (the first of the two); the first
    assignment puts 5.2 with 10 (4.8 away against 5.2), the centroids become 2.45 and 8.4, and 5.2
    moves to cluster 0 (2.75 away against 3.2); then nothing moves."""
    p = np.array([[0.0], [4.9], [5.2], [10.0], [10.0]])
    np.testing.assert_array_equal(two_means(p), [0, 0, 0, 1, 1])


def test_two_means_all_equal_or_single_point_stays_whole():
    np.testing.assert_array_equal(two_means(np.ones((5, 4))), 0)
    np.testing.assert_array_equal(two_means(np.ones((1, 4))), 0)


def _disjoint_triangles(values):
    """Triangles with their own three vertices each; triangle i's vertices move by ``(values[i], 0, 0)``."""
    t = len(values)
    rest = np.concatenate([np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]) + [3.0 * i, 0, 0] for i in range(t)])
    tris = np.arange(3 * t).reshape(t, 3)
    disp = np.repeat(np.asarray(values, np.float64), 3)[:, None] * [1.0, 0.0, 0.0]
    return rest, tris, disp[None]


def test_segment_keeps_an_all_equal_region_whole_and_relabels_the_ids():
    """Worked by hand, no geometry weight: level 1 splits {0, 0} from {1, 1.2, 1.5, 1.6}; at level 2 the
    equal pair stays whole (code 0) and the rest splits into {1, 1.2} and {1.5, 1.6} (codes 2, 3): the
    ids 0, 2, 3 are relabelled 0, 1, 2 in increasing order."""
    rest, tris, disp = _disjoint_triangles([0.0, 0.0, 1.0, 1.2, 1.5, 1.6])
    regions, per_level = segment(rest, tris, disp, levels=2, lambdas=(0.0, 0.0))
    np.testing.assert_array_equal(per_level[0], [0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(per_level[1], [0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(regions, [0, 0, 1, 1, 2, 2])
    regions, per_level = segment(rest, tris, disp, levels=0)
    np.testing.assert_array_equal(regions, 0)
    assert per_level == []


# ---------------------------------------------------------------- the default anchors


def _along_x(norms):
    return jnp.asarray(np.asarray(norms, np.float64)[:, None] * [1.0, 0.0, 0.0])


def test_static_anchors_threshold_is_strictly_below_1e_6_of_the_largest():
    got = static_anchors(_along_x([1.0, 0.99e-6, 1.01e-6, 0.0, 0.5, 2e-6]))
    np.testing.assert_array_equal(np.asarray(got), [False, True, False, True, False, False])
    got = static_anchors(_along_x([4.0, 3.9e-6, 4.1e-6]))  # relative to the largest, not absolute
    np.testing.assert_array_equal(np.asarray(got), [False, True, False])


def test_static_anchors_fallback_is_the_least_moving_vertex():
    np.testing.assert_array_equal(np.asarray(static_anchors(_along_x([3.0, 2.0, 1.0, 2.0]))), [0, 0, 1, 0])
    np.testing.assert_array_equal(np.asarray(static_anchors(_along_x([2.0, 1.0, 1.0]))), [0, 1, 0])  # lowest index


@pytest.mark.slow
def test_transfer_uses_each_inputs_static_vertices_as_anchors(toy):
    m = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, regions="single")
    _, info = m.transfer(toy.inputs, return_info=True)
    n = np.linalg.norm(toy.inputs - toy.rest, axis=-1)
    np.testing.assert_array_equal(np.asarray(info.anchors), n < 1e-6 * n.max(axis=1, keepdims=True))


# ---------------------------------------------------------------- the coefficient box


def _scipy_coefficients(membership, rest, rough_train, inputs, bounds):
    """Per region and input: argmin ‖B_r w − d_r‖² over the box, by SciPy's BVLS (None: rank-deficient B_r)."""
    b, d = rough_train - rest, inputs - rest
    out = np.full((len(inputs), len(membership), len(b)), np.nan)
    for r, memb in enumerate(membership > 0):
        a = b[:, memb].reshape(len(b), -1).T
        if np.linalg.matrix_rank(a, tol=1e-9) < len(b):
            continue
        for k in range(len(d)):
            out[k, r] = lsq_linear(a, d[k][memb].ravel(), bounds=bounds, method="bvls", tol=1e-15).x
    return out


@pytest.fixture(scope="module")
def outside(toy):
    """Inputs whose weights leave the box, plus a little off-span noise: some coefficients at the bounds."""
    w = np.array([[-0.4, 0.5, 1.3], [0.3, 1.6, -0.2], [0.5, 0.5, 0.5], [2.5, -1.0, 0.2]])
    rng = np.random.default_rng(5)
    return toy.rest + np.einsum("km,mvc->kvc", w, toy.rough_disp) + np.stack(
        [smooth_field(toy.rest, rng, 0.02) for _ in range(len(w))])


@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-0.5, 2.0)])
def test_region_coefficients_are_the_box_least_squares(toy, outside, bounds):
    """The stage itself (cheap: no fit, no vertex solve), on the two halves of the mesh."""
    from ctjax._stages.coefficients import normal_equations, region_coefficients, region_membership

    regions = (toy.rest[toy.tris].mean(1)[:, 0] > 0).astype(np.int32)
    memb = region_membership(regions, toy.tris, len(toy.rest), 2)
    h, g = normal_equations(jnp.asarray(memb), jnp.asarray(toy.rest), jnp.asarray(toy.rough_train),
                            jnp.asarray(outside))
    got = np.asarray(region_coefficients(h, g, bounds))
    want = _scipy_coefficients(memb, toy.rest, toy.rough_train, outside, bounds)
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-13)  # measured 2.8e-14 (through the model, below)
    lo, hi = bounds
    assert np.isin(got, bounds).any() and ((got > lo) & (got < hi)).any()
    # a region whose training shapes do not move (H = 0, g = 0): exactly zero weights
    zero = np.asarray(region_coefficients(jnp.zeros((1, 3, 3)), jnp.zeros((4, 1, 3)), bounds))
    np.testing.assert_array_equal(zero, np.clip(0.0, lo, hi))


@pytest.mark.slow
@pytest.mark.parametrize("bounds", [(-0.5, 2.0)])  # fit(bounds=) and character_transfer(bounds=), end to end
def test_coefficients_are_the_box_least_squares(toy, outside, bounds):
    m = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, levels=2, bounds=bounds)
    _, info = m.transfer(outside, return_info=True)
    got = np.asarray(info.coefficients)
    want = _scipy_coefficients(np.asarray(m.membership), toy.rest, toy.rough_train, outside, bounds)
    full = ~np.isnan(want[0, :, 0])
    assert full.sum() >= 3
    np.testing.assert_allclose(got[:, full], want[:, full], rtol=0, atol=3e-13)  # measured 2.8e-14
    lo, hi = bounds
    assert got.min() >= lo and got.max() <= hi
    assert np.isin(got[:, full], bounds).any() and ((got[:, full] > lo) & (got[:, full] < hi)).any()
    # the pure function with the same box: the same coefficients
    _, pure = ctjax.character_transfer(toy.rest, toy.tris, toy.rough_train, toy.fine_train, outside,
                                       np.asarray(m.regions), bounds=bounds, solver="direct")
    np.testing.assert_allclose(np.asarray(pure.coefficients), got, rtol=0, atol=1e-14)  # measured 0


@pytest.mark.slow
def test_a_region_whose_training_shapes_do_not_move_gets_zero_weights(toy, outside):
    """The bottom strip (y < -0.8) is still in every training shape (``smooth_field``): its region's
    ``B`` is zero, and its coefficients are exactly 0 for any input (finite outputs)."""
    y = toy.rest[toy.tris][:, :, 1]
    hand = (y < -0.8).all(1).astype(int)
    assert 0 < hand.sum() < len(hand)
    m = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, regions=hand)
    out, info = m.transfer(outside, return_info=True)
    c = np.asarray(info.coefficients)
    np.testing.assert_array_equal(c[:, 1], 0.0)
    assert (c[:, 0] > 0).any() and np.all(np.isfinite(out))


# ---------------------------------------------------------------- the batched deformation gradients


def test_batched_deformation_gradients_are_the_per_triangle_ones(toy):
    """The component-array path (used by the pipeline) against ``E_def E_rest⁻¹`` per triangle, with
    the fourth vertex written out here: ``v4 = v1 + n / sqrt(|n|)``."""
    from ctjax._geometry.gradients import deformation_gradient_components, rest_inverse
    from ctjax._linalg.soa import join, split

    tris = jnp.asarray(toy.tris)
    rest_inv = rest_inverse(jnp.asarray(toy.rest), tris)
    got = np.asarray(join(deformation_gradient_components(split(rest_inv), jnp.asarray(toy.inputs[:2]), tris)))

    def frame(v):
        e1, e2 = v[..., 1, :] - v[..., 0, :], v[..., 2, :] - v[..., 0, :]
        n = np.cross(e1, e2)
        return np.stack([e1, e2, n / np.sqrt(np.linalg.norm(n, axis=-1, keepdims=True))], -1)

    want = frame(toy.inputs[:2][:, toy.tris]) @ np.linalg.inv(frame(toy.rest[toy.tris]))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)  # measured 6.7e-16
