"""SGR speed against error: the paper's scheme and ours (method="fast") side by side.

One case per protocol at gdot = 1e-2 (so the paper's step is exactly Dt = 0.05 = eta:
10 steps a saved interval of 0.005 in strain), N = 20 streamlines, strain window 4.0
(the stress peak is at strain ~2.0-2.2, the drop after it):

* quench, x0 = 1.5 (brittle) and cool, alpha = 1e-2 (from x0 = 5), both athermal, and
  age, t_w = 1e4 at x = 0.3 (thermal; the peak is at ~1.8): each with the paper scheme
  (Dt = 0.05, the reference), a second paper ensemble on independent seeds (the noise
  floor), and ours at four accuracy settings (dl_max, h_max, predict, lag_max):
  (1e-2, 10, 0, 1e-2) coarse, (2.5e-3, 10, 0, 2.5e-3) unpredicted (the earlier
  default), (1e-2, 10, 0.3, 2.5e-3) default (jaxyield.sgr.FAST_DEFAULTS: the step's
  stress jumps predicted), (5e-4, 1, 0, 5e-4) fine.  --cases picks a subset.
  Ageing's default has lag_max 1e-3 (jaxyield.sgr.AGE_FAST_DEFAULTS).  The four settings
  run on the XLA yield queue (queue="xla"), and every case adds the row "ours, default,
  native queue": the same settings on the native queue (jaxyield._native: thermal for
  ageing, athermal for quench and cooling), at both sizes, so the two queues' speeds and
  errors stand side by side at one physics.

Per row: wall time per run (warm: Run.wall_s - Run.compile_s, so compilation is excluded;
a batch of K seeds divided by K; the paper: median of the reference and the
independent-seed ensemble; ours: median of up to --repeats warm batches, a batch over
LONG_BATCH_S timed once), equivalent element-updates per second (N M x the paper's step
count for the window, divided by the wall time), mean step count, and errors against the
paper scheme in units of the paper's seed std (ddof 1):

    dS     = |Δ mean S_max| / std_paper(S_max)
    dB     = |Δ mean log10 B_max| / std_paper(log10 B_max)
    dΣpk, dγpk, dγdrop: the same for the peak stress, its strain and the drop strain
           (strain of the steepest stress drop, the midpoint of that saved interval)
    dSig   = RMS over the saved strains (γ > 0) of |Δ mean Σ(γ)| / s(γ), s(γ) the paper's
             seed std of Σ smoothed (RMS over ±0.05 in strain) and floored at G gdot Dt
             (the stress the paper's scheme loads in one step, its resolution; in the
             elastic loading all seeds agree and the pointwise std is ~0); column
             "dSig max (at γ)": the max over strain of the same ratio, and where.

Sampling noise alone gives dS, dB, ... ~ sqrt(2/K) (0.5 at K = 8): the row "paper,
independent seeds" measures that floor.  Caution with B: in a brittle drop the paper's B
readout at Dt = 0.05 saturates (the most one step's yields can give, ~218 in the design
notes), so there its B_max is a bound, not a reference (the findings say whether the
paper's B_max came near it); the peak and drop strains are the robust comparisons.

At M = --big-elements (default 80000) the paper's cost is estimated: one seed over
SHORT_STEPS steps from the initial state (after a warm call), scaled to the window's step
count (few yields there: a lower bound), and that lower bound times the ratio measured /
estimated of the paper's full run at M = --elements ("yield-corrected", assuming the
yields' share of the cost carries over); ours is measured for one seed at the default
setting; the paper's full run is measured too for one seed (unless --no-big-paper, or its
estimate exceeds --big-budget), which checks the estimate (no errors there: one seed each).

    python benchmarks/bench_sgr.py [--quick] [--seeds K] [--elements M] [--out DIR] [--repeats R]
                                [--big-elements M] [--big-budget S] [--strain-max S]
                                [--no-floor] [--cases quench,cool,age] [--no-big-paper]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import jax
import numpy as np
from benchlib import fmt, make_log, ratio, table, timed, write_report

import jaxyield as jy
from jaxyield.compare import drop_strain, seed_std, smoothed_std
from jaxyield import sgr

jy.enable_compilation_cache()

GDOT = 1e-2
N = 20
DT = sgr.PAPER_DT            # 0.05
DSTRAIN = sgr.DSTRAIN        # 0.005
G = 1.0
CASES = [  # (protocol, annealing value, label, extra run options, window)
    ("quench", 1.5, "quench x0=1.5", {}, 4.0),
    ("cool", 1e-2, "cool alpha=1e-2 (x0=5)", {}, 4.0),
]
AGE = ("age", 1e4, "age tw=1e4 x=0.3", {"x": 0.3}, 4.0)
# (name, dl_max, h_max, predict, lag_max)
FAST = [("coarse", 1e-2, 10.0, 0.0, 1e-2), ("unpredicted", 2.5e-3, 10.0, 0.0, 2.5e-3),
        ("default", 1e-2, 10.0, 0.3, 2.5e-3), ("fine", 5e-4, 1.0, 0.0, 5e-4)]
DEFAULT = FAST[2]
assert dict(zip(("dl_max", "h_max", "predict", "lag_max"), DEFAULT[1:])) == sgr.FAST_DEFAULTS
SEED_PAPER, SEED_FLOOR, SEED_OURS = 0, 1, 2   # jy.run's seed: keys split from PRNGKey(seed)
SHORT_STEPS = 200
SMOOTH = 0.05          # strain half-width of the RMS smoothing of the paper's seed std of Σ
LONG_BATCH_S = 20.0    # a warm batch longer than this is timed once
B_SATURATION = 218.0   # the paper's B readout bound at Dt = 0.05 in a brittle drop (design notes)
BIG_BUDGET_S = 600.0   # skip ours at --big-elements if its predicted time exceeds this

log = make_log("bench_sgr")


def warm(r):
    """A Run's wall time without its compilation."""
    return r.wall_s - r.compile_s


