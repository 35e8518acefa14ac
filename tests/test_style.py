"""ctjax._methods.displacement (the displacement map) and ``CharacterTransfer.fit(method=...)``: the map
against a NumPy transcription, its limits (identity pairs, the gain alone), recovery of a turning
style a gain cannot express, and the ``"ctjax"`` / ``"paper"`` switch of ``fit``."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field, turning_map

import ctjax
from ctjax._methods import displacement as S
from ctjax._stages import amplitude as G


def numpy_smooth(values, tris, passes):
    """One-ring averages (the vertex itself included), by explicit neighbour sets."""
    ring = [{v} for v in range(len(values))]
    for t in tris:
        for a in t:
            ring[a].update(int(b) for b in t)
    for _ in range(passes):
        values = np.stack([values[sorted(r)].mean(0) for r in ring])
    return values


def numpy_map(rest, rough, fine, tris, passes, kappa, mu):
    """Per vertex: A = (Σ f rᵀ + μ s² g I)(Σ r rᵀ + μ s² I)⁻¹ on smoothed sums, g the smoothed ridge gain."""
    r, f = rough - rest, fine - rest
    s2 = np.mean(np.sum(r * r, axis=(0, 2)))
    rr = numpy_smooth(np.einsum("mvi,mvj->vij", r, r).reshape(len(rest), 9), tris, passes).reshape(-1, 3, 3)
    fr = numpy_smooth(np.einsum("mvi,mvj->vij", f, r).reshape(len(rest), 9), tris, passes).reshape(-1, 3, 3)
    den = numpy_smooth(np.einsum("mvc,mvc->v", r, r)[:, None], tris, passes)[:, 0]
    num = numpy_smooth(np.einsum("mvc,mvc->v", r, f)[:, None], tris, passes)[:, 0]
    g = (num + kappa * s2) / (den + kappa * s2)
    if mu is None:
        return g[:, None, None] * np.eye(3)
    lam = mu * s2
    eye = np.eye(3)
    return np.stack([(fr[v] + lam * g[v] * eye) @ np.linalg.inv(rr[v] + lam * eye) for v in range(len(rest))])


class Turning:
    """A character whose motion turns: each vertex's displacement is rotated about the z axis by a
    smooth angle (up to 25°) and scaled 1.2x, for every expression. Training expressions are
    smooth fields over the patch; the test inputs are new ones (other random fields)."""

    def __init__(self, n=9, m=4, k=5, seed=0):
        rng = np.random.default_rng(seed)
        self.rest, self.tris = grid_mesh(n)
        self.a = turning_map(self.rest, 25.0)
        rough = np.stack([smooth_field(self.rest, rng, 0.1) for _ in range(m)])
        tests = np.stack([smooth_field(self.rest, rng, 0.1) for _ in range(k)])
        style = lambda d: np.einsum("vij,kvj->kvi", self.a, d)  # noqa: E731
        self.rough_train, self.fine_train = self.rest + rough, self.rest + style(rough)
        self.inputs, self.truth = self.rest + tests, self.rest + style(tests)


@pytest.fixture(scope="module")
def turn():
    return Turning()


def _kept(turn, keep):
    """The case restricted to the training pairs ``keep`` (what ``_map`` reads)."""
    return types.SimpleNamespace(rest=turn.rest, tris=turn.tris, rough_train=turn.rough_train[keep],
                                 fine_train=turn.fine_train[keep])


def _map(t, settings, fine=None):
    adj = S.vertex_adjacency(t.tris, len(t.rest))
    return np.asarray(S.displacement_map(jnp.asarray(t.rest), jnp.asarray(t.rough_train),
                                         jnp.asarray(t.fine_train if fine is None else fine), adj, settings))


def _map_fields(t, settings):
    adj = S.vertex_adjacency(t.tris, len(t.rest))
    return S.displacement_map(jnp.asarray(t.rest), jnp.asarray(t.rough_train), jnp.asarray(t.fine_train), adj, settings)


def test_map_is_the_smoothed_per_vertex_ridge_regression(turn):
    rng = np.random.default_rng(1)
    fine = turn.fine_train + 0.01 * rng.normal(size=turn.fine_train.shape)
    for passes, kappa, mu in ((0, 0.3, 0.1), (3, 1.0, 0.03), (2, 0.1, None)):
        got = _map(turn, S.MapSettings(passes, kappa, mu), fine)
        want = numpy_map(turn.rest, turn.rough_train, fine, turn.tris, passes, kappa, mu)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11)  # measured 2e-14


def test_map_limits(turn):
    # fine = rough: the identity, whatever the settings
    for settings in (S.MapSettings(0, 0.1, 0.03), S.MapSettings(5, 3.0, None)):
        eyes = np.broadcast_to(np.eye(3), (len(turn.rest), 3, 3))
        np.testing.assert_allclose(_map(turn, settings, turn.rough_train), eyes, atol=1e-12)
    # no map, no smoothing: the amplitude's gain times I
    g = np.asarray(G.gain_field(*(jnp.asarray(a) for a in (turn.rest, turn.rough_train, turn.fine_train)), 0.3))
    np.testing.assert_allclose(_map(turn, S.MapSettings(0, 0.3, None)), g[:, None, None] * np.eye(3),
                               rtol=1e-12, atol=1e-14)
    # apply_map is linear in the displacement (mixes of expressions map to mixes)
    a = jnp.asarray(_map(turn, S.MapSettings(2, 0.3, 0.1)))
    rest = jnp.asarray(turn.rest)
    out = np.asarray(S.apply_map(rest, jnp.asarray(turn.inputs), a))
    mix = turn.rest + 0.3 * (turn.inputs[0] - turn.rest) + 0.7 * (turn.inputs[1] - turn.rest)
    np.testing.assert_allclose(np.asarray(S.apply_map(rest, jnp.asarray(mix), a)),
                               turn.rest + 0.3 * (out[0] - turn.rest) + 0.7 * (out[1] - turn.rest), atol=1e-14)


def _rmse(p, t):
    return np.sqrt(np.mean(np.sum((p - t) ** 2, -1), -1))


def test_map_recovers_a_turning_style_that_a_gain_cannot(turn):
    rest = jnp.asarray(turn.rest)
    dt = _rmse(turn.inputs, turn.truth)
    inputs = jnp.asarray(turn.inputs)
    mapped = np.asarray(S.apply_map(rest, inputs, jnp.asarray(_map(turn, S.MapSettings(0, 0.3, 1e-4)))))
    gained = np.asarray(S.apply_map(rest, inputs, jnp.asarray(_map(turn, S.MapSettings(0, 1e-4, None)))))
    r_map, r_gain = _rmse(mapped, turn.truth) / dt, _rmse(gained, turn.truth) / dt
    # measured: map 0.002-0.03 x DT on every input (4 pairs span the 3 directions almost everywhere), gain 0.85-0.9
    assert np.all(r_map < 0.1) and np.all(r_gain > 0.5)
    settings, scores = S.learn_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, seeds=(0,),
                                   return_scores=True)
    assert settings.map_shrink is not None  # a map wins over the gain alone on held-out pairs
    assert scores[0][2] == settings and [s[0] for s in scores] == sorted(s[0] for s in scores)
    assert len(scores) == np.prod([len(v) for v in S.GRID.values()])


@pytest.mark.slow
def test_fit_method_switch(turn):
    args = (turn.rest, turn.tris, turn.rough_train, turn.fine_train)
    model = ctjax.CharacterTransfer.fit(*args, regions="single")
    assert model.method == "ctjax" and model.displacement is not None and model.map_settings is not None
    # the default transfer is the displacement map alone (the vertex solve reproduces it)
    want = np.asarray(S.apply_map(jnp.asarray(turn.rest), jnp.asarray(turn.inputs), model.displacement))
    np.testing.assert_allclose(model.transfer(turn.inputs), want, atol=1e-8)  # measured 4e-13
    np.testing.assert_allclose(model.transfer(turn.inputs), model.transfer(turn.inputs, coefficients="none"), atol=0)
    # measured 0.42 x DT (the grid's least map shrink, 0.03, is chosen)
    assert np.mean(_rmse(model.transfer(turn.inputs), turn.truth)) < 0.6 * np.mean(_rmse(turn.inputs, turn.truth))
    # "lsq": the paper's mappings on top of the map (fitted to the mapped rough shapes)
    # "lsq": the paper's mappings on top of the map without the own sculpts (fitted to the mapped rough
    # shapes; with the sculpts every mapped training shape would be its fine one)
    lsq = model.transfer(turn.inputs, coefficients="lsq")
    amplified = np.asarray(model.amplify(jnp.asarray(turn.rough_train)))
    paper_on_mapped = ctjax.CharacterTransfer.fit(turn.rest, turn.tris, amplified, turn.fine_train, regions="single",
                                                  method="paper")
    plain = np.asarray(S.apply_map(jnp.asarray(turn.rest), jnp.asarray(turn.inputs),
                                   model.displacement._replace(residual=None)))
    np.testing.assert_allclose(lsq, paper_on_mapped.transfer(plain), atol=1e-8)
    # "paper": docs/method.md, no map
    paper = ctjax.CharacterTransfer.fit(*args, regions="single", method="paper")
    assert paper.method == "paper" and paper.displacement is None
    # held-out sub-models refit the map to the kept pairs, same settings and the model's confidence
    sub = model.restricted([0, 2])
    conf = np.asarray(model.map_confidence)
    assert conf.shape == (len(turn.rest),) and np.all((conf >= 0) & (conf <= 1))
    kept = _kept(turn, [0, 2])  # (the own sculpts' residuals are the map's with the confidence)
    want = S.displacement_map(*(jnp.asarray(a) for a in (kept.rest, kept.rough_train, kept.fine_train)),
                              S.vertex_adjacency(kept.tris, len(kept.rest)), model.map_settings, model.map_confidence)
    for got, want in zip(jax.tree.leaves(sub.displacement), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-12)
    # one pair: nothing to hold out, the paper's method
    assert ctjax.CharacterTransfer.fit(turn.rest, turn.tris, turn.rough_train[:1], turn.fine_train[:1],
                                       regions="single").method == "paper"
    with pytest.raises(ctjax.InputError, match="method"):
        ctjax.CharacterTransfer.fit(*args, method="best")
    with pytest.raises(ctjax.InputError, match="gain"):
        ctjax.CharacterTransfer.fit(*args, gain="learned")


def test_coverage_against_numpy_and_its_limits():
    rng = np.random.default_rng(3)
    rest = rng.normal(size=(5, 3))
    rr = np.einsum("mvi,mvj->vij", *(2 * [rng.normal(size=(2, 5, 3))]))
    rr[4] = 0.0  # a vertex no pair moves
    x = rest + rng.normal(size=(3, 5, 3))
    x[0, 1] = rest[1]  # an input that leaves vertex 1 alone
    got = np.asarray(S.coverage(jnp.asarray(rest), jnp.asarray(x), jnp.asarray(rr)))
    r = x - rest
    want = np.einsum("kvi,vij,kvj->kv", r, rr, r) / np.maximum(np.sum(r * r, -1) * np.trace(rr, axis1=1, axis2=2),
                                                              1e-300)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.all(got >= 0) and np.all(got <= 1 + 1e-12) and got[0, 1] == 0 and np.all(got[:, 4] == 0)
    one = np.zeros((1, 3, 3))
    one[0, 0, 0] = 2.0  # the pairs move the vertex along x only
    assert float(S.coverage(jnp.zeros((1, 3)), jnp.asarray([[[0.3, 0, 0]]]), jnp.asarray(one))[0, 0]) == 1.0
    assert float(S.coverage(jnp.zeros((1, 3)), jnp.asarray([[[0, 0.3, 0.1]]]), jnp.asarray(one))[0, 0]) == 0.0


def test_gate_falls_back_to_the_safe_map_and_to_dt():
    """On a patch whose pairs move only its left half, along x: an input moving the right half is
    DT there exactly, an input moving along y (a motion no pair shows) gets the low map, and one
    moving along x the high map."""
    rest, tris = grid_mesh(7)
    left = (rest[:, 0] < -0.05)[:, None]
    rough = rest + left * np.array([[0.1, 0.0, 0.0]]) * np.array([1.0, 0.6])[:, None, None]
    fine = rest + 1.5 * (rough - rest) + left * np.array([[0.0, 0.0, 0.02]]) * np.array([1.0, 0.6])[:, None, None]
    adj = S.vertex_adjacency(tris, len(rest))
    settings = S.GatedSettings(S.MapSettings(0, 1.0, 3.0), S.MapSettings(0, 0.1, 0.03), threshold=0.5)
    gm = S.displacement_map(*(jnp.asarray(a) for a in (rest, rough, fine)), adj, settings)
    low = lambda x: np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(x), gm.low))  # noqa: E731
    high = lambda x: np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(x), gm.high))  # noqa: E731
    gated = lambda x: np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(x), gm))  # noqa: E731
    assert np.abs(high(rough[:1]) - low(rough[:1])).max() > 1e-3  # the two maps differ where the pairs move
    right = rest + (rest[:, 0] > 0.05)[:, None] * np.array([0.05, 0.03, 0.0])
    np.testing.assert_allclose(gated(right), right, atol=1e-15)  # no pair moves there: DT
    along_y = rest + left * np.array([0.0, 0.04, 0.0])
    np.testing.assert_allclose(gated(along_y), low(along_y), atol=1e-15)
    along_x = rest + left * np.array([0.07, 0.0, 0.0])
    np.testing.assert_allclose(gated(along_x), high(along_x), atol=1e-15)
    # an infinite threshold is the low map everywhere
    np.testing.assert_allclose(np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(along_x),
                                                      gm._replace(threshold=jnp.inf))), low(along_x), atol=0)


def test_tolerant_loss_reference():
    d = jnp.ones(3)
    # the mean ratio 2.52 / 3, and 10 x the excess over DT 0.02 / 3
    assert float(S.tolerant_loss(jnp.asarray([0.5, 1.02, 1.0]), d)) == pytest.approx((2.52 + 0.2) / 3.0, rel=1e-14)
    assert float(S.tolerant_loss(jnp.asarray([0.5, 1.02, 1.0]), d, 3.0)) == pytest.approx((2.52 + 0.06) / 3.0,
                                                                                          rel=1e-14)
    assert float(S.tolerant_loss(0.5 * d, d)) == pytest.approx(0.5, rel=1e-14)  # better than DT: the mean
    assert float(S.tolerant_loss(jnp.asarray([1.0499, 0.2, 0.2]), d)) < 1.0
    assert float(S.tolerant_loss(jnp.asarray([1.0501, 0.2, 0.2]), d)) == np.inf  # one input 5 % worse: out


def _numpy_sparse_change(a, delta):
    out = np.empty_like(a)
    for v, m in enumerate(a):
        d = m - np.eye(3)
        n = np.linalg.norm(d) / np.sqrt(3.0)
        out[v] = np.eye(3) + (d * max(0.0, 1.0 - delta / n) if n > 0 else 0.0)
    return out


def test_sparse_change_is_the_group_soft_threshold_and_keeps_the_identity():
    rng = np.random.default_rng(5)
    a = np.eye(3) + 0.05 * rng.normal(size=(6, 3, 3))
    a[0] = np.eye(3)  # an identity mapping (no pair moves, or DT's fallback)
    a[1] = 1.3 * np.eye(3)  # a gain: 1 + (0.3 - δ)
    a[2] = 0.985 * np.eye(3)  # a gain closer to 1 than δ: DT
    for delta in (0.0, 0.02, 0.05):
        got = np.asarray(S.sparse_change(jnp.asarray(a), delta))
        np.testing.assert_allclose(got, _numpy_sparse_change(a, delta), rtol=0, atol=1e-15)
    got = np.asarray(S.sparse_change(jnp.asarray(a), 0.02))
    assert np.array_equal(got[0], np.eye(3)) and np.array_equal(got[2], np.eye(3))
    np.testing.assert_allclose(got[1], 1.28 * np.eye(3), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(S.sparse_change(jnp.asarray(a), 0.0)), a)
    # the change keeps its direction and loses δ of its size (or all of it)
    d_in = (a - np.eye(3)).reshape(6, 9)
    d_out = (got - np.eye(3)).reshape(6, 9)
    n_in, n_out = (np.linalg.norm(d, axis=1) / np.sqrt(3.0) for d in (d_in, d_out))
    np.testing.assert_allclose(n_out, np.maximum(n_in - 0.02, 0.0), rtol=0, atol=1e-15)


def test_sparse_change_gradients_are_finite_at_the_identity_and_match_finite_differences():
    import jax

    rng = np.random.default_rng(6)
    a = np.eye(3) + 0.05 * rng.normal(size=(4, 3, 3))
    a[0] = np.eye(3)
    a[1] = 1.0101 * np.eye(3)  # just outside a dead zone of 0.01
    w = jnp.asarray(rng.normal(size=(4, 3, 3)))

    def f(x, delta):
        return jnp.sum(w * S.sparse_change(x, delta))

    for delta in (0.0, 0.01):
        g = np.asarray(jax.grad(f)(jnp.asarray(a), delta))
        assert np.all(np.isfinite(g))
        e = np.zeros_like(a)
        for v, i, j in [(1, 0, 0), (2, 1, 2), (3, 2, 1)]:
            e[:] = 0.0
            e[v, i, j] = 1e-6
            fd = (float(f(jnp.asarray(a + e), delta)) - float(f(jnp.asarray(a - e), delta))) / 2e-6
            assert g[v, i, j] == pytest.approx(fd, rel=1e-6, abs=1e-9)  # measured ~1e-10
    # at the identity with δ > 0 a small change stays in the dead zone: the gradient is zero
    assert np.all(np.asarray(jax.grad(f)(jnp.asarray(a), 0.01))[0] == 0.0)
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda d: f(jnp.asarray(a), d))(0.01))))


def test_gate_errors_match_the_gated_map_applied(turn):
    """The scores' expanded squared error (every dead zone and threshold at once) against apply_map."""
    rest, rough, fine = (jnp.asarray(a, jnp.float64) for a in (turn.rest, turn.rough_train, turn.fine_train))
    adj = tuple(jnp.asarray(a) for a in S.vertex_adjacency(turn.tris, len(turn.rest)))
    settings = S.GatedSettings(S.MapSettings(0, 1.0, None), S.MapSettings(2, 0.1, 0.03), 0.0, field_passes=1)
    raw = S._raw_gated(rest, rough, fine, adj, settings.low, settings.high)
    gm = S._finish_gated(*raw, adj, passes=1, fallback="low", threshold=jnp.asarray(0.0), width=jnp.asarray(0.2),
                         dead_zone=jnp.asarray(0.0))
    x, y = jnp.asarray(turn.inputs), jnp.asarray(turn.truth)
    ts, dzs = np.asarray(S.THRESHOLDS), np.asarray(S.DEAD_ZONES)
    got = np.asarray(S._gate_errors(gm, rest, x, y, jnp.asarray(ts), jnp.asarray(dzs)))
    for i, dz in enumerate(dzs):
        cut = gm._replace(low=S.sparse_change(gm.low, dz), high=S.sparse_change(gm.high, dz))
        if i == 2:  # the same as the whole map of those settings
            full = S.displacement_map(rest, rough, fine, adj, settings._replace(dead_zone=float(dz)))
            for a, b in zip(full[:2], cut[:2]):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)
        for j, t in enumerate(ts):
            want = np.asarray(S._rmse(S.apply_map(rest, x, cut._replace(threshold=jnp.asarray(t))), y))
            np.testing.assert_allclose(got[i, j], want, rtol=1e-9)  # measured ~1e-14


