"""Demo (``make demo``): a small phase diagram of the thermal fluidity model, Fig. 3 style.

4 shear rates (1e-4 ... 1e-1) x 5 sample ages (1e2 ... 1e10 tau0) x 3 seeds on 100
streamlines, in one ``jaxyield.phase_diagram`` call; stored in DIR/demo_pd (a rerun
resumes), drawn to DIR/demo_phase_diagram.png, and the seed-mean S_max / B_max printed
as a table.  Usage:
    python scripts/demo.py [--out DIR] [--seeds K] [--streamlines N] [--quiet]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield.plotting import phase_diagram_figure

GDOT = "1e-4:1e-1:4"
TW = "1e2:1e10:5"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per point (default 3)")
    ap.add_argument("--streamlines", type=int, default=100, help="cells across the gap (default 100)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    jy.use_host_devices()  # one JAX device a core: chunks are sharded over them
    jy.enable_compilation_cache()
    t0 = time.perf_counter()
    ds = jy.phase_diagram("fluidity", jy.parse_values("gdot", GDOT), tw=jy.parse_values("tw", TW),
                          seeds=args.seeds, streamlines=args.streamlines,
                          store=os.path.join(args.out, "demo_pd"), progress=False if args.quiet else None)
    png = os.path.join(args.out, "demo_phase_diagram.png")
    phase_diagram_figure(ds, png)
    smax, bmax = ds.S_max.mean("seed").values, ds.B_max.mean("seed").values
    print(f"fluidity phase diagram, {args.seeds} seed(s), {args.streamlines} streamlines "
          f"(seed means; rows gdot, columns tw)")
    print("gdot \\ tw  " + "".join(f"{t:>18.0e}" for t in ds.tw.values))
    for g, srow, brow in zip(ds.gdot.values, smax, bmax):
        print(f"{g:9.0e}  " + "".join(f"  S={s:6.3g} B={b:7.3g}" for s, b in zip(srow, brow)))
    print(f"{ds.attrs['n_computed']} runs computed, {ds.attrs['n_reused']} reused, "
          f"{int(ds.n_failed.sum())} failed; wrote {png} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
