"""Reproduce Fig. 2 of the paper (thermal fluidity model).

(a) Sigma(gamma) at gdot = 1e-3, tw = 1e5 ... 1e12: homogeneous flow enforced (dashed)
    and banding allowed (solid, one seed shown).
(b) S_max homogeneous (open circles) and banded (closed, mean over seeds) and B_max
    (right axis, log) vs tw at gdot = 1e-3.
(c), (d) the same format as (a) at a fixed homogeneous stress peak of 17.0 / 5.0, for
    gdot = 1e-5 ... 1e-1; tw for each gdot is fitted (jaxyield.fit.fit_overshoot: the
    peak by diffrax's event handling, its gradient by autodiff, optax L-BFGS, one call a
    row) to |peak - target| <= 1e-6 target.
(e) the fitted tw against gdot (with gdot tw, the variable the peak depends on at low gdot).

Banded runs use the library's "fast" integrator (the paper's explicit scheme is far too
slow at gdot = 1e-5: ~3e8 steps a run).

Writes DIR/fig2.png and DIR/fig2.json.  Usage:
    python scripts/fig2_fluidity.py [--out DIR] [--seeds K] [--grid N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield import plotting
import jax  # noqa: E402

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

GDOT_A = 1e-3
TW_A = [10.0**k for k in range(5, 13)]
GDOT_CD = [10.0**k for k in range(-5, 0)]
PEAKS_CD = {"c": 17.0, "d": 5.0}


# --------------------------------------------------------------------------- fit

def fit_row(gdots, target):
    """The fitted tw per gdot (homogeneous peak = target) and the fit's report; refuses
    (SystemExit) if any member did not converge."""
    r = jy.fit.fit_overshoot("fluidity", gdots, target, quantity="peak", rtol=1e-6)
    if not r.converged.all():
        raise SystemExit(f"fig2_fluidity.py: the tw fit did not converge for peak {target}: {r.summary()}")
    return [float(v) for v in r.value], r.summary()


# --------------------------------------------------------------------------- runs

def run_point(gdot, tw, *, seeds, grid, strain_max):
    """Homogeneous + banded runs at one (gdot, tw); curves and scalar numbers."""
    t0 = time.perf_counter()
    hom = jy.run_fluidity(gdot, tw, homogeneous=True, strain_max=strain_max)
    band = jy.run_fluidity(gdot, tw, seeds=seeds, grid=grid, strain_max=strain_max)
    oh = {k: float(np.asarray(v)[0]) for k, v in hom.observables().items()}
    ob = {k: np.asarray(v) for k, v in band.observables().items()}
    std = lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
    num = dict(
        gdot=gdot, tw=tw, peak_hom=oh["peak_stress"], overshoot_hom=oh["overshoot"],
        strain_at_peak_hom=oh["strain_at_peak"], S_max_hom=oh["S_max"],
        S_max_banded=float(np.mean(ob["S_max"])), S_max_banded_std=std(ob["S_max"]),
        B_max=float(np.mean(ob["B_max"])), B_max_std=std(ob["B_max"]),
        S_max_banded_seeds=ob["S_max"].tolist(), B_max_seeds=ob["B_max"].tolist(),
        n_seeds=seeds, grid=band.config["streamlines"], strain_max=strain_max,
        ok=bool(np.all(np.asarray(band.ok)) and np.all(np.asarray(hom.ok))),
        wall_s=time.perf_counter() - t0, compile_s=hom.compile_s + band.compile_s,
    )
    curves = dict(strain=np.asarray(band.strain), hom=np.asarray(hom.stress[0]),
                  band=np.asarray(band.stress[0]))
    return num, curves


def progress(tag, i, n, num):
    """One line per finished point."""
    flag = "" if num["ok"] else "  [SOLVER FAILED]"
    print(f"[{tag} {i + 1}/{n}] gdot={num['gdot']:.0e} tw={num['tw']:.3e} "
          f"peak={num['peak_hom']:.2f} S_max hom={num['S_max_hom']:.3g} "
          f"band={num['S_max_banded']:.3g}+-{num['S_max_banded_std']:.2g} "
          f"B_max={num['B_max']:.3g}+-{num['B_max_std']:.2g} "
          f"({num['wall_s']:.1f} s){flag}", flush=True)


def run_series(tag, points, *, seeds, grid):
    """Run a list of (gdot, tw) at one common strain window (so it compiles once)."""
    strain_max = max(jy.default_strain_max(jy.fluidity_params(g, tw)) for g, tw in points)
    nums, curves = [], []
    for i, (g, tw) in enumerate(points):
        num, cur = run_point(g, tw, seeds=seeds, grid=grid, strain_max=strain_max)
        progress(tag, i, len(points), num)
        nums.append(num)
        curves.append(cur)
    return nums, curves


# --------------------------------------------------------------------------- figure

def draw(path, a_nums, a_curves, cd, fits):
    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 12.5))
    ax = axes[0, 0]
    for num, cur, col in zip(a_nums, a_curves, plotting.tw_colors(len(a_nums))):
        plotting.plot_curves(ax, cur["strain"], cur["hom"], cur["band"],
                             label=rf"$t_w=10^{{{np.log10(num['tw']):.0f}}}$", color=col)
    plotting.style_stress_axes(ax, rf"(a) $\dot\gamma={GDOT_A:g}$")
    ax.legend(fontsize=7, ncol=2)

    x = [n["tw"] for n in a_nums]
    plotting.plot_smax_bmax(axes[0, 1], x, [n["S_max_hom"] for n in a_nums],
                            [n["S_max_banded"] for n in a_nums], [n["B_max"] for n in a_nums],
                            smax_seeds=[n["S_max_banded_seeds"] for n in a_nums],
                            bmax_seeds=[n["B_max_seeds"] for n in a_nums])
    axes[0, 1].set_title(rf"(b) $\dot\gamma={GDOT_A:g}$, mean (dots: each) of {a_nums[0]['n_seeds']} seeds",
                         loc="left", fontsize=10)

    for ax, tag in zip(axes[1], ("c", "d")):
        nums, curves = cd[tag]
        for num, cur, col in zip(nums, curves, plotting.tw_colors(len(nums), "plasma")):
            plotting.plot_curves(ax, cur["strain"], cur["hom"], cur["band"],
                                 label=rf"$\dot\gamma=10^{{{np.log10(num['gdot']):.0f}}}$", color=col)
        plotting.style_stress_axes(ax, rf"({tag}) homogeneous peak $\Sigma_{{\max}}={PEAKS_CD[tag]:g}$")
        ax.legend(fontsize=7)
    ax = axes[2, 0]
    for (tag, f), mk in zip(sorted(fits.items()), ("o", "s")):
        g = np.asarray(f["gdot"])
        ax.loglog(g, f["value"], mk + "-", label=rf"$t_w$, peak {f['target'][0]:g}")
        ax.loglog(g, g * np.asarray(f["value"]), mk + "--", mfc="none", label=rf"$\dot\gamma t_w$, peak {f['target'][0]:g}")
    ax.set_xlabel(r"$\dot\gamma$")
    ax.set_ylabel(r"fitted $t_w$ (solid), $\dot\gamma t_w$ (dashed)")
    ax.set_title("(e) tw fitted to the homogeneous peak (optax L-BFGS)", loc="left", fontsize=10)
    ax.legend(fontsize=7)
    axes[2, 1].set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--seeds", type=int, default=10, help="noise seeds per point (default 10)")
    ap.add_argument("--grid", type=int, default=None, help="cells (default: library default)")
    ap.add_argument("--quick", action="store_true", help="few points and seeds (smoke test)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()

    tws = [1e5, 1e8, 1e10, 1e12] if args.quick else TW_A
    gdots = [1e-4, 1e-2] if args.quick else GDOT_CD
    seeds = min(args.seeds, 2) if args.quick else args.seeds

    a_nums, a_curves = run_series("a/b", [(GDOT_A, tw) for tw in tws], seeds=seeds, grid=args.grid)
    cd, fits = {}, {}
    for tag, target in PEAKS_CD.items():
        tws_fit, report = fit_row(gdots, target)
        fits[tag] = report
        points = list(zip(gdots, tws_fit))
        print(f"[{tag}] peak {target}: " + ", ".join(f"gdot={g:.0e} -> tw={tw:.4e}" for g, tw in points),
              flush=True)
        cd[tag] = run_series(tag, points, seeds=seeds, grid=args.grid)

    png = os.path.join(args.out, "fig2.png")
    draw(png, a_nums, a_curves, cd, fits)
    result = dict(
        figure="fig2", seeds=seeds, grid=args.grid, quick=args.quick,
        a_b=dict(gdot=GDOT_A, points=a_nums),
        **{tag: dict(target_peak=PEAKS_CD[tag], points=cd[tag][0], fit=fits[tag]) for tag in cd},
        total_s=time.perf_counter() - t0,
    )
    with open(os.path.join(args.out, "fig2.json"), "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"wrote {png} and fig2.json in {result['total_s']:.1f} s", flush=True)


if __name__ == "__main__":
    main()
