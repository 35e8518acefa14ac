"""What the sub-commands share: messages, progress bars, blame, checked outputs, rig pairs, the fit.

Imported by the command modules only (never by :mod:`ctjax._cli.main`), so that ``ctjax --help``
does not import NumPy or JAX.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .._base.errors import InputError
from .._base.files import write_atomic
from .errors import PROG, CLIError

SIDECAR_IN_FOLDER = "ctjax.json"
SIDECAR_SUFFIX = ".ctjax.json"
RIG_OUTPUTS = (".glb", ".gltf", ".npz", ".fbx", ".blend", ".usd", ".usda", ".usdc")  # and "" (an OBJ folder)
REST_TOLERANCE = 1e-6


def say(args: argparse.Namespace, message: str) -> None:
    """One progress line on stderr, unless ``--quiet``."""
    if not args.quiet:
        print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def bar(args: argparse.Namespace, total: int, desc: str, unit: str = "shape"):
    """A tqdm progress bar on stderr (disabled by ``--quiet``)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=args.quiet, file=sys.stderr, dynamic_ncols=True,
                leave=True)


#: seconds a step of unknown length runs before :func:`working` shows it
PROGRESS_DELAY = 2.0


@contextmanager
def working(args: argparse.Namespace, desc: str, every: float = 1.0) -> Iterator[None]:
    """A step whose length is unknown beforehand (a fit, a file load): once it has run
    :data:`PROGRESS_DELAY` seconds, a tqdm line on stderr that shows the elapsed time, refreshed every
    ``every`` seconds from a thread while the step runs, and closed with the time taken (a shorter step
    prints nothing; ``--quiet``: nothing)."""
    import threading

    from tqdm import tqdm

    # tqdm never prints this line by itself (an infinite delay): the thread shows it once the step has
    # run PROGRESS_DELAY seconds, and the step's end closes it with its time and a newline
    line = tqdm(total=None, desc=desc, bar_format="{desc}: {elapsed}", disable=args.quiet, file=sys.stderr,
                dynamic_ncols=True, leave=True, delay=float("inf"))
    done, shown = threading.Event(), threading.Event()
    delay, start = PROGRESS_DELAY, time.perf_counter()

    def tick():
        while not done.wait(0.0 if delay <= 0 and not shown.is_set() else every):
            if not args.quiet and time.perf_counter() - start >= delay:
                line.refresh()
                shown.set()

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        if shown.is_set() or (not args.quiet and time.perf_counter() - start >= delay):
            line.refresh()
            line.fp.write("\n")
            line.fp.flush()
        line.close()


@contextmanager
def blame(default: object, **by_prefix: object) -> Iterator[None]:
    """Turn a library :class:`~ctjax.InputError` into a :class:`CLIError` naming a file.

    The library names the *argument* at fault at the start of its message (``"fine_train: ..."``);
    ``by_prefix`` maps such prefixes to the file that argument came from, else ``default``.
    """
    try:
        yield
    except InputError as e:
        message = str(e)
        where = next((f for p, f in by_prefix.items() if message.startswith(p)), default)
        raise CLIError(where, message) from e


def load(path: str):
    """A rig, any format of :mod:`ctjax._rigs.io`."""
    from .._rigs.io import load_rig

    return load_rig(path)


def _same_path(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b) or a.resolve() == b.resolve()
    except OSError:
        return False


def _check_rig_extension(path: Path) -> None:
    ext = path.suffix.lower()
    if ext in RIG_OUTPUTS or ext == "":
        return
    if ext == ".obj":
        raise CLIError(path, "a single .obj holds only a rest mesh, not shapes; write a .glb, a .npz or "
                             "an OBJ folder (a path without extension)")
    raise CLIError(path, f"unknown rig file extension {path.suffix!r}; ctjax writes {', '.join(RIG_OUTPUTS)} "
                         "files and OBJ folders (a path without extension)")


def check_output(path: str | Path, force: bool, inputs: Sequence[str | Path], *, rig: bool = False,
                 suffix: str | None = None) -> Path:
    """Refuse an output before any work is done: bad extension, missing parent folder, an existing
    output without ``--force``, or a path that is also an input (inputs are never modified)."""
    path = Path(path)
    if rig:
        _check_rig_extension(path)
    if suffix is not None and path.suffix.lower() != suffix:
        raise CLIError(path, f"expected a {suffix} file name")
    for inp in inputs:
        if _same_path(path, Path(inp)):
            raise CLIError(path, f"is also an input ({inp}); write the output elsewhere (inputs are never modified)")
    if not path.parent.is_dir():
        raise CLIError(path, f"parent folder {path.parent} does not exist")
    if path.exists() or path.is_symlink():
        if not force:
            raise CLIError(path, "already exists; pass --force to overwrite it")
        if path.is_dir():
            if not rig or path.suffix != "":
                raise CLIError(path, "is a folder; not replacing it")
            if not (path / "neutral.obj").is_file():
                raise CLIError(path, "is a folder without neutral.obj (not an OBJ rig folder); not replacing it")
    return path


def write_file(path: Path, data: bytes) -> Path:
    """:func:`ctjax._base.files.write_atomic`, with a failure as a :class:`CLIError` naming ``path``."""
    try:
        return write_atomic(path, data)
    except OSError as e:
        raise CLIError(path, f"cannot write ({e.strerror or e})") from None


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def sidecar_path(out: Path) -> Path:
    """``ctjax.json`` inside a folder output, ``<OUT>.ctjax.json`` next to a file output."""
    return out / SIDECAR_IN_FOLDER if out.suffix == "" else out.with_name(out.name + SIDECAR_SUFFIX)


