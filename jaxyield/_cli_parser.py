"""The command line's parser: every subcommand and flag generated from the model registry
(a model's run options, its stability analysis's flags, its fits' parameters), and the
resolution of a parsed line to the model (or variant) it addresses."""

from __future__ import annotations

import argparse

import numpy as np


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise _UsageError(message)


class _UsageError(Exception):
    """A command-line usage error (reported in one line, exit status 2)."""


def _flag(name):
    return "--" + name.replace("_", "-")


def _parser():
    from ._version import __version__
    p = _Parser(prog="jaxyield", description="Ductile and brittle yielding simulator.")
    p.add_argument("--version", action="version", version=f"jaxyield {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run one model at one state point")
    models = run.add_subparsers(dest="model", required=True, parser_class=_Parser)
    for model in _entry_models():
        mp = _point_parser(models, model, "imposed mean shear rate [1/tau0] (> 0)", "", "realisations (>= 1)")
        mp.add_argument("--homogeneous", action="store_true",
                        help="forbid banding (methods: " + ", ".join(model.homogeneous_methods) + ")")
        defaults = ", ".join(f"{k} {v}" for k, v in model.streamlines.items())
        mp.add_argument("--streamlines", default=None, help=f"y-resolution: streamlines/cells (default {defaults})")
        mp.add_argument("--strain-max", default=None, help="strain window (default: the model's)")
        mp.add_argument("--method", default=None,
                        help="banded: " + ", ".join(model.methods) + f" (default {model.methods[0]})")
        _option_args(mp, model)
        mp.add_argument("--json", action="store_true", help="print one JSON object")
        mp.add_argument("--out", default=None, help="write curves to FILE (.npz, or .csv)")
        mp.add_argument("--cache-dir", default=None, help="persistent compilation cache folder")
        mp.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    _sweep_parsers(sub)
    return p


def _point_parser(models, model, gdot_help, annealing_what, seeds_help):
    """A model's subcommand with its shear rate(s), annealing, seeds and base seed."""
    mp = models.add_parser(model.name, help=model.description)
    mp.add_argument("--gdot", required=True, help=gdot_help)
    _annealing_args(mp, model, annealing_what)
    mp.add_argument("--seeds", default="1", help=seeds_help)
    mp.add_argument("--seed", default="0", help="base random seed (>= 0)")
    return mp


