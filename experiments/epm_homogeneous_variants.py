"""Which homogeneous EPM variant oscillates persistently?

Three "homogeneous flow enforced" variants of the athermal EPM, at each (gdot, ltilde):

  A   the deterministic master equation (no coupling between elements),
      ``run_epm(homogeneous=True)``, interpolated onto the ensembles' grid (--dstrain);
  B   the N x M ensemble with every streamline's rate forced to gdot, KEEPING the coupling
      kicks w*l*(-1, +2, -1) (w = 0.05), ``run_epm(homogeneous=True, method="fast")``;
  B0  the same ensemble with w = 0 (control: must equal A up to finite-M noise).

Measured per curve (seed by seed for B, B0; mean +- std over seeds in the table):
  amplitude per period: half peak-to-trough of Sigma in successive windows of length
      P = l_c + gdot*tau0 (the renewal period: travel l_c, then an Exp(gdot tau0) strain
      wait; 0.07% / 0.7% longer than l_c at gdot = 1e-3 / 1e-2) starting at the first
      stress peak.  Window 0 holds the overshoot's drop and is excluded from the decay.
  decay factor per period: exp(slope) of a least-squares fit of log(amp_k) vs k over
      k = 1, 2, ... while amp_k > 3 x the noise floor (the floor: median over windows of the
      half peak-to-trough of B0 - A, the finite-M noise at this M).  ``amp_end/amp_1``:
      amp of the last full window over that of window 1 (raw, floor included).
      Persistent: amp_end/amp_1 > 0.5 (decays by less than a factor 2 over the window).
  steady: mean of Sigma over the last --ss-periods whole periods (an integer number of
      periods, so the oscillation averages out);  ``renewal``: the exact steady state
      G(l_c^2/2 + l_c g + g^2)/(l_c + g) + eta gdot, g = gdot tau0.
  S_max: max(-dSigma/dgamma) on the --dstrain grid (res.observables()); for A also on
      the master equation's own grid h = l_c/1000 (S_max_fine).
  peak: the first maximum (max over gamma < 2 l_c); overshoot = peak - steady.
  max|dSigma|: max over the grid of |Sigma_B - Sigma_A| (per seed), and for B0.
Predicted decay factors per period (fundamental, dephasing of independent clocks):
  A: |E exp(2 pi i X/P)| = 1/sqrt(1 + (2 pi g/P)^2), X ~ Exp(g) the wait past l_c;
  B: additionally each element receives per period, on average, one kick +2 w l_c (own
     streamline) and two of -w l_c (neighbours), Poisson in number, so
     exp(-(1 - cos(4 pi w l_c/P)) - 2 (1 - cos(2 pi w l_c/P))) ~ 0.75 for w = 0.05.

Writes out/epm_homogeneous_variants.{md,json,png} (or --out PREFIX.*).  Usage:
    python experiments/epm_homogeneous_variants.py [--elements 20000] [--streamlines 20]
        [--seeds 2] [--seed 0] [--strain-max 20] [--dstrain 0.005]
        [--points 1e-2:0.1,1e-2:0.0562,...] [--fig-point 1e-2:0.1] [--out PREFIX]
Default: M = 20000 (the paper's 80000 costs 4x; the kick-dephasing rate per element does
not depend on M, only the noise floor does), 7 points, about 7 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

import jaxyield as jy
from jaxyield._epm_meanfield import renewal_oscillations

jy.enable_compilation_cache()  # compiled kernels kept across invocations (~/.cache/jaxyield/xla)

LC = math.sqrt(2.0)
DEFAULT_POINTS = "1e-2:0.1,1e-2:0.0562,1e-2:0.3,1e-3:0.1,1e-3:0.0562,1e-4:0.1,1e-4:0.0562"


def parse_points(s):
    return [tuple(float(x) for x in p.split(":")) for p in s.split(",") if p]


def period(gdot):
    return LC + gdot  # tau0 = 1


def analyse(g, s, gdot, floor, ss_periods):
    o = renewal_oscillations(g, s, gdot, floor=floor, ss_periods=ss_periods)
    amps = o["amps"]
    return dict(peak=o["peak"], strain_at_peak=o["strain_at_peak"], steady=o["steady"], overshoot=o["overshoot"],
                amps=amps.tolist(), amp_1=float(amps[1]), amp_end=float(amps[-1]),
                ratio_end_1=float(amps[-1] / amps[1]), decay_factor=o["decay"], decay_windows=o["decay_windows"],
                S_max_np=o["S_max"])


def predicted(gdot, w):
    P = period(gdot)
    a = 1.0 / math.sqrt(1.0 + (2 * math.pi * gdot / P) ** 2)
    x = 2 * math.pi * w * LC / P
    b = a * math.exp(-(1 - math.cos(2 * x)) - 2 * (1 - math.cos(x)))
    return a, b


def renewal(gdot, eta):
    g = gdot
    return (0.5 * LC * LC + LC * g + g * g) / (LC + g) + eta * gdot


def ms(v):
    v = np.asarray(v, float)
    return float(np.mean(v)), (float(np.std(v, ddof=1)) if v.size > 1 else 0.0)


def run_point(gdot, lt, a):
    t0 = time.perf_counter()
    kw = dict(homogeneous=True, eta=a.eta, strain_max=a.strain_max)
    rA_fine = jy.run_epm(gdot, lt, **kw)
    rA = jy.run_epm(gdot, lt, dstrain=a.dstrain, **kw)
    ens = dict(method="fast", streamlines=a.streamlines, elements=a.elements, seeds=a.seeds,
               seed=a.seed, dstrain=a.dstrain, **kw)
    rB = jy.run_epm(gdot, lt, w=a.w, **ens)
    rB0 = jy.run_epm(gdot, lt, w=0.0, **ens)
    g = np.asarray(rB.strain)
    gA = np.asarray(rA.strain)
    n = min(len(g), len(gA))
    assert np.allclose(g[:n], gA[:n], atol=1e-9), "grids differ"
    g = g[:n]
    SA = np.asarray(rA.stress)[0, :n]
    SB = np.asarray(rB.stress)[:, :n]
    SB0 = np.asarray(rB0.stress)[:, :n]
    P = period(gdot)
    g0 = renewal_oscillations(g, SA, gdot)["strain_at_peak"]
    floor = float(np.median([np.median(renewal_oscillations(g, SB0[k] - SA, gdot, start=g0)["amps"])
                             for k in range(SB0.shape[0])]))
    res = dict(gdot=gdot, ltilde=lt, period=P, noise_floor=floor, renewal=renewal(gdot, a.eta))
    res["pred_decay_A"], res["pred_decay_B"] = predicted(gdot, a.w)
    oA, oB, oB0 = rA.observables(), rB.observables(), rB0.observables()
    A = analyse(g, SA, gdot, floor, a.ss_periods)
    A["S_max"] = float(np.asarray(oA["S_max"])[0])
    A["S_max_fine"] = float(np.asarray(rA_fine.observables()["S_max"])[0])
    res["A"] = A
    for name, S, o in (("B", SB, oB), ("B0", SB0, oB0)):
        per = [analyse(g, S[k], gdot, floor, a.ss_periods) for k in range(S.shape[0])]
        for k, d in enumerate(per):
            d["S_max"] = float(np.asarray(o["S_max"])[k])
            d["maxdiff_vs_A"] = float(np.max(np.abs(S[k] - SA)))
        agg = {}
        for key in ("peak", "steady", "overshoot", "amp_1", "amp_end", "ratio_end_1",
                    "decay_factor", "S_max", "maxdiff_vs_A", "strain_at_peak"):
            agg[key], agg[key + "_std"] = ms([d[key] for d in per])
        agg["maxdiff_mean_curve_vs_A"] = float(np.max(np.abs(S.mean(0) - SA)))
        nw = min(len(d["amps"]) for d in per)  # seeds' first peaks differ slightly
        agg["amps_mean"] = np.mean([d["amps"][:nw] for d in per], axis=0).tolist()
        agg["per_seed"] = per
        res[name] = agg
    res["wall_s"] = time.perf_counter() - t0
    curves = dict(g=g, A=SA, B=SB, B0=SB0)
    return res, curves


def fmt(m, s=None, p=3):
    if m != m:
        return "n/a"
    return f"{m:.{p}f}" if s is None or s == 0 else f"{m:.{p}f}±{s:.{p}f}"


def table(results, a):
    hdr = ("| gdot | ltilde | var | amp_1 | amp_end | amp_end/amp_1 | decay/period (fit, n) | pred. decay "
           "| persistent | steady Σ | S_max | peak | overshoot | max\\|ΔΣ\\| vs A |")
    lines = [hdr, "|" + "---|" * 14]
    for r in results:
        A = r["A"]
        rows = [("A", A["amp_1"], None, A["amp_end"], None, A["ratio_end_1"], None, A["decay_factor"], None,
                 A["decay_windows"], r["pred_decay_A"], A["steady"], None, A["S_max"], None, A["peak"], None,
                 A["overshoot"], None, None, None)]
        for v in ("B", "B0"):
            d = r[v]
            nmin = min(x["decay_windows"] for x in d["per_seed"])
            rows.append((v, d["amp_1"], d["amp_1_std"], d["amp_end"], d["amp_end_std"], d["ratio_end_1"],
                         d["ratio_end_1_std"], d["decay_factor"], d["decay_factor_std"], nmin,
                         r["pred_decay_B"] if v == "B" else r["pred_decay_A"], d["steady"], d["steady_std"],
                         d["S_max"], d["S_max_std"], d["peak"], d["peak_std"], d["overshoot"],
                         d["overshoot_std"], d["maxdiff_vs_A"], d["maxdiff_vs_A_std"]))
        for (v, a1, a1s, ae, aes, rt, rts, df, dfs, nu, pd, ss, sss, sm, sms, pk, pks, ov, ovs, md, mds) in rows:
            pers = "yes" if rt > 0.5 else "no"
            lines.append(f"| {r['gdot']:g} | {r['ltilde']:g} | {v} | {fmt(a1, a1s, 4)} | {fmt(ae, aes, 4)} | "
                         f"{fmt(rt, rts, 3)} | {fmt(df, dfs, 3)} ({nu}) | {pd:.3f} | {pers} | {fmt(ss, sss, 4)} | "
                         f"{fmt(sm, sms, 2)} | {fmt(pk, pks, 3)} | {fmt(ov, ovs, 3)} | "
                         f"{'—' if md is None else fmt(md, mds, 3)} |")
    lines.append("")
    lines.append(f"N = {a.streamlines}, M = {a.elements}, seeds = {a.seeds} (from seed {a.seed}), w = {a.w}, "
                 f"eta = {a.eta}, strain window {a.strain_max}, dstrain {a.dstrain}, method='fast'; "
                 f"steady = mean over the last {a.ss_periods} periods; ± = std over seeds.")
    lines.append("Noise floor (median half-range of B0−A per period) and exact renewal steady Σ per point: " +
                 "; ".join(f"({r['gdot']:g}, {r['ltilde']:g}): floor {r['noise_floor']:.1e}, renewal "
                           f"{r['renewal']:.4f}, A S_max on h=l_c/1000: {r['A']['S_max_fine']:.2f}" for r in results))
    return "\n".join(lines)


def figure(curves, r, amps_all, path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.6))
    g = curves["g"]
    for a_ in ax[:2]:
        a_.plot(g, curves["A"], "k-", lw=1.6, label="A: master equation")
        a_.plot(g, curves["B"][0], "C3-", lw=1.0, label="B: ensemble, w=0.05 (seed 0)")
        a_.plot(g, curves["B0"][0], "C0--", lw=1.0, label="B0: ensemble, w=0 (seed 0)")
        a_.set_xlabel("strain γ")
        a_.set_ylabel("Σ")
    ax[0].set_title(f"γ̇ = {r['gdot']:g}, ℓ̃ = {r['ltilde']:g}")
    ax[0].legend(fontsize=8)
    ax[1].set_xlim(g[-1] - 4 * r["period"], g[-1])
    sub = curves["A"][g > g[-1] - 4 * r["period"]]
    ax[1].set_ylim(sub.min() - 0.05, sub.max() + 0.05)
    ax[1].set_title("last 4 periods")
    for i, (lab, amps) in enumerate(amps_all):
        ls = "-" if lab.endswith(" A") else ("--" if "B0" in lab else ":")
        ax[2].semilogy(np.arange(len(amps)), amps, ls, color=f"C{i // 3}", marker="o", ms=2.5, lw=1, label=lab)
    ax[2].set_xlabel("period k after the first peak")
    ax[2].set_ylabel("half peak-to-trough of Σ (seed mean)")
    ax[2].set_title("amplitude per period: A solid, B dotted, B0 dashed")
    ax[2].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--elements", type=int, default=20000)
    ap.add_argument("--streamlines", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--strain-max", type=float, default=20.0)
    ap.add_argument("--dstrain", type=float, default=0.005)
    ap.add_argument("--w", type=float, default=0.05)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--ss-periods", type=int, default=4)
    ap.add_argument("--points", default=DEFAULT_POINTS)
    ap.add_argument("--fig-point", default="1e-2:0.1")
    ap.add_argument("--out", default="out/epm_homogeneous_variants")
    a = ap.parse_args()
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    t0 = time.perf_counter()
    figpt = tuple(float(x) for x in a.fig_point.split(":"))
    results, figcurves, amps_all = [], None, []
    for gdot, lt in parse_points(a.points):
        r, c = run_point(gdot, lt, a)
        results.append(r)
        print(f"# gdot={gdot:g} ltilde={lt:g}: {r['wall_s']:.1f} s; ratio_end/1 A {r['A']['ratio_end_1']:.3f} "
              f"B {r['B']['ratio_end_1']:.3f} B0 {r['B0']['ratio_end_1']:.3f}", flush=True)
        tag = f"{gdot:g},{lt:g}"
        amps_all += [(tag + " A", r["A"]["amps"]), (tag + " B", r["B"]["amps_mean"]),
                     (tag + " B0", r["B0"]["amps_mean"])]
        if (gdot, lt) == figpt or figcurves is None:
            figcurves = (c, r)
    md = table(results, a)
    wall = time.perf_counter() - t0
    md += f"\n\nTotal wall time {wall:.0f} s.\n"
    print(md)
    with open(a.out + ".md", "w") as f:
        f.write(md)
    with open(a.out + ".json", "w") as f:
        json.dump(dict(config=vars(a), wall_s=wall, points=results), f, indent=1)
    figure(figcurves[0], figcurves[1], amps_all, a.out + ".png")
    print(f"wrote {a.out}.md/.json/.png")


if __name__ == "__main__":
    main()
