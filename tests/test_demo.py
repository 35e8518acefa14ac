"""``ctjax demo`` (``run_demo``): the default demo, end to end, and the rules for its output folder.

The default configuration runs once per module (with force, into a folder that already holds files);
the folder checks fail before any work is done.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from matplotlib.image import imread

import ctjax
from ctjax._demo import facegen as fg
from ctjax._demo.demo import METHODS, _check_out, file_name, run_demo

PNGS = ("error_maps.png", "regions.png")
FILES = ("report.md", "report.json", *PNGS)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo, run in full once: with force, into a folder that holds a user's file and a stale demo
    file (``test_force_replaces_only_the_demo_files`` checks what became of them); its progress printed."""
    out = tmp_path_factory.mktemp("demo") / "ctjax-demo"
    (out / "sculpted").mkdir(parents=True)
    (out / "mine.txt").write_text("keep me")
    (out / "sculpted" / "jawOpen.obj").write_text("stale")  # a demo file: replaced
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        summary = run_demo(out, force=True)
    return out, summary, printed.getvalue()


def expected_names():
    return fg._demo_weights(fg.EXPRESSION_NAMES, 0, 8)[2]


@pytest.mark.slow
def test_every_file_is_written(demo):
    out, summary, _ = demo
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in out.iterdir()) == sorted([*FILES, "rough", "sculpted", "mine.txt"])
    leftovers = [p for p in out.rglob(".*")]
    assert leftovers == [], f"temporary files left: {leftovers}"
    assert set(summary["files"]) == {*FILES, "sculpted/", "rough/"}


@pytest.mark.parametrize("name", PNGS)
@pytest.mark.slow
def test_pictures_are_valid_and_not_blank(demo, name):
    out, _, _ = demo
    assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(out / name)[..., :3]
    h, w = img.shape[:2]
    assert h > 300 and w > 300
    assert img.var() > 0.01  # not one flat colour
    assert len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200  # shaded, coloured


@pytest.mark.slow
def test_report_json_table_and_ct_beats_dt(demo):
    out, summary, _ = demo
    rep = json.loads((out / "report.json").read_text())
    assert rep == json.loads(json.dumps(summary))  # the returned summary is what was written
    names = expected_names()
    assert list(rep["per_expression"]) == list(names)
    for name, row in rep["per_expression"].items():
        assert set(METHODS) <= set(row), name
        for key in METHODS:
            assert np.isfinite(row[key]["rmse_cm"]) and 0.0 <= row[key]["rmse_cm"] <= row[key]["max_cm"]
    table = rep["rmse_cm"]
    assert set(table) == set(METHODS)
    # the means are over the held-out tests: jawOpen's weights are a training pair's, so it is left out
    assert rep["per_expression"]["single:jawOpen"]["training_example"] is True
    held = np.array([not rep["per_expression"][n]["training_example"] for n in names])
    singles = np.array([n.startswith("single:") for n in names])
    assert rep["counts"] == {"singles": 20, "mixes": 8, "all": 28, "training_left_out": ["single:jawOpen"],
                             "tests_with_training": 29}
    for key, row in table.items():
        per = np.array([rep["per_expression"][n][key]["rmse_cm"] for n in names])
        np.testing.assert_allclose([row["singles"], row["mixes"], row["all"]],
                                   [per[held & singles].mean(), per[held & ~singles].mean(), per[held].mean()],
                                   rtol=1e-12)  # fmt: skip
        np.testing.assert_allclose(rep["rmse_cm_with_training"][key]["all"], per.mean(), rtol=1e-12)
    # Character Transfer does better than Deformation Transfer on the held-out tests (measured: 0.0451 ->
    # 0.0358 cm, a ratio of 0.79; with jawOpen, where CT is exact, the ratio was 0.48)
    assert table["ct_auto"]["all"] < 0.85 * table["dt"]["all"]
    assert table["ct_auto"]["mixes"] < table["dt"]["mixes"]
    assert rep["ct_better_than_dt"] is True
    # the default method, beside the paper's: better than DT on the held-out tests (measured: 0.797 x DT,
    # the paper's 0.793; the evidence rule leaves DT where the pairs do not show an input's own motion)
    assert table["default"]["all"] < 0.85 * table["dt"]["all"]
    assert rep["default_better_than_dt"] is True
    # the report's sentence: a training example is reproduced exactly by the paper's method, any regions
    for key in ("ct_auto", "ct_one", "ct_subjective"):
        assert rep["per_expression"]["single:jawOpen"][key]["rmse_cm"] < 1e-4, key
    assert rep["regions"] == {"levels": 4, "automatic": 16, "one": 1, "subjective": 10}
    assert rep["timings"]["total_s"] > 0 and len(rep["timings"]["steps"]) == 10
    # the learned amplitude (beyond the paper): a positive shrink, training examples reproduced as well
    # as CT does (6e-6 cm for jawOpen, against its DT error 0.83: the anchors, not the mappings), and
    # better than CT alone on this character (0.0346 -> 0.0232 cm when measured)
    assert rep["amplitude_shrink"] > 0
    for name, row in rep["per_expression"].items():
        if row["training_example"]:
            assert row["ct_amplitude"]["rmse_cm"] < max(1e-4, 1.01 * row["ct_auto"]["rmse_cm"]), name
    assert table["ct_amplitude"]["all"] < table["ct_auto"]["all"]
    assert "process_s" not in rep["timings"]  # the time since the process started counted pip (with &&)
    for key in ("ctjax", "jax", "numpy", "python", "platform"):
        assert rep["versions"][key], key
    assert rep["versions"]["ctjax"] == ctjax.__version__