def test_motion_loss_reference():
    e, d = jnp.asarray([0.5, 2.0, 1.0]), jnp.asarray([1.0, 1.0, 2.0])
    assert float(S.motion_loss(e, d, 10.0)) == pytest.approx((3.5 + 10.0 * 1.0) / 4.0, rel=1e-14)


@pytest.mark.slow
def test_learn_gated_map_proposals_and_the_choice_on_own_inputs(turn):
    kw = dict(seeds=(0,), local_per_fold=2)
    settings, scores = S.learn_gated_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, return_scores=True,
                                         **kw)
    proposals = list(dict.fromkeys((s[5], s[6]) for s in scores))
    assert 1 <= len(proposals) <= 2
    assert len(scores) == len(proposals) * len(S.THRESHOLDS) * len(S.FIELD_PASSES) * 2 * len(S.DEAD_ZONES)
    # the first proposal is learn_map's two choices on every held-out input, the safe one among the gains
    gains = dict(map_shrink=(None,))
    assert proposals[0] == tuple(S.learn_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, loss=loss,
                                             grid=grid, **kw) for loss, grid in (("ratio", gains), ("motion", None)))
    assert proposals[0][0].map_shrink is None
    # safe_map=True lets the safe map be any setting: learn_map's own choice
    _, any_scores = S.learn_gated_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, return_scores=True,
                                      safe_map=True, **kw)
    assert any_scores[0][5] == S.learn_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, **kw)
    best = min(scores, key=lambda s: round(s[0], 12))
    assert (settings.threshold, settings.field_passes, settings.fallback, settings.dead_zone, settings.low,
            settings.high) == best[1:]
    # each score is the tolerant loss of the folds' own inputs under that choice, applied directly
    rest, rough, fine = (jnp.asarray(a, jnp.float64) for a in (turn.rest, turn.rough_train, turn.fine_train))
    adj = S.vertex_adjacency(turn.tris, len(turn.rest))
    folds = S._folds(rest, rough, fine, (0,), 2)
    dt = jnp.concatenate([f[3] for f in folds])
    own = np.concatenate([f[4] for f in folds])
    for score, threshold, passes, fallback, dead_zone, low, high in scores[::37]:
        choice = S.GatedSettings(low, high, threshold, 0.2, passes, fallback, dead_zone)
        err = jnp.concatenate([S._rmse(S.apply_map(rest, x, S.displacement_map(rest, rough[keep], fine[keep], adj,
                                                                               choice)), y)
                               for keep, x, y, *_ in folds])
        assert score == pytest.approx(float(S.tolerant_loss(err[own], dt[own], floor=S.worse_floor(turn.rest))),
                                      rel=1e-10)
    with pytest.raises(ctjax.InputError, match="loss"):
        S.learn_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, loss="l2")


