"""Execute the notebooks in notebooks/ and save each one in place with its outputs.

Each notebook runs top to bottom in a fresh ``python3`` kernel, in the folder notebooks/
(as Jupyter runs it), at the parameters it is committed with (``SMALL = True``: the size the
test suite runs), with a limit of 900 s a cell.  The executed notebook is written back with
its outputs, figures included, so that it reads in JupyterLab or on GitHub without running.

What would change from run to run or name this machine is kept out: cells' timing
metadata ("execution") are removed, consecutive stream outputs of a cell are merged (how
its printing was split into messages varies), and progress bars are switched off
(TQDM_DISABLE=1 in the kernel's environment; MPLBACKEND is dropped from it, so that
figures are drawn inline as in Jupyter).  Wall times that a notebook prints are its
content and stay.  A notebook is not written, and the script exits 1 with one line naming
the notebook and the cell, if an output holds an error, a path under /tmp, a date
(YYYY-MM-DD; tests/test_history.py refuses both in tracked files) or the absolute path of
the checkout or of the home folder.

    make notebooks                                     # all of them
    .venv/bin/python tools/run_notebooks.py          # the same
    .venv/bin/python tools/run_notebooks.py 02_epm notebooks/04_sgr.ipynb   # some of them
"""

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import nbclient
import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
CELL_TIMEOUT = 900  # seconds a cell
# the patterns of tests/test_history.py (the first spelt so that it does not match itself)
TEMP_PATH = re.compile(r"(?<![\w.])/[t]mp/")
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b")
# and this machine's folders: the checkout's and the home folder's absolute paths
HERE = re.compile("|".join(re.escape(str(p)) for p in {ROOT, Path.home()} if len(str(p)) > 1))


def notebooks(names):
    """The notebooks named (a path, a file name or a stem under notebooks/), else all."""
    if not names:
        return sorted(NOTEBOOKS.glob("*.ipynb"))
    out = []
    for name in names:
        p = Path(name)
        for cand in (p, NOTEBOOKS / p.name, NOTEBOOKS / f"{p.name}.ipynb"):
            if cand.is_file() and cand.suffix == ".ipynb":
                out.append(cand.resolve())
                break
        else:
            print(f"run_notebooks.py: error: no notebook {name!r} (looked under "
                  f"{NOTEBOOKS.relative_to(ROOT)}/)", file=sys.stderr)
            sys.exit(2)
    return out


def _text(output, images=True):
    """Every text an output carries (stream text, data of each mime type, traceback)."""
    parts = [output.get("text", "")]
    for mime, value in output.get("data", {}).items():
        if images or not mime.startswith("image/"):
            parts.append(value if isinstance(value, str) else json.dumps(value))
    parts += output.get("traceback", [])
    return "\n".join(p if isinstance(p, str) else "".join(p) for p in parts)


def problem(cell):
    """What is wrong with one executed code cell's outputs, or None."""
    for o in cell.get("outputs", []):
        if o.output_type == "error":
            return f"error: {o.get('ename', '')}: {o.get('evalue', '')}".strip()[:300]
        # the file is grepped whole (figures' base64 too) for the first two
        for what, pat, images in (("a path under /tmp", TEMP_PATH, True), ("a date", DATE, True),
                                  ("a local folder", HERE, False)):
            text = _text(o, images)
            if pat.search(text):
                line = next(ln for ln in text.splitlines() if pat.search(ln))
                return f"output shows {what}: {line.strip()[:160]}"
    return None


def strip(nb):
    """Remove what changes from run to run: the cells' timing metadata, and how a cell's
    printing happened to be split into stream outputs (consecutive ones are merged)."""
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type != "code":
            continue
        merged = []
        for o in cell.outputs:
            o.get("metadata", {}).pop("execution", None)
            if merged and o.output_type == "stream" and merged[-1].output_type == "stream" \
                    and merged[-1].name == o.name:
                merged[-1].text += o.text
            else:
                merged.append(o)
        cell.outputs = merged
    return nb


def run(path):
    """Execute one notebook; write it and return (seconds, None), or return (seconds, why not)."""
    nb = nbformat.read(path, as_version=4)
    at = [None]  # the cell running

    def started(cell, cell_index, **kw):
        at[0] = cell_index

    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3", record_timing=False,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}}, on_cell_start=started)
    t0 = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError:
        pass  # the failing cell's error output is found below
    except Exception as e:  # a cell past its time, a kernel that died or did not start
        why = (str(e).strip().splitlines() or [""])[0][:160]
        where = "before the first cell" if at[0] is None else f"cell {at[0]}"
        return time.perf_counter() - t0, f"{where}: {type(e).__name__}: {why}"
    wall = time.perf_counter() - t0
    for i, cell in enumerate(nb.cells):
        why = problem(cell) if cell.cell_type == "code" else None
        if why:
            return wall, f"cell {i} (In [{cell.execution_count}]): {why}"
    nbformat.write(strip(nb), path)
    return wall, None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebooks", nargs="*", help="notebooks to run (default: all in notebooks/)")
    args = ap.parse_args(argv)
    # the kernel inherits this environment; without MPLBACKEND (make exports Agg) it draws
    # figures inline, as in Jupyter
    os.environ["TQDM_DISABLE"] = "1"
    os.environ.pop("MPLBACKEND", None)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    failed = 0
    for path in notebooks(args.notebooks):
        name = os.path.relpath(path, ROOT)
        wall, why = run(path)
        if why:
            failed += 1
            print(f"{name}: {why}", flush=True)
        else:
            print(f"{name}: ran in {wall:.0f} s, saved with its outputs ({path.stat().st_size} bytes)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
