"""``ctjax dt``: Deformation Transfer of every shape of a source rig onto a target neutral."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .common import bar as progress_bar
from .common import blame, check_output, check_topology, chunked, load, match_pair, say
from .errors import CLIError


def run(args: argparse.Namespace) -> int:
    from .._rigs.io import save_rig
    from .._solve.solve import resolve_solver

    inputs = [args.source, args.target]
    inputs += [a for a in (args.markers, args.correspondence) if a not in (None, "landmarks")]
    out = check_output(args.out, args.force, inputs, rig=True)
    corr_out = _check_correspondence_args(args, inputs)
    from .parts import expand_dt, restrict_pair

    src, whole = load(args.source), load(args.target)
    if args.markers is None and args.correspondence is None:  # one mesh: matched, welded jointly
        common = [n for n in src.landmarks if n in whole.landmarks]
        hint = (f" (both rigs carry {len(common)} named landmarks in common: pass --markers landmarks to use them as "
                "markers and transfer between the two topologies)" if len(common) >= 3 else
                " (or pass --markers to transfer between different topologies)")
        whole, _, tgt, src, index = match_pair(args, whole, args.target, src, args.source, hint=hint)
    else:
        src, tgt, index = restrict_pair(args, src, args.source, whole, args.target)
    if index is not None and (args.correspondence is not None or args.markers not in (None, "landmarks")):
        raise CLIError(args.correspondence or args.markers, "marker and correspondence files number the whole rigs' "
                                                            "vertices; they cannot be used on some parts only "
                                                            "(use --markers landmarks, or files without parts)")
    if len(src) == 0:
        raise CLIError(args.source, "has no shapes to transfer")
    solver = resolve_solver(args.solver)
    transfer = _transfer_function(args, src, tgt, solver, corr_out)
    repaired = []

    def one(poses):
        with blame(args.source, source=args.source, target=args.target):
            if not args.repair_flips:
                return transfer(poses)
            result, _, report = transfer(poses, repair_flips=True, return_info=True)
            repaired.append(report)
            return result

    say(args, f"deformation transfer of {len(src)} shapes from {args.source} onto {args.target} "
              f"({tgt.n_vertices} vertices, solver {solver})")
    with progress_bar(args, len(src), "dt") as bar:
        shapes = np.concatenate(chunked(one, np.asarray(src.shapes), args.chunk, bar))
    if repaired:
        before = np.concatenate([r.before for r in repaired])
        after = np.concatenate([r.after for r in repaired])
        say(args, f"flip repair: {int(before.sum())} triangles turned over by the transfer (not by the source) in "
                  f"{int(np.sum(before > 0))} shapes; {int(after.sum())} left")
    save_rig(expand_dt(whole, index, list(src.names), shapes), out, force=args.force)
    say(args, f"wrote {out}: rest of {args.target} + {len(src)} transferred shapes")
    return 0


def _check_correspondence_args(args: argparse.Namespace, inputs: list) -> Path | None:
    """``--save-correspondence`` (checked as an output) needs ``--markers``; ``--markers`` and
    ``--correspondence`` exclude each other."""
    corr_out = None
    if args.save_correspondence is not None:
        if args.markers is None:
            raise CLIError(args.save_correspondence, "--save-correspondence needs --markers (a correspondence is "
                                                     "built from marker pairs)")
        corr_out = check_output(args.save_correspondence, args.force, inputs + [args.out], suffix=".npz")
    if args.markers is not None and args.correspondence is not None:
        raise CLIError(args.correspondence, "pass --markers (build a correspondence) or --correspondence (use a "
                                            "saved one), not both")
    return corr_out


def _transfer_function(args: argparse.Namespace, src, tgt, solver: str, corr_out: Path | None):
    """``transfer(poses, **kw)``: DT onto the target, on one topology or through a correspondence."""
    from .._pipelines.dt import deformation_transfer

    if args.markers is None and args.correspondence is None:
        check_topology(src, args.source, tgt, args.target)  # match_pair put the source on the target's topology
        return lambda poses, **kw: deformation_transfer(src.rest, poses, tgt.rest, tgt.triangles, solver=solver, **kw)

    from .._pipelines.correspond import deformation_transfer_corresponded

    corr = _correspondence(args, src, tgt, corr_out)
    return lambda poses, **kw: deformation_transfer_corresponded(src.rest, poses, tgt.rest, tgt.triangles, corr,
                                                                 solver=solver, **kw)


def _correspondence(args: argparse.Namespace, src, tgt, corr_out: Path | None):
    """The triangle correspondence: read with ``--correspondence``, else built from ``--markers``
    (and written to ``--save-correspondence``)."""
    from .._pipelines.correspond import correspond

    if args.correspondence is not None:
        corr = _load_correspondence(args.correspondence, src, args.source, tgt, args.target)
        say(args, f"read the correspondence {args.correspondence}: {len(corr.pairs)} triangle pairs, "
                  f"{100 * corr.coverage().fraction:.1f} % of the target's triangles matched directly")
        return corr
    markers = _markers(args, src, tgt)
    with blame(args.markers if args.markers != "landmarks" else args.target, source=args.source, target=args.target):
        corr = correspond(src.rest, src.triangles, tgt.rest, tgt.triangles, markers, **_part_names(src, tgt))
    say(args, f"correspondence from {len(corr.markers)} markers in {corr.stats['total_s']:.1f} s: "
              f"{len(corr.pairs)} triangle pairs, {100 * corr.coverage().fraction:.1f} % of the target's triangles "
              "matched directly")
    _say_parts(args, corr)
    if corr_out is not None:
        try:
            corr.save(corr_out, force=args.force)  # the output check refused an existing file without --force
        except OSError as e:
            raise CLIError(corr_out, f"cannot write ({e.strerror or e})") from None
        say(args, f"wrote {corr_out} (load it with ctjax.Correspondence.load, or reuse it with --correspondence)")
    return corr


def _part_names(src, tgt) -> dict:
    """Each vertex's part (object) name on both rigs, for the correspondence's part matching."""
    return {"source_parts": np.asarray(src.parts)[src.vertex_part],
            "target_parts": np.asarray(tgt.parts)[tgt.vertex_part]}


def _say_parts(args: argparse.Namespace, corr) -> None:
    """The correspondence's part matching: how many parts found their counterpart, and a line each for
    the source parts dropped and the target parts left to their attachment."""
    from .._pipelines.correspond import parts_summary

    lines = parts_summary(corr)
    if not lines:
        return
    matched = [ln for ln in lines if " -> " in ln]
    marked = [ln for ln in matched if ln.endswith("(markers)")]
    say(args, f"parts: {len(matched)} source parts matched to their counterparts, {len(marked)} by the markers "
              "(ctjax info on a file written by --save-correspondence lists them)")
    for ln in lines:
        if " -> " not in ln:
            say(args, ln)


def _markers(args: argparse.Namespace, src, tgt):
    """``--markers``: ``landmarks`` (the named landmarks both rigs carry) or a JSON file: a list of
    ``[source_vertex, target_vertex]`` or an object ``{"name": [source_vertex, target_vertex]}``."""
    if args.markers == "landmarks":
        common = [n for n in src.landmarks if n in tgt.landmarks]
        if not common:
            raise CLIError(args.target, f"--markers landmarks: no landmark names shared with {args.source} "
                                        f"({len(src.landmarks)} there, {len(tgt.landmarks)} here)")
        return {n: (src.landmarks[n], tgt.landmarks[n]) for n in common}
    path = Path(args.markers)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CLIError(path, "no such file (--markers expects 'landmarks' or a JSON file)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CLIError(path, f"cannot read as JSON ({e})") from None

    def ok_pair(v) -> bool:
        return isinstance(v, list) and len(v) == 2 and all(type(i) is int for i in v)

    if isinstance(data, dict) and all(ok_pair(v) for v in data.values()):
        return {str(k): tuple(v) for k, v in data.items()}
    if isinstance(data, list) and all(ok_pair(v) for v in data):
        return [tuple(v) for v in data]
    raise CLIError(path, "expected a list of [source_vertex, target_vertex] pairs or an object "
                         '{"name": [source_vertex, target_vertex], ...} of integers')


def _load_correspondence(path: str, src, src_path: str, tgt, tgt_path: str):
    """``--correspondence FILE.npz``: a saved :class:`~ctjax.Correspondence`, checked against both meshes."""
    from .._base.errors import InputError
    from .._pipelines.correspond import Correspondence

    p = Path(path)
    if not p.is_file():
        raise CLIError(p, "no such file (--correspondence expects a .npz written by --save-correspondence)")
    try:
        corr = Correspondence.load(p)
    except InputError as e:
        raise CLIError(p, str(e).removeprefix(f"{p}: ")) from None
    if corr.n_source_vertices != src.n_vertices or not np.array_equal(corr.source_triangles, src.triangles):
        raise CLIError(p, f"was built for another source mesh ({corr.n_source_vertices} vertices, "
                          f"{len(corr.source_triangles)} triangles) than {src_path} ({src.n_vertices} vertices, "
                          f"{len(src.triangles)} triangles)")
    if len(corr.target_rest) != tgt.n_vertices or not np.array_equal(corr.target_triangles, tgt.triangles):
        raise CLIError(p, f"was built for another target mesh ({len(corr.target_rest)} vertices, "
                          f"{len(corr.target_triangles)} triangles) than {tgt_path} ({tgt.n_vertices} vertices, "
                          f"{len(tgt.triangles)} triangles)")
    return corr
