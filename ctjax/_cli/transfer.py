"""``ctjax transfer``: Character Transfer of one rig pair, or of many (``--manifest``).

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
(the coefficient box ``[lo, hi]``), ``gain``, ``method`` (``fit``'s: ``"ctjax"`` or ``"paper"``),
``coefficients_mode``, ``estimator``,
``coefficients`` (shape name → R×M nested list: row r is the region, column m the training shape
``training_names[m]``), ``solver`` (the one used) and ``solver_requested``, ``chunk`` (shapes per
solve), ``timings_s`` (``load``, ``fit``, ``transfer``, ``write``, ``total``, in seconds).
``ctjax eval`` reads ``training_names`` to tell training shapes from held-out ones.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import (
    bar,
    blame,
    check_output,
    chunked,
    fit,
    load_pair,
    npy_bytes,
    say,
    sidecar_path,
    working,
    write_file,
)
from .errors import PROG, CLIError

_MANIFEST_KEYS = ("rough", "fine", "out", "regions")


def run(args: argparse.Namespace) -> int:
    if args.manifest is not None:
        return _run_manifest(args)
    if args.process_index is not None or args.process_count is not None or args.distributed:
        raise CLIError("transfer", "--process-index, --process-count and --distributed go with --manifest")
    missing = [name for name, v in (("ROUGH_RIG", args.rough), ("--fine", args.fine), ("-o/--out", args.out))
               if v is None]
    if missing:
        raise CLIError("transfer", f"the following arguments are required: {', '.join(missing)} "
                                   "(or --manifest FILE.json for many rigs)")
    return transfer_one(args)


def transfer_one(args: argparse.Namespace) -> int:
    """One pair: fit on FINE_RIG's shapes, sculpt every other shape of ROUGH_RIG, write the rig and sidecar."""
    t = {"start": time.perf_counter()}
    out, sidecar, save_regions = _check_outputs(args)
    regions = _regions_argument(args.regions)
    from .._solve.solve import resolve_solver

    solver = resolve_solver(args.solver)
    with working(args, "loading the rigs"):
        rough, fine, train = load_pair(args)
    sculpt = [n for n in rough.names if n not in fine]
    if not sculpt:
        raise CLIError(args.fine, f"has a sculpt for every one of the {len(rough.names)} shape(s) of {args.rough}: "
                                  "nothing is left to sculpt (the rig you want is this one)")
    if isinstance(regions, np.ndarray) and regions.shape != (len(rough.triangles),):
        raise CLIError(args.regions, f"regions: {regions.shape[0]} region ids, but {args.rough} has "
                                     f"{len(rough.triangles)} triangles (one id per triangle needed)")
    t["load"] = time.perf_counter()
    model = _fit_model(args, rough, fine, train, regions)
    t["fit"] = time.perf_counter()
    say(args, f"{model.n_regions} region(s); sculpting {len(sculpt)} shape(s) (solver {solver})")
    shapes, coefficients = _sculpt(args, model, rough, sculpt, solver)
    shapes.update({n: np.asarray(fine[n]) for n in train})
    t["transfer"] = time.perf_counter()
    with working(args, f"writing {out}"):
        regions_entry = _write_rig(args, rough, shapes, model, out, save_regions, regions)
    t["write"] = time.perf_counter()
    meta = _sidecar(args, out, rough, model, train, sculpt, regions, regions_entry, coefficients, solver, t)
    write_file(sidecar, _sidecar_json(meta).encode("utf-8"))
    say(args, f"wrote {out} ({len(train)} shape(s) kept from {args.fine}, {len(sculpt)} sculpted) and {sidecar}")
    return 0


def _check_outputs(args: argparse.Namespace) -> tuple[Path, Path, Path | None]:
    """The rig, its sidecar and ``--save-regions``, refused before any work where they must not be written."""
    inputs = [args.rough, args.fine] + ([args.regions] if args.regions not in ("auto", "single") else [])
    out = check_output(args.out, args.force, inputs, rig=True)
    sidecar = sidecar_path(out)
    if out.suffix != "" and not args.force and (sidecar.exists() or sidecar.is_symlink()):
        raise CLIError(sidecar, "already exists; pass --force to overwrite it")
    save_regions = None
    if args.save_regions is not None:
        save_regions = check_output(args.save_regions, args.force, inputs, suffix=".npy")
    return out, sidecar, save_regions


