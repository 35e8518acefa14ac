"""The procedural demo faces: determinism, mesh validity, openings that open and close cleanly, the
character's individuality (fine shapes differ from Deformation Transfer's rough ones)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ctjax._demo import facegen as fg

HAS_DT = importlib.util.find_spec("ctjax._pipelines.ct") is not None


@pytest.fixture(scope="module")
def source():
    return fg.make_source_rig(0)


@pytest.fixture(scope="module")
def character():
    return fg.make_character_rig(0)


@pytest.fixture(scope="module")
def demo_weights(source):
    train_w, test_w, _ = fg._demo_weights(source.names, 0, 8)
    return train_w, test_w


def all_meshes(rig, demo_weights):
    """Every mesh the demo uses from a rig: rest, each expression, the training and test mixes."""
    train_w, test_w = demo_weights
    return np.concatenate([rig.rest[None], rig.shapes, rig.mix(train_w), rig.mix(test_w)])


# ---------------------------------------------------------------------------------- mesh helpers


def undirected_edges(tris):
    """(E,2) sorted vertex pairs, one per edge use (3T rows), and the triangle each row comes from."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    return np.sort(e, axis=1), np.tile(np.arange(len(tris)), 3)


def adjacent_pairs(tris):
    """(P,2) pairs of triangles sharing an edge."""
    e, owner = undirected_edges(tris)
    key = e[:, 0].astype(np.int64) * (tris.max() + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    k = key[order]
    same = k[1:] == k[:-1]
    return np.stack([owner[order][:-1][same], owner[order][1:][same]], axis=1)


def boundary_loops(tris):
    """Boundary edges grouped into closed loops; asserts each boundary vertex has exactly 2 of them."""
    e, _ = undirected_edges(tris)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    bnd = uniq[count == 1]
    nbrs: dict[int, list[int]] = {}
    for a, b in bnd:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))
    assert all(len(v) == 2 for v in nbrs.values()), "a boundary vertex with other than 2 boundary edges"
    seen, loops = set(), []
    for start in nbrs:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            nxt = [n for n in nbrs[cur] if n != prev][0]
            if nxt == start:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, cur = cur, nxt
        loops.append(loop)
    return loops


def triangle_quality(x, tris):
    """(T,) 4√3·area / Σ edge² (1 for equilateral, 0 for degenerate) and (T,3) unit normals."""
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=1)
    l2 = ((b - a) ** 2).sum(1) + ((c - b) ** 2).sum(1) + ((a - c) ** 2).sum(1)
    return 2.0 * np.sqrt(3.0) * area2 / l2, n / np.maximum(area2, 1e-300)[:, None]


def count_intersections(x, tris):
    """Number of (edge, triangle) pairs, not sharing a vertex, where the edge crosses the triangle."""
    e, _ = undirected_edges(tris)
    e = np.unique(e, axis=0)
    p, q = x[e[:, 0]], x[e[:, 1]]
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    # broad phase: edge midpoints near triangle centroids (a bound that cannot miss a crossing)
    mid, cen = 0.5 * (p + q), (a + b + c) / 3.0
    reach = 0.5 * np.linalg.norm(q - p, axis=1).max() + np.linalg.norm(np.stack([a, b, c]) - cen, axis=2).max()
    near = cKDTree(mid).sparse_distance_matrix(cKDTree(cen), reach * 1.001, output_type="ndarray")
    ie, it = near["i"], near["j"]
    shared = (e[ie][:, :, None] == tris[it][:, None, :]).any(axis=(1, 2))
    ie, it = ie[~shared], it[~shared]
    P, Q, A, B, C = p[ie], q[ie], a[it], b[it], c[it]

    def vol(w, x_, y, z):
        return np.einsum("ij,ij->i", x_ - w, np.cross(y - w, z - w))

    s1, s2 = vol(P, A, B, C), vol(Q, A, B, C)
    v1, v2, v3 = vol(P, Q, A, B), vol(P, Q, B, C), vol(P, Q, C, A)
    crosses = (s1 * s2 < 0) & (((v1 > 0) & (v2 > 0) & (v3 > 0)) | ((v1 < 0) & (v2 < 0) & (v3 < 0)))
    return int(crosses.sum())


def near_openings(rig, radius=1.0):
    """Triangles with a vertex within ``radius`` cm (at rest) of a lip or lid vertex."""
    seam = np.concatenate([s.ravel() for s in rig.seams.values()])
    d, _ = cKDTree(rig.rest[seam]).query(rig.rest)
    return rig.triangles[(d[rig.triangles] < radius).any(axis=1)]


# ---------------------------------------------------------------------------------- determinism


