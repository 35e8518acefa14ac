"""``ctjax info``: a rig file's parts (objects), shapes, and vertex counts before and after welding; with two
files, also whether they hold one mesh and how they were matched."""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["info_table", "run"]

USES_JAX = False  # reading and counting only: `ctjax info` starts without importing JAX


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


def match_table(first: Any, first_path: str, second: Any, second_path: str) -> dict[str, Any]:
    """Whether ``second`` is the same mesh as ``first`` (:func:`ctjax._rigs.match.match_rigs`: the same
    triangles, after a joint weld, objects reordered, quads split otherwise, or vertices renumbered),
    and how, as ``ctjax dt`` and ``ctjax transfer`` would match them; else why not, object by object."""
    from .._rigs.match import match_rigs, mismatch_message

    match = match_rigs(first, second)
    if match is None:
        return {"matches": False, "how": None, "vertices": None,
                "line": f"{second_path} {mismatch_message(first, first_path, second, second_path)}"}
    return {"matches": True, "how": match.how, "vertices": match.first.n_vertices,
            "welded": list(match.welded), "retriangulated": match.retriangulated,
            "renumbered": match.order is not None, "line": match.describe(first_path, second_path)}


def correspondence_parts(path: str) -> dict[str, Any] | None:
    """For a correspondence written by ``ctjax dt --save-correspondence`` (an ``.npz`` holding
    ``pairs`` and ``meta``): its meshes and which source part was matched to which target part;
    ``None`` for any other file."""
    from pathlib import Path

    p = Path(path)
    if p.suffix.lower() != ".npz" or not p.is_file():
        return None
    import io
    import zipfile

    from .._base.files import FileRuleError, max_file_bytes, read_regular

    try:  # the archive's member names only (bounded, regular file): the arrays are read by the loader
        with zipfile.ZipFile(io.BytesIO(read_regular(p, limit=max_file_bytes()))) as z:
            if not {"pairs.npy", "meta.npy", "markers.npy"} <= set(z.namelist()):
                return None
    except (FileRuleError, OSError, ValueError, zipfile.BadZipFile):
        return None
    from .._pipelines.correspond import Correspondence, parts_summary

    c = Correspondence.load(p)
    st = dict(c.stats)
    return {"file": path, "correspondence": True, "source_vertices": c.n_source_vertices,
            "target_vertices": len(c.target_rest), "pairs": len(c.pairs), "markers": len(c.markers),
            "parts": list(st.get("parts", [])), "dropped": list(st.get("dropped", [])),
            "target_unmatched": list(st.get("target_unmatched", [])), "lines": parts_summary(c)}


def _print_correspondence(info: dict[str, Any]) -> None:
    print(f"{info['file']}: a correspondence from {info['markers']} markers, {info['source_vertices']} source "
          f"vertices onto {info['target_vertices']} target vertices, {info['pairs']} triangle pairs")
    for line in info["lines"] or ["one part on each side"]:
        print(f"  {line}")


def run(args: argparse.Namespace) -> int:
    from .._rigs.io import load_rig

    corr = correspondence_parts(args.file)
    if corr is not None:
        if args.json:
            print(json.dumps(corr, indent=1))
        else:
            _print_correspondence(corr)
        return 0

    rig = load_rig(args.file)
    info = info_table(rig, args.file)
    if getattr(args, "other", None) is not None:
        other = load_rig(args.other)
        infos = [info, info_table(other, args.other)]
        match = match_table(rig, args.file, other, args.other)
        if args.json:
            print(json.dumps({"files": infos, "match": match}, indent=1))
        else:
            for i in infos:
                _print_info(i)
            print(match["line"])
        return 0
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        _print_info(info)
    return 0
