"""The notebooks: the committed ones carry their outputs, figures included, no error, and the
fingerprint of the code they were executed from (``notebooks/run.py`` writes it), which must be the
code they hold now: a cell edited after its notebook ran fails here until the notebook is executed
again.

Notebook 01 also runs top to bottom here, through ``notebooks/run.py``, on the procedural demo data
(on the ICT scenario it would repeat ``test_reference.py``), and a check cell appended to it asserts
its results. Notebooks 02 (gradients against finite differences: ``test_grad.py`` checks the same at
tighter tolerances) and 03 (estimators trained on the ICT scenarios) are executed by
``python notebooks/run.py NAME.ipynb`` whenever they are written (``--check``: execute, write nothing),
not by the suite."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
PATHS = sorted(NOTEBOOKS.glob("*.ipynb"))
RUN_HERE = [p for p in PATHS if p.name.startswith("01_")]  # the cheap one, on the demo data

# notebook 01 picks the ICT scenario when it is there; the suite gives it the demo data instead
SCENARIO_BRANCH = "if SCENARIO.exists():"
QUICKSTART_CHECKS = """
# appended by tests/test_notebooks.py
assert data_name.startswith("procedural demo")
assert np.abs(dt - data["rough_test"]).max() < 1e-9  # the demo's rough shapes are this DT
assert model.n_regions == 16 and model_one.n_regions == 1
assert info.coefficients.shape == (len(rough), 16, model.n_examples)
assert list(names[trained]) == ["single:jawOpen"] and held.sum() == len(names) - 1
assert rows["CT, 16 automatic regions"][held].mean() < rows["DT (rough input)"][held].mean()
assert rows["ctjax default"][held].mean() < rows["DT (rough input)"][held].mean()
assert max(gaps) < 1e-9  # each model equals its method's pure form
assert not set(shown) & set(np.flatnonzero(trained))  # the error maps show held-out tests only
assert png.exists() and png.stat().st_size > 5000
"""


def _runner():
    spec = importlib.util.spec_from_file_location("notebooks_run", NOTEBOOKS / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _prepared(path: Path):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "code" and SCENARIO_BRANCH in c.source)
    first.source = first.source.replace(SCENARIO_BRANCH, "if False:  # " + SCENARIO_BRANCH, 1)
    if path.name.startswith("01_"):
        nb.cells.append(nbformat.v4.new_code_cell(QUICKSTART_CHECKS))
    return nb


def outputs(nb) -> list:
    return [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])]


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.name)
def test_committed_notebook_is_executed_with_figures(path):
    """What a reader sees on the web: every code cell ran, in order, at least one figure, no error, and
    the outputs came from the code the notebook holds."""
    nb = json.loads(path.read_text(encoding="utf-8"))
    counts = [c.get("execution_count") for c in nb["cells"] if c["cell_type"] == "code"]
    assert all(isinstance(n, int) for n in counts) and counts == sorted(counts), (path.name, counts)
    assert not [o for o in outputs(nb) if o["output_type"] == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs(nb)), f"{path.name}: no figure in its outputs"
    recorded = nb["metadata"].get("ctjax", {}).get("code_sha256")
    assert recorded == _runner().code_fingerprint(nb), (
        f"{path.name}: its code is not what its outputs came from: run python notebooks/run.py {path.name}")


def test_fingerprint_follows_the_code():
    nb = json.loads(PATHS[0].read_text(encoding="utf-8"))
    fp = _runner().code_fingerprint
    before = fp(nb)
    code = next(c for c in nb["cells"] if c["cell_type"] == "code")
    code["source"] = "".join(code["source"]) + "\n# edited"
    edited = fp(nb)
    assert edited != before
    nb["cells"].append({"cell_type": "markdown", "metadata": {}, "source": "prose"})
    code["outputs"] = []
    assert fp(nb) == edited  # prose and outputs are not the code


@pytest.mark.slow
@pytest.mark.parametrize("path", RUN_HERE, ids=lambda p: p.name)
def test_notebook_runs(path):
    pytest.importorskip("nbclient")
    nb = _runner().execute(_prepared(path))  # raises on the first failing cell; writes nothing
    errors = [o for o in outputs(nb) if o["output_type"] == "error"]
    assert not errors, [e.get("evalue") for e in errors]
    assert any("image/png" in o.get("data", {}) for o in outputs(nb))
