"""The command line: dt -> transfer -> eval end to end (in-process and as ``python -m ctjax``), the
sidecar, segment, the error paths (exit 2, one line naming the file, no traceback unless --debug),
--help of every command, and demo dispatch.

Small data: 8 shapes of the coarse generated faces (1.6K vertices), so that each jitted function is
compiled once (the CLI pads its chunks to one shape; the library comparisons below use that shape).
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

import ctjax
from ctjax._cli import evaluate as _eval_command
from ctjax._cli import main as _cli
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig

ICT_NARROW = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict_facekit" / "ict_narrow_face.npz"
TRAIN = ["jawOpen", "mouthSmile_L", "eyeBlink_L", "browInnerUp"]
SCULPT = ["jawLeft", "mouthSmile_R", "eyeBlink_R", "browDown_L"]
NAMES = TRAIN + SCULPT


def run(*argv: str) -> int:
    return _cli.main([str(a) for a in argv])


def assert_one_line_error(capsys, code: int, *needles: str, rc: int = 2) -> str:
    """The command failed with ``rc`` and exactly one stderr line ``ctjax: error: ...`` naming each needle."""
    out = capsys.readouterr()
    assert code == rc, out.err
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith("ctjax: error: "), out.err
    assert "Traceback" not in out.err
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def flow(tmp_path_factory):
    """Source rig, character neutral and truth on disk; ``dt`` then ``transfer`` run in-process."""
    d = tmp_path_factory.mktemp("cli")
    src = ctjax.make_source_rig(resolution="coarse")
    char = ctjax.make_character_rig(resolution="coarse")
    idx = [src.names.index(n) for n in NAMES]
    save_rig(Rig(src.rest, src.triangles, NAMES, src.shapes[idx]), d / "source.npz")
    save_rig(Rig(char.rest, char.triangles), d / "neutral.obj")
    truth = Rig(char.rest, char.triangles, NAMES, char.shapes[idx])
    save_rig(truth, d / "truth.npz")
    assert run("dt", d / "source.npz", d / "neutral.obj", "-o", d / "rough.npz", "--quiet") == 0
    save_rig(truth.subset(TRAIN), d / "fine.npz")  # the artist's sculpts: the truth, for four shapes
    assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "out.npz",
               "--method", "paper") == 0
    return types.SimpleNamespace(dir=d, src=src, char=char, truth=truth)


def test_dt_output_is_target_rest_plus_library_dt(flow):
    d = flow.dir
    rough, neutral = load_rig(d / "rough.npz"), load_rig(d / "neutral.obj")
    assert rough.names == tuple(NAMES)
    np.testing.assert_array_equal(rough.rest, neutral.rest)
    np.testing.assert_array_equal(rough.polygons, neutral.polygons)
    source = load_rig(d / "source.npz")
    expect = ctjax.deformation_transfer(source.rest, source.shapes, neutral.rest, neutral.triangles)
    np.testing.assert_allclose(rough.shapes, expect, rtol=0, atol=1e-9)
    assert not list(d.glob(".*")), "temporary files left behind"


def test_dt_repair_flips_is_the_library_repair(flow, capsys):
    d = flow.dir
    assert run("dt", d / "source.npz", d / "neutral.obj", "-o", d / "rough_repaired.npz", "--repair-flips") == 0
    said = capsys.readouterr()
    assert "flip repair:" in said.out + said.err
    rough, neutral, source = load_rig(d / "rough_repaired.npz"), load_rig(d / "neutral.obj"), load_rig(d / "source.npz")
    expect = ctjax.deformation_transfer(source.rest, source.shapes, neutral.rest, neutral.triangles, repair_flips=True)
    np.testing.assert_allclose(rough.shapes, expect, rtol=0, atol=1e-9)
    from ctjax._pipelines.flips import turned_over

    by_source = turned_over(source.shapes, source.rest, source.triangles)
    assert not np.any(turned_over(rough.shapes, neutral.rest, neutral.triangles) & ~by_source)


def test_transfer_keeps_training_shapes_and_writes_sidecar(flow):
    d = flow.dir
    out, rough, fine = load_rig(d / "out.npz"), load_rig(d / "rough.npz"), load_rig(d / "fine.npz")
    assert out.names == rough.names
    np.testing.assert_array_equal(out.rest, rough.rest)
    np.testing.assert_array_equal(out.polygons, rough.polygons)
    for n in TRAIN:
        np.testing.assert_array_equal(out[n], fine[n])  # kept exactly
    # sculpted: the library's Character Transfer of the same arrays (measured: identical)
    model = ctjax.CharacterTransfer.fit(rough.rest, rough.triangles, np.stack([rough[n] for n in TRAIN]),
                                        np.stack([fine[n] for n in TRAIN]), levels=4, method="paper")
    made = model.transfer(np.stack([rough[n] for n in SCULPT]))
    np.testing.assert_allclose(np.stack([out[n] for n in SCULPT]), made, rtol=0, atol=1e-12)
    meta = json.loads((d / "out.npz.ctjax.json").read_text())
    assert meta["training_names"] == TRAIN and meta["sculpted_names"] == SCULPT
    assert meta["ctjax_version"] == ctjax.__version__
    assert meta["levels"] == 4 and meta["regions_mode"] == "auto" and meta["bounds"] == [0.0, 1.0]
    assert meta["solver"] in ("direct", "cg") and meta["solver_requested"] == "auto"
    assert len(meta["regions"]) == len(rough.triangles) and max(meta["regions"]) + 1 == meta["n_regions"] == 16
    assert set(meta["coefficients"]) == set(SCULPT)
    for c in meta["coefficients"].values():
        assert np.shape(c) == (16, len(TRAIN)) and 0.0 <= np.min(c) and np.max(c) <= 1.0
    assert {"load", "fit", "transfer", "write", "total"} <= set(meta["timings_s"])
    assert meta["inputs"] == {"rough": str(d / "rough.npz"), "fine": str(d / "fine.npz")}


@pytest.mark.slow
def test_transfer_gain_and_coefficient_options_are_the_library_calls(flow, capsys):
    """``--gain K --coefficients none`` is the library's amplitude alone; ``--gain learned`` learns
    the shrink as the library does; the sidecar records both; bad values are usage errors."""
    d = flow.dir
    rough, fine = load_rig(d / "rough.npz"), load_rig(d / "fine.npz")
    assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "amp.npz", "--gain", "0.5",
               "--method", "paper", "--coefficients", "none", "--regions", "single") == 0
    model = ctjax.CharacterTransfer.fit(rough.rest, rough.triangles, np.stack([rough[n] for n in TRAIN]),
                                        np.stack([fine[n] for n in TRAIN]), regions="single", gain=0.5, method="paper")
    out = load_rig(d / "amp.npz")
    expect = model.transfer(np.stack([rough[n] for n in SCULPT]), coefficients="none")
    np.testing.assert_allclose(np.stack([out[n] for n in SCULPT]), expect, atol=1e-9)
    x = np.stack([rough[n] for n in SCULPT])
    np.testing.assert_allclose(expect, np.asarray(model.amplify(x)), atol=1e-8)  # no mapping: the amplified input
    meta = json.loads((d / "amp.npz.ctjax.json").read_text())
    assert meta["gain"]["mode"] == "given" and meta["gain"]["shrink"] == 0.5 and meta["coefficients_mode"] == "none"
    assert all(np.max(np.abs(c)) == 0.0 for c in meta["coefficients"].values()) and meta["estimator"] is None
    assert run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "amp2.npz", "--gain", "learned",
               "--method", "paper", "--coefficients", "none", "--regions", "single") == 0
    said = capsys.readouterr()
    assert "amplitude: gain" in said.out + said.err
    meta = json.loads((d / "amp2.npz.ctjax.json").read_text())
    from ctjax._research.shrink import learn_shrink

    k = learn_shrink(rough.rest, np.stack([rough[n] for n in TRAIN]), np.stack([fine[n] for n in TRAIN]))
    assert meta["gain"]["mode"] == "learned" and meta["gain"]["shrink"] == pytest.approx(k, rel=1e-9)
    for bad in ("-1", "zero", "nan"):
        assert run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "o.npz", "--gain", bad) == 2
        assert "--gain" in capsys.readouterr().err
    save_rig(fine.subset(TRAIN[:1]), d / "fine_one.npz")  # learning holds pairs out: one is not enough
    for opt in (["--gain", "learned"], ["--coefficients", "learned"]):
        code = run("transfer", d / "rough.npz", "--fine", d / "fine_one.npz", "-o", d / "o.npz", *opt)
        assert_one_line_error(capsys, code, d / "fine_one.npz", "at least 2")
    assert not (d / "o.npz").exists()


def test_eval_matches_library_rmse(flow, capsys):
    d = flow.dir
    rough, fine = load_rig(d / "rough.npz"), load_rig(d / "fine.npz")
    model = ctjax.CharacterTransfer.fit(rough.rest, rough.triangles, np.stack([rough[n] for n in TRAIN]),
                                        np.stack([fine[n] for n in TRAIN]), levels=4, method="paper")
    made = model.transfer(np.stack([rough[n] for n in SCULPT]))
    expect = {n: float(np.sqrt(np.mean(np.sum((made[i] - flow.truth[n]) ** 2, -1)))) for i, n in enumerate(SCULPT)}

    capsys.readouterr()
    assert run("eval", d / "out.npz", d / "truth.npz", "--json", "--baseline", d / "rough.npz") == 0
    got = json.loads(capsys.readouterr().out)
    for n in SCULPT:
        assert abs(got["shapes"][n]["rmse"] - expect[n]) < 1e-9
        assert not got["shapes"][n]["training"]
    for n in TRAIN:
        assert got["shapes"][n]["rmse"] == 0.0 and got["shapes"][n]["training"]
    assert got["training_names"] == TRAIN and got["n_held_out"] == len(SCULPT) and got["n_shapes"] == len(NAMES)
    assert abs(got["mean_rmse_held_out"] - np.mean(list(expect.values()))) < 1e-9
    assert abs(got["mean_rmse"] - np.mean(list(expect.values())) / 2) < 1e-9
    base = [np.sqrt(np.mean(np.sum((rough[n] - flow.truth[n]) ** 2, -1))) for n in NAMES]
    assert abs(got["mean_baseline_rmse"] - np.mean(base)) < 1e-12
    for n, e in zip(NAMES, base):
        assert abs(got["shapes"][n]["baseline_rmse"] - e) < 1e-12

    assert run("eval", d / "out.npz", d / "truth.npz", "--names", "jawLeft,browDown_L") == 0
    table = capsys.readouterr().out
    assert "jawLeft" in table and "browDown_L" in table and "mouthSmile_R" not in table
    assert "mean, all shapes (2)" in table
    assert f"{expect['jawLeft']:.6g}" in table


@pytest.mark.slow
def test_subprocess_end_to_end(flow):
    """``python -m ctjax``: exit codes and streams of a real process (eval, then a bad input)."""
    d = flow.dir
    cmd = [sys.executable, "-m", "ctjax"]
    res = subprocess.run(cmd + ["eval", "out.npz", "truth.npz", "--json"], cwd=d, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    via_process = json.loads(res.stdout)
    assert set(via_process["shapes"]) == set(NAMES)
    res = subprocess.run(cmd + ["dt", "source.npz", "missing.obj", "-o", "x.npz"], cwd=d, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ["ctjax: error: missing.obj: no such file or folder"]
    assert res.stdout == "" and not (d / "x.npz").exists()


def test_segment_png_and_regions_match_transfer(flow, capsys):
    d = flow.dir
    assert run("segment", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "regions.png",
               "--save", d / "regions.npy", "-q") == 0
    assert (d / "regions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    regions = np.load(d / "regions.npy")
    meta = json.loads((d / "out.npz.ctjax.json").read_text())
    np.testing.assert_array_equal(regions, meta["regions"])  # the same fit as transfer's
    code = run("segment", d / "rough.npz", "--fine", d / "fine.npz", "--out", d / "regions.png")
    assert_one_line_error(capsys, code, d / "regions.png", "--force")


def test_progress_bar_unless_quiet(flow, capsys):
    d = flow.dir
    assert run("dt", d / "source.npz", d / "neutral.obj", "-o", d / "rough2.npz") == 0
    err = capsys.readouterr().err
    assert "8/8" in err and "shape" in err and "rough2.npz" in err
    np.testing.assert_array_equal(load_rig(d / "rough2.npz").shapes, load_rig(d / "rough.npz").shapes)
    assert run("dt", d / "source.npz", d / "neutral.obj", "-o", d / "rough2.npz", "--force", "--quiet") == 0
    assert capsys.readouterr().err == ""


def test_transfer_with_regions_file_and_folder_output(flow, capsys):
    """--regions FILE.npy (the automatic partition, relabelled: the same output), an OBJ-folder output
    with its sidecar inside, and a regions file of the wrong length."""
    d = flow.dir
    auto = np.asarray(json.loads((d / "out.npz.ctjax.json").read_text())["regions"])
    np.save(d / "relabelled.npy", (auto + 5) % 16)
    assert run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "folder_out", "--regions",
               d / "relabelled.npy", "-q", "--method", "paper") == 0
    out = load_rig(d / "folder_out")
    meta = json.loads((d / "folder_out" / "ctjax.json").read_text())
    assert meta["regions_mode"] == "file" and meta["regions"] == str((d / "relabelled.npy").resolve())
    np.testing.assert_allclose(out.shapes, load_rig(d / "out.npz").shapes, rtol=0, atol=1e-9)
    np.testing.assert_allclose(meta["coefficients"]["jawLeft"][5],
                               json.loads((d / "out.npz.ctjax.json").read_text())["coefficients"]["jawLeft"][0],
                               rtol=0, atol=1e-9)
    np.save(d / "bad.npy", auto[:-1])
    code = run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "bad_out.npz", "--regions",
               d / "bad.npy")
    assert_one_line_error(capsys, code, "bad.npy", "regions", "2964 triangles")
    assert not (d / "bad_out.npz").exists()


# ------------------------------------------------------------------------------------------ error paths


@pytest.fixture(scope="module")
def bad(flow):
    """Bad inputs beside the good ones."""
    d = flow.dir
    (d / "rig.xyz").write_text("not a rig")
    other = ctjax.make_source_rig(resolution=0.6)  # another grid: another vertex count
    save_rig(Rig(other.rest, other.triangles), d / "other.obj")
    fine = load_rig(d / "fine.npz")
    save_rig(fine.with_shapes(TRAIN + ["notAShape"], np.concatenate([fine.shapes, fine.shapes[:1]])),
             d / "fine_unknown.npz")
    save_rig(Rig(fine.rest + 1e-3, fine.polygons, fine.names, fine.shapes), d / "fine_moved.npz")
    return d


@pytest.mark.parametrize("case", ["extension", "out_extension", "missing", "topology", "unknown_names",
                                  "exists", "rest", "same_as_input"])
def test_bad_input_exits_2_with_one_line(flow, bad, capsys, case):
    d = bad
    before = (d / "rough.npz").read_bytes()
    argv, needles = {
        "extension": (["eval", d / "rig.xyz", d / "truth.npz"], [d / "rig.xyz", "extension"]),
        "out_extension": (["dt", d / "source.npz", d / "neutral.obj", "-o", d / "r.xyz"], [d / "r.xyz", "extension"]),
        "missing": (["transfer", d / "nope.glb", "--fine", d / "fine.npz", "-o", d / "o.npz"], [d / "nope.glb"]),
        "topology": (["dt", d / "source.npz", d / "other.obj", "-o", d / "o.npz"],
                     [d / "other.obj", d / "source.npz", "1,581 vertices",
                      f"{len(load_rig(d / 'other.obj').rest):,} "]),
        "unknown_names": (["transfer", d / "rough.npz", "--fine", d / "fine_unknown.npz", "-o", d / "o.npz"],
                          [d / "fine_unknown.npz", "notAShape"]),
        "exists": (["dt", d / "source.npz", d / "neutral.obj", "-o", d / "rough.npz"], [d / "rough.npz", "--force"]),
        "rest": (["segment", d / "rough.npz", "--fine", d / "fine_moved.npz", "-o", d / "p.png"],
                 [d / "fine_moved.npz", "rest"]),
        "same_as_input": (["transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "rough.npz", "--force"],
                          [d / "rough.npz", "input"]),
    }[case]
    capsys.readouterr()
    assert_one_line_error(capsys, run(*argv), *needles)
    assert (d / "rough.npz").read_bytes() == before  # inputs (and existing outputs) untouched
    assert not (d / "o.npz").exists() and not (d / "p.png").exists() and not list(d.glob(".*.tmp"))


def test_debug_shows_traceback(flow, capsys):
    d = flow.dir
    assert run("--debug", "eval", d / "missing.npz", d / "truth.npz") == 2
    err = capsys.readouterr().err
    assert "Traceback" in err
    assert err.strip().splitlines()[-1] == f"ctjax: error: {d / 'missing.npz'}: no such file or folder"
    assert run("eval", d / "missing.npz", d / "truth.npz", "--debug") == 2  # after the sub-command too
    assert "Traceback" in capsys.readouterr().err


def test_internal_error_exits_1_with_hint(monkeypatch, capsys):
    def boom(args):
        raise RuntimeError("something broke")

    monkeypatch.setattr(_eval_command, "run", boom)
    line = assert_one_line_error(capsys, run("eval", "a.npz", "b.npz"), "internal error", "something broke",
                                 "--debug", rc=1)
    assert "RuntimeError" in line


def test_usage_errors_exit_2(capsys):
    assert run() == 2
    assert "a command is required" in capsys.readouterr().err
    assert run("transfer", "rough.npz", "-o", "x.npz") == 2  # --fine missing
    assert "--fine" in capsys.readouterr().err
    assert run("dt", "a", "b", "-o", "c", "--solver", "magic") == 2
    assert "magic" in capsys.readouterr().err
    for command in (("dt", "a", "b"), ("segment", "r.npz", "--fine", "f.npz")):  # -o/--out (or --output/--png)
        assert run(*command) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"ctjax {command[0]}: error: the following arguments are required: -o/--out"


@pytest.mark.parametrize("command", [None, "dt", "transfer", "segment", "eval", "demo"])
def test_help_has_an_example(command, capsys):
    assert run(*([command] if command else []), "--help") == 0
    out = capsys.readouterr().out
    assert "example" in out and f"ctjax {command or 'dt'} " in out


def test_version(capsys):
    assert run("--version") == 0
    assert capsys.readouterr().out.strip() == f"ctjax {ctjax.__version__}"


def test_demo_dispatches_to_run_demo(monkeypatch, tmp_path):
    calls = []
    fake = types.ModuleType("ctjax._demo.demo")
    fake.run_demo = lambda **kw: calls.append(kw)
    monkeypatch.setitem(sys.modules, "ctjax._demo.demo", fake)
    assert run("demo", "--out", tmp_path / "demo", "--force", "--quiet") == 0
    assert calls == [{"out": tmp_path / "demo", "force": True, "quiet": True}]
    assert run("demo", "-o", tmp_path / "d2", "-q") == 0  # -o and --out: one option
    assert calls[-1] == {"out": tmp_path / "d2", "force": False, "quiet": True}


def test_demo_without_out_writes_a_fresh_folder(monkeypatch, tmp_path):
    """``ctjax demo`` twice in one folder: ctjax-demo, then ctjax-demo-2 (an empty folder is reused);
    with --force and no -o, ctjax-demo again (the demo's own files replaced)."""
    calls = []

    def fake_demo(out, force, quiet):
        calls.append((out, force))
        out.mkdir(exist_ok=True)
        (out / "report.md").write_text("x")

    monkeypatch.setitem(sys.modules, "ctjax._demo.demo", types.SimpleNamespace(run_demo=fake_demo))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ctjax-demo-3").mkdir()  # empty: free
    for _ in range(3):
        assert run("-q", "demo") == 0
    assert calls == [(Path("ctjax-demo"), False), (Path("ctjax-demo-2"), False), (Path("ctjax-demo-3"), False)]
    assert run("-q", "demo", "--force") == 0
    assert calls[-1] == (Path("ctjax-demo"), True)


def test_demo_refusal_is_one_line(monkeypatch, capsys):
    def refuse(out, force, quiet):
        raise FileExistsError(f"{out}: folder exists and is not empty; use --force")

    monkeypatch.setitem(sys.modules, "ctjax._demo.demo", types.SimpleNamespace(run_demo=refuse))
    assert_one_line_error(capsys, run("demo", "--out", "somewhere"), "somewhere: folder exists")


def test_os_error_names_the_file(monkeypatch, capsys):
    def missing(args):
        raise FileNotFoundError(2, "No such file or directory", "sculpts/jawOpen.obj")

    monkeypatch.setattr(_eval_command, "run", missing)
    line = assert_one_line_error(capsys, run("eval", "a.npz", "b.npz"))
    assert line == "ctjax: error: sculpts/jawOpen.obj: No such file or directory"


def test_eval_held_out_mean_and_train_option(flow, capsys):
    """Without a sidecar the held-out mean needs --train; with it, the training shapes are marked and
    left out of the held-out mean (here the rough rig: DT, not exact on its training shapes)."""
    d = flow.dir
    assert run("eval", d / "rough.npz", d / "truth.npz", "--json") == 0
    out = capsys.readouterr()
    got = json.loads(out.out)
    assert got["mean_rmse_held_out"] is None and got["n_held_out"] is None and "--train" in out.err
    rmse = {n: r["rmse"] for n, r in got["shapes"].items()}
    assert run("eval", d / "rough.npz", d / "truth.npz", "--json", "--train", "jawOpen,mouthSmile_L",
               "eyeBlink_L") == 0
    got = json.loads(capsys.readouterr().out)
    held = [n for n in NAMES if n not in ("jawOpen", "mouthSmile_L", "eyeBlink_L")]
    assert got["n_held_out"] == len(held) and got["shapes"]["jawOpen"]["training"]
    assert got["mean_rmse_held_out"] == pytest.approx(np.mean([rmse[n] for n in held]), rel=1e-12)
    assert got["mean_rmse"] == pytest.approx(np.mean(list(rmse.values())), rel=1e-12)
    assert run("eval", d / "out.npz", d / "truth.npz") == 0  # the table: both means, training rows marked
    table = capsys.readouterr().out
    assert f"mean, held-out ({len(SCULPT)})" in table and f"mean, all shapes ({len(NAMES)})" in table
    assert sum("(training)" in line for line in table.splitlines()) == len(TRAIN) + 1  # + the legend
    assert_one_line_error(capsys, run("eval", d / "out.npz", d / "truth.npz", "--train", "nose"), "--train", "nose")


def test_eval_refuses_rigs_whose_rests_differ(flow, capsys):
    d = flow.dir
    truth = flow.truth
    size = np.linalg.norm(np.ptp(truth.rest, axis=0))
    moved = truth.rest.copy()
    moved[7] += [0.0, 0.0, 1e-3 * size]  # 10x the default tolerance (1e-4 of the size)
    save_rig(Rig(moved, truth.triangles, truth.names, truth.shapes - truth.rest + moved), d / "truth_moved.npz")
    line = assert_one_line_error(capsys, run("eval", d / "out.npz", d / "truth_moved.npz"),
                                 d / "truth_moved.npz", "rest differs", "vertex 7", "--any-rest")
    assert "tolerance 0.0001" in line
    assert run("eval", d / "out.npz", d / "truth_moved.npz", "--any-rest", "-q") == 0
    capsys.readouterr()
    assert run("eval", d / "out.npz", d / "truth_moved.npz", "--rest-tolerance", "1e-2", "-q") == 0
    capsys.readouterr()
    assert_one_line_error(capsys, run("eval", d / "out.npz", d / "truth.npz", "--baseline", d / "truth_moved.npz"),
                          d / "truth_moved.npz", "rest differs")


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_output_files_follow_the_umask(flow, tmp_path, umask):
    """The picture, the regions, the rig and its sidecar all get ``0666 & ~umask`` (mkstemp's 0600 replaced)."""
    d = flow.dir
    old = os.umask(umask)
    try:
        assert run("-q", "segment", d / "rough.npz", "--fine", d / "fine.npz", "-o", tmp_path / "r.png",
                   "--save", tmp_path / "r.npy", "--levels", "1") == 0
        assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", tmp_path / "o.npz",
                   "--regions", tmp_path / "r.npy", "--method", "paper") == 0  # paper: no map to learn
    finally:
        os.umask(old)
    for name in ("r.png", "r.npy", "o.npz", "o.npz.ctjax.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name


def test_every_command_spells_its_output_o_out(capsys):
    for command in ("dt", "transfer", "segment", "demo"):
        assert run(command, "--help") == 0
        assert "-o FILE" in capsys.readouterr().out.replace("-o ROUGH_RIG", "-o FILE").replace(
            "-o OUT_RIG", "-o FILE").replace("-o FILE.png", "-o FILE").replace("-o DIR", "-o FILE"), command


@pytest.mark.parametrize("package_init", [True, False], ids=["as installed", "cli alone"])
def test_help_and_usage_errors_import_neither_numpy_nor_jax(package_init):
    """``--help`` and usage errors import no NumPy or JAX: through ``ctjax/__init__.py`` (lazy), and
    with it skipped (the command line's own imports)."""
    pkg = Path(ctjax.__file__).parent
    stub = (f"import types; pkg = types.ModuleType('ctjax'); pkg.__path__ = [{str(pkg)!r}]; "
            "sys.modules['ctjax'] = pkg\n")
    script = ("import sys\n" + ("" if package_init else stub)
              + "from ctjax._cli.main import main\n"
              "argvs = (['--help'], ['eval', '--help'], ['dt', 'a', 'b'], ['transfer', '--chunk', 'x'])\n"
              "codes = [main(a) for a in argvs]\n"
              "print(codes, 'jax' in sys.modules, 'numpy' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "PYTHONPATH": str(pkg.parent)})
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[0, 0, 2, 2] False False"


# ------------------------------------------------------------------------------------------ the ICT face


@pytest.mark.slow
@pytest.mark.skipif(not ICT_NARROW.exists(), reason=f"ICT data not found at {ICT_NARROW}")
def test_ict_face_quads_glb_and_obj_folders(tmp_path):
    """Real topology (6.7K vertices, quads): dt onto another ICT identity (.obj neutral -> .glb), a fine
    OBJ folder, transfer into an OBJ folder, eval; polygons stay quads, training shapes are kept."""
    names = ["jawOpen", "eyeBlink_L", "mouthSmile_L"]
    ict = load_rig(ICT_NARROW)
    save_rig(ict.subset(names), tmp_path / "ict.npz")
    with np.load(ICT_NARROW) as raw:
        ident = raw["identity_deltas"][:3].astype(np.float64)
    save_rig(Rig(ict.rest + 2.0 * ident[0] - 1.5 * ident[1] + ident[2], ict.polygons), tmp_path / "char.obj")
    assert run("-q", "dt", tmp_path / "ict.npz", tmp_path / "char.obj", "-o", tmp_path / "rough.glb") == 0
    rough = load_rig(tmp_path / "rough.glb")
    assert rough.names == tuple(names) and rough.polygons.shape == (6560, 4)
    train = names[:2]
    fine = rough.with_shapes(train, np.stack([rough.rest + 1.3 * (rough[n] - rough.rest) for n in train]))
    save_rig(fine, tmp_path / "fine")
    assert run("-q", "transfer", tmp_path / "rough.glb", "--fine", tmp_path / "fine", "-o", tmp_path / "out",
               "--levels", "2", "--method", "paper") == 0
    out = load_rig(tmp_path / "out")
    np.testing.assert_array_equal(out.polygons, ict.polygons)
    for n in train:
        np.testing.assert_array_equal(out[n], load_rig(tmp_path / "fine")[n])
    model = ctjax.CharacterTransfer.fit(rough.rest, rough.triangles, np.stack([rough[n] for n in train]),
                                        np.stack([fine[n] for n in train]), levels=2, method="paper")
    # the library's transfer of the same arrays (measured: identical)
    np.testing.assert_allclose(out["mouthSmile_L"], model.transfer(rough["mouthSmile_L"]), rtol=0, atol=1e-12)
    meta = json.loads((tmp_path / "out" / "ctjax.json").read_text())
    assert meta["n_regions"] == 4 and meta["sculpted_names"] == ["mouthSmile_L"]
    assert run("-q", "eval", tmp_path / "out", tmp_path / "rough.glb") == 0


# ---------------------------------------------------------------- dt --markers (different topology)


@pytest.fixture(scope="module")
def permuted(flow):
    """The source's own rest with its vertices and triangles shuffled: another topology (index-wise),
    so DT through the marker correspondence must give back the source shapes, shuffled."""
    d, src = flow.dir, flow.src
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(src.rest))  # new vertex i is old vertex perm[i]
    inv = np.argsort(perm)
    tris = inv[src.triangles][rng.permutation(len(src.triangles))]
    marks = {str(k): int(v) for k, v in enumerate(np.linspace(0, len(src.rest) - 1, 12).astype(int))}
    idx = [src.names.index(n) for n in NAMES]
    save_rig(Rig(src.rest, src.triangles, NAMES, src.shapes[idx], landmarks=marks), d / "source_marked.npz")
    save_rig(Rig(src.rest[perm], tris, landmarks={k: int(inv[v]) for k, v in marks.items()}), d / "shuffled.npz")
    (d / "markers.json").write_text(json.dumps([[v, int(inv[v])] for v in marks.values()]))
    return types.SimpleNamespace(perm=perm, want=src.shapes[idx][:, perm])


@pytest.mark.parametrize("markers", ["file", "landmarks"])
def test_dt_markers_across_topologies(flow, permuted, markers):
    d = flow.dir
    out = d / f"rough_{markers}.npz"
    arg = d / "markers.json" if markers == "file" else "landmarks"
    assert run("-q", "dt", d / "source_marked.npz", d / "shuffled.npz", "-o", out, "--markers", arg) == 0
    rough = load_rig(out)
    assert rough.names == tuple(NAMES)
    assert np.abs(rough.shapes - permuted.want).max() < 1e-4


def test_dt_markers_errors(flow, permuted, capsys):
    d = flow.dir
    shuffled = load_rig(d / "shuffled.npz")  # one triangle less: another mesh, not a renumbering
    save_rig(Rig(shuffled.rest, shuffled.triangles[1:], landmarks=shuffled.landmarks), d / "other.npz", force=True)
    line = assert_one_line_error(capsys, run("dt", d / "source_marked.npz", d / "other.npz", "-o", d / "x.npz"),
                                 d / "other.npz", "--markers")
    n, t = len(shuffled.rest), len(shuffled.triangles)
    assert f"is not the same mesh as {d / 'other.npz'}" in line and f"object 'mesh' has {n:,} vertices and {t:,} " \
        f"triangles in {d / 'source_marked.npz'}, {n:,} and {t - 1:,} in {d / 'other.npz'}" in line
    assert "12 named landmarks in common: pass --markers landmarks" in line  # both carry the same names
    line = assert_one_line_error(capsys, run("dt", d / "source.npz", d / "other.npz", "-o", d / "x.npz"),
                                 d / "other.npz", "or pass --markers")
    assert "landmarks in common" not in line  # source.npz has none
    (d / "bad_markers.json").write_text(json.dumps([[0, 1], [2]]))
    assert_one_line_error(capsys, run("dt", d / "source_marked.npz", d / "shuffled.npz", "-o", d / "x.npz",
                                      "--markers", d / "bad_markers.json"), d / "bad_markers.json", "pairs")
    (d / "far_markers.json").write_text(json.dumps([[0, 1], [2, 3], [4, 10 ** 6]]))
    assert_one_line_error(capsys, run("dt", d / "source_marked.npz", d / "shuffled.npz", "-o", d / "x.npz",
                                      "--markers", d / "far_markers.json"), d / "far_markers.json", "marker 2",
                          "outside")
    assert_one_line_error(capsys, run("dt", d / "source.npz", d / "shuffled.npz", "-o", d / "x.npz",
                                      "--markers", "landmarks"), "no landmark names shared")


def test_dt_saves_and_reuses_the_correspondence(flow, permuted, capsys):
    """--save-correspondence writes a loadable correspondence; --correspondence reuses it and gives the
    same rough shapes without markers; it is refused for other meshes, and never overwrites an input."""
    from ctjax import Correspondence

    d = flow.dir
    src, shuffled, corr = d / "source_marked.npz", d / "shuffled.npz", d / "corr.npz"
    assert run("-q", "dt", src, shuffled, "-o", d / "rough_a.npz", "--markers", d / "markers.json",
               "--save-correspondence", corr) == 0
    c = Correspondence.load(corr)
    assert c.coverage().fraction > 0.99 and len(c.target_triangles) == len(load_rig(shuffled).triangles)
    assert run("-q", "dt", src, shuffled, "-o", d / "rough_b.npz", "--correspondence", corr) == 0
    a, b = load_rig(d / "rough_a.npz"), load_rig(d / "rough_b.npz")
    assert np.array_equal(a.shapes, b.shapes) and np.abs(b.shapes - permuted.want).max() < 1e-4
    # the saved correspondence belongs to (source, shuffled): not to (source, source)
    assert_one_line_error(capsys, run("dt", src, d / "source.npz", "-o", d / "x.npz", "--correspondence", corr),
                          corr, "another target mesh")
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--correspondence", d / "nope.npz"),
                          d / "nope.npz", "no such file")
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--correspondence", src),
                          src, "not a ctjax correspondence")
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--save-correspondence", d / "c2.npz"),
                          d / "c2.npz", "needs --markers")
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--markers", d / "markers.json",
                                      "--correspondence", corr), corr, "not both")
    before = corr.read_bytes()
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--markers", d / "markers.json",
                                      "--save-correspondence", corr), corr, "already exists")
    assert_one_line_error(capsys, run("dt", src, shuffled, "-o", d / "x.npz", "--markers", d / "markers.json",
                                      "--save-correspondence", src, "--force"), src, "is also an input")
    assert corr.read_bytes() == before and not (d / "x.npz").exists()