def _sweep_parsers(sub):
    pd = sub.add_parser("phase-diagram", help="S_max, B_max, overshoot over a (gdot x annealing) plane")
    models = pd.add_subparsers(dest="model", required=True, parser_class=_Parser)
    for model in _entry_models():
        mp = _point_parser(models, model, "shear rates: a:b:n (log-spaced) or v1,v2,...",
                           "values: a:b:n (log-spaced) or v1,v2,...; ", "realisations per point (>= 1)")
        mp.add_argument("--out", default=None, help="results folder: a resumable store, written as the sweep runs "
                                                    "(without it the results are printed and nothing is kept)")
        mp.add_argument("--method", default=None, help="banded: " + ", ".join(model.methods))
        mp.add_argument("--streamlines", default=None, help="y-resolution (default: the method's)")
        mp.add_argument("--strain-max", default=None, help="one strain window for all points (default: per point)")
        _option_args(mp, model)
        where = mp.add_mutually_exclusive_group()
        where.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:port)")
        where.add_argument("--workers", default=None, help="run on a local Dask cluster of K processes")
        mp.add_argument("--devices", default=None,
                        help="CPU devices in this process (default: one a core without Dask, else 1)")
        mp.add_argument("--memory-budget", default=None, help="bytes a chunk may use (default: half the free memory)")
        mp.add_argument("--chunk-size", default=None, help="members a chunk (default: from the model and budget)")
        mp.add_argument("--curves", action="store_true", help="keep every curve in the store")
        mp.add_argument("--order", default="cost", help="cost (group members of similar cost, default) or grid")
        mp.add_argument("--json", action="store_true", help="print one JSON object (seed means)")
        mp.add_argument("--quiet", action="store_true", help="no progress bar")
        mp.add_argument("--cache-dir", default=None, help="persistent compilation cache folder")
        mp.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    sp = sub.add_parser("stability", help="linear stability of the homogeneous base state (SI section 1)")
    sm = sp.add_subparsers(dest="model", required=True, parser_class=_Parser)
    for model in _entry_models():
        analysed = [v for v in _variants(model) if v.stability is not None]
        if not analysed:
            continue
        mp = sm.add_parser(model.name, help=" / ".join(dict.fromkeys(v.stability.help for v in analysed)))
        if model.variant_option:
            mp.add_argument(_flag(model.variant_option), default=None,
                            help=f"{', '.join(model.variants)} (default {model.variant_default})")
        mp.add_argument("--gdot", required=True, help="imposed mean shear rate [1/tau0] (> 0)")
        _annealing_flags(mp, model, "", analysed)
        seen = {a.dest for a in mp._actions}
        for v in analysed:
            _add_options(mp, v.stability.options, seen)
        _report_args(mp)
    from .fit import fit_models
    from .models import get_model

    ft = sub.add_parser("fit", help="gradient-based fits (optax)")
    fs = ft.add_subparsers(dest="fit", required=True, parser_class=_Parser)
    fo = fs.add_parser("overshoot", help="the annealing giving a target homogeneous peak or overshoot")
    fo.add_argument("--model", required=True, help="the model: " + ", ".join(
        f"{n} (fits {get_model(n).variant(None).overshoot_fit.parameter})" for n in fit_models()))
    fo.add_argument("--protocol", default=None, help="models with protocols: " + _protocol_help("overshoot_fit"))
    fo.add_argument("--gdot", required=True, help="shear rate(s): v or v1,v2,... or a:b:n (log-spaced)")
    fo.add_argument("--target", required=True, help="target value [G]")
    fo.add_argument("--quantity", default="peak", help="peak (stress) or overshoot (peak - steady stress)")
    for name, users in _fit_fixed().items():
        fo.add_argument(_flag(name), default=None, dest="fixed_" + name,
                        help=f"{name}, held fixed ({', '.join(users)}; default: the model's)")
    fo.add_argument("--rtol", default="1e-6", help="|achieved - target| <= rtol target (default 1e-6)")
    fo.add_argument("--max-iter", default="30", help="L-BFGS iterations at most (default 30)")
    fo.add_argument("--json", action="store_true", help="print one JSON object")
    fc = fs.add_parser("curve", help="model parameters fitted to a measured stress-strain curve")
    fc.add_argument("--model", required=True, help=", ".join(fit_models("curve_fit")) + " (its homogeneous curve)")
    fc.add_argument("--protocol", default=None, help="models with protocols: " + _protocol_help("curve_fit"))
    fc.add_argument("--data", required=True, help="the curve: a file written by run --out (.csv or .npz), or a "
                    "plain table of strain and stress (comma, semicolon, tab or blank separated; names and units "
                    "lines, decimal commas, UTF-8 or UTF-16 with BOM)")
    fc.add_argument("--per-curve", default=None, help="with several --data files (comma-separated): the free "
                    "parameters each curve has its own of (e.g. tw); the others are shared")
    fc.add_argument("--seeds", default="mean", help="of a run --out file: mean (default: the seed mean), all "
                    "(every seed a replicate) or a seed's index")
    fc.add_argument("--columns", default=None, help="of a plain table: strain and stress columns, I,J (0-based; "
                    "default 0,1, needed beyond two columns)")
    fc.add_argument("--ignore-header", action="store_true", help="fit a run --out file whose header names "
                    "another model or protocol")
    fc.add_argument("--noise", default=None, help="the data's noise level [stress units] (default: the "
                    "replicates' scatter, else estimated from the data)")
    fc.add_argument("--posterior", action="store_true", help="also sample the posterior by NUTS (BlackJAX; "
                    "log-uniform priors within the bounds, Gaussian noise, sigma sampled unless --noise)")
    fc.add_argument("--chains", default="4", help="--posterior: chains, vmapped (default 4)")
    fc.add_argument("--draws", default="1000", help="--posterior: draws a chain after warm-up (default 1000)")
    fc.add_argument("--warmup", default="1000", help="--posterior: window-adaptation steps a chain (default 1000)")
    fc.add_argument("--key", default="0", help="--posterior: random key (default 0)")
    fc.add_argument("--out", default=None, help="--posterior: write the draws to FILE (.nc, netCDF-4: ArviZ's "
                    "groups posterior, sample_stats, observed_data)")
    fc.add_argument("--accept-warnings", action="store_true", help="exit 0 when the fit converged with warnings "
                    "(a parameter on its bound, an indefinite Hessian, residuals far above the noise)")
    fc.add_argument("--free", required=True, help="parameters to fit, comma-separated (" + "; ".join(
        f"{v.name}: {', '.join(v.curve_fit.bounds)}" for v in _fitted_variants("curve_fit")) + ")")
    fc.add_argument("--gdot", default=None, help="shear rate of the data, or one a --data file, comma-separated "
                    "(default: from a jaxyield file's header)")
    fc.add_argument("--fixed", default=None, help="other parameters, k=v,... (default: the model's)")
    fc.add_argument("--init", default=None, help="starting values of free parameters, k=v,...")
    fc.add_argument("--method", default=None, help="the curve's method, the default first: " + "; ".join(
        f"{v.name}: {', '.join(v.curve_fit.methods)}" for v in _fitted_variants("curve_fit") if v.curve_fit.methods)
        + " (fluidity: exact is the closed form, ode the diffrax solve of the model's vector field)")
    fc.add_argument("--max-iter", default="200", help="L-BFGS iterations at most (default 200)")
    fc.add_argument("--json", action="store_true", help="print one JSON object")
    fc.add_argument("--plot", default=None, help="write data and fit to FILE (.png)")
    for p in (fo, fc):
        p.add_argument("--cache-dir", default=None, help="persistent compilation cache folder")
        p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")
    pl = sub.add_parser("plot", help="draw a phase-diagram store as colour maps (Figs. 3 and 5)")
    pl.add_argument("dir", help="a folder written by jaxyield phase-diagram")
    pl.add_argument("--out", default=None, help="image file (default DIR/phase_diagram.png)")


