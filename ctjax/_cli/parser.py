"""The ``ctjax`` argument parser: one short function per sub-command (no NumPy, no JAX here).

Each sub-command sets ``command_module``: the module of :mod:`ctjax._cli` whose ``run(args)``
:func:`ctjax._cli.main.main` imports and calls once the arguments are parsed.
"""

from __future__ import annotations

import argparse
import math
import textwrap
import types

from .errors import PROG

FMT = argparse.RawDescriptionHelpFormatter

_MAIN_EPILOG = """\
workflow (worked example):
  # 1. Deformation Transfer of a human rig onto the character's neutral: the rough rig
  ctjax dt human.glb character_neutral.obj -o rough.glb
  # 2. sculpt three or four shapes of rough.glb by hand; export just those (same names) as fine.glb
  # 3. check the regions, then sculpt all the other shapes in the character's style
  ctjax segment rough.glb --fine fine.glb -o regions.png
  ctjax transfer rough.glb --fine fine.glb -o character.glb
  # 4. open character.glb in your DCC or a browser; score it where you have shapes made by hand
  ctjax eval character.glb truth.glb

  ctjax demo          # the whole workflow on generated faces, no data needed

rigs: .glb/.gltf, .npz, OBJ folders (neutral.obj + <name>.obj), a single .obj (a neutral),
ICT FaceXModel folders; outputs (-o/--out on every command): .glb, .npz or a folder (a path
without extension).
inputs from others: files an input names outside its folder are refused unless
--allow-external-files; an input declaring more than --max-file-bytes (default 4G) is refused.
exit codes: 0 success, 2 bad usage or input, 1 other errors (--debug shows the traceback)."""


def example(text: str) -> str:
    return "example:\n" + textwrap.indent(textwrap.dedent(text).strip("\n"), "  ")


def positive_int(text: str) -> int:
    value = non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def size_option(text: str) -> int:
    """``--max-file-bytes``: bytes, or a size such as ``4G`` or ``512M`` (powers of 1024)."""
    from .._base.files import parse_size  # no NumPy there

    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_reading(p: argparse.ArgumentParser, default: object) -> None:
    """``--allow-external-files`` and ``--max-file-bytes``: what an input file may make ctjax read
    (``docs/files-from-others.md``); ``default`` is ``argparse.SUPPRESS`` on the sub-commands, so
    that the options work before or after the sub-command."""
    p.add_argument("--allow-external-files", action="store_true", default=default if default is argparse.SUPPRESS
                   else False, help="also read files an input names outside its own folder (absolute paths, '..', "
                                    "symlinks leaving it: glTF buffers and images, USD layers); refused by default")
    p.add_argument("--max-file-bytes", type=size_option, default=default if default is argparse.SUPPRESS else None,
                   metavar="SIZE", help="refuse an input that declares more than SIZE bytes (its size, the files it "
                                        "names, the arrays it declares), e.g. 8G (default: $CTJAX_MAX_FILE_BYTES, "
                                        "else 4G)")


def gain_option(text: str):
    """``--gain``: ``none``, ``learned`` or a positive number."""
    if text in ("none", "learned"):
        return None if text == "none" else text
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected none, learned or a positive number, got {text!r}") from None
    if not math.isfinite(k) or k <= 0:
        raise argparse.ArgumentTypeError(f"the shrink must be a positive number, got {text!r}")
    return k


def add_out(p: argparse.ArgumentParser, metavar: str, help: str, *, old: str | None = "--output",
            required: bool = False) -> None:
    """``-o/--out``, the one spelling of every command's output; ``old`` is still accepted, unlisted.

    A required output is checked after parsing (:func:`missing_out`): argparse would not count the
    unlisted spelling as giving it."""
    p.add_argument("-o", "--out", metavar=metavar, help=help + (" (required)" if required else ""))
    if old is not None:
        p.add_argument(old, dest="out", help=argparse.SUPPRESS)
    p.set_defaults(out_required=required)


def missing_out(args: argparse.Namespace) -> str | None:
    """The usage error of a command whose required ``-o/--out`` was not given, else None."""
    if getattr(args, "out_required", False) and args.out is None:
        return f"{PROG} {args.command}: error: the following arguments are required: -o/--out"
    return None


