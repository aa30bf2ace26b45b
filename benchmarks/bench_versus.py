"""Phase diagrams end to end, this checkout against an earlier commit, on one machine.

The machines differ by up to 2.6x in speed from one day to the next, so a speed-up is a
ratio of two timings taken one after the other here: this script makes (once) a git
worktree of the base commit with its own virtual environment, then runs each case's CLI
command (``python -m jaxyield phase-diagram ... --json --quiet``) in a fresh process with
an empty compile cache, alternately in the base tree and in this one (base, new, base,
new, ... for --repeats > 1), and writes the ratios.

    python benchmarks/bench_versus.py [--base REV] [--cases fig5,fig3,...] [--repeats R]
                                      [--work DIR] [--out FILE]

Cases (--cases, comma-separated; default fig5,epm1e-2,fig3):
  fig5       EPM, 9 gdot (1e-4 ... 1e-2) x 9 ltilde (0.0562 ... 0.562), N = 20, M = 80000,
             window 3, 1 seed (Fig. 5 as scripts/fig5_epm.py runs it)
  fig5x4     the same at 4 seeds
  epm1e-2    one EPM point, gdot = 1e-2, ltilde = 0.0562, M = 80000, window 3, 1 seed
  fig3       fluidity, 9 gdot (1e-5 ... 1e-1) x 11 t_w (1e2 ... 1e12) x 10 seeds, N = 300
  sgrage     SGR ageing at x = 0.3, 7 gdot (1e-4 ... 1e-1) x 7 t_w (1e2 ... 1e10) x 4 seeds, M = 80000
             (the plane of scripts/fig_sgr_planes.py)
  sgrage1    the ageing plane at 1 seed a point (its runs are independent, one a device, so a
             seed count changes the time in proportion)
  si1b       SI Fig. 1 panel b: ageing at gdot = sqrt(2) 1e-3, 10 t_w (1e1 ... 1e10), M = 80000, at 5
             seeds a point (the caption's 50 take ten times as long a side)
  sgrquench  SGR after a quench, 7 gdot (1e-4 ... 1e-1) x 7 x0 (1.1 ... 10) x 4 seeds, M = 80000

Each row: the subprocesses' wall clocks (median over repeats), the sweeps' own wall_s
and compile_s from their JSON, and base / new.  The base tree's venv is made with the
base commit's own Makefile (``make venv``), so each side runs as its own README says.
Writes OUT (default out/bench_versus.md) and its .json; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from benchlib import fmt, make_log, ratio, table, write_report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASE = "688610d"
CASES = {
    "fig5": ("epm", ["--gdot", "1e-4:1e-2:9", "--ltilde", "0.0562:0.562:9", "--streamlines", "20",
                     "--elements", "80000", "--strain-max", "3", "--seeds", "1"]),
    "fig5x4": ("epm", ["--gdot", "1e-4:1e-2:9", "--ltilde", "0.0562:0.562:9", "--streamlines", "20",
                       "--elements", "80000", "--strain-max", "3", "--seeds", "4"]),
    "epm1e-2": ("epm", ["--gdot", "1e-2", "--ltilde", "0.0562", "--streamlines", "20", "--elements", "80000",
                        "--strain-max", "3", "--seeds", "1"]),
    "fig3": ("fluidity", ["--gdot", "1e-5:1e-1:9", "--tw", "1e2:1e12:11", "--seeds", "10",
                          "--streamlines", "300"]),
    "sgrage": ("sgr", ["--protocol", "age", "--gdot", "1e-4:1e-1:7", "--tw", "1e2:1e10:7", "--seeds", "4",
                       "--elements", "80000"]),
    "sgrage1": ("sgr", ["--protocol", "age", "--gdot", "1e-4:1e-1:7", "--tw", "1e2:1e10:7", "--seeds", "1",
                        "--elements", "80000"]),
    "si1b": ("sgr", ["--protocol", "age", "--gdot", "0.0014142135623730952", "--tw", "1e1:1e10:10", "--seeds", "5",
                     "--elements", "80000"]),
    "sgrquench": ("sgr", ["--protocol", "quench", "--gdot", "1e-4:1e-1:7", "--x0", "1.1,1.25,1.5,2,3,5,10",
                          "--seeds", "4", "--elements", "80000"]),
}
DEFAULT_CASES = "fig5,epm1e-2,fig3"
ENV = dict(os.environ, XLA_FLAGS="", OPENBLAS_NUM_THREADS="1")
log = make_log("bench-versus")

COLUMNS = [
    ("case", lambda r: r["case"]),
    ("base s (end to end)", lambda r: fmt(r["base"]["e2e_s"], ".1f")),
    ("new s (end to end)", lambda r: fmt(r["new"]["e2e_s"], ".1f")),
    ("base / new", lambda r: fmt(r["ratio"], ".2f") + "×" if r["ratio"] else "–"),
    ("base: sweep s, compile s", lambda r: f"{fmt(r['base']['wall_s'], '.1f')}, {fmt(r['base']['compile_s'], '.1f')}"),
    ("new: sweep s, compile s", lambda r: f"{fmt(r['new']['wall_s'], '.1f')}, {fmt(r['new']['compile_s'], '.1f')}"),
    ("note", lambda r: "; ".join(n for n in (r["base"]["note"], r["new"]["note"]) if n)),
]


def sh(cmd, cwd, **kw):
    log(f"({os.path.basename(cwd)}) {' '.join(cmd)}")
    return subprocess.run(cmd, cwd=cwd, check=True, **kw)


def base_tree(rev, work):
    """The worktree of ``rev`` under ``work`` with its venv made by its own Makefile."""
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = os.path.join(work, f"base-{sha}")
    if not os.path.isdir(tree):
        os.makedirs(work, exist_ok=True)
        sh(["git", "worktree", "add", "--detach", tree, sha], ROOT)
    if not os.path.exists(os.path.join(tree, ".venv", ".installed")):
        sh(["make", "venv"], tree, env=ENV)
    return tree, sha


def sweep(tree, model, args, timeout):
    """One CLI phase diagram in a fresh process of ``tree``'s venv, empty compile cache."""
    py = os.path.join(tree, ".venv", "bin", "python")
    with tempfile.TemporaryDirectory(prefix="bench_versus-") as tmp:
        cmd = [py, "-m", "jaxyield", "phase-diagram", model, *args, "--devices", "2",
               "--out", os.path.join(tmp, "pd"), "--cache-dir", os.path.join(tmp, "xla"), "--json", "--quiet"]
        log(f"({os.path.basename(tree)}) {' '.join(cmd[3:])}")
        t = time.perf_counter()
        try:
            p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env=ENV, timeout=timeout)
            rc, out, err = p.returncode, p.stdout, p.stderr
        except subprocess.TimeoutExpired:
            rc, out, err = None, "", f"timed out after {timeout} s"
        wall = time.perf_counter() - t
    try:
        res = json.loads(out)
    except ValueError:
        res = {}
    last = (err.strip().splitlines() or [""])[-1]
    note = "" if rc == 0 else f"rc {rc}: {last}"
    log(f"  -> {wall:.1f} s" + (f" ({note})" if note else ""))
    return dict(e2e_s=wall if res else None, wall_s=res.get("wall_s"), compile_s=res.get("compile_s"),
                n_failed=res.get("n_failed"), note=note)


