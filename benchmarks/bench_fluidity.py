"""Benchmark of the fluidity-model solvers: speed and accuracy against the paper's scheme.

Run from the repository root:

    .venv/bin/python benchmarks/bench_fluidity.py            # full benchmark (long)
    .venv/bin/python benchmarks/bench_fluidity.py --quick    # smoke test, about 2 minutes
    make bench                                            # the same as the first line

Useful options: --seeds N (default 10), --repeats N (default 3), --fair-grid N (default
300), --grid N (our grid, default 300), --skip-n3000, --seeds-n3000 N (default 2),
--skip-slow, --homogeneous-only (section 1 alone, about a minute), --out FILE (default
out/bench_fluidity.md; a .json is written next to it).

It prints one markdown table (also written to --out) with three sections:

1. homogeneous: the adaptive Tsit5 solve at rtol 1e-4 ... 1e-10 (through run_fluidity, and
   the jitted kernel with Tsit5 and with Kvaerno5, the earlier default solver), timed and
   compared with the closed form ``homogeneous_exact`` (max relative error of Sigma(gamma)).
2. banded: for each (gdot, tw) the paper's scheme (explicit Euler, Dt = 0.01) on its
   published grid of 3000 cells, on the fair grid (the reference for every comparison)
   and on 100 cells, then our method ("fast") at rtol 1e-3 ... 1e-6.  Noise paths differ
   between methods by construction, so the errors are measured in units of the
   reference's seed-to-seed scatter.
3. slow shear gdot = 1e-5, tw = 1e12: ours against the paper's scheme on the fair grid
   (run, or with --skip-slow estimated as its step count times the per-step cost of a
   1-seed paper run at the lowest gdot of section 2).

Timing: every configuration is called once to compile and warm up, then run --repeats
times; the table gives the median warm wall time over all seeds (vmapped together).  The
runs that take minutes (the 3000-cell grid and the slow paper run) are instead called
once and timed as wall_s - compile_s of that call.  Progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import datetime
import time

import jax
import jax.numpy as jnp
import numpy as np
from benchlib import fmt, make_log, ratio, table, timed, write_report

import jaxyield as jy

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

HOMOG_RTOLS = [1e-4, 1e-6, 1e-8, 1e-10]
HOMOG_CASES = [(1e-3, 1e12), (1e-5, 1e12)]
BANDED_CASES = [(1e-2, 1e6), (1e-2, 1e12), (1e-3, 1e6), (1e-3, 1e12)]
QUICK_CASES = [(1e-2, 1e6), (1e-2, 1e12)]
FAST_RTOLS = [1e-3, 1e-4, 1e-5, 1e-6]
PAPER_DT = 0.01          # the paper's explicit Euler step (solve_banded's default dt)
SLOW_CASE = (1e-5, 1e12)
SLOW_RTOL = 1e-5
TARGET_CASE = (1e-3, 1e12)


log = make_log("bench")


# --------------------------------------------------------------------------- running

def timed_warm(call, repeats):
    """Call once to compile/warm up, then ``repeats`` times; (last result, median wall_s)."""
    t = timed(call, repeats, warmup=1, wall=lambda res: res.wall_s)
    return t.last, t.median


def timed_once(call):
    """One call, timed as its run time without compilation (for runs taking minutes)."""
    res = call()
    return res, res.wall_s - res.compile_s


def paper_steps(gdot, strain_max, dstrain=0.01, dt=PAPER_DT):
    """Explicit Euler steps per seed of the paper scheme (as counted in _solve_paper)."""
    strain = jy.strain_grid(strain_max, dstrain)
    n_inner = max(round((strain[1] - strain[0]) / gdot / dt), 1)
    return n_inner * (len(strain) - 1)


# --------------------------------------------------------------------------- statistics

def seed_stats(res):
    """Per-run summary: means/stds over seeds of S_max and log10 B_max, mean curve."""
    o = res.observables()
    s = np.asarray(o["S_max"])
    b = np.log10(np.maximum(np.asarray(o["B_max"]), 1e-300))
    std = lambda x: float(np.std(x, ddof=1)) if len(x) > 1 else float("nan")
    return dict(
        S_mean=float(np.mean(s)), S_std=std(s), logB_mean=float(np.mean(b)), logB_std=std(b),
        mean_curve=np.mean(np.asarray(res.stress), axis=0),
        n_ok=int(np.sum(np.asarray(res.ok))), n_seeds=len(s),
        n_steps=int(np.max(np.asarray(res.n_steps))),
    )


def compare(st, ref):
    """Errors of a run against the reference, in units of the reference's seed scatter."""
    peak = float(np.max(ref["mean_curve"]))
    return dict(
        dS=ratio(abs(st["S_mean"] - ref["S_mean"]), ref["S_std"]),
        dB=ratio(abs(st["logB_mean"] - ref["logB_mean"]), ref["logB_std"]),
        curve_err=float(np.max(np.abs(st["mean_curve"] - ref["mean_curve"]))) / peak,
    )


