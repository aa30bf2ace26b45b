"""Command line: a thin layer over the model registry (one code path for every model).

    jaxyield run fluidity --gdot G --tw T [--homogeneous] [--streamlines N | --grid N]
        [--seeds K] [--seed S] [--strain-max X] [--method fast|paper] [--eta E] [--l0 L]
        [--delta D] [--rtol R] [--scheme kvaerno5|euler] [--max-steps M] [--dt DT]
        [--json] [--out FILE] [--cache-dir DIR | --no-cache]
    jaxyield run epm --gdot G --ltilde L [--homogeneous] [--streamlines N] [--elements M]
        [--seeds K] [--seed S] [--strain-max X] [--method fast|paper|master|ensemble]
        [--w W] [--eta E] [--dstrain D] [--dt DT] [--h-max H] [--dl-max D] [--chunk C]
        [--json] [--out FILE] [--cache-dir DIR | --no-cache]
    jaxyield --version

Compiled kernels are kept in JAX's persistent compilation cache (default
~/.cache/jaxyield/xla, or $JAXYIELD_CACHE_DIR; delete the folder to clear it), so a
repeat invocation loads them instead of compiling.

Bad input: one line on stderr, exit status 2.  A run in which any seed failed: the JSON
(or table) is still printed, with null for values that are not numbers, then one line
on stderr naming the cause, exit status 1.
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


def _flag(name):
    return "--" + name.replace("_", "-")


def _parser():
    from . import __version__
    from .models import _REGISTRY

    p = _Parser(prog="jaxyield", description="Ductile and brittle yielding simulator.")
    p.add_argument("--version", action="version", version=f"jaxyield {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run one model at one state point")
    models = run.add_subparsers(dest="model", required=True, parser_class=_Parser)
    for model in _REGISTRY.values():
        mp = models.add_parser(model.name, help=model.description)
        mp.add_argument("--gdot", required=True, help="imposed mean shear rate [1/tau0] (> 0)")
        mp.add_argument(_flag(model.annealing), required=True, dest="annealing", help=model.annealing_help)
        mp.add_argument("--homogeneous", action="store_true",
                        help="forbid banding (methods: " + ", ".join(model.homogeneous_methods) + ")")
        defaults = ", ".join(f"{k} {v}" for k, v in model.streamlines.items())
        mp.add_argument("--streamlines", default=None, help=f"y-resolution: streamlines/cells (default {defaults})")
        mp.add_argument("--seeds", default="1", help="realisations (>= 1)")
        mp.add_argument("--seed", default="0", help="base random seed (>= 0)")
        mp.add_argument("--strain-max", default=None, help="strain window (default: the model's)")
        mp.add_argument("--method", default=None,
                        help="banded: " + ", ".join(model.methods) + f" (default {model.methods[0]})")
        for opt in model.options:
            if opt.kind == "flag":
                mp.add_argument(_flag(opt.name), action="store_true", help=opt.help)
            else:
                mp.add_argument(_flag(opt.name), default=None, help=opt.help)
        mp.add_argument("--json", action="store_true", help="print one JSON object")
        mp.add_argument("--out", default=None, help="write curves to FILE (.npz, or .csv)")
        mp.add_argument("--cache-dir", default=None, help="persistent compilation cache folder")
        mp.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    return p


def write_curves(path, result, meta):
    """Write strain, Sigma and B per seed.  .csv: '#'-commented JSON header, then columns
    strain, stress_seed0.., banding_seed0..; otherwise .npz with arrays strain (T,),
    stress (K,T), banding (K,T), status (K,) and 'meta' (a JSON string naming units and
    parameters).  Read back with ``jaxyield.cli.read_curves``."""
    from .results import dumps

    strain = np.asarray(result.strain)
    stress, banding = np.asarray(result.stress), np.asarray(result.banding)
    bdef = {"banding_variance": "B = var_n(gdot_n)/gdot^2", "banding_range": "B = (gdot_max - gdot_min)/gdot",
            "banding_std": "B = std_n(gdot_n)/gdot"}[result.banding_measure]
    meta = dict(meta, columns="strain: mean strain gdot*t; stress: total shear stress Sigma [G]; "
                              f"banding: {bdef} per seed",
                shape="stress, banding: (seeds, strain points)")
    if str(path).endswith(".csv"):
        k = stress.shape[0]
        cols = ["strain"] + [f"stress_seed{i}" for i in range(k)] + [f"banding_seed{i}" for i in range(k)]
        data = np.column_stack([strain, stress.T, banding.T])
        header = "jaxyield curves\n" + dumps(meta) + "\n" + ",".join(cols)
        np.savetxt(path, data, delimiter=",", header=header, comments="# ")
    else:
        with open(path, "wb") as fh:
            np.savez(fh, strain=strain, stress=stress, banding=banding, status=np.asarray(result.status),
                     meta=dumps(meta))


def read_curves(path):
    """Read a file written by ``--out``: returns (dict of arrays strain (T,), stress (K,T),
    banding (K,T), meta dict).  Plain numpy/JSON: no code is run."""
    if str(path).endswith(".csv"):
        with open(path) as fh:
            fh.readline()
            meta = json.loads(fh.readline()[2:])
        data = np.loadtxt(path, delimiter=",", ndmin=2)
        k = (data.shape[1] - 1) // 2
        return dict(strain=data[:, 0], stress=data[:, 1:1 + k].T, banding=data[:, 1 + k:].T), meta
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files if n != "meta"}
        meta = json.loads(str(z["meta"]))
    return arrays, meta


def _kwargs(a, model):
    kw = dict(homogeneous=a.homogeneous, seeds=a.seeds, seed=a.seed)
    ints = ["seeds", "seed", "streamlines"]
    for name in ("streamlines", "strain_max", "method"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    for opt in model.options:
        v = getattr(a, opt.name)
        if opt.kind == "flag":
            if v:
                kw[opt.name] = True
        elif v is not None:
            kw[opt.name] = v
            if opt.kind == "int":
                ints.append(opt.name)
    _as_int(kw, ints)
    return kw


def _as_int(kw, names):
    for name in names:
        if name in kw:
            try:
                f = float(kw[name])
            except ValueError:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer (got {kw[name]!r})") from None
            if not np.isfinite(f) or not f.is_integer():
                raise ValueError(f"--{name.replace('_', '-')} must be an integer (got {kw[name]!r})")
            kw[name] = int(f)


def _fmt(v):
    return "n/a" if v is None else f"{v:.6g}"


def _report(a, res, summary, label):
    from .results import dumps

    if a.out:
        write_curves(a.out, res, summary)
    if a.json:
        print(dumps(summary))
    else:
        print(f"{label}, {summary['n_seeds']} seed(s)")
        for k in ("peak_stress", "strain_at_peak", "steady_stress", "overshoot", "S_max", "B_max"):
            std = summary.get(k + "_std")
            extra = f" +- {std:.4g}" if std is not None else ""
            print(f"  {k:15s} {_fmt(summary[k])}{extra}")
        print(f"  steps {summary['n_steps']}, wall {summary['wall_s']:.2f} s (compile {summary['compile_s']:.2f} s)")
    msg = res.failure_message()
    if msg:
        print(f"jaxyield: error: {msg}", file=sys.stderr)
        return 1
    return 0


def _run(a):
    from .models import get_model
    from ._runtime import enable_compilation_cache

    model = get_model(a.model)
    kw = _kwargs(a, model)
    if not a.no_cache:
        enable_compilation_cache(a.cache_dir)
    res = model.run(a.gdot, a.annealing, **kw)
    s = res.summary()
    kind = "homogeneous" if a.homogeneous else "banded"
    label = f"{model.name} gdot={s['gdot']:g} {model.annealing}={s[model.annealing]:g} {kind} ({s['method']})"
    return _report(a, res, s, label)


def main(argv=None):
    try:
        a = _parser().parse_args(argv)
        if a.command == "run":
            return _run(a)
    except (_UsageError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jaxyield: error: {msg}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --version and --help exit through argparse
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        print("jaxyield: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