def run(case, method, m, k, seed, window, **opts):
    protocol, value, _, extra, _ = case
    return jy.run("sgr", GDOT, value, protocol=protocol, method=method, streamlines=N, elements=m,
                  seeds=k, seed=seed, strain_max=window, **extra, **opts)


def setting(dl, hm, pr, lag=None):
    return f"dl {dl:g}, h {hm:g}" + (f", predict {pr:g}" if pr else "") + ("" if lag is None else f", lag {lag:g}")


def queue_opts(case):
    """The settings rows run the XLA yield queue (the default picks the native one)."""
    return dict(queue="xla")


def fast_rows(case):
    """The settings rows of a case: FAST, with ageing's own default lag_max."""
    if case[0] != "age":
        return FAST
    lag = sgr.AGE_FAST_DEFAULTS["lag_max"]
    return [(n, dl, hm, pr, lag if n == "default" else lg) for n, dl, hm, pr, lg in FAST]


def default_row(case):
    return next(r for r in fast_rows(case) if r[0] == "default")


def native_default(case, m, k, window, repeats):
    """The default settings on the native queue: (runs, warm wall of a batch, warm walls,
    the setting, the queue that ran)."""
    _, dl, hm, pr, lag = default_row(case)
    rf, w, ws = timed_batch(lambda: run(case, "fast", m, k, SEED_OURS, window, queue="native"), repeats)
    assert all(rf.config[k] == v for k, v in dict(dl_max=dl, h_max=hm, predict=pr, lag_max=lag).items()), rf.config
    return rf, w, ws, setting(dl, hm, pr, lag), rf.config["queue"]


def paper_steps(window):
    """The paper scheme's step count for a window (its step is dstrain/gdot over the
    nearest whole number of Dt, as in _ensemble.solve_paper)."""
    per_save = max(1, round(DSTRAIN / (GDOT * DT)))
    return per_save * int(np.ceil(window / DSTRAIN - 1e-9))


def stats(r):
    o = r.observables()
    stress = np.asarray(r.stress)
    strain = np.asarray(r.strain)
    sd = lambda x, axis=0: seed_std(x, axis)
    b = np.asarray(o["B_max"])
    per_seed = dict(S=np.asarray(o["S_max"]), logB=np.log10(np.maximum(b, 1e-300)),
                    peak=np.asarray(o["peak_stress"]), gpk=np.asarray(o["strain_at_peak"]),
                    gdrop=drop_strain(strain, stress))
    st = dict(K=int(stress.shape[0]), ok=bool(np.all(r.ok)), steps=float(np.mean(r.n_steps)),
              B_max_seeds=b, curve=stress.mean(0), curve_std=sd(stress, axis=0), strain=strain)
    for key, v in per_seed.items():
        st[key], st[key + "_std"] = float(v.mean()), float(sd(v))
        st[key + "_seeds"] = v
    return st