def _regions_argument(text: str) -> Any:
    """``--regions``: ``auto`` (None to the library), ``single``, or the ids read from a ``.npy``."""
    if text == "auto":
        return None
    if text == "single":
        return "single"
    p = Path(text)
    if p.suffix.lower() != ".npy":
        raise CLIError(p, "--regions expects 'auto', 'single' or a .npy file of one region id per triangle")
    from .._base.files import FileRuleError, npy_array
    from .._rigs.reading import policy

    try:  # a regular file, its header checked before the array is read (docs/files-from-others.md)
        reg = npy_array(p, limit=policy().max_bytes)
    except FileNotFoundError:
        raise CLIError(p, "no such file") from None
    except FileRuleError as e:
        raise CLIError(p, str(e)) from None
    except (OSError, ValueError) as e:
        raise CLIError(p, f"cannot read as a .npy array ({e})") from None
    if reg.ndim != 1 or reg.dtype.kind not in "iu":
        raise CLIError(p, f"expected a 1-D integer array (one region id per triangle), got shape {reg.shape}, "
                          f"dtype {reg.dtype}")
    return reg


def _fit_model(args: argparse.Namespace, rough, fine, train: list[str], regions: Any):
    """The fitted model, with the learned amplitude and coefficient estimator where asked for."""
    if (args.coefficients == "learned" or args.gain == "learned") and len(train) < 2:
        raise CLIError(args.fine, f"--gain learned and --coefficients learned learn from held-out training shapes: "
                                  f"they need at least 2, {args.fine} has {len(train)}")
    if args.gain is not None and args.method != "paper":
        raise CLIError("transfer", "--gain goes with --method paper (--method ctjax, the default, learns its own "
                                   "displacement map)")
    say(args, f"fitting on {len(train)} training shape(s) from {args.fine}: {', '.join(train)}")
    what = ("learning the default method's displacement map on held-out training shapes"
            if args.method == "ctjax" and len(train) > 1 else "fitting the paper's method")
    with working(args, what):
        model = fit(args, rough, fine, train, regions)
    if model.gain is not None:
        say(args, f"amplitude: gain {float(np.min(model.gain)):.3f} to {float(np.max(model.gain)):.3f} "
                  f"(shrink {model.gain_shrink:.3g}{', learned' if args.gain == 'learned' else ''})")
    if args.coefficients == "learned":
        with working(args, "learning the coefficient estimator on held-out training shapes"), blame(args.fine):
            model = model.learn_estimator()
    return model


def _sculpt(args: argparse.Namespace, model, rough, sculpt: list[str], solver: str) -> tuple[dict, dict]:
    """The shapes ``sculpt`` of ``rough`` transferred in chunks: ``({name: (V, 3)}, {name: R x M list})``."""
    if not sculpt:
        return {}, {}

    def one(rough_inputs):
        with blame(args.rough):
            out_k, info = model.transfer(rough_inputs, solver=solver, coefficients=args.coefficients,
                                         return_info=True)
        risk = getattr(info, "risk", None)
        return np.asarray(out_k), np.asarray(info.coefficients), None if risk is None else np.asarray(risk)

    with bar(args, len(sculpt), "transfer") as progress:
        parts = chunked(one, np.stack([rough[n] for n in sculpt]), args.chunk, progress)
    made = np.concatenate([p[0] for p in parts])
    coef = np.concatenate([p[1] for p in parts])
    if parts and parts[0][2] is not None:
        _say_risk(args, sculpt, np.concatenate([np.reshape(p[2], -1) for p in parts]))
    return {n: made[i] for i, n in enumerate(sculpt)}, {n: coef[i].tolist() for i, n in enumerate(sculpt)}


#: ``ctjax transfer`` names the riskiest tenth of the sculpted shapes (at least one), among those whose
#: motion the training pairs leave at least this share of unexplained
RISK_SHOWN = 0.1
RISK_MIN = 0.05


def _say_risk(args: argparse.Namespace, names: list[str], risk: np.ndarray) -> None:
    """The shapes an artist should check first: the riskiest tenth, each with the share of its motion
    the training pairs do not show (where the default method keeps the rough shape's motion)."""
    order = [i for i in np.argsort(-risk, kind="stable") if risk[i] >= RISK_MIN]
    top = order[:max(1, int(np.ceil(RISK_SHOWN * len(names))))]
    if top:
        listed = ", ".join(f"{names[i]} ({risk[i]:.0%})" for i in top)
        say(args, f"check first ({len(top)} of {len(names)}; share of the motion the training shapes do not show, "
                  f"kept as in the rough shape): {listed}")