def make_row(section, gdot, tw, method, grid, rtol, seeds, wall, note=""):
    return dict(section=section, gdot=gdot, tw=tw, method=method, grid=grid, rtol=rtol,
                seeds=seeds, wall_s=wall, per_seed_s=wall / seeds, speedup=None,
                S_mean=None, S_std=None, logB_mean=None, logB_std=None,
                dS=None, dB=None, curve_err=None, note=note)


def fill_stats(row, st, ref):
    row.update(S_mean=st["S_mean"], S_std=st["S_std"], logB_mean=st["logB_mean"],
               logB_std=st["logB_std"], n_steps=st["n_steps"])
    if ref is not None:
        row.update(compare(st, ref))
        row["speedup"] = ratio(ref["per_seed_s"], row["per_seed_s"])
        rel = abs(st["S_mean"] - ref["S_mean"]) / abs(ref["S_mean"])
        row["note"] = (row["note"] + "; " if row["note"] else "") + f"|ΔS_max|/S_max {rel:.1e}"
    if st["n_ok"] < st["n_seeds"]:
        row["note"] = (row["note"] + "; " if row["note"] else "") + \
            f"solver failed on {st['n_seeds'] - st['n_ok']}/{st['n_seeds']} seeds"


# --------------------------------------------------------------------------- sections

def bench_homogeneous(args):
    rows = []
    for gdot, tw in HOMOG_CASES:
        p = jy.fluidity_params(gdot, tw)
        strain_max = jy.default_strain_max(p)
        for rtol in HOMOG_RTOLS:
            log(f"homogeneous gdot={gdot:g} tw={tw:g} rtol={rtol:g}")
            res, wall = timed_warm(lambda: jy.run_fluidity(
                gdot, tw, homogeneous=True, rtol=rtol, strain_max=strain_max), args.repeats)
            exact = np.asarray(jy.homogeneous_exact(p, res.strain))
            err = np.max(np.abs(np.asarray(res.stress[0]) - exact) / np.abs(exact))
            row = make_row("homogeneous", gdot, tw, "homogeneous (Tsit5)", 1, rtol, 1, wall)
            row.update(curve_err=float(err), n_steps=int(res.n_steps[0]))
            if not bool(res.ok[0]):
                row["note"] = f"solver failed ({row['n_steps']} steps)"
            rows.append(row)
            # the kernel itself, jitted, with each solver (Kvaerno5: the earlier default)
            for solver in ("tsit5", "kvaerno5"):
                with jax.enable_x64(True):
                    grid = jnp.asarray(res.strain)
                    fn = jax.jit(lambda q, g, solver=solver, rtol=rtol: jy.solve_homogeneous(
                        q, g, rtol=rtol, atol=rtol, solver=solver))
                    t = timed(lambda: jax.block_until_ready(fn(p, grid)), max(args.repeats, 5), warmup=1)
                    cur, wall = t.last, t.median
                    err = np.max(np.abs(np.asarray(cur.stress) - exact) / np.abs(exact))
                row = make_row("homogeneous", gdot, tw, f"kernel, {solver}", 1, rtol, 1, wall)
                row.update(curve_err=float(err), n_steps=int(cur.n_steps))
                rows.append(row)
    return rows


