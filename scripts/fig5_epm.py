"""Reproduce Fig. 5 of the paper (athermal EPM: S_max and B_max over annealing and rate).

Colour maps over (1/ltilde, gdot) from banded ensemble runs: left, S_max (the steepest
stress drop, max -dSigma/dgamma; mean over seeds); right, B_max (the largest variance of
the streamline shear rates over gdot^2; mean over seeds, log colour).  Both carry the
contours of the homogeneous stress overshoot (peak minus steady stress, from the master
equation) at 0.05, 0.10, ..., 0.55.

Default resolution: a 9 x 9 grid of banded runs (81 runs): ltilde log-spaced from 0.0562
to 0.562 (the nine ltilde of Fig. 4a up to their printed rounding) and gdot = 10^-n,
n = 2, 2.25, ..., 4; N = 20, M = 80000, eta = w = 0.05, method="fast", 1 seed, banded
strain window 3 (S_max and B_max come with the first yield wave, before strain 2 at
every point; --strain-max overrides), two worker processes (--workers).  The
overshoot contours come from the cheap master equation on a finer 25 x 25 grid over the
same ranges (--n-contour), each point in the library's default strain window
(3 l_c + 4 ltilde + 2; the steady stress is the mean over its last 30%), whatever
--strain-max the banded runs use.  Points run from fast shear to slow.

Every banded point (and the contour field) is checkpointed in DIR/fig5_points/, as in
fig4_epm.py: a rerun skips finished points, other settings into the same DIR are refused,
Ctrl-C finishes and saves the point in progress, then stops.

Writes DIR/fig5.png and DIR/fig5.json.  Usage:
    python scripts/fig5_epm.py [--out DIR] [--elements M] [--streamlines N] [--seeds K]
        [--seed S] [--method fast|paper] [--n-gdot NG] [--n-ltilde NL] [--n-contour NC]
        [--strain-max X] [--dstrain D] [--quick]
--quick: a 3 x 3 grid, M = 500, strain window 2.5, 9 x 9 contour grid (a smoke test).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxyield as jy
from jaxyield import observables as obs
from jaxyield.checkpoint import deferred_interrupt
from jaxyield.epm import default_epm_strain_max

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

from fig4_epm import (ETA, add_run_arguments, code_version, interrupted, join_workers,
                      open_store, resolve_settings, run_point, settings_text, spawn_workers)

LTILDE_RANGE = (0.0562, 0.562)
N_RANGE = (2.0, 4.0)  # gdot = 10^-n
LEVELS = np.round(np.arange(0.05, 0.551, 0.05), 2)
# banded window: S_max and B_max come with the first yield wave (strain < 2 at every grid
# point); the overshoot contours use the master equation over the full default window
FIG5_STRAIN = 3.0
N_PER_LC = 1000  # the master-equation grid of run_epm(homogeneous=True)
KEPT = ("gdot", "ltilde", "strain_max", "S_max", "S_max_std", "B_max", "B_max_std", "S_max_seeds",
        "B_max_seeds", "B_max_excl0", "B_max_at_start", "S_max_hom", "overshoot_hom", "peak_hom",
        "overshoot", "ok", "wall_s", "n_steps", "code")  # per-point fields in fig5.json


def grid(n_gdot, n_ltilde):
    """gdot descending (fast shear first: cheap points finish first) and ltilde ascending."""
    gdots = 10.0 ** -np.linspace(*N_RANGE, n_gdot)
    ltildes = np.geomspace(*LTILDE_RANGE, n_ltilde)
    return [float(g) for g in gdots], [float(l) for l in ltildes]


def overshoot_field(gdots, ltildes):
    """Homogeneous overshoot (n_gdot, n_ltilde) from the master equation, each point in its
    default window.  One compiled solve over the widest window, vmapped over gdot; each
    curve is cut to its own window (the solve is causal, so the cut equals a run in that
    window: what run_epm(homogeneous=True) returns)."""
    wins = [default_epm_strain_max(jy.epm_params(1e-3, l)) for l in ltildes]
    solve = jax.jit(jax.vmap(lambda g, l: jy.master_equation_curve(g, l, max(wins), eta=ETA,
                                                                   n_per_lc=N_PER_LC)[1],
                             in_axes=(0, None)))
    h = np.sqrt(2.0) / N_PER_LC
    out = np.empty((len(gdots), len(ltildes)))
    for j, (l, win) in enumerate(zip(ltildes, wins)):
        n = max(1, int(np.ceil(win / h - 1e-9))) + 1
        curves = np.asarray(solve(jnp.asarray(gdots), l))[:, :n]
        out[:, j] = np.asarray(obs.overshoot(jnp.asarray(curves), jy.get_model("epm").tail))
    return out


def contour_field(store, n):
    """The n x n overshoot field, computed once and kept in the store."""
    key = store.key(kind="contour", n=n)
    if store.has(key):
        arrays, _ = store.load(key)
        return arrays["gdot"], arrays["ltilde"], arrays["overshoot"], True
    t0 = time.perf_counter()
    gdots, ltildes = grid(n, n)
    field = overshoot_field(gdots, ltildes)
    store.save(key, dict(gdot=np.array(gdots), ltilde=np.array(ltildes), overshoot=field),
               dict(n=n, wall_s=time.perf_counter() - t0))
    return np.array(gdots), np.array(ltildes), field, False


# --------------------------------------------------------------------------- figure

def edges(centres):
    """Cell edges of a log-spaced axis (geometric midpoints, extended at both ends)."""
    x = np.log(np.asarray(centres, dtype=float))
    if len(x) == 1:
        return np.exp([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.exp(np.concatenate([[2 * x[0] - mid[0]], mid, [2 * x[-1] - mid[-1]]]))


def label_positions(ltildes, overshoot, levels):
    """ltilde where a row of the overshoot field crosses each level (log interpolation)."""
    order = np.argsort(overshoot)
    x = np.log(np.asarray(ltildes, dtype=float))[order]
    return [float(np.exp(np.interp(v, np.asarray(overshoot)[order], x))) for v in levels
            if np.min(overshoot) <= v <= np.max(overshoot)]


def draw(path, gdots, ltildes, smax, bmax, contour, settings):
    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.colors as mcolors
    import matplotlib.patheffects as patheffects
    import matplotlib.pyplot as plt
    import matplotlib.ticker as mticker

    cg, cl, cover = contour
    fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.8))
    x_edges, y_edges = edges(1.0 / np.asarray(ltildes)), edges(gdots)
    positive = bmax[np.isfinite(bmax) & (bmax > 0)]
    norm_b = (mcolors.LogNorm(positive.min(), positive.max()) if positive.size else None)
    for ax, field, title, cmap, norm in (
            (axes[0], smax, r"$S_{\max}$", "viridis", None),
            (axes[1], bmax, r"$B_{\max}$", "magma", norm_b)):
        mesh = ax.pcolormesh(x_edges, y_edges, field, cmap=cmap, norm=norm, shading="flat")
        fig.colorbar(mesh, ax=ax, label=title)
        cs = ax.contour(1.0 / cl, cg, cover, levels=LEVELS, colors="w", linewidths=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        # labels alternately along the top and bottom rows (inline labels cut these
        # near-vertical lines badly)
        at = [(1.0 / l, cg.max()) for l in label_positions(cl, cover[0], cs.levels)][::2]
        at += [(1.0 / l, cg.min()) for l in label_positions(cl, cover[-1], cs.levels)][1::2]
        ax.clabel(cs, fontsize=6, fmt="%.2f", inline=False, manual=at)
        outline = [patheffects.withStroke(linewidth=1.6, foreground="k")]
        cs.set(path_effects=outline)  # white lines with a dark edge: visible on any colour
        for t in cs.labelTexts:
            t.set_rotation(0)
            t.set_path_effects(outline)
        ax.xaxis.set_major_locator(mticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(mticker.NullFormatter())
        ax.set_xlabel(r"annealing $1/\tilde l$")
        ax.set_ylabel(r"shear rate $\bar{\dot\gamma}$")
        ax.set_title(f"{'(left)' if ax is axes[0] else '(right)'} {title}; contours: homogeneous "
                     "overshoot", loc="left", fontsize=9)
    fig.text(0.01, 0.005, f"{len(gdots)} x {len(ltildes)} banded runs; contours from a "
             f"{len(cg)} x {len(cl)} master-equation grid.  " + settings_text(settings),
             fontsize=6.5, ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def sweep(store, settings, gdots, ltildes, code, share=(0, 1)):
    """Run (or reload) every grid point, gdot-major; returns (kept fields per point, counts).
    share = (i, K): only every K-th point from the i-th (a worker's part)."""
    points, counts = [], dict(computed=0, reused=0)
    total = len(gdots) * len(ltildes)
    for j, (g, l) in enumerate((g, l) for g in gdots for l in ltildes):
        if j % share[1] != share[0]:
            continue
        with deferred_interrupt():  # Ctrl-C: finish and save this point, then stop
            info, _, cached = run_point(store, settings, g, l, code)
            counts["reused" if cached else "computed"] += 1
            when = "saved earlier" if cached else f"{info['wall_s']:.1f} s"
            flag = "" if info["ok"] else "  [SOLVER FAILED]"
            print(f"[fig5 {len(points) + 1}/{total}] gdot={g:.3g} ltilde={l:.4g} "
                  f"S_max={info['S_max']:.3g}+-{info['S_max_std']:.2g} "
                  f"B_max={info['B_max']:.3g}+-{info['B_max_std']:.2g} "
                  f"overshoot hom={info['overshoot_hom']:.3f} ({when}){flag}", flush=True)
        points.append({name: info[name] for name in KEPT})
    return points, counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap)
    ap.add_argument("--n-gdot", type=int, default=None, help="gdot values (default 9; 3 with --quick)")
    ap.add_argument("--n-ltilde", type=int, default=None, help="ltilde values (default 9; 3 with --quick)")
    ap.add_argument("--n-contour", type=int, default=None,
                    help="overshoot contour grid per axis (default 25; 9 with --quick)")
    args = ap.parse_args(argv)
    for name, full, quick in (("n_gdot", 9, 3), ("n_ltilde", 9, 3), ("n_contour", 25, 9)):
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
        if not 2 <= getattr(args, name) <= 200:
            ap.error(f"--{name.replace('_', '-')} must be in 2..200 (got {getattr(args, name)})")
    if args.strain_max is None and not args.quick:
        args.strain_max = FIG5_STRAIN
    settings = resolve_settings(ap, args)
    store, folder = open_store(args, settings, "fig5")

    t0 = time.perf_counter()
    gdots, ltildes = grid(args.n_gdot, args.n_ltilde)
    code = code_version()
    print(f"fig5: {args.n_gdot} x {args.n_ltilde} grid; {settings_text(settings)}; points in {folder}",
          flush=True)
    try:
        with deferred_interrupt():
            contour = contour_field(store, args.n_contour)
            print(f"[fig5 contours] {args.n_contour} x {args.n_contour} homogeneous overshoot "
                  f"{'(saved earlier)' if contour[3] else 'computed'}", flush=True)
        share, k, kids = spawn_workers(args, argv)
        if share != 0:
            sweep(store, settings, gdots, ltildes, code, (share, k))
            return
        sweep(store, settings, gdots, ltildes, code, (0, k))
        join_workers(kids)
        points, counts = sweep(store, settings, gdots, ltildes, code)
    except KeyboardInterrupt:
        interrupted(folder)

    png = os.path.join(args.out, "fig5.png")
    table = lambda name: np.array([p[name] for p in points]).reshape(len(gdots), len(ltildes))
    smax, bmax = table("S_max"), table("B_max")
    draw(png, gdots, ltildes, smax, bmax, contour[:3], settings)
    codes = sorted({p["code"] for p in points} - {None})
    if len(codes) > 1:
        print(f"warning: points come from {len(codes)} versions of the package sources: {codes}",
              file=sys.stderr, flush=True)
    result = dict(
        figure="fig5", quick=args.quick, settings=settings, caption=settings_text(settings),
        gdot=gdots, ltilde=ltildes, S_max=smax.tolist(), B_max=bmax.tolist(),
        overshoot_hom=table("overshoot_hom").tolist(), B_max_excl0=table("B_max_excl0").tolist(),
        contour=dict(n=args.n_contour, levels=LEVELS.tolist(), gdot=contour[0].tolist(),
                     ltilde=contour[1].tolist(), overshoot=contour[2].tolist(),
                     window="library default per point (3 l_c + 4 ltilde + 2), steady = "
                            f"mean over the last {jy.get_model('epm').tail:g} of it"),
        points=points, n_computed=counts["computed"], n_reused=counts["reused"],
        code_versions=codes, total_s=time.perf_counter() - t0,
    )
    with open(os.path.join(args.out, "fig5.json"), "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"wrote {png} and fig5.json in {result['total_s']:.1f} s "
          f"({counts['computed']} points computed, {counts['reused']} reused)", flush=True)


if __name__ == "__main__":
    main()
