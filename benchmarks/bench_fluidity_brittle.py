"""Bias of the fluidity model's fast scheme against the paper scheme at brittle, slow points.

At slow shear (gdot <= 1e-4) and old samples the banded fluidity model fails in a brittle
way (B_max >> 1; the ductile-brittle crossover is near gdot tw ~ 10^4.5) and S_max
scatters widely from seed to seed (std about a quarter of the mean or more), so a few
seeds cannot tell a 10-15% bias of one scheme from noise.  This script runs many
independent seeds of each scheme at each point (default (gdot, tw) = (1e-4, 1e12) and
(1e-4, 1e10)):

* ``method="fast"``: the two-scale adaptive implicit SDE scheme (rtol default 1e-5);
* ``method="paper"``: the published explicit Euler scheme (Dt = 0.01);

both on N = 300 streamlines (the fair grid: there S_max and B_max agree with the
published N = 3000 to < 1%), the default parameters (eta 0.05, l0 1e-3, delta 0.01) and
the default strain window (1.5x the homogeneous peak strain + 10).  The schemes draw their
noise from different seed bases.  For each point and each per-seed observable (S_max,
log10 B_max, peak_stress, strain_at_peak; drop_in_one_save, the share of the stress drop
inside the save interval where S_max is read, a check of the save grid; the share of
brittle seeds, S_max >= 3x the homogeneous curve's) it reports each scheme's mean and
standard error over the seeds that finished, the difference Delta = fast - paper and
z = Delta / sqrt(se_f^2 + se_p^2), and the wall time per seed of each scheme.  The paper
scheme costs about 100x the fast one per seed, so ``--fast-seeds`` can give the fast
scheme more seeds than ``--seeds`` gives the paper scheme.

Seeds run in batches (``--batch`` seeds per run_fluidity call, batch i of a scheme with
``seed=`` base + i); after each batch a progress line goes to stderr and the batch's
per-seed results are appended to ``DIR/bench_fluidity_brittle.batches.jsonl``.  A rerun
skips the batches already there (same point, scheme, seed, batch size and settings), so an
interrupted run loses nothing, and a run with more seeds only adds batches.

Run from the repository root, on one core (as the reported timings were):

    OPENBLAS_NUM_THREADS=1 taskset -c 1 .venv/bin/python benchmarks/bench_fluidity_brittle.py \\
        [--seeds 32] [--fast-seeds K] [--batch 8] [--points 1e-4:1e12 1e-4:1e10] [--out out]
    .venv/bin/python benchmarks/bench_fluidity_brittle.py --quick      # smoke test, < 1 min

One paper seed at gdot = 1e-4 is 2.7e7-3.4e7 explicit steps: about 90-100 s on one core
in batches of 15 (200 s alone); a fast seed is about 1 s.  Writes
``DIR/bench_fluidity_brittle.md`` and ``.json`` (``--out DIR``, default ``out``).
Options for follow-ups: ``--rtol`` (fast scheme's step tolerance), ``--dt`` (paper
scheme's Euler step), ``--dstrain`` (save-grid spacing), ``--methods fast`` or ``paper``
(one scheme only), ``--tag`` (a suffix of the files' names, so a variant does not
overwrite the main report).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import time

import jax
import numpy as np
from benchlib import fmt, jsonable, make_log, table, write_report

import jaxyield as jy

jy.enable_compilation_cache()

POINTS = [(1e-4, 1e12), (1e-4, 1e10)]
QUICK_POINTS = [(1e-2, 1e8)]
STREAMLINES = 300
METHODS = ("fast", "paper")
SEED_BASE = {"fast": 100_000, "paper": 200_000}   # batch i of a scheme uses seed=base + i
FAST_RTOL = 1e-5        # run_fluidity's default for method="fast"
PAPER_DT = 0.01         # the paper's explicit Euler step (run_fluidity's default)
BRITTLE = 3.0           # a seed counts as brittle if its S_max >= BRITTLE x the homogeneous S_max
QUANTITIES = [          # (key, label, per-seed value from the observables o and homogeneous h)
    ("S_max", "S_max", lambda o, h: o["S_max"]),
    ("log10_B_max", "log10 B_max", lambda o, h: np.log10(np.maximum(o["B_max"], 1e-300))),
    ("peak_stress", "peak stress", lambda o, h: o["peak_stress"]),
    ("strain_at_peak", "strain at peak", lambda o, h: o["strain_at_peak"]),
    ("drop_in_one_save", "drop share in one save", lambda o, h: o["drop_in_one_save"]),
    ("brittle", f"brittle share (S_max ≥ {BRITTLE:g}× hom.)",
     lambda o, h: (o["S_max"] >= BRITTLE * h["S_max"]).astype(float)),
]
STORED = ("S_max", "B_max", "peak_stress", "strain_at_peak", "drop_in_one_save")
DETERMINISTIC = ("peak_stress", "strain_at_peak")   # set before the banding instability
NAME = "bench_fluidity_brittle"

log = make_log("brittle")


# --------------------------------------------------------------------------- running

def config(args, method):
    """The settings a batch's results depend on (besides point, seed and batch size)."""
    return dict(method=method, streamlines=args.streamlines, dstrain=args.dstrain,
                rtol=args.rtol if method == "fast" else None,
                dt=args.dt if method == "paper" else None)