def test_same_seed_same_arrays_and_read_only(source, character):
    again_s, again_c = fg.make_source_rig(0), fg.make_character_rig(0)
    for a, b in ((source, again_s), (character, again_c)):
        np.testing.assert_array_equal(a.rest, b.rest)
        np.testing.assert_array_equal(a.shapes, b.shapes)
        np.testing.assert_array_equal(a.triangles, b.triangles)
        assert a.names == b.names == fg.EXPRESSION_NAMES
        assert a.rest.dtype == a.shapes.dtype == np.float64 and a.triangles.dtype == np.int32
        for arr in (a.rest, a.shapes, a.triangles, *a.seams.values()):
            assert not arr.flags.writeable
        with pytest.raises(ValueError):
            a.rest[0, 0] = 1.0


def test_seed_changes_geometry_not_topology(source, character):
    s1, c1 = fg.make_source_rig(1), fg.make_character_rig(1)
    np.testing.assert_array_equal(s1.triangles, source.triangles)
    np.testing.assert_array_equal(c1.triangles, source.triangles)
    assert np.abs(s1.rest - source.rest).max() > 1e-2
    assert np.abs(c1.rest - character.rest).max() > 1e-2
    assert np.abs((c1.shapes - c1.rest) - (character.shapes - character.rest)).max() > 1e-2
    _, w0, _ = fg._demo_weights(source.names, 0, 8)
    _, w1, _ = fg._demo_weights(source.names, 1, 8)
    n = len(source.names)
    np.testing.assert_array_equal(w0[:n], np.eye(n))
    assert not np.array_equal(w0[n:], w1[n:])
    np.testing.assert_array_equal(w0, fg._demo_weights(source.names, 0, 8)[1])
    assert ((w0[n:] > 0).sum(axis=1) == 4).all() and w0[n:].max() <= 1.0 and w0[n:][w0[n:] > 0].min() >= 0.2


def test_resolutions():
    coarse = fg.make_source_rig(0, "coarse")
    assert 1000 < len(coarse.rest) < len(fg.make_source_rig(0).rest)
    with pytest.raises(ValueError, match="resolution"):
        fg.make_source_rig(0, "huge")
    with pytest.raises(ValueError, match="spacing"):
        fg.make_source_rig(0, 0.01)


# ---------------------------------------------------------------------------------- mesh validity


def test_size_and_proportions(source, character):
    v = len(source.rest)
    assert 3000 <= v <= 8000
    assert source.shapes.shape == (len(fg.EXPRESSION_NAMES), v, 3) and len(fg.EXPRESSION_NAMES) >= 12
    assert character.rest.shape == source.rest.shape
    assert np.bincount(source.triangles.ravel(), minlength=v).min() > 0  # every vertex used
    # inner eye corners ~3.5 cm apart (the seams' innermost lid vertices, one column in)
    inner = source.rest[source.seams["eye_L"][0, 0], 0] - source.rest[source.seams["eye_R"][-1, 0], 0]
    assert 3.0 < inner < 4.5
    width, height = np.ptp(source.rest[:, 0]), np.ptp(source.rest[:, 1])
    assert 12.0 < width < 17.0 and 17.0 < height < 22.0
    # the character is clearly different: a snout in front, bigger eyes, a wider mouth
    def span(rig, seam):
        return np.ptp(rig.rest[rig.seams[seam].ravel(), 0])

    assert character.rest[:, 2].max() > source.rest[:, 2].max() + 1.0
    assert span(character, "eye_L") > 1.25 * span(source, "eye_L")
    assert span(character, "mouth") > 1.2 * span(source, "mouth")


def test_winding_consistent_and_edge_manifold(source):
    tris = source.triangles
    directed = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed), "a directed edge is used twice"
    _, counts = np.unique(undirected_edges(tris)[0], axis=0, return_counts=True)
    assert counts.max() <= 2
    assert (tris[:, 0] != tris[:, 1]).all() and (tris[:, 1] != tris[:, 2]).all() and (tris[:, 0] != tris[:, 2]).all()


def test_counter_clockwise_seen_from_outside(source, character):
    # The source is a graph over a vertical cylinder: its outward normals point away from the axis.
    _, n = triangle_quality(source.rest, source.triangles)
    c = source.rest[source.triangles].mean(axis=1)
    radial = np.stack([c[:, 0], np.zeros(len(c)), c[:, 2] - 2.5], axis=1)
    assert ((n * radial).sum(axis=1) > 0).all()
    _, n_c = triangle_quality(character.rest, character.triangles)
    assert (n_c[:, 2] > 0).mean() > 0.95


