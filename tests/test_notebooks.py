"""Every notebook in notebooks/ is its build script's output, compiles, and executes without error
(nbclient, the current interpreter's kernel)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import nbformat
import pytest
from IPython.core.inputtransformer2 import TransformerManager
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    names = {p.name for p in NOTEBOOKS}
    assert {"estimators.ipynb", "controllers.ipynb"} <= names


def _build_script():
    spec = importlib.util.spec_from_file_location("build_notebooks", ROOT / "notebooks" / "build_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_its_build_script_output_and_its_code_compiles(path: Path):
    """The quick check of the notebooks; executing them is the slow one below."""
    nb = nbformat.read(path, as_version=4)
    cells = getattr(_build_script(), path.stem.upper())  # estimators.ipynb: ESTIMATORS
    assert [(c.cell_type, c.source) for c in nb.cells] == [(c.cell_type, c.source) for c in cells]
    to_python = TransformerManager().transform_cell  # IPython magics become plain calls
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            compile(to_python(cell.source), f"{path.name}, cell {i}", "exec")


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the kernel imports this checkout's packages
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, f"{path.name} shows no plot"
