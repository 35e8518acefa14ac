"""``ctjax segment``: fit the automatic segmentation as ``ctjax transfer`` would, and draw it."""

from __future__ import annotations

import argparse

import numpy as np

from .common import check_output, fit, load_pair, npy_bytes, say, write_file
from .errors import CLIError


def run(args: argparse.Namespace) -> int:
    from .._base.render import render_regions

    inputs = [args.rough, args.fine]
    png = check_output(args.out, args.force, inputs, suffix=".png")
    save = None if args.save is None else check_output(args.save, args.force, inputs, suffix=".npy")
    if args.levels < 1:
        raise CLIError("--levels", f"segment needs at least one level, got {args.levels}")
    rough, fine, train = load_pair(args)
    say(args, f"segmenting on {len(train)} training shape(s) from {args.fine}, {args.levels} level(s)")
    model = fit(args, rough, fine, train, None)
    levels = [np.asarray(r) for r in np.asarray(model.region_levels)]
    render_regions(png, rough.rest, model.triangles, levels)
    if save is not None:
        write_file(save, npy_bytes(np.asarray(model.regions, np.int32)))
    counts = ", ".join(f"level {i + 1}: {len(np.unique(r))}" for i, r in enumerate(levels))
    say(args, f"wrote {png} ({counts} regions)" + (f" and {save}" if save is not None else ""))
    return 0
