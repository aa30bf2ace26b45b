"""Bias of the fluidity model's fast scheme against the paper scheme at high shear rate.

The fast scheme (method="fast") eliminates the force-balance mode and seeds log tau with
the strain it leaves behind.  That seeding assumed gdot tau0 << 1, i.e. a slope 1 of the
rejuvenation term gdot/(1 + gdot tau0); its true slope is 1/(1 + gdot tau0)^2 (0.83 at
gdot = 0.1, 0.98 at 1e-2), and jaxyield multiplies the seed noise by it.  This
measures what bias is left: at gdot = 0.1 (tw = 1e3, 1e5, 1e7) and gdot = 1e-2 (tw = 1e7),
K seeds of each scheme on 300 streamlines and the default strain window, independent
noise (fast seed=1, paper seed=2).  Per point: mean +- SE of S_max and log10 B_max,
Delta = fast - paper, z = Delta / combined SE, Delta / paper seed std, relative Delta S,
and the closed-form homogeneous S_max on the same strain grid (a reference for both
schemes' deterministic part, e.g. the paper scheme's own Dt error at tw = 1e3).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python experiments/bias_high_rate.py [--seeds 16]
        [--out out/bias_high_rate.md]      (JSON goes next to it, same stem)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import jax
import numpy as np

import jaxyield as jy
from jaxyield import compare

jy.enable_compilation_cache()

POINTS = [(0.1, 1e3), (0.1, 1e5), (0.1, 1e7), (1e-2, 1e7)]
STREAMLINES = 300
SEEDS = {"fast": 1, "paper": 2}

def msd(x):
    mean, sd, se = (float(v) for v in compare.seed_stats(x))
    return dict(mean=mean, std=sd, se=se, n=len(x))


def versus(a, b):
    """Unpaired comparison of summary a (fast) with b (paper, the reference)."""
    d, se = a["mean"] - b["mean"], math.hypot(a["se"], b["se"])
    return dict(diff=d, z=d / se if se > 0 else float("nan"), rel=d / abs(b["mean"]),
                per_std=d / b["std"] if b["std"] > 0 else float("nan"))


def measure(gdot, tw, seeds):
    with jax.enable_x64(True):
        p = jy.fluidity_params(gdot, tw)
        strain_max = jy.default_strain_max(p)
    row = dict(gdot=gdot, tw=tw, strain_max=strain_max, slope=1.0 / (1.0 + gdot * float(p.tau0)) ** 2)
    for method, seed in SEEDS.items():
        r = jy.run_fluidity(gdot, tw, seeds=seeds, seed=seed, streamlines=STREAMLINES,
                            method=method, strain_max=strain_max)
        o, ok = r.observables(), np.asarray(r.ok)
        smp = dict(S=o["S_max"][ok], logB=np.log10(o["B_max"][ok]))
        row[method] = {q: msd(v) for q, v in smp.items()}
        row[method].update(n_ok=int(ok.sum()), wall_s=r.wall_s,
                           per_seed={q: v.tolist() for q, v in smp.items()})
        print(f"  gdot={gdot:g} tw={tw:g} {method}: {ok.sum()}/{seeds} ok, {r.wall_s:.1f} s",
              flush=True)
    with jax.enable_x64(True):
        hom = np.asarray(jy.homogeneous_exact(p, r.strain))
    row["S_hom"] = float(jy.observables.s_max(r.strain, hom))
    row["vs"] = {q: versus(row["fast"][q], row["paper"][q]) for q in ("S", "logB")}
    return row


def fmt(x, spec):
    return "–" if x is None or not math.isfinite(x) else format(x, spec)


def table(rows, seeds, runtime):
    head = ["γ̇", "tw", "slope", "S_max hom.", "S_max paper", "S_max fast", "p/hom−1", "f/hom−1", "ΔS/S", "z_S",
            "ΔS/std_p", "log10B paper", "log10B fast", "Δlog10B", "z_B", "ΔB/std_p", "ok f/p"]
    md = ["# Fast-scheme bias vs paper scheme at high shear rate (seed slope corrected)", "",
          f"{STREAMLINES} streamlines, {seeds} seeds/method (fast seed={SEEDS['fast']}, paper "
          f"seed={SEEDS['paper']}), default strain window; jaxyield {jy.__version__}, jax "
          f"{jax.__version__}, {jax.devices()[0]}; runtime {runtime:.0f} s", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    pm = lambda s, spec: f"{s['mean']:{spec}} ± {s['se']:.2g}"
    for r in rows:
        S, B = r["vs"]["S"], r["vs"]["logB"]
        md.append("| " + " | ".join([
            f"{r['gdot']:g}", f"{r['tw']:g}", f"{r['slope']:.3f}", f"{r['S_hom']:.5g}",
            pm(r["paper"]["S"], ".5g"), pm(r["fast"]["S"], ".5g"),
            *(fmt(r[m]["S"]["mean"] / r["S_hom"] - 1, "+.2e") for m in ("paper", "fast")),
            fmt(S["rel"], "+.2%"),
            fmt(S["z"], "+.2f"), fmt(S["per_std"], "+.2f"), pm(r["paper"]["logB"], ".3f"),
            pm(r["fast"]["logB"], ".3f"), fmt(B["diff"], "+.3f"), fmt(B["z"], "+.2f"),
            fmt(B["per_std"], "+.2f"), f"{r['fast']['n_ok']}/{r['paper']['n_ok']}"]) + " |")
    md += ["", "Δ = mean(fast) − mean(paper) over the seeds that finished OK; z = Δ / √(se_f² + "
           "se_p²); std_p = paper seed std (ddof 1); ΔS/S relative to the paper mean; slope = "
           "1/(1+γ̇τ0)²; S_max hom. = closed-form homogeneous curve's S_max on the same strain "
           "grid; p/hom−1, f/hom−1 = each scheme's mean S_max relative to it.", "",
           "Walls (s, compilation included): " + "; ".join(
               f"({r['gdot']:g},{r['tw']:g}) fast {r['fast']['wall_s']:.0f}, paper "
               f"{r['paper']['wall_s']:.0f}" for r in rows)]
    return "\n".join(md) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16, help="seeds per method (default 16)")
    ap.add_argument("--out", default="out/bias_high_rate.md",
                    help="markdown output; JSON goes next to it (default out/bias_high_rate.md)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = [measure(gdot, tw, args.seeds) for gdot, tw in POINTS]
    runtime = time.perf_counter() - t0
    md = table(rows, args.seeds, runtime)
    print(md)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write(md)
    meta = dict(seeds=args.seeds, streamlines=STREAMLINES, seed=SEEDS, runtime_s=runtime,
                jaxyield=jy.__version__, jax=jax.__version__)
    with open(os.path.splitext(args.out)[0] + ".json", "w") as fh:
        json.dump(dict(meta=meta, rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
