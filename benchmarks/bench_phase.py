"""Benchmark of whole phase diagrams: the paper's Fig. 3 and Fig. 5 planes, scaling, and
the paper scheme's estimated cost of Fig. 3.

Run from the repository root:

    .venv/bin/python benchmarks/bench_phase.py                # full benchmark (about 15 min on 2 cores)
    .venv/bin/python benchmarks/bench_phase.py --quick        # smoke test, a few minutes
    make bench-phase                                       # the same as the first line

Options: --out DIR (default out), --only fig3,fig5,scaling,balance,paper (sections),
--fig5-seeds4 (add Fig. 5 at 4 seeds: long), --devices D (default 2), --gdot/--tw/--seeds/
--streamlines (the Fig. 3 plane), --scaling-grid GDOT TW (repeatable), --compare-grid GDOT
TW, --balance-grid GDOT TW, --scaling-seeds, --scaling-streamlines, --timeout S.

Every sweep is one fresh subprocess running the CLI (``python -m jaxyield phase-diagram
... --json --quiet``) with its own empty --cache-dir and store, so JAX start-up, tracing
and compilation are included; ``--devices D`` forces D CPU devices (XLA_FLAGS cleared).
Each row gives the subprocess's wall clock ("end-to-end") and the sweep's own wall_s
from its JSON.  A failed subprocess is recorded (rc and stderr's last line) and skipped.

1. fig3: fluidity, 9 gdot (1e-5 ... 1e-1) x 11 t_w (1e2 ... 1e12) x 10 seeds, N = 300.
2. fig5: EPM, 9 gdot (1e-4 ... 1e-2) x 9 ltilde (0.0562 ... 0.562) x 1 seed, N = 20,
   M = 80000, strain window 3 (and 4 seeds with --fig5-seeds4).
3. scaling (fluidity, N = 300, 10 seeds): wall against the number of points (1, 2 x 5,
   the Fig. 3 plane) on D devices, then on the 2 x 5 grid against devices (1, 2) and Dask
   workers (--workers 1, 2: a LocalCluster, one device each).  Identical runs are
   measured once (the full-plane row is the fig3 run).
4. balance (fluidity, 9 x 5 points, 10 seeds, N = 300): 2 devices with members ordered by
   predicted cost and in grid order, against the sum of single-point costs (1 device, a
   point's seeds a chunk) halved; compilation excluded.
5. paper: the paper's scheme (explicit Euler, dt = 0.01, N = --streamlines, 1 seed) in
   this process at a few cheap points: time per step = (wall - compile) / steps of a warm
   call, median over points; the Fig. 3 plane's paper cost is then estimated as
   sum over points x seeds of (strain window / gdot / dt) steps x that time, in CPU-hours
   and as a ratio to the measured fig3 end-to-end wall.

Prints one markdown table and writes OUT/bench_phase.md and OUT/bench_phase.json.
Progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
from benchlib import fmt, make_log, ratio, table, timed, write_report

import jaxyield as jy

SECTIONS = ("fig3", "fig5", "scaling", "balance", "paper")
BALANCE_GRID = ("1e-5:1e-1:9", "1e4:1e12:5")
FIG3 = dict(gdot="1e-5:1e-1:9", tw="1e2:1e12:11", seeds=10, streamlines=300)
FIG5 = dict(gdot="1e-4:1e-2:9", ltilde="0.0562:0.562:9", streamlines=20, elements=80000,
            strain_max=3)
SCALING_GRIDS = [("1e-2", "1e8"), ("1e-3:1e-2:2", "1e4:1e12:5"), (FIG3["gdot"], FIG3["tw"])]
COMPARE_GRID = ("1e-3:1e-2:2", "1e4:1e12:5")
PAPER_POINTS = [(1e-1, 1e4), (1e-1, 1e12), (1e-2, 1e12)]
PAPER_DT = 0.01

QUICK_FIG3 = dict(gdot="1e-2:1e-1:2", tw="1e4:1e8:2", seeds=2, streamlines=48)
QUICK_FIG5 = dict(gdot="1e-3:1e-2:2", ltilde="0.0562:0.562:2", streamlines=20, elements=500,
                  strain_max=2)
QUICK_SCALING_GRIDS = [("1e-1", "1e4"), (QUICK_FIG3["gdot"], QUICK_FIG3["tw"])]

ENV = dict(os.environ, XLA_FLAGS="")  # no inherited device count: --devices decides
log = make_log("bench-phase")


# --------------------------------------------------------------------------- running

def n_values(spec):
    return len(jy.parse_values("values", spec))


def sweep(model, cli_args, *, devices=None, workers=None, timeout=None, extra=()):
    """One CLI phase diagram in a fresh subprocess: a row's measured fields."""
    where = ["--workers", str(workers)] if workers else ["--devices", str(devices)]
    with tempfile.TemporaryDirectory(prefix="bench_phase-") as tmp:
        cmd = [sys.executable, "-m", "jaxyield", "phase-diagram", model, *cli_args, *where,
               "--out", os.path.join(tmp, "pd"), "--cache-dir", os.path.join(tmp, "xla"),
               "--json", "--quiet", *extra]
        log(" ".join(cmd[3:]))
        t = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, env=ENV,
                               timeout=timeout, check=False)
            rc, stdout, stderr = p.returncode, p.stdout, p.stderr
        except subprocess.TimeoutExpired:
            rc, stdout, stderr = None, "", f"timed out after {timeout} s"
        wall = time.perf_counter() - t
    try:
        out = json.loads(stdout)
    except ValueError:
        out = {}
    last = (stderr.strip().splitlines() or [""])[-1]
    note = "" if rc == 0 else f"FAILED ({'no rc' if rc is None else f'rc {rc}'}): {last}"
    if out and rc == 1:  # the sweep finished, some of its runs failed
        note = last
    log(f"  -> {wall:.1f} s end-to-end" + (f"; {note}" if note else ""))
    return dict(e2e_s=wall if out else None, wall_s=out.get("wall_s"), compile_s=out.get("compile_s"),
                n_computed=out.get("n_computed"), rc=rc, note=note)


