"""Execute every notebook in notebooks/ at its small size and check that it runs and plots."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ALL = sorted(NOTEBOOKS.glob("*.ipynb"))
each = pytest.mark.parametrize("notebook", ALL, ids=[p.stem for p in ALL])
# Executing a notebook costs a fresh kernel and its own compilations: 35-70 s for these three
# on 2 cores, a third of the default suite's time.  `make test-slow` runs them; the default
# suite runs the other notebooks (and checks every notebook's form above and below).
SLOW_TO_RUN = {"02_epm", "03_phase_diagrams", "05_stability_and_fitting"}
each_run = pytest.mark.parametrize(
    "notebook", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW_TO_RUN else p for p in ALL],
    ids=[p.stem for p in ALL])


def _parameter_cells(nb):
    return [c for c in nb.cells
            if c.cell_type == "code" and "parameters" in c.get("metadata", {}).get("tags", [])]


def test_notebooks_exist():
    assert {p.name for p in ALL} >= {"01_fluidity.ipynb", "02_epm.ipynb"}


@each
def test_notebook_is_committed_without_outputs(notebook):
    nb = nbformat.read(notebook, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None
    params = _parameter_cells(nb)
    assert len(params) == 1 and "SMALL" in params[0].source


@each_run
def test_notebook_runs_small(notebook):
    nb = nbformat.read(notebook, as_version=4)
    (params,) = _parameter_cells(nb)
    params.source += "\nSMALL = True  # injected by tests/test_notebook.py\n"
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}},
    )
    client.execute()  # raises CellExecutionError if any cell fails

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert images, "the notebook produced no figure"
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "SMALL=True" in text