def test_transfer_with_a_sculpt_for_every_shape_says_nothing_is_left_to_sculpt(flow, capsys):
    """``--fine`` covering every shape of ROUGH_RIG: one clear error at once (no fit), nothing written."""
    d = flow.dir
    rough = ctjax.load_rig(d / "rough.npz")
    all_sculpted = Rig(rough.rest, rough.triangles, rough.names, flow.truth.shapes)
    save_rig(all_sculpted, d / "fine_all.npz")
    t = time.perf_counter()
    code = run("transfer", d / "rough.npz", "--fine", d / "fine_all.npz", "-o", d / "out_all.npz")
    assert time.perf_counter() - t < 5.0  # loads two coarse rigs; a fit of the default takes far longer
    assert_one_line_error(capsys, code, "fine_all.npz", "nothing is left to sculpt", f"{len(rough.names)} shape(s)")
    assert not (d / "out_all.npz").exists() and not (d / "out_all.npz.ctjax.json").exists()


def test_transfer_shows_progress_of_its_long_steps(flow, capsys, monkeypatch):
    """Without ``--quiet``, the load, the fit and the write each show a line with the time they took
    once they run longer than ``PROGRESS_DELAY`` (0 here; and the transfer its bar); with ``--quiet``,
    nothing."""
    from ctjax._cli import common

    monkeypatch.setattr(common, "PROGRESS_DELAY", 0.0)
    d = flow.dir
    assert run("transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "out_progress.npz",
               "--method", "paper", "--regions", "single") == 0
    err = capsys.readouterr().err
    for line in ("loading the rigs: 00:", "fitting the paper's method: 00:", "writing ", "transfer: 100%"):
        assert line in err, (line, err)
    assert run("-q", "transfer", d / "rough.npz", "--fine", d / "fine.npz", "-o", d / "out_quiet.npz",
               "--method", "paper", "--regions", "single") == 0
    assert capsys.readouterr().err == ""
