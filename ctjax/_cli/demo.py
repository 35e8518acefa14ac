"""``ctjax demo``: the whole workflow on generated faces, into a fresh folder unless ``-o`` names one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import PROG

DEFAULT_OUT = "ctjax-demo"


def fresh_folder(base: str = DEFAULT_OUT, where: Path = Path()) -> Path:
    """``base`` if it is missing or an empty folder, else the first free ``base-2``, ``base-3``, ..."""
    for i in range(1, 10_000):
        path = where / (base if i == 1 else f"{base}-{i}")
        if not path.exists() and not path.is_symlink() or path.is_dir() and not any(path.iterdir()):
            return path
    raise FileExistsError(f"{where / base}: no free folder name up to {base}-9999; pass -o DIR")


def run(args: argparse.Namespace) -> int:
    try:
        from .._demo.demo import run_demo
    except ModuleNotFoundError as e:
        if e.name != "ctjax._demo":
            raise
        print(f"{PROG}: error: the demo is not part of this installation (no ctjax/_demo/)", file=sys.stderr)
        return 1
    if args.out is not None:
        out = Path(args.out)
    elif args.force:
        out = Path(DEFAULT_OUT)  # --force without -o: the default folder, the demo's own files replaced
    else:
        out = fresh_folder()
    rc = run_demo(out=out, force=args.force, quiet=args.quiet)
    return rc if isinstance(rc, int) else 0