@pytest.mark.slow
def test_report_md_has_the_table_and_every_expression(demo):
    out, summary, _ = demo
    text = (out / "report.md").read_text()
    for label in METHODS.values():
        assert label in text
    for name in expected_names():
        assert f"| {name}" in text
    assert f"{summary['rmse_cm']['ct_auto']['all']:.4f}" in text
    assert "| method | singles (20) | mixes (8) | all (28) | vs DT |" in text and "held-out" in text
    assert "single:jawOpen (training example, not in the means)" in text
    assert "](error_maps.png)" in text and "](regions.png)" in text


@pytest.mark.slow
def test_error_maps_show_held_out_shapes_and_one_where_the_default_is_worse(demo):
    """The figure's rows (DT, the default method, the paper's with automatic regions): no training
    example, and the test where the default is most worse than DT when there is one; one colour scale
    per row (the row's 99th percentile of vertex error)."""
    _, rep, _ = demo
    maps, per = rep["error_maps"], rep["per_expression"]
    assert maps["method"] == "default" and maps["paper"] == "ct_auto"
    assert len(maps["vmax_cm"]) == len(maps["shapes"]) >= 4
    assert not any(per[n]["training_example"] for n in maps["shapes"])
    worse = [n for n, r in per.items() if not r["training_example"] and r["default"]["rmse_cm"] > r["dt"]["rmse_cm"]]
    if worse:
        most = max(worse, key=lambda n: per[n]["default"]["rmse_cm"] / per[n]["dt"]["rmse_cm"])
        assert most in maps["shapes"]
        assert any(t.endswith("(worse than DT)") for t in maps["titles"])
    for name, top in zip(maps["shapes"], maps["vmax_cm"]):
        assert 0 < top <= max(per[name][k]["max_cm"] for k in ("dt", "default", "ct_auto"))


@pytest.mark.parametrize("folder", ["sculpted", "rough"])
@pytest.mark.slow
def test_obj_folders_load_back(demo, folder):
    out, summary, _ = demo
    rig = ctjax.load_rig(out / folder)
    names = expected_names()
    assert rig.names == tuple(file_name(n) for n in names)
    assert "jawOpen" in rig.names and "mix_0" in rig.names
    assert rig.n_vertices == summary["scenario"]["vertices"]
    assert len(rig.triangles) == summary["scenario"]["triangles"]
    # the shapes are the ones the report measured: recompute their errors against the character's truth
    character = fg.make_character_rig(0)
    np.testing.assert_allclose(rig.rest, character.rest, atol=1e-12)
    truth = character.mix(fg._demo_weights(fg.EXPRESSION_NAMES, 0, 8)[1])
    rmse = np.sqrt(np.mean(np.sum((rig.shapes - truth) ** 2, axis=-1), axis=-1))
    key = "default" if folder == "sculpted" else "dt"
    np.testing.assert_allclose(rmse, [summary["per_expression"][n][key]["rmse_cm"] for n in names], rtol=1e-9)


