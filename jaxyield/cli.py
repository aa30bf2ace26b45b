"""Command line: a thin layer over the public API.

    jaxyield run fluidity --gdot G --tw T [--homogeneous] [--eta E] [--l0 L] [--delta D]
        [--grid N] [--seeds K] [--seed S] [--strain-max X] [--method fast|paper]
        [--rtol R] [--scheme kvaerno5|euler] [--max-steps M] [--json] [--out FILE]
    jaxyield run epm --gdot G --ltilde L [--homogeneous] [--streamlines N] [--elements M]
        [--w W] [--eta E] [--seeds K] [--seed S] [--strain-max X]
        [--method fast|paper|ensemble] [--json] [--out FILE]

Bad input: one line on stderr, exit status 2.  A run whose solver failed: exit 1.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise _UsageError(message)


class _UsageError(Exception):
    """A command-line usage error (reported in one line, exit status 2)."""


def _parser():
    p = _Parser(prog="jaxyield", description="Ductile and brittle yielding simulator.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run one model at one state point")
    models = run.add_subparsers(dest="model", required=True, parser_class=_Parser)
    fl = models.add_parser("fluidity", help="thermal fluidity model (paper Eqs. 1-2)")
    fl.add_argument("--gdot", required=True, help="imposed mean shear rate (> 0)")
    fl.add_argument("--tw", required=True, help="sample age before shear (>= 0)")
    fl.add_argument("--homogeneous", action="store_true", help="forbid banding (0-D problem)")
    fl.add_argument("--eta", default="0.05", help="solvent viscosity (> 0), default 0.05")
    fl.add_argument("--l0", default="1e-3", help="mesoscopic length (>= 0), default 1e-3")
    fl.add_argument("--delta", default="0.01", help="noise amplitude / gdot (>= 0), default 0.01")
    fl.add_argument("--grid", default=None, help="cells across the gap (default 300 fast, 3000 paper)")
    fl.add_argument("--seeds", default="1", help="noise realisations (>= 1)")
    fl.add_argument("--seed", default="0", help="base random seed (>= 0)")
    fl.add_argument("--strain-max", default=None, help="strain window (default 1.5 x peak strain + 10)")
    fl.add_argument("--method", default="fast", help="fast (ours) or paper (explicit Euler, Dt=0.01)")
    fl.add_argument("--rtol", default=None, help="step tolerance of the fast / homogeneous solver")
    fl.add_argument("--scheme", default="kvaerno5", help="fast method's integrator: kvaerno5 (default) or euler")
    fl.add_argument("--max-steps", default=None, help="cap on adaptive solver steps (default 200000)")
    fl.add_argument("--json", action="store_true", help="print one JSON object")
    fl.add_argument("--out", default=None, help="write curves to FILE (.npz, or .csv)")
    ep = models.add_parser("epm", help="athermal elastoplastic ensemble")
    ep.add_argument("--gdot", required=True, help="imposed mean shear rate (> 0)")
    ep.add_argument("--ltilde", required=True, help="width of the initial strain distribution (> 0)")
    ep.add_argument("--homogeneous", action="store_true",
                    help="forbid banding (master equation, or the ensemble with --method ensemble)")
    ep.add_argument("--streamlines", default="20", help="streamlines N (>= 1), default 20")
    ep.add_argument("--elements", default="80000", help="elements per streamline M (>= 1), default 80000")
    ep.add_argument("--w", default="0.05", help="coupling strength (0 .. 0.5), default 0.05")
    ep.add_argument("--eta", default="0.05", help="solvent viscosity (> 0), default 0.05")
    ep.add_argument("--seeds", default="1", help="realisations (>= 1)")
    ep.add_argument("--seed", default="0", help="base random seed (>= 0)")
    ep.add_argument("--strain-max", default=None, help="strain window (default 3 l_c + 4 ltilde + 2)")
    ep.add_argument("--method", default=None, help="fast (default, ours), paper (Dt = 0.05), or ensemble (with --homogeneous)")
    ep.add_argument("--json", action="store_true", help="print one JSON object")
    ep.add_argument("--out", default=None, help="write curves to FILE (.npz, or .csv)")
    return p


def write_curves(path, result, meta):
    """Write strain, Sigma and B per seed.  .csv: '#'-commented JSON header, then columns
    strain, stress_seed0.., banding_seed0..; otherwise .npz with arrays strain (T,),
    stress (K,T), banding (K,T) and 'meta' (a JSON string naming units and parameters)."""
    strain = np.asarray(result.strain)
    stress, banding = np.asarray(result.stress), np.asarray(result.banding)
    bdef = ("B = var_n(gdot_n)/gdot^2" if meta.get("model") == "epm"
            else "B = (gdot_max - gdot_min)/gdot")
    meta = dict(meta, columns="strain: mean strain gdot*t; stress: total shear stress Sigma [G]; "
                              f"banding: {bdef} per seed",
                shape="stress, banding: (seeds, strain points)")
    if str(path).endswith(".csv"):
        k = stress.shape[0]
        cols = ["strain"] + [f"stress_seed{i}" for i in range(k)] + [f"banding_seed{i}" for i in range(k)]
        data = np.column_stack([strain, stress.T, banding.T])
        header = "jaxyield curves\n" + json.dumps(meta) + "\n" + ",".join(cols)
        np.savetxt(path, data, delimiter=",", header=header, comments="# ")
    else:
        with open(path, "wb") as fh:
            np.savez(fh, strain=strain, stress=stress, banding=banding, meta=json.dumps(meta))


def _run_fluidity(a):
    from . import run_fluidity

    kw = dict(homogeneous=a.homogeneous, eta=a.eta, l0=a.l0, delta=a.delta, seeds=a.seeds,
              seed=a.seed, method=a.method, scheme=a.scheme)
    for name in ("grid", "strain_max", "rtol", "max_steps"):
        v = getattr(a, name)
        if v is not None:
            kw[name] = v
    if a.method not in ("fast", "paper"):
        raise ValueError(f"--method must be one of fast, paper (got {a.method!r})")
    _as_int(kw, ("grid", "seeds", "seed", "max_steps"))
    res = run_fluidity(a.gdot, a.tw, **kw)
    s = res.summary()
    kind = "homogeneous" if a.homogeneous else f"banded ({s['method']}, grid {s['grid']})"
    label = f"fluidity gdot={s['gdot']:g} tw={s['tw']:g} {kind}"
    return _report(a, res, s, label, "see n_steps; try a smaller --rtol or --strain-max")


def _as_int(kw, names):
    for name in names:
        if name in kw:
            try:
                f = float(kw[name])
            except ValueError:
                raise ValueError(f"--{name} must be an integer (got {kw[name]!r})") from None
            if not np.isfinite(f) or not f.is_integer():
                raise ValueError(f"--{name} must be an integer (got {kw[name]!r})")
            kw[name] = int(f)


def _report(a, res, summary, label, hint):
    if a.out:
        write_curves(a.out, res, summary)
    if a.json:
        print(json.dumps(summary))
    else:
        print(f"{label}, {summary['n_seeds']} seed(s)")
        for k in ("peak_stress", "strain_at_peak", "steady_stress", "overshoot", "S_max", "B_max"):
            extra = f" +- {summary[k + '_std']:.4g}" if k + "_std" in summary else ""
            print(f"  {k:15s} {summary[k]:.6g}{extra}")
        print(f"  steps {summary['n_steps']}, wall {summary['wall_s']:.2f} s (compile {summary['compile_s']:.2f} s)")
    if not summary["ok"]:
        print(f"jaxyield: error: the solver failed on at least one run; {hint}", file=sys.stderr)
        return 1
    return 0


def _run_epm(a):
    from .epm import run_epm

    kw = dict(homogeneous=a.homogeneous, streamlines=a.streamlines, elements=a.elements, w=a.w,
              eta=a.eta, seeds=a.seeds, seed=a.seed, method=a.method)
    if a.strain_max is not None:
        kw["strain_max"] = a.strain_max
    if a.method is not None and a.method not in ("fast", "paper", "ensemble"):
        raise ValueError(f"--method must be one of fast, paper, ensemble (got {a.method!r})")
    _as_int(kw, ("streamlines", "elements", "seeds", "seed"))
    res = run_epm(a.gdot, a.ltilde, **kw)
    s = res.summary()
    kind = "homogeneous" if a.homogeneous else "banded"
    label = f"epm gdot={s['gdot']:g} ltilde={s['ltilde']:g} {kind} ({s['method']})"
    return _report(a, res, s, label, "a chunked yield loop overflowed")


def main(argv=None):
    try:
        a = _parser().parse_args(argv)
        if a.command == "run" and a.model == "fluidity":
            return _run_fluidity(a)
        if a.command == "run" and a.model == "epm":
            return _run_epm(a)
    except (_UsageError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jaxyield: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxyield: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
