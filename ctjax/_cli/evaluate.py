"""``ctjax eval``: per-shape RMSE of a rig against the truth; held-out and all-shapes means.

Training shapes (those FINE_RIG held: reproduced exactly by construction) are read from the
transfer sidecar of OUT_RIG, or given with ``--train``; the held-out mean leaves them out. Rigs
whose rests differ by more than ``--rest-tolerance`` (relative to the size of OUT_RIG's rest) are
refused: their shapes would be compared in different places.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from .common import load, rest_difference, say, training_names
from .errors import CLIError


def run(args: argparse.Namespace) -> int:
    out, truth = load(args.out), load(args.truth)
    base = None if args.baseline is None else load(args.baseline)
    for rig, path in ((truth, args.truth), (base, args.baseline)):
        if rig is not None:
            _check_comparable(args, out, rig, path)
    names = _names(args, out, truth, base)
    train = _training(args, out)
    rows = {n: _row(out[n], truth[n], None if base is None else base[n], n in train) for n in names}
    summary = _summary(args, rows, train)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(_table(rows, summary, base is not None))
    return 0


def _check_comparable(args: argparse.Namespace, out, rig, path: str) -> None:
    """Same vertex count, and (unless ``--any-rest``) the same rest within the tolerance."""
    if rig.n_vertices != out.n_vertices:
        raise CLIError(path, f"has {rig.n_vertices} vertices but {args.out} has {out.n_vertices}: cannot compare")
    if args.any_rest:
        return
    size = float(np.linalg.norm(np.ptp(np.asarray(out.rest, np.float64), axis=0))) or 1.0
    diff, v = rest_difference(out, rig)
    if diff > args.rest_tolerance * size:
        raise CLIError(path, f"rest differs from the rest of {args.out} by up to {diff:.3g} (vertex {v}; "
                             f"{diff / size:.2g} of the mesh size {size:.3g}, tolerance {args.rest_tolerance:g}): "
                             "the shapes would be compared in different places (is it the same character?); "
                             "pass --any-rest to compare anyway")


def _names(args: argparse.Namespace, out, truth, base) -> list[str]:
    """``--names``, each checked in every rig, or the names all rigs have, in OUT_RIG's order."""
    if args.names:
        names = [n for chunk in args.names for n in chunk.split(",") if n]
        for rig, path in ((out, args.out), (truth, args.truth), (base, args.baseline)):
            missing = [] if rig is None else [n for n in names if n not in rig]
            if missing:
                raise CLIError(path, f"no shape named {', '.join(missing)}")
        return names
    names = [n for n in out.names if n in truth and (base is None or n in base)]
    if not names:
        raise CLIError(args.truth, f"no shape names in common with {args.out}"
                                   + (f" and {args.baseline}" if base is not None else ""))
    return names


def _training(args: argparse.Namespace, out) -> list[str]:
    """``--train`` (checked against OUT_RIG), else the sidecar's training names, else none (said so)."""
    if args.train is not None:
        train = [n for chunk in args.train for n in chunk.split(",") if n]
        missing = [n for n in train if n not in out]
        if missing:
            raise CLIError(args.out, f"--train: no shape named {', '.join(missing)}")
        return train
    train = training_names(Path(args.out))
    if train is None:
        say(args, f"no transfer sidecar next to {args.out} and no --train: training shapes unknown, so the "
                  "held-out mean is not shown (pass --train NAMES)")
        return []
    return train


def _rmse(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """RMSE over vertices of the vertex distance, and the largest distance."""
    d = np.sqrt(np.sum((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=-1))
    return float(np.sqrt(np.mean(d**2))), float(d.max())


def _row(shape, truth, base, training: bool) -> dict[str, Any]:
    rmse, worst = _rmse(shape, truth)
    row: dict[str, Any] = {"rmse": rmse, "max": worst, "training": training}
    if base is not None:
        row["baseline_rmse"] = _rmse(base, truth)[0]
    return row


def _mean(rows: list[dict], key: str) -> float | None:
    return float(np.mean([r[key] for r in rows])) if rows else None


def _summary(args: argparse.Namespace, rows: dict[str, dict], train: list[str]) -> dict[str, Any]:
    held = [r for r in rows.values() if not r["training"]]
    known = bool(train)
    summary = {
        "out": str(args.out), "truth": str(args.truth),
        "baseline": None if args.baseline is None else str(args.baseline),
        "training_names": train, "shapes": rows, "n_shapes": len(rows), "n_held_out": len(held) if known else None,
        "mean_rmse": _mean(list(rows.values()), "rmse"),
        "mean_rmse_held_out": _mean(held, "rmse") if known else None,
    }  # fmt: skip
    if args.baseline is not None:
        summary["mean_baseline_rmse"] = _mean(list(rows.values()), "baseline_rmse")
        summary["mean_baseline_rmse_held_out"] = _mean(held, "baseline_rmse") if known else None
    return summary


def _table(rows: dict[str, dict], summary: dict[str, Any], baseline: bool) -> str:
    held_label = f"mean, held-out ({summary['n_held_out']})"
    all_label = f"mean, all shapes ({summary['n_shapes']})"
    width = max(len(held_label), len(all_label), *(len(n) for n in rows))
    header = f"{'shape':<{width}}  {'RMSE':>12}  {'max error':>12}" + (f"  {'baseline RMSE':>13}" if baseline else "")
    lines = [header, "-" * len(header)]
    for n, r in rows.items():
        line = f"{n:<{width}}  {r['rmse']:12.6g}  {r['max']:12.6g}"
        line += f"  {r['baseline_rmse']:13.6g}" if baseline else ""
        lines.append(line + ("  (training)" if r["training"] else ""))
    lines.append("-" * len(header))

    def mean_line(label: str, value: float | None, base_value: float | None) -> str:
        cell = f"{value:12.6g}" if value is not None else f"{'-':>12}"
        line = f"{label:<{width}}  {cell}  {'':>12}"
        return line + (f"  {base_value:13.6g}" if baseline and base_value is not None else "")

    if summary["n_held_out"] is not None:
        lines.append(mean_line(held_label, summary["mean_rmse_held_out"], summary.get("mean_baseline_rmse_held_out")))
    lines.append(mean_line(all_label, summary["mean_rmse"], summary.get("mean_baseline_rmse")))
    if summary["n_held_out"] is not None and summary["n_held_out"] < summary["n_shapes"]:
        lines.append("(training): a training shape, one of the sculpts the transfer was fitted to; the held-out "
                     "mean leaves them out")
    return "\n".join(lines)
