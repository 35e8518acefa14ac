"""How long ``ctjax`` takes to answer ``--help``, each sub-command's ``--help`` and an argument error.

Each case runs in a fresh process (``python -c``), ``--repeat`` times; the table shows the median
wall time and whether JAX or NumPy were imported. Two ways of starting:

- ``package``: ``from ctjax._cli.main import main`` as the ``ctjax`` script does (it runs
  ``ctjax/__init__.py``, which imports JAX unless the package's imports are lazy);
- ``cli alone``: the same with ``ctjax/__init__.py`` skipped (an empty package module), to time the
  command line's own imports.

Usage: ``python benchmarks/cli_latency.py [--repeat 3] [--save]``: the table is printed and written
to ``benchmarks/out/cli_latency.md`` (``benchmarks/results/`` with ``--save``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_save_option, output_dir

ROOT = Path(__file__).resolve().parents[1]
CASES = [
    ("ctjax --help", ["--help"]),
    ("ctjax dt --help", ["dt", "--help"]),
    ("ctjax transfer --help", ["transfer", "--help"]),
    ("ctjax segment --help", ["segment", "--help"]),
    ("ctjax eval --help", ["eval", "--help"]),
    ("ctjax demo --help", ["demo", "--help"]),
    ("ctjax dt a b (no -o)", ["dt", "a", "b"]),
    ("ctjax transfer --chunk 0", ["transfer", "--chunk", "0"]),
    ("ctjax (no command)", []),
]
_SCRIPT = """
import sys, types
if {alone}:
    pkg = types.ModuleType("ctjax"); pkg.__path__ = [{pkg!r}]; sys.modules["ctjax"] = pkg
from ctjax._cli.main import main
code = main({argv!r})
print("\\n@@" + repr(("jax" in sys.modules, "numpy" in sys.modules)), file=sys.stderr)
sys.exit(code)
"""


def time_case(argv: list[str], alone: bool, repeat: int) -> tuple[float, int, bool, bool]:
    """Median wall seconds over ``repeat`` fresh processes, the exit code, JAX and NumPy imported."""
    script = _SCRIPT.format(alone=alone, pkg=str(ROOT / "ctjax"), argv=argv)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=False)
        times.append(time.perf_counter() - t)
    jax, np = eval(res.stderr.rsplit("@@", 1)[1].strip())
    return statistics.median(times), res.returncode, jax, np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="processes per case (default: 3)")
    add_save_option(ap)
    args = ap.parse_args()
    rows = []
    for label, argv in CASES:
        for mode, alone in (("package", False), ("cli alone", True)):
            s, rc, jax, np = time_case(argv, alone, args.repeat)
            rows.append({"case": label, "start": mode, "seconds": round(s, 3), "exit": rc, "jax": jax, "numpy": np})
    lines = [f"# ctjax command-line latency (median of {args.repeat} processes; python {sys.version.split()[0]})", "",
             "| case | start | seconds | exit | JAX imported | NumPy imported | ≤ 1 s |",
             "|---|---|---:|---:|---|---|---|"]
    yn = {True: "yes", False: "no"}
    lines += [f"| `{r['case']}` | {r['start']} | {r['seconds']:.2f} | {r['exit']} | {yn[r['jax']]} | "
              f"{yn[r['numpy']]} | "
              f"{yn[r['seconds'] <= 1.0]} |" for r in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    out = output_dir(args)
    (out / "cli_latency.md").write_text(text)
    (out / "cli_latency.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {out / 'cli_latency.md'} and cli_latency.json")


if __name__ == "__main__":
    main()