def test_refuses_a_non_empty_folder_without_force(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="--force"):
        run_demo(tmp_path, quiet=True)
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]
    with pytest.raises(NotADirectoryError):
        run_demo(tmp_path / "mine.txt", quiet=True)


def test_force_never_replaces_folders_it_did_not_write(tmp_path):
    (tmp_path / "sculpted").mkdir()
    (tmp_path / "sculpted" / "my_notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="my_notes.txt"):
        run_demo(tmp_path, force=True, quiet=True)
    (tmp_path / "sculpted" / "my_notes.txt").unlink()
    (tmp_path / "report.md").mkdir()
    with pytest.raises(IsADirectoryError):
        run_demo(tmp_path, force=True, quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md", "sculpted"]


@pytest.mark.slow
def test_force_replaces_only_the_demo_files(demo, capsys):
    """The fixture's run went, with force, into a folder holding a user's file and a stale demo file."""
    out, summary, printed = demo
    assert (out / "mine.txt").read_text() == "keep me"
    assert (out / "sculpted" / "jawOpen.obj").read_text() != "stale"
    # progress: one timed line per step, the table, and where everything went
    steps = [line for line in printed.splitlines() if line.startswith("[")]
    assert len(steps) == 10 and all(line.rstrip().endswith(" s") for line in steps), printed
    assert steps[0].startswith("[ 1/10] generating demo data") and steps[-1].startswith("[10/10]")
    assert "CT, automatic regions" in printed and str(out) in printed and "report.md" in printed
    (out / "mine.txt").unlink()
    with pytest.raises(FileExistsError):  # now non-empty with the demo's own files: still needs force
        run_demo(out, quiet=True)
    assert capsys.readouterr().out == ""  # quiet prints nothing


def test_a_missing_folder_is_created(tmp_path, monkeypatch):
    """The folder (and its parents) is made before any work: stopped at the first step, it exists."""
    from ctjax._demo import demo as demo_module

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(demo_module.facegen, "make_demo_scenario", stop)
    with pytest.raises(Stop):
        run_demo(tmp_path / "a" / "b", quiet=True)
    assert (tmp_path / "a" / "b").is_dir()


def test_an_empty_existing_folder_needs_no_force(tmp_path):
    _check_out(tmp_path, False, set())  # the check run_demo makes first: passes
    (tmp_path / "x").write_text("")
    with pytest.raises(FileExistsError):
        _check_out(tmp_path, False, set())


@pytest.mark.parametrize(("test_name", "stem"), [("single:jawOpen", "jawOpen"), ("mix:0", "mix_0"),
                                                 ("single:a/b", "a_b"), ("odd:.x", "odd_.x"),
                                                 ("single:", "single_")])  # fmt: skip
def test_file_names(test_name, stem):
    assert file_name(test_name) == stem


def test_an_obj_folder_without_neutral_is_cleared_file_by_file(tmp_path):
    """With force, an existing ``sculpted/`` holding only demo file names (but no neutral.obj, which
    save_rig needs before it replaces a folder) is emptied and rewritten."""
    from ctjax._demo.demo import _save_folder

    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    rig = ctjax.Rig(rest, np.array([[0, 1, 2]]), ("jawOpen",), rest[None] + 0.1)
    folder = tmp_path / "sculpted"
    folder.mkdir()
    (folder / "jawOpen.obj").write_text("stale")
    _save_folder(rig, folder)
    back = ctjax.load_rig(folder)
    assert back.names == ("jawOpen",)
    np.testing.assert_allclose(back["jawOpen"], rest + 0.1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sculpted"]
