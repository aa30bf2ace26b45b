"""Posterior benchmark: the cost of NUTS posteriors of curve fits, and how they compare with
the Laplace (Hessian) intervals of the point fit.

Fluidity (tw, G free; 200 points of the closed form with noise 0.01, sigma unknown), and
with --sgr SGR ageing (tw, x free; 200 points of the cohort form, noise 0.005): --chains chains vmapped,
--warmup window-adaptation steps and --draws draws each, from a cold start in this process
(compilation included, the persistent cache off) and warm (the same data, a new key).  Per
row: wall seconds, divergences, R-hat, effective sample sizes, and per parameter the
posterior mean and sd against the point fit's value and Hessian sd.  Then the coverage of
the 90% intervals over --coverage synthetic data sets of known parameters.

    python benchmarks/bench_posterior.py [--chains 4] [--draws 1000] [--warmup 1000] [--sgr] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from benchlib import make_log, write_report

import jaxyield as jy
from jaxyield import fluidity as fl

jax.config.update("jax_enable_x64", True)
log = make_log("bench_posterior")


def cases(skip_sgr):
    strain = 0.1 * np.arange(1, 201)
    truth = dict(gdot=1e-3, tw=3e6, G=1.2)
    clean = np.asarray(fl.homogeneous_exact(fl.FluidityParams(**truth), jnp.asarray(strain)))
    out = [("fluidity", {}, strain, clean + 0.01 * np.random.default_rng(0).standard_normal(strain.size),
            ("tw", "G"), truth)]
    if not skip_sgr:
        with jy._runtime.x64():
            p = jy.sgr.sgr_params(1e-2, 1e5, protocol="age")
            L = 801
            sg = np.asarray(jax.jit(lambda q: jy.sgr.cohort_curve(q, L, 0.005, n_cells=512))(p)) + 0.05 * 1e-2
        s = np.linspace(0.02, 4.0, 200)
        y = np.interp(s, 0.005 * np.arange(L), sg) + 0.005 * np.random.default_rng(0).standard_normal(200)
        out.append(("sgr", dict(protocol="age"), s, y, ("tw", "x"), dict(gdot=1e-2, tw=1e5, x=0.3)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=4, help="chains (vmapped)")
    ap.add_argument("--draws", type=int, default=1000, help="draws a chain")
    ap.add_argument("--warmup", type=int, default=1000, help="window-adaptation steps a chain")
    ap.add_argument("--sgr", action="store_true", help="add the SGR ageing case (its renewal curve costs about "
                    "0.1 s an evaluation: hours at the default draws)")
    ap.add_argument("--coverage", type=int, default=20, help="data sets of the coverage count (0: none)")
    ap.add_argument("--out", default="out", help="folder of bench_posterior.json / .md")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    for model, kw, xs, ys, free, truth in cases(not a.sgr):
        for label, key in (("cold", 0), ("warm", 1)):
            t = time.perf_counter()
            p = jy.fit_posterior(xs, ys, model=model, free=free, gdot=truth["gdot"], chains=a.chains, draws=a.draws,
                                 warmup=a.warmup, key=key, **kw)
            wall = time.perf_counter() - t
            lap = p.laplace
            par = {k: dict(truth=truth[k], mean=p.table[k]["mean"], sd=p.table[k]["sd"], q05=p.table[k]["q05"],
                           q95=p.table[k]["q95"], laplace=lap.values[k], laplace_sd=lap.std[k],
                           sd_ratio=p.table[k]["sd"] / lap.std[k] if lap.std[k] else None,
                           rhat=p.table[k]["rhat"], ess=p.table[k]["ess"]) for k in free}
            rows.append(dict(model=model + (f" ({kw['protocol']})" if kw else ""), run=label, wall_s=wall,
                             sampling_s=p.wall_s, chains=a.chains, draws=a.draws, warmup=a.warmup,
                             divergences=p.divergences, acceptance=p.acceptance,
                             sigma=p.table["sigma"]["mean"], parameters=par))
            log(f"{model} {label}: {wall:.1f} s (sampling {p.wall_s:.1f} s), {p.divergences} divergences, "
                + "; ".join(f"{k} {v['mean']:.5g} sd {v['sd']:.3g} (Laplace {v['laplace']:.5g} sd "
                            f"{v['laplace_sd']:.3g}) R-hat {v['rhat']:.3f} ESS {v['ess']:.0f}" for k, v in par.items()))
    coverage = None
    if a.coverage:
        # the slow test's check, measured: K data sets (keys 100.. of the test), 100 points each
        strain = 0.1 * np.arange(1, 101)
        truth = dict(gdot=1e-3, tw=3e6, G=1.2, sigma=0.01)
        clean = np.asarray(fl.homogeneous_exact(fl.FluidityParams(gdot=1e-3, tw=3e6, G=1.2), jnp.asarray(strain)))
        hits = dict(tw=0, G=0, sigma=0)
        t = time.perf_counter()
        for key in range(100, 100 + a.coverage):
            y = clean + 0.01 * np.random.default_rng(key).standard_normal(strain.size)
            p = jy.fit_posterior(strain, y, free=("tw", "G"), gdot=1e-3, chains=4, draws=400, warmup=400, key=key)
            for k in hits:
                hits[k] += bool(p.table[k]["q05"] < truth[k] < p.table[k]["q95"])
        coverage = dict(data_sets=a.coverage, hits=hits, wall_s=time.perf_counter() - t,
                        setting="fluidity tw, G; 100 points, noise 0.01; 4 chains x 400 draws, 400 warm-up")
        log(f"coverage of the 90% intervals over {a.coverage} data sets: {hits}")
    lines = ["# Posterior benchmark", "",
             f"`python benchmarks/bench_posterior.py --chains {a.chains} --draws {a.draws} --warmup {a.warmup}`; "
             f"total {time.perf_counter() - t0:.0f} s.", "",
             "| model | run | wall s | sampling s | divergences | parameter | truth | posterior mean ± sd | "
             "90% interval | Laplace ± sd | sd / Laplace sd | R-hat | ESS |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for k, v in r["parameters"].items():
            lines.append(f"| {r['model']} | {r['run']} | {r['wall_s']:.1f} | {r['sampling_s']:.1f} | {r['divergences']} | "
                         f"{k} | {v['truth']:g} | {v['mean']:.6g} ± {v['sd']:.3g} | [{v['q05']:.6g}, {v['q95']:.6g}] | "
                         f"{v['laplace']:.6g} ± {v['laplace_sd']:.3g} | {v['sd_ratio']:.3f} | {v['rhat']:.3f} | "
                         f"{v['ess']:.0f} |")
    write_report(os.path.join(a.out, "bench_posterior.md"), "\n".join(lines) + "\n",
                 dict(command=f"python benchmarks/bench_posterior.py --chains {a.chains} --draws {a.draws} "
                              f"--warmup {a.warmup}", rows=rows, coverage=coverage, total_s=time.perf_counter() - t0))
    if coverage:
        lines += ["", f"Coverage of the 90% intervals over {coverage['data_sets']} data sets ({coverage['setting']}): "
                  + ", ".join(f"{k} {v}/{coverage['data_sets']}" for k, v in coverage["hits"].items())]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
