"""EPM speed against error: the paper's ensemble scheme and ours (experimental fast) side by side.

For each case (gdot, ltilde) both methods run the same number of seeds on the same saved
strain grid; the table gives wall time (warm: compilation excluded), element-updates per
second *equivalent* (N M x the paper's step count for that strain window, divided by the
wall time), and the errors against the paper scheme's seed scatter: |Δ mean S_max|/std,
|Δ mean log10 B_max|/std and max |Δ mean Σ(γ)| / peak.  At slow shear the paper scheme is
hours per run at M = 80000; --estimate-slow times it over a short window and scales by its
step count (labelled "estimated"), and its errors are then not available.

    python scripts/bench_epm.py [--elements M] [--seeds K] [--quick] [--out FILE]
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
from jaxyield import epm

CASES = [(1e-2, 0.0562), (1e-2, 0.421), (1e-4, 0.0562), (1e-4, 0.421)]
FAST = [dict(dl_max=0.01, h_max=2.0), dict(dl_max=0.0025, h_max=0.5), dict(dl_max=0.0005, h_max=0.1)]
N = 20
DT = 0.05


def log(msg):
    print(f"[bench_epm {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run(p, keys, strain, m, method, **kw):
    f = jax.jit(jax.vmap(lambda k: epm.solve_epm(p, k, strain, streamlines=N, elements=m,
                                                 method=method, **kw)))
    jax.block_until_ready(f(keys[:1].repeat(keys.shape[0], 0)))  # compile + warm
    t = time.perf_counter()
    r = jax.block_until_ready(f(keys))
    return r, time.perf_counter() - t


def stats(strain, r):
    o = jy.observables.summarize(strain, r.stress, r.banding, 0.3)
    s, b = np.asarray(o["S_max"]), np.log10(np.maximum(np.asarray(o["B_max"]), 1e-300))
    return dict(S=s.mean(), S_std=s.std(ddof=1) if s.size > 1 else 0.0, logB=b.mean(),
                logB_std=b.std(ddof=1) if b.size > 1 else 0.0, curve=np.asarray(r.stress).mean(0),
                ok=bool(np.all(r.ok)), steps=int(np.max(r.n_steps)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, default=80_000)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--strain-max", type=float, default=None,
                    help="window (default 3.0 at gdot 1e-2; 2.0 at 1e-4)")
    ap.add_argument("--estimate-slow", action="store_true",
                    help="estimate the paper scheme at gdot=1e-4 from a short window")
    ap.add_argument("--quick", action="store_true", help="M=2000, 2 seeds, gdot 1e-2 only")
    ap.add_argument("--out", default="out/bench_epm.md")
    a = ap.parse_args(argv)
    cases = CASES[:2] if a.quick else CASES
    m = 2000 if a.quick else a.elements
    k = 2 if a.quick else a.seeds
    rows = []
    for gdot, lt in cases:
        p = epm.epm_params(gdot, lt)
        sm = a.strain_max or (3.0 if gdot >= 1e-3 else 2.0)
        strain = jnp.asarray(np.linspace(0.0, sm, int(round(sm / 0.005)) + 1))
        keys = jax.random.split(jax.random.PRNGKey(0), k)
        paper_steps = sm / (gdot * DT)
        ref = None
        if gdot < 1e-3 and a.estimate_slow:
            short = strain[: max(3, len(strain) // 40)]
            log(f"gdot={gdot:g} ltilde={lt:g}: paper scheme over a short window (estimate)")
            r, wall = run(p, keys, short, m, "paper")
            wall *= (len(strain) - 1) / (len(short) - 1)
            rows.append(dict(gdot=gdot, ltilde=lt, method="paper (estimated)", setting="Dt 0.05",
                             wall=wall, upd=N * m * k * paper_steps / wall))
        else:
            log(f"gdot={gdot:g} ltilde={lt:g}: paper scheme, M={m}, {k} seeds")
            r, wall = run(p, keys, strain, m, "paper")
            ref = stats(strain, r)
            rows.append(dict(gdot=gdot, ltilde=lt, method="paper", setting="Dt 0.05", wall=wall,
                             upd=N * m * k * paper_steps / wall, **{x: ref[x] for x in ("S", "S_std", "logB", "logB_std", "ok", "steps")}))
        for kw in FAST:
            log(f"gdot={gdot:g} ltilde={lt:g}: fast {kw}")
            r, wall = run(p, jax.random.split(jax.random.PRNGKey(1), k), strain, m, "fast", **kw)
            st = stats(strain, r)
            row = dict(gdot=gdot, ltilde=lt, method="fast (experimental)",
                       setting=f"dl {kw['dl_max']:g}, h {kw['h_max']:g}", wall=wall,
                       upd=N * m * k * paper_steps / wall,
                       **{x: st[x] for x in ("S", "S_std", "logB", "logB_std", "ok", "steps")})
            if ref is not None:
                row["dS"] = abs(st["S"] - ref["S"]) / max(ref["S_std"], 1e-300)
                row["dB"] = abs(st["logB"] - ref["logB"]) / max(ref["logB_std"], 1e-300)
                row["curve"] = float(np.max(np.abs(st["curve"] - ref["curve"])) / np.max(ref["curve"]))
            rows.append(row)
    f = lambda x, d=3: "–" if x is None else f"{x:.{d}g}"
    lines = [f"# EPM benchmark: N={N}, M={m}, {k} seeds, Dt={DT} (paper)", "",
             "| gdot | ltilde | method | setting | wall s | equiv. element-updates/s | steps | S_max | log10 B_max | \\|ΔS\\|/std | \\|ΔlogB\\|/std | Σ err |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['gdot']:g} | {r['ltilde']:g} | {r['method']} | {r['setting']} | {r['wall']:.3g} | "
                     f"{r['upd']:.2e} | {r.get('steps', '–')} | {f(r.get('S'))} ± {f(r.get('S_std'), 2)} | "
                     f"{f(r.get('logB'))} ± {f(r.get('logB_std'), 2)} | {f(r.get('dS'), 2)} | {f(r.get('dB'), 2)} | {f(r.get('curve'), 2)} |")
    text = "\n".join(lines)
    print(text)
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text + "\n")
    with open(os.path.splitext(a.out)[0] + ".json", "w") as fh:
        json.dump([{x: v for x, v in r.items()} for r in rows], fh, indent=1, default=float)


if __name__ == "__main__":
    main()
