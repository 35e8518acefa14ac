"""Smoke test of benchmarks/accuracy.py on a small demo scenario (the benchmarks themselves are scripts,
not timed tests): every method runs, the JSON has finite numbers, and CT with automatic regions beats
DT."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def accuracy():
    return _load("accuracy")


@pytest.fixture(scope="module")
def demo():
    import ctjax

    return ctjax.make_demo_scenario(resolution="coarse", n_mixes=2)


@pytest.mark.slow
def test_accuracy_on_demo(accuracy, demo, tmp_path):
    arrays = dict(demo.arrays())
    arrays["landmarks"] = accuracy.demo_landmarks(demo)  # the demo has none: inner eye corners 39 and 42
    path = tmp_path / "demo.npz"
    np.savez(path, **arrays)
    out = tmp_path / "out"
    accuracy.main([str(path), "--out", str(out)])

    res = json.loads((out / "accuracy.json").read_text())
    assert set(res["methods"]) == set(accuracy.METHODS)
    held = accuracy.held_out_mask(arrays)  # the means leave out the tests that repeat a training pair
    assert res["n_tests"] == 23 and res["n_held_out"] == int(held.sum()) < 23
    assert res["n_single"] + res["n_mix"] == res["n_held_out"] and res["n_mix"] == 2
    assert 2.0 < res["inner_eye_distance_cm"] < 5.0  # a face-sized eye-corner distance
    for name, r in res["methods"].items():
        assert "error" not in r, (name, r)
        for key in ("mean_single", "mean_mix", "mean_all", "worst_rmse", "ratio_to_eye"):
            assert math.isfinite(r[key]) and r[key] >= 0.0, (name, key, r[key])
        assert len(res["per_test"][name]) == 23 and all(math.isfinite(x) for x in res["per_test"][name])
    # DT's row against an independent transcription of the RMSE (the rough test inputs against the fine
    # ones), and each method's "worse than DT" count recounted from the per-test errors
    rough, fine = (np.asarray(arrays[k], np.float64) for k in ("rough_test", "fine_test"))
    dt = np.sqrt(((rough - fine) ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(res["per_test"]["DT"], dt, rtol=1e-12)
    for name, r in res["methods"].items():
        assert r["n_worse_than_dt"] == int(np.sum(np.array(res["per_test"][name])[held] > dt[held])), name
        assert r["mean_all"] == pytest.approx(np.mean(np.array(res["per_test"][name])[held]), rel=1e-12), name
    assert res["methods"]["CT auto 16 regions"]["mean_all"] < res["methods"]["DT"]["mean_all"]

    rows = (out / "accuracy.csv").read_text().splitlines()
    assert rows[0].split(",")[0] == "test" and len(rows) == 1 + 23
    md = (out / "accuracy.md").read_text()
    assert all(name in md for name in accuracy.METHODS)


def test_demo_eye_corners_are_the_lid_junctions(accuracy, demo):
    scn = demo
    lm = accuracy.demo_landmarks(scn)
    rest = scn.character.rest
    right, left = rest[lm[39]], rest[lm[42]]
    assert right[0] < 0.0 < left[0]  # subject's right eye at -x
    assert abs(right[0] + left[0]) < 0.05 * abs(left[0] - right[0])  # mirror-symmetric face
    for eye, corner in (("eye_R", lm[39]), ("eye_L", lm[42])):
        xs = rest[np.asarray(scn.character.seams[eye]).ravel(), 0]
        assert xs.min() - 1.0 < rest[corner, 0] < xs.max() + 1.0  # at the end of that eye's opening


def test_benchmarks_write_to_out_unless_save(monkeypatch, tmp_path, capsys):
    """speed.py (re-rendering the committed run) writes its tables to benchmarks/out/ by default, never
    to the tracked benchmarks/results/, and prints them beside the committed numbers (equal here)."""
    speed = _load("speed")  # puts benchmarks/ on sys.path
    import _common

    committed = (BENCH / "results" / "speed.md").read_bytes()
    monkeypatch.setattr(_common, "OUT", tmp_path / "out")
    monkeypatch.setattr(_common, "RESULTS", tmp_path / "results")
    saved = json.loads((BENCH / "results" / "speed.json").read_text())["results"]
    assert speed.main(["--render", str(BENCH / "results" / "speed.json")]) == 0
    plotted = len(speed.scaling_series(saved)[0]) >= 2  # the scaling figure needs two ICT meshes
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["scaling.png"] * plotted + ["speed.md"]
    assert not (tmp_path / "results").exists()
    assert (BENCH / "results" / "speed.md").read_bytes() == committed
    printed = capsys.readouterr().out
    cold = next(r for r in saved if r["mesh"] == "scenario")["direct"]["cold_ms_per_shape"]
    assert f"| scenario | direct, cold per shape (ms) | {cold:.2f} | {cold:.2f} | 1.00× |" in printed
    # the scaling rows' own run draws the figure
    assert speed.main(["--render", str(BENCH / "results" / "speed_scaling.json")]) == 0
    assert (tmp_path / "out" / "scaling.png").is_file()
    assert _common.output_dir(True) == tmp_path / "results" and (tmp_path / "results").is_dir()


def test_third_and_fifth_characters_keep_the_rough_shapes_and_restyle_the_fine(demo):
    """benchmarks/_heldout.py's own characters: the rough shapes, names and weights are the source
    scenario's; the fine ones are the stated style of the rough (saturating / anisotropic)."""
    heldout = _load("_heldout")
    arrays = dict(demo.arrays())
    arrays.setdefault("train_weights", np.eye(len(arrays["rough_train"]), 3))
    arrays.setdefault("test_weights", np.zeros((len(arrays["rough_test"]), 3)))
    rest = np.asarray(arrays["rest"], np.float64)
    for make in (heldout.soft_character, heldout.stretch_character):
        got = make(arrays)
        for k in ("rest", "triangles", "rough_train", "rough_test", "test_names"):
            np.testing.assert_array_equal(got[k], arrays[k])
        assert got["fine_train"].shape == arrays["rough_train"].shape and np.all(np.isfinite(got["fine_test"]))
    # stretch: per vertex a diagonal scale of the rough motion, sideways 0.9..1.25, vertical 0.85..1.3, depth 1
    got = heldout.stretch_character(arrays)
    d_r = np.asarray(arrays["rough_test"], np.float64) - rest
    d_f = got["fine_test"] - rest
    moving = np.abs(d_r) > 1e-4  # (rest + d) − rest rounds at ~1e-15 cm: ratios of smaller motions are noise
    ratio = np.where(moving, d_f / np.where(moving, d_r, 1.0), np.nan)
    per_vertex = np.nanmean(ratio, axis=0)  # the same scale for every test
    np.testing.assert_allclose(np.where(moving, ratio, per_vertex), np.broadcast_to(per_vertex, ratio.shape),
                               rtol=1e-9, equal_nan=True)
    for axis, (lo, hi) in enumerate([(0.9, 1.25), (0.85, 1.3), (1.0, 1.0)]):
        s = per_vertex[:, axis][np.isfinite(per_vertex[:, axis])]
        assert s.min() >= lo - 1e-9 and s.max() <= hi + 1e-9
    # soft: no vertex moves further than the saturation length a (0.6 x the 99th percentile of training motion)
    got = heldout.soft_character(arrays)
    a = 0.6 * np.percentile(np.linalg.norm(np.asarray(arrays["rough_train"]) - rest, axis=-1), 99)
    assert np.linalg.norm(got["fine_test"] - rest, axis=-1).max() <= a * (1 + 1e-12)