def training_names(out: Path) -> list[str] | None:
    """The training names in the transfer sidecar of ``out``, where there is a readable one."""
    try:
        meta = json.loads(sidecar_path(Path(out)).read_text("utf-8"))
        return [str(n) for n in meta["training_names"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_topology(a, a_path: str, b, b_path: str, hint: str = "") -> None:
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


def rest_difference(a, b) -> tuple[float, int]:
    """The largest vertex distance between the rests of rigs ``a`` and ``b`` (same vertex count), and
    the vertex where it is."""
    diff = np.linalg.norm(np.asarray(a.rest, np.float64) - np.asarray(b.rest, np.float64), axis=1)
    v = int(np.argmax(diff)) if len(diff) else 0
    return (float(diff[v]) if len(diff) else 0.0), v


def chunked(fn: Callable[[np.ndarray], Any], data: np.ndarray, chunk: int, progress) -> list:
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
        results.append(tuple(None if r is None else r[:m] for r in res) if isinstance(res, tuple) else res[:m])
        progress.update(m)
    return results


def match_pair(args: argparse.Namespace, first, first_path: str, second, second_path: str, hint: str = ""):
    """Two rigs of one mesh matched (:mod:`ctjax._rigs.match`): welded jointly as whole rigs,
    restricted to the parts to work on (:func:`~ctjax._cli.parts.restrict_pair`), and ``second``
    put on ``first``'s topology (objects reordered, vertices renumbered, quads split as in
    ``first``). One line says how, where it was more than the same mesh.

    Returns:
        ``(whole_first, whole_second, first_part, second_part, index)``: the whole rigs (rebuilt on
        the joint weld: the output is written on the first; the second ``None`` where its vertices
        were renumbered or its objects reordered), the two restricted rigs with the same
        triangles, and ``index``, ``first_part``'s vertices in ``whole_first`` (``None``: all of them).

    Raises:
        CLIError: the rigs are not one mesh; the message names the objects that differ and their counts.
    """
    import dataclasses

    from .._rigs.match import joint_weld, match_rigs, mismatch_message, renumbered_joint_weld
    from .parts import restrict_pair

    welded = joint_weld(first, second)
    gained = (0, 0)
    if welded is not None:
        gained = (welded[0].n_vertices - first.n_vertices, welded[1].n_vertices - second.n_vertices)
        first, second = welded
    second_part, first_part, index = restrict_pair(args, second, second_path, first, first_path)
    match = match_rigs(first_part, second_part)
    if match is None and welded is None and index is not None:  # parts selected: weld the whole files jointly
        welded = renumbered_joint_weld(first, second)
        if welded is not None:
            gained = (welded[0].n_vertices - first.n_vertices, welded[1].n_vertices - second.n_vertices)
            first, second = welded
            quiet = argparse.Namespace(**{**vars(args), "quiet": True})  # the parts were said once
            second_part, first_part, index = restrict_pair(quiet, second, second_path, first, first_path)
            match = match_rigs(first_part, second_part)
    if match is None:
        raise CLIError(second_path, mismatch_message(first_part, first_path, second_part, second_path) + hint)
    if welded is not None:
        match = dataclasses.replace(match, welded=gained)
    if match.how != "same" or welded is not None:
        say(args, match.describe(first_path, second_path))
    whole_second = second if match.order is None and match.how != "reordered" else None
    return first if index is not None else match.first, whole_second, match.first, match.second, index


def load_pair(args: argparse.Namespace):
    """ROUGH_RIG and FINE_RIG, checked against each other; training names in FINE's order."""
    whole_rough, whole_fine = load(args.rough), load(args.fine)
    whole_rough, whole_fine, rough, fine, index = match_pair(args, whole_rough, args.rough, whole_fine, args.fine)
    args.whole = (whole_rough, whole_fine, index)  # what the output is written on (--parts)
    args.fine_names = set(fine.names)
    check_topology(rough, args.rough, fine, args.fine)
    diff = np.abs(fine.rest - rough.rest).max(axis=1)
    if diff.max() > REST_TOLERANCE:
        v = int(np.argmax(diff))
        raise CLIError(args.fine, f"rest differs from the rest of {args.rough} by up to {diff[v]:.3g} (vertex {v}); "
                                  f"the fine rig must have the same rest within {REST_TOLERANCE:g}")
    if len(fine) == 0:
        raise CLIError(args.fine, "has no shapes; it must hold the artist's sculpts of some shapes of "
                                  f"{args.rough} (same names)")
    unknown = [n for n in fine.names if n not in rough]
    if unknown:
        shown = ", ".join(unknown[:5]) + (", ..." if len(unknown) > 5 else "")
        raise CLIError(args.fine, f"{len(unknown)} shape(s) not in {args.rough}: {shown} (fine shapes are matched "
                                  "to rough shapes by name)")
    return rough, fine, list(fine.names)


def fit(args: argparse.Namespace, rough, fine, train: list[str], regions: Any):
    """:meth:`CharacterTransfer.fit` on the training shapes ``train`` of the pair, errors blamed on files
    (``args.method``: ``transfer --method``; the paper's where a command has none, e.g. ``segment``)."""
    from .._model.model import CharacterTransfer

    rough_train = np.stack([rough[n] for n in train])
    fine_train = np.stack([fine[n] for n in train])
    by_prefix = {"fine_train": args.fine, "rough_train": args.rough, "rest": args.rough}
    if isinstance(regions, np.ndarray):
        by_prefix["regions"] = args.regions
    with blame(args.fine, **by_prefix):
        return CharacterTransfer.fit(rough.rest, rough.triangles, rough_train, fine_train, regions=regions,
                                     levels=args.levels, lambdas=tuple(range(1, args.levels + 1)), names=train,
                                     gain=getattr(args, "gain", None), method=getattr(args, "method", "paper"))
