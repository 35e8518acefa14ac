"""The command line keeps parts: ctjax info, and dt restricted to some parts of multi-object files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ctjax._cli.main import main as cli
from ctjax._rigs.io import load_rig

sys.path.insert(0, str(Path(__file__).parent))
from test_gltf import MOUTH, ROOT, Scene, grid, soup, two_object_scene


def character(tmp_path: Path) -> Path:
    """The scene's objects without shape keys, another shape, and listed in another order."""
    s = Scene()
    hv, ht = grid(4, 0)
    mv, mt = grid(3, 1)
    sv, st = soup(hv * [1.2, 1.0, 1.5], ht)
    mouth = s.node(name="mouth", mesh=s.mesh([s.prim(mv * [1.3, 0.9, 1.0], mt, normals=True)], name="M"), **MOUTH)
    s.node(name="head", mesh=s.mesh([s.prim(sv, st, normals=True)], name="H"), children=[mouth], **ROOT)
    return s.save(tmp_path / "character.glb")


def test_info_prints_parts_shapes_and_welded_counts(tmp_path, capsys):
    path, _ = two_object_scene(tmp_path)
    assert cli(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "2 part(s), 3 shape(s), 25 vertices (63 in the file, 38 welded)" in out
    rows = {line.split()[0]: line.split()[1:] for line in out.splitlines() if line.startswith("  ")}
    assert rows["head"] == ["16", "54", "18", "2"] and rows["mouth"] == ["9", "9", "8", "2"]
    assert out.strip().endswith("shapes: jawOpen, smile, pucker")
    assert cli(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["file_vertices"] == 63 and [p["part"] for p in info["parts"]] == ["head", "mouth"]


@pytest.mark.slow  # two DT compilations: 20 s on the shared 2-core machine
def test_dt_on_some_parts_writes_the_whole_character_back(tmp_path, capsys):
    from ctjax._pipelines.dt import deformation_transfer

    src_path, _ = two_object_scene(tmp_path)
    char_path = character(tmp_path)
    out = tmp_path / "out.glb"
    assert cli(["-q", "dt", str(src_path), str(char_path), "-o", str(out), "--parts", "mouth"]) == 0
    result, char, src = load_rig(out), load_rig(char_path), load_rig(src_path)
    assert result.parts == char.parts == ("mouth", "head") and result.names == src.names
    src_mouth, _ = src.select_parts(["mouth"])
    char_mouth, index = char.select_parts(["mouth"])
    want = np.asarray(deformation_transfer(src_mouth.rest, src_mouth.shapes, char_mouth.rest, char_mouth.triangles))
    np.testing.assert_allclose(result.shapes[:, index], want, atol=5e-8)  # float32 file: measured 4.6e-9
    head = result.part_vertices("head")
    np.testing.assert_array_equal(result.shapes[:, head], np.broadcast_to(char.rest[head], (3, len(head), 3)))
    doc = json.loads(out.read_bytes()[20:20 + int.from_bytes(out.read_bytes()[12:16], "little")])
    assert doc["meshes"][0]["extras"]["targetNames"] == ["smile", "pucker"]  # jawOpen leaves the mouth still
    assert doc["meshes"][1]["extras"]["targetNames"] == list(src.names)  # the head still: zero targets, a part
    assert cli(["dt", str(src_path), str(char_path), "-o", str(tmp_path / "x.glb"), "--parts", "nose"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ctjax: error: ") and "no part named 'nose'" in err and "\n" not in err


@pytest.mark.slow  # a fit and a transfer compiled: ~30 s on the shared 2-core machine
def test_transfer_on_some_parts_of_a_multi_object_rig(tmp_path):
    from ctjax._model.model import CharacterTransfer
    from ctjax._rigs.io import save_rig

    rough_path, _ = two_object_scene(tmp_path)
    rough = load_rig(rough_path)
    mouth_ids = rough.part_vertices("mouth")
    smile = np.array(rough["smile"])
    smile[mouth_ids] += np.random.default_rng(3).normal(scale=0.05, size=(len(mouth_ids), 3))
    save_rig(rough.with_shapes(["smile"], smile[None]), tmp_path / "fine.glb")
    out = tmp_path / "out.glb"
    assert cli(["-q", "transfer", str(rough_path), "--fine", str(tmp_path / "fine.glb"), "-o", str(out),
                "--parts", "mouth", "--regions", "single", "--levels", "0"]) == 0
    result = load_rig(out)
    assert result.parts == rough.parts and result.names == rough.names
    head = rough.part_vertices("head")
    np.testing.assert_array_equal(result.shapes[:, head], rough.shapes[:, head])  # left as they were, exactly
    np.testing.assert_allclose(result["smile"], smile, atol=6e-8)  # the training sculpt, kept whole: measured 6e-9
    sub, index = rough.select_parts(["mouth"])
    model = CharacterTransfer.fit(sub.rest, sub.triangles, sub["smile"][None], smile[index][None],
                                  regions="single", levels=0, lambdas=(), names=["smile"])
    for name in ("jawOpen", "pucker"):
        want = np.asarray(model.transfer(sub[name][None]))[0]
        np.testing.assert_allclose(result[name][index], want, atol=1e-7)  # float32 file: measured 9.4e-9
    meta = json.loads((tmp_path / "out.glb.ctjax.json").read_text())
    assert meta["parts"] == ["mouth"] and meta["n_vertices"] == len(index)


@pytest.mark.slow  # one DT compilation: ~20 s on the shared 2-core machine
def test_dt_multi_object_onto_objects_listed_in_another_order(tmp_path):
    """`ctjax dt head.glb character.glb`: the character's objects (no shape keys) in another order."""
    from ctjax._pipelines.dt import deformation_transfer

    src_path, _ = two_object_scene(tmp_path)
    char_path = character(tmp_path)
    out = tmp_path / "out.glb"
    assert cli(["-q", "dt", str(src_path), str(char_path), "-o", str(out)]) == 0
    result, char, src = load_rig(out), load_rig(char_path), load_rig(src_path)
    assert result.parts == ("mouth", "head") and result.names == src.names
    sub, index = char.select_parts(list(src.parts))  # the source's order: head, then mouth
    assert index.tolist() == list(range(9, 25)) + list(range(9))
    want = np.asarray(deformation_transfer(src.rest, src.shapes, sub.rest, sub.triangles))
    np.testing.assert_allclose(result.shapes[:, index], want, atol=4e-7)  # float32 file: measured 3.7e-8


def test_eval_reports_each_part(tmp_path, capsys):
    """``ctjax eval`` on a rig with part labels: each part's RMSE per shape and its held-out / all
    means, equal to a NumPy computation on the part's own vertices."""
    from ctjax._rigs.io import save_rig
    from ctjax._rigs.rig import Rig

    rng = np.random.default_rng(0)
    rest = rng.normal(size=(8, 3))
    polygons = np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6], [5, 7, 6]])
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1], np.int32)
    names = ["a", "b", "c"]
    truth = rest + rng.normal(size=(3, 8, 3))
    out = truth + rng.normal(scale=0.1, size=(3, 8, 3))
    kw = dict(polygons=polygons, names=names, parts=("face", "teeth"), vertex_part=labels)
    save_rig(Rig(rest, shapes=out, **kw), tmp_path / "out.npz")
    save_rig(Rig(rest, shapes=truth, **kw), tmp_path / "truth.npz")
    assert cli(["eval", str(tmp_path / "out.npz"), str(tmp_path / "truth.npz"), "--train", "a", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["parts"] == ["face", "teeth"]
    ref = {n: {p: float(np.sqrt(np.mean(np.sum((out[k, labels == i] - truth[k, labels == i]) ** 2, -1))))
               for i, p in enumerate(["face", "teeth"])} for k, n in enumerate(names)}
    for n in names:
        for p in ("face", "teeth"):
            assert summary["part_rmse"][n][p] == pytest.approx(ref[n][p], rel=1e-12)
    for p in ("face", "teeth"):
        means = summary["mean_part_rmse"][p]
        assert means["all"] == pytest.approx(np.mean([ref[n][p] for n in names]), rel=1e-12)
        assert means["held_out"] == pytest.approx(np.mean([ref[n][p] for n in ("b", "c")]), rel=1e-12)
    assert cli(["eval", str(tmp_path / "out.npz"), str(tmp_path / "truth.npz"), "--train", "a"]) == 0
    text = capsys.readouterr().out
    assert "mean RMSE per part" in text and text.rstrip().splitlines()[-1].split()[0] == "teeth"
