"""The CLI flags nothing else exercises, each against the library call it stands for: ``dt --chunk``
(the padded last chunk) and ``--solver``, ``transfer --chunk``, ``--save-regions`` (and its refusal to
overwrite), ``--manifest --distributed``, ``--coefficients learned``, ``segment --levels`` and
``segment --save`` (and its refusal to overwrite). Small generated grids, so this file is cheap."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import Toy, smooth_field

import ctjax
from ctjax._cli import main as _cli
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig

NAMES = ["a", "b", "c", "d", "e"]
TRAIN = ["a", "b", "c"]
SCULPT = ["d", "e"]


def run(*argv) -> int:
    return _cli.main([str(a) for a in argv])


def one_line_error(capsys, code, rc=2) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert code == rc and len(err) == 1 and err[0].startswith("ctjax: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """A source grid with 5 shapes, a target grid of other proportions, its rough rig (by ``dt``) and
    fine training shapes (the rough ones plus a smooth style)."""
    d = tmp_path_factory.mktemp("cli_options")
    t = Toy(n=9, m=3, k=1, seed=7)
    rng = np.random.default_rng(2)
    shapes = t.rest + np.stack([smooth_field(t.rest, rng) for _ in NAMES])
    save_rig(Rig(t.rest, t.tris, NAMES, shapes), d / "source.npz")
    target = t.rest * [1.2, 0.9, 1.1]
    save_rig(Rig(target, t.tris), d / "target.npz")
    rough = ctjax.deformation_transfer(t.rest, shapes, target, t.tris)
    save_rig(Rig(target, t.tris, NAMES, rough), d / "rough.npz")
    style = np.stack([smooth_field(t.rest, rng, 0.02) for _ in TRAIN])
    save_rig(Rig(target, t.tris, TRAIN, rough[:3] + style), d / "fine.npz")
    return d, t, shapes, target, rough, rough[:3] + style


@pytest.mark.parametrize("solver", ["direct", "cg"])
def test_dt_chunk_and_solver_are_the_library_dt(rigs, solver):
    """5 shapes in chunks of 2: the last chunk is padded; the output is the library's DT with that solver."""
    d, t, shapes, target, _, _ = rigs
    assert run("-q", "dt", d / "source.npz", d / "target.npz", "-o", d / f"dt_{solver}.npz", "--chunk", "2",
               "--solver", solver) == 0
    want = ctjax.deformation_transfer(t.rest, shapes, target, t.tris, solver=solver)
    np.testing.assert_allclose(load_rig(d / f"dt_{solver}.npz").shapes, want, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_transfer_chunk_and_save_regions(rigs, capsys):
    d, t, _, target, rough, fine = rigs
    args = ("transfer", d / "rough.npz", "--fine", d / "fine.npz", "--levels", "2", "--chunk", "1", "--method", "paper",
            "--save-regions", d / "regions.npy")
    assert run("-q", *args, "-o", d / "out.npz") == 0
    model = ctjax.CharacterTransfer.fit(target, t.tris, rough[:3], fine, levels=2, method="paper")
    out = load_rig(d / "out.npz")
    np.testing.assert_allclose(np.stack([out[n] for n in SCULPT]), model.transfer(rough[3:]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.load(d / "regions.npy"), np.asarray(model.regions))
    meta = json.loads((d / "out.npz.ctjax.json").read_text())
    assert meta["chunk"] == 1 and meta["n_regions"] == 4
    # an existing --save-regions file is kept without --force (and nothing is written), replaced with it
    np.save(d / "regions.npy", np.zeros(3, np.int32))
    before = (d / "regions.npy").read_bytes()
    line = one_line_error(capsys, run(*args, "-o", d / "out2.npz"))
    assert str(d / "regions.npy") in line
    assert (d / "regions.npy").read_bytes() == before and not (d / "out2.npz").exists()
    assert run("-q", *args, "-o", d / "out2.npz", "--force") == 0
    np.testing.assert_array_equal(np.load(d / "regions.npy"), np.asarray(model.regions))


@pytest.mark.slow
def test_manifest_distributed_initialises_jax_first(rigs, monkeypatch):
    """``--distributed`` calls ``jax.distributed.initialize()`` once, before any rig is transferred."""
    import jax

    d = rigs[0]
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: calls.append((a, k)))
    (d / "m.json").write_text(json.dumps([{"rough": "rough.npz", "fine": "fine.npz", "out": "m_out.npz",
                                           "regions": "single"}]))
    assert run("-q", "transfer", "--manifest", d / "m.json", "--distributed") == 0
    assert calls == [((), {})]
    assert load_rig(d / "m_out.npz").names == tuple(NAMES)


def test_segment_levels_and_save(rigs, capsys):
    d, t, _, target, rough, fine = rigs
    args = ("segment", d / "rough.npz", "--fine", d / "fine.npz", "--levels", "3", "-o", d / "seg.png",
            "--save", d / "seg.npy")
    assert run("-q", *args) == 0
    model = ctjax.CharacterTransfer.fit(target, t.tris, rough[:3], fine, levels=3, method="paper")
    np.testing.assert_array_equal(np.load(d / "seg.npy"), np.asarray(model.regions))
    assert len(np.unique(np.load(d / "seg.npy"))) == 8
    # an existing --save file is refused without --force (untouched, no picture written), replaced with it
    np.save(d / "seg.npy", np.zeros(2, np.int32))
    before = (d / "seg.npy").read_bytes()
    again = (*args[:-4], "-o", d / "seg2.png", "--save", d / "seg.npy")
    assert str(d / "seg.npy") in one_line_error(capsys, run(*again))
    assert (d / "seg.npy").read_bytes() == before and not (d / "seg2.png").exists()
    assert run("-q", *again, "--force") == 0
    np.testing.assert_array_equal(np.load(d / "seg.npy"), np.asarray(model.regions))


@pytest.mark.slow
def test_transfer_coefficients_learned_is_the_library_estimator(rigs):
    d, t, _, target, rough, fine = rigs
    assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "learned.npz",
               "--regions", "single", "--coefficients", "learned", "--method", "paper") == 0
    model = ctjax.CharacterTransfer.fit(target, t.tris, rough[:3], fine, regions="single",
                                        method="paper").learn_estimator()
    want = model.transfer(rough[3:], coefficients="learned")
    out = load_rig(d / "learned.npz")
    np.testing.assert_allclose(np.stack([out[n] for n in SCULPT]), want, rtol=0, atol=1e-9)
    meta = json.loads((d / "learned.npz.ctjax.json").read_text())
    assert meta["coefficients_mode"] == "learned" and meta["estimator"] is not None


@pytest.mark.slow
def test_transfer_default_method_is_the_library_default(rigs, capsys):
    """``ctjax transfer`` without ``--method`` is ``fit()``'s default (``method="ctjax"``, its default
    coefficients); ``--gain`` needs ``--method paper``."""
    d, t, _, target, rough, fine = rigs
    assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "default.npz",
               "--regions", "single") == 0
    model = ctjax.CharacterTransfer.fit(target, t.tris, rough[:3], fine, regions="single")
    assert model.method == "ctjax"
    out = load_rig(d / "default.npz")
    np.testing.assert_allclose(np.stack([out[n] for n in SCULPT]), model.transfer(rough[3:]), rtol=0, atol=1e-9)
    meta = json.loads((d / "default.npz.ctjax.json").read_text())
    assert meta["method"] == "ctjax" and meta["coefficients_mode"] == "none"
    code = run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "g.npz", "--gain", "learned")
    assert code != 0 and "--method paper" in capsys.readouterr().err
    assert not (d / "g.npz").exists()