def bench_banded_case(gdot, tw, args):
    """Rows for one (gdot, tw): the paper scheme on each grid, then ours at each rtol."""
    p = jy.fluidity_params(gdot, tw)
    strain_max = jy.default_strain_max(p)   # one strain grid for every method
    seeds = args.seeds
    run = lambda method, grid, rtol=None, k=seeds, scheme="kvaerno5": (lambda: jy.run_fluidity(
        gdot, tw, grid=grid, seeds=k, method=method, rtol=rtol, strain_max=strain_max,
        scheme=scheme))

    # Reference first: the paper scheme on the fair grid.
    log(f"banded gdot={gdot:g} tw={tw:g}: paper grid {args.fair_grid} (reference), {seeds} seeds")
    res, wall = timed_warm(run("paper", args.fair_grid), args.repeats)
    ref = seed_stats(res)
    ref["per_seed_s"] = wall / seeds
    ref_row = make_row("banded", gdot, tw, "paper", args.fair_grid, None, seeds, wall,
                       "reference")
    fill_stats(ref_row, ref, ref)

    rows = []
    if not args.skip_n3000:
        k = args.seeds_n3000
        log(f"banded gdot={gdot:g} tw={tw:g}: paper grid 3000, {k} seeds (timed once)")
        res, wall = timed_once(run("paper", 3000, k=k))
        row = make_row("banded", gdot, tw, "paper", 3000, None, k, wall,
                       "as published; timed once (wall - compile)")
        fill_stats(row, seed_stats(res), ref)
        rows.append(row)
    rows.append(ref_row)
    if args.fair_grid != 100:
        log(f"banded gdot={gdot:g} tw={tw:g}: paper grid 100, {seeds} seeds")
        res, wall = timed_warm(run("paper", 100), args.repeats)
        row = make_row("banded", gdot, tw, "paper", 100, None, seeds, wall)
        fill_stats(row, seed_stats(res), ref)
        rows.append(row)
    for rtol in FAST_RTOLS:
        log(f"banded gdot={gdot:g} tw={tw:g}: fast grid {args.grid} rtol={rtol:g}, {seeds} seeds")
        res, wall = timed_warm(run("fast", args.grid, rtol), args.repeats)
        row = make_row("banded", gdot, tw, "fast (ours)", args.grid, rtol, seeds, wall)
        fill_stats(row, seed_stats(res), ref)
        rows.append(row)
    log(f"banded gdot={gdot:g} tw={tw:g}: fast (euler scheme) grid {args.grid} rtol=1e-5")
    res, wall = timed_warm(run("fast", args.grid, 1e-5, scheme="euler"), args.repeats)
    row = make_row("banded", gdot, tw, "fast (ours, euler)", args.grid, 1e-5, seeds, wall)
    fill_stats(row, seed_stats(res), ref)
    rows.append(row)
    return rows


def paper_step_cost(gdot, tw, args):
    """Seconds per explicit Euler step of a 1-seed paper run on the fair grid (warm)."""
    strain_max = jy.default_strain_max(jy.fluidity_params(gdot, tw))
    log(f"slow: per-step cost of the paper scheme at gdot={gdot:g} tw={tw:g}, "
        f"grid {args.fair_grid}, 1 seed")
    _, wall = timed_warm(lambda: jy.run_fluidity(
        gdot, tw, grid=args.fair_grid, seeds=1, method="paper", strain_max=strain_max),
        args.repeats)
    return wall / paper_steps(gdot, strain_max)


