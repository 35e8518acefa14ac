"""The command line and a rig's parts: ``--parts``, matching two rigs by part, and ``ctjax info``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

__all__ = ["add_info_parser", "add_parts_option", "expand_dt", "expand_transfer", "info_table", "restrict_pair"]


def _part_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected part names separated by commas, got {text!r}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a part is named twice in {text!r}")
    return names


def add_parts_option(parser: argparse.ArgumentParser) -> None:
    """``--parts NAME,NAME``: restrict a command to some parts (objects) of its rigs."""
    parser.add_argument("--parts", type=_part_list, metavar="NAME,NAME",
                        help="work on these parts (objects) only; the other parts of the output keep their input "
                             "(zero offsets for dt). Without it, two rigs whose parts differ but share names are "
                             "matched on the shared parts (see ctjax info FILE for a file's parts)")


def restrict_pair(args: argparse.Namespace, a: Any, a_path: str, b: Any, b_path: str):
    """The two rigs restricted to the parts to work on, and which vertices of ``b`` they are.

    The parts: ``--parts``; else, when the rigs' parts differ but share names, the shared ones in
    ``a``'s order; else all (``index`` is then ``None``).

    Returns:
        ``(a', b', index)``: ``index`` ``(V',)`` ids of ``b'``'s vertices in ``b``, or ``None``.
    """
    names = getattr(args, "parts", None)
    if names is None:
        if a.parts == b.parts:
            return a, b, None
        names = [p for p in a.parts if p in b.parts]
        if not names:
            return a, b, None
    a_sub, _ = a.select_parts(names)  # an unknown part: a RigError naming the file and its parts
    b_sub, index = b.select_parts(names)
    if not args.quiet:
        print(f"ctjax: working on the parts {', '.join(names)} ({b_sub.n_vertices} of {b.n_vertices} vertices of "
              f"{b_path})", file=sys.stderr, flush=True)
    return a_sub, b_sub, index


def expand_dt(target: Any, index: np.ndarray | None, names: list[str], shapes: np.ndarray):
    """The output of dt on the whole target: the transferred shapes on ``index``, rest elsewhere."""
    if index is None:
        return target.with_shapes(names, shapes)
    return target.with_shapes_at(names, shapes, index)


def expand_transfer(rough: Any, fine: Any, index: np.ndarray | None, names: list[str], shapes: np.ndarray,
                    train: list[str]):
    """The output of transfer on the whole rough rig: the sculpted shapes on ``index``; elsewhere the
    rough shapes, or the fine ones for training shapes when the fine rig has the same parts."""
    if index is None:
        return rough.with_shapes(names, shapes)
    full = np.stack([rough[n] for n in names])
    full[:, index] = shapes
    if fine.parts == rough.parts and fine.n_vertices == rough.n_vertices:
        for i, n in enumerate(names):
            if n in train:
                full[i] = fine[n]
    return rough.with_shapes(names, full)


def info_table(rig: Any, path: str) -> dict[str, Any]:
    """What ``ctjax info`` prints: per part its vertices, file vertices (before welding), polygons
    and the shapes that move it; the shape names; the totals."""
    from .._rigs.io import file_vertex_counts

    counts = file_vertex_counts(rig)
    first = rig.vertex_part[rig.polygons[:, 0]]
    moving = rig.moving()
    parts = []
    for k, name in enumerate(rig.parts):
        parts.append({"part": name, "vertices": int((rig.vertex_part == k).sum()),
                      "file_vertices": None if counts is None else int(counts[k]),
                      "polygons": int((first == k).sum()), "shapes_moving": int(moving[:, k].sum())})
    return {"file": path, "vertices": rig.n_vertices,
            "file_vertices": None if counts is None else int(sum(counts)),
            "polygons": len(rig.polygons), "triangles": len(rig.triangles), "parts": parts,
            "shapes": list(rig.names), "landmarks": len(rig.landmarks)}


def _print_info(info: dict[str, Any]) -> None:
    welded = ""
    if info["file_vertices"] is not None and info["file_vertices"] != info["vertices"]:
        welded = f" ({info['file_vertices']} in the file, {info['file_vertices'] - info['vertices']} welded)"
    print(f"{info['file']}: {len(info['parts'])} part(s), {len(info['shapes'])} shape(s), {info['vertices']} "
          f"vertices{welded}, {info['polygons']} polygons ({info['triangles']} triangles), "
          f"{info['landmarks']} landmarks")
    width = max(len("part"), *(len(p["part"]) for p in info["parts"]))
    print(f"  {'part':<{width}}  {'vertices':>8}  {'in file':>8}  {'polygons':>8}  {'shapes moving it':>16}")
    for p in info["parts"]:
        in_file = "" if p["file_vertices"] is None else p["file_vertices"]
        print(f"  {p['part']:<{width}}  {p['vertices']:>8}  {in_file:>8}  {p['polygons']:>8}  {p['shapes_moving']:>16}")
    print(f"shapes: {', '.join(info['shapes']) if info['shapes'] else '(none)'}")


def _cmd_info(args: argparse.Namespace) -> int:
    from .._rigs.io import load_rig

    info = info_table(load_rig(args.file), args.file)
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        _print_info(info)
    return 0


def add_info_parser(sub: Any, common: argparse.ArgumentParser, fmt: type, example) -> None:
    """The ``ctjax info FILE`` sub-command."""
    p = sub.add_parser("info", parents=[common], formatter_class=fmt,
                       help="a rig file's parts, shapes and vertex counts",
                       description="Read a rig (any format ctjax reads) and print its parts (objects), with their "
                                   "vertices (after welding the vertices an exporter split at seams and hard edges, "
                                   "and before: 'in file'), polygons and how many shapes move each; then the shape "
                                   "names.",
                       epilog=example("""
                           ctjax info head.glb
                           ctjax info character/ --json"""))
    p.add_argument("file", metavar="RIG", help="the rig file or folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(handler=_cmd_info)