def _report_args(p):
    """--json, --plot and the compilation-cache flags of a stability subcommand."""
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", default=None, help="write the figure to FILE (.png)")
    p.add_argument("--cache-dir", default=None, help="persistent compilation cache folder")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache")


def _fitted_variants(field):
    """Every registered model (variants included, parents not) with a fit ``field``."""
    from .models import _REGISTRY

    return [m for _, m in sorted(_REGISTRY.items()) if getattr(m, field) is not None]


def _fit_fixed():
    """Each fixed parameter of an overshoot fit -> the models that take it."""
    out = {}
    for m in _fitted_variants("overshoot_fit"):
        for name in m.overshoot_fit.fixed:
            out.setdefault(name, [])
            if m.family not in out[name]:
                out[name].append(m.family)
    return dict(sorted(out.items()))


def _protocol_help(field):
    return "; ".join(f"{v.parent} {v.variant_value} ({getattr(v, field).parameter if field == 'overshoot_fit' else ', '.join(getattr(v, field).bounds)})"
                     for v in _fitted_variants(field) if v.parent)


def _entry_models():
    """The models the CLI names (a model's variants are reached through its option)."""
    from .models import get_model, model_names

    return [get_model(n) for n in model_names()]


def _variants(model):
    return [model.variant(v) for v in model.variants] if model.variant_option else [model]


def _annealing_args(mp, model, what):
    """--<annealing> (required), or for a model with variants --<variant option> and every
    variant's annealing flag (checked after parsing, :func:`_resolve`)."""
    if not model.variant_option:
        mp.add_argument(_flag(model.annealing), required=True, dest="annealing",
                        help=f"{model.annealing} {what}{model.annealing_help}")
        return
    mp.add_argument(_flag(model.variant_option), default=None,
                    help=f"{model.variant_option}: {', '.join(model.variants)} (default {model.variant_default})")
    _annealing_flags(mp, model, what, _variants(model))


def _annealing_flags(mp, model, what, variants):
    if not model.variant_option:
        mp.add_argument(_flag(model.annealing), required=True, dest="annealing",
                        help=f"{model.annealing} {what}{model.annealing_help}")
        return
    for v in variants:
        if not any(a.dest == v.annealing for a in mp._actions):
            mp.add_argument(_flag(v.annealing), default=None, dest=v.annealing,
                            help=f"{v.annealing} {what}{v.annealing_help} ({model.variant_option} {v.variant_value})")


def _option_args(mp, model):
    seen = {a.dest for a in mp._actions}
    for v in _variants(model):
        _add_options(mp, v.options, seen)


def _add_options(mp, options, seen):
    for opt in options:
        if opt.name in seen:
            continue
        seen.add(opt.name)
        if opt.kind == "flag":
            mp.add_argument(_flag(opt.name), action="store_true", help=opt.help)
        else:
            mp.add_argument(_flag(opt.name), default=None, help=opt.help)


def _resolve(a, options=lambda v: v.options):
    """The model a parsed command line addresses, with a.annealing set; for a model with
    variants (its default when the variant option is not given), flags that belong to
    another variant are refused (one line).  ``options(variant)``: the variant's flags."""
    from .models import get_model

    model = get_model(a.model)
    if not model.variant_option:
        return model
    value = getattr(a, model.variant_option)
    v = model.variant(value)
    value = v.variant_value
    mine = {v.annealing} | {o.name for o in options(v)}
    for other in _variants(model):
        for name in [other.annealing] + [o.name for o in (options(other) or ())]:
            given = getattr(a, name, None)
            if name not in mine and given not in (None, False):
                raise ValueError(f"{_flag(name)} does not apply to {model.variant_option} {value} "
                                 f"(its parameter: {_flag(v.annealing)})")
    a.annealing = getattr(a, v.annealing)
    if a.annealing is None:
        raise ValueError(f"{model.variant_option} {value} needs {_flag(v.annealing)}")
    return v




def _int_arg(name, v, lo=0):
    from . import _validate as V

    return V.integer(f"--{name}", _as_number(name, v), lo=lo)


def _as_number(name, v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"--{name} must be an integer (got {v!r})") from None
    return int(f) if np.isfinite(f) and f.is_integer() else v


def _number_arg(name, v):
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"--{name} must be a number (got {v!r})") from None