def seeds_of(args, method):
    """Seeds per point of a scheme: --fast-seeds for the fast one if given, else --seeds."""
    return args.fast_seeds if method == "fast" and args.fast_seeds else args.seeds


def batch_key(gdot, tw, cfg, seed, size):
    return json.dumps(dict(gdot=gdot, tw=tw, seed=seed, size=size, **cfg), sort_keys=True)


def load_batches(path):
    """{batch key: record} of the batches already in the JSON-lines file."""
    done = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if line:
                    rec = json.loads(line)
                    done[rec["key"]] = rec
    return done


def run_batch(gdot, tw, cfg, seed, size):
    """One call of run_fluidity with ``size`` seeds; its per-seed results as a record."""
    kw = dict(rtol=cfg["rtol"]) if cfg["method"] == "fast" else dict(dt=cfg["dt"])
    r = jy.run_fluidity(gdot, tw, method=cfg["method"], streamlines=cfg["streamlines"],
                        seeds=size, seed=seed, dstrain=cfg["dstrain"], **kw)
    o = r.observables()
    rec = dict(gdot=gdot, tw=tw, seed=seed, size=size, **cfg,
               wall_s=r.wall_s, compile_s=r.compile_s,
               ok=np.asarray(r.ok).tolist(), n_steps=np.asarray(r.n_steps).tolist(),
               failures=r.failures())
    rec.update({k: [float(v) for v in np.asarray(o[k], float)]
                for k in STORED})
    return rec


def run_point(gdot, tw, args, done, path):
    """All batches of both schemes at one point (skipping those in ``done``)."""
    out = {}
    for method in args.methods:
        cfg = config(args, method)
        k = seeds_of(args, method)
        sizes = [min(args.batch, k - i) for i in range(0, k, args.batch)]
        recs = []
        for i, size in enumerate(sizes):
            seed = SEED_BASE[method] + i
            key = batch_key(gdot, tw, cfg, seed, size)
            if key in done:
                recs.append(done[key])
                continue
            rec = run_batch(gdot, tw, cfg, seed, size)
            rec["key"] = key
            with open(path, "a") as f:
                f.write(json.dumps(jsonable(rec), allow_nan=False) + "\n")
            done[key] = rec
            recs.append(rec)
            s = np.asarray([v for v, good in zip(rec["S_max"], rec["ok"]) if good])
            log(f"gdot={gdot:g} tw={tw:g} {method}: batch {i + 1}/{len(sizes)} (seed {seed}, "
                f"{size} seeds, {sum(rec['ok'])} ok) {rec['wall_s']:.1f} s "
                f"(compile {rec['compile_s']:.1f}); S_max mean {fmt(float(np.mean(s)) if len(s) else None, '.4g')}")
        out[method] = recs
    return out


# --------------------------------------------------------------------------- statistics

