"""The default method's evidence rule and own sculpts (``ctjax._methods.displacement``): per vertex the
maps change only the share of an input's motion that the training pairs' own motion there shows (in
their span, their way, and at least half as far; the rest is DT plus the gain the skin shows), an
input equal to a training pair gets that pair's fine sculpt back and one the pairs explain only in
part gets none, the risk score, and the tolerant loss's floor. Small generated meshes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field

from ctjax._methods import displacement as S


def _numpy_explained(r, pairs):
    """Per vertex, ``(1 + ε) RR (RR + ε tr RR I)⁻¹ r`` with ``RR = Σ r_m r_mᵀ`` (NumPy, by eigenvectors)."""
    eps = S.EXPLAIN_RIDGE
    out = np.zeros_like(r)
    for v in range(r.shape[-2]):
        rr = pairs[:, v].T @ pairs[:, v]
        if np.trace(rr) == 0:
            continue
        lam, vec = np.linalg.eigh(rr)
        w = (1 + eps) * lam / (lam + eps * np.trace(rr))
        out[..., v, :] = r[..., v, :] @ (vec * w) @ vec.T
    return out


def test_explained_is_the_span_of_the_pairs_motion_at_each_vertex():
    rng = np.random.default_rng(0)
    pairs = rng.normal(size=(3, 40, 3))
    pairs[:, 5] = 0.0  # a vertex no pair moves
    pairs[1:, 6] = 0.0  # a vertex one pair moves
    pairs[2, 7] = pairs[0, 7] + pairs[1, 7]  # a vertex the pairs move in a plane
    r = rng.normal(size=(2, 40, 3))
    got = np.asarray(S.explained(jnp.asarray(r), jnp.asarray(pairs)))
    np.testing.assert_allclose(got, _numpy_explained(r, pairs), rtol=0, atol=1e-12)
    assert np.all(got[:, 5] == 0.0)
    # along the one pair, or against it: kept whole; across it: nothing
    one = pairs[0, 6]
    side = np.cross(one, rng.normal(size=3))
    x = np.stack([0.7 * one, -0.7 * one, side, side + one])[:, None, :]
    got = np.asarray(S.explained(jnp.asarray(x), jnp.asarray(pairs[:, 6:7])))
    np.testing.assert_allclose(got[:, 0], [0.7 * one, -0.7 * one, 0 * one, one], rtol=0, atol=1e-12)
    # in the plane of the pairs: kept by (1 + ε) / (1 + 2ε) at least; across the plane: nothing
    normal = np.cross(pairs[0, 7], pairs[1, 7])
    got = np.asarray(S.explained(jnp.asarray(np.stack([pairs[0, 7], normal])[:, None]), jnp.asarray(pairs[:, 7:8])))
    assert np.linalg.norm(got[0, 0]) >= (1 + S.EXPLAIN_RIDGE) / (1 + 2 * S.EXPLAIN_RIDGE) * np.linalg.norm(
        pairs[0, 7]) - 1e-12
    np.testing.assert_allclose(got[1, 0], 0.0, atol=1e-12)


def test_evidence_counts_the_motion_the_pairs_show_their_way_and_half_as_far():
    # vertex 0 moved along x, 1 not at all, 2 a little along x, 3 along +x (the input goes -x), 4 along +x by
    # a fifth of the input's motion
    pairs = np.array([[[0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.1, 0.0, 0.0], [0.02, 0.0, 0.0]]])
    r = np.array([[[0.03, 0.04, 0.0], [0.0, 0.05, 0.0], [0.0, 0.05, 0.0], [-0.05, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    got = np.asarray(S.evidence(jnp.asarray(r), jnp.asarray(pairs)))
    share = 0.03**2 / 0.05**2  # the share of the motion along the pairs' (0.36): the rest is DT there
    reach = 0.02**2 / (S.EVIDENCE_REACH * 0.1**2)  # the pairs move it a fifth as far: 0.16 of the map
    np.testing.assert_allclose(got[0], [share, 0.0, 0.0, 0.0, reach], rtol=0, atol=1e-14)
    assert np.all(np.asarray(S.evidence(jnp.zeros((1, 5, 3)), jnp.asarray(pairs))) == 0.0)
    # two pairs, one each way along x: both signs shown; half as far counts whole
    two = np.array([[[0.1, 0.0, 0.0]], [[-0.05, 0.0, 0.0]]])
    got = np.asarray(S.evidence(jnp.asarray(np.array([[[0.2, 0.0, 0.0]], [[-0.1, 0.0, 0.0]]])), jnp.asarray(two)))
    np.testing.assert_allclose(got[:, 0], [1.0, 1.0], rtol=0, atol=1e-14)


class Left:
    """A patch whose two training pairs move only its left half, along x (strengths 1 and 0.6), in a
    style that amplifies the motion 1.5x and lifts it along z."""

    def __init__(self):
        self.rest, self.tris = grid_mesh(7)
        self.left = (self.rest[:, 0] < -0.05)[:, None]
        strength = np.array([1.0, 0.6])[:, None, None]
        self.rough = self.rest + self.left * np.array([[0.1, 0.0, 0.0]]) * strength
        self.fine = self.rest + 1.5 * (self.rough - self.rest) + self.left * np.array([[0.0, 0.0, 0.02]]) * strength
        self.adj = S.vertex_adjacency(self.tris, len(self.rest))

    def gated(self, settings, confidence=None):
        return S.displacement_map(*(jnp.asarray(a) for a in (self.rest, self.rough, self.fine)), self.adj, settings,
                                  confidence)

    def apply(self, gm, x):
        return np.asarray(S.apply_map(jnp.asarray(self.rest), jnp.asarray(x), gm))


SETTINGS = S.GatedSettings(S.MapSettings(0, 1.0, None), S.MapSettings(0, 0.1, 0.03), threshold=-np.inf)


def test_evidence_rule_gives_dt_where_no_pair_moves_a_vertex_that_way_and_the_map_where_they_do():
    case = Left()
    plain = case.gated(SETTINGS)
    ruled = case.gated(SETTINGS._replace(evidence=True))
    across = case.rest + case.left * np.array([0.0, 0.04, 0.0])  # sideways at the left: no pair moves it so
    opposite = case.rest - case.left * np.array([0.05, 0.0, 0.0])  # the pairs' motion reversed: not shown
    along = case.rest + case.left * np.array([0.07, 0.0, 0.0])  # along the pairs' motion, as far as theirs
    beyond = case.rest + case.left * np.array([0.5, 0.0, 0.0])  # along it, 5x as far as the larger pair
    assert np.abs(case.apply(plain, across) - across).max() > 1e-3  # the plain map changes what no pair shows
    assert np.abs(case.apply(plain, opposite) - opposite).max() > 1e-3
    np.testing.assert_allclose(case.apply(ruled, across), across, rtol=0, atol=1e-15)
    np.testing.assert_allclose(case.apply(ruled, opposite), opposite, rtol=0, atol=1e-15)
    np.testing.assert_allclose(case.apply(ruled, along), case.apply(plain, along), rtol=0, atol=1e-12)
    assert np.abs(case.apply(ruled, along) - along).max() > 1e-2  # ... and there it is the map, not DT
    reach = (0.1**2 + 0.06**2) / (S.EVIDENCE_REACH * 0.5**2)  # the pairs' motion that way, over the input's
    np.testing.assert_allclose(case.apply(ruled, beyond), beyond + reach * (case.apply(plain, beyond) - beyond),
                               rtol=0, atol=1e-12)
    right = case.rest + (case.rest[:, 0] > 0.05)[:, None] * np.array([0.05, 0.03, 0.0])  # where no pair moves
    np.testing.assert_allclose(case.apply(ruled, right), right, rtol=0, atol=1e-15)
    # a motion partly along the pairs': that share of the map's change (per vertex between DT and the map)
    both = case.rest + case.left * np.array([0.07, 0.04, 0.0])
    share = 0.07**2 / (0.07**2 + 0.04**2)
    np.testing.assert_allclose(case.apply(ruled, both), both + share * (case.apply(plain, both) - both), rtol=0,
                               atol=1e-12)


def test_own_sculpts_return_each_training_pair_and_nothing_the_pairs_do_not_explain():
    rng = np.random.default_rng(1)
    rest, tris = grid_mesh(8)
    rough = rest + np.stack([smooth_field(rest, rng, 0.1) for _ in range(3)])
    fine = rest + 1.3 * (rough - rest) + np.stack([smooth_field(rest, rng, 0.02) for _ in range(3)])  # + correctives
    adj = S.vertex_adjacency(tris, len(rest))
    confidence = rng.uniform(0.3, 1.0, len(rest))
    settings = SETTINGS._replace(evidence=True, own_sculpts=True, dead_zone=0.01)
    gm = S.displacement_map(*(jnp.asarray(a) for a in (rest, rough, fine)), adj, settings, confidence)
    out = np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(rough), gm))
    np.testing.assert_allclose(out, fine, rtol=0, atol=1e-9)  # measured ~1e-15; the map alone misses
    without = np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(rough), gm._replace(residual=None)))
    assert np.abs(without - fine).max() > 1e-2
    # an input the pairs do not explain at all gets no residual
    new = rest + smooth_field(rest, rng, 0.1)
    r = new - rest
    mat = (rough - rest).reshape(3, -1).T
    orth = r.reshape(-1) - mat @ np.linalg.lstsq(mat, r.reshape(-1), rcond=None)[0]
    x = rest + orth.reshape(r.shape)
    np.testing.assert_allclose(np.asarray(S.own_sculpts(jnp.asarray(x - rest), *gm.residual, gm.adjacency)), 0.0,
                               atol=1e-12)
    # nor does one the pairs explain only in part (90 % of its motion: another expression sharing theirs)
    o = orth.reshape(r.shape)
    base = rough[0] - rest
    part = base + o * np.sqrt(0.1 / 0.9 * np.sum(base**2) / np.sum(o**2))
    got = np.asarray(S.own_sculpts(jnp.asarray(part[None]), *gm.residual, gm.adjacency))
    np.testing.assert_allclose(got, 0.0, atol=1e-12)
    # while a pair at half strength is the pairs' own motion: half its residual, wherever its motion is
    half = np.asarray(S.own_sculpts(jnp.asarray(0.5 * base[None]), *gm.residual, gm.adjacency))
    np.testing.assert_allclose(half[0], 0.5 * np.asarray(gm.residual[1][0]), rtol=0, atol=1e-9)


def test_evidence_and_own_sculpts_are_differentiable_and_match_finite_differences():
    rng = np.random.default_rng(2)
    rest, tris = grid_mesh(5)
    rough = rest + np.stack([smooth_field(rest, rng, 0.1) for _ in range(2)])
    fine = rest + 1.2 * (rough - rest) + np.stack([smooth_field(rest, rng, 0.02) for _ in range(2)])
    adj = S.vertex_adjacency(tris, len(rest))
    settings = SETTINGS._replace(evidence=True, own_sculpts=True)
    x0 = rest + 0.5 * (rough[0] - rest) + smooth_field(rest, rng, 0.03)
    w = jnp.asarray(rng.normal(size=x0.shape))

    @jax.jit
    def f(x, fine_train):
        gm = S.displacement_map(jnp.asarray(rest), jnp.asarray(rough), fine_train, adj, settings)
        return jnp.sum(w * S.apply_map(jnp.asarray(rest), x, gm))

    gx, gf = jax.grad(f, argnums=(0, 1))(jnp.asarray(x0), jnp.asarray(fine))
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gf)))
    for which, g, base in ((0, gx, x0), (1, gf, fine)):
        for idx in [(7, 0), (12, 2)] if which == 0 else [(0, 7, 1), (1, 12, 0)]:
            e = np.zeros_like(base)
            e[idx] = 1e-6
            args = [jnp.asarray(x0), jnp.asarray(fine)]
            hi, lo = list(args), list(args)
            hi[which], lo[which] = jnp.asarray(base + e), jnp.asarray(base - e)
            fd = (float(f(*hi)) - float(f(*lo))) / 2e-6
            assert float(np.asarray(g)[idx]) == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_gradients_are_finite_and_match_finite_differences_at_the_identity_and_at_rest():
    """A style that changes nothing (fine = rough: identity maps, zero residuals) and an input that does
    not move (every evidence weight 0): the default's map is the identity there, its gradients finite
    and equal to finite differences (the evidence rule's divisions by the input's and the pairs' motion
    are guarded)."""
    rng = np.random.default_rng(5)
    rest, tris = grid_mesh(5)
    rough = rest + np.stack([smooth_field(rest, rng, 0.1) for _ in range(2)])
    adj = S.vertex_adjacency(tris, len(rest))
    settings = SETTINGS._replace(evidence=True, own_sculpts=True)
    w = jnp.asarray(rng.normal(size=rest.shape))

    @jax.jit
    def f(x, fine_train):
        gm = S.displacement_map(jnp.asarray(rest), jnp.asarray(rough), fine_train, adj, settings)
        return jnp.sum(w * S.apply_map(jnp.asarray(rest), x, gm))

    grad = jax.jit(jax.grad(f, argnums=(0, 1)))
    gx, gf0 = (np.asarray(g) for g in grad(jnp.asarray(rest), jnp.asarray(rough)))
    np.testing.assert_allclose(gx, np.asarray(w), rtol=0, atol=1e-12)  # the identity: d out / d x = 1
    assert np.all(np.isfinite(gf0))
    x1 = rest + 0.5 * (rough[0] - rest) + smooth_field(rest, rng, 0.03)
    gf = np.asarray(grad(jnp.asarray(x1), jnp.asarray(rough))[1])
    assert np.all(np.isfinite(gf)) and np.abs(gf).max() > 1e-3
    for idx in [(0, 7, 1), (1, 12, 0), (0, 3, 2)]:
        e = np.zeros_like(rough)
        e[idx] = 1e-6
        hi, lo = (float(f(jnp.asarray(x1), jnp.asarray(rough + s * e))) for s in (1.0, -1.0))
        assert float(gf[idx]) == pytest.approx((hi - lo) / 2e-6, rel=1e-5, abs=1e-8)


def test_risk_is_the_share_of_the_motion_the_pairs_do_not_show():
    case = Left()
    gm = case.gated(SETTINGS._replace(evidence=True))
    along = case.rest + case.left * np.array([0.07, 0.0, 0.0])
    across = case.rest + case.left * np.array([0.0, 0.04, 0.0])
    both = case.rest + case.left * np.array([0.03, 0.04, 0.0])
    opposite = case.rest - case.left * np.array([0.07, 0.0, 0.0])
    still = case.rest
    got = np.asarray(S.risk(jnp.asarray(case.rest), jnp.asarray(np.stack([along, across, both, opposite, still])),
                            gm))
    np.testing.assert_allclose(got, [0.0, 1.0, 0.04**2 / (0.03**2 + 0.04**2), 1.0, 0.0], rtol=0, atol=1e-12)


def test_tolerant_loss_counts_worse_only_above_the_floor():
    dt = jnp.asarray([1e-7, 0.02, 0.03])
    err = jnp.asarray([5e-7, 0.01, 0.03])  # 5 x DT on an input DT already gets right
    assert float(S.tolerant_loss(err, dt)) == np.inf
    assert np.isfinite(float(S.tolerant_loss(err, dt, floor=1e-3)))
    assert float(S.tolerant_loss(jnp.asarray([5e-7, 0.0212, 0.03]), dt, floor=1e-3)) == np.inf  # 6 %, 1.2e-3 up
    assert np.isfinite(float(S.tolerant_loss(jnp.asarray([5e-7, 0.0209, 0.03]), dt, floor=1e-3)))  # 0.9e-3 up
    rest = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    assert S.worse_floor(rest) == pytest.approx(5.0 * 1e-3 / 25.47, rel=1e-14)


def test_extension_is_the_gain_every_seen_direction_shows_and_dt_otherwise():
    rr = np.zeros((5, 3, 3))
    rr[0] = np.diag([1.0, 0.5, 0.0])  # two directions seen
    rr[1] = np.diag([1.0, 0.5, 0.0])
    rr[2] = np.diag([1.0, 0.0, 0.0])  # one direction seen
    rr[3] = np.diag([1.0, 0.1, 0.0])  # a second direction seen a little: one direction for the extension
    a = np.stack([np.diag([1.3, 1.2, 1.0]), np.diag([1.25, 0.85, 1.0]), np.diag([1.3, 1.3, 1.3]),
                  np.diag([1.3, 1.3, 1.0]), np.eye(3)])  # vertex 4: nothing moves
    # the isotropy of the two vertices that show two directions: 1 - 0.1 / 0.3 and 0 (opposite gains)
    iso = (1.0 - 0.1 / 0.3 + 0.0) / 2.0
    assert float(S.isotropy(jnp.asarray(a), jnp.asarray(rr))) == pytest.approx(iso, rel=1e-12)
    got = np.asarray(S.extension(jnp.asarray(a), jnp.asarray(rr)))
    one = iso**S.ISOTROPY_POWER * 0.3
    np.testing.assert_allclose(got, [0.2, 0.0, one, one, 0.0], rtol=0, atol=1e-12)
    # a map that is one gain wherever two directions show: isotropy 1, its gain carried across one direction
    gain = np.stack([1.4 * np.eye(3)] * 4 + [np.eye(3)])
    assert float(S.isotropy(jnp.asarray(gain), jnp.asarray(rr))) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(np.asarray(S.extension(jnp.asarray(gain), jnp.asarray(rr))), [0.4] * 4 + [0.0],
                               rtol=0, atol=1e-12)
    # the evidenced rest of a motion gets that gain under the map: across the two seen directions
    case = Left()
    rough2 = np.concatenate([case.rough, case.rest[None] + case.left * np.array([[0.0, 0.08, 0.0]])])
    fine2 = case.rest + 1.5 * (rough2 - case.rest)  # a pure gain of 1.5 in x and y at the left
    gm = S.displacement_map(*(jnp.asarray(v) for v in (case.rest, rough2, fine2)), case.adj,
                            S.GatedSettings(S.MapSettings(0, 1.0, None), S.MapSettings(0, 1e-6, 1e-6),
                                            threshold=-np.inf, evidence=True))
    along_z = case.rest + case.left * np.array([0.0, 0.0, 0.05])  # a motion no pair shows
    out = case.apply(gm, along_z)
    np.testing.assert_allclose(out[case.left[:, 0]] - case.rest[case.left[:, 0]], 1.5 * (along_z - case.rest)[
        case.left[:, 0]], rtol=0, atol=1e-4)


@pytest.mark.slow
def test_the_default_model_returns_each_training_pairs_own_sculpt():
    """``fit(method="ctjax")`` then ``transfer(rough_train)``: each training pair's fine shape, to 1e-6
    (the own sculpts of the default), with a risk of about 0 for each; an input the pairs do not show
    gets a higher risk."""
    import ctjax

    rng = np.random.default_rng(4)
    rest, tris = grid_mesh(9)
    rough = rest + np.stack([smooth_field(rest, rng, 0.1) for _ in range(3)])
    fine = rest + 1.3 * (rough - rest) + np.stack([smooth_field(rest, rng, 0.02) for _ in range(3)])
    model = ctjax.CharacterTransfer.fit(rest, tris, rough, fine, regions="single")
    assert model.method == "ctjax" and model.map_settings.own_sculpts
    out, info = model.transfer(rough, return_info=True)
    np.testing.assert_allclose(out, fine, rtol=0, atol=1e-6)
    # a training pair lies in the pairs' span wherever it moves (up to the span's ridge: measured 0.05 here)
    assert np.all(info.risk < 0.1)
    mat = (rough - rest).reshape(3, -1).T
    r = smooth_field(rest, rng, 0.1).reshape(-1)
    across = rest + (r - mat @ np.linalg.lstsq(mat, r, rcond=None)[0]).reshape(rest.shape)
    assert float(model.transfer(across[None], return_info=True)[1].risk[0]) > 2 * float(np.max(info.risk))


@pytest.mark.slow
def test_the_default_method_is_dt_where_no_pair_moves_a_vertex_that_way_and_the_map_where_they_do():
    """``DisplacementMethod.fit`` (what ``fit(method="ctjax")`` learns): its settings turn the evidence
    rule on; an input moving the pairs' vertices sideways, or against the pairs' motion, comes out as
    DT; one along the pairs' motion gets the map (the style's 1.5x gain and lift)."""
    import ctjax

    case = Left()
    model = ctjax.DisplacementMethod.fit(case.rest, case.tris, case.rough, case.fine)
    assert model.settings.evidence and model.settings.own_sculpts
    assert not (model.settings.threshold == np.inf and model.settings.fallback == "dt")  # the map, not DT
    across = case.rest + case.left * np.array([0.0, 0.04, 0.0])
    opposite = case.rest - case.left * np.array([0.05, 0.0, 0.0])
    along = case.rest + case.left * np.array([0.07, 0.0, 0.0])
    out, info = model.transfer(jnp.asarray(np.stack([across, opposite, along])))
    out = np.asarray(out)
    np.testing.assert_allclose(out[0], across, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[1], opposite, rtol=0, atol=1e-12)
    truth = case.rest + 1.5 * (along - case.rest) + case.left * np.array([0.0, 0.0, 0.02]) * 0.7
    assert np.abs(out[2] - truth).max() < 0.5 * np.abs(along - truth).max()  # most of the way from DT
    np.testing.assert_allclose(np.asarray(info.risk), [1.0, 1.0, 0.0], rtol=0, atol=1e-12)