def _parents() -> types.SimpleNamespace:
    """Option groups shared by several sub-commands (``add_help=False`` parents)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress bars or messages (errors are still shown)")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback of an error")
    add_reading(common, argparse.SUPPRESS)
    solver = argparse.ArgumentParser(add_help=False)
    solver.add_argument("--solver", choices=("auto", "cg", "direct"), default="auto",
                        help="vertex solve: auto (direct on CPU, CG on accelerators), cg or direct (default: auto)")
    solver.add_argument("--chunk", type=positive_int, default=16, metavar="N",
                        help="shapes per solve; larger is faster on accelerators and uses more memory (default: 16)")
    force = argparse.ArgumentParser(add_help=False)
    force.add_argument("-f", "--force", action="store_true", help="overwrite existing outputs")
    return types.SimpleNamespace(common=common, solver=solver, force=force)


def _add_pair(p: argparse.ArgumentParser, *, required: bool) -> None:
    """ROUGH_RIG, --fine FINE_RIG and --levels (optional with transfer's --manifest)."""
    p.add_argument("rough", metavar="ROUGH_RIG", nargs=None if required else "?",
                   help="the rough rig (e.g. the output of ctjax dt)")
    p.add_argument("--fine", required=required, metavar="FINE_RIG",
                   help="the artist's sculpts of some shapes of ROUGH_RIG (same names, same rest)")
    p.add_argument("--levels", type=non_negative_int, default=4,
                   help="levels of the automatic segmentation: up to 2^levels regions (default: 4)")


def _part_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected part names separated by commas, got {text!r}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a part is named twice in {text!r}")
    return names


def _add_parts(p: argparse.ArgumentParser) -> None:
    """``--parts NAME,NAME``: restrict a command to some parts (objects) of its rigs."""
    p.add_argument("--parts", type=_part_list, metavar="NAME,NAME",
                   help="work on these parts (objects) only; the other parts of the output keep their input "
                        "(zero offsets for dt). Without it, two rigs whose parts differ but share names are "
                        "matched on the shared parts (ctjax info FILE lists a file's parts)")


def _add_dt(sub, shared) -> None:
    p = sub.add_parser("dt", parents=[shared.common, shared.solver, shared.force], formatter_class=FMT,
                       help="Deformation Transfer of a source rig's shapes onto a target neutral",
                       description="Deformation Transfer (Sumner & Popovic 2004) of every shape of SOURCE_RIG onto "
                                   "TARGET_NEUTRAL. The output holds the target's rest and polygons and one "
                                   "transferred shape per source shape, with the source's names. Source and target "
                                   "must share the mesh topology (vertex order and faces), unless --markers pairs "
                                   "source and target vertices: then a triangle correspondence is built first "
                                   "(Sumner & Popovic 2004, section 5).",
                       epilog=example("""
                           ctjax dt human.glb character_neutral.obj -o rough.glb
                           ctjax dt ict_narrow_face.npz character/ -o rough.npz --solver direct
                           ctjax dt human.glb creature_neutral.obj -o rough.glb --markers markers.json
                           ctjax dt human.npz creature/ -o rough.npz --markers landmarks --save-correspondence c.npz
                           ctjax dt human_v2.npz creature/ -o rough_v2.npz --correspondence c.npz"""))
    p.add_argument("source", metavar="SOURCE_RIG", help="the rig whose shapes are transferred")
    p.add_argument("target", metavar="TARGET_NEUTRAL",
                   help="the target's neutral: a mesh file, or a rig (its rest is used)")
    add_out(p, "ROUGH_RIG", "the rig to write", required=True)
    p.add_argument("--markers", metavar="FILE.json|landmarks",
                   help="marker pairs for meshes of different topology: a JSON list of [source_vertex, "
                        "target_vertex] (or an object name -> pair), or 'landmarks' for the named landmarks both "
                        "rigs carry (at least 3)")
    p.add_argument("--save-correspondence", metavar="FILE.npz",
                   help="with --markers: also write the triangle correspondence, to inspect it "
                        "(ctjax.Correspondence.load(...).coverage() / .render(...)) or to reuse it")
    p.add_argument("--correspondence", metavar="FILE.npz",
                   help="use a correspondence saved by --save-correspondence instead of building one from markers "
                        "(it must have been built for these two meshes)")
    p.add_argument("--repair-flips", action="store_true",
                   help="repair the triangles the transfer turns over (normal > 90° from rest) where the source "
                        "does not turn its triangle over, by reweighted re-solves (ctjax._pipelines.flips)")
    _add_parts(p)
    p.set_defaults(command_module="dt")


def _add_transfer(sub, shared) -> None:
    p = sub.add_parser("transfer", parents=[shared.common, shared.solver, shared.force], formatter_class=FMT,
                       help="sculpt every shape not sculpted by hand, in the character's style",
                       description="Character Transfer: the shapes of FINE_RIG (the artist's sculpts of some shapes "
                                   "of ROUGH_RIG) are the training pairs and are kept as they are; every other shape "
                                   "of ROUGH_RIG is sculpted in their style. Also writes a JSON sidecar, "
                                   "<OUT>.ctjax.json (ctjax.json inside a folder output): training names, regions, "
                                   "levels, bounds, the gain and estimator used, per-shape coefficients (regions x "
                                   "training shapes), solver, timings and the ctjax version.",
                       epilog=example("""
                           ctjax transfer rough.glb --fine fine.glb -o character.glb
                           ctjax transfer rough.npz --fine sculpts/ -o character/ --regions regions.npy --force
                           ctjax transfer rough.glb --fine fine.glb -o paper.glb --method paper
                           ctjax transfer rough.glb --fine fine.glb -o styled.glb --method paper --gain learned \\
                               --coefficients learned
                           ctjax transfer --manifest characters.json  # [{"rough": ..., "fine": ..., "out": ...}, ...]
                           ctjax transfer --manifest characters.json --process-index 1 --process-count 4"""))
    _add_pair(p, required=False)
    add_out(p, "OUT_RIG", "the rig to write (required without --manifest)")
    p.add_argument("--regions", default="auto", metavar="auto|single|FILE.npy",
                   help="automatic segmentation (default), one region, or one region id per triangle in a .npy "
                        "(e.g. from ctjax segment --save)")
    p.add_argument("--save-regions", metavar="FILE.npy", help="also write the regions used, as a .npy")
    p.add_argument("--method", choices=("ctjax", "paper"), default="ctjax",
                   help="ctjax (default, the library's fit default): a displacement map learned from held-out "
                        "training shapes; paper: the paper's method exactly (METHOD.md)")
    p.add_argument("--gain", type=gain_option, default=None, metavar="none|learned|K",
                   help="with --method paper: first estimate the character's amplitude, a per-vertex gain on the "
                        "rough motion fitted to "
                        "the training shapes (shrink K toward DT; 'learned': K from held-out training shapes), and "
                        "sculpt the amplified shapes (default: none, the paper's method)")
    p.add_argument("--coefficients", choices=("lsq", "learned", "none"), default=None,
                   help="the region coefficients (default: the method's, none for ctjax, lsq for paper): the paper's "
                        "least squares, an estimator learned on "
                        "held-out training shapes (slower: tens of seconds on a 6K-vertex face), or none (no "
                        "mapping: with --gain, the amplitude alone)")
    _add_manifest_options(p)
    _add_parts(p)
    p.set_defaults(command_module="transfer")


def _add_manifest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--manifest", metavar="FILE.json",
                   help="many rigs: a JSON list of {\"rough\", \"fine\", \"out\"} objects (optionally \"regions\"; "
                        "paths relative to the file), transferred one after another in this process, reusing compiled "
                        "code where shapes allow (same vertex count, training shapes and regions)")
    p.add_argument("--process-index", type=non_negative_int, metavar="I",
                   help="with --manifest: this process runs entries I, I+N, I+2N, ... (default: jax.process_index())")
    p.add_argument("--process-count", type=positive_int, metavar="N",
                   help="with --manifest: the number of processes sharing it (default: jax.process_count())")
    p.add_argument("--distributed", action="store_true",
                   help="with --manifest: call jax.distributed.initialize() first (cluster auto-detection: SLURM, "
                        "Open MPI, ...), so that the defaults of --process-index/--process-count come from it")


