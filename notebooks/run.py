"""Execute the notebooks top to bottom in a fresh kernel, and write them back with their outputs.

    python notebooks/run.py                      # every notebook, executed and written in place
    python notebooks/run.py 02_gradients.ipynb   # one
    python notebooks/run.py --check              # execute, write nothing (what tests/test_notebooks.py does)

Each notebook runs from the ``notebooks/`` folder with this repository first on ``PYTHONPATH``, a
timeout per cell, and fails on the first cell that raises. The written notebook keeps its outputs
(tables, figures) so that it reads on the web, without the per-cell execution timestamps (smaller
diffs). It is written atomically, and only when every cell ran.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TIMEOUT_S = 600  # per cell; each notebook takes 1-2 minutes on 2 cores


def notebooks() -> list[Path]:
    return sorted(HERE.glob("*.ipynb"))


def code_fingerprint(nb) -> str:
    """SHA-256 of the notebook's code cells' sources, in order: what an executed notebook's outputs
    came from (``execute`` records it in ``metadata.ctjax.code_sha256``)."""
    cells = [c["source"] if isinstance(c["source"], str) else "".join(c["source"])
             for c in nb["cells"] if c["cell_type"] == "code"]
    return hashlib.sha256(json.dumps(cells).encode("utf-8")).hexdigest()


def execute(notebook, timeout: int = TIMEOUT_S):
    """Run a notebook (a path, or an ``nbformat.NotebookNode``, changed in place) in a fresh ``python3``
    kernel from the ``notebooks/`` folder; return the executed notebook, its code's fingerprint in its
    metadata. Raises
    ``nbclient.exceptions.CellExecutionError`` on a failing cell."""
    import nbclient
    import nbformat

    nb = nbformat.read(notebook, as_version=4) if isinstance(notebook, (str, Path)) else notebook
    env_path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    os.environ["PYTHONPATH"] = env_path  # the kernel inherits it: this checkout's ctjax, not an installed one
    client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": str(HERE)}})
    client.execute()
    for cell in nb.cells:
        cell.get("metadata", {}).pop("execution", None)
    nb.metadata["ctjax"] = {"code_sha256": code_fingerprint(nb)}
    return nb


def write(nb, path: Path) -> None:
    """Write ``nb`` to ``path`` atomically (a temporary sibling, then ``os.replace``), mode 0666 & ~umask."""
    import nbformat

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            mask = os.umask(0)
            os.umask(mask)
            os.fchmod(f.fileno(), 0o666 & ~mask)
            nbformat.write(nb, f)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="notebook file names in notebooks/ (default: all)")
    ap.add_argument("--check", action="store_true", help="execute only; write nothing")
    ap.add_argument("--timeout", type=int, default=TIMEOUT_S, help=f"seconds per cell (default {TIMEOUT_S})")
    args = ap.parse_args(argv)
    paths = [HERE / n for n in args.names] if args.names else notebooks()
    for path in paths:
        t = time.perf_counter()
        nb = execute(path, args.timeout)
        if not args.check:
            write(nb, path)
        print(f"{path.name}: ran in {time.perf_counter() - t:.0f} s" + ("" if args.check else ", written"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