ERR_KEYS = [("dS", "S"), ("dB", "logB"), ("dPk", "peak"), ("dGpk", "gpk"), ("dGdrop", "gdrop")]


def errors(st, ref):
    out = {name: ratio(abs(st[key] - ref[key]), ref[key + "_std"]) for name, key in ERR_KEYS}
    strain = ref["strain"]
    n = min(st["curve"].size, ref["curve"].size)
    s = np.maximum(smoothed_std(ref["curve_std"], round(SMOOTH / DSTRAIN)), G * GDOT * DT)[1:n]
    e = np.abs(st["curve"][:n] - ref["curve"][:n])[1:] / s
    i = int(np.argmax(e))
    out.update(dSig=float(np.sqrt(np.mean(e**2))), dSig_max=float(e[i]), dSig_max_at=float(strain[1 + i]))
    return out


def row(case, m, window, method, setting, wall, st=None, ref=None, timing="measured", **extra):
    ps = paper_steps(window)
    r = dict(case=case[2], protocol=case[0], annealing=case[1], gdot=GDOT, M=m, window=window,
             method=method, setting=setting, wall=wall, timing=timing, paper_steps=ps,
             upd=None if wall is None else N * m * ps / wall, **extra)
    if st is not None:
        r.update({k: v for k, v in st.items() if k not in ("curve", "curve_std", "strain")})
        r["curve_mean_every_0.05"] = st["curve"][::10]
        if ref is not None:
            r.update(errors(st, ref))
    return r


def timed_batch(fn, repeats):
    """(first Run, median warm wall of the batch, warm walls): timed once, then repeats-1
    more if the first warm batch took under LONG_BATCH_S."""
    t = timed(fn, 1, wall=warm)
    walls = list(t.walls)
    if repeats > 1 and walls[0] <= LONG_BATCH_S:
        walls += timed(fn, repeats - 1, wall=warm).walls
    return t.first, statistics.median(walls), walls


def paper_estimate(case, m, k, short_steps, repeats):
    """(s per seed-step, walls): the paper scheme over short_steps steps from the start,
    k seeds in lockstep, after a warm call (which also compiles)."""
    window = short_steps * GDOT * DT
    fn = lambda: run(case, "paper", m, k, SEED_PAPER, window)
    fn()
    t = timed(fn, max(1, repeats), wall=warm)
    steps = paper_steps(window)
    return t.median / (k * steps), [w / k for w in t.walls]


def case_block(case, m, k, repeats, floor, big, short_steps, big_budget, measure_paper):
    label, window = case[2], case[4]
    tag = f"{label} M={m}"
    ps = paper_steps(window)
    rows = []
    log(f"{tag}: paper scheme, {k} seeds, {ps} steps a run")
    r = run(case, "paper", m, k, SEED_PAPER, window)
    ref, walls = stats(r), [warm(r)]
    log(f"{tag}: paper: {warm(r) / k:.3g} s/run warm (compile {r.compile_s:.3g} s), ok={ref['ok']}")
    if floor:
        log(f"{tag}: paper scheme, independent seeds")
        r2 = run(case, "paper", m, k, SEED_FLOOR, window)
        walls.append(warm(r2))
    paper_wall = float(np.median(walls)) / k
    rows.append(row(case, m, window, "paper", f"Dt {DT:g}", paper_wall, ref, compile_s=r.compile_s,
                    walls=[w / k for w in walls]))
    if floor:
        rows.append(row(case, m, window, "paper, independent seeds", f"Dt {DT:g}", warm(r2) / k,
                        stats(r2), ref))
    calib = calibrate(case, m, k, short_steps, repeats, paper_wall, rows[0], tag)
    default_wall = None
    for name, dl, hm, pr, lag in fast_rows(case):
        log(f"{tag}: ours, {name} (dl_max {dl:g}, h_max {hm:g}, predict {pr:g}, lag_max {lag:g}), {k} seeds")
        fn = lambda dl=dl, hm=hm, pr=pr, lag=lag: run(case, "fast", m, k, SEED_OURS, window, dl_max=dl, h_max=hm,
                                                      predict=pr, lag_max=lag, **queue_opts(case))
        rf, w, ws = timed_batch(fn, repeats)
        st = stats(rf)
        rows.append(row(case, m, window, f"ours, {name}", setting(dl, hm, pr, lag), w / k, st, ref,
                        compile_s=rf.compile_s, walls=[x / k for x in ws], ratio=ratio(paper_wall, w / k)))
        log(f"{tag}: ours, {name}: {w / k:.3g} s/run (warm batches {[round(x, 2) for x in ws]} s), ok={st['ok']}")
        if name == "default":
            default_wall = w / k
    # the default settings on the native queue (beside the XLA one's rows)
    rf, w, ws, st_name, q = native_default(case, m, k, window, repeats)
    st = stats(rf)
    rows.append(row(case, m, window, f"ours, default, {q} queue", st_name, w / k, st, ref,
                    compile_s=rf.compile_s, walls=[x / k for x in ws], ratio=ratio(paper_wall, w / k),
                    xla_over_native=ratio(default_wall, w / k)))
    log(f"{tag}: ours, default, {q} queue: {w / k:.3g} s/run (XLA {default_wall:.3g}), ok={st['ok']}")
    if big:
        rows += big_block(case, big, repeats, short_steps, default_wall * big / m, big_budget, (calib, m),
                          measure_paper)
    return rows


