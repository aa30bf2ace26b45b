"""Bias of the fast fluidity scheme against the paper scheme at high shear rate.

The fast scheme (method="fast") seeds log tau with the strain left behind by the
eliminated force-balance mode, (c/G) cos(pi y) dW, i.e. it takes the sensitivity of
the rejuvenation term h(gdot) = gdot/(1 + gdot tau0) to the shear rate as h' = 1.  The
true sensitivity is h'(gdot) = 1/(1 + gdot tau0)^2 (0.83 at gdot = 0.1, 0.98 at
gdot = 1e-2), so at gdot = 0.1 the seed may be ~21% too strong.

For each (gdot, tw) this script runs, on grid 300 and the default strain window
(1.5 gamma_peak,homogeneous + 10):

* jy.run_fluidity(method="fast", seed=1) and jy.run_fluidity(method="paper", seed=2)
  (independent noise), and compares mean S_max and mean log10 B_max over seeds:
  difference, z = difference / combined standard error, relative difference, and the
  difference in units of the paper scheme's seed std;
* a standalone copy of the fast scheme (below; jaxyield is not touched) with the seed
  noise on log tau multiplied by a factor f, on the same keys as the fast run (seed 1):
  f = 1 ("none": must reproduce jy's fast run, a check of the copy),
  f = 1/(1 + gdot tau0)^2 ("const"), and
  f = sign(gd_s)/(1 + |gd_s| tau0)^2 on the current slow shear rate gd_s(y) ("local").
  Same keys => the corrected-minus-uncorrected differences are paired (no sampling
  noise between them), and each corrected run is also compared with the paper scheme.

Usage (from the repository root):
    OPENBLAS_NUM_THREADS=1 .venv/bin/python scripts/bias_high_rate.py [--seeds 16]
        [--out out/bias_high_rate.md] [--no-correction]
Writes the markdown table to --out and JSON next to it (same stem, .json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)  # the standalone copy below needs float64

import diffrax as dfx  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.lax as lax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import jaxyield as jy  # noqa: E402

POINTS = [(0.1, 1e3), (0.1, 1e5), (0.1, 1e7), (1e-2, 1e7)]
GRID = 300
DSTRAIN = 0.01
SEED_FAST, SEED_PAPER = 1, 2
MODES = ("none", "const", "local")
ETA, L0, DELTA, G, TAU0 = 0.05, 1e-3, 0.01, 1.0, 1.0   # run_fluidity's defaults


def log(msg):
    print(f"[bias {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def default_strain_max(gdot, tw):
    """1.5 x homogeneous peak strain + 10 (run_fluidity's default window)."""
    g = np.linspace(0.0, 200.0, 20001)
    s = np.asarray(jy.homogeneous_exact(jy.fluidity_params(gdot, tw), jnp.asarray(g)))
    return float(1.5 * g[int(np.argmax(s))] + 10.0)


def strain_grid(strain_max):
    n = max(2, int(math.ceil(strain_max / DSTRAIN - 1e-9)))
    return np.linspace(0.0, n * DSTRAIN, n + 1)


# =========================================================================== standalone copy
# of the fast scheme (jaxyield/fluidity.py _solve_fast and helpers, jaxyield/_structured.py
# StructuredSolver, as of commit eeff339), with one change: the seed-noise factor f.

class P(eqx.Module):
    gdot: jax.Array
    tw: jax.Array
    eta: jax.Array
    l0: jax.Array
    delta: jax.Array
    G: jax.Array
    tau0: jax.Array


def _params(gdot, tw):
    f = lambda x: jnp.asarray(x, jnp.float64)
    return P(f(gdot), f(tw), f(ETA), f(L0), f(DELTA), f(G), f(TAU0))


class _S(eqx.Module):
    dss: jax.Array
    dst: jax.Array
    dts: jax.Array
    lo: jax.Array
    di: jax.Array
    up: jax.Array
    u: jax.Array
    w: jax.Array


def _probe(mv, struct):
    (_, n) = struct.shape
    dtype = struct.dtype
    zero = jnp.zeros((n,), dtype)
    z = jnp.ones((n,), dtype).at[-1].set(-(n - 1.0))
    out = mv(jnp.stack([z, zero]))
    dss, dts = out[0] / z, out[1] / z
    ones = jnp.ones((n,), dtype)
    u = mv(jnp.stack([ones, zero])) - jnp.stack([dss, dts])
    idx = jnp.arange(n)
    dst = lo = di = up = jnp.zeros((n,), dtype)
    for c in range(3):
        mask = (idx % 3 == c).astype(dtype)
        o = mv(jnp.stack([zero, mask]))
        dst = dst + o[0] * mask
        di = di + o[1] * mask
        lo = lo + o[1] * jnp.roll(mask, 1).at[0].set(0.0)
        up = up + o[1] * jnp.roll(mask, -1).at[-1].set(0.0)
    return _S(dss, dst, dts, lo, di, up, u, jnp.stack([ones / n, zero]))


def _solve_s(s, r):
    rs, rt = r[0], r[1]
    ratio = (s.dts / s.dss)[:, None]
    xt = lax.linalg.tridiagonal_solve(s.lo, s.di - s.dts * s.dst / s.dss, s.up, rt - ratio * rs)
    return jnp.stack([(rs - s.dst[:, None] * xt) / s.dss[:, None], xt])


def _solve_m(s, r):
    sol = _solve_s(s, jnp.stack([r, s.u], axis=-1))
    a, b = sol[..., 0], sol[..., 1]
    return a - (jnp.sum(s.w * a) / (1.0 + jnp.sum(s.w * b))) * b


def _transpose(s):
    return _S(s.dss, s.dts, s.dst, jnp.roll(s.up, 1).at[0].set(0.0), s.di,
              jnp.roll(s.lo, -1).at[-1].set(0.0), s.w, s.u)


def _apply(s, v):
    tri = s.di * v[1] + s.lo * jnp.roll(v[1], 1) + s.up * jnp.roll(v[1], -1)
    return jnp.stack([s.dss * v[0] + s.dst * v[1], s.dts * v[0] + tri]) + s.u * jnp.sum(s.w * v)


class _Pair(eqx.Module):
    m11: _S
    m12: _S
    transposed: bool = eqx.field(static=True)


class StructuredSolver(lx.AbstractLinearSolver):
    """Copy of jaxyield._structured.StructuredSolver.  With the state-dependent seed
    factor ("local") the stage operator's lower-left block d(g dW)/dy is no longer 0;
    it is dropped here, which only makes the chord iteration's Jacobian approximate
    (the block is O(noise)), not its fixed point."""

    def init(self, operator, options):
        st = operator.in_structure()
        if isinstance(st, tuple):
            zeros = jnp.zeros(st[1].shape, st[1].dtype)
            return _Pair(_probe(lambda v: operator.mv((v, zeros))[0], st[0]),
                         _probe(lambda v: operator.mv((zeros, v))[0], st[0]), False)
        return _probe(operator.mv, st)

    def compute(self, state, vector, options):
        if isinstance(state, _Pair):
            r1, r2 = vector
            if not state.transposed:
                return (_solve_m(state.m11, r1 - _apply(state.m12, r2)), r2), lx.RESULTS.successful, {}
            x1 = _solve_m(state.m11, r1)
            return (x1, r2 - _apply(state.m12, x1)), lx.RESULTS.successful, {}
        return _solve_m(state, vector), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        if isinstance(state, _Pair):
            return _Pair(_transpose(state.m11), _transpose(state.m12), not state.transposed), options
        return _transpose(state), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


def _cells(n):
    return (jnp.arange(n, dtype=jnp.float64) + 0.5) / n


def _lap(f, n):
    pad = jnp.concatenate([f[:1], f, f[-1:]])
    return (pad[2:] - 2.0 * f + pad[:-2]) * n**2


_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(20)
_GH_W = _GH_W / _GH_W.sum()


def _amp(p):
    return p.delta * p.gdot / jnp.sqrt(12.0)


def _gd_slow(p, s):
    return p.gdot + (jnp.mean(s) - s) / p.eta


def _slow_vf(t, y, args):
    p, phi = args[0], args[1]
    s, u = y[0], y[1]
    n = s.shape[0]
    rate, tau = jnp.exp(-u), jnp.exp(u)
    gd = _gd_slow(p, s)
    std = jnp.abs(phi) * _amp(p) / (jnp.sqrt(2.0 * (p.G / p.eta + rate)) * p.eta)
    x = gd[:, None] + std[:, None] * _GH_X
    rejuv = (jnp.abs(x) / (1.0 + jnp.abs(x) * p.tau0)) @ _GH_W
    return jnp.stack([p.G * gd - s * rate, rate * (1.0 + (p.l0**2 / p.tau0) * _lap(tau, n)) - rejuv])


def seed_factor(p, s, mode):
    """The correction under test: f = 1 (mode 0, as in jaxyield), 1/(1+gdot tau0)^2
    (mode 1), or h'(gd_s) = sign(gd_s)/(1+|gd_s| tau0)^2 per cell (mode 2)."""
    gd = _gd_slow(p, s)
    local = jnp.sign(gd) / (1.0 + jnp.abs(gd) * p.tau0) ** 2
    const = jnp.full_like(s, 1.0 / (1.0 + p.gdot * p.tau0) ** 2)
    return jnp.where(mode == 0, 1.0, jnp.where(mode == 1, const, local))


def _slow_diffusion(t, y, args):
    p, phi, mode = args
    return jnp.stack([jnp.zeros_like(phi), seed_factor(p, y[0], mode) * phi * _amp(p) / p.G])


def _fast_mode_path(p, key, ts):
    kappa = p.G / p.eta
    v = _amp(p) ** 2 / (2.0 * kappa)
    decay = jnp.exp(-kappa * jnp.diff(ts))
    xi = jax.random.normal(key, ts.shape, dtype=ts.dtype)

    def step(z, inp):
        a, x = inp
        z = a * z + jnp.sqrt(v * (1.0 - a**2)) * x
        return z, z

    z0 = jnp.sqrt(v) * xi[0]
    _, zs = jax.lax.scan(step, z0, (decay, xi[1:]))
    return jnp.concatenate([z0[None], zs])


def solve_fast_copy(p, key, mode, strain, n=GRID, rtol=1e-5, dstrain_max=0.25,
                    max_steps=200_000):
    ts = strain / p.gdot
    phi = jnp.cos(jnp.pi * _cells(n))
    k_slow, k_fast = jax.random.split(key)
    zs = _fast_mode_path(p, k_fast, ts)
    bm = dfx.VirtualBrownianTree(ts[0], ts[-1], tol=1e-6 / p.gdot, shape=(), key=k_slow)
    terms = dfx.MultiTerm(dfx.ODETerm(_slow_vf), dfx.ControlTerm(_slow_diffusion, bm))
    root = dfx.with_stepsize_controller_tols(optx.Chord)(linear_solver=StructuredSolver())
    ctrl = dfx.PIDController(rtol=rtol, atol=rtol, dtmax=dstrain_max / p.gdot, error_order=5.0)
    dt_save = ts[1] - ts[0]

    def save(t, y, args):
        q, ph = args[0], args[1]
        s = y[0]
        k = jnp.clip(jnp.round((t - ts[0]) / dt_save).astype(jnp.int32), 0, ts.shape[0] - 1)
        gd = _gd_slow(q, s) - zs[k] * ph / q.eta
        return jnp.mean(s) + q.eta * q.gdot, (jnp.max(gd) - jnp.min(gd)) / q.gdot

    y0 = jnp.stack([jnp.zeros((n,)), jnp.full((n,), jnp.log(jnp.maximum(p.tw, 1e-3 * p.tau0)))])
    sol = dfx.diffeqsolve(terms, dfx.Kvaerno5(root_finder=root), ts[0], ts[-1], 1e-3 / p.gdot,
                          y0, args=(p, phi, mode), saveat=dfx.SaveAt(ts=ts, fn=save),
                          stepsize_controller=ctrl, max_steps=max_steps, throw=False)
    stress, banding = sol.ys
    return stress, banding, sol.result == dfx.RESULTS.successful


def run_copy(gdot, tw, seeds, seed, strain):
    """All MODES x seeds in one vmapped call; keys as run_fluidity makes them."""
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    modes = jnp.repeat(jnp.arange(len(MODES)), seeds)
    keys = jnp.tile(keys, (len(MODES), 1))
    fn = jax.jit(jax.vmap(solve_fast_copy, in_axes=(None, 0, 0, None)))
    warnings.filterwarnings("ignore", message=".*Kvaerno5. is not marked as converging")
    stress, banding, ok = jax.block_until_ready(fn(_params(gdot, tw), keys, modes,
                                                   jnp.asarray(strain)))
    stress, banding, ok = (np.asarray(a).reshape(len(MODES), seeds, -1) for a in
                           (stress, banding, ok))
    s_max = np.maximum(np.max(-np.diff(stress, axis=-1) / np.diff(strain), axis=-1), 0.0)
    return {m: dict(S=s_max[i], logB=np.log10(np.max(banding[i], axis=-1)), ok=ok[i].ravel())
            for i, m in enumerate(MODES)}


# =========================================================================== statistics

def per_seed(res):
    o = res.observables()
    return dict(S=np.asarray(o["S_max"], float), logB=np.log10(np.asarray(o["B_max"], float)))


def msd(x):
    x = np.asarray(x, float)
    sd = float(np.std(x, ddof=1))
    return dict(mean=float(np.mean(x)), std=sd, se=sd / math.sqrt(len(x)), n=len(x))


def versus(a, b):
    """Unpaired comparison of sample a (tested) with b (reference)."""
    A, B = msd(a), msd(b)
    d = A["mean"] - B["mean"]
    se = math.hypot(A["se"], B["se"])
    return dict(diff=d, z=d / se if se > 0 else float("nan"), rel=d / abs(B["mean"]),
                per_std=d / B["std"] if B["std"] > 0 else float("nan"))


def paired(a, b):
    d = msd(np.asarray(a) - np.asarray(b))
    return dict(diff=d["mean"], std=d["std"], se=d["se"])


# =========================================================================== main

def f(x, spec=".3g"):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def pm(s, spec=".4g"):
    return f"{s['mean']:{spec}} ± {s['se']:.2g}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16, help="seeds per method (default 16)")
    ap.add_argument("--out", default="out/bias_high_rate.md",
                    help="markdown output; JSON goes next to it (default out/bias_high_rate.md)")
    ap.add_argument("--no-correction", action="store_true",
                    help="skip the standalone corrected copy (fast vs paper only)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    log(f"jaxyield from {os.path.dirname(jy.__file__)}, seeds {args.seeds}")
    rows = []
    for gdot, tw in POINTS:
        strain_max = default_strain_max(gdot, tw)
        strain = strain_grid(strain_max)
        hom = np.asarray(jy.homogeneous_exact(jy.fluidity_params(gdot, tw), jnp.asarray(strain)))
        row = dict(gdot=gdot, tw=tw, strain_max=strain_max, hprime=1.0 / (1.0 + gdot * TAU0) ** 2,
                   S_hom=float(max(np.max(-np.diff(hom) / np.diff(strain)), 0.0)))
        samples = {}
        for method, seed in (("fast", SEED_FAST), ("paper", SEED_PAPER)):
            t0 = time.perf_counter()
            res = jy.run_fluidity(gdot, tw, seeds=args.seeds, seed=seed, grid=GRID,
                                  method=method, strain_max=strain_max)
            samples[method] = per_seed(res)
            row[f"wall_{method}"] = time.perf_counter() - t0
            log(f"gdot={gdot:g} tw={tw:g} {method}: {row[f'wall_{method}']:.1f} s")
        if not args.no_correction:
            t0 = time.perf_counter()
            cp = run_copy(gdot, tw, args.seeds, SEED_FAST, strain)
            row["wall_copy"] = time.perf_counter() - t0
            log(f"gdot={gdot:g} tw={tw:g} copy x{len(MODES)} modes: {row['wall_copy']:.1f} s")
            row["copy_ok"] = {m: bool(np.all(cp[m]["ok"])) for m in MODES}
            row["copy_vs_jy_fast_maxabs"] = {
                q: float(np.max(np.abs(cp["none"][q] - samples["fast"][q]))) for q in ("S", "logB")}
            for m in ("const", "local"):
                samples[m] = dict(S=cp[m]["S"], logB=cp[m]["logB"])
                row[f"{m}_minus_fast"] = {q: paired(cp[m][q], cp["none"][q]) for q in ("S", "logB")}
        for name, smp in samples.items():
            row[name] = {q: msd(v) for q, v in smp.items()}
            row[name]["finite"] = bool(np.all(np.isfinite(smp["S"]) & np.isfinite(smp["logB"])))
            if name != "paper":
                row[f"{name}_vs_paper"] = {q: versus(smp[q], samples["paper"][q]) for q in ("S", "logB")}
        row["per_seed"] = {n: {q: v.tolist() for q, v in s.items()} for n, s in samples.items()}
        rows.append(row)
    runtime = time.perf_counter() - t_start

    head = ["gdot", "tw", "h'", "S_max hom.", "method", "S_max (mean ± se)", "ΔS/S", "z_S", "ΔS/std_p",
            "log10 B_max (mean ± se)", "Δlog10B", "z_B", "Δ/std_p"]
    md = ["# Fast-scheme bias vs paper scheme at high shear rate", "",
          f"grid {GRID}, {args.seeds} seeds/method (fast & copies seed={SEED_FAST}, paper "
          f"seed={SEED_PAPER}), default strain window; jax {jax.__version__}, "
          f"{jax.devices()[0]}; runtime {runtime:.0f} s", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        for name in ("paper", "fast", "const", "local"):
            if name not in r:
                continue
            lab = {"paper": "paper", "fast": "fast (jy)", "const": "fast, f=1/(1+γ̇)²",
                   "local": "fast, f=h'(γ̇_s(y))"}[name]
            v = r.get(f"{name}_vs_paper")
            c = lambda q, k, spec: "ref" if v is None else f(v[q][k], spec)
            md.append("| " + " | ".join([
                f"{r['gdot']:g}", f"{r['tw']:g}", f"{r['hprime']:.3f}", f"{r['S_hom']:.4g}", lab,
                pm(r[name]["S"]), c("S", "rel", "+.2%"), c("S", "z", "+.2f"),
                c("S", "per_std", "+.2f"), pm(r[name]["logB"], ".3f"),
                c("logB", "diff", "+.3f"), c("logB", "z", "+.2f"), c("logB", "per_std", "+.2f"),
            ]) + " |")
    md += ["", "ΔX = mean(method) − mean(paper); z = ΔX / √(se² + se_paper²); std_p = paper "
           "seed std (ddof 1); h' = 1/(1+γ̇τ0)²; S_max hom. = closed-form homogeneous curve's "
           "S_max on the same strain grid; ΔS/S relative to the paper mean; 10^Δlog10B − 1 is the "
           "relative bias of the (geometric-mean) B_max.", ""]
    if not args.no_correction:
        md += ["## Paired effect of the correction (same keys as the fast run)", "",
               "| gdot | tw | copy(f=1) vs jy fast: max|ΔS|, max|Δlog10B| | "
               "const − fast: ΔS (sd) | Δlog10B (sd) | local − fast: ΔS (sd) | Δlog10B (sd) |",
               "|---|---|---|---|---|---|---|"]
        for r in rows:
            cm, lm, ch = r["const_minus_fast"], r["local_minus_fast"], r["copy_vs_jy_fast_maxabs"]
            md.append(f"| {r['gdot']:g} | {r['tw']:g} | {ch['S']:.1e}, {ch['logB']:.1e} | "
                      f"{cm['S']['diff']:+.4g} ({cm['S']['std']:.2g}) | "
                      f"{cm['logB']['diff']:+.3f} ({cm['logB']['std']:.2g}) | "
                      f"{lm['S']['diff']:+.4g} ({lm['S']['std']:.2g}) | "
                      f"{lm['logB']['diff']:+.3f} ({lm['logB']['std']:.2g}) |")
        md += ["", f"Prediction in the linear (seed-proportional) regime: Δlog10B = log10 h' = "
               f"{math.log10(1 / 1.1**2):+.3f} at gdot 0.1, {math.log10(1 / 1.01**2):+.4f} at 1e-2.",
               ""]
    md += ["Walls (s): " + "; ".join(
        f"({r['gdot']:g},{r['tw']:g}) fast {r['wall_fast']:.0f}, paper {r['wall_paper']:.0f}"
        + (f", copy {r['wall_copy']:.0f}" if "wall_copy" in r else "") for r in rows)
        + " (each includes its compilation)", ""]
    text = "\n".join(md)
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write(text)
    jpath = os.path.splitext(args.out)[0] + ".json"
    with open(jpath, "w") as fh:
        json.dump(dict(args=vars(args), points=POINTS, grid=GRID, seed_fast=SEED_FAST,
                       seed_paper=SEED_PAPER, runtime_s=runtime, jax=jax.__version__,
                       rows=rows), fh, indent=1)
    log(f"wrote {args.out}, {jpath} ({runtime:.0f} s)")


if __name__ == "__main__":
    main()