def fluidity_args(gdot, tw, seeds, streamlines):
    return ["--gdot", gdot, "--tw", tw, "--seeds", str(seeds), "--streamlines", str(streamlines)]


def make_row(section, case, model, points, seeds, streamlines, devices=None, workers=None):
    return dict(section=section, case=case, model=model, points=points, seeds=seeds,
                streamlines=streamlines, devices=devices, workers=workers, e2e_s=None,
                wall_s=None, n_computed=None, speedup=None, note="")


class Runner:
    """Runs fluidity sweeps, measuring each distinct configuration once."""

    def __init__(self, args):
        self.args, self.done = args, {}

    def fluidity(self, section, gdot, tw, seeds, streamlines, devices=None, workers=None):
        points = n_values(gdot) * n_values(tw)
        row = make_row(section, f"{n_values(gdot)} gdot x {n_values(tw)} tw", "fluidity", points,
                       seeds, streamlines, devices, workers)
        key = (gdot, tw, seeds, streamlines, devices, workers)
        if key in self.done:
            row.update(self.done[key][0])
            row["note"] = f"= the {self.done[key][1]} run" + ("; " + row["note"] if row["note"] else "")
        else:
            res = sweep("fluidity", fluidity_args(gdot, tw, seeds, streamlines),
                        devices=devices, workers=workers, timeout=self.args.timeout)
            self.done[key] = (res, section)
            row.update(res)
        return row


# --------------------------------------------------------------------------- sections

def bench_fig3(args, runner):
    return [runner.fluidity("fig3", args.gdot, args.tw, args.seeds, args.streamlines,
                            devices=args.devices)]