def bench_slow(args, est_case):
    gdot, tw = SLOW_CASE
    p = jy.fluidity_params(gdot, tw)
    strain_max = jy.default_strain_max(p)
    log(f"slow gdot={gdot:g} tw={tw:g}: fast grid {args.grid} rtol={SLOW_RTOL:g}, 1 seed")
    res, wall = timed_warm(lambda: jy.run_fluidity(
        gdot, tw, grid=args.grid, seeds=1, rtol=SLOW_RTOL, strain_max=strain_max), args.repeats)
    ours = make_row("slow", gdot, tw, "fast (ours)", args.grid, SLOW_RTOL, 1, wall)
    ours_st = seed_stats(res)

    n_steps = paper_steps(gdot, strain_max)
    if args.skip_slow:
        step_cost = paper_step_cost(*est_case, args)
        paper = make_row("slow", gdot, tw, "paper", args.fair_grid, None, 1, step_cost * n_steps,
                         f"ESTIMATED: {n_steps:.3g} steps x {step_cost:.3g} s/step (1-seed run at "
                         f"gdot={est_case[0]:g} tw={est_case[1]:g})")
        paper["estimated"] = True
        fill_stats(ours, ours_st, None)
        ours["speedup"] = ratio(paper["per_seed_s"], ours["per_seed_s"])
        ours["note"] = "speed-up vs ESTIMATED paper time"
        return [paper, ours]

    log(f"slow gdot={gdot:g} tw={tw:g}: paper grid {args.fair_grid}, 1 seed "
        f"({n_steps:.3g} steps, minutes; timed once)")
    res_p, wall_p = timed_once(lambda: jy.run_fluidity(
        gdot, tw, grid=args.fair_grid, seeds=1, method="paper", strain_max=strain_max))
    paper = make_row("slow", gdot, tw, "paper", args.fair_grid, None, 1, wall_p,
                     "reference; timed once (wall - compile)")
    paper["estimated"] = False
    ref = seed_stats(res_p)
    ref["per_seed_s"] = wall_p
    fill_stats(paper, ref, ref)
    fill_stats(ours, ours_st, ref)
    return [paper, ours]


# --------------------------------------------------------------------------- targets

def targets(rows, args):
    lines = []
    g, tw = TARGET_CASE
    cand = [r for r in rows if r["section"] == "banded" and (r["gdot"], r["tw"]) == (g, tw)
            and r["method"].startswith("fast")]
    lines.append(f"Target 1, gdot={g:g} tw={tw:g}: ours >= 10x faster than the fair paper "
                 f"baseline (grid {args.fair_grid}) with |dS_max|/std <= 1 and "
                 f"|d log10 B_max|/std <= 1")
    met1 = []
    if not cand:
        lines.append("  not run (case not in this benchmark run)")
        met1 = None
    for r in cand:
        ok = r["speedup"] >= 10 and r["dS"] <= 1 and r["dB"] <= 1
        if ok:
            met1.append(r["rtol"])
        lines.append(f"  rtol={r['rtol']:g}: speed-up {r['speedup']:.1f}x, |dS|/std "
                     f"{r['dS']:.2f}, |dlogB|/std {r['dB']:.2f} -> {'PASS' if ok else 'fail'}")
    if met1 is not None:
        lines.append("  => " + (f"MET at rtol {', '.join(f'{x:g}' for x in met1)}" if met1
                                else "NOT MET"))

    g, tw = SLOW_CASE
    slow = [r for r in rows if r["section"] == "slow"]
    lines.append(f"Target 2, gdot={g:g} tw={tw:g}: ours <= 10 s and >= 100x faster than the "
                 f"paper scheme on the fair grid")
    met2 = None
    if slow:
        paper, ours = slow
        met2 = ours["wall_s"] <= 10 and ours["speedup"] >= 100
        est = " (paper time ESTIMATED)" if paper["estimated"] else ""
        lines.append(f"  ours {ours['wall_s']:.3g} s, paper {paper['wall_s']:.3g} s, speed-up "
                     f"{ours['speedup']:.0f}x{est} -> {'MET' if met2 else 'NOT MET'}")
    else:
        lines.append("  not run")
    return lines, dict(target1_met_at_rtol=met1, target2_met=met2)


# --------------------------------------------------------------------------- output

def pm(mean, std):
    if mean is None:
        return "–"
    return f"{mean:.4g} ± {fmt(std, '.2g')}"


def speed(r):
    return "–" if r["speedup"] is None or r.get("estimated") else f"{r['speedup']:.3g}x"


def est(r):
    return "~" if r.get("estimated") else ""


