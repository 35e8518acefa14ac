"""The population generator of benchmarks/population.py does what its docstring says: deterministic by
seed, the frozen sets regenerate the same characters, and each style family transforms the rough rig
as stated (checked on the ICT expressions themselves standing in for a rough rig, so that no
Deformation Transfer runs except in the slow test). Skips without ../shared."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load():
    sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location("bench_population", BENCH / "population.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


P = _load()
pytestmark = pytest.mark.skipif(not P.available(), reason="../shared/data/ict_facekit/ict_narrow_face.npz absent")


@pytest.fixture(scope="module")
def ict():
    """Rest = the generic neutral, rough rig = the ICT expression deltas (float64)."""
    d = P._ict()
    return (d["neutral"].astype(np.float64), d["expression_deltas"].astype(np.float64), d["landmarks"],
            {n: i for i, n in enumerate(d["names"])})


def _styled(ict, params):
    rest, rough, _, _ = ict
    return P.style_rig({"params": params}, rest, rough)


def test_draw_is_deterministic_and_seeds_differ():
    a, b = P.spec(1234), P.spec(1234)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert json.dumps(P.spec(1235), sort_keys=True) != json.dumps(a, sort_keys=True)
    assert not set(P.design_seeds()) & set(P.validation_seeds())
    assert not set(P.retired_seeds()) & set(P.validation_seeds())
    assert len(P.design_seeds()) >= 12 and len(P.validation_seeds()) >= 24


def test_frozen_file_lists_the_sets_and_the_retired_ones():
    """The frozen file names every set's seeds; a retired set keeps its characters and its reason."""
    stored = json.loads(P.SETS_FILE.read_text())
    assert [c["seed"] for c in stored["design"]] == P.design_seeds()
    assert [c["seed"] for c in stored["validation"]] == P.validation_seeds()
    for name, (seeds, reason) in P.RETIRED_SETS.items():
        assert stored[name]["status"] == reason and [c["seed"] for c in stored[name]["characters"]] == list(seeds)


def test_draws_keep_their_stated_ranges():
    names = P._ict_names_static()
    for seed in [*P.design_seeds(), *P.validation_seeds(), *P.retired_seeds()]:
        s = P.spec(seed)
        assert P.FAMILIES[seed % len(P.FAMILIES)] in s["families"] and 1 <= len(s["families"]) <= 3
        assert s["families"] != ["sparse"]
        assert s["M"] == (3 if "sparse" in s["families"] else s["M"]) and 3 <= s["M"] <= 6
        assert len(s["train_poses"]) == s["M"] == len(set(s["train_poses"]))
        groups = {P._pose_group(p) for p in s["train_poses"]}
        assert groups & {"jaw", "mouth"} and groups & {"eyes", "brows"}
        w = np.asarray(s["identity"]["weights"])
        assert np.abs(w).max() <= 2.0 and np.all(np.abs(w[s["identity"]["strong_modes"]]) >= 1.4)
        train, test, test_names = P._weights(s)
        assert test.shape == (72, 53) and len(test_names) == 72 and "single:mouthClose" not in test_names
        mixes = test[52:]
        assert np.all(np.isin((mixes > 0).sum(1), (3, 4))) and mixes[mixes > 0].min() >= 0.2
        assert np.all(mixes[:, names.index("mouthClose")] == 0)
        for c in s["params"].get("bulge", {}).get("correctives", []):  # each corrective's pair is in >= 2 mixes
            j, k = (names.index(x) for x in c["pair"])
            assert np.sum((mixes[:, j] > 0) & (mixes[:, k] > 0)) >= 2


def test_gain_and_suppress_scale_the_motion_by_the_mask(ict):
    rest, rough, lm, _ = ict
    for fam, g in (("gain", 1.6), ("suppress", 0.5)):
        area = {"area": ["mouthcorner_L"], "radius": 0.5, "gain": g}
        fine, correctives = _styled(ict, {fam: {"areas": [area]}})
        assert correctives == []
        m = P.mask(rest, lm, ["mouthcorner_L"], 0.5)
        factor = 1 + (g - 1) * m if fam == "gain" else 1 - (1 - g) * m
        np.testing.assert_allclose(fine, rough * factor[None, :, None], rtol=1e-12, atol=1e-15)
        on = m > 0.9
        size_f, size_r = np.linalg.norm(fine, axis=-1)[:, on], np.linalg.norm(rough, axis=-1)[:, on]
        moving = size_r > 1e-3
        ratio = size_f[moving] / size_r[moving]
        assert (ratio.max() < 0.55) if fam == "suppress" else (ratio.min() > 1.54)