def calibrate(case, m, k, short_steps, repeats, paper_wall, paper_row, tag):
    """measured / estimated wall of the paper's full run at this size (the estimate from
    short_steps steps from the start, same K and kernel): how far the initial-state
    estimate falls short once elements yield."""
    per_step, _ = paper_estimate(case, m, k, short_steps, repeats)
    est = per_step * paper_steps(case[4])
    paper_row["estimate_over_measured"] = est / paper_wall
    log(f"{tag}: paper estimate from {short_steps} steps / measured full run = {est / paper_wall:.3g}")
    return paper_wall / est


def big_block(case, mb, repeats, short_steps, predicted, big_budget, calib, measure_paper=False):
    """The paper's cost at M = mb estimated from a short window (a lower bound, and that
    times calib = (measured/estimated at the error rows' size, that size)); with
    measure_paper, the paper's full run (1 seed) too where its estimate is within
    big_budget; ours measured (1 seed) unless predicted above big_budget."""
    protocol, label, window = case[0], case[2], case[4]
    tag = f"{label} M={mb}"
    ps = paper_steps(window)
    log(f"{tag}: paper scheme over {short_steps} steps, 1 seed (estimate)")
    per_step, walls = paper_estimate(case, mb, 1, short_steps, repeats)
    est = per_step * ps
    rows = [row(case, mb, window, "paper (estimated, lower bound)", f"Dt {DT:g}", est, steps=float(ps),
                timing=f"estimated: {1e3 * per_step:.3g} ms/step x {ps} steps", ms_per_step=1e3 * per_step,
                short_walls=walls)]
    factor, m_cal = calib
    est_hi = est * factor if factor > 1 else None
    if est_hi is not None:
        rows.append(row(case, mb, window, "paper (estimated, yield-corrected)", f"Dt {DT:g}", est_hi,
                        steps=float(ps), timing=f"lower bound x {factor:.3g} (measured/estimated at M={m_cal})",
                        calibration=factor))
    log(f"{tag}: paper estimated {est:.3g} s/run ({1e3 * per_step:.3g} ms/step)"
        + ("" if est_hi is None else f", yield-corrected {est_hi:.3g} s/run"))
    paper_wall = None
    if measure_paper:
        if (est_hi or est) > big_budget:
            log(f"{tag}: paper full run skipped (estimated {est_hi or est:.0f} s > {big_budget:.0f} s)")
        else:
            log(f"{tag}: paper scheme, full window, 1 seed")
            r = run(case, "paper", mb, 1, SEED_PAPER, window)  # the estimate's kernel: compiled already
            paper_wall = warm(r)
            rows.append(row(case, mb, window, "paper (measured, 1 seed)", f"Dt {DT:g}", paper_wall, stats(r),
                            compile_s=r.compile_s, lower_bound_over_measured=est / paper_wall))
            log(f"{tag}: paper: {paper_wall:.3g} s/run; estimate (lower bound) / measured = {est / paper_wall:.3g}")
    name, dl, hm, pr, lag = default_row(case)
    if predicted is not None and predicted > big_budget:
        log(f"{tag}: ours skipped (predicted {predicted:.0f} s > {big_budget:.0f} s)")
        rows.append(row(case, mb, window, f"ours, {name}", setting(dl, hm, pr, lag), None,
                        timing=f"skipped: predicted {predicted:.0f} s > budget {big_budget:.0f} s"))
        return rows
    log(f"{tag}: ours, {name}, 1 seed")
    rf, w, ws = timed_batch(lambda: run(case, "fast", mb, 1, SEED_OURS, window, dl_max=dl, h_max=hm,
                                        predict=pr, lag_max=lag, **queue_opts(case)), 1)
    rows.append(row(case, mb, window, f"ours, {name}", setting(dl, hm, pr, lag), w, stats(rf),
                    timing="measured, 1 seed", compile_s=rf.compile_s, walls=ws, ratio=ratio(paper_wall, w),
                    ratio_est_lo=ratio(est, w), ratio_est_hi=ratio(est_hi, w)))
    log(f"{tag}: ours: {w:.3g} s/run, ok={bool(np.all(rf.ok))}")
    # the default settings on the native queue
    log(f"{tag}: ours, {name}, native queue, 1 seed")
    rx, wx, wxs, st_name, q = native_default(case, mb, 1, window, 1)
    rows.append(row(case, mb, window, f"ours, {name}, {q} queue", st_name, wx, stats(rx),
                    timing="measured, 1 seed", compile_s=rx.compile_s, walls=wxs, ratio=ratio(paper_wall, wx),
                    ratio_est_lo=ratio(est, wx), ratio_est_hi=ratio(est_hi, wx), xla_over_native=ratio(w, wx)))
    log(f"{tag}: ours, native queue: {wx:.3g} s/run (XLA {w:.3g}: {w / wx:.3g}x), ok={bool(np.all(rx.ok))}")
    return rows


