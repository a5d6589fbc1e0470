"""Every notebook in notebooks/ executes without error in quick mode (PMINT_QUICK=1: tiny
budgets), so that none can silently rot."""
import pathlib

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_mode(path, tmp_path, monkeypatch):
    nbclient = pytest.importorskip(
        "nbclient", reason="nbclient not installed (pip install -e '.[test]')")
    nbformat = pytest.importorskip("nbformat", reason="nbformat not installed")
    pytest.importorskip("ipykernel", reason="ipykernel not installed (the notebooks' kernel)")
    # The kernel inherits the environment: quick budgets, figures under tmp_path.
    monkeypatch.setenv("PMINT_QUICK", "1")
    monkeypatch.setenv("PMINT_NOTEBOOK_OUT", str(tmp_path))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()      # raises CellExecutionError, with the cell and traceback, on failure
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert "quick mode" in text
    assert list(tmp_path.rglob("grid.png")), "the notebook wrote no image grid"
