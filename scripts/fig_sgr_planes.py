"""The SGR phase planes of the three protocols as colour maps, like the paper's Figs. 3 and 5.

Left S_max, right B_max (seed means, log colour) over (annealing parameter, gdot) from
banded runs (our fast stepper), with contours of the homogeneous overshoot (the renewal
curve) at the SGR registry levels 0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4 (the
homogeneous overshoot spans 0.06 .. 1.43 for quench, 0.33 .. 1.34 for cool, and hardly
depends on gdot; age, which spans 0.04 .. 2.5 and rises with gdot: 0.1 .. 2.4).  One ``jaxyield.phase_diagram`` call for the banded plane, stored in
DIR/sgr_<protocol>_plane (a rerun resumes; other settings into the same DIR are refused),
and one homogeneous-only call on a finer grid for the contours (DIR/sgr_<protocol>_contours;
on the 7 x 7 plane alone they would zigzag, the field being nearly constant in gdot).

Defaults: 7 x 7 points, gdot = 1e-4 .. 1e-1 log-spaced; quench: x0 = 1.1, 1.25, 1.5, 2, 3,
5, 10 (values of SI Fig. 3's caption, about log-spaced in x0 - 1, where the law's mean
depth x0/(x0 - 1) lives); cool (from x0 = 5): alpha = 1e-3 .. 10^-0.5 log-spaced; age (at
x = 0.3, thermal): t_w = 1e2 .. 1e10 log-spaced; N = 20,
M = 80000, eta = w = 0.05, delta = 1e-3, 4 seeds, the model's default window per point;
contours on 15 x 15 log-spaced points over the same ranges.
One JAX device a usable core (the CPU affinity, so ``taskset -c 1`` gives one).

Writes FIGDIR/sgr_<protocol>_plane.png and .json (seed means, homogeneous overshoot, wall
time).  Usage:
    python scripts/fig_sgr_planes.py --protocol quench|cool|age [--out DIR] [--figdir DIR]
        [--seeds K] [--elements M] [--streamlines N] [--n-contour NC] [--quick] [--quiet]
--quick: a 3 x 3 plane, M = 2000, 1 seed, contours from the plane itself (a smoke test);
its figure goes to DIR, not docs/.  --n-contour 0: contours from the plane itself.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import jaxyield as jy
from jaxyield.plotting import phase_diagram_figure
from jaxyield.results import dumps

GDOT = (1e-4, 1e-1)  # log-spaced
ANNEALING = {
    "quench": [1.1, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0],
    "cool": list(np.geomspace(1e-3, 10 ** -0.5, 7)),
    "age": list(np.geomspace(1e2, 1e10, 7)),
}
PROTOCOLS = tuple(ANNEALING)


def plane(protocol, quick):
    """(gdot values, annealing values) of the plane."""
    values = ANNEALING[protocol]
    if quick:
        return np.geomspace(*GDOT, 3), [values[0], values[len(values) // 2], values[-1]]
    return np.geomspace(*GDOT, 7), values


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", required=True, choices=PROTOCOLS)
    ap.add_argument("--out", default="out", help="store folder (default: out)")
    ap.add_argument("--figdir", default=None, help="figure and JSON folder (default: docs; --quick: --out)")
    ap.add_argument("--elements", type=int, default=None, help="elements per streamline (default 80000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines N (default 20)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per point (default 4)")
    ap.add_argument("--n-contour", type=int, default=None,
                    help="homogeneous contour grid per axis (default 15, --quick 0: the plane's own points)")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--queue", choices=("auto", "xla", "native"), default=None,
                    help="age: the fast stepper's thermal yield queue (default auto: native, C++, on the CPU)")
    args = ap.parse_args(argv)
    q, protocol = args.quick, args.protocol
    elements = args.elements or (2000 if q else 80_000)
    seeds = args.seeds or (1 if q else 4)
    figdir = args.figdir or (args.out if q else "docs")
    model = jy.get_model("sgr", {"protocol": protocol})
    ann = model.annealing
    gdot, values = plane(protocol, q)
    jy.use_host_devices(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None)
    jy.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(figdir, exist_ok=True)
    t0 = time.perf_counter()
    try:
        ds = jy.phase_diagram("sgr", gdot, protocol=protocol, seeds=seeds, streamlines=args.streamlines,
                              elements=elements, store=os.path.join(args.out, f"sgr_{protocol}_plane"),
                              progress=False if args.quiet else None, **{ann: values},
                              **({} if args.queue is None else dict(queue=args.queue)))
        nc = (0 if q else 15) if args.n_contour is None else args.n_contour
        contour = None
        if nc > 0:
            cg, cv = np.geomspace(*GDOT, nc), np.geomspace(min(values), max(values), nc)
            contour = jy.phase_diagram("sgr", cg, protocol=protocol, banded=False, progress=False,
                                       store=os.path.join(args.out, f"sgr_{protocol}_contours"), **{ann: cv})
    except ValueError as e:
        print(f"fig_sgr_planes.py: {e}", file=sys.stderr)
        sys.exit(2)
    wall = time.perf_counter() - t0
    levels = list(model.overshoot_levels)
    name = f"sgr_{protocol}_plane"
    png = os.path.join(figdir, name + ".png")
    n_failed = int(ds.n_failed.sum())
    note = (f"SGR {protocol}: {gdot.size} x {len(values)} points x {seeds} seed(s), N={args.streamlines}, "
            f"M={elements}, fast method, eta=w=0.05, delta=1e-3, default windows; contours: homogeneous "
            f"overshoot ({f'{nc} x {nc} points' if contour is not None else 'the plane'}) at "
            f"{', '.join(f'{v:g}' for v in levels)}"
            + (f"; {n_failed} failed run(s) left out" if n_failed else ""))
    phase_diagram_figure(ds, png, contour=contour, levels=levels, title=note)
    mean = lambda k: ds[k].mean("seed").values  # failed seeds are NaN, skipped
    result = dict(figure=name, protocol=protocol, quick=q, gdot=gdot.tolist(), **{ann: list(map(float, values))},
                  seeds=seeds, streamlines=args.streamlines, elements=elements, method=ds.attrs["method"],
                  **{k: mean(k).tolist() for k in ("S_max", "B_max", "overshoot", "peak_stress", "drop_in_one_save")},
                  overshoot_hom=ds.overshoot_hom.values.tolist(), S_max_hom=ds.S_max_hom.values.tolist(),
                  levels=levels, n_contour=nc, n_failed=n_failed, n_computed=ds.attrs["n_computed"],
                  n_reused=ds.attrs["n_reused"], devices=ds.attrs["devices"], compile_s=ds.attrs["compile_s"],
                  wall_s=wall, note=note)
    with open(os.path.join(figdir, name + ".json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    with np.errstate(invalid="ignore"):
        s, b = mean("S_max"), mean("B_max")
    print(f"{name}: {gdot.size} x {len(values)} x {seeds} runs in {wall:.1f} s ({ds.attrs['n_computed']} computed, "
          f"{ds.attrs['n_reused']} reused, {n_failed} failed, {ds.attrs['devices']} device(s)); seed means "
          f"S_max {np.nanmin(s):.3g} .. {np.nanmax(s):.3g}, B_max {np.nanmin(b):.3g} .. {np.nanmax(b):.3g}; wrote {png}")


if __name__ == "__main__":
    main()
