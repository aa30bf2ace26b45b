"""EPM speed against error: the paper's ensemble scheme and ours (method="fast") side by side.

Cases (gdot, ltilde) = (1e-2, 0.0562), (1e-2, 0.421), (1e-4, 0.0562), (1e-4, 0.421); the
paper scheme (Dt = 0.05, the reference) and ours at three accuracy settings (dl_max, h_max)
= (1e-2, 10) coarse, (2.5e-3, 10) unpredicted (the earlier default), (1e-2, 10)
with the stress jumps predicted (the default; also on the XLA yield queue, the others running
the default queue, native on the CPU), (5e-4, 1) fine.  Strain windows (saved every
0.005): 3.0 at gdot = 1e-2 (the brittle drop is at strain ~1.3, the steady state after),
2.0 at gdot = 1e-4 (drop at ~1.27 / peak at ~1.0, then part of the steady state).

Per row: wall time per run (warm: compilation excluded, done ahead of time; ours compiled
with jaxyield.epm_jit, the paper with jax.jit (that option does not change its speed); ours: median
of warm repeats of the whole K-seed batch, divided by K, since vmap runs our seeds one
after another; the paper: its K seeds in lockstep, divided by K, median of the reference
and the independent-seed run), equivalent element-updates per second (N M x the paper's
step count for that strain window, divided by the wall time), mean step count, and the
errors against the paper scheme, in units of the paper's seed scatter:

    dS   = |Δ mean S_max| / std_paper(S_max)
    dB   = |Δ mean log10 B_max| / std_paper(log10 B_max)
    dSig = max over strain of |Δ mean Σ(γ)| / std_paper(Σ(γ))  (the peak where that std is 0)

std_paper(Σ(γ)) is the RMS of the pointwise seed std over +-0.05 in strain: with K seeds
the pointwise std is itself noisy and near 0 wherever the seeds' curves happen to cross,
so a max over strain of the pointwise ratio is dominated by those points (column "dSig
pointwise", given too).

Each method's means are over the same number K of seeds, drawn from unrelated keys.  Pure
sampling noise gives dS, dB ~ sqrt(2/K) (0.7 at K = 4) and dSig a few times that (it is a
max over the window): the row "paper, independent seeds" (a second paper ensemble, unless
--no-floor) measures that floor.

At gdot = 1e-4 the paper scheme at M = 80000 is 4e5 steps a run (~10-20 min a seed here):
with --estimate-slow its time is measured over a short window (200 steps after a warm
call) and scaled by its step count ("estimated": from the initial state, where few or no
elements yield, so a lower bound); ours runs in full there (no errors: no reference).  The
errors at gdot = 1e-4 come from both methods at a reduced size the paper can afford
(--small-elements, default M = 2000), rows labelled with their M.

    python benchmarks/bench_epm.py [--elements M] [--seeds K] [--strain-max S] [--quick]
                                [--estimate-slow] [--cases 1,2,3,4] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from benchlib import fmt, make_log, ratio, table, timed, write_report

import jaxyield as jy
from jaxyield.compare import seed_std, smoothed_std
from jaxyield import epm

# kernels called directly here compute in float64; compiled kernels are kept in the
# persistent cache (~/.cache/jaxyield/xla or $JAXYIELD_CACHE_DIR) across invocations
jax.config.update("jax_enable_x64", True)
jy.enable_compilation_cache()

CASES = [(1e-2, 0.0562), (1e-2, 0.421), (1e-4, 0.0562), (1e-4, 0.421)]
# (name, dl_max, h_max, predict, lag_max): the default predicts the step's stress jumps
# (jaxyield.epm.FAST_DEFAULTS); "unpredicted" is the default before that
FAST = [("coarse", 1e-2, 10.0, 0.0, 1e-2), ("unpredicted", 2.5e-3, 10.0, 0.0, 2.5e-3),
        ("default", 1e-2, 10.0, 0.3, 2.5e-3), ("fine", 5e-4, 1.0, 0.0, 5e-4)]
# the rows above run the default yield queue (native on the CPU); the default setting also on the XLA queue
XLA_ROW = ("default, XLA queue", 1e-2, 10.0, 0.3, 2.5e-3)
N = 20
DT = 0.05
DSTRAIN = 0.005
SHORT_STEPS = 200
SMOOTH = 0.05  # strain half-width over which the paper's seed std of Σ is smoothed (RMS)
LONG_BATCH_S = 40.0  # a batch longer than this is repeated only twice


log = make_log("bench_epm")


def grid(window):
    n = max(2, int(round(window / DSTRAIN)))
    return jnp.asarray(np.linspace(0.0, n * DSTRAIN, n + 1))


def paper_steps(gdot, strain):
    return int(round(float(strain[-1]) / (gdot * DT)))


def compiled(p, strain, m, method, keys, **kw):
    """The K-seed batch of one method, compiled ahead of time (so no timing includes it)."""
    # the fast method needs its XLA option (jy.epm_jit), as run_epm compiles it
    jit = jy.epm_jit if method == "fast" else jax.jit
    f = jit(jax.vmap(lambda k: epm.solve_epm(p, k, strain, streamlines=N, elements=m,
                                             method=method, **kw)))
    t = time.perf_counter()
    exe = f.lower(keys).compile()
    return exe, time.perf_counter() - t


def timed_exe(exe, keys, repeats):
    """(result of the first run, median wall of the runs, all walls)."""
    t = timed(lambda: jax.block_until_ready(exe(keys)), repeats, long_s=LONG_BATCH_S)
    return t.first, t.median, t.walls


def stats(strain, r):
    o = jy.observables.summarize(strain, r.stress, r.banding, 0.3)
    s = np.asarray(o["S_max"])
    b = np.log10(np.maximum(np.asarray(o["B_max"]), 1e-300))
    curves = np.asarray(r.stress)
    sd = lambda x, axis=0: seed_std(x, axis)
    return dict(S=float(s.mean()), S_std=float(sd(s)), logB=float(b.mean()), logB_std=float(sd(b)),
                curve=curves.mean(0), curve_std=sd(curves, axis=0),
                ok=bool(np.all(np.asarray(r.ok))), steps=float(np.mean(np.asarray(r.n_steps))))


def errors(st, ref, strain):
    """dS, dB; dSig against the paper's seed std of Σ smoothed over +-SMOOTH in strain
    (with K seeds the pointwise std is itself noisy and comes near 0 wherever the seeds'
    curves cross, which would make a max over strain meaningless); dSig_raw: pointwise."""
    diff = np.abs(st["curve"] - ref["curve"])
    peak = np.max(ref["curve"])
    out = dict(dS=ratio(abs(st["S"] - ref["S"]), ref["S_std"]),
               dB=ratio(abs(st["logB"] - ref["logB"]), ref["logB_std"]))
    half = int(round(SMOOTH / DSTRAIN))
    for name, sd in (("dSig", smoothed_std(ref["curve_std"], half)), ("dSig_raw", ref["curve_std"])):
        e = diff / np.where(sd > 0, sd, peak)
        i = int(np.argmax(e))
        out[name], out[name + "_at"] = float(e[i]), float(strain[i])
    return out


def row(case, m, strain, method, setting, wall, st=None, ref=None, kind="measured", **extra):
    gdot, lt = case
    ps = paper_steps(gdot, strain)
    r = dict(gdot=gdot, ltilde=lt, M=m, window=float(strain[-1]), method=method, setting=setting,
             wall=wall, timing=kind, upd=N * m * ps / wall, paper_steps=ps, **extra)
    if st is not None:
        r.update({k: st[k] for k in ("S", "S_std", "logB", "logB_std", "ok", "steps")})
        if ref is not None:
            r.update(errors(st, ref, np.asarray(strain)))
    return r


def ensemble_block(case, m, strain, k, repeats, floor, estimate_only=False, estimate=False):
    """Rows for one case at one size: the paper scheme (in full, or estimated), then ours."""
    gdot, lt = case
    p = epm.epm_params(gdot, lt)
    keys_paper = jax.random.split(jax.random.PRNGKey(0), k)
    keys_floor = jax.random.split(jax.random.PRNGKey(2), k)
    keys_fast = jax.random.split(jax.random.PRNGKey(1), k)
    tag = f"gdot={gdot:g} ltilde={lt:g} M={m} window={float(strain[-1]):g}"
    rows, ref, paper_wall = [], None, None
    if not estimate_only:
        log(f"{tag}: paper scheme, {k} seeds, {paper_steps(gdot, strain)} steps a run")
        exe, tc = compiled(p, strain, m, "paper", keys_paper)
        r, w, _ = timed_exe(exe, keys_paper, 1)
        ref = stats(strain, r)
        walls = [w]
        if floor:
            log(f"{tag}: paper scheme, independent seeds")
            r2, w2, _ = timed_exe(exe, keys_floor, 1)
            walls.append(w2)
        paper_wall = float(np.median(walls)) / k
        rows.append(row(case, m, strain, "paper", f"Dt {DT:g}", paper_wall, ref, compile_s=tc,
                        walls=[x / k for x in walls]))
        if floor:
            rows.append(row(case, m, strain, "paper, independent seeds", f"Dt {DT:g}", w2 / k,
                            stats(strain, r2), ref))
    elif estimate:
        short = jnp.asarray([0.0, SHORT_STEPS * DT * gdot])
        log(f"{tag}: paper scheme over {SHORT_STEPS} steps (estimate)")
        exe, tc = compiled(p, short, m, "paper", keys_paper)
        jax.block_until_ready(exe(keys_paper))  # warm call
        _, w, walls = timed_exe(exe, keys_paper, repeats)
        per_step = w / (k * SHORT_STEPS)
        paper_wall = per_step * paper_steps(gdot, strain)
        rows.append(row(case, m, strain, "paper (estimated)", f"Dt {DT:g}", paper_wall,
                        kind=f"estimated: {1e3 * per_step:.3g} ms/step x steps",
                        ms_per_step=1e3 * per_step, steps=float(paper_steps(gdot, strain))))
    for name, dl, hm, pr, lag in FAST + [XLA_ROW]:
        queue = "xla" if "XLA" in name else None
        log(f"{tag}: ours, {name} (dl_max {dl:g}, h_max {hm:g}, predict {pr:g}, lag_max {lag:g}), {k} seeds")
        exe, tc = compiled(p, strain, m, "fast", keys_fast, dl_max=dl, h_max=hm, predict=pr, lag_max=lag,
                           queue=queue)
        r, w, walls = timed_exe(exe, keys_fast, repeats)
        st = stats(strain, r)
        rows.append(row(case, m, strain, f"ours, {name}", f"dl {dl:g}, h {hm:g}" + (f", predict {pr:g}, lag {lag:g}" if pr else ""), w / k, st, ref,
                        compile_s=tc, walls=[x / k for x in walls],
                        ratio=ratio(paper_wall, w / k)))
        log(f"{tag}: ours, {name}: {w / k:.3g} s/run (repeats {[round(x / k, 3) for x in walls]}), "
            f"ok={st['ok']}")
        if not st["ok"]:
            log(f"WARNING {tag} ours {name}: ok=False in some seed")
    return rows


def pm(r, key):
    return f"{fmt(r[key])} ± {fmt(r.get(key + '_std'), '.2g')}" if key in r else "–"


def at(r, key):
    return f"{fmt(r[key], '.2g')} ({r[key + '_at']:.3g})" if key in r else "–"


# (header, cell) of the table's columns, for benchlib.table
COLUMNS = [
    ("gdot", lambda r: f"{r['gdot']:g}"), ("ltilde", lambda r: f"{r['ltilde']:g}"),
    ("M", lambda r: str(r["M"])), ("window", lambda r: f"{r['window']:g}"),
    ("method", lambda r: r["method"]), ("setting", lambda r: r["setting"]),
    ("steps", lambda r: f"{r['steps']:.0f}" if "steps" in r else "–"),
    ("wall s/run", lambda r: f"{r['wall']:.3g}"), ("timing", lambda r: r["timing"]),
    ("equiv. element-updates/s", lambda r: f"{r['upd']:.2e}"),
    ("paper/ours wall", lambda r: fmt(r.get("ratio"))),
    ("S_max", lambda r: pm(r, "S")), ("log10 B_max", lambda r: pm(r, "logB")),
    ("dS", lambda r: fmt(r.get("dS"), ".2g")), ("dB", lambda r: fmt(r.get("dB"), ".2g")),
    ("dSig (at γ)", lambda r: at(r, "dSig")), ("dSig pointwise", lambda r: at(r, "dSig_raw")),
    ("ok", lambda r: "–" if "ok" not in r else ("yes" if r["ok"] else "**NO**")),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elements", type=int, default=80_000, help="M per streamline (N = 20)")
    ap.add_argument("--seeds", type=int, default=4, help="K seeds per method and row")
    ap.add_argument("--strain-max", type=float, default=None,
                    help="window for every case (default 3.0 at gdot 1e-2, 2.0 at 1e-4)")
    ap.add_argument("--small-elements", type=int, default=2000,
                    help="M of the gdot=1e-4 error rows (both methods, paper in full)")
    ap.add_argument("--repeats", type=int, default=3, help="warm repeats of our runs (median)")
    ap.add_argument("--estimate-slow", action="store_true",
                    help="estimate the paper scheme's time at gdot=1e-4, full M, from a short window")
    ap.add_argument("--no-floor", action="store_true",
                    help="skip the second paper ensemble (noise floor of the errors)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: M=2000 (1e-4 errors at M=500), 2 seeds, 2 repeats, short windows")
    ap.add_argument("--cases", default=None,
                    help="comma-separated case numbers 1-4 of CASES (default: all)")
    ap.add_argument("--out", default="out/bench_epm.md")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    if a.quick:
        m, m_small, k, repeats = 2000, 500, 2, 2
        windows = {1e-2: 1.6, 1e-4: 1.0}
        small_window = 0.4
    else:
        m, m_small, k, repeats = a.elements, a.small_elements, a.seeds, a.repeats
        windows = {1e-2: 3.0, 1e-4: 2.0}
        small_window = 2.0
    if a.strain_max is not None:
        windows = {g: a.strain_max for g in windows}
        small_window = a.strain_max
    floor = not a.no_floor
    cmd = "python benchmarks/bench_epm.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = []
    try:
        picks = None if a.cases is None else [int(i) for i in a.cases.split(",")]
        if picks is not None and not all(1 <= i <= len(CASES) for i in picks):
            raise ValueError
        cases = CASES if picks is None else [CASES[i - 1] for i in picks]
    except ValueError:
        ap.error(f"--cases must be numbers 1-{len(CASES)}, comma-separated (got {a.cases!r})")
    for case in cases:
        gdot, _ = case
        slow = gdot < 1e-3
        strain = grid(windows[gdot])
        rows += ensemble_block(case, m, strain, k, repeats, floor, estimate_only=slow,
                               estimate=a.estimate_slow)
        if slow:
            rows += ensemble_block(case, m_small, grid(small_window), k, repeats, floor)
        if case != cases[-1]:  # partial results survive an interrupted run
            write(a.out, cmd, rows, time.perf_counter() - t_start, m, m_small, k, repeats, final=False)
    total = time.perf_counter() - t_start
    text = write(a.out, cmd, rows, total, m, m_small, k, repeats, final=True)
    print(text)
    print(f"\ntotal wall {total:.0f} s")
    bad = [r for r in rows if r.get("ok") is False]
    if bad:
        print("WARNING: ok=False in: " + "; ".join(f"{r['gdot']:g}/{r['ltilde']:g} M={r['M']} {r['method']}"
                                                   for r in bad))
    log(f"wrote {a.out} ({total:.0f} s)")


def write(out, cmd, rows, total, m, m_small, k, repeats, final):
    """The markdown table (returned) and the JSON next to it."""
    notes = [
        f"# EPM benchmark: paper scheme (Dt = {DT}) against ours (method=\"fast\")"
        + ("" if final else " (PARTIAL: run still going or interrupted)"), "",
        f"`{cmd.strip()}` — N = {N}, M = {m} (gdot = 1e-4 error rows: M = {m_small}), K = {k} seeds "
        f"per method and row, strain saved every {DSTRAIN}; {platform.node() or 'host'}: "
        f"{os.cpu_count()} CPUs, jax {jax.__version__}, {time.strftime('%Y-%m-%d %H:%M')}; "
        f"total wall {total / 60:.1f} min.", "",
        "wall s/run: warm (compilation excluded, ahead of time; ours with jaxyield.epm_jit); ours: median of up to "
        f"{repeats} repeats of the K-seed batch / K (seeds run one after another); paper: K seeds "
        "in lockstep / K (median of the reference and the independent-seed ensemble); "
        f"estimated: {SHORT_STEPS} steps from the initial state (after a warm call) scaled to the "
        "window's step count (few yields there: a lower bound).  equiv. element-updates/s = "
        "N M x paper steps for the window / wall.  dS = |Δ mean S_max|/std_paper, dB = "
        "|Δ mean log10 B_max|/std_paper, dSig = max_γ |Δ mean Σ(γ)| / std_paper(Σ(γ)) (γ of "
        f"the max in brackets; std_paper(Σ) smoothed: RMS over ±{SMOOTH} in strain; 'dSig pointwise': "
        "unsmoothed, noisy where the seeds' curves cross); seed std with ddof 1.  Sampling noise alone: dS, dB ~ "
        f"sqrt(2/K) = {np.sqrt(2 / k):.2f}; the 'paper, independent seeds' rows measure the floor.",
        "",
    ]
    text = "\n".join(notes + table(rows, COLUMNS))
    write_report(out, text + "\n", dict(command=cmd, total_s=total, final=final, rows=rows))
    return text


if __name__ == "__main__":
    main()
