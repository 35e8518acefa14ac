"""The public API: every name in ``ctjax.__all__`` resolves to the object its floor module defines,
the static import list (for type checkers) names the same set, and ``import ctjax`` alone is light."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import ctjax

INIT = Path(ctjax.__file__)


def test_every_public_name_resolves_to_its_module_object():
    for name in ctjax.__all__:
        value = getattr(ctjax, name)
        if name == "__version__":
            continue
        module = importlib.import_module("ctjax." + ctjax._WHERE[name])
        assert value is getattr(module, name), name
    assert set(ctjax.__all__) == set(ctjax._WHERE) | {"__version__"}
    assert len(ctjax.__all__) == len(set(ctjax.__all__))  # no name twice


def test_static_imports_match_all():
    """The ``TYPE_CHECKING`` block imports exactly the lazy names, each from the module it is loaded from."""
    tree = ast.parse(INIT.read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If)
                 and "TYPE_CHECKING" in (getattr(n.test, "id", ""), getattr(n.test, "attr", "")))
    static = {a.asname or a.name: node.module for node in block.body for a in node.names}
    assert static == ctjax._WHERE


def test_dir_and_unknown_names():
    """``dir(ctjax)`` is the public API: every public name, and none of the module's own machinery."""
    assert set(ctjax.__all__) <= set(dir(ctjax))
    assert not {"TYPE_CHECKING", "annotations", "importlib", "_importlib", "_typing"} & set(dir(ctjax))
    with pytest.raises(AttributeError, match="no attribute 'transfer'"):
        ctjax.transfer


def test_import_alone_does_not_import_jax():
    code = "import sys, ctjax; print([m for m in ('jax', 'numpy', 'matplotlib') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=INIT.parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_notebooks_use_only_public_names():
    nbformat = pytest.importorskip("nbformat")
    for path in sorted((INIT.parents[1] / "notebooks").glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            assert "ctjax._" not in cell.source and "from ctjax import _" not in cell.source, (path.name, cell.source)
