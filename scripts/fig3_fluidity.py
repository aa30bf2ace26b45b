"""Fig. 3 of the paper: the thermal fluidity model's phase diagram over (t_w, gdot).

Left S_max, right B_max (seed means, log colour), with the homogeneous overshoot contours
2, 4, ..., 40; one ``jaxyield.phase_diagram`` call (stored in DIR/fig3_pd: a rerun
resumes).  Then the ductile -> brittle crossover line: per gdot, the t_w where the seed
mean of log B_max reaches --level (default 10), fitted as gdot = 10^m / t_w over
3e-4 <= gdot <= 1e-2 (--gdot-min: slower rows bend towards the diffusive cutoff), m with
a bootstrap error over seeds (the paper: m ~ 4.5).

--cutoff adds the diffusive cutoff study (beyond the paper): at l0 = 1e-3 (the paper's) and
1e-4, five slow rows from 0.1 to 10 x pi^2 l0^2/tau0 (1e-6 ... 1e-4 for l0 = 1e-3) with ages
up to 1e16 (l0/1e-3)^-2, to show where brittle yielding stops: tau diffusion damps the
banding mode cos(pi y) at rate pi^2 l0^2/tau0.  The cutoff rate is where the row maximum
of B_max crosses --level.

Defaults: 9 gdot (1e-5 ... 1e-1) x 19 t_w (1e2 ... 1e20, one a decade) x 10 seeds on 300
streamlines (the resolution the fluidity bench found converged); --tw-max 1e12 gives the
11-column plane of the paper's axis.  The caption's contours 2, 4, ..., 40 need the wider
axis: the homogeneous overshoot grows by about 2.2 per decade of gdot t_w and reaches 40
only at gdot t_w ~ 1e19 (on the paper's axis it stops at 22).  The contours come from a
fine grid of homogeneous curves (--n-contour per decade, default 4: 17 x 73 points, the
closed-form curve on each point's default window), not from the banded grid.  --quick: 4 x 5 x 3 on 100 cells.
Writes DIR/fig3.png, DIR/fig3.json (seed means, crossover fit, contour levels on the
plane, cutoff rows).  Usage:
    python scripts/fig3_fluidity.py [--out DIR] [--seeds K] [--streamlines N] [--tw-max T]
        [--n-contour D] [--quick] [--cutoff] [--level B] [--workers K | --scheduler ADDRESS]
        [--quiet]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield.plotting import phase_diagram_figure
from jaxyield.results import dumps

FULL = dict(gdot="1e-5:1e-1:9", tw="1e2:1e20:19", seeds=10, streamlines=300)
QUICK = dict(gdot="1e-4:1e-1:4", tw="1e2:1e10:5", seeds=3, streamlines=100)


def cutoff_grid(l0):
    """Rows 0.1 ... 10 x the diffusive rate pi^2 l0^2/tau0, ages up to ~1e16 (l0/1e-3)^-2."""
    s = (1e-3 / l0) ** 2
    return np.geomspace(1e-6 / s, 1e-4 / s, 5), np.geomspace(1e8 * s, 1e16 * s, 9)


def cutoff_rate(gdot, bmax_rows, level):
    """The shear rate below which no age gives B_max >= level (log-interpolated between
    the last ductile and the first brittle row, slow to fast), or None."""
    order = np.argsort(gdot)
    top = np.log10(np.nanmax(np.asarray(bmax_rows)[order], axis=1))
    lg = np.log10(np.asarray(gdot)[order])
    hit = np.nonzero(top >= np.log10(level))[0]
    if hit.size == 0 or hit[0] == 0:
        return None
    j = hit[0]
    f = (np.log10(level) - top[j - 1]) / (top[j] - top[j - 1])
    return float(10.0 ** (lg[j - 1] + f * (lg[j] - lg[j - 1])))


def contour_grid(gdot, tw, per_decade):
    """A log-uniform grid over the plane's range, ``per_decade`` points a decade per axis."""
    def axis(v):
        lo, hi = np.log10(np.min(v)), np.log10(np.max(v))
        return np.logspace(lo, hi, int(round((hi - lo) * per_decade)) + 1)
    return axis(gdot), axis(tw)


