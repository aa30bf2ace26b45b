"""The thermal SGR's linear analysis after ageing (SI section 1's thermal analogy, SI Fig. 1).

jaxyield.stability.sgr_stability(protocol="age"): the tangent of the homogeneous cohort
form with force balance, over a grid of (gdot, tw) at x = 0.3 and over x at one point.
(a) the linear growth of the seed's d_gdot from the stress peak to its largest value,
    ln(growth), against the stress drop Delta Sigma there: the SI's thermal form is
    exp(Delta Sigma) (slope 1, stress in G);
(b) c = omega / (-d_t Sigma) over the drop (least squares) and the growth per unit drop
    against x: the SI's omega = -d_t Sigma is c = 1;
the one-point figure with banded runs (the paper's scheme) is DIR/stability_sgr_age_lsa.png; its
prediction uses --lsa-noise-samples realisations (default 256; the grid's 16 leave its noise
part with an 18% sampling error, which is enough for (a) and (b), set by the seed's tangent).

Writes DIR/stability_sgr_age.png, .json and DIR/stability_sgr_age_lsa.png.  Usage:
    python scripts/fig_stability_sgr_age.py [--out DIR] [--elements M] [--seeds K] [--lsa-noise-samples K]
        [--quick]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from jaxyield import plotting
from jaxyield import stability as st
from jaxyield.results import dumps

GDOT = [1e-4, 1e-3, 1e-2, 1e-1]
TW = [1e2, 1e4, 1e6, 1e8, 1e10]
XS = [0.15, 0.2, 0.3, 0.5, 0.7]
X_POINT = (1e-3, 1e6)
LSA_POINT = (1e-2, 1e4)
WINDOW = 5.0  # one window for every point: one compilation


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out")
    ap.add_argument("--elements", type=int, default=4000, help="elements per streamline (default 4000)")
    ap.add_argument("--streamlines", type=int, default=20, help="streamlines (default 20)")
    ap.add_argument("--seeds", type=int, default=4, help="banded realisations at the one point (default 4)")
    ap.add_argument("--lsa-noise-samples", type=int, default=256,
                    help="noise realisations at the banded point (default 256: the prediction's rms within ~4%%)")
    ap.add_argument("--quick", action="store_true", help="a few points at tiny sizes (a smoke test)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    gdots, tws, xs = (GDOT[1:3], TW[1:3], XS[2:4]) if args.quick else (GDOT, TW, XS)
    kw = dict(strain_max=3.0 if args.quick else WINDOW, streamlines=args.streamlines, elements=args.elements,
              noise_samples=4 if args.quick else 16, dstrain=0.05 if args.quick else 0.02,
              n_cells=64 if args.quick else 256)
    grid = []
    for g in gdots:
        for tw in tws:
            s = st.sgr_stability(g, tw, protocol="age", **kw).summary()
            grid.append(s)
            print(f"gdot={g:g} tw={tw:g}: drop {s['stress_drop']:.3f}, ln growth {s['log_growth_over_drop']}, "
                  f"c {s['omega_over_minus_dSigma_dt']}, {s['wall_s']:.1f} s", flush=True)
    over_x = []
    for x in xs:
        s = st.sgr_stability(*X_POINT, protocol="age", x=x, **kw).summary()
        over_x.append(s)
        print(f"x={x:g}: drop {s['stress_drop']:.3f}, ln growth {s['log_growth_over_drop']}, "
              f"c {s['omega_over_minus_dSigma_dt']}", flush=True)
    one = st.sgr_stability(*LSA_POINT, protocol="age", banded=True, seeds=2 if args.quick else args.seeds,
                           elements=100 if args.quick else args.elements, streamlines=args.streamlines,
                           noise_samples=kw["noise_samples"] if args.quick else args.lsa_noise_samples,
                           n_cells=kw["n_cells"])
    plotting.sgr_stability_figure(one, os.path.join(args.out, "stability_sgr_age_lsa.png"))
    summary_one = one.summary()
    # the growth against the drop: a slope through the origin over the points with a drop
    drops = np.array([s["stress_drop"] for s in grid])
    logs = np.array([s["log_growth_over_drop"] if s["log_growth_over_drop"] is not None else np.nan for s in grid])
    ok = (drops > 0.05) & np.isfinite(logs)
    slope = float(np.sum(drops[ok] * logs[ok]) / np.sum(drops[ok] ** 2)) if ok.any() else None
    out = dict(figure="stability_sgr_age", quick=args.quick, grid=grid, over_x=over_x, point=summary_one,
               slope_log_growth_vs_drop=slope, wall_s=time.perf_counter() - t0,
               note="growth = |d_gdot| of the seed's tangent at its largest after the peak over its value at the "
                    "peak; c = omega/(-d_t Sigma) by least squares from the peak to there")
    _figure(grid, over_x, slope, os.path.join(args.out, "stability_sgr_age.png"))
    with open(os.path.join(args.out, "stability_sgr_age.json"), "w") as f:
        f.write(dumps(out))
    print(f"slope of ln growth against the drop: {slope}; point {LSA_POINT}: predicted B at the peak "
          f"{summary_one['predicted_B_at_peak']:.3g}, measured {summary_one.get('measured_B_at_peak')}, "
          f"holds until {summary_one.get('holds_until_linear')} (peak {summary_one['strain_at_peak']:.3g}); "
          f"{out['wall_s']:.0f} s")
    return 0


def _figure(grid, over_x, slope, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    gd = sorted({s["gdot"] for s in grid})
    for i, g in enumerate(gd):
        pts = [s for s in grid if s["gdot"] == g and s["log_growth_over_drop"] is not None]
        ax[0].plot([s["stress_drop"] for s in pts], [s["log_growth_over_drop"] for s in pts], "o-", color=f"C{i}",
                   ms=4, label=rf"$\dot\gamma$={g:g} ($t_w$ = {pts[0]['tw']:g} … {pts[-1]['tw']:g})" if pts else None)
    d = np.linspace(0, max(s["stress_drop"] for s in grid) * 1.05, 50)
    ax[0].plot(d, d, "k:", lw=1, label=r"SI: $\exp(\Delta\Sigma)$, slope 1")
    if slope is not None:
        ax[0].plot(d, slope * d, "k--", lw=1, label=f"fit through 0: slope {slope:.3g}")
    ax[0].set_xlabel(r"stress drop $\Delta\Sigma$ from the peak to the largest growth [G]")
    ax[0].set_ylabel(r"$\ln$ growth of $\delta\dot\gamma$ over the drop")
    ax[0].legend(fontsize=7)
    ax[0].set_title("(a) thermal SGR (x = 0.3): linear growth against the drop", loc="left", fontsize=10)
    x = [s["x"] for s in over_x]
    ax[1].plot(x, [s["omega_over_minus_dSigma_dt"] for s in over_x], "C0o-", label=r"$c=\omega/(-\partial_t\Sigma)$")
    ax[1].plot(x, [s["log_growth_per_unit_drop"] for s in over_x], "C1s-", label=r"$\ln$ growth / $\Delta\Sigma$")
    ax[1].axhline(1.0, color="k", ls=":", lw=1, label="SI (fluidity): 1")
    ax[1].set_xlabel("noise temperature x")
    ax[1].set_yscale("log")
    ax[1].legend(fontsize=7)
    ax[1].set_title(rf"(b) over x at $\dot\gamma$={X_POINT[0]:g}, $t_w$={X_POINT[1]:g}", loc="left", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