@pytest.mark.slow
@pytest.mark.parametrize("safe_map", [False, True])
def test_learn_default_map_is_the_gated_choice_then_its_confidence(turn, safe_map):
    kw = dict(seeds=(0, 1), local_per_fold=2, safe_map=safe_map)
    settings, confidence = S.learn_default_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, **kw)
    # the folds and the confidence are scored without the evidence rule, which the settings then turn on
    assert settings.evidence and settings.own_sculpts
    plain = settings._replace(evidence=False)
    assert plain == S.learn_gated_map(turn.rest, turn.rough_train, turn.fine_train, turn.tris, **kw)
    np.testing.assert_array_equal(confidence, S.learn_confidence(turn.rest, turn.rough_train, turn.fine_train,
                                                                 turn.tris, plain, seeds=(0, 1), local_per_fold=2))


#: how far from DT the own sculpts may take the null test's inputs (not mixes of the pairs)
OWN_NULL_TOLERANCE = 1e-2


def _learned_ratio(rest, tris, rough, fine, inputs, truth):
    """Mean RMSE ratio to DT of the learned gated map on new inputs, and the settings."""
    settings = S.learn_gated_map(rest, rough, fine, tris, seeds=(0, 1, 2, 3), local_per_fold=4)
    gm = S.displacement_map(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine),
                            S.vertex_adjacency(tris, len(rest)), settings)
    out = np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(inputs), gm))
    return _rmse(out, truth) / _rmse(inputs, truth), settings