def pm(r, key, spec=".3g"):
    if key not in r:
        return "–"
    if r.get("K", 2) < 2:
        return fmt(r[key], spec)
    return f"{fmt(r[key], spec)} ± {fmt(r.get(key + '_std'), '.2g')}"


def ratio_cell(r):
    if "ratio_est_lo" not in r:
        return fmt(r.get("ratio"))
    est = fmt(r["ratio_est_lo"]) + ("" if r.get("ratio_est_hi") is None else f" – {fmt(r['ratio_est_hi'])}")
    return f"{fmt(r.get('ratio'))} (est. {est})"


def e(key):
    return lambda r: fmt(r.get(key), ".2g")


COLUMNS = [
    ("case", lambda r: r["case"]), ("M", lambda r: str(r["M"])), ("window", lambda r: f"{r['window']:g}"),
    ("method", lambda r: r["method"]), ("setting", lambda r: r["setting"]),
    ("steps", lambda r: f"{r['steps']:.0f}" if "steps" in r else "–"),
    ("wall s/run", lambda r: fmt(r["wall"])), ("timing", lambda r: r["timing"]),
    ("equiv. element-updates/s", lambda r: fmt(r["upd"], ".2e")),
    ("paper/ours wall", ratio_cell),
    ("S_max", lambda r: pm(r, "S")), ("log10 B_max", lambda r: pm(r, "logB")),
    ("γ_peak", lambda r: pm(r, "gpk")), ("γ_drop", lambda r: pm(r, "gdrop")),
    ("dS", e("dS")), ("dB", e("dB")), ("dΣpk", e("dPk")), ("dγpk", e("dGpk")), ("dγdrop", e("dGdrop")),
    ("dSig RMS", e("dSig")),
    ("dSig max (at γ)", lambda r: f"{fmt(r['dSig_max'], '.2g')} ({r['dSig_max_at']:.3g})" if "dSig_max" in r else "–"),
    ("ok", lambda r: "–" if "ok" not in r else ("yes" if r["ok"] else "**NO**")),
]