def bench_fig5(args):
    c = args.fig5
    g, a = n_values(c["gdot"]), n_values(c["ltilde"])
    cli_args = [f"--{k.replace('_', '-')}={v}" for k, v in c.items()]
    rows = []
    for seeds in (1, 4) if args.fig5_seeds4 else (1,):
        row = make_row("fig5", f"{g} gdot x {a} ltilde, M = {c['elements']}, strain {c['strain_max']}",
                       "epm", g * a, seeds, c["streamlines"], args.devices)
        row.update(sweep("epm", cli_args + ["--seeds", str(seeds)], devices=args.devices,
                         timeout=args.timeout))
        rows.append(row)
    return rows


def bench_scaling(args, runner):
    k, n = args.scaling_seeds, args.scaling_streamlines
    rows = [runner.fluidity("scaling: points", g, tw, k, n, devices=args.devices)
            for g, tw in args.scaling_grid]
    g, tw = args.compare_grid
    base = runner.fluidity("scaling: devices", g, tw, k, n, devices=1)
    rows.append(base)
    rows.append(runner.fluidity("scaling: devices", g, tw, k, n, devices=2))
    for w in (1, 2):
        rows.append(runner.fluidity("scaling: workers", g, tw, k, n, workers=w))
    for r in rows[len(args.scaling_grid):]:
        r["speedup"] = ratio(base["e2e_s"], r["e2e_s"])
    return rows


def paper_step_cost(args):
    """Seconds per explicit Euler step of the paper scheme (warm, 1 seed): rows, median."""
    rows, costs = [], []
    points = PAPER_POINTS[:1] if args.quick else PAPER_POINTS
    for i, (g, tw) in enumerate(points):
        log(f"paper scheme gdot={g:g} tw={tw:g} N={args.streamlines} dt={PAPER_DT}" +
            (" (first call compiles)" if i == 0 else ""))
        call = lambda g=g, tw=tw: jy.run("fluidity", g, tw, method="paper",
                                         streamlines=args.streamlines, seeds=1, dt=PAPER_DT)
        t = timed(call, 1, warmup=1 if i == 0 else 0, wall=lambda r: r.wall_s - r.compile_s)
        steps = int(t.last.n_steps[0])
        costs.append(t.median / steps)
        row = make_row("paper", f"gdot={g:g} tw={tw:g}, dt={PAPER_DT}", "fluidity (paper)", 1, 1,
                       args.streamlines, 1)
        row.update(wall_s=t.median, note=f"{steps} steps, {costs[-1]:.3g} s/step (warm)")
        rows.append(row)
    return rows, statistics.median(costs)


def paper_estimate(args, step_s):
    """Estimated paper-scheme seconds for the fig3 plane: sum of steps x step_s."""
    model = jy.get_model("fluidity")
    steps = 0.0
    with jax.enable_x64(True):  # default_strain_max evaluates the closed form in float64
        for g in jy.parse_values("gdot", args.gdot):
            for tw in jy.parse_values("tw", args.tw):
                sm = model.default_strain_max(jy.fluidity_params(g, tw))
                steps += args.seeds * sm / g / PAPER_DT
    return steps, steps * step_s


def bench_paper(args, fig3):
    rows, step_s = paper_step_cost(args)
    steps, est = paper_estimate(args, step_s)
    g, a = n_values(args.gdot), n_values(args.tw)
    row = make_row("paper", f"fig3 plane {g} x {a}, ESTIMATED", "fluidity (paper)", g * a,
                   args.seeds, args.streamlines, 1)
    measured = fig3["e2e_s"] if fig3 else None
    row.update(e2e_s=est, speedup=ratio(est, measured),
               note=f"~{steps:.3g} steps x {step_s:.3g} s/step = {est / 3600:.3g} CPU-h"
                    + ("" if measured else "; fig3 not measured in this run"))
    row["estimated"] = True
    rows.append(row)
    summary = dict(step_s=step_s, steps=steps, estimate_s=est, cpu_hours=est / 3600,
                   fig3_e2e_s=measured, ratio=ratio(est, measured))
    return rows, summary


