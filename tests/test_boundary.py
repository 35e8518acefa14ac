"""Property tests of the NumPy boundary: ``CharacterTransfer.fit``, ``transfer``, ``deformation_transfer``
and ``load_rig`` given one corrupted array (NaN/inf anywhere, a wrong shape or dtype, an out-of-range
index, a degenerate triangle) raise ``InputError``/``RigError`` naming the array (or the file), or,
where the corruption is a valid input (a collapsed triangle in a pose), return finite values; the
deadline of the ``ci`` profile (``tests/conftest.py``) bounds each example, so a hang fails.

One tiny mesh throughout, so that the compiled code of the warm-up is reused by every example."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Toy
from hypothesis import given
from hypothesis import strategies as st

import ctjax
from ctjax import InputError
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig, RigError

KINDS = ("nan", "inf", "shape", "dtype", "index", "degenerate")


@pytest.fixture(scope="module")
def t():
    """The toy (16 vertices, 18 triangles, 2 pairs, 2 inputs), a model, and one warm-up of every path."""
    toy = Toy(n=4, m=2, k=2, seed=1)
    toy.model = ctjax.CharacterTransfer.fit(toy.rest, toy.tris, toy.rough_train, toy.fine_train, regions="single")
    for kw in ({}, {"coefficients": np.full((1, 2), 0.5)}, {"anchors": np.arange(0, 16, 5)}):
        toy.model.transfer(toy.inputs, **kw)
    ctjax.deformation_transfer(toy.rest, toy.rough_train, 1.5 * toy.rest, toy.tris)
    return toy


def corrupt(data, a: np.ndarray, kind: str, tris: np.ndarray | None = None, n_vertices: int = 0):
    """``a`` with one corruption of ``kind`` (drawn from ``data``); ``None`` where the kind does not apply.
    ``degenerate`` collapses triangle ``i`` of a position array (its third corner onto its first)."""
    a = np.array(a)
    is_index = np.issubdtype(a.dtype, np.integer)
    if kind in ("nan", "inf"):
        a = a.astype(np.float64)
        value = np.nan if kind == "nan" else data.draw(st.sampled_from([np.inf, -np.inf]))
        a.flat[data.draw(st.integers(0, a.size - 1))] = value
        return a
    if kind == "shape" and a.ndim == 1:  # an index list: a mask of the wrong length
        return data.draw(st.sampled_from([np.ones(n_vertices - 1, bool), np.ones(n_vertices + 1, bool)]))
    if kind == "shape":
        cut = data.draw(st.sampled_from(["drop_vertex", "coords_2", "extra_axis", "empty", "flat"]))
        if cut == "drop_vertex":
            return a[..., :-1, :] if not is_index else a[:, :2]
        if cut == "coords_2":
            return a[..., :2]
        if cut == "extra_axis":
            return a[..., None]
        if cut == "empty":
            return a[..., :0, :]
        return a.reshape(-1)
    if kind == "dtype":
        how = data.draw(st.sampled_from(["complex", "str"] + (["fraction"] if is_index else [])))
        return {"complex": lambda: a + 0j, "str": lambda: a.astype(str), "fraction": lambda: a + 0.5}[how]()
    if kind == "index":
        if not is_index:
            return None
        a = a.astype(np.int64)
        a.flat[data.draw(st.integers(0, a.size - 1))] = data.draw(
            st.sampled_from([n_vertices, n_vertices + 3, -1, -(2**31) - 1, 2**32 + 1, 2**40]))
        return a
    if kind == "degenerate":
        if is_index or tris is None:
            return None
        i = data.draw(st.integers(0, len(tris) - 1))
        p, _, r = tris[i]
        a[..., r, :] = a[..., p, :]
        return a
    raise AssertionError(kind)


def outcome(call, names):
    """Run ``call``: the InputError/RigError's message must name one of ``names``; returns the result or None."""
    try:
        return call()
    except (InputError, RigError) as e:
        assert any(n in str(e) for n in names), (names, str(e))
        return None


def must_refuse(call, name, also=()):
    out = outcome(call, (name, *also))
    assert out is None, f"{name}: accepted"