def findings(rows):
    """Notes drawn from the numbers: B saturation, errors above the noise floor."""
    out = []
    for r in rows:
        if r["method"] == "paper" and "B_max_seeds" in r:
            b = np.asarray(r["B_max_seeds"])
            spread = float(b.std() / b.mean()) if b.mean() > 0 else 0.0
            sat = spread < 1e-3 or b.max() > 0.9 * B_SATURATION
            out.append(f"{r['case']} M={r['M']}: paper B_max over seeds {b.min():.3g} .. {b.max():.3g} "
                       f"(rel. spread {spread:.2g}; saturation bound ~{B_SATURATION:g}: "
                       f"{'**saturated or near it**' if sat else 'not reached'}).")
    cases = {}
    for r in rows:
        cases.setdefault((r["case"], r["M"]), []).append(r)
    for (case, m), rs in cases.items():
        fl = next((r for r in rs if r["method"] == "paper, independent seeds"), None)
        ref = next((r for r in rs if r["method"] == "paper"), None)
        if fl is None or ref is None:
            continue
        keymap = dict(ERR_KEYS)
        for r in rs:
            if not r["method"].startswith("ours") or "dS" not in r:
                continue
            bad = []
            for name, _ in ERR_KEYS + [("dSig", None)]:
                v, f = r.get(name), fl.get(name)
                if v is not None and np.isfinite(v) and v > max(2.0, 2.0 * (f or 0.0)):
                    msg = f"{name} {v:.2g} (floor {fmt(f, '.2g')}"
                    if name in keymap:  # against the std pooled over both paper ensembles (2K seeds)
                        key = keymap[name]
                        both = np.concatenate([np.asarray(ref[key + "_seeds"]), np.asarray(fl[key + "_seeds"])])
                        pooled = both.std(ddof=1)
                        msg += (f"; Δ = {r[key] - ref[key]:+.3g}, paper std {ref[key + '_std']:.2g} (reference) / "
                                f"{fl[key + '_std']:.2g} (independent): against the pooled {pooled:.2g}, "
                                f"{abs(r[key] - ref[key]) / pooled:.2g}")
                    bad.append(msg + ")")
            if bad:
                out.append(f"{case} M={m} {r['method']}: beyond 2x the noise floor (and > 2): " + ", ".join(bad) + ".")
    return out


def _load():
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "–"


