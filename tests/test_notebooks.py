"""Every notebook in notebooks/ runs top to bottom (executed in a fresh kernel with nbclient, from the
notebooks folder, with a timeout): a notebook that raises or hangs fails the suite.

Notebook 01 runs on the procedural demo data here (on the ICT scenario it would repeat
``test_reference.py``), and a check cell appended to it asserts its results."""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
TIMEOUT_S = 600  # per cell; each notebook is meant to take under 3 minutes on 2 cores

# notebook 01 picks the ICT scenario when it is there; the suite gives it the demo data instead
QUICKSTART_SCENARIO = "if SCENARIO.exists():"
QUICKSTART_CHECKS = """
# appended by tests/test_notebooks.py
assert data_name.startswith("procedural demo")
assert np.abs(dt - data["rough_test"]).max() < 1e-9  # the demo's rough shapes are this DT
assert model.n_regions == 16 and model_one.n_regions == 1
assert info.coefficients.shape == (len(rough), 16, model.n_examples)
assert rows["CT, 16 automatic regions"].mean() < rows["DT (rough input)"].mean()
assert png.exists() and png.stat().st_size > 5000
"""


def _prepared(path: Path):
    nb = nbformat.read(path, as_version=4)
    if path.name.startswith("01_"):
        first = next(c for c in nb.cells if c.cell_type == "code" and QUICKSTART_SCENARIO in c.source)
        first.source = first.source.replace(QUICKSTART_SCENARIO, "if False:  # " + QUICKSTART_SCENARIO)
        nb.cells.append(nbformat.v4.new_code_cell(QUICKSTART_CHECKS))
    return nb


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_runs(path):
    nb = _prepared(path)
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, [e.get("evalue") for e in errors]