def pooled(recs, hom):
    """Per-seed arrays (ok seeds only) of every quantity, and the timing of a scheme."""
    ok = np.concatenate([np.asarray(r["ok"], bool) for r in recs])
    col = lambda k: np.concatenate([np.asarray([np.nan if v is None else v
                                                for v in r.get(k, [None] * r["size"])], float)
                                    for r in recs])
    o = {k: col(k) for k in STORED}
    vals = {key: f(o, hom)[ok] for key, _, f in QUANTITIES}
    run_s = sum(r["wall_s"] - r["compile_s"] for r in recs)
    n = len(ok)
    return vals, dict(n_seeds=n, n_ok=int(ok.sum()), run_s=run_s,
                      compile_s=sum(r["compile_s"] for r in recs),
                      per_seed_s=run_s / n if n else math.nan,
                      n_steps_median=float(np.median(np.concatenate([r["n_steps"] for r in recs]))),
                      seeds=sorted({r["seed"] for r in recs}))


def msd(x):
    x = np.asarray(x, float)
    sd = float(np.std(x, ddof=1)) if len(x) > 1 else math.nan
    return dict(mean=float(np.mean(x)) if len(x) else math.nan, std=sd,
                se=sd / math.sqrt(len(x)) if len(x) > 1 else math.nan, n=len(x))


def versus(f, p):
    """Unpaired comparison of the fast scheme's summary with the paper scheme's."""
    d, se = f["mean"] - p["mean"], math.hypot(f["se"], p["se"])
    return dict(diff=d, se=se, z=d / se if se > 0 else math.nan,
                rel=d / abs(p["mean"]) if p["mean"] else math.nan)


def homogeneous(gdot, tw, dstrain):
    """Observables of the homogeneous (0-D, noise-free) curve on the same save grid."""
    o = jy.run_fluidity(gdot, tw, homogeneous=True, dstrain=dstrain).observables()
    return {k: float(np.asarray(o[k]).ravel()[0]) for k in ("S_max", "peak_stress", "strain_at_peak")}


def summarize_point(gdot, tw, runs, args):
    with jax.enable_x64(True):
        strain_max = float(jy.default_strain_max(jy.fluidity_params(gdot, tw)))
    row = dict(gdot=gdot, tw=tw, strain_max=strain_max, homogeneous=homogeneous(gdot, tw, args.dstrain))
    for method, recs in runs.items():
        vals, timing = pooled(recs, row["homogeneous"])
        row[method] = dict(timing=timing, stats={k: msd(v) for k, v in vals.items()},
                           per_seed={k: v.tolist() for k, v in vals.items()},
                           config=config(args, method))
    if all(m in row for m in METHODS):
        row["vs"] = {k: versus(row["fast"]["stats"][k], row["paper"]["stats"][k])
                     for k, _, _ in QUANTITIES}
    return row


# --------------------------------------------------------------------------- output

def pm(s, spec):
    return "–" if s is None else f"{fmt(s['mean'], spec)} ± {fmt(s['se'], '.2g')}"


def pct(x):
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:+.2g}%"


def vs_hom(method):
    """Cell: a scheme's mean relative to the homogeneous curve's value (where there is one)."""
    def cell(x):
        h = x["r"]["homogeneous"].get(x["key"])
        if method not in x["r"] or not h:
            return "–"
        return fmt(x["r"][method]["stats"][x["key"]]["mean"] / h - 1, "+.2e")
    return cell