def write(out_dir, cmd, rows, total, cfg, final):
    k = cfg["seeds"]
    cal = [f"{r['case']}: {r['estimate_over_measured']:.2f}" for r in rows if "estimate_over_measured" in r]
    cal_big = [f"{r['case']}: {r['lower_bound_over_measured']:.2f}" for r in rows if "lower_bound_over_measured" in r]
    notes = [
        "# SGR benchmark: paper scheme (Dt = 0.05) against ours (method=\"fast\")"
        + ("" if final else " (PARTIAL: run still going or interrupted)"), "",
        f"`{cmd.strip()}` — gdot = {GDOT:g}, N = {N}, M = {cfg['elements']}, K = {k} seeds per method and row "
        f"(paper seed {SEED_PAPER}, independent {SEED_FLOOR}, ours {SEED_OURS}), strain saved every {DSTRAIN}; "
        f"{platform.node() or 'host'}: {os.cpu_count()} CPUs, jax {jax.__version__}, "
        f"{time.strftime('%Y-%m-%d %H:%M')}; total wall {total / 60:.1f} min; load average at start "
        f"{cfg['load_start']} and now {_load()} (1/5/15 min; other work on the machine slows the timings).", "",
        "wall s/run: warm (Run.wall_s - Run.compile_s: compilation excluded); a K-seed batch / K; paper: median "
        "of the reference and the independent-seed ensemble; ours: median of up to "
        f"{cfg['repeats']} warm batches (a batch over {LONG_BATCH_S:g} s timed once).  equiv. element-updates/s = "
        "N M x paper steps for the window / wall.  Errors in units of the paper's seed std (ddof 1): dS (S_max), "
        "dB (log10 B_max), dΣpk (peak stress), dγpk (strain at peak), dγdrop (strain of the steepest drop); "
        "dSig RMS = RMS over strain (γ > 0) of |Δ mean Σ(γ)| / s(γ), s = the paper's seed std of Σ smoothed "
        f"(RMS over ±{SMOOTH} in strain) and floored at G gdot Dt = {G * GDOT * DT:g} (one paper step of "
        "loading; all seeds agree during elastic loading); dSig max: the largest such ratio and its strain.  "
        f"Sampling noise alone: ~sqrt(2/K) = {np.sqrt(2 / k):.2f}; the 'paper, independent seeds' rows measure "
        "the floor.", "",
        "**B with caution:** in a brittle drop the paper's B readout at Dt = 0.05 saturates (the most one "
        f"step's yields can give, ~{B_SATURATION:g} in the design notes), so dB compares against a bound, not a "
        "converged reference; the peak and drop strains (dγpk, dγdrop) are the robust comparisons.", "",
        f"M = {cfg['big']}: paper estimated from {cfg['short_steps']} steps (1 seed, from the initial state, after a "
        "warm call) x the window's steps: a lower bound (the paper's step costs more once elements yield: its "
        "yields are processed in chunks).  The same estimate at M = "
        f"{cfg['elements']} (K seeds, the error rows' kernel) over the measured full run: "
        f"{', '.join(cal) if cal else '–'}; 'yield-corrected' = the lower bound / that (assumes the yields' share "
        "of the cost carries over from the small size; both chunk count and dense update grow with M).  "
        "'paper (measured, 1 seed)': the paper's full run there (unless --no-big-paper or its estimate is over "
        f"--big-budget); lower bound / measured there: {', '.join(cal_big) if cal_big else '–'}.  paper/ours there: measured (est. lower bound – yield-corrected).  Ours there: 1 seed "
        "measured at the default setting (no errors: one seed each, no seed std at that size).", "",
    ]
    found = findings(rows)
    text = "\n".join(notes + table(rows, COLUMNS) + ([""] + ["Findings:"] + [f"- {f}" for f in found] if found else []))
    write_report(os.path.join(out_dir, "bench_sgr.md"), text + "\n",
                 dict(command=cmd, total_s=total, final=final, config=cfg, findings=found, rows=rows))
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: M=500, 2 seeds, 1 repeat, windows 2.5, big size 8000, 50-step estimates")
    ap.add_argument("--seeds", type=int, default=8, help="K seeds per method and row")
    ap.add_argument("--elements", type=int, default=2000, help="M per streamline of the error rows (N = 20)")
    ap.add_argument("--big-elements", type=int, default=80_000,
                    help="M of the paper's estimate and ours (1 seed); 0 skips")
    ap.add_argument("--big-budget", type=float, default=BIG_BUDGET_S,
                    help="skip ours at --big-elements if predicted (linear in M) above this [s]")
    ap.add_argument("--repeats", type=int, default=2, help="warm repeats of our batches (median)")
    ap.add_argument("--strain-max", type=float, default=None, help="window of every case")
    ap.add_argument("--no-floor", action="store_true", help="skip the paper's independent-seed ensembles")
    ap.add_argument("--cases", default="quench,cool,age", help="protocols to run (default quench,cool,age)")
    ap.add_argument("--no-big-paper", action="store_true",
                    help="at --big-elements, only estimate the paper's cost (no full 1-seed run)")
    ap.add_argument("--out", default="out", help="folder of bench_sgr.json (and bench_sgr.md)")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    if a.quick:
        m, k, repeats, big, short = 500, 2, 1, 8000, 50
        windows = {c[0]: 2.5 for c in CASES + [AGE]}
    else:
        m, k, repeats, big, short = a.elements, a.seeds, a.repeats, a.big_elements, SHORT_STEPS
        windows = {c[0]: c[4] for c in CASES + [AGE]}
    if a.strain_max is not None:
        windows = {p: a.strain_max for p in windows}
    wanted = [c.strip() for c in a.cases.split(",") if c.strip()]
    known = [c[0] for c in CASES + [AGE]]
    if not wanted or any(c not in known for c in wanted):
        ap.error(f"--cases must be a list from {','.join(known)} (got {a.cases!r})")
    cases = [c[:4] + (windows[c[0]],) for c in CASES + [AGE] if c[0] in wanted]
    cfg = dict(gdot=GDOT, streamlines=N, elements=m, seeds=k, repeats=repeats, big=big, short_steps=short,
               windows=windows, dt=DT, dstrain=DSTRAIN, fast_settings=FAST, quick=a.quick, load_start=_load())
    cmd = "python benchmarks/bench_sgr.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = []
    for case in cases:
        rows += case_block(case, m, k, repeats, not a.no_floor, big, short, a.big_budget,
                           not a.no_big_paper)
        write(a.out, cmd, rows, time.perf_counter() - t_start, cfg, final=False)
    total = time.perf_counter() - t_start
    text = write(a.out, cmd, rows, total, cfg, final=True)
    print(text)
    print(f"\ntotal wall {total:.0f} s")
    bad = [r for r in rows if r.get("ok") is False]
    if bad:
        print("WARNING: ok=False in: " + "; ".join(f"{r['case']} M={r['M']} {r['method']}" for r in bad))
    log(f"wrote {os.path.join(a.out, 'bench_sgr.json')} ({total:.0f} s)")


if __name__ == "__main__":
    main()