def contour_dataset(gdot, tw):
    """The homogeneous overshoot (the package's peak minus the exact steady stress) on the
    grid gdot x tw, from the closed-form curve on each point's default save grid (the
    adaptive homogeneous solve agrees with it to 1e-6 and costs ~0.25 s a point in a sweep);
    a Dataset in the form phase_diagram_figure takes contours from."""
    import jax
    import xarray as xr

    from jaxyield import fluidity

    jax.config.update("jax_enable_x64", True)
    model = jy.get_model("fluidity")
    windows = [[fluidity.default_strain_max(jy.fluidity_params(float(g), float(t))) for t in tw] for g in gdot]
    full = model.strain(jy.fluidity_params(1.0, 1.0), strain_max=float(np.max(windows)))
    curve = jax.jit(lambda p: jy.homogeneous_exact(p, full))  # one shape: compiled once
    over = np.empty((gdot.size, tw.size))
    for i, g in enumerate(gdot):
        for j, t in enumerate(tw):
            p = jy.fluidity_params(float(g), float(t))
            n = model.strain(p, strain_max=windows[i][j]).size
            pk, _, found = jy.observables.peak(full[:n], np.asarray(curve(p))[:n])
            # no peak in the window: the curve rises monotonically to its steady state
            over[i, j] = float(pk) - fluidity.steady_value(p) if found else 0.0
    return xr.Dataset(dict(overshoot_hom=(("gdot", "tw"), over)), coords=dict(gdot=gdot, tw=tw),
                      attrs=dict(model="fluidity", annealing="tw"))