def report(rows, args, runtime):
    stat_rows = []
    for r in rows:
        for key, label, _ in QUANTITIES:
            stat_rows.append(dict(r=r, key=key, label=label))
    st = lambda m: lambda x: pm(x["r"][m]["stats"][x["key"]], ".4g") if m in x["r"] else "–"
    vs = lambda f, spec: lambda x: fmt(x["r"]["vs"][x["key"]][f], spec) if "vs" in x["r"] else "–"
    cols = [("gdot", lambda x: f"{x['r']['gdot']:g}"), ("tw", lambda x: f"{x['r']['tw']:g}"),
            ("quantity", lambda x: x["label"]),
            ("fast (mean ± se)", st("fast")), ("paper (mean ± se)", st("paper")),
            ("Δ = fast − paper", vs("diff", "+.3g")), ("se(Δ)", vs("se", ".2g")),
            ("Δ / paper", lambda x: pct(x["r"]["vs"][x["key"]]["rel"]) if "vs" in x["r"] else "–"),
            ("z", vs("z", "+.2f")),
            ("homogeneous", lambda x: fmt(x["r"]["homogeneous"].get(x["key"]), ".6g")),
            ("fast / hom. − 1", vs_hom("fast")), ("paper / hom. − 1", vs_hom("paper"))]
    time_rows = [dict(r=r, m=m) for r in rows for m in METHODS if m in r]
    tm = lambda x: x["r"][x["m"]]["timing"]
    tcols = [("gdot", lambda x: f"{x['r']['gdot']:g}"), ("tw", lambda x: f"{x['r']['tw']:g}"),
             ("scheme", lambda x: x["m"]),
             ("settings", lambda x: (f"rtol {x['r'][x['m']]['config']['rtol']:g}" if x["m"] == "fast"
                                     else f"Dt {x['r'][x['m']]['config']['dt']:g}")),
             ("seeds (ok)", lambda x: f"{tm(x)['n_seeds']} ({tm(x)['n_ok']})"),
             ("s per seed", lambda x: fmt(tm(x)["per_seed_s"], ".3g")),
             ("run s", lambda x: fmt(tm(x)["run_s"], ".4g")),
             ("compile s", lambda x: fmt(tm(x)["compile_s"], ".3g")),
             ("median steps", lambda x: fmt(tm(x)["n_steps_median"], ".3g"))]
    def largest(keys):
        zs = [(abs(r["vs"][k]["z"]), k, r) for r in rows if "vs" in r for k in keys
              if math.isfinite(r["vs"][k]["z"])]
        if not zs:
            return "–"
        z, k, r = max(zs, key=lambda t: t[0])
        return f"{z:.2f} ({k} at gdot={r['gdot']:g}, tw={r['tw']:g}){' > 2' if z > 2 else ''}"
    stochastic = [k for k, _, _ in QUANTITIES if k not in DETERMINISTIC]
    batch_wall = sum(r[m]["timing"]["run_s"] + r[m]["timing"]["compile_s"]
                     for r in rows for m in METHODS if m in r)
    title = "Fast vs paper scheme at brittle, slow points" + (f" ({args.tag})" if args.tag else "")
    md = [f"# {title}", "",
          f"{datetime.datetime.now().isoformat(timespec='seconds')}; jaxyield {jy.__version__}, "
          f"jax {jax.__version__}, {jax.devices()[0]}; {args.streamlines} streamlines; "
          + "; ".join(f"{m} {seeds_of(args, m)} seeds" for m in args.methods)
          + f" per point, in batches of {args.batch}; fast rtol "
          f"{args.rtol:g}, paper Dt {args.dt:g}; save grid dstrain {args.dstrain:g}; default "
          f"eta 0.05, l0 1e-3, delta 0.01 and strain window; wall time of all batches "
          f"{batch_wall:.0f} s (this invocation {runtime:.0f} s; batches already on file are "
          f"reused)" + (" (quick smoke test)" if args.quick else ""), "",
          "## Per-seed observables", ""]
    md += table(stat_rows, cols)
    md += ["", "Means and standard errors (se = std/√n, std with ddof 1) over the seeds that "
           "finished OK; Δ = mean(fast) − mean(paper); se(Δ) = √(se_f² + se_p²); z = Δ / se(Δ) "
           "(|z| > 2: a difference unlikely to be seed noise); Δ / paper relative to the paper "
           "mean; homogeneous = the deterministic homogeneous curve (banding forbidden, adaptive "
           "Tsit5 at rtol 1e-10) on the same save grid, and fast / hom. − 1, paper / hom. − 1 "
           "each scheme's mean relative to it.  Drop share in one save: the share of the stress "
           "drop (peak to minimum) inside the save interval where S_max is read; near 1 the "
           "drop is narrower than the save grid and S_max, B_max are bounded by it.  The peak and its strain come before the "
           "banding instability, so their seed scatter is tiny and their z measures the "
           "schemes' deterministic time-stepping error, not a banding bias.  Independent noise: the fast scheme's batches use seed = "
           f"{SEED_BASE['fast']} + i, the paper scheme's {SEED_BASE['paper']} + i.", "",
           f"Grid: N = {args.streamlines} streamlines for both schemes (the published grid is "
           "N = 3000; S_max and B_max at N = 300 agree with N = 3000 to < 1%, so N = 300 is "
           "the fair grid for both).", "",
           "## Wall time (one CPU core)", ""]
    md += table(time_rows, tcols)
    md += ["", "s per seed = sum over batches of (wall − compile) / seeds; all seeds of a batch "
           "run in one vmapped call.", "",
           f"Largest |z| of the banding observables ({', '.join(stochastic)}): "
           f"{largest(stochastic)}.  Largest |z| of the pre-instability ones "
           f"({', '.join(DETERMINISTIC)}): {largest(DETERMINISTIC)} (see the note above: "
           "compare fast / hom. − 1 and paper / hom. − 1).", ""]
    return "\n".join(md)


