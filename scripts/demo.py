"""Quick demo of the thermal fluidity model (``make demo``): Fig. 2a-style curves.

gdot = 1e-3, tw = 1e5 ... 1e12: homogeneous flow enforced (dashed) and banding allowed
(solid, first seed shown), all at one common strain window so the banded solver
compiles once.  Writes DIR/demo_curves.png, DIR/demo_table.txt and DIR/demo_table.json,
and prints the table.  Usage:
    python scripts/demo.py [--out DIR] [--seeds K] [--grid N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import jaxyield as jy
from jaxyield import plotting
import jax  # noqa: E402

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

GDOT = 1e-3
TWS = [10.0**k for k in range(5, 13)]


class ProgressBar:
    """A one-line text progress bar on stderr: ``[#####-----] 3/8 label``."""

    def __init__(self, total, width=30, stream=sys.stderr):
        self.total, self.width, self.stream = total, width, stream
        self.t0 = time.perf_counter()

    def update(self, done, label=""):
        filled = int(round(self.width * done / max(self.total, 1)))
        bar = "#" * filled + "-" * (self.width - filled)
        elapsed = time.perf_counter() - self.t0
        self.stream.write(f"\r[{bar}] {done}/{self.total} {elapsed:5.1f} s {label:<24}")
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def mean_std(v):
    """Mean and sample std (0 for one value) of a 1-D array."""
    v = np.asarray(v, dtype=float)
    return float(np.mean(v)), (float(np.std(v, ddof=1)) if v.size > 1 else 0.0)


def format_table(rows):
    """Fixed-width text table of the demo numbers."""
    head = (f"{'tw':>8} {'peak':>7} {'overshoot':>9} {'S_max hom':>9} "
            f"{'S_max banded':>19} {'B_max':>21}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['tw']:8.0e} {r['peak_hom']:7.3f} {r['overshoot_hom']:9.3f} {r['S_max_hom']:9.3f} "
            f"{r['S_max_banded']:9.3g} +- {r['S_max_banded_std']:<6.2g} "
            f"{r['B_max']:9.3g} +- {r['B_max_std']:<8.2g}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--seeds", type=int, default=10, help="noise seeds per tw (default 10)")
    ap.add_argument("--grid", type=int, default=None, help="cells (default: library default)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()

    # One window for all tw (the largest one, at tw = 1e12) -> a single compilation.
    strain_max = max(jy.default_strain_max(jy.fluidity_params(GDOT, tw)) for tw in TWS)
    bar = ProgressBar(len(TWS))
    bar.update(0, "compiling ...")
    rows, curves = [], []
    for i, tw in enumerate(TWS):
        hom = jy.run_fluidity(GDOT, tw, homogeneous=True, strain_max=strain_max)
        band = jy.run_fluidity(GDOT, tw, seeds=args.seeds, grid=args.grid, strain_max=strain_max)
        oh = {k: float(np.asarray(v)[0]) for k, v in hom.observables().items()}
        ob = band.observables()
        s_mean, s_std = mean_std(ob["S_max"])
        b_mean, b_std = mean_std(ob["B_max"])
        rows.append(dict(tw=tw, peak_hom=oh["peak_stress"], overshoot_hom=oh["overshoot"],
                         S_max_hom=oh["S_max"], S_max_banded=s_mean, S_max_banded_std=s_std,
                         B_max=b_mean, B_max_std=b_std,
                         ok=bool(np.all(np.asarray(band.ok)) and np.all(np.asarray(hom.ok)))))
        curves.append((np.asarray(band.strain), np.asarray(hom.stress[0]), np.asarray(band.stress[0])))
        bar.update(i + 1, f"tw=1e{np.log10(tw):.0f} done")

    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8))
    for tw, (g, sh, sb), col in zip(TWS, curves, plotting.tw_colors(len(TWS))):
        plotting.plot_curves(ax, g, sh, sb, label=rf"$t_w=10^{{{np.log10(tw):.0f}}}$", color=col)
    plotting.style_stress_axes(ax, rf"fluidity model, $\dot\gamma={GDOT:g}$ "
                                   "(dashed: homogeneous, solid: banding allowed)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    png = os.path.join(args.out, "demo_curves.png")
    fig.savefig(png, dpi=130)
    plt.close(fig)

    total = time.perf_counter() - t0
    table = format_table(rows)
    note = (f"gdot={GDOT:g}, {args.seeds} seeds per tw (mean +- std), strain window "
            f"{strain_max:g}, grid={args.grid or 'default'}; total {total:.1f} s")
    with open(os.path.join(args.out, "demo_table.txt"), "w") as fh:
        fh.write(table + "\n" + note + "\n")
    with open(os.path.join(args.out, "demo_table.json"), "w") as fh:
        json.dump(dict(gdot=GDOT, seeds=args.seeds, grid=args.grid, strain_max=strain_max,
                       rows=rows, total_s=total), fh, indent=1)
    print(table)
    print(note)
    if not all(r["ok"] for r in rows):
        print("warning: a solver run failed (see the ok flags in demo_table.json)")
    print(f"wrote {png}, demo_table.txt, demo_table.json")


if __name__ == "__main__":
    main()
