"""The ``ctjax`` command line: the artist's workflow, one sub-command per step.

1. ``ctjax dt SOURCE_RIG TARGET_NEUTRAL -o ROUGH_RIG``: Deformation Transfer of every shape of a
   (human) source rig onto the character's neutral: the rough rig.
2. Sculpt a few shapes of the rough rig by hand and export them (same names, same rest) as FINE_RIG.
3. ``ctjax segment ROUGH_RIG --fine FINE_RIG --png regions.png``: look at the regions first (optional);
   ``ctjax transfer ROUGH_RIG --fine FINE_RIG -o OUT_RIG``: sculpt every other shape in the
   character's style (Character Transfer), with a JSON sidecar saying how.
   Many characters: ``ctjax transfer --manifest FILE.json`` (a list of ``{"rough", "fine", "out"}``),
   one rig after another in one process, optionally split over processes (``--process-index``,
   ``--process-count``); see ``docs/scale.md``.
4. Open OUT_RIG in a DCC or a browser (``.glb``); ``ctjax eval OUT_RIG TRUTH_RIG`` scores it against
   shapes made by hand, where there are some.

Every command reads and writes any rig format of :mod:`ctjax._rigs.io` (``.glb``, ``.npz``, OBJ folders,
single ``.obj`` neutrals, ICT FaceXModel folders), picked by extension or folder content.

Transfer sidecar
----------------
``ctjax transfer`` writes ``<OUT>.ctjax.json`` next to a file output (``out.glb.ctjax.json``), or
``ctjax.json`` inside a folder output. It is JSON with these keys:

``sidecar_version`` (1), ``ctjax_version``, ``created_utc``, ``command`` (the argument list),
``inputs`` (``{"rough": path, "fine": path}``), ``output``, ``n_vertices``, ``n_triangles``,
``training_names`` (the M shapes taken from FINE_RIG, in its order: the columns of the
coefficients), ``sculpted_names`` (the shapes Character Transfer made, in ROUGH_RIG's order),
``regions_mode`` (``"auto"``, ``"single"`` or ``"file"``), ``regions`` (one region id per triangle,
as a list; or, with ``--regions FILE.npy`` or ``--save-regions FILE.npy``, the absolute path of that
``.npy``), ``n_regions`` (R), ``levels`` (segmentation levels; used with ``auto`` only), ``bounds``
(the coefficient box ``[lo, hi]``), ``coefficients`` (shape name → R×M nested list: row r is the
region, column m the training shape ``training_names[m]``), ``solver`` (the one used) and
``solver_requested``, ``chunk`` (shapes per solve), ``timings_s`` (``load``, ``fit``,
``transfer``, ``write``, ``total``, in seconds).

Exit codes
----------
0 success; 2 bad usage or bad input (one line ``ctjax: error: <file>: <problem>`` on stderr, no
traceback unless ``--debug``); 1 anything else (a solve that did not converge, an internal error),
with one line and a hint to run again with ``--debug``.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import sys
import tempfile
import textwrap
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .._base.precision import numpy_boundary

__all__ = ["main"]

PROG = "ctjax"
_SIDECAR_IN_FOLDER = "ctjax.json"
_SIDECAR_SUFFIX = ".ctjax.json"
_RIG_OUTPUTS = (".glb", ".npz")  # and "" (an OBJ folder); a single .obj holds no shapes
_REST_TOLERANCE = 1e-6


class CLIError(Exception):
    """Bad usage or bad input: exit code 2, one line ``<where>: <problem>``."""

    def __init__(self, where: object, problem: str):
        super().__init__(f"{where}: {problem}")


# --------------------------------------------------------------------------------------------
# Small helpers: messages, progress, blame, outputs


def _say(args: argparse.Namespace, message: str) -> None:
    if not args.quiet:
        print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _bar(args: argparse.Namespace, total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="shape", disable=args.quiet, file=sys.stderr, dynamic_ncols=True,
                leave=True)


@contextmanager
def _blame(default: object, **by_prefix: object) -> Iterator[None]:
    """Turn a library :class:`~ctjax.InputError` into a :class:`CLIError` naming a file.

    The library names the *argument* at fault at the start of its message (``"fine_train: ..."``);
    ``by_prefix`` maps such prefixes to the file that argument came from, else ``default``.
    """
    from .._base.errors import InputError

    try:
        yield
    except InputError as e:
        message = str(e)
        where = next((f for p, f in by_prefix.items() if message.startswith(p)), default)
        raise CLIError(where, message) from e


def _load(path: str):
    from .._rigs.io import load_rig

    return load_rig(path)


def _same_path(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b) or a.resolve() == b.resolve()
    except OSError:
        return False


def _check_output(path: str | Path, force: bool, inputs: Sequence[str | Path], *, rig: bool = False,
                  suffix: str | None = None) -> Path:
    """Refuse an output before any work is done: bad extension, missing parent folder, an existing
    output without ``--force``, or a path that is also an input (inputs are never modified)."""
    path = Path(path)
    ext = path.suffix.lower()
    if rig and ext not in _RIG_OUTPUTS and ext != "":
        if ext == ".obj":
            raise CLIError(path, "a single .obj holds only a rest mesh, not shapes; write a .glb, a .npz or "
                                 "an OBJ folder (a path without extension)")
        raise CLIError(path, f"unknown rig file extension {path.suffix!r}; ctjax writes .glb and .npz files and "
                             "OBJ folders (a path without extension)")
    if suffix is not None and ext != suffix:
        raise CLIError(path, f"expected a {suffix} file name")
    for inp in inputs:
        if _same_path(path, Path(inp)):
            raise CLIError(path, f"is also an input ({inp}); write the output elsewhere (inputs are never modified)")
    parent = path.parent
    if not parent.is_dir():
        raise CLIError(path, f"parent folder {parent} does not exist")
    if path.exists() or path.is_symlink():
        if not force:
            raise CLIError(path, "already exists; pass --force to overwrite it")
        if path.is_dir():
            if not rig or ext != "":
                raise CLIError(path, "is a folder; not replacing it")
            if not (path / "neutral.obj").is_file():
                raise CLIError(path, "is a folder without neutral.obj (not an OBJ rig folder); not replacing it")
    return path


def _write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise CLIError(path, f"cannot write ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(f.fileno(), 0o666 & ~umask)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise CLIError(path, f"cannot write ({e.strerror or e})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _sidecar_json(meta: dict[str, Any]) -> str:
    """JSON with one top-level key a line and one shape a line under ``coefficients`` (readable diffs)."""
    lines = []
    for key, value in meta.items():
        if key == "coefficients" and value:
            inner = ",\n".join(f"  {json.dumps(n)}: {json.dumps(c)}" for n, c in value.items())
            lines.append(f" {json.dumps(key)}: {{\n{inner}\n }}")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _sidecar_path(out: Path) -> Path:
    """``ctjax.json`` inside a folder output, ``<OUT>.ctjax.json`` next to a file output."""
    return out / _SIDECAR_IN_FOLDER if out.suffix == "" else out.with_name(out.name + _SIDECAR_SUFFIX)


def _check_topology(a, a_path: str, b, b_path: str, hint: str = "") -> None:
    """Same vertices and triangles (the fan split of the polygons) in rigs ``a`` and ``b``."""
    if a.n_vertices != b.n_vertices or len(a.triangles) != len(b.triangles):
        raise CLIError(b_path, f"topology differs from {a_path}: {b.n_vertices} vertices, {len(b.polygons)} faces "
                               f"({len(b.triangles)} triangles) here, {a.n_vertices} vertices, {len(a.polygons)} faces "
                               f"({len(a.triangles)} triangles) there; the same mesh topology is required{hint}")
    if not np.array_equal(a.triangles, b.triangles):
        t = int(np.argmax((a.triangles != b.triangles).any(axis=1)))
        raise CLIError(b_path, f"same vertex count ({a.n_vertices}) as {a_path} but different faces (first difference "
                               f"at triangle {t}: {b.triangles[t].tolist()} here, {a.triangles[t].tolist()} there); "
                               f"the same mesh topology is required{hint}")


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
    ok_pair = lambda v: isinstance(v, list) and len(v) == 2 and all(type(i) is int for i in v)  # noqa: E731
    if isinstance(data, dict) and all(ok_pair(v) for v in data.values()):
        return {str(k): tuple(v) for k, v in data.items()}
    if isinstance(data, list) and all(ok_pair(v) for v in data):
        return [tuple(v) for v in data]
    raise CLIError(path, "expected a list of [source_vertex, target_vertex] pairs or an object "
                         '{"name": [source_vertex, target_vertex], ...} of integers')


def _chunked(fn: Callable[[np.ndarray], Any], data: np.ndarray, chunk: int, bar) -> list:
    """Apply ``fn`` to ``data`` ``(N, V, 3)`` in chunks of ``min(chunk, N)``; the last chunk is padded
    with copies of its last item (and the padding dropped) so that every call has one shape and JAX
    compiles once. Returns the per-chunk results, each already cut to its real length."""
    n = len(data)
    k = max(1, min(chunk, n))
    results = []
    for start in range(0, n, k):
        part = data[start:start + k]
        m = len(part)
        if m < k:
            part = np.concatenate([part, np.repeat(part[-1:], k - m, axis=0)])
        res = fn(part)
        results.append(tuple(r[:m] for r in res) if isinstance(res, tuple) else res[:m])
        bar.update(m)
    return results


def _regions_from_file(path: str) -> np.ndarray:
    p = Path(path)
    if p.suffix.lower() != ".npy":
        raise CLIError(p, "--regions expects 'auto', 'single' or a .npy file of one region id per triangle")
    try:
        reg = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise CLIError(p, "no such file") from None
    except (OSError, ValueError) as e:
        raise CLIError(p, f"cannot read as a .npy array ({e})") from None
    if reg.ndim != 1 or reg.dtype.kind not in "iu":
        raise CLIError(p, f"expected a 1-D integer array (one region id per triangle), got shape {reg.shape}, "
                          f"dtype {reg.dtype}")
    return reg


def _load_pair(args: argparse.Namespace):
    """ROUGH_RIG and FINE_RIG, checked against each other; training names in FINE's order."""
    rough, fine = _load(args.rough), _load(args.fine)
    _check_topology(rough, args.rough, fine, args.fine)
    diff = np.abs(fine.rest - rough.rest).max(axis=1)
    if diff.max() > _REST_TOLERANCE:
        v = int(np.argmax(diff))
        raise CLIError(args.fine, f"rest differs from the rest of {args.rough} by up to {diff[v]:.3g} (vertex {v}); "
                                  f"the fine rig must have the same rest within {_REST_TOLERANCE:g}")
    if len(fine) == 0:
        raise CLIError(args.fine, "has no shapes; it must hold the artist's sculpts of some shapes of "
                                  f"{args.rough} (same names)")
    unknown = [n for n in fine.names if n not in rough]
    if unknown:
        shown = ", ".join(unknown[:5]) + (", ..." if len(unknown) > 5 else "")
        raise CLIError(args.fine, f"{len(unknown)} shape(s) not in {args.rough}: {shown} (fine shapes are matched "
                                  "to rough shapes by name)")
    return rough, fine, list(fine.names)