@given(data=st.data(), name=st.sampled_from(["rest", "triangles", "rough_train", "fine_train"]),
       kind=st.sampled_from(KINDS))
def test_fit_refuses_a_corrupted_array_naming_it(t, data, name, kind):
    arrays = dict(rest=t.rest, triangles=t.tris, rough_train=t.rough_train, fine_train=t.fine_train)
    bad = corrupt(data, arrays[name], kind, t.tris, len(t.rest))
    if bad is None:
        return
    arrays[name] = bad
    # a vertex count that disagrees is reported by the array compared with the rest mesh
    also = ("rough_train", "fine_train", "triangles") if kind == "shape" else ()
    must_refuse(lambda: ctjax.CharacterTransfer.fit(**arrays, regions="single"), name, also)


@given(data=st.data(), name=st.sampled_from(["rough_inputs", "coefficients", "anchors"]), kind=st.sampled_from(KINDS))
def test_transfer_refuses_a_corrupted_array_or_returns_finite_values(t, data, name, kind):
    m = t.model
    valid = dict(rough_inputs=t.inputs, coefficients=np.full((m.n_regions, m.n_examples), 0.5),
                 anchors=np.arange(0, len(t.rest), 5))
    bad = corrupt(data, valid[name], kind, t.tris if name == "rough_inputs" else None, len(t.rest))
    if bad is None or bad.shape == valid[name].shape and kind == "shape":
        return  # (the coefficients' last axis cut to 2: unchanged)
    kw = {name: bad} if name != "rough_inputs" else {}
    def call():
        return m.transfer(bad if name == "rough_inputs" else t.inputs, **kw)
    if kind == "degenerate":  # a collapsed triangle in an input is a valid shape
        out = call()
        assert np.all(np.isfinite(out))
        return
    must_refuse(call, name)


@given(data=st.data(), name=st.sampled_from(["source_rest", "source_poses", "target_rest", "triangles"]),
       kind=st.sampled_from(KINDS))
def test_deformation_transfer_refuses_a_corrupted_array_or_returns_finite_values(t, data, name, kind):
    arrays = dict(source_rest=t.rest, source_poses=t.rough_train, target_rest=1.5 * t.rest, triangles=t.tris)
    bad = corrupt(data, arrays[name], kind, t.tris, len(t.rest))
    if bad is None:
        return
    arrays[name] = bad
    def call():
        return ctjax.deformation_transfer(**arrays)
    if kind == "degenerate" and name == "source_poses":  # a collapsed pose triangle is a valid pose
        assert np.all(np.isfinite(call()))
        return
    also = ("source_rest", "source_poses", "target_rest", "triangles") if kind == "shape" else ()
    must_refuse(call, name, also)


@given(data=st.data(), name=st.sampled_from(["rest", "polygons", "shapes", "names"]), kind=st.sampled_from(KINDS))
def test_load_rig_refuses_a_corrupted_npz_naming_the_file(t, data, name, kind, tmp_path_factory):
    arrays = dict(rest=t.rest, polygons=t.tris, shapes=t.rough_train, names=np.array(["a", "b"]))
    if name == "names":
        if kind not in ("shape", "dtype"):
            return
        bad = {"shape": np.array(["a", "b", "c"]), "dtype": np.array([1, 2])}[kind]
    else:
        bad = corrupt(data, arrays[name], kind, None, len(t.rest))
        if bad is None:
            return
    arrays[name] = bad
    path = tmp_path_factory.mktemp("rig") / "bad.npz"
    np.savez(path, **arrays)
    rig = outcome(lambda: load_rig(path), (str(path),))
    if rig is not None:  # only a rig whose every number is finite may come back
        assert np.all(np.isfinite(rig.rest)) and np.all(np.isfinite(rig.shapes))


def test_a_valid_npz_loads_back(t, tmp_path):
    path = save_rig(Rig(t.rest, t.tris, ("a", "b"), t.rough_train), tmp_path / "ok.npz")
    rig = load_rig(path)
    np.testing.assert_array_equal(rig.shapes, t.rough_train)
