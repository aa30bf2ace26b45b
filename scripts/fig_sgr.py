"""SI Figs. 1-3 of the paper: the SGR model after ageing, slow cooling or a quench.

(a) stress against strain at gdot = sqrt(2) 1e-3 for the caption's annealing values,
homogeneous (dashed, the deterministic renewal curve) and banding allowed (solid, seed 0);
(b) S_max (homogeneous and banded) and B_max = max std_y(gdot_n)/gdot against the annealing
parameter, seed means; (c), (d) a well and a poorly annealed sample over gdot = 10^-n
(ageing: fixed gdot t_w = 1e4 and 10, so t_w changes with gdot: one call over the panels'
pairs).  phase_diagram calls stored in DIR/sgr_<protocol>_ab and _c, _d (ageing: _cd);
a rerun resumes.

Every protocol runs banded with our fast stepper (--method paper: the SI's fixed-Dt scheme).

Writes DIR/sgr_<protocol>.png and .json.  Usage:
    python scripts/fig_sgr.py --protocol age|cool|quench [--out DIR] [--elements M]
        [--streamlines N] [--seeds K] [--panels a,b,c,d] [--method fast|paper] [--quick] [--quiet]
--quick: M = 500, four annealing values and three rates, short windows (a smoke test).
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

GDOT_AB = np.sqrt(2) * 1e-3
CAPTION = {  # annealing values of panels a/b, and the well / poorly annealed c, d
    "age": dict(ab=[10.0 ** k for k in range(1, 11)], c=1e4, d=10.0, label=r"$t_w$"),
    "cool": dict(ab=[10.0 ** -n for n in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)], c=1e-2, d=1.0, label=r"$\alpha$"),
    "quench": dict(ab=[1.1, 1.25, 1.5, 1.75, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0], c=1.1, d=3.0,
                   label=r"$x_0$"),
}
N_CD = [1.0 + 0.5 * k for k in range(7)]  # gdot = 10^-n (times sqrt 2 for cool and quench)


def cd_points(protocol, tag, quick):
    """(gdot, annealing) pairs of panel c or d."""
    ns = [1.0, 2.0, 3.0] if quick else N_CD
    if protocol == "age":  # fixed gdot t_w
        return [(10.0 ** -n, CAPTION["age"][tag] * 10.0 ** n) for n in ns]
    return [(np.sqrt(2) * 10.0 ** -n, CAPTION[protocol][tag]) for n in ns]


def draw(path, protocol, panels, ab, cd, caption):
    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))

    ann = jy.sgr.ANNEALING[protocol]
    label = CAPTION[protocol]["label"]
    fig, axes = plotting.panel_figure(panels)

    def curves(ax, cells, labels, cmap):
        for (ds, g, a), lab, col in zip(cells, labels, plotting.tw_colors(len(cells), cmap)):
            c = ds.sel(gdot=g, **{ann: a})
            plotting.plot_curves(ax, c.strain_hom.values, c.stress_hom.values, None, color=col)
            plotting.plot_curves(ax, c.strain.values, None, c.stress.isel(seed=0).values, label=lab, color=col)

    values = ab[ann].values if ab is not None else []
    for ax, tag in zip(axes, panels):
        if tag == "a":
            curves(ax, [(ab, GDOT_AB, a) for a in values], [f"{label}$={a:.3g}$" for a in values], "viridis")
            plotting.style_stress_axes(ax, rf"(a) $\bar{{\dot\gamma}}=\sqrt{{2}}\times 10^{{-3}}$")
            ax.legend(fontsize=6, ncol=2)
        elif tag == "b":
            row = ab.sel(gdot=GDOT_AB)
            plotting.plot_smax_bmax(ax, values, row.S_max_hom.values, row.S_max.mean("seed").values,
                                    row.B_max.mean("seed").values, smax_seeds=row.S_max.values,
                                    bmax_seeds=row.B_max.values, xlabel=label,
                                    # ageing rises to the right; quench and cooling fall (their
                                    # largest values would sit under an upper-left legend)
                                    legend_loc="upper left" if protocol == "age" else "upper right")
            if protocol == "quench":
                ax.set_xscale("linear")
            ax.set_title(f"(b) mean of {ab.sizes['seed']} seed(s)", loc="left", fontsize=10)
        else:
            pts = cd[tag]
            labels = [rf"$\bar{{\dot\gamma}}={g:.2g}$" for _, g, _ in pts]
            curves(ax, pts, labels, "plasma")
            fixed = (rf"$\bar{{\dot\gamma}} t_w={CAPTION['age'][tag]:g}$" if protocol == "age"
                     else f"{label}$={CAPTION[protocol][tag]:g}$")
            plotting.style_stress_axes(ax, f"({tag}) {fixed}")
            ax.legend(fontsize=6, ncol=2)
    plotting.save_panel_figure(fig, path, caption)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", required=True, choices=jy.sgr.PROTOCOLS)
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--elements", type=int, default=None, help="elements per streamline (default 80000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines N (default 20)")
    ap.add_argument("--seeds", type=int, default=4, help="seeds per point of panel b (default 4; the caption: 50)")
    ap.add_argument("--panels", default="a,b,c,d", help="any of a,b,c,d (default all)")
    ap.add_argument("--method", default="fast", choices=("fast", "paper"),
                    help="banded stepper (default fast, ours; paper: the SI's fixed-Dt scheme)")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    panels = sorted({p.strip() for p in args.panels.split(",") if p.strip()})
    if not panels or any(p not in ("a", "b", "c", "d") for p in panels):
        ap.error(f"--panels must be letters from a,b,c,d (got {args.panels!r})")
    q, protocol = args.quick, args.protocol
    ann = jy.sgr.ANNEALING[protocol]
    elements = args.elements or (500 if q else 80_000)
    values = CAPTION[protocol]["ab"]
    if q:
        values = [values[0], values[len(values) // 3], values[2 * len(values) // 3], values[-1]]
    jy.use_host_devices()
    jy.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    common = dict(protocol=protocol, method=args.method, streamlines=args.streamlines, elements=elements,
                  strain_max=4.0 if q else None, curves=True, progress=False if args.quiet else None)
    t0 = time.perf_counter()
    try:
        ab = (jy.phase_diagram("sgr", [GDOT_AB], seeds=args.seeds if "b" in panels else 1,
                               store=os.path.join(args.out, f"sgr_{protocol}_ab"), **{ann: values}, **common)
              if {"a", "b"} & set(panels) else None)
        cd = {}
        tags = sorted({"c", "d"} & set(panels))
        if protocol == "age" and tags:
            # t_w changes with gdot: the panels' (gdot, t_w) pairs of the grid, in one call (so
            # that every device is kept busy), not the grid of all pairs
            pts = {tag: cd_points(protocol, tag, q) for tag in tags}
            every = [pt for tag in tags for pt in pts[tag]]
            ds = jy.phase_diagram("sgr", sorted({g for g, _ in every}), seeds=1, pairs=every,
                                  store=os.path.join(args.out, f"sgr_{protocol}_{''.join(tags)}"),
                                  **{ann: sorted({a for _, a in every})}, **common)
            cd = {tag: [(ds, gg, aa) for gg, aa in pts[tag]] for tag in tags}
            tags = []
        for tag in tags:
            pts = cd_points(protocol, tag, q)
            g = sorted({p[0] for p in pts})
            a = sorted({p[1] for p in pts})
            ds = jy.phase_diagram("sgr", g, seeds=1, store=os.path.join(args.out, f"sgr_{protocol}_{tag}"),
                                  **{ann: a}, **common)
            cd[tag] = [(ds, gg, aa) for gg, aa in pts]
    except ValueError as e:
        print(f"fig_sgr.py: {e}", file=sys.stderr)
        sys.exit(2)
    wall = time.perf_counter() - t0
    caption = (f"SGR, protocol {protocol}; N={args.streamlines}, M={elements}, method {args.method}, "
               f"eta=w=0.05, delta=1e-3" + (f"; panel b: {args.seeds} seed(s) a point" if "b" in panels
                                            else "; one seed a point"))
    png = os.path.join(args.out, f"sgr_{protocol}.png")
    draw(png, protocol, panels, ab, cd, caption)
    result = dict(figure=f"sgr_{protocol}", panels=panels, quick=q, caption=caption, wall_s=wall)
    if ab is not None:
        row = ab.sel(gdot=GDOT_AB)
        result["ab"] = dict(gdot=GDOT_AB, **{ann: values}, S_max_hom=row.S_max_hom.values.tolist(),
                            overshoot_hom=row.overshoot_hom.values.tolist(),
                            **{k: row[k].mean("seed").values.tolist() for k in ("S_max", "B_max", "overshoot")},
                            n_failed=int(ab.n_failed.sum()))
    with open(os.path.join(args.out, f"sgr_{protocol}.json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    print(f"wrote {png} and sgr_{protocol}.json in {wall:.1f} s")


if __name__ == "__main__":
    main()