# (header, cell) of the table's columns, for benchlib.table
COLUMNS = [
    ("section", lambda r: r["section"]), ("gdot", lambda r: f"{r['gdot']:g}"),
    ("tw", lambda r: f"{r['tw']:g}"), ("method", lambda r: r["method"]),
    ("grid", lambda r: str(r["grid"])), ("rtol", lambda r: fmt(r["rtol"], "g")),
    ("seeds", lambda r: str(r["seeds"])), ("wall s", lambda r: est(r) + fmt(r["wall_s"])),
    ("per-seed s", lambda r: est(r) + fmt(r["per_seed_s"])), ("speed-up", speed),
    ("S_max (mean ± std)", lambda r: pm(r["S_mean"], r["S_std"])),
    ("log10 B_max (mean ± std)", lambda r: pm(r["logB_mean"], r["logB_std"])),
    ("|ΔS_max|/std", lambda r: fmt(r["dS"], ".2f")),
    ("|Δlog10 B_max|/std", lambda r: fmt(r["dB"], ".2f")),
    ("Σ err", lambda r: fmt(r["curve_err"], ".2e")), ("notes", lambda r: r["note"]),
]


NOTES = """Columns: wall s = median over warm repeats of the wall time of one call with all
seeds (vmapped); per-seed s = wall / seeds; speed-up = per-seed time of the reference
(the paper scheme on the fair grid, same case) / this row's per-seed time.
|ΔS_max|/std, |Δlog10 B_max|/std = |mean over seeds - reference mean| / reference seed
std (ddof 1); <= 1 means inside the paper's seed scatter.  Σ err: homogeneous rows, max
over strain of |Σ - Σ_exact| / Σ_exact; banded and slow rows, max over strain of
|mean-over-seeds Σ - reference mean-over-seeds Σ| / reference peak stress (all methods of a
case share one strain grid).  "~" marks an estimated time."""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="seeds 3, cases (1e-2,1e6) and (1e-2,1e12), grids 100, skip n3000 and slow")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3, help="warm timed repeats (median)")
    ap.add_argument("--fair-grid", type=int, default=300, help="paper scheme's fair grid")
    ap.add_argument("--grid", type=int, default=300, help="our (fast method's) grid")
    ap.add_argument("--skip-n3000", action="store_true", help="skip the published 3000-cell grid")
    ap.add_argument("--seeds-n3000", type=int, default=2)
    ap.add_argument("--skip-slow", action="store_true",
                    help="estimate the slow paper run at gdot=1e-5 instead of running it")
    ap.add_argument("--homogeneous-only", action="store_true", help="section 1 only (about a minute)")
    ap.add_argument("--out", default="out/bench_fluidity.md")
    args = ap.parse_args()
    cases = BANDED_CASES
    if args.quick:
        args.seeds, args.fair_grid, args.grid = 3, 100, 100
        args.skip_n3000 = args.skip_slow = True
        cases = QUICK_CASES

    t0 = time.perf_counter()
    log(f"devices {jax.devices()}, jax {jax.__version__}, args {vars(args)}")
    rows = bench_homogeneous(args)
    if args.homogeneous_only:
        target_lines, target_flags = ["(section 1 only)"], {}
    else:
        for gdot, tw in cases:
            rows += bench_banded_case(gdot, tw, args)
        # an estimate of the slow paper run scales the slowest benchmarked shear rate's cost
        est_case = min(cases, key=lambda c: (c[0], -c[1]))
        rows += bench_slow(args, est_case)
        target_lines, target_flags = targets(rows, args)
    runtime = time.perf_counter() - t0

    mode = "quick" if args.quick else ("homogeneous only" if args.homogeneous_only else "full")
    md = [f"# Fluidity benchmark ({mode})", "",
          f"{datetime.datetime.now().isoformat(timespec='seconds')}; device {jax.devices()[0]}; "
          f"jax {jax.__version__}; seeds {args.seeds}; repeats {args.repeats}; fair grid "
          f"{args.fair_grid}; our grid {args.grid}; paper Dt {PAPER_DT}; "
          f"benchmark runtime {runtime:.0f} s", ""]
    md += table(rows, COLUMNS) + ["", NOTES, "", "## Targets", "", "```"]
    md += target_lines + ["```", ""]
    text = "\n".join(md)
    print(text)

    json_path = write_report(args.out, text, dict(
        mode=mode, args=vars(args), device=str(jax.devices()[0]), jax=jax.__version__,
        runtime_s=runtime, rows=rows, targets=target_flags, target_summary=target_lines))
    log(f"wrote {args.out} and {json_path} ({runtime:.0f} s)")


if __name__ == "__main__":
    main()