def median_of(runs):
    out = dict(runs[-1])
    for k in ("e2e_s", "wall_s", "compile_s"):
        vals = [r[k] for r in runs if r[k] is not None]
        out[k] = statistics.median(vals) if vals else None
    out["repeats"] = [r["e2e_s"] for r in runs]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=BASE, help=f"the commit to compare against (default {BASE})")
    ap.add_argument("--cases", default=DEFAULT_CASES, help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each case on each side (median)")
    ap.add_argument("--work", default=os.path.join(ROOT, "out", "versus"), help="where the base worktree lives")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds a sweep may take")
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "bench_versus.md"))
    a = ap.parse_args()
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad or a.repeats < 1:
        print(f"bench_versus: error: unknown case(s) {', '.join(bad)} (choose from {', '.join(CASES)})" if bad
              else "bench_versus: error: --repeats must be >= 1", file=sys.stderr)
        return 2
    tree, sha = base_tree(a.base, a.work)
    new_sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
    rows = []
    for case in cases:
        model, args = CASES[case]
        runs = {"base": [], "new": []}
        for _ in range(a.repeats):
            for side, where in (("base", tree), ("new", ROOT)):
                runs[side].append(sweep(where, model, args, a.timeout))
        base, new = median_of(runs["base"]), median_of(runs["new"])
        rows.append(dict(case=case, model=model, args=args, base=base, new=new,
                         ratio=ratio(base["e2e_s"], new["e2e_s"])))
    text = (f"# This checkout ({new_sha}) against {sha}, end to end\n\n"
            + "\n".join(table(rows, COLUMNS)) + "\n")
    print(text)
    write_report(a.out, text, dict(command="python benchmarks/bench_versus.py " + " ".join(sys.argv[1:]),
                                   base=sha, new=new_sha, repeats=a.repeats, rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