@pytest.mark.slow
def test_learned_gated_map_is_dt_where_the_pairs_share_no_style_and_the_map_where_they_do(turn):
    # a style every expression shares (the turn): the held-out pairs confirm the map, which wins by far
    ratio, _ = _learned_ratio(turn.rest, turn.tris, turn.rough_train, turn.fine_train, turn.inputs, turn.truth)
    assert np.all(ratio < 0.6)  # measured 0.39-0.45 (the gain alone: 0.85-0.9)
    # each pair's fine shape adds its own unrelated field: no pair says anything about another, and
    # a test's truth is its rough shape plus a field of its own. The learned map must stay DT there.
    rng = np.random.default_rng(3)
    own = lambda k: np.stack([smooth_field(turn.rest, rng, 0.05) for _ in range(k)])  # noqa: E731
    fine = turn.rough_train + own(len(turn.rough_train))
    truth = turn.inputs + own(len(turn.inputs))
    ratio, settings = _learned_ratio(turn.rest, turn.tris, turn.rough_train, fine, turn.inputs, truth)
    # measured: the folds' best map scores 0.988 (it makes 9 of 48 held-out inputs worse, the best
    # at 0.9765 makes two 5.7 % worse): less than MIN_GAIN better than DT, which is kept
    assert (settings.threshold, settings.fallback) == (np.inf, "dt")
    gm = S.displacement_map(jnp.asarray(turn.rest), jnp.asarray(turn.rough_train), jnp.asarray(fine),
                            S.vertex_adjacency(turn.tris, len(turn.rest)), settings._replace(own_sculpts=False))
    np.testing.assert_allclose(_rmse(np.asarray(S.apply_map(jnp.asarray(turn.rest), jnp.asarray(turn.inputs), gm)),
                                     truth) / _rmse(turn.inputs, truth), 1.0, atol=1e-12)
    # the pairs' own sculpts add their residuals only where an input is their own motion: these inputs
    # are not mixes of the pairs (each has a field of its own), so they change them by a hair
    np.testing.assert_allclose(ratio, 1.0, atol=OWN_NULL_TOLERANCE)


