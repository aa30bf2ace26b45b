"""The fluidity model's linear stability against its nonlinear banded runs.

(a) log B_max of Fig. 3's banded runs (docs/fig3.json: 9 gdot x 19 tw, 10 seeds, 300 cells)
    against the homogeneous stress drop Delta Sigma (its overshoot), with the linear
    prediction at each point (open): the SI's B ~ exp(Delta Sigma).
(b) measured against predicted B_max over the plane (the linear theory at the run's noise,
    jaxyield.stability.fluidity_stability, tau diffusion kept).
(c) the diffusive cutoff: the largest predicted B_max over ages tw <= TW_MAX against gdot,
    with the measured rows of Fig. 3's cutoff runs (docs/phase-diagrams.md: brittle yielding, B_max >= 10,
    stops below gdot ~ 6.7e-6 at l0 = 1e-3).
(d) the stability figure's panels at gdot = 1e-3, tw = 1e6 are drawn separately
    (docs/stability_fluidity_lsa.png, with 16 banded seeds).

Writes DIR/stability_fluidity.png, .json and DIR/stability_fluidity_lsa.png.  Usage:
    python scripts/fig_stability.py [--out DIR] [--fig3 docs/fig3.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield import plotting
from jaxyield.results import dumps

CUTOFF_GDOT = [1e-6, 2e-6, 3e-6, 5e-6, 1e-5, 2e-5, 3e-5]
TW_MAX = 1e16
LEVEL = 10.0
MEASURED_CUTOFF = {1e-6: 0.067, 3e-6: 0.069, 1e-5: 149.0, 3e-5: 9.3e4}  # docs/phase-diagrams.md, Fig. 3 cutoff rows (l0 = 1e-3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out")
    ap.add_argument("--fig3", default=os.path.join(os.path.dirname(__file__), "..", "docs", "fig3.json"))
    ap.add_argument("--quick", action="store_true", help="a few points only (smoke test)")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    t0 = time.perf_counter()
    jy.enable_compilation_cache()
    with open(a.fig3) as fh:
        f3 = json.load(fh)
    gd, tw = np.asarray(f3["gdot"]), np.asarray(f3["tw"])
    bmax, drop = np.asarray(f3["B_max"], float), np.asarray(f3["overshoot_hom"], float)
    ii = [(i, j) for i in range(gd.size) for j in range(tw.size)]
    if a.quick:
        ii = ii[:: max(1, len(ii) // 6)]
    pred = np.full(bmax.shape, np.nan)
    for i, j in ii:
        pred[i, j] = jy.fluidity_stability(gd[i], tw[j]).summary()["predicted_B_max"]
    rows = CUTOFF_GDOT[::3] if a.quick else CUTOFF_GDOT
    ages = np.logspace(4, np.log10(TW_MAX), 4 if a.quick else 13)
    cut = {}
    for g in rows:
        b = [jy.fluidity_stability(g, t).summary()["predicted_B_max"] for t in ages]
        cut[g] = dict(max_B=float(np.max(b)), tw_at_max=float(ages[int(np.argmax(b))]), B=b)
    lsa = jy.fluidity_stability(1e-3, 1e6, banded=True, seeds=4 if a.quick else 16)
    plotting.stability_figure(lsa, os.path.join(a.out, "stability_fluidity_lsa.png"))

    import matplotlib

    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.3))
    cols = plotting.tw_colors(gd.size, "plasma")
    for i in range(gd.size):
        ax[0].semilogy(drop[i], bmax[i], "o", color=cols[i], ms=4, label=f"{gd[i]:.0e}")
        ax[0].semilogy(drop[i], pred[i], "o", mfc="none", color=cols[i], ms=6)
    x = np.linspace(0.0, np.nanmax(drop), 50)
    floor = float(np.nanmin(pred))
    ax[0].semilogy(x, floor * np.exp(x), "k--", lw=1, label=r"floor $\times\,e^{\Delta\Sigma}$")
    ax[0].set_xlabel(r"homogeneous overshoot $\Delta\Sigma$ [G]")
    ax[0].set_ylabel(r"$B_{max}$: measured (dots), linear (open)")
    ax[0].legend(fontsize=6, ncol=2, title=r"$\dot\gamma$", title_fontsize=7)
    ax[0].set_title("(a) Fig. 3's runs against the stress drop", loc="left", fontsize=10)
    ok = np.isfinite(pred)
    ax[1].loglog(pred[ok], bmax[ok], "k.", ms=5)
    lim = [min(np.nanmin(pred), np.nanmin(bmax)) / 2, max(np.nanmax(pred), np.nanmax(bmax)) * 2]
    ax[1].loglog(lim, lim, "C0-", lw=0.8)
    ax[1].set_xlabel("predicted B_max (linear)")
    ax[1].set_ylabel("measured B_max (seed mean)")
    ax[1].set_title("(b) measured against predicted", loc="left", fontsize=10)
    g = np.array(rows)
    ax[2].loglog(g, [cut[r]["max_B"] for r in rows], "o-", label=rf"linear, max over $t_w\leq${TW_MAX:.0e}")
    mg = np.array(sorted(MEASURED_CUTOFF))
    ax[2].loglog(mg, [MEASURED_CUTOFF[r] for r in mg], "s", mfc="none", label="banded runs (Fig. 3 cutoff rows)")
    ax[2].axhline(LEVEL, color="0.6", lw=0.8)
    ax[2].axvline(np.pi**2 * 1e-6, color="0.6", ls=":", lw=0.8, label=r"$\pi^2 l_0^2/\tau_0$")
    ax[2].set_xlabel(r"$\dot\gamma$")
    ax[2].set_ylabel(r"max $B_{max}$ over $t_w$")
    ax[2].legend(fontsize=7)
    ax[2].set_title(r"(c) the diffusive cutoff, $l_0=10^{-3}$", loc="left", fontsize=10)
    fig.tight_layout()
    png = os.path.join(a.out, "stability_fluidity.png")
    fig.savefig(png, dpi=130)
    plt.close(fig)
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log10(bmax / pred)
    big = ok & (bmax > 1.0) & (pred > 1.0)
    result = dict(figure="stability_fluidity", quick=a.quick, gdot=gd.tolist(), tw=tw.tolist(),
                  measured_B_max=bmax.tolist(), predicted_B_max=np.where(ok, pred, None).tolist(),
                  overshoot_hom=drop.tolist(),
                  log10_measured_over_predicted=dict(
                      median_all=float(np.nanmedian(lr[ok])),
                      median_where_both_above_1=float(np.nanmedian(lr[big])) if big.any() else None,
                      n_both_above_1=int(big.sum())),
                  cutoff=dict(level=LEVEL, tw_max=TW_MAX, rows={str(k): v for k, v in cut.items()},
                              measured_rows={str(k): v for k, v in MEASURED_CUTOFF.items()}),
                  lsa_summary=lsa.summary(), wall_s=time.perf_counter() - t0)
    with open(os.path.join(a.out, "stability_fluidity.json"), "w") as fh:
        fh.write(dumps(result, indent=1))
    print(f"wrote {png} in {result['wall_s']:.0f} s; log10 measured/predicted B_max: "
          f"{result['log10_measured_over_predicted']}; cutoff rows (max predicted B): "
          + ", ".join(f"{k:g}: {v['max_B']:.3g}" for k, v in cut.items()))


if __name__ == "__main__":
    main()