def test_direction_turns_about_the_normal_and_keeps_lengths(ict):
    rest, rough, lm, idx = ict
    fine, _ = _styled(ict, {"direction": {"areas": [{"area": ["mouthcorner_L"], "radius": 0.5, "degrees": 25.0}]}})
    n = P.vertex_normals(rest, P._ict()["triangles"])
    np.testing.assert_allclose(np.linalg.norm(fine, axis=-1), np.linalg.norm(rough, axis=-1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose((fine * n).sum(-1), (rough * n).sum(-1), atol=1e-9)  # the normal part is kept
    m = P.mask(rest, lm, ["mouthcorner_L"], 0.5)
    v = int(np.argmax(m))
    r, f = rough[idx["mouthSmile_L"], v], fine[idx["mouthSmile_L"], v]
    rt, ft = r - (r @ n[v]) * n[v], f - (f @ n[v]) * n[v]  # tangential parts: turned by 25 degrees x mask
    angle = np.degrees(np.arctan2(np.cross(rt, ft) @ n[v], rt @ ft))
    assert abs(angle - 25.0 * m[v]) < 1e-6
    far = m < 1e-8
    np.testing.assert_allclose(fine[:, far], rough[:, far], atol=1e-8)


def test_stretch_is_anisotropic_where_its_mask_is_on(ict):
    rest, rough, lm, _ = ict
    area = {"area": ["cheek_L"], "radius": 0.6, "scales": [1.3, 0.8, 1.0], "frame_degrees": 30.0}
    fine, _ = _styled(ict, {"stretch": {"areas": [area]}})
    m = P.mask(rest, lm, ["cheek_L"], 0.6)
    t = np.radians(30.0)
    frame = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1.0]])
    s = frame @ np.diag([1.3, 0.8, 1.0]) @ frame.T
    expect = np.einsum("vab,kvb->kva", (1 - m)[:, None, None] * np.eye(3) + m[:, None, None] * s, rough)
    np.testing.assert_allclose(fine, expect, rtol=1e-12, atol=1e-15)
    v = int(np.argmax(m))  # at the mask's peak: motion along the frame's first axis x 1.3, along its second x 0.8
    assert m[v] > 0.99
    a = np.einsum("ab,b->a", (1 - m[v]) * np.eye(3) + m[v] * s, frame[:, 0])
    b = np.einsum("ab,b->a", (1 - m[v]) * np.eye(3) + m[v] * s, frame[:, 1])
    assert np.linalg.norm(a) > 1.29 and np.linalg.norm(b) < 0.81


def test_coupling_carries_part_of_the_other_expressions_motion(ict):
    rest, rough, lm, idx = ict
    c = {"from": "jawOpen", "carries": "browInnerUp_L", "share": 0.4}
    fine, _ = _styled(ict, {"coupling": {"couplings": [c]}})
    a, b = idx["jawOpen"], idx["browInnerUp_L"]
    np.testing.assert_allclose(fine[a], rough[a] + 0.4 * rough[b], atol=1e-12)
    others = [k for k in range(len(rough)) if k != a]
    np.testing.assert_array_equal(fine[others], rough[others])
    region = np.linalg.norm(rough[b], axis=-1) > 0.05  # where the brow moves, the open jaw's fine shape moves too
    quiet = np.linalg.norm(rough[a], axis=-1) < 1e-3
    assert np.sum(region & quiet) > 10
    assert np.all(np.linalg.norm(fine[a] - rough[a], axis=-1)[region] > 0.4 * 0.05 - 1e-12)


def test_wrinkles_are_a_ripple_along_the_normal_scaled_by_the_motion(ict):
    rest, rough, lm, idx = ict
    w = {"area": ["forehead"], "radius": 0.7, "wavelength_cm": 0.8, "direction": [0.0, 1.0, 0.0], "phase": 0.3,
         "amplitude": 0.3}
    fine, _ = _styled(ict, {"wrinkle": {"areas": [w]}})
    n = P.vertex_normals(rest, P._ict()["triangles"])
    d = fine - rough
    np.testing.assert_allclose(d - (d * n).sum(-1, keepdims=True) * n, 0, atol=1e-12)  # along the normal only
    k = idx["browInnerUp_L"]
    np.testing.assert_allclose(np.abs((d[k] * n).sum(-1)), 0.3 * P.mask(rest, lm, ["forehead"], 0.7)
                               * np.abs(np.sin(2 * np.pi * rest[:, 1] / 0.8 + 0.3)) * np.linalg.norm(rough[k], axis=-1),
                               rtol=1e-9, atol=1e-14)
    on = (P.mask(rest, lm, ["forehead"], 0.7) > 0.5) & (np.linalg.norm(rough[k], axis=-1) > 1e-2)
    s = (d[k] * n).sum(-1)[on]
    assert s.max() > 0 > s.min()  # a ripple: both signs within the area
    assert np.all(d[:, np.linalg.norm(rough, axis=-1).max(0) == 0] == 0)  # no motion, no wrinkle