def _add_segment(sub, shared) -> None:
    p = sub.add_parser("segment", parents=[shared.common, shared.force], formatter_class=FMT,
                       help="picture the automatic regions before committing to them",
                       description="Fit the automatic hierarchical segmentation on the training pairs (as ctjax "
                                   "transfer would) and draw it, one panel per tree level.",
                       epilog=example("""
                           ctjax segment rough.glb --fine fine.glb -o regions.png --save regions.npy
                           ctjax transfer rough.glb --fine fine.glb -o character.glb --regions regions.npy"""))
    _add_pair(p, required=True)
    add_out(p, "FILE.png", "the picture to write", old="--png", required=True)
    p.add_argument("--save", metavar="FILE.npy", help="also write the final regions (one id per triangle)")
    _add_parts(p)
    p.set_defaults(command_module="segment")


def _add_eval(sub, shared) -> None:
    p = sub.add_parser("eval", parents=[shared.common], formatter_class=FMT,
                       help="per-shape RMSE of a rig against the truth; held-out and all-shapes means",
                       description="Per-shape RMSE (square root of the mean over vertices of the squared vertex "
                                   "distance, in the rigs' units) of OUT_RIG against TRUTH_RIG, for the shapes both "
                                   "have (matched by name), and their means: over the held-out shapes (not training "
                                   "shapes) and over all. Training shapes come from the transfer sidecar of OUT_RIG "
                                   "or from --train, and are marked. Rigs whose rests differ are refused.",
                       epilog=example("""
                           ctjax eval character.glb truth.glb
                           ctjax eval character.glb truth.glb --baseline rough.glb --json
                           ctjax eval character.glb truth.glb --names jawOpen,mouthSmile_L
                           ctjax eval rough.glb truth.glb --train jawOpen,mouthSmile_L"""))
    p.add_argument("out", metavar="OUT_RIG", help="the rig to score")
    p.add_argument("truth", metavar="TRUTH_RIG", help="the reference shapes")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--names", nargs="+", metavar="NAME", help="only these shapes (space or comma separated)")
    p.add_argument("--baseline", metavar="RIG", help="also score this rig (e.g. the rough rig) for comparison")
    p.add_argument("--train", nargs="+", metavar="NAME",
                   help="the training shapes (space or comma separated), left out of the held-out mean "
                        "(default: the training_names of OUT_RIG's transfer sidecar, where there is one)")
    p.add_argument("--rest-tolerance", type=positive_float, default=1e-4, metavar="TOL",
                   help="refuse rigs whose rests differ by more than TOL times the size (bounding-box diagonal) "
                        "of OUT_RIG's rest (default: 1e-4)")
    p.add_argument("--any-rest", action="store_true", help="compare the shapes even where the rests differ")
    p.set_defaults(command_module="evaluate")


