"""Helpers shared by the benchmark scripts: logging, timing, ratios, markdown tables, output.

Imported as ``import benchlib`` by ``scripts/bench_*.py`` (run as ``python scripts/...``,
which puts ``scripts/`` on ``sys.path``).  Plain Python: no jax or numpy import here.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
from typing import NamedTuple


def make_log(name):
    """A ``log(msg)`` that prints ``[name HH:MM:SS] msg`` to stderr (progress lines)."""
    def log(msg):
        print(f"[{name} {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)
    return log


# --------------------------------------------------------------------------- timing

class Timing(NamedTuple):
    first: object   # result of the first timed call
    last: object    # result of the last timed call
    median: float   # median wall time of the timed calls, s
    walls: list     # wall time of each timed call, s


def timed(fn, repeats, *, warmup=0, wall=None, long_s=None):
    """Call ``fn()`` ``warmup`` times untimed (compile, warm up), then ``repeats`` times timed.

    A call's time is ``wall(result)`` if given, else ``time.perf_counter`` around it (so
    ``fn`` must block until done, e.g. ``lambda: jax.block_until_ready(exe(x))``).  With
    ``long_s``, stops after two timed calls if the first took longer than ``long_s`` s.
    """
    for _ in range(warmup):
        fn()
    first = last = None
    walls = []
    for i in range(repeats):
        t = time.perf_counter()
        last = fn()
        walls.append(wall(last) if wall is not None else time.perf_counter() - t)
        if i == 0:
            first = last
        if long_s is not None and i == 1 and walls[0] > long_s:
            break
    return Timing(first, last, statistics.median(walls) if walls else math.nan, walls)


def ratio(num, den):
    """``num / den`` as a float: None if either is None, NaN unless ``den > 0``."""
    if num is None or den is None:
        return None
    return float(num / den) if den > 0 else math.nan


# --------------------------------------------------------------------------- output

def fmt(x, spec=".3g"):
    """``format(x, spec)``, or "–" for None and non-finite floats."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, spec)


def table(rows, columns):
    """Markdown table lines: ``columns`` is a list of (header, cell) with ``cell(row) -> str``."""
    line = lambda cells: "| " + " | ".join(cells) + " |"
    return ([line([h for h, _ in columns]), "|" + "---|" * len(columns)]
            + [line([cell(r) for _, cell in columns]) for r in rows])


def jsonable(x):
    """``x`` with numpy/jax values made plain Python and NaN/inf replaced by None."""
    if x is None or isinstance(x, (bool, int, str)):
        return x
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float):
        return float(x) if math.isfinite(x) else None
    if hasattr(x, "tolist"):          # numpy / jax arrays and scalars
        return jsonable(x.tolist())
    return jsonable(float(x))


def write_json(path, obj):
    """Write ``jsonable(obj)`` to ``path`` (indent 1; never NaN), creating its folder."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(jsonable(obj), f, indent=1, allow_nan=False)


def write_report(path, text, obj):
    """Write ``text`` to ``path`` and ``obj`` as JSON next to it (same name, .json).

    ``obj`` gets the run's ``date`` and ``machine`` (CPU count and architecture) unless it
    has them: the benchmarks page (tools/docs_pages.py) prints both.  Returns the JSON
    file's path."""
    import platform
    import time

    obj = {"date": time.strftime("%Y-%m-%d"),
           "machine": f"{os.cpu_count()} CPU cores ({platform.machine() or 'unknown'})", **obj}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    json_path = os.path.splitext(path)[0] + ".json"
    write_json(json_path, obj)
    return json_path