def _write_rig(args: argparse.Namespace, rough, shapes: dict, model, out: Path, save_regions: Path | None,
               regions: Any) -> Any:
    """Write the rig (ROUGH_RIG's names and order) and ``--save-regions``; return the sidecar's ``regions``."""
    from .._rigs.io import save_rig
    from .parts import expand_transfer

    stacked = np.stack([shapes[n] for n in rough.names])
    whole_rough, whole_fine, index = args.whole  # load_pair: the whole rigs, and where --parts puts the result
    train = [n for n in rough.names if n in args.fine_names]
    save_rig(expand_transfer(whole_rough, whole_fine, index, list(rough.names), stacked, train), out, force=args.force)
    reg = np.asarray(model.regions, np.int32)
    if save_regions is not None:
        write_file(save_regions, npy_bytes(reg))
        return str(save_regions.resolve())
    if isinstance(regions, np.ndarray):
        return str(Path(args.regions).resolve())
    return reg.tolist()


def _sidecar(args, out, rough, model, train, sculpt, regions, regions_entry, coefficients, solver, t) -> dict:
    """The sidecar's content (see the module docstring)."""
    from .._base.version import __version__

    return {
        "sidecar_version": 1,
        "ctjax_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": [PROG] + list(args.argv),
        "inputs": {"rough": str(args.rough), "fine": str(args.fine)},
        "output": str(out),
        "n_vertices": int(rough.n_vertices),
        "parts": list(rough.parts),
        "n_triangles": len(rough.triangles),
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
        "method": model.method,
        "coefficients_mode": model.default_coefficients(args.coefficients),
        "estimator": None if model.estimator is None else {
            "ridge": float(model.estimator.ridge), "prior": float(model.estimator.prior(model.bounds)),
            "smoothing": float(model.estimator.smoothing), "confidence_power": float(model.estimator.confidence_power)},
        "coefficients": coefficients,
        "solver": solver,
        "solver_requested": args.solver,
        "chunk": int(args.chunk),
        "timings_s": {"load": t["load"] - t["start"], "fit": t["fit"] - t["load"], "transfer": t["transfer"] - t["fit"],
                      "write": t["write"] - t["transfer"], "total": t["write"] - t["start"]},
    }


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


# --------------------------------------------------------------------------------------------
# --manifest: many rigs in one process


def _run_manifest(args: argparse.Namespace) -> int:
    given = [name for name, v in (("ROUGH_RIG", args.rough), ("--fine", args.fine), ("-o/--out", args.out),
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
    say(args, f"{args.manifest}: {len(entries)} rig(s); process {index} of {count} transfers {len(mine)} "
              "(entries i with i mod count = index)")
    with bar(args, len(mine), "rigs", unit="rig") as progress:
        for entry in mine:
            one = argparse.Namespace(**vars(args))
            one.rough, one.fine, one.out, one.regions = entry["rough"], entry["fine"], entry["out"], entry["regions"]
            one.quiet = True  # one bar for the manifest; compiled code is reused across rigs of equal shapes
            progress.set_postfix_str(Path(entry["out"]).name)
            transfer_one(one)
            progress.update(1)
    say(args, f"wrote {len(mine)} rig(s) from {args.manifest}")
    return 0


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
    entries, outs = [], {}
    for i, e in enumerate(data):
        entry = _manifest_entry(mpath, i, e, default_regions)
        key = str(Path(entry["out"]).resolve())
        if key in outs:
            raise CLIError(mpath, f"entries {outs[key]} and {i} write the same output {entry['out']}")
        outs[key] = i
        entries.append(entry)
    return entries


def _manifest_entry(mpath: Path, i: int, e: Any, default_regions: str) -> dict[str, str]:
    """Entry ``i`` of the manifest, checked, its paths resolved against the manifest's folder."""
    if not isinstance(e, dict):
        raise CLIError(mpath, f"entry {i}: expected an object with keys rough, fine, out, got {type(e).__name__}")
    unknown = sorted(set(e) - set(_MANIFEST_KEYS))
    missing = [k for k in _MANIFEST_KEYS[:3] if not isinstance(e.get(k), str) or not e.get(k)]
    if unknown or missing:
        what = "; ".join(([f"missing or empty {', '.join(missing)}"] if missing else [])
                         + ([f"unknown key(s) {', '.join(unknown)}"] if unknown else []))
        raise CLIError(mpath, f"entry {i}: {what} (keys: rough, fine, out and optionally regions)")
    regions = e.get("regions", default_regions)
    if not isinstance(regions, str):
        raise CLIError(mpath, f"entry {i}: regions must be 'auto', 'single' or a .npy path")

    def resolve(p: str) -> str:
        return p if Path(p).is_absolute() else str(mpath.parent / p)

    return {"rough": resolve(e["rough"]), "fine": resolve(e["fine"]), "out": resolve(e["out"]),
            "regions": regions if regions in ("auto", "single") else resolve(regions)}