@pytest.mark.parametrize("learner", [S.learn_map, S.learn_gated_map])
def test_learners_refuse_bad_training_arrays_naming_them(turn, learner):
    rough = np.array(turn.rough_train)
    rough[0, 3, 1] = np.nan
    with pytest.raises(ctjax.InputError, match=r"rough_train: non-finite value at shape 0, vertex 3"):
        learner(turn.rest, rough, turn.fine_train, turn.tris)
    with pytest.raises(ctjax.InputError, match=r"fine_train: has \d+ vertices, expected"):
        learner(turn.rest, turn.rough_train, turn.fine_train[:, :-1], turn.tris)


@pytest.mark.parametrize(("learner", "argument"), [(S.learn_map, "loss"), (S.learn_gated_map, "gate_loss"),
                                                    (S.learn_default_map, "gate_loss")])
def test_learners_refuse_an_unknown_loss_naming_the_argument(turn, learner, argument):
    with pytest.raises(ctjax.InputError, match=rf"{learner.__name__}: {argument} must be one of .*got 'l2'"):
        learner(turn.rest, turn.rough_train, turn.fine_train, turn.tris, **{argument: "l2"})


def _numpy_confidence(t, fine, settings, seeds, local_per_fold, passes, prior):
    """learn_confidence transcribed: per-vertex weighted ⟨y − x, d⟩ and ‖d‖² over the folds' own inputs."""
    rest, rough, fine_ = (jnp.asarray(a) for a in (t.rest, t.rough_train, fine))
    adj = S.vertex_adjacency(t.tris, len(t.rest))
    num, den = np.zeros(len(t.rest)), np.zeros(len(t.rest))
    for keep, x, y, dt, own in S._folds(rest, rough, fine_, seeds, local_per_fold):
        d = np.asarray(S.apply_map(rest, x, S.displacement_map(rest, rough[keep], fine_[keep], adj, settings)) - x)
        w = np.asarray(own, float) / np.asarray(dt) ** 2
        num += np.einsum("k,kvc->v", w, (np.asarray(y) - np.asarray(x)) * d)
        den += np.einsum("k,kvc->v", w, d * d)
    num, den = numpy_smooth(np.stack([num, den], -1), t.tris, passes).T
    p = prior * den.mean()
    return np.clip((num + p) / (den + p), 0.0, 1.0)