def _gain_option(text: str):
    """``--gain``: ``none``, ``learned`` or a positive number."""
    if text in ("none", "learned"):
        return None if text == "none" else text
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected none, learned or a positive number, got {text!r}") from None
    if not np.isfinite(k) or k <= 0:
        raise argparse.ArgumentTypeError(f"the shrink must be a positive number, got {text!r}")
    return k


def _fit(args: argparse.Namespace, rough, fine, train: list[str], regions: Any):
    from .._model.model import CharacterTransfer

    rough_train = np.stack([rough[n] for n in train])
    fine_train = np.stack([fine[n] for n in train])
    by_prefix = {"fine_train": args.fine, "rough_train": args.rough, "rest": args.rough}
    if isinstance(regions, np.ndarray):
        by_prefix["regions"] = args.regions
    with _blame(args.fine, **by_prefix):
        return CharacterTransfer.fit(rough.rest, rough.triangles, rough_train, fine_train, regions=regions,
                                     levels=args.levels, lambdas=tuple(range(1, args.levels + 1)), names=train,
                                     gain=getattr(args, "gain", None))


# --------------------------------------------------------------------------------------------
# Sub-commands


def _cmd_dt(args: argparse.Namespace) -> int:
    from .._pipelines.dt import deformation_transfer
    from .._rigs.io import save_rig
    from .._solve.solve import resolve_solver

    inputs = [args.source, args.target] + [a for a in (args.markers, args.correspondence) if a not in (None, "landmarks")]
    out = _check_output(args.output, args.force, inputs, rig=True)
    corr_out = None
    if args.save_correspondence is not None:
        if args.markers is None:
            raise CLIError(args.save_correspondence, "--save-correspondence needs --markers (a correspondence is "
                                                     "built from marker pairs)")
        corr_out = _check_output(args.save_correspondence, args.force, inputs + [args.output], suffix=".npz")
    if args.markers is not None and args.correspondence is not None:
        raise CLIError(args.correspondence, "pass --markers (build a correspondence) or --correspondence (use a "
                                            "saved one), not both")
    src, tgt = _load(args.source), _load(args.target)
    if len(src) == 0:
        raise CLIError(args.source, "has no shapes to transfer")
    solver = resolve_solver(args.solver)
    blame = {"source": args.source, "target": args.target}
    if args.markers is None and args.correspondence is None:
        common = [n for n in src.landmarks if n in tgt.landmarks]
        hint = (f" (both rigs carry {len(common)} named landmarks in common: pass --markers landmarks to use them as "
                "markers and transfer between the two topologies)" if len(common) >= 3 else
                " (or pass --markers to transfer between different topologies)")
        _check_topology(src, args.source, tgt, args.target, hint=hint)

        def transfer(poses, **kw):
            return deformation_transfer(src.rest, poses, tgt.rest, tgt.triangles, solver=solver, **kw)
    else:
        from .._pipelines.correspond import (
            correspond,
            deformation_transfer_corresponded,
        )

        if args.correspondence is not None:
            corr = _load_correspondence(args.correspondence, src, args.source, tgt, args.target)
            cov = corr.coverage()
            _say(args, f"read the correspondence {args.correspondence}: {len(corr.pairs)} triangle pairs, "
                       f"{100 * cov.fraction:.1f} % of the target's triangles matched directly")
        else:
            markers = _markers(args, src, tgt)
            with _blame(args.markers if args.markers != "landmarks" else args.target, **blame):
                corr = correspond(src.rest, src.triangles, tgt.rest, tgt.triangles, markers)
            cov = corr.coverage()
            _say(args, f"correspondence from {len(corr.markers)} markers in {corr.stats['total_s']:.1f} s: "
                       f"{len(corr.pairs)} triangle pairs, {100 * cov.fraction:.1f} % of the target's triangles "
                       "matched directly")
            if corr_out is not None:
                try:
                    corr.save(corr_out)
                except OSError as e:
                    raise CLIError(corr_out, f"cannot write ({e.strerror or e})") from None
                _say(args, f"wrote {corr_out} (load it with ctjax.Correspondence.load, or reuse it with "
                           "--correspondence)")

        def transfer(poses, **kw):
            return deformation_transfer_corresponded(src.rest, poses, tgt.rest, tgt.triangles, corr, solver=solver, **kw)

    repaired = []

    def one(poses):
        with _blame(args.source, **blame):
            if not args.repair_flips:
                return transfer(poses)
            out, _, report = transfer(poses, repair_flips=True, return_info=True)
            repaired.append(report)
            return out
    _say(args, f"deformation transfer of {len(src)} shapes from {args.source} onto {args.target} "
               f"({tgt.n_vertices} vertices, solver {solver})")

    with _bar(args, len(src), "dt") as bar:
        shapes = np.concatenate(_chunked(one, np.asarray(src.shapes), args.chunk, bar))
    if repaired:
        before = np.concatenate([r.before for r in repaired])
        after = np.concatenate([r.after for r in repaired])
        _say(args, f"flip repair: {int(before.sum())} triangles turned over by the transfer (not by the source) in "
                   f"{int(np.sum(before > 0))} shapes; {int(after.sum())} left")
    save_rig(tgt.with_shapes(src.names, shapes), out, force=args.force)
    _say(args, f"wrote {out}: rest of {args.target} + {len(src)} transferred shapes")
    return 0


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