def seed_means(ds):
    return {k: ds[k].mean("seed").values.tolist() for k in ("S_max", "B_max", "overshoot", "peak_stress")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per point (default 10; 3 with --quick)")
    ap.add_argument("--streamlines", type=int, default=None, help="cells across the gap (default 300; 100 --quick)")
    ap.add_argument("--tw-max", type=float, default=None,
                    help="oldest sample of the plane, one column a decade from 1e2 (default 1e20)")
    ap.add_argument("--n-contour", type=int, default=None,
                    help="homogeneous contour points per decade on both axes (default 4; 1 with --quick)")
    ap.add_argument("--quick", action="store_true", help="a small plane (a smoke test, about a minute)")
    ap.add_argument("--cutoff", action="store_true", help="add the diffusive-cutoff rows at l0 = 1e-3 and 1e-4")
    ap.add_argument("--level", type=float, default=10.0, help="B_max level of the crossover line (default 10)")
    ap.add_argument("--gdot-min", type=float, default=3e-4,
                    help="slowest row of the crossover fit (default 3e-4: above the diffusive cutoff)")
    ap.add_argument("--workers", type=int, default=None, help="a local Dask cluster of K processes")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler address")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    for k in ("seeds", "streamlines"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    if args.tw_max is not None:
        decades = int(round(np.log10(args.tw_max))) - 2
        if decades < 1:
            ap.error("--tw-max must be at least 1e3")
        cfg["tw"] = f"1e2:1e{decades + 2}:{decades + 1}"
    os.makedirs(args.out, exist_ok=True)
    if args.workers is None and args.scheduler is None:
        jy.use_host_devices()  # one JAX device a core: chunks are sharded over them
    jy.enable_compilation_cache()
    run = dict(seeds=cfg["seeds"], streamlines=cfg["streamlines"], client=args.scheduler, workers=args.workers,
               progress=False if args.quiet else None)
    t0 = time.perf_counter()
    gdot, tw = jy.parse_values("gdot", cfg["gdot"]), jy.parse_values("tw", cfg["tw"])
    ds = jy.phase_diagram("fluidity", gdot, tw=tw, store=os.path.join(args.out, "fig3_pd"), **run)
    wall = time.perf_counter() - t0
    cg, ct = contour_grid(gdot, tw, args.n_contour or (1 if args.quick else 4))
    contour = contour_dataset(cg, ct)
    wall_contour = time.perf_counter() - t0 - wall
    png = os.path.join(args.out, "fig3.png")
    levels = jy.get_model("fluidity").overshoot_levels
    over = contour.overshoot_hom.values
    on_plane = [lv for lv in levels if np.nanmin(over) < lv < np.nanmax(over)]
    phase_diagram_figure(ds, png, contour=contour,
                         title=f"{ds.sizes['gdot']} x {ds.sizes['tw']} banded points x {cfg['seeds']} seeds, "
                               f"{cfg['streamlines']} cells, fast method; contours: homogeneous overshoot on "
                               f"{cg.size} x {ct.size} points ({len(on_plane)} of the levels {levels[0]:g} ... "
                               f"{levels[-1]:g} on the plane)")
    fit = jy.fit_crossover(ds, level=args.level, gdot_min=args.gdot_min)
    result = dict(figure="fig3", quick=args.quick, gdot=ds.gdot.values.tolist(), tw=ds.tw.values.tolist(),
                  seeds=cfg["seeds"], streamlines=cfg["streamlines"], **seed_means(ds),
                  overshoot_hom=ds.overshoot_hom.values.tolist(), n_failed=int(ds.n_failed.sum()),
                  n_computed=ds.attrs["n_computed"], n_reused=ds.attrs["n_reused"], wall_s=wall,
                  contour=dict(gdot=cg.tolist(), tw=ct.tolist(), overshoot=over.tolist(), levels=list(levels),
                               levels_on_plane=on_plane, overshoot_range=[float(np.nanmin(over)), float(np.nanmax(over))],
                               wall_s=wall_contour),
                  crossover=fit)
    print(f"fig3: {ds.sizes['gdot']} x {ds.sizes['tw']} x {cfg['seeds']} runs in {wall:.1f} s "
          f"({ds.attrs['n_computed']} computed, {ds.attrs['n_reused']} reused, {result['n_failed']} failed); "
          f"contours from {cg.size} x {ct.size} homogeneous curves in {wall_contour:.1f} s, overshoot "
          f"{np.nanmin(over):.3g} ... {np.nanmax(over):.3g}: {len(on_plane)} of {len(levels)} levels on the plane")
    print(f"crossover (B_max = {args.level:g}): gdot = 10^m / t_w with m = {fit['m']:.3f} +- {fit['m_std']:.3f} "
          f"(bootstrap over seeds, {fit['n_rows']} rows with {fit['gdot_min']:g} <= gdot <= {fit['gdot_max']:g}); free slope "
          f"{fit['slope']:.3f} +- {fit['slope_std']:.3f} (paper: m ~ 4.5, slope -1)")
    if args.cutoff:
        result["cutoff"] = {}
        for l0 in (1e-3, 1e-4):
            cg, ct = cutoff_grid(l0)
            c = jy.phase_diagram("fluidity", cg, tw=ct, l0=l0,
                                 store=os.path.join(args.out, f"fig3_cutoff_l0={l0:g}"), **run)
            bmax = c.B_max.mean("seed").values
            brittle = [bool(np.nanmax(r) >= args.level) for r in bmax]
            result["cutoff"][f"{l0:g}"] = dict(
                gdot=c.gdot.values.tolist(), tw=c.tw.values.tolist(), B_max=bmax.tolist(),
                S_max=c.S_max.mean("seed").values.tolist(), S_max_hom=c.S_max_hom.values.tolist(),
                brittle=brittle, diffusive_rate=float(np.pi**2 * l0**2),
                cutoff_rate=cutoff_rate(c.gdot.values, bmax, args.level))
            phase_diagram_figure(c, os.path.join(args.out, f"fig3_cutoff_l0={l0:g}.png"))
            rows = ", ".join(f"{g:.0e}: {'brittle' if b else 'ductile'} (B_max {np.nanmax(r):.3g})"
                             for g, b, r in zip(c.gdot.values, brittle, bmax))
            rate = result["cutoff"][f"{l0:g}"]["cutoff_rate"]
            print(f"cutoff l0={l0:g}: brittle yielding stops below gdot = "
                  f"{'(not in range)' if rate is None else f'{rate:.3g}'} (pi^2 l0^2/tau0 = {np.pi**2 * l0**2:.2g}); {rows}")
    with open(os.path.join(args.out, "fig3.json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    print(f"wrote {png} and fig3.json")


if __name__ == "__main__":
    main()