def test_confidence_against_numpy_dt_where_the_pairs_share_no_style_one_where_they_do(turn):
    settings = S.GatedSettings(S.MapSettings(0, 0.1, 0.03), S.MapSettings(0, 0.1, 0.03), 0.0)
    kw = dict(seeds=(0, 1), local_per_fold=2, smoothing=3, prior=0.5)
    shared = S.learn_confidence(turn.rest, turn.rough_train, turn.fine_train, turn.tris, settings, **kw)
    want = _numpy_confidence(turn, turn.fine_train, settings, (0, 1), 2, 3, 0.5)
    np.testing.assert_allclose(shared, want, rtol=1e-9, atol=1e-12)  # measured ~1e-15
    # each pair's fine shape adds its own unrelated field (as in the test above): no held-out pair is
    # predicted by the others, and the confidence falls toward 0 (DT) where their maps changed it
    rng = np.random.default_rng(3)
    fine = turn.rough_train + np.stack([smooth_field(turn.rest, rng, 0.05) for _ in range(len(turn.rough_train))])
    alone = S.learn_confidence(turn.rest, turn.rough_train, fine, turn.tris, settings, **kw)
    np.testing.assert_allclose(alone, _numpy_confidence(turn, fine, settings, (0, 1), 2, 3, 0.5), rtol=1e-9,
                               atol=1e-12)
    # measured: 1.0 at every vertex for the shared turn; mean 0.53 for the unrelated fields
    assert np.all(shared > 0.999) and alone.mean() < 0.75
