"""Every notebook in notebooks/ is committed with the outputs of its small size (SMALL = True),
and executes at that size and plots."""

import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ALL = sorted(NOTEBOOKS.glob("*.ipynb"))
each = pytest.mark.parametrize("notebook", ALL, ids=[p.stem for p in ALL])
# Executing a notebook costs a fresh kernel and its own compilations: 70-110 s for the first
# three on 2 cores, 30-40 s for SGR's, too much for the default suite.  `make test-slow` runs them;
# the default suite runs the fluidity notebook (and checks every notebook's form above and below).
SLOW_TO_RUN = {"02_epm", "03_phase_diagrams", "05_stability_and_fitting", "04_sgr"}
each_run = pytest.mark.parametrize(
    "notebook", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW_TO_RUN else p for p in ALL],
    ids=[p.stem for p in ALL])


def _parameter_cells(nb):
    return [c for c in nb.cells
            if c.cell_type == "code" and "parameters" in c.get("metadata", {}).get("tags", [])]


def test_notebooks_exist():
    assert {p.name for p in ALL} >= {"01_fluidity.ipynb", "02_epm.ipynb"}


@each
def test_notebook_is_committed_with_outputs(notebook):
    # committed as tools/run_notebooks.py (make notebooks) leaves it: run top to bottom
    # at the committed size, SMALL = True, so the outputs are what the committed code gives
    nb = nbformat.read(notebook, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), "not run top to bottom once"
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure in the outputs"
    assert not [c for c in code if "execution" in c.metadata], "timing metadata left in"
    params = _parameter_cells(nb)
    assert len(params) == 1
    sets = re.findall(r"^SMALL\s*=\s*(\w+)", params[0].source, re.M)
    assert sets and sets[-1] == "True", sets
    # the first markdown cell gives both run times and how to run the full size
    intro = next(c.source for c in nb.cells if c.cell_type == "markdown")
    assert re.search(r"about \d+ s on 2 cores", intro), "no small-size run time"
    assert re.search(r"(?:about|more than) \d+ min on 2 cores", intro), "no full-size run time"
    assert "`SMALL = False`" in intro and "make lab" in intro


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