# --------------------------------------------------------------------------- output

def seconds(r, x):
    """``fmt(x)``, marked "~" on an estimated row."""
    return ("~" if r.get("estimated") and x is not None else "") + fmt(x)


# (header, cell) of the table's columns, for benchlib.table
COLUMNS = [
    ("section", lambda r: r["section"]), ("case", lambda r: r["case"]),
    ("model", lambda r: r["model"]), ("points", lambda r: str(r["points"])),
    ("seeds", lambda r: str(r["seeds"])), ("N", lambda r: str(r["streamlines"])),
    ("devices", lambda r: fmt(r["devices"], "d")), ("workers", lambda r: fmt(r["workers"], "d")),
    ("end-to-end s", lambda r: seconds(r, r["e2e_s"])),
    ("sweep wall_s", lambda r: seconds(r, r["wall_s"])),
    ("s / point", lambda r: seconds(r, ratio(r["e2e_s"], r["points"]))),
    ("runs", lambda r: fmt(r["n_computed"], "d")),
    ("speed-up", lambda r: fmt(r["speedup"], ".3g") + ("x" if r["speedup"] else "")),
    ("notes", lambda r: r["note"]),
]

NOTES = """Columns: end-to-end s = wall clock of the CLI subprocess (Python and JAX start-up,
tracing, compilation with an empty cache, the sweep, output); sweep wall_s = the sweep's own
wall time from its JSON; s / point = end-to-end / points; runs = (point, seed) members
computed.  Speed-up: scaling rows, end-to-end of the 1-device row / this row's; the paper
estimate row, estimated paper-scheme time / measured fig3 end-to-end.  paper rows: one warm
1-seed call in this process (wall - compile).  "~" marks an estimate."""