def parse_point(s):
    g, tw = s.split(":")
    return float(g), float(tw)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=32, help="seeds per point of each scheme (default 32; see --fast-seeds)")
    ap.add_argument("--fast-seeds", type=int, default=None,
                    help="seeds per point of the fast scheme (default: --seeds); it costs about "
                         "1%% of the paper scheme, so more of its seeds shrink se(Δ) cheaply")
    ap.add_argument("--batch", type=int, default=8, help="seeds per run_fluidity call (default 8)")
    ap.add_argument("--points", nargs="+", type=parse_point, metavar="GDOT:TW",
                    help="points to run (default 1e-4:1e12 1e-4:1e10)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--streamlines", type=int, default=STREAMLINES)
    ap.add_argument("--rtol", type=float, default=FAST_RTOL, help="fast scheme's rtol (default 1e-5)")
    ap.add_argument("--dt", type=float, default=PAPER_DT, help="paper scheme's Dt (default 0.01)")
    ap.add_argument("--dstrain", type=float, default=jy.fluidity.DSTRAIN,
                    help="save-grid spacing in strain (default 0.01)")
    ap.add_argument("--tag", default="", help="suffix of the output files' names (variants)")
    ap.add_argument("--out", default="out", help="output folder (default out)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: gdot 1e-2, tw 1e8, 4 seeds in batches of 2, 50 streamlines")
    args = ap.parse_args(argv)
    if args.quick:
        args.points = args.points or QUICK_POINTS
        args.seeds, args.fast_seeds, args.batch, args.streamlines = 4, None, 2, 50
    points = args.points or POINTS
    stem = NAME + (f"_{args.tag}" if args.tag else "") + ("_quick" if args.quick else "")
    path = os.path.join(args.out, stem + ".batches.jsonl")
    os.makedirs(args.out, exist_ok=True)
    done = load_batches(path)

    t0 = time.perf_counter()
    log(f"points {points}, args {vars(args)}; {len(done)} batches already in {path}")
    rows = []
    for gdot, tw in points:
        rows.append(summarize_point(gdot, tw, run_point(gdot, tw, args, done, path), args))
        r = rows[-1]
        if "vs" in r:
            log(f"gdot={gdot:g} tw={tw:g}: " + ", ".join(
                f"z({k}) {v['z']:+.2f}" for k, v in r["vs"].items()))
    runtime = time.perf_counter() - t0

    text = report(rows, args, runtime)
    print(text)
    md_path = os.path.join(args.out, stem + ".md")
    json_path = write_report(md_path, text, dict(
        args={k: v for k, v in vars(args).items()}, points=points, seed_base=SEED_BASE,
        jaxyield=jy.__version__, jax=jax.__version__, device=str(jax.devices()[0]),
        runtime_s=runtime, rows=rows))
    log(f"wrote {md_path} and {json_path} ({runtime:.0f} s)")


if __name__ == "__main__":
    main()