def test_openings_exist_at_rest(source, character):
    loops = boundary_loops(source.triangles)
    assert len(loops) == 4  # the outline, the mouth, two eyes
    sizes = sorted(len(loop) for loop in loops)
    assert sizes[-1] > 100  # the outline
    for rig in (source, character):
        for name, seam in rig.seams.items():
            gap = rig.rest[seam[:, 0], 1] - rig.rest[seam[:, 1], 1]
            assert (gap > 1e-3).all(), name
            mid = gap[len(gap) // 2]
            if name == "mouth":
                assert 0.02 < mid < 0.3  # lips parted by a small gap
            else:
                assert 0.7 < mid < 2.0  # an eye opening of about 1 cm


@pytest.mark.parametrize("which", ["source", "character"])
def test_no_degenerate_or_folded_triangles(which, request, demo_weights):
    rig = request.getfixturevalue(which)
    pairs = adjacent_pairs(rig.triangles)
    rest_q, _ = triangle_quality(rig.rest, rig.triangles)
    for i, x in enumerate(all_meshes(rig, demo_weights)):
        q, n = triangle_quality(x, rig.triangles)
        assert q.min() > 0.2, f"mesh {i}: a near-degenerate triangle (quality {q.min():.3f})"
        assert q.min() > 0.5 * rest_q.min()
        fold = (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(axis=1)
        assert fold.min() > 0.2, f"mesh {i}: neighbouring triangles fold over ({fold.min():.3f})"


# ---------------------------------------------------------------------------------- the mechanisms


def test_mirror_symmetry(source, character):
    rest = source.rest
    d, perm = cKDTree(rest).query(rest * [-1.0, 1.0, 1.0])
    assert d.max() < 1e-9
    for rig in (source, character):
        for k, name in enumerate(rig.names):
            other = name[:-1] + {"L": "R", "R": "L"}[name[-1]] if name[-2:] in ("_L", "_R") else name
            other = {"jawLeft": "jawRight", "jawRight": "jawLeft"}.get(name, other)
            mirrored = rig.shapes[rig.names.index(other)][perm] * [-1.0, 1.0, 1.0]
            np.testing.assert_allclose(rig.shapes[k], mirrored, atol=1e-9, err_msg=name)


def test_expressions_move_locally_and_leave_anchors(source, character):
    for rig in (source, character):
        disp = np.linalg.norm(rig.shapes - rig.rest, axis=-1)  # (N, V)
        assert (disp.max(axis=1) > 0.2).all()
        # plenty of exactly-still vertices in each expression: Deformation Transfer's default anchors
        assert ((disp == 0.0).mean(axis=1) > 0.3).all()
        x = rig.rest[:, 0]
        for k, name in enumerate(rig.names):
            if name.endswith("_L") and not name.startswith("jaw"):
                assert disp[k][x < -0.5].max() == 0.0, name  # a left expression leaves the right side
        jaw = disp[rig.names.index("jawOpen")]
        upper = (rig.rest[:, 1] > 3.5) | ((rig.rest[:, 1] > 0.0) & (np.abs(rig.rest[:, 0]) < 4.0))
        assert jaw[upper].max() == 0.0  # the upper face stays still in jawOpen


def test_mix_is_linear(source):
    w = np.zeros(len(source.names))
    np.testing.assert_allclose(source.mix(w), source.rest)
    for k in (0, 7, 11):
        np.testing.assert_allclose(source.mix(np.eye(len(w))[k]), source.shapes[k], atol=1e-12)
    named = source.mix({"jawOpen": 0.5, "eyeBlink_L": 1.0})
    manual = source.rest + 0.5 * (source.shapes[source.names.index("jawOpen")] - source.rest)
    manual += source.shapes[source.names.index("eyeBlink_L")] - source.rest
    np.testing.assert_allclose(named, manual, atol=1e-12)
    with pytest.raises(KeyError):
        source.weights({"notAnExpression": 1.0})


def test_jaw_opens_the_mouth(source, character):
    for rig in (source, character):
        x = rig.shapes[rig.names.index("jawOpen")]
        seam = rig.seams["mouth"]
        gap = x[seam[:, 0], 1] - x[seam[:, 1], 1]
        assert (gap > 0.02).all()  # the lower lip stays below the upper one everywhere
        assert gap[len(gap) // 2] > 1.5  # and clearly below in the middle

    def jaw(rig):
        return np.ptp(rig.shapes[rig.names.index("jawOpen")][rig.seams["mouth"][len(rig.seams["mouth"]) // 2], 1])

    assert jaw(character) > 1.3 * jaw(source)  # the character opens wider


@pytest.mark.parametrize("eye", ["L", "R"])
def test_blink_closes_without_passing(source, character, eye):
    for rig, tol in ((source, 0.06), (character, 0.015)):
        x = rig.shapes[rig.names.index(f"eyeBlink_{eye}")]
        seam = rig.seams[f"eye_{eye}"]
        gap = x[seam[:, 0], 1] - x[seam[:, 1], 1]  # upper lid minus lower lid, per column
        assert (gap > 0.0).all() and (gap < tol).all(), gap
        assert np.linalg.norm(x[seam[:, 0]] - x[seam[:, 1]], axis=1).max() < 2 * tol
        # the other eye stays open
        other = rig.seams[f"eye_{'R' if eye == 'L' else 'L'}"]
        np.testing.assert_array_equal(x[other], rig.rest[other])
    # the character's lower lid rises to meet the upper one, the source's barely moves

    def rise(rig):
        return (rig.shapes[rig.names.index(f"eyeBlink_{eye}")] - rig.rest)[rig.seams[f"eye_{eye}"][:, 1], 1].max()

    assert rise(character) > 2.0 * rise(source) > 0.0


@pytest.mark.parametrize("which", ["source", "character"])
def test_no_self_intersection_at_lips_and_lids(which, request, demo_weights):
    rig = request.getfixturevalue(which)
    tris = near_openings(rig)
    assert len(tris) > 300
    used = np.unique(tris)
    assert count_intersections(rig.rest, tris) == 0
    for i, x in enumerate(all_meshes(rig, demo_weights)):
        if np.abs(x[used] - rig.rest[used]).max() > 0.0:  # (meshes that leave the region still are done)
            assert count_intersections(x, tris) == 0, f"mesh {i} intersects itself"


def test_intersection_check_sees_a_lid_pushed_through():
    rig = fg.make_source_rig(0, "coarse")
    k = rig.names.index("eyeBlink_L")
    x = rig.rest + 1.6 * (rig.shapes[k] - rig.rest)  # overshoot: the upper lid passes the lower one
    seam = rig.seams["eye_L"]
    assert (x[seam[:, 0], 1] < x[seam[:, 1], 1]).any()
    assert count_intersections(x, near_openings(rig)) > 0


# ---------------------------------------------------------------------------------- the scenario


@pytest.fixture(scope="module")
def scenario():
    if not HAS_DT:
        pytest.skip("ctjax._pipelines.ct (the core's Deformation Transfer) is not available")
    return fg.make_demo_scenario(0, n_mixes=3, resolution="coarse")


def test_scenario_structure(scenario):
    s = scenario
    n, v = len(s.expression_names), len(s.rest)
    k = n + 3
    assert s.train_weights.shape == (4, n) and s.test_weights.shape == (k, n)
    assert s.test_names[:n] == tuple(f"single:{e}" for e in s.expression_names)
    assert s.test_names[n:] == ("mix:0", "mix:1", "mix:2")
    for name, shape in (("rough_train", (4, v, 3)), ("fine_train", (4, v, 3)), ("rough_test", (k, v, 3)),
                        ("fine_test", (k, v, 3)), ("source_train", (4, v, 3)), ("source_test", (k, v, 3))):  # fmt: skip
        assert getattr(s, name).shape == shape, name
        assert not getattr(s, name).flags.writeable
    np.testing.assert_array_equal(s.rest, s.character.rest)
    np.testing.assert_allclose(s.fine_test, s.character.mix(s.test_weights))
    np.testing.assert_allclose(s.source_train, s.source.mix(s.train_weights))
    assert set(np.unique(s.subjective_regions)) == set(range(10))
    arrays = s.arrays()
    assert arrays["test_names"].shape == (k,) and arrays["rough_test"].shape == (k, v, 3)


def test_rough_shapes_are_valid_and_differ_from_fine(scenario):
    s = scenario
    rmse = lambda a, b: np.sqrt((np.linalg.norm(a - b, axis=-1) ** 2).mean(axis=-1))  # noqa: E731
    d_train = rmse(s.rough_train, s.fine_train)
    assert (d_train > 0.005).all(), d_train  # each training pair shows the character's individuality
    assert d_train[0] > 0.3  # the jaw most of all
    d_test = rmse(s.rough_test, s.fine_test)
    assert d_test.mean() > 0.03
    # Deformation Transfer itself moves the character like the source: rough ≈ fine in direction
    disp_r, disp_f = s.rough_test - s.rest, s.fine_test - s.rest
    norms = np.linalg.norm(disp_r, axis=(1, 2)) * np.linalg.norm(disp_f, axis=(1, 2))
    cos = (disp_r * disp_f).sum(axis=(1, 2)) / norms
    assert (cos > 0.5).all(), cos
    for x in np.concatenate([s.rough_train, s.rough_test]):
        q, _ = triangle_quality(x, s.triangles)
        assert q.min() > 0.05
