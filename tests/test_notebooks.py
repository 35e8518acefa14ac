"""The notebooks: each runs top to bottom through ``notebooks/run.py`` (the script that writes them
executed), and the committed ones carry their outputs (figures included) and no error."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
PATHS = sorted(NOTEBOOKS.glob("*.ipynb"))


def _runner():
    spec = importlib.util.spec_from_file_location("notebooks_run", NOTEBOOKS / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def outputs(nb: dict) -> list[dict]:
    return [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])]


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.name)
def test_committed_notebook_is_executed_with_figures(path):
    """What a reader sees on the web: every code cell ran (in order), at least one figure, no error."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    counts = [c.get("execution_count") for c in code]
    assert all(isinstance(n, int) for n in counts) and counts == sorted(counts), (path.name, counts)
    assert not [o for o in outputs(nb) if o["output_type"] == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs(nb)), f"{path.name}: no figure in its outputs"


@pytest.mark.slow
@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.name)
def test_notebook_runs(path):
    pytest.importorskip("nbclient")
    nb = _runner().execute(path)  # raises on the first failing cell; writes nothing
    assert not [o for o in outputs(nb) if o["output_type"] == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs(nb))