_MANIFEST_KEYS = ("rough", "fine", "out", "regions")


def _read_manifest(path: str, default_regions: str) -> list[dict[str, str]]:
    """``--manifest FILE.json``: a non-empty JSON list of ``{"rough", "fine", "out"}`` objects (and an
    optional ``"regions"``: ``auto``, ``single`` or a ``.npy``); relative paths are relative to the
    manifest's folder. Checked as a whole before any rig is loaded."""
    mpath = Path(path)
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CLIError(mpath, "no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CLIError(mpath, f"cannot read as JSON ({e})") from None
    if not isinstance(data, list) or not data:
        raise CLIError(mpath, 'expected a non-empty JSON list of {"rough": ..., "fine": ..., "out": ...} objects')
    base = mpath.parent

    def resolve(p: str) -> str:
        return p if Path(p).is_absolute() else str(base / p)

    entries, outs = [], {}
    for i, e in enumerate(data):
        if not isinstance(e, dict):
            raise CLIError(mpath, f"entry {i}: expected an object with keys rough, fine, out, got {type(e).__name__}")
        unknown = sorted(set(e) - set(_MANIFEST_KEYS))
        missing = [k for k in _MANIFEST_KEYS[:3] if not isinstance(e.get(k), str) or not e.get(k)]
        if unknown or missing:
            what = (f"missing or empty {', '.join(missing)}" if missing else "") + \
                   ("; " if unknown and missing else "") + (f"unknown key(s) {', '.join(unknown)}" if unknown else "")
            raise CLIError(mpath, f"entry {i}: {what} (keys: rough, fine, out and optionally regions)")
        regions = e.get("regions", default_regions)
        if not isinstance(regions, str):
            raise CLIError(mpath, f"entry {i}: regions must be 'auto', 'single' or a .npy path")
        entry = {"rough": resolve(e["rough"]), "fine": resolve(e["fine"]), "out": resolve(e["out"]),
                 "regions": regions if regions in ("auto", "single") else resolve(regions)}
        key = str(Path(entry["out"]).resolve())
        if key in outs:
            raise CLIError(mpath, f"entries {outs[key]} and {i} write the same output {entry['out']}")
        outs[key] = i
        entries.append(entry)
    return entries


def _cmd_transfer(args: argparse.Namespace) -> int:
    if args.manifest is None:
        if args.process_index is not None or args.process_count is not None or args.distributed:
            raise CLIError("transfer", "--process-index, --process-count and --distributed go with --manifest")
        missing = [name for name, v in (("ROUGH_RIG", args.rough), ("--fine", args.fine), ("-o/--output", args.output))
                   if v is None]
        if missing:
            raise CLIError("transfer", f"the following arguments are required: {', '.join(missing)} "
                                       "(or --manifest FILE.json for many rigs)")
        return _transfer_one(args)
    given = [name for name, v in (("ROUGH_RIG", args.rough), ("--fine", args.fine), ("-o/--output", args.output),
                                  ("--save-regions", args.save_regions)) if v is not None]
    if given:
        raise CLIError(args.manifest, f"--manifest takes the rigs from the file; drop {', '.join(given)}")
    entries = _read_manifest(args.manifest, args.regions)
    import jax

    if args.distributed:  # coordinator, process count and id from the cluster (SLURM, Open MPI, ...)
        jax.distributed.initialize()
    count = jax.process_count() if args.process_count is None else args.process_count
    index = jax.process_index() if args.process_index is None else args.process_index
    if index >= count:
        raise CLIError(args.manifest, f"--process-index {index} is not below the process count {count}")
    mine = entries[index::count]
    _say(args, f"{args.manifest}: {len(entries)} rig(s); process {index} of {count} transfers {len(mine)} "
               "(entries i with i mod count = index)")
    from tqdm import tqdm

    with tqdm(total=len(mine), desc="rigs", unit="rig", disable=args.quiet, file=sys.stderr, dynamic_ncols=True,
              leave=True) as bar:
        for entry in mine:
            one = argparse.Namespace(**vars(args))
            one.rough, one.fine, one.output, one.regions = entry["rough"], entry["fine"], entry["out"], entry["regions"]
            one.quiet = True  # one bar for the manifest; compiled code is reused across rigs of equal shapes
            bar.set_postfix_str(Path(entry["out"]).name)
            _transfer_one(one)
            bar.update(1)
    _say(args, f"wrote {len(mine)} rig(s) from {args.manifest}")
    return 0


def _transfer_one(args: argparse.Namespace) -> int:
    from .._base.version import __version__
    from .._rigs.io import save_rig
    from .._solve.solve import resolve_solver

    t0 = time.perf_counter()
    inputs = [args.rough, args.fine] + ([args.regions] if args.regions not in ("auto", "single") else [])
    out = _check_output(args.output, args.force, inputs, rig=True)
    sidecar = _sidecar_path(out)
    if out.suffix != "" and not args.force and (sidecar.exists() or sidecar.is_symlink()):
        raise CLIError(sidecar, "already exists; pass --force to overwrite it")
    save_regions = None
    if args.save_regions is not None:
        save_regions = _check_output(args.save_regions, args.force, inputs, suffix=".npy")
    if args.regions == "auto":
        regions: Any = None
    elif args.regions == "single":
        regions = "single"
    else:
        regions = _regions_from_file(args.regions)
    solver = resolve_solver(args.solver)
    rough, fine, train = _load_pair(args)
    sculpt = [n for n in rough.names if n not in fine]
    if isinstance(regions, np.ndarray) and regions.shape != (len(rough.triangles),):
        raise CLIError(args.regions, f"regions: {regions.shape[0]} region ids, but {args.rough} has "
                                     f"{len(rough.triangles)} triangles (one id per triangle needed)")
    t_load = time.perf_counter()

    learned = args.coefficients == "learned" or args.gain == "learned"
    if learned and len(train) < 2:
        raise CLIError(args.fine, f"--gain learned and --coefficients learned learn from held-out training shapes: "
                                  f"they need at least 2, {args.fine} has {len(train)}")
    _say(args, f"fitting on {len(train)} training shape(s) from {args.fine}: {', '.join(train)}")
    model = _fit(args, rough, fine, train, regions)
    if model.gain is not None:
        _say(args, f"amplitude: gain {float(np.min(model.gain)):.3f} to {float(np.max(model.gain)):.3f} "
                   f"(shrink {model.gain_shrink:.3g}{', learned' if args.gain == 'learned' else ''})")
    if args.coefficients == "learned":
        _say(args, "learning the coefficient estimator on held-out training shapes")
        with _blame(args.fine):
            model = model.learn_estimator()
    t_fit = time.perf_counter()
    _say(args, f"{model.n_regions} region(s); sculpting {len(sculpt)} shape(s) (solver {solver})")

    coefficients: dict[str, list] = {}
    shapes = {n: np.asarray(fine[n]) for n in train}
    if sculpt:
        def one(rough_inputs):
            with _blame(args.rough):
                out_k, info = model.transfer(rough_inputs, solver=solver, coefficients=args.coefficients,
                                             return_info=True)
            return np.asarray(out_k), np.asarray(info.coefficients)

        with _bar(args, len(sculpt), "transfer") as bar:
            parts = _chunked(one, np.stack([rough[n] for n in sculpt]), args.chunk, bar)
        made = np.concatenate([p[0] for p in parts])
        coef = np.concatenate([p[1] for p in parts])
        for i, n in enumerate(sculpt):
            shapes[n] = made[i]
            coefficients[n] = coef[i].tolist()
    t_transfer = time.perf_counter()

    result = rough.with_shapes(rough.names, np.stack([shapes[n] for n in rough.names]))
    save_rig(result, out, force=args.force)
    reg = np.asarray(model.regions, np.int32)
    if save_regions is not None:
        _write_atomic(save_regions, _npy_bytes(reg))
        regions_entry: Any = str(save_regions.resolve())
    elif isinstance(regions, np.ndarray):
        regions_entry = str(Path(args.regions).resolve())
    else:
        regions_entry = reg.tolist()
    t_write = time.perf_counter()
    meta = {
        "sidecar_version": 1,
        "ctjax_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": [PROG] + list(args.argv),
        "inputs": {"rough": str(args.rough), "fine": str(args.fine)},
        "output": str(out),
        "n_vertices": int(rough.n_vertices),
        "n_triangles": int(len(rough.triangles)),
        "training_names": train,
        "sculpted_names": sculpt,
        "regions_mode": "file" if isinstance(regions, np.ndarray) else args.regions,
        "regions": regions_entry,
        "n_regions": int(model.n_regions),
        "levels": int(args.levels),
        "bounds": [float(b) for b in model.bounds],
        "gain": None if model.gain is None else {"mode": "learned" if args.gain == "learned" else "given",
                                                 "shrink": float(model.gain_shrink),
                                                 "range": [float(np.min(model.gain)), float(np.max(model.gain))]},
        "coefficients_mode": args.coefficients,
        "estimator": None if model.estimator is None else {
            "ridge": float(model.estimator.ridge), "prior": float(model.estimator.prior(model.bounds)),
            "smoothing": float(model.estimator.smoothing), "confidence_power": float(model.estimator.confidence_power)},
        "coefficients": coefficients,
        "solver": solver,
        "solver_requested": args.solver,
        "chunk": int(args.chunk),
        "timings_s": {"load": t_load - t0, "fit": t_fit - t_load, "transfer": t_transfer - t_fit,
                      "write": t_write - t_transfer, "total": t_write - t0},
    }
    _write_atomic(sidecar, _sidecar_json(meta).encode("utf-8"))
    _say(args, f"wrote {out} ({len(train)} shape(s) kept from {args.fine}, {len(sculpt)} sculpted) and {sidecar}")
    return 0


def _cmd_segment(args: argparse.Namespace) -> int:
    from .._base.render import render_regions

    inputs = [args.rough, args.fine]
    png = _check_output(args.png, args.force, inputs, suffix=".png")
    save = None if args.save is None else _check_output(args.save, args.force, inputs, suffix=".npy")
    if args.levels < 1:
        raise CLIError("--levels", f"segment needs at least one level, got {args.levels}")
    rough, fine, train = _load_pair(args)
    _say(args, f"segmenting on {len(train)} training shape(s) from {args.fine}, {args.levels} level(s)")
    model = _fit(args, rough, fine, train, None)
    levels = [np.asarray(r) for r in np.asarray(model.region_levels)]
    render_regions(png, rough.rest, model.triangles, levels)
    if save is not None:
        _write_atomic(save, _npy_bytes(np.asarray(model.regions, np.int32)))
    counts = ", ".join(f"level {i + 1}: {len(np.unique(r))}" for i, r in enumerate(levels))
    _say(args, f"wrote {png} ({counts} regions)" + (f" and {save}" if save is not None else ""))
    return 0


def _rmse(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.sqrt(np.sum((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=-1))
    return float(np.sqrt(np.mean(d**2))), float(d.max())


def _training_names(out: Path) -> set[str] | None:
    """Training names from the sidecar of ``out``, where there is a readable one."""
    try:
        meta = json.loads(_sidecar_path(out).read_text("utf-8"))
        return {str(n) for n in meta["training_names"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _cmd_eval(args: argparse.Namespace) -> int:
    out, truth = _load(args.out), _load(args.truth)
    base = None if args.baseline is None else _load(args.baseline)
    for rig, path in ((truth, args.truth), (base, args.baseline)):
        if rig is not None and rig.n_vertices != out.n_vertices:
            raise CLIError(path, f"has {rig.n_vertices} vertices but {args.out} has {out.n_vertices}: cannot compare")
    if args.names:
        names = [n for chunk in args.names for n in chunk.split(",") if n]
        for rig, path in ((out, args.out), (truth, args.truth), (base, args.baseline)):
            missing = [] if rig is None else [n for n in names if n not in rig]
            if missing:
                raise CLIError(path, f"no shape named {', '.join(missing)}")
    else:
        names = [n for n in out.names if n in truth and (base is None or n in base)]
        if not names:
            raise CLIError(args.truth, f"no shape names in common with {args.out}"
                                       + (f" and {args.baseline}" if base is not None else ""))
    train = _training_names(Path(args.out)) or set()
    rows = {}
    for n in names:
        rmse, worst = _rmse(out[n], truth[n])
        row: dict[str, Any] = {"rmse": rmse, "max": worst, "training": n in train}
        if base is not None:
            row["baseline_rmse"] = _rmse(base[n], truth[n])[0]
        rows[n] = row
    sculpted = [r for n, r in rows.items() if not r["training"]]
    summary = {
        "out": str(args.out), "truth": str(args.truth), "baseline": None if base is None else str(args.baseline),
        "shapes": rows,
        "mean_rmse": float(np.mean([r["rmse"] for r in rows.values()])),
        "mean_rmse_sculpted": float(np.mean([r["rmse"] for r in sculpted])) if train and sculpted else None,
    }
    if base is not None:
        summary["mean_baseline_rmse"] = float(np.mean([r["baseline_rmse"] for r in rows.values()]))
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    width = max(len(f"mean sculpted ({len(sculpted)})"), *(len(n) for n in names))
    header = f"{'shape':<{width}}  {'RMSE':>12}  {'max error':>12}"
    header += f"  {'baseline RMSE':>13}" if base is not None else ""
    print(header)
    print("-" * len(header))
    for n, r in rows.items():
        line = f"{n:<{width}}  {r['rmse']:12.6g}  {r['max']:12.6g}"
        line += f"  {r['baseline_rmse']:13.6g}" if base is not None else ""
        print(line + ("  (training)" if r["training"] else ""))
    print("-" * len(header))
    line = f"{f'mean ({len(rows)})':<{width}}  {summary['mean_rmse']:12.6g}  {'':>12}"
    print(line + (f"  {summary['mean_baseline_rmse']:13.6g}" if base is not None else ""))
    if summary["mean_rmse_sculpted"] is not None:
        print(f"{f'mean sculpted ({len(sculpted)})':<{width}}  {summary['mean_rmse_sculpted']:12.6g}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    try:
        from .._demo.demo import run_demo
    except ModuleNotFoundError as e:
        if e.name != f"{__package__}._demo":
            raise
        print(f"{PROG}: error: the demo is not part of this installation (no {__package__}/_demo.py)",
              file=sys.stderr)
        return 1
    rc = run_demo(out=Path(args.out), force=args.force, quiet=args.quiet)
    return rc if isinstance(rc, int) else 0


# --------------------------------------------------------------------------------------------
# The parser


def _example(text: str) -> str:
    return "example:\n" + textwrap.indent(textwrap.dedent(text).strip("\n"), "  ")


_MAIN_EPILOG = """\
workflow (worked example):
  # 1. Deformation Transfer of a human rig onto the character's neutral: the rough rig
  ctjax dt human.glb character_neutral.obj -o rough.glb
  # 2. sculpt three or four shapes of rough.glb by hand; export just those (same names) as fine.glb
  # 3. check the regions, then sculpt all the other shapes in the character's style
  ctjax segment rough.glb --fine fine.glb --png regions.png
  ctjax transfer rough.glb --fine fine.glb -o character.glb
  # 4. open character.glb in your DCC or a browser; score it where you have shapes made by hand
  ctjax eval character.glb truth.glb

  ctjax demo          # the whole workflow on generated faces, no data needed

rigs: .glb/.gltf, .npz, OBJ folders (neutral.obj + <name>.obj), a single .obj (a neutral),
ICT FaceXModel folders; outputs: .glb, .npz or a folder (a path without extension).
exit codes: 0 success, 2 bad usage or input, 1 other errors (--debug shows the traceback)."""


def build_parser() -> argparse.ArgumentParser:
    """The ``ctjax`` argument parser (``--quiet`` and ``--debug`` work before or after the sub-command)."""
    from .._base.version import __version__

    fmt = argparse.RawDescriptionHelpFormatter
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress bars or messages (errors are still shown)")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback of an error")
    solver = argparse.ArgumentParser(add_help=False)
    solver.add_argument("--solver", choices=("auto", "cg", "direct"), default="auto",
                        help="vertex solve: auto (direct on CPU, CG on accelerators), cg or direct (default: auto)")
    solver.add_argument("--chunk", type=_positive_int, default=16, metavar="N",
                        help="shapes per solve; larger is faster on accelerators and uses more memory (default: 16)")
    force = argparse.ArgumentParser(add_help=False)
    force.add_argument("-f", "--force", action="store_true", help="overwrite existing outputs")
    pair = argparse.ArgumentParser(add_help=False)
    pair.add_argument("rough", metavar="ROUGH_RIG", help="the rough rig (e.g. the output of ctjax dt)")
    pair.add_argument("--fine", required=True, metavar="FINE_RIG",
                      help="the artist's sculpts of some shapes of ROUGH_RIG (same names, same rest)")
    pair.add_argument("--levels", type=_non_negative_int, default=4,
                      help="levels of the automatic segmentation: up to 2^levels regions (default: 4)")

    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=fmt, epilog=_MAIN_EPILOG,
        description="Character Transfer (Kato et al.): sculpt a character's blendshapes in its own style "
                    "from a few shapes sculpted by hand.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars or messages")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("dt", parents=[common, solver, force], formatter_class=fmt,
                       help="Deformation Transfer of a source rig's shapes onto a target neutral",
                       description="Deformation Transfer (Sumner & Popovic 2004) of every shape of SOURCE_RIG onto "
                                   "TARGET_NEUTRAL. The output holds the target's rest and polygons and one "
                                   "transferred shape per source shape, with the source's names. Source and target "
                                   "must share the mesh topology (vertex order and faces), unless --markers pairs "
                                   "source and target vertices: then a triangle correspondence is built first "
                                   "(Sumner & Popovic 2004, section 5).",
                       epilog=_example("""
                           ctjax dt human.glb character_neutral.obj -o rough.glb
                           ctjax dt ict_narrow_face.npz character/ -o rough.npz --solver direct
                           ctjax dt human.glb creature_neutral.obj -o rough.glb --markers markers.json
                           ctjax dt human.npz creature/ -o rough.npz --markers landmarks --save-correspondence c.npz
                           ctjax dt human_v2.npz creature/ -o rough_v2.npz --correspondence c.npz"""))
    p.add_argument("source", metavar="SOURCE_RIG", help="the rig whose shapes are transferred")
    p.add_argument("target", metavar="TARGET_NEUTRAL",
                   help="the target's neutral: a mesh file, or a rig (its rest is used)")
    p.add_argument("-o", "--output", required=True, metavar="ROUGH_RIG", help="the rig to write")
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
    p.set_defaults(handler=_cmd_dt)

    pair_or_manifest = argparse.ArgumentParser(add_help=False)  # transfer: the pair, or --manifest
    pair_or_manifest.add_argument("rough", metavar="ROUGH_RIG", nargs="?",
                                  help="the rough rig (e.g. the output of ctjax dt)")
    pair_or_manifest.add_argument("--fine", metavar="FINE_RIG",
                                  help="the artist's sculpts of some shapes of ROUGH_RIG (same names, same rest)")
    pair_or_manifest.add_argument("--levels", type=_non_negative_int, default=4,
                                  help="levels of the automatic segmentation: up to 2^levels regions (default: 4)")
    p = sub.add_parser("transfer", parents=[common, pair_or_manifest, solver, force], formatter_class=fmt,
                       help="sculpt every shape not sculpted by hand, in the character's style",
                       description="Character Transfer: the shapes of FINE_RIG (the artist's sculpts of some shapes "
                                   "of ROUGH_RIG) are the training pairs and are kept as they are; every other shape "
                                   "of ROUGH_RIG is sculpted in their style. Also writes a JSON sidecar, "
                                   "<OUT>.ctjax.json (ctjax.json inside a folder output): training names, regions, "
                                   "levels, bounds, the gain and estimator used, per-shape coefficients (regions x "
                                   "training shapes), solver, timings and the ctjax version.",
                       epilog=_example("""
                           ctjax transfer rough.glb --fine fine.glb -o character.glb
                           ctjax transfer rough.npz --fine sculpts/ -o character/ --regions regions.npy --force
                           ctjax transfer rough.glb --fine fine.glb -o character.glb --gain learned --coefficients learned
                           ctjax transfer --manifest characters.json      # [{"rough": ..., "fine": ..., "out": ...}, ...]
                           ctjax transfer --manifest characters.json --process-index 1 --process-count 4"""))
    p.add_argument("-o", "--output", metavar="OUT_RIG", help="the rig to write (required without --manifest)")
    p.add_argument("--regions", default="auto", metavar="auto|single|FILE.npy",
                   help="automatic segmentation (default), one region, or one region id per triangle in a .npy "
                        "(e.g. from ctjax segment --save)")
    p.add_argument("--save-regions", metavar="FILE.npy", help="also write the regions used, as a .npy")
    p.add_argument("--gain", type=_gain_option, default=None, metavar="none|learned|K",
                   help="first estimate the character's amplitude, a per-vertex gain on the rough motion fitted to "
                        "the training shapes (shrink K toward DT; 'learned': K from held-out training shapes), and "
                        "sculpt the amplified shapes (default: none, the paper's method)")
    p.add_argument("--coefficients", choices=("lsq", "learned", "none"), default="lsq",
                   help="the region coefficients: the paper's least squares (default), an estimator learned on "
                        "held-out training shapes (slower: tens of seconds on a 6K-vertex face), or none (no "
                        "mapping: with --gain, the amplitude alone)")
    p.add_argument("--manifest", metavar="FILE.json",
                   help="many rigs: a JSON list of {\"rough\", \"fine\", \"out\"} objects (optionally \"regions\"; "
                        "paths relative to the file), transferred one after another in this process, reusing compiled "
                        "code where shapes allow (same vertex count, training shapes and regions)")
    p.add_argument("--process-index", type=_non_negative_int, metavar="I",
                   help="with --manifest: this process runs entries I, I+N, I+2N, ... (default: jax.process_index())")
    p.add_argument("--process-count", type=_positive_int, metavar="N",
                   help="with --manifest: the number of processes sharing it (default: jax.process_count())")
    p.add_argument("--distributed", action="store_true",
                   help="with --manifest: call jax.distributed.initialize() first (cluster auto-detection: SLURM, "
                        "Open MPI, ...), so that the defaults of --process-index/--process-count come from it")
    p.set_defaults(handler=_cmd_transfer)

    p = sub.add_parser("segment", parents=[common, pair, force], formatter_class=fmt,
                       help="picture the automatic regions before committing to them",
                       description="Fit the automatic hierarchical segmentation on the training pairs (as ctjax "
                                   "transfer would) and draw it, one panel per tree level.",
                       epilog=_example("""
                           ctjax segment rough.glb --fine fine.glb --png regions.png --save regions.npy
                           ctjax transfer rough.glb --fine fine.glb -o character.glb --regions regions.npy"""))
    p.add_argument("--png", required=True, metavar="FILE.png", help="the picture to write")
    p.add_argument("--save", metavar="FILE.npy", help="also write the final regions (one id per triangle)")
    p.set_defaults(handler=_cmd_segment)

    p = sub.add_parser("eval", parents=[common], formatter_class=fmt,
                       help="per-shape RMSE of a rig against the truth",
                       description="Per-shape RMSE (square root of the mean over vertices of the squared vertex "
                                   "distance, in the rigs' units) of OUT_RIG against TRUTH_RIG, for the shapes both "
                                   "have (matched by name), and their mean. Shapes that a ctjax transfer sidecar "
                                   "lists as training shapes are marked.",
                       epilog=_example("""
                           ctjax eval character.glb truth.glb
                           ctjax eval character.glb truth.glb --baseline rough.glb --json
                           ctjax eval character.glb truth.glb --names jawOpen,mouthSmile_L"""))
    p.add_argument("out", metavar="OUT_RIG", help="the rig to score")
    p.add_argument("truth", metavar="TRUTH_RIG", help="the reference shapes")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--names", nargs="+", metavar="NAME", help="only these shapes (space or comma separated)")
    p.add_argument("--baseline", metavar="RIG", help="also score this rig (e.g. the rough rig) for comparison")
    p.set_defaults(handler=_cmd_eval)

    p = sub.add_parser("demo", parents=[common], formatter_class=fmt,
                       help="run the whole workflow on generated faces",
                       description="Run dt, transfer and eval on procedurally generated faces (no data needed) "
                                   "and write the rigs and pictures to a folder.",
                       epilog=_example("""
                           ctjax demo --out ctjax-demo
                           ctjax demo --out ctjax-demo --force --quiet"""))
    p.add_argument("--out", default="ctjax-demo", metavar="DIR", help="the folder to write (default: ctjax-demo)")
    p.add_argument("-f", "--force", action="store_true", help="overwrite an existing demo folder")
    p.set_defaults(handler=_cmd_demo)
    return parser


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


# --------------------------------------------------------------------------------------------
# Entry point


def _one_line(message: str) -> str:
    return " ".join(part.strip() for part in str(message).splitlines() if part.strip())


@numpy_boundary
def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a usage error (argparse printed it)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    args.argv = argv
    if args.command is None:
        parser.print_usage(sys.stderr)
        print(f"{PROG}: error: a command is required (dt, transfer, segment, eval or demo); see {PROG} --help",
              file=sys.stderr)
        return 2

    from .._base.errors import InputError, SolverError
    from .._rigs.rig import RigError

    def fail(code: int, message: str) -> int:
        if args.debug:
            traceback.print_exc(file=sys.stderr)
        print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr, flush=True)
        return code

    try:
        return int(args.handler(args) or 0)
    except (CLIError, RigError, InputError) as e:
        return fail(2, str(e))
    except BrokenPipeError:  # e.g. `ctjax eval ... | head`: the reader left; say nothing more
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except OSError as e:  # a file the library did not wrap: missing, unreadable, a folder...
        if e.filename is None or e.strerror is None:  # raised with its own message, e.g. by the demo
            return fail(2, str(e))
        return fail(2, f"{e.filename}: {e.strerror}")
    except SolverError as e:
        return fail(1, f"{e} (run again with --debug for the traceback)")
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the last resort: one line, not a traceback
        return fail(1, f"internal error: {type(e).__name__}: {e} (run again with --debug for the traceback)")
