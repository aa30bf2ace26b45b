"""Fig. 4 of the paper (athermal elastoplastic model, EPM).

(a) Sigma(gamma) at gdot = 1e-4 for ltilde = 0.562 ... 0.0562 (nine values, annealing
    1/ltilde increasing): homogeneous flow (dashed, the master equation) and banding
    allowed (solid, the N x M ensemble, seed 0).
(b) S_max homogeneous (open) and banded (closed, mean over seeds; dots: seeds) and B_max
    (right axis, log) against ltilde at gdot = 1e-4 (the runs of panel a).
(c), (d) as (a) at ltilde = 0.0562 (strong annealing) and 0.421 (weak) for
    gdot = 10^-n, n = 2, 2.25, ..., 4.

Two ``jaxyield.phase_diagram`` calls with curves kept (panels a-b: 1 x 9 points; c-d:
9 x 2), both into the store DIR/fig4_pd (one settings record; a rerun resumes, points
shared between panels run once).  Defaults are the paper's: N = 20, M = 80000,
eta = w = 0.05, method fast, 1 seed, each point in the model's default window
(3 l_c + 4 ltilde + 2 at these rates), curves saved every 0.005 in strain (S_max on that grid, the
homogeneous curve too).  Every local device is used; --workers K / --scheduler ADDRESS
spread the chunks over Dask workers instead.

Writes DIR/fig4.png and DIR/fig4.json.  Usage:
    python scripts/fig4_epm.py [--out DIR] [--elements M] [--streamlines N] [--seeds K]
        [--seed S] [--method fast|paper] [--panels a,b,c,d] [--quick]
        [--workers K | --scheduler ADDRESS] [--quiet]
--quick: M = 500, window 2.5, four ltilde and three gdot (a smoke test).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import jaxyield as jy
from jaxyield import plotting
from jaxyield.results import dumps

GDOT_AB = 1e-4
LTILDE_AB = [0.562, 0.421, 0.316, 0.237, 0.177, 0.133, 0.1, 0.0749, 0.0562]
LTILDE_CD = {"c": 0.0562, "d": 0.421}
N_CD = [2.0 + 0.25 * k for k in range(9)]  # gdot = 10^-n
QUICK_LTILDE = [0.562, 0.237, 0.1, 0.0562]
QUICK_N = [2.0, 3.0, 4.0]


def draw_curves(ax, ds, cells, labels, cmap):
    for (g, l), lab, col in zip(cells, labels, plotting.tw_colors(len(cells), cmap)):
        c = ds.sel(gdot=g, ltilde=l)
        plotting.plot_curves(ax, c.strain_hom.values, c.stress_hom.values, None, color=col)
        plotting.plot_curves(ax, c.strain.values, None, c.stress.isel(seed=0).values, label=lab, color=col)


def draw(path, panels, ab, cd, ltildes, gdots, caption):
    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.ticker as mticker

    fig, axes = plotting.panel_figure(panels)
    for ax, tag in zip(axes, panels):
        if tag == "a":
            draw_curves(ax, ab, [(GDOT_AB, l) for l in ltildes], [rf"$\tilde l={l:g}$" for l in ltildes], "viridis")
            plotting.style_stress_axes(ax, rf"(a) $\bar{{\dot\gamma}}={GDOT_AB:g}$")
            ax.legend(fontsize=6, ncol=2)
        elif tag == "b":
            row = ab.sel(gdot=GDOT_AB, ltilde=ltildes)
            ax2 = plotting.plot_smax_bmax(ax, ltildes, row.S_max_hom.values, row.S_max.mean("seed").values,
                                          row.B_max.mean("seed").values, smax_seeds=row.S_max.values,
                                          bmax_seeds=row.B_max.values, xlabel=r"$\tilde l$")
            # the legend above the data: room on the (log) S_max axis for both axes' entries
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi * (hi / lo) ** 0.6)
            lo, hi = ax2.get_ylim()
            ax2.set_ylim(lo, hi * (hi / lo) ** 0.6)
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ax2.get_legend_handles_labels()
            ax.legend(h1 + h2, l1 + l2, fontsize=6.5, loc="upper left")
            ax.xaxis.set_major_locator(mticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(mticker.NullFormatter())
            ax.set_title(rf"(b) $\bar{{\dot\gamma}}={GDOT_AB:g}$, mean of {ab.sizes['seed']} seed(s)",
                         loc="left", fontsize=10)
        else:
            l = LTILDE_CD[tag]
            labels = [rf"$\bar{{\dot\gamma}}=10^{{{np.log10(g):.2f}}}$" for g in gdots]
            draw_curves(ax, cd, [(g, l) for g in gdots], labels, "plasma")
            plotting.style_stress_axes(ax, rf"({tag}) $\tilde l={l:g}$")
            ax.legend(fontsize=6, ncol=2)
    plotting.save_panel_figure(fig, path, caption)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--elements", type=int, default=None, help="elements per streamline (default 80000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines N (default 20)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds per point (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="base random seed (default 0)")
    ap.add_argument("--method", default="fast", help="banded integrator: fast (default) or paper")
    ap.add_argument("--panels", default="a,b,c,d", help="comma-separated subset of a,b,c,d")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--workers", type=int, default=None, help="a local Dask cluster of K processes")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler address")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    panels = sorted({p.strip() for p in args.panels.split(",") if p.strip()})
    if not panels or any(p not in ("a", "b", "c", "d") for p in panels):
        ap.error(f"--panels must be letters from a,b,c,d (got {args.panels!r})")
    elements = args.elements or (500 if args.quick else 80_000)
    if args.workers is None and args.scheduler is None:
        jy.use_host_devices()  # one JAX device a core: chunks are sharded over them
    jy.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    ltildes = QUICK_LTILDE if args.quick else LTILDE_AB
    gdots = [10.0 ** -n for n in (QUICK_N if args.quick else N_CD)]
    common = dict(seeds=args.seeds, seed=args.seed, method=args.method, streamlines=args.streamlines,
                  elements=elements, strain_max=2.5 if args.quick else None, curves=True,
                  store=os.path.join(args.out, "fig4_pd"), client=args.scheduler, workers=args.workers,
                  progress=False if args.quiet else None)
    t0 = time.perf_counter()
    try:
        ab = jy.phase_diagram("epm", [GDOT_AB], ltilde=ltildes, **common) if {"a", "b"} & set(panels) else None
        cd = (jy.phase_diagram("epm", gdots, ltilde=sorted(set(LTILDE_CD.values())), **common)
              if {"c", "d"} & set(panels) else None)
    except ValueError as e:
        print(f"fig4_epm.py: {e}", file=sys.stderr)
        sys.exit(2)
    wall = time.perf_counter() - t0
    caption = (f"N={args.streamlines}, M={elements}, method={args.method}, {args.seeds} seed(s), eta=w=0.05; "
               "curves saved every 0.005 in strain (S_max on that grid, homogeneous too)")
    png = os.path.join(args.out, "fig4.png")
    draw(png, panels, ab, cd, ltildes, gdots, caption)
    result = dict(figure="fig4", panels=panels, quick=args.quick, caption=caption, wall_s=wall)
    for tag, ds in (("ab", ab), ("cd", cd)):
        if ds is not None:
            result[tag] = dict(gdot=ds.gdot.values.tolist(), ltilde=ds.ltilde.values.tolist(),
                               S_max_hom=ds.S_max_hom.values.tolist(), overshoot_hom=ds.overshoot_hom.values.tolist(),
                               **{k: ds[k].mean("seed").values.tolist() for k in ("S_max", "B_max", "overshoot")},
                               S_max_seeds=ds.S_max.values.tolist(), B_max_seeds=ds.B_max.values.tolist(),
                               n_failed=int(ds.n_failed.sum()), n_computed=ds.attrs["n_computed"],
                               n_reused=ds.attrs["n_reused"])
    with open(os.path.join(args.out, "fig4.json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    print(f"wrote {png} and fig4.json in {wall:.1f} s")


if __name__ == "__main__":
    main()
