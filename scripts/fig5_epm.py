"""Fig. 5 of the paper: the athermal EPM's phase diagram over (1/ltilde, gdot).

Left S_max, right B_max (seed means, log colour) from banded ensemble runs, with the
contours of the homogeneous overshoot (master equation) at 0.05, 0.10, ..., 0.55.  One
``jaxyield.phase_diagram`` call for the banded plane (stored in DIR/fig5_pd: a rerun
resumes; other settings into the same DIR are refused) and one homogeneous-only call on
a finer grid for the contours (DIR/fig5_contours).

Defaults: 9 x 9 points, ltilde log-spaced 0.0562 ... 0.562, gdot = 10^-n for n = 2 ... 4;
N = 20, M = 80000, eta = w = 0.05, method fast, 1 seed, banded window 3 (S_max and B_max
come with the first yield wave, before strain 2 at every point); contours on 25 x 25
points of the caption's quantity, peak minus steady state: the master equation's first
peak minus its exact steady stress (renewal theory; the curve itself oscillates for many
strains, so no window's tail gives it).  Every local device is used (the CLI's and make's default: one a
core); --workers K / --scheduler ADDRESS spread the chunks over Dask workers instead.

Writes DIR/fig5.png and DIR/fig5.json.  Usage:
    python scripts/fig5_epm.py [--out DIR] [--elements M] [--streamlines N] [--seeds K]
        [--n-gdot NG] [--n-ltilde NL] [--n-contour NC] [--strain-max X] [--quick]
        [--workers K | --scheduler ADDRESS] [--quiet]
--quick: a 3 x 3 plane, M = 500, window 2.5, 9 x 9 contours (a smoke test).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield.plotting import phase_diagram_figure
from jaxyield.results import dumps

LTILDE_RANGE = (0.0562, 0.562)
N_RANGE = (2.0, 4.0)  # gdot = 10^-n


def grid(n_gdot, n_ltilde):
    return 10.0 ** -np.linspace(*N_RANGE, n_gdot), np.geomspace(*LTILDE_RANGE, n_ltilde)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--elements", type=int, default=None, help="elements per streamline (default 80000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines N (default 20)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per point (default 1)")
    ap.add_argument("--n-gdot", type=int, default=None, help="gdot values (default 9)")
    ap.add_argument("--n-ltilde", type=int, default=None, help="ltilde values (default 9)")
    ap.add_argument("--n-contour", type=int, default=None, help="contour grid per axis (default 25)")
    ap.add_argument("--strain-max", type=float, default=None, help="banded window (default 3)")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--workers", type=int, default=None, help="a local Dask cluster of K processes")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler address")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    q = args.quick
    elements = args.elements or (500 if q else 80_000)
    ng, nl, nc = args.n_gdot or (3 if q else 9), args.n_ltilde or (3 if q else 9), args.n_contour or (9 if q else 25)
    strain_max = args.strain_max or (2.5 if q else 3.0)
    os.makedirs(args.out, exist_ok=True)
    if args.workers is None and args.scheduler is None:
        jy.use_host_devices()  # one JAX device a core: chunks are sharded over them
    jy.enable_compilation_cache()
    t0 = time.perf_counter()
    gdot, ltilde = grid(ng, nl)
    ds = jy.phase_diagram("epm", gdot, ltilde=ltilde, seeds=args.seeds, streamlines=args.streamlines,
                          elements=elements, strain_max=strain_max, store=os.path.join(args.out, "fig5_pd"),
                          client=args.scheduler, workers=args.workers, progress=False if args.quiet else None)
    cg, cl = grid(nc, nc)
    contour = jy.phase_diagram("epm", cg, ltilde=cl, banded=False, store=os.path.join(args.out, "fig5_contours"),
                               progress=False)
    wall = time.perf_counter() - t0
    png = os.path.join(args.out, "fig5.png")
    note = (f"{ng} x {nl} banded runs (N={args.streamlines}, M={elements}, fast method, {args.seeds} seed(s), "
            f"window {strain_max:g}); contours: {nc} x {nc} master-equation points, first peak minus the exact "
            "steady stress")
    phase_diagram_figure(ds, png, contour=contour, title=note)
    over = contour.overshoot_hom.values
    levels = list(jy.get_model("epm").overshoot_levels)
    on_plane = [lv for lv in levels if np.nanmin(over) < lv < np.nanmax(over)]
    result = dict(figure="fig5", quick=q, gdot=gdot.tolist(), ltilde=ltilde.tolist(), seeds=args.seeds,
                  streamlines=args.streamlines, elements=elements, strain_max=strain_max,
                  **{k: ds[k].mean("seed").values.tolist() for k in ("S_max", "B_max", "overshoot", "peak_stress")},
                  overshoot_hom=ds.overshoot_hom.values.tolist(),
                  contour=dict(gdot=cg.tolist(), ltilde=cl.tolist(), overshoot=over.tolist(), levels=levels,
                               levels_on_plane=on_plane,
                               overshoot_range=[float(np.nanmin(over)), float(np.nanmax(over))]),
                  n_failed=int(ds.n_failed.sum()), n_computed=ds.attrs["n_computed"],
                  n_reused=ds.attrs["n_reused"], devices=ds.attrs["devices"], wall_s=wall)
    # the paper's claim: S_max and B_max grow as gdot -> 0 at every ltilde
    order = np.argsort(gdot)  # slow first
    sm, bm = np.asarray(result["S_max"])[order], np.asarray(result["B_max"])[order]
    result["grow_as_gdot_to_0"] = dict(S_max=[bool(sm[0, j] > sm[-1, j]) for j in range(nl)],
                                       B_max=[bool(bm[0, j] > bm[-1, j]) for j in range(nl)])
    with open(os.path.join(args.out, "fig5.json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    print(f"fig5: {ng} x {nl} x {args.seeds} banded runs + {nc} x {nc} contour points in {wall:.1f} s "
          f"({ds.attrs['n_computed']} computed, {ds.attrs['n_reused']} reused, {result['n_failed']} failed, "
          f"{ds.attrs['devices']} device(s)); S_max, B_max larger at the slowest than at the fastest rate for "
          f"{sum(result['grow_as_gdot_to_0']['S_max'])}/{nl}, {sum(result['grow_as_gdot_to_0']['B_max'])}/{nl} "
          f"ltilde; homogeneous overshoot {np.nanmin(over):.3g} ... {np.nanmax(over):.3g}: {len(on_plane)} of "
          f"{len(levels)} contour levels on the plane; wrote {png}")


if __name__ == "__main__":
    main()