def _add_demo(sub, shared) -> None:
    p = sub.add_parser("demo", parents=[shared.common], formatter_class=FMT,
                       help="run the whole workflow on generated faces",
                       description="Run dt, transfer and eval on procedurally generated faces (no data needed) "
                                   "and write the rigs, a report and pictures to a folder: without -o, a fresh "
                                   "one (ctjax-demo, or ctjax-demo-2, -3, ... where that exists).",
                       epilog=example("""
                           ctjax demo
                           ctjax demo -o my-demo
                           ctjax demo -o my-demo --force --quiet"""))
    add_out(p, "DIR", "the folder to write (default: a fresh ctjax-demo, ctjax-demo-2, ...)", old=None)
    p.add_argument("-f", "--force", action="store_true",
                   help="write into an existing folder (ctjax-demo without -o), replacing the demo's own files")
    p.set_defaults(command_module="demo")


def _add_info(sub, shared) -> None:
    p = sub.add_parser("info", parents=[shared.common], formatter_class=FMT,
                       help="a rig file's parts, shapes and vertex counts",
                       description="Read a rig (any format ctjax reads) and print its parts (objects), with their "
                                   "vertices (after welding the vertices an exporter split at seams and hard edges, "
                                   "and before: 'in file'), polygons and how many shapes move each; then the shape "
                                   "names. With a second rig: both, and whether the two hold one mesh as ctjax dt and "
                                   "ctjax transfer match them (the same triangles; welded jointly; objects in another "
                                   "order; vertices renumbered), or which objects differ.",
                       epilog=example("""
                           ctjax info head.glb
                           ctjax info head.glb character.glb
                           ctjax info character/ --json"""))
    p.add_argument("file", metavar="RIG", help="the rig file or folder")
    p.add_argument("other", metavar="OTHER", nargs="?", default=None,
                   help="a second rig: say whether it is the same mesh as RIG, and how they match")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(command_module="info")


#: the sub-command adders, in --help order; a new command adds one here.
COMMANDS = (_add_dt, _add_transfer, _add_segment, _add_eval, _add_info, _add_demo)


def build_parser() -> argparse.ArgumentParser:
    """The ``ctjax`` argument parser (``--quiet`` and ``--debug`` work before or after the sub-command)."""
    from .._base.version import __version__

    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=FMT, epilog=_MAIN_EPILOG,
        description="Character Transfer (Kato et al.): sculpt a character's blendshapes in its own style "
                    "from a few shapes sculpted by hand.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars or messages")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    add_reading(parser, None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    shared = _parents()
    for add in COMMANDS:
        add(sub, shared)
    return parser
