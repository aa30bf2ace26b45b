"""Reproduce the SI figure "Effect of noise level on yielding onset" (fluidity model).

Sigma(gamma) at gdot = 1e-3, tw = 1e12: homogeneous flow enforced (dashed) and banding
allowed (solid) for absolute noise levels delta = 10^-n, n = 3.0, 3.167, 3.33, 3.5, 4.0,
4.5, 5.0.  ``run_fluidity`` takes delta relative to gdot, so it is passed 10^-n / gdot.

The default integrator is ours (method="fast": the force-balance noise mode eliminated
with its exact OU statistics, which matter here because at the largest noise levels the
noise-driven shear-rate fluctuations reach gdot itself).  ``--method paper`` runs the
published explicit scheme (Dt = 0.01) for comparison.

Writes DIR/fig_si4.png and DIR/fig_si4.json.  Usage:
    python scripts/fig_si4_noise.py [--out DIR] [--method paper|fast] [--grid N]
                                    [--seed S] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import jaxyield as jy
from jaxyield import plotting
from jaxyield.compare import drop_strain

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

GDOT = 1e-3
TW = 1e12
NS = [3.0, 3.167, 3.33, 3.5, 4.0, 4.5, 5.0]
STRAIN_MAX = 28.0  # past the homogeneous peak (18.0) and every banded drop and recovery


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--method", choices=("paper", "fast"), default="fast",
                    help="banded integrator (default: fast)")
    ap.add_argument("--grid", type=int, default=300, help="cells (default 300)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed of the curves shown")
    ap.add_argument("--quick", action="store_true", help="three noise levels (smoke test)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()

    ns = [3.0, 4.0, 5.0] if args.quick else NS
    strain_max = STRAIN_MAX
    hom = jy.run_fluidity(GDOT, TW, homogeneous=True, strain_max=strain_max)
    strain = np.asarray(hom.strain)
    s_hom = np.asarray(hom.stress[0])
    rows, curves = [], []
    for i, n in enumerate(ns):
        delta_abs = 10.0**-n
        band = jy.run_fluidity(GDOT, TW, delta=delta_abs / GDOT, grid=args.grid, seed=args.seed,
                               strain_max=strain_max, method=args.method, max_steps=2_000_000)
        s, b = np.asarray(band.stress[0]), np.asarray(band.banding[0])
        ok, steps, wall = bool(band.ok[0]), int(band.n_steps[0]), band.wall_s
        o = {k: float(v) for k, v in jy.observables.summarize(strain, s, b).items()}
        row = dict(n=n, delta_abs=delta_abs, delta_rel=delta_abs / GDOT, S_max=o["S_max"],
                   B_max=o["B_max"], strain_at_drop=float(drop_strain(strain, s)),
                   strain_at_peak=o["strain_at_peak"], peak_stress=o["peak_stress"],
                   ok=ok, n_steps=steps, wall_s=wall)
        rows.append(row)
        curves.append(s)
        print(f"[{i + 1}/{len(ns)}] delta=10^-{n:g}: peak={row['peak_stress']:.2f} at "
              f"{row['strain_at_peak']:.2f}, steepest drop at {row['strain_at_drop']:.2f}, "
              f"S_max={row['S_max']:.3g}, B_max={row['B_max']:.3g} ({wall:.1f} s)"
              + ("" if row["ok"] else "  [SOLVER FAILED]"), flush=True)

    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ax.plot(strain, s_hom, "k--", lw=1.2, label="homogeneous")
    for row, s, col in zip(rows, curves, plotting.tw_colors(len(rows), "plasma")):
        plotting.plot_curves(ax, strain, None, s, label=rf"$\delta=10^{{-{row['n']:g}}}$",
                             color=col)
    plotting.style_stress_axes(ax, rf"$\dot\gamma={GDOT:g}$, $t_w=10^{{12}}$, "
                                   rf"method={args.method}, {args.grid} cells")
    ax.legend(fontsize=7)
    fig.tight_layout()
    png = os.path.join(args.out, "fig_si4.png")
    fig.savefig(png, dpi=130)
    plt.close(fig)

    total = time.perf_counter() - t0
    with open(os.path.join(args.out, "fig_si4.json"), "w") as fh:
        json.dump(dict(figure="fig_si4", gdot=GDOT, tw=TW, method=args.method, grid=args.grid,
                       seed=args.seed, peak_hom=float(np.max(s_hom)),
                       strain_max=strain_max, S_max_hom=float(np.asarray(hom.observables()["S_max"])[0]),
                       points=rows, total_s=total), fh, indent=1)
    print(f"wrote {png} and fig_si4.json in {total:.1f} s", flush=True)


if __name__ == "__main__":
    main()
