"""Fitting benchmark: the cost of the overshoot's gradient against the forward solve, and
the Fig. 2c/2d fits end to end.

1. Gradient against forward, fluidity, at (gdot, tw) over Fig. 2's range: the forward solve
   is jaxyield.entries.fluidity.fluidity_peak (diffrax event solve, Tsit5, rtol 1e-12); the gradient
   with respect to log tw (a) by forward mode through that solve (jax.jvp; diffrax
   ForwardMode), (b) by reverse mode as the fits take it (jax.grad through the custom VJP
   that hands over (a)), (c) by central finite differences (2 forward solves, for the
   error column).  Per row: median of --repeats warm calls (each a vmapped batch of the
   row's points), ratio to the forward solve, and the relative error of (a) against (c).
2. Fig. 2c/2d: jaxyield.fit_overshoot for peak 17.0 and 5.0 over gdot = 1e-5 ... 1e-1
   (5 points a row) from a cold start in this process (compilation included; the
   persistent cache off), then warm: iterations, max |achieved - target| / target, wall.
3. The same gradient rows for the EPM (ltilde, master equation) and SGR (x0, alpha, tw;
   renewal curve): the fits' own quantity (first peak, parabola-refined) at 4 points, its
   forward-mode gradient in the fitted variable theta, and central differences.
4. Overshoot fits of a row of 4 rates for each of those models (cold, then warm).
5. A curve fit (fluidity: tw, G, tau0 free) to a 200-point synthetic curve, cold and warm.

    python benchmarks/bench_fit.py [--repeats R] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from benchlib import make_log, write_report

import jaxyield as jy
from jaxyield import fit
from jaxyield import fluidity as fl
from jaxyield.entries import fluidity as fe

jax.config.update("jax_enable_x64", True)
log = make_log("bench_fit")

POINTS = [(1e-5, 1e14), (1e-4, 1e12), (1e-3, 1e6), (1e-3, 1e10), (1e-2, 1e5), (1e-1, 1e4)]
GDOT_CD = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1]
PEAKS = (17.0, 5.0)


def peak(g, lt):
    return fe.fluidity_peak(fl.FluidityParams(gdot=g, tw=jnp.exp(lt)))[0]


def median_time(f, *args, repeats):
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts


def gradient_rows(repeats):
    g = jnp.array([p[0] for p in POINTS])
    lt = jnp.log(jnp.array([p[1] for p in POINTS]))
    fwd = jax.jit(jax.vmap(peak))
    jvp = jax.jit(jax.vmap(lambda a, b: jax.jvp(lambda x: peak(a, x), (b,), (jnp.float64(1.0),))))
    q = fit.forward_grad(lambda x, a: peak(a, x))
    rev = jax.jit(jax.vmap(jax.value_and_grad(q), (0, 0)))
    h = 1e-4
    fd = jax.jit(lambda a, b: (jax.vmap(peak)(a, b + h) - jax.vmap(peak)(a, b - h)) / (2 * h))
    t_f, ts_f = median_time(fwd, g, lt, repeats=repeats)
    t_j, ts_j = median_time(jvp, g, lt, repeats=repeats)
    t_r, ts_r = median_time(rev, lt, g, repeats=repeats)
    t_d, ts_d = median_time(fd, g, lt, repeats=repeats)
    _, d_jvp = jvp(g, lt)
    d_fd = fd(g, lt)
    err = np.abs(np.asarray(d_jvp) / np.asarray(d_fd) - 1)
    rows = [dict(method="forward solve (value)", wall_ms=1e3 * t_f, ratio=1.0, walls_ms=[1e3 * x for x in ts_f]),
            dict(method="value + gradient, forward mode (jax.jvp, diffrax ForwardMode)", wall_ms=1e3 * t_j,
                 ratio=t_j / t_f, walls_ms=[1e3 * x for x in ts_j], max_rel_err_vs_fd=float(err.max())),
            dict(method="value + gradient, reverse mode (jax.grad via the custom VJP)", wall_ms=1e3 * t_r,
                 ratio=t_r / t_f, walls_ms=[1e3 * x for x in ts_r]),
            dict(method="central finite difference (2 solves)", wall_ms=1e3 * t_d, ratio=t_d / t_f,
                 walls_ms=[1e3 * x for x in ts_d])]
    for r in rows:
        log(f"{r['method']}: {r['wall_ms']:.2f} ms for {len(POINTS)} points, x{r['ratio']:.2f}")
    return rows, err


def fig2_rows():
    rows = []
    for label in ("cold (compile included)", "warm"):
        t0 = time.perf_counter()
        res = [jy.fit_overshoot("fluidity", GDOT_CD, target) for target in PEAKS]
        wall = time.perf_counter() - t0
        rel = max(float(np.max(np.abs(r.achieved - r.target) / r.target)) for r in res)
        its = [int(x) for r in res for x in r.iterations]
        rows.append(dict(run=label, wall_s=wall, compile_s=sum(r.compile_s for r in res), max_rel_err=rel,
                         max_iterations=max(its), iterations=its, converged=bool(all(r.converged.all() for r in res)),
                         tw={str(t): r.value.tolist() for t, r in zip(PEAKS, res)}))
        log(f"Fig. 2c/2d fit, {label}: {wall:.2f} s (compile {rows[-1]['compile_s']:.2f} s), "
            f"max rel err {rel:.2g}, iterations {its}")
    return rows


MODEL_POINTS = {  # (gdot, annealing value) of the gradient rows; the fit rows' targets
    "epm": ([(1e-4, 0.05), (1e-3, 0.1), (1e-2, 0.2), (1e-1, 0.3)], 1.2, "peak"),
    "sgr-quench": ([(1e-4, 1.1), (1e-3, 1.5), (1e-2, 2.0), (1e-1, 5.0)], 1.0, "overshoot"),
    "sgr-cool": ([(1e-4, 1e-4), (1e-3, 1e-3), (1e-2, 1e-2), (1e-1, 1.0)], 1.5, "peak"),
    "sgr-age": ([(1e-4, 1e4), (1e-3, 1e6), (1e-2, 1e8), (1e-1, 1e10)], 1.0, "overshoot"),
}
FIT_GDOT = [1e-4, 1e-3, 1e-2, 1e-1]


def model_gradient_rows(repeats):
    rows = []
    for model, (pts, _, _) in MODEL_POINTS.items():
        spec = jy.get_model(model).overshoot_fit
        fx = spec.check_fixed({})
        g = jnp.array([p[0] for p in pts])
        th = jnp.array([float(spec.to(p[1])) for p in pts])
        q = lambda a, b: spec.quantity(a, b, jnp.float64(0.0), fx)[0]
        fwd = jax.jit(jax.vmap(q))
        jvp = jax.jit(jax.vmap(lambda a, b: jax.jvp(lambda x: q(a, x), (b,), (jnp.float64(1.0),))))
        h = 1e-4
        fd = jax.jit(lambda a, b: (jax.vmap(q)(a, b + h) - jax.vmap(q)(a, b - h)) / (2 * h))
        t_f, ts_f = median_time(fwd, g, th, repeats=repeats)
        t_j, ts_j = median_time(jvp, g, th, repeats=repeats)
        err = float(np.max(np.abs(np.asarray(jvp(g, th)[1]) / np.asarray(fd(g, th)) - 1)))
        rows.append(dict(model=model, parameter=spec.parameter, points=pts, forward_ms=1e3 * t_f,
                         jvp_ms=1e3 * t_j, ratio=t_j / t_f, max_rel_err_vs_fd=err,
                         walls_ms=dict(forward=[1e3 * x for x in ts_f], jvp=[1e3 * x for x in ts_j])))
        log(f"{model}: forward {1e3 * t_f:.1f} ms, value+gradient {1e3 * t_j:.1f} ms (x{t_j / t_f:.2f}), "
            f"max rel err vs FD {err:.2g}")
    return rows


def model_fit_rows():
    rows = []
    for model, (_, target, quantity) in MODEL_POINTS.items():
        name, _, protocol = model.partition("-")
        for label in ("cold", "warm"):
            r = jy.fit_overshoot(name, FIT_GDOT, target, quantity=quantity, protocol=protocol or None)
            rel = float(np.max(np.abs(r.achieved - r.target) / r.target))
            rows.append(dict(model=model, run=label, parameter=r.parameter, target=target, quantity=quantity,
                             wall_s=r.wall_s, compile_s=r.compile_s, max_iterations=int(r.iterations.max()),
                             max_rel_err=rel, converged=bool(r.converged.all()), value=r.value.tolist()))
            log(f"fit {model} {quantity} {target} over {FIT_GDOT}, {label}: {r.wall_s:.2f} s (compile "
                f"{r.compile_s:.2f} s), iterations {r.iterations.tolist()}, max rel err {rel:.2g}")
    return rows


def curve_fit_rows():
    """fit_curve of tw, G, tau0 to 200 points of a homogeneous curve with additive noise
    0.01 (the case tests/test_fit.py checks): the data from the closed form, the fit by
    the diffrax solve (method "ode"), then the data from the model's own solve
    (rtol 1e-12), the fit by the closed form (method "exact", the default)."""
    truth = dict(gdot=1e-3, tw=3e6, G=1.2, tau0=0.8, eta=0.05)
    free = ("tw", "G", "tau0")
    strain = 0.1 * np.arange(1, 201)
    clean = np.asarray(fl.homogeneous_exact(fl.FluidityParams(**truth), jnp.asarray(strain)))
    noisy = clean + 0.01 * np.random.default_rng(0).standard_normal(clean.size)
    rows = []
    grid = jnp.asarray(np.concatenate([[0.0], strain]))
    with jy._runtime.x64():
        ode = np.asarray(jy.solve_homogeneous(fl.FluidityParams(**truth), grid, rtol=1e-12, atol=1e-12).stress)[1:]
    noisy_ode = ode + 0.01 * np.random.default_rng(0).standard_normal(clean.size)
    cases = [("fluidity", dict(method="ode"), strain, noisy, free, truth, 0.01),
             ("fluidity", dict(method="exact"), strain, noisy_ode, free, truth, 0.01)]
    # SGR ageing (tw, x free) to 200 points of the cohort form (an independent discretisation), noise 0.005
    with jy._runtime.x64():
        p = jy.sgr.sgr_params(1e-2, 1e5, protocol="age")
        L = 801
        sg = np.asarray(jax.jit(lambda q: jy.sgr.cohort_curve(q, L, 0.005, n_cells=512))(p)) + 0.05 * 1e-2
    s_sgr = np.linspace(0.02, 4.0, 200)
    y_sgr = np.interp(s_sgr, 0.005 * np.arange(L), sg) + 0.005 * np.random.default_rng(0).standard_normal(200)
    cases.append(("sgr", dict(protocol="age"), s_sgr, y_sgr, ("tw", "x"), dict(gdot=1e-2, tw=1e5, x=0.3), 0.005))
    for model, kw, xs, ys, fr, tr, noise in cases:
        for label in ("cold", "warm"):
            r = jy.fit.fit_curve(xs, ys, model=model, free=fr, gdot=tr["gdot"], **kw)
            z = {k: (r.values[k] - tr[k]) / r.std[k] for k in fr}
            rows.append(dict(model=model + (f" ({next(iter(kw.values()))})" if kw else ""), noise=noise, run=label,
                             wall_s=r.wall_s, iterations=r.iterations, converged=r.converged,
                             values={k: r.values[k] for k in z}, std=r.std, z=z, rms_residual=r.rms_residual))
            log(f"curve fit {model} {kw} ({len(fr)} free, 200 points), {label}: {r.wall_s:.2f} s, {r.iterations} iterations, "
                f"z {', '.join(f'{k} {v:+.2f}' for k, v in z.items())}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="warm calls per timing (median)")
    ap.add_argument("--out", default="out", help="folder of bench_fit.json / .md")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    t0 = time.perf_counter()
    fig2 = fig2_rows()  # first: its cold row must include compilation
    mfit = model_fit_rows()
    cfit = curve_fit_rows()
    grad, err = gradient_rows(a.repeats)
    mgrad = model_gradient_rows(a.repeats)
    lines = ["# Fitting benchmark", "", f"`python benchmarks/bench_fit.py --repeats {a.repeats}`; total {time.perf_counter() - t0:.0f} s.",
             "", f"## Gradient of the homogeneous peak with respect to log tw (fluidity, {len(POINTS)} points "
             f"{POINTS}, one vmapped batch; median of {a.repeats} warm calls)", "",
             "| method | wall ms | / forward | max rel. err. vs central FD |", "|---|---|---|---|"]
    for r in grad:
        err_cell = f"{r['max_rel_err_vs_fd']:.2g}" if "max_rel_err_vs_fd" in r else "–"
        lines.append(f"| {r['method']} | {r['wall_ms']:.2f} | {r['ratio']:.2f} | {err_cell} |")
    lines += ["", "## Fig. 2c/2d fits (peak 17.0 and 5.0, gdot = 1e-5 ... 1e-1)", "",
              "| run | wall s | compile s | max iterations | max rel. err. | converged |", "|---|---|---|---|---|---|"]
    for r in fig2:
        lines.append(f"| {r['run']} | {r['wall_s']:.2f} | {r['compile_s']:.2f} | {r['max_iterations']} | "
                     f"{r['max_rel_err']:.2g} | {r['converged']} |")
    lines += ["", "## Gradient of the EPM's and SGR's first peak in the fitted variable theta (forward mode, "
              f"4 points a model, one vmapped batch; median of {a.repeats} warm calls)", "",
              "| model | parameter | points (gdot, value) | forward ms | value + gradient ms | / forward | "
              "max rel. err. vs central FD |", "|---|---|---|---|---|---|---|"]
    for r in mgrad:
        lines.append(f"| {r['model']} | {r['parameter']} | {r['points']} | {r['forward_ms']:.1f} | {r['jvp_ms']:.1f} | "
                     f"{r['ratio']:.2f} | {r['max_rel_err_vs_fd']:.2g} |")
    lines += ["", f"## Overshoot fits, EPM and SGR (gdot = {FIT_GDOT})", "",
              "| model | quantity = target | run | wall s | compile s | max iterations | max rel. err. | converged |",
              "|---|---|---|---|---|---|---|---|"]
    for r in mfit:
        lines.append(f"| {r['model']} ({r['parameter']}) | {r['quantity']} = {r['target']} | {r['run']} | {r['wall_s']:.2f} | "
                     f"{r['compile_s']:.2f} | {r['max_iterations']} | {r['max_rel_err']:.2g} | {r['converged']} |")
    lines += ["", "## Curve fits (200 points; fluidity: tw, G, tau0 free, noise 0.01; SGR age: tw, x free, "
              "noise 0.005, data from the cohort form)", "",
              "| model | run | wall s | iterations | converged | (fit - truth) / std |", "|---|---|---|---|---|---|"]
    for r in cfit:
        lines.append(f"| {r['model']} | {r['run']} | {r['wall_s']:.2f} | {r['iterations']} | {r['converged']} | "
                     + ", ".join(f"{k} {v:+.2f}" for k, v in r["z"].items()) + " |")
    write_report(os.path.join(a.out, "bench_fit.md"), "\n".join(lines) + "\n",
                 dict(gradient=grad, fig2=fig2, points=POINTS, fd_rel_err=err.tolist(), model_gradient=mgrad,
                      model_fits=mfit, curve_fit=cfit))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