def test_bulges_follow_their_driver_and_correctives_the_product_of_weights(ict):
    rest, rough, lm, idx = ict
    e = P.eye_distance(rest, lm)
    bump = {"driver": "mouthPucker", "area": ["chin"], "radius": 0.5, "amplitude": 0.04}
    corr = {"pair": ["jawOpen", "mouthSmile_L"], "area": ["mouthcorner_L"], "radius": 0.4, "amplitude": 0.05}
    fine, correctives = _styled(ict, {"bulge": {"bumps": [bump], "correctives": [corr]}})
    n = P.vertex_normals(rest, P._ict()["triangles"])
    k = idx["mouthPucker"]
    np.testing.assert_allclose(fine[k] - rough[k], 0.04 * e * P.mask(rest, lm, ["chin"], 0.5)[:, None] * n,
                               atol=1e-12)
    others = [j for j in range(len(rough)) if j != k]
    np.testing.assert_array_equal(fine[others], rough[others])
    (j1, j2, c), = correctives
    assert (j1, j2) == (idx["jawOpen"], idx["mouthSmile_L"])
    w = np.zeros((3, 53))
    w[0, j1] = 1.0  # jaw alone: no corrective
    w[1, j1], w[1, j2] = 0.5, 0.8  # both: the corrective at 0.4
    w[2, j2] = 1.0
    out = P.evaluate_rig(rest, fine, w, correctives) - P.evaluate_rig(rest, fine, w)
    np.testing.assert_allclose(out[[0, 2]], 0, atol=1e-12)
    np.testing.assert_allclose(out[1], 0.4 * c, rtol=0, atol=1e-13)  # rest + ... - (rest + ...): ~1e-15 cm
    assert np.abs(c).max() > 0.04 * e


def test_fingerprint_tells_characters_apart():
    rng = np.random.default_rng(0)
    a = {k: rng.standard_normal((4, 5, 3)).astype(np.float32) for k in P.HASHED}
    a["test_names"] = np.array(["x"])
    fp = P.fingerprint(a)
    assert P.same_character(P.fingerprint(dict(a)), fp)
    b = dict(a)
    b["fine_test"] = a["fine_test"] * np.float32(1 + 1e-6)  # ~1e-6 everywhere: within float32 noise of a solve
    assert P.fingerprint(b)["sha256"] != fp["sha256"] and P.same_character(P.fingerprint(b), fp, rtol=1e-5)
    c = dict(a)
    c["fine_test"] = a["fine_test"].copy()
    c["fine_test"][0, 0, 0] += 0.1  # one coordinate moved by 1 mm
    assert not P.same_character(P.fingerprint(c), fp)


@pytest.mark.slow
def test_a_frozen_character_regenerates_without_the_cache(tmp_path, monkeypatch):
    """One design character, from scratch (its DT included), matches the frozen sets' fingerprint; its
    arrays have the scenarios' shapes, and its training pairs are the rig at the poses' weights."""
    monkeypatch.setenv("CTJAX_POPULATION_CACHE", str(tmp_path))
    seed = P.design_seeds()[0]
    arrays = P.character(seed)
    assert (tmp_path / f"v{P.VERSION}_seed{seed}.npz").exists()
    stored = next(c for c in json.loads(P.SETS_FILE.read_text())["design"] if c["seed"] == seed)
    assert P.same_character(P.fingerprint(arrays), stored["fingerprint"])
    again = P.character(seed)  # from the cache now
    for k in P.HASHED:
        np.testing.assert_array_equal(again[k], arrays[k])
    v = arrays["rest"].shape[0]
    assert arrays["rough_test"].shape == arrays["fine_test"].shape == (72, v, 3)
    assert arrays["rough_train"].shape == (stored["M"], v, 3)
    assert list(arrays["train_names"]) == stored["train_poses"]


def test_worse_means_five_percent_and_the_scaled_floor_above_dt():
    """population_eval's rule: worse = more than 5 % and more than 1e-3 cm x (eye distance / 3.07) above DT."""
    spec = importlib.util.spec_from_file_location("bench_population_eval", BENCH / "population_eval.py")
    ev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ev)
    dt = np.array([1e-6, 1e-2, 1e-2, 1e-1, 1e-1, 0.0])
    err = np.array([5e-6, 1.08e-2, 1.2e-2, 1.04e-1, 1.1e-1, 2e-3])
    # ratios 5, 1.08, 1.2, 1.04, 1.1, inf; excesses 4e-6, 8e-4, 2e-3, 4e-3, 1e-2, 2e-3 cm
    f = ev.character_figures(dt, err, 3.07)
    assert f["n_worse_ratio_only"] == 5 and f["n_worse"] == 3 and f["worse_indices"] == [2, 4, 5]
    f = ev.character_figures(dt, err, 3.07 * 2.5)  # a rig 2.5x as large: floor 2.5e-3 cm
    assert f["worse_indices"] == [4] and f["floor_cm"] == pytest.approx(2.5e-3)
    f = ev.character_figures(dt[1:5], err[1:5], 3.07)
    assert f["mean_over_dt"] == pytest.approx(err[1:5].mean() / dt[1:5].mean())
    assert f["worst_ratio"] == pytest.approx(1.2)
