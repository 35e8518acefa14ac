"""What the benchmark scripts share: where their tables go.

By default a script writes to ``benchmarks/out/`` (git-ignored), so that a run never rewrites the
committed tables; with ``--save`` it writes to ``benchmarks/results/`` (tracked), to update them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"
RESULTS = HERE / "results"


def add_save_option(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--save``: write to ``benchmarks/results/`` (tracked) instead of ``benchmarks/out/``."""
    parser.add_argument("--save", action="store_true",
                        help="write the results to benchmarks/results/ (tracked) instead of benchmarks/out/ "
                             "(git-ignored)")
    return parser


def output_dir(args: argparse.Namespace | bool) -> Path:
    """``benchmarks/results/`` with ``--save`` (``args.save`` or a bool), else ``benchmarks/out/``; created."""
    save = args if isinstance(args, bool) else bool(getattr(args, "save", False))
    path = RESULTS if save else OUT
    path.mkdir(parents=True, exist_ok=True)
    return path


class tee_to:  # noqa: N801 - used as a context manager, like open()
    """``with tee_to(path): ...``: what is printed still goes to stdout, and is also written to
    ``path`` at the end (for scripts whose table is their printed output)."""

    def __init__(self, path: Path):
        self.path, self.parts = Path(path), []

    def write(self, text: str) -> int:
        self.parts.append(text)
        return self.stdout.write(text)

    def flush(self) -> None:
        self.stdout.flush()

    def __enter__(self):
        import sys

        self.stdout, sys.stdout = sys.stdout, self
        return self

    def __exit__(self, *exc) -> None:
        import sys

        sys.stdout = self.stdout
        self.path.write_text("".join(self.parts))
        print(f"wrote {self.path}")