def bench_balance(args):
    """Cost balance of lockstep batches: the plane on 2 devices ordered by predicted cost
    (the default) and in grid order, against the sum of single-point costs (1 device, one
    point's seeds a chunk: each chunk is one point run alone) halved for 2 devices.
    Compilation is taken out (the sweep's compile_s)."""
    g, tw = args.balance_grid
    k, n = args.scaling_seeds, args.scaling_streamlines
    rows = []
    for devices, order in ((1, "cost"), (2, "cost"), (2, "grid")):
        row = make_row("balance", f"{n_values(g)} gdot x {n_values(tw)} tw, order {order}", "fluidity",
                       n_values(g) * n_values(tw), k, n, devices)
        row.update(sweep("fluidity", fluidity_args(g, tw, k, n), devices=devices, timeout=args.timeout,
                         extra=("--order", order)))
        rows.append(row)
    run_s = [None if r["wall_s"] is None else r["wall_s"] - (r["compile_s"] or 0.0) for r in rows]
    ideal = None if run_s[0] is None else run_s[0] / 2
    rows[0]["note"] = (f"sum of single-point costs {fmt(run_s[0])} s (compile excluded)")
    for r, t in zip(rows[1:], run_s[1:]):
        r["speedup"] = ratio(ideal, t)
        r["note"] = f"run {fmt(t)} s vs ideal {fmt(ideal)} s (half the single-point sum); speed-up = ideal / run"
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out", help="output folder (default out)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test)")
    ap.add_argument("--only", default=",".join(SECTIONS), help="sections, comma-separated: "
                    + ",".join(SECTIONS) + " (default all)")
    ap.add_argument("--fig5-seeds4", action="store_true", help="also Fig. 5 at 4 seeds (long)")
    ap.add_argument("--devices", type=int, default=2, help="CPU devices of a sweep (default 2)")
    ap.add_argument("--gdot", default=None, help=f"fig3 gdot values (default {FIG3['gdot']})")
    ap.add_argument("--tw", default=None, help=f"fig3 t_w values (default {FIG3['tw']})")
    ap.add_argument("--seeds", type=int, default=None, help="fig3 seeds (default 10)")
    ap.add_argument("--streamlines", type=int, default=None,
                    help="fig3 and paper-scheme streamlines (default 300)")
    ap.add_argument("--scaling-grid", nargs=2, action="append", metavar=("GDOT", "TW"),
                    help="a grid of the points scaling (repeatable; default 1 point, 2 x 5, fig3)")
    ap.add_argument("--compare-grid", nargs=2, metavar=("GDOT", "TW"), default=None,
                    help="the grid of the devices/workers rows (default 2 x 5)")
    ap.add_argument("--scaling-seeds", type=int, default=None, help="default 10")
    ap.add_argument("--scaling-streamlines", type=int, default=None, help="default 300")
    ap.add_argument("--balance-grid", nargs=2, metavar=("GDOT", "TW"), default=None,
                    help=f"the grid of the balance rows (default {BALANCE_GRID[0]} x {BALANCE_GRID[1]})")
    ap.add_argument("--timeout", type=float, default=None, help="seconds a subprocess may take")
    args = ap.parse_args()
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = sorted(set(only) - set(SECTIONS))
    if bad:
        ap.error(f"--only: unknown section(s) {', '.join(bad)} (choose from {', '.join(SECTIONS)})")
    fig3 = QUICK_FIG3 if args.quick else FIG3
    for k, v in fig3.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.fig5 = QUICK_FIG5 if args.quick else FIG5
    args.scaling_grid = args.scaling_grid or (QUICK_SCALING_GRIDS if args.quick else SCALING_GRIDS)
    args.compare_grid = tuple(args.compare_grid or (args.scaling_grid[-1] if args.quick
                                                    else COMPARE_GRID))
    args.balance_grid = tuple(args.balance_grid or (args.compare_grid if args.quick else BALANCE_GRID))
    args.scaling_seeds = args.scaling_seeds or args.seeds
    args.scaling_streamlines = args.scaling_streamlines or args.streamlines

    t0 = time.perf_counter()
    log(f"{os.cpu_count()} CPUs, jax {jax.__version__}, sections {only}, args {vars(args)}")
    runner = Runner(args)
    rows, paper = [], None
    fig3_row = None
    if "fig3" in only:
        fig3_row = bench_fig3(args, runner)[0]
        rows.append(fig3_row)
    if "fig5" in only:
        rows += bench_fig5(args)
    if "scaling" in only:
        rows += bench_scaling(args, runner)
    if "balance" in only:
        rows += bench_balance(args)
    if "paper" in only:
        paper_rows, paper = bench_paper(args, fig3_row)
        rows += paper_rows
    runtime = time.perf_counter() - t0

    mode = "quick" if args.quick else "full"
    md = [f"# Phase-diagram benchmark ({mode})", "",
          (f"{datetime.datetime.now().isoformat(timespec='seconds')}; {os.cpu_count()} CPUs; "
           f"jax {jax.__version__}; jaxyield {jy.__version__}; sections {', '.join(only)}; "
           f"benchmark runtime {runtime:.0f} s"), ""]
    md += table(rows, COLUMNS) + ["", NOTES, ""]
    if paper is not None:
        md += [(f"Paper scheme (explicit Euler, dt = {PAPER_DT}, N = {args.streamlines}) on the "
                f"fig3 plane ({args.gdot} x {args.tw} x {args.seeds} seeds): "
                f"{paper['step_s']:.3g} s/step x {paper['steps']:.3g} steps = "
                f"~{paper['cpu_hours']:.3g} CPU-hours; estimate / measured fig3 end-to-end = "
                f"{fmt(paper['ratio'], '.3g')}"), ""]
    text = "\n".join(md)
    print(text)

    path = os.path.join(args.out, "bench_phase.md")
    json_path = write_report(path, text, dict(
        mode=mode, args=vars(args), sections=only, cpus=os.cpu_count(), jax=jax.__version__,
        runtime_s=runtime, rows=rows, paper_estimate=paper))
    log(f"wrote {path} and {json_path} ({runtime:.0f} s)")


if __name__ == "__main__":
    main()
