"""Command line: a thin layer over the model registry (one code path for every model).

    jaxyield run fluidity --gdot G --tw T [--homogeneous] [--streamlines N | --grid N]
        [--seeds K] [--seed S] [--strain-max X] [--method fast|paper] [--eta E] [--l0 L]
        [--delta D] [--rtol R] [--scheme kvaerno5|euler] [--max-steps M] [--dt DT]
        [--json] [--out FILE] [--cache-dir DIR | --no-cache]
    jaxyield run epm --gdot G --ltilde L [--homogeneous] [--streamlines N] [--elements M]
        [--seeds K] [--seed S] [--strain-max X] [--method fast|paper|master|ensemble]
        [--w W] [--eta E] [--dstrain D] [--dt DT] [--h-max H] [--dl-max D] [--lag-max L] [--predict P] [--chunk C]
        [--json] [--out FILE] [--cache-dir DIR | --no-cache]
    jaxyield phase-diagram fluidity --gdot 1e-5:1e-1:9 --tw 1e2:1e12:11 --seeds 10 --out DIR
        [--scheduler ADDRESS | --workers K] [--devices D] [--json] [--quiet] [--method M]
        [--streamlines N] [--strain-max X] [--seed S] [--memory-budget B] [--chunk-size C]
        [--curves] [--order cost|grid] [model options as for run]
    jaxyield phase-diagram epm --gdot ... --ltilde ... (likewise)
    jaxyield plot DIR [--out FILE]
    jaxyield stability fluidity --gdot G --tw T [--k K] [--eta E] [--l0 L] [--delta D]
        [--cells N] [--strain-max X] [--banded [--seeds K] [--seed S] [--streamlines N]]
        [--json] [--plot FILE]
    jaxyield stability epm --gdot G --ltilde L [--eta E] [--w W] [--streamlines N] [--elements M]
        [--seeds K] [--seed S] [--banded [--dt DT]] [--json] [--plot FILE]
    jaxyield stability sgr --protocol age|cool|quench --gdot G (--tw T [--x X] | --x0 X0 | --alpha A [--x0 X0]) [--delta D]
        [--streamlines N] [--elements M] [--seeds K] [--banded [--dt DT]] [--noise-samples K (age)] [--json] [--plot FILE]
    jaxyield fit overshoot --model fluidity|epm|sgr [--protocol age|cool|quench] --gdot G[,G2,...] --target V
        [--quantity peak|overshoot] [--eta E] [--G G] [--tau0 T] [--rtol R] [--max-iter N] [--json]
    jaxyield fit curve --model fluidity|epm|sgr [--protocol age|cool|quench] --data FILE --free tw,eta [--gdot G] [--fixed k=v,...] [--method exact|ode]
        [--init k=v,...] [--max-iter N] [--json] [--plot FILE]
    jaxyield --version

Ranges a:b:n are n log-spaced values from a to b; lists v1,v2,... work too.  A phase
diagram is stored in DIR as it runs (a rerun of the same command resumes; other settings
into the same DIR are refused); ``jaxyield plot DIR`` draws its colour maps.

Compiled kernels are kept in JAX's persistent compilation cache (default
~/.cache/jaxyield/xla, or $JAXYIELD_CACHE_DIR; delete the folder to clear it), so a
repeat invocation loads them instead of compiling.

Bad input: one line on stderr, exit status 2.  A run in which any seed failed: the JSON
(or table) is still printed, with null for values that are not numbers, then one line
on stderr naming the cause, exit status 1.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .io import read_curves, write_curves  # noqa: F401  (the CLI's file format, importable from here)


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
        mp = models.add_parser(model.name, help=model.description)
        mp.add_argument("--gdot", required=True, help="imposed mean shear rate [1/tau0] (> 0)")
        _annealing_args(mp, model, "")
        mp.add_argument("--homogeneous", action="store_true",
                        help="forbid banding (methods: " + ", ".join(model.homogeneous_methods) + ")")
        defaults = ", ".join(f"{k} {v}" for k, v in model.streamlines.items())
        mp.add_argument("--streamlines", default=None, help=f"y-resolution: streamlines/cells (default {defaults})")
        mp.add_argument("--seeds", default="1", help="realisations (>= 1)")
        mp.add_argument("--seed", default="0", help="base random seed (>= 0)")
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


def _sweep_parsers(sub):
    pd = sub.add_parser("phase-diagram", help="S_max, B_max, overshoot over a (gdot x annealing) plane")
    models = pd.add_subparsers(dest="model", required=True, parser_class=_Parser)
    for model in _entry_models():
        mp = models.add_parser(model.name, help=model.description)
        mp.add_argument("--gdot", required=True, help="shear rates: a:b:n (log-spaced) or v1,v2,...")
        _annealing_args(mp, model, "values: a:b:n (log-spaced) or v1,v2,...; ")
        mp.add_argument("--seeds", default="1", help="realisations per point (>= 1)")
        mp.add_argument("--seed", default="0", help="base random seed (>= 0)")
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
    fc.add_argument("--data", required=True, help="CSV of strain,stress rows (or a file written by run --out .csv)")
    fc.add_argument("--free", required=True, help="parameters to fit, comma-separated (" + "; ".join(
        f"{v.name}: {', '.join(v.curve_fit.bounds)}" for v in _fitted_variants("curve_fit")) + ")")
    fc.add_argument("--gdot", default=None, help="shear rate of the data (default: from a jaxyield CSV's header)")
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


def _set_devices(a):
    """Force CPU host devices before JAX starts its backend (XLA reads the flag then)."""
    from ._runtime import use_host_devices

    if a.devices is None and (a.scheduler is not None or a.workers is not None):
        return None
    n = None if a.devices is None else int(_int_arg("devices", a.devices, lo=1))
    use_host_devices(n)
    return n


def _int_arg(name, v, lo=0):
    from . import _validate as V

    return V.integer(f"--{name}", _as_number(name, v), lo=lo)


def _as_number(name, v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"--{name} must be an integer (got {v!r})") from None
    return int(f) if np.isfinite(f) and f.is_integer() else v


def _phase_diagram(a):
    from ._runtime import enable_compilation_cache
    from .results import Status, dumps
    from .sweep import parse_values, phase_diagram

    model = _resolve(a)
    n_dev = _set_devices(a)
    gdot = parse_values("gdot", a.gdot)
    values = parse_values(model.annealing, a.annealing)
    kw = {model.annealing: values}
    for name, v in _given_options(a, model).items():
        kw[name] = _as_number(name, v) if _option_kind(model, name) == "int" else v
    seeds = _int_arg("seeds", a.seeds, lo=1)
    seed = _int_arg("seed", a.seed)
    streamlines = None if a.streamlines is None else _int_arg("streamlines", a.streamlines, lo=1)
    chunk = None if a.chunk_size is None else _int_arg("chunk-size", a.chunk_size, lo=1)
    workers = None if a.workers is None else _int_arg("workers", a.workers, lo=1)
    if not a.no_cache:
        enable_compilation_cache(a.cache_dir)
    import jax

    devices = min(n_dev, len(jax.local_devices())) if n_dev else None  # None: all there are
    ds = phase_diagram(model.name, gdot, seeds=seeds, seed=seed, method=a.method, streamlines=streamlines,
                       strain_max=a.strain_max, store=a.out, memory_budget=a.memory_budget, chunk_size=chunk,
                       client=a.scheduler, workers=workers, devices=devices, progress=False if a.quiet else None,
                       curves=a.curves, order=a.order, **kw)
    mean = lambda name: ds[name].mean("seed").values.tolist()  # NaN (failed) seeds skipped
    n_failed = int(ds.n_failed.sum())
    out = dict(model=model.name, annealing=model.annealing, gdot=ds.gdot.values.tolist(),
               **{model.annealing: ds[model.annealing].values.tolist()},
               S_max=mean("S_max"), B_max=mean("B_max"), overshoot=mean("overshoot"),
               peak_stress=mean("peak_stress"), drop_in_one_save=mean("drop_in_one_save"),
               overshoot_hom=ds.overshoot_hom.values.tolist(),
               n_failed=ds.n_failed.values.tolist(), seeds=seeds, wall_s=ds.attrs["wall_s"],
               n_computed=ds.attrs["n_computed"], n_reused=ds.attrs["n_reused"], store=a.out,
               compile_s=ds.attrs["compile_s"], n_chunks=ds.attrs["n_chunks"], chunk_size=ds.attrs["chunk_size"], devices=ds.attrs["devices"],
               scheduler=ds.attrs["scheduler"])
    if a.json:
        print(dumps(out))
    else:
        where = f" -> {a.out}" if a.out else ""
        print(f"{model.name} phase diagram: {gdot.size} gdot x {values.size} {model.annealing} x {seeds} seed(s) "
              f"in {out['wall_s']:.1f} s ({out['n_computed']} runs computed, {out['n_reused']} reused){where}")
        print(f"  S_max {np.nanmin(out['S_max']):.3g} .. {np.nanmax(out['S_max']):.3g}, "
              f"B_max {np.nanmin(out['B_max']):.3g} .. {np.nanmax(out['B_max']):.3g}"
              + (f"; plot: jaxyield plot {a.out}" if a.out else ""))
    if n_failed:
        st = ds.status.values
        causes = {Status(int(c)).name: int((st == c).sum()) for c in np.unique(st[st != Status.OK]) if c >= 0}
        print(f"jaxyield: error: {n_failed} of {st.size} run(s) failed ({', '.join(f'{k}: {v}' for k, v in causes.items())}); "
              "they are NaN in the Dataset and not averaged in", file=sys.stderr)
        return 1
    return 0


def _plot(a):
    import os

    from .plotting import phase_diagram_figure
    from .sweep import load

    path = a.out or os.path.join(a.dir, "phase_diagram.png")
    ds = load(a.dir)
    _check_out_file("--out", path, _IMAGES)
    phase_diagram_figure(ds, path)
    print(f"wrote {path}")
    return 0


def _stability(a):
    from ._runtime import enable_compilation_cache

    model = _resolve(a, lambda v: v.stability.options if v.stability else ())
    spec = model.stability
    if spec is None:
        raise ValueError(f"model {model.name} has no stability analysis")
    kw = {}
    for opt in spec.options:
        v = getattr(a, opt.name, None)
        if opt.kind == "flag":
            if v:
                kw[opt.name] = True
        elif v is not None:
            kw[opt.name] = (_int_arg(opt.name.replace("_", "-"), v) if opt.kind == "int" else
                            v if opt.kind == "str" else _number_arg(opt.name.replace("_", "-"), v))
    if not kw.get("banded"):
        given = [n for n in spec.banded_only if n in kw]
        if given:
            raise ValueError(f"{_flag(given[0])} sets the banded runs: give --banded as well (or leave it out)")
    if not a.no_cache:
        enable_compilation_cache(a.cache_dir)
    res = spec.fn(_number_arg("gdot", a.gdot), _number_arg(model.annealing, a.annealing), **kw)
    s = res.summary()
    if not _figure_and_json(a, spec.figure, res, s):
        print(spec.title(s))
        for key in spec.report:
            print(f"  {key:38s} {_fmt(s.get(key))}")
    if s.get("ok", True):
        return 0
    print(f"jaxyield: error: the linear analysis failed ({s.get('failure') or spec.failure})", file=sys.stderr)
    return 1


def _figure_and_json(a, figure, result, summary):
    """Draw ``figure(result, a.plot)`` when --plot is given; print the summary as JSON and
    return True when --json is (else the caller prints its table)."""
    from .results import dumps

    if a.plot:
        figure(result, a.plot)
    if a.json:
        print(dumps(summary))
    return bool(a.json)


def _pairs(name, text):
    out = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        k, eq, v = item.partition("=")
        if not eq:
            raise ValueError(f"--{name} must be k=v,... (got {item!r})")
        out[k.strip()] = _number_arg(f"{name} {k.strip()}", v)
    return out


def _fit_curve(a):
    from .fit import fit_curve
    from .io import header_gdot, read_curve

    strain, stress = read_curve(a.data)
    free = tuple(x.strip() for x in a.free.split(",") if x.strip())
    fixed = _pairs("fixed", a.fixed)
    if a.gdot is not None:
        fixed["gdot"] = _number_arg("gdot", a.gdot)
    elif "gdot" not in free and "gdot" not in fixed:
        g = header_gdot(a.data)
        if g is None:
            raise ValueError("give --gdot (the data's shear rate), or name gdot in --free with --init gdot=...")
        fixed["gdot"] = g
    r = fit_curve(strain, stress, model=a.model, free=free, init=_pairs("init", a.init),
                  max_iter=_int_arg("max-iter", a.max_iter, lo=1), protocol=a.protocol, method=a.method, **fixed)
    s = r.summary()
    from .plotting import curve_fit_figure

    if not _figure_and_json(a, curve_fit_figure, r, s):
        print(f"{r.model} curve fit to {a.data} ({r.strain.size} points): rms residual {r.rms_residual:.4g}, "
              f"R^2 {r.r2:.6f}, {r.iterations} iterations{'' if r.converged else ', NOT converged'}")
        for k in r.free:
            print(f"  {k:6s} {r.values[k]:.8g} +- {r.std[k]:.3g}")
    if not r.converged:
        print("jaxyield: error: the curve fit did not converge (see iterations; try --init or fewer --free)",
              file=sys.stderr)
        return 1
    return 0


def _fit(a):
    from ._runtime import enable_compilation_cache
    from .fit import fit_overshoot

    if not a.no_cache:
        enable_compilation_cache(a.cache_dir)

    if a.fit == "curve":
        return _fit_curve(a)
    from .results import dumps
    from .sweep import parse_values

    gdot = parse_values("gdot", a.gdot)
    fixed = {k: _number_arg(k, getattr(a, "fixed_" + k)) for k in _fit_fixed() if getattr(a, "fixed_" + k) is not None}
    r = fit_overshoot(a.model, gdot, _number_arg("target", a.target), quantity=a.quantity,
                      rtol=_number_arg("rtol", a.rtol), max_iter=_int_arg("max-iter", a.max_iter, lo=1),
                      protocol=a.protocol, **fixed)
    s = r.summary(0 if gdot.size == 1 else None)
    if a.json:
        print(dumps(s))
    else:
        for i in range(r.gdot.size):
            print(f"{r.model} gdot={r.gdot[i]:g}: {r.parameter}={r.value[i]:.10g} -> {r.quantity} "
                  f"{r.achieved[i]:.10g} (target {r.target[i]:g}, {int(r.iterations[i])} iterations"
                  f"{'' if r.converged[i] else ', NOT converged'})")
        print(f"  wall {r.wall_s:.2f} s (compile {r.compile_s:.2f} s)")
    if not r.converged.all():
        print(f"jaxyield: error: the fit did not converge to rtol={r.rtol:g} at gdot "
              f"{', '.join(f'{g:g}' for g in r.gdot[~r.converged])}", file=sys.stderr)
        return 1
    return 0


def _number_arg(name, v):
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"--{name} must be a number (got {v!r})") from None


def _kwargs(a, model):
    kw = dict(homogeneous=a.homogeneous, seeds=a.seeds, seed=a.seed)
    ints = ["seeds", "seed", "streamlines"]
    for name in ("streamlines", "strain_max", "method"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    given = _given_options(a, model)
    kw.update(given)
    ints += [name for name in given if _option_kind(model, name) == "int"]
    _as_int(kw, ints)
    return kw


def _given_options(a, model):
    """The model options set on the command line (flags only when on), as given."""
    out = {}
    for opt in model.options:
        v = getattr(a, opt.name)
        if (opt.kind == "flag" and v) or (opt.kind != "flag" and v is not None):
            out[opt.name] = True if opt.kind == "flag" else v
    return out


def _option_kind(model, name):
    """The declared kind ("float", "int", "str", "flag") of a model option."""
    return next(o.kind for o in model.options if o.name == name)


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


def _check_out_file(flag, path, suffixes):
    """ValueError (one line) unless ``path`` can be written as a new or replaced file with
    one of ``suffixes``: checked before any computing, so a long run never ends on a bad
    path."""
    import os

    if path is None:
        return
    path = str(path)
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a folder; name a file in it")
    if not path.lower().endswith(tuple(suffixes)):
        raise ValueError(f"{flag} must name a {' or '.join(suffixes)} file (got {path!r})")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{flag}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ValueError(f"{flag}: {path} is not writable")


# the image formats --plot / plot --out accept
_IMAGES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def _report(a, res, summary, label):
    from .results import dumps

    failed_write = None
    if a.out:
        try:
            write_curves(a.out, res, summary)
        except OSError as e:  # checked before the run; a disk can still fill or vanish
            failed_write = f"could not write {a.out} ({e.strerror or e}); the result is printed above"
    if a.json:
        print(dumps(summary))
    else:
        print(f"{label}, {summary['n_seeds']} seed(s)")
        for k in ("peak_stress", "strain_at_peak", "steady_stress", "overshoot", "S_max", "B_max"):
            std = summary.get(k + "_std")
            extra = f" +- {std:.4g}" if std is not None else ""
            print(f"  {k:15s} {_fmt(summary[k])}{extra}")
        print(f"  steps {summary['n_steps']}, wall {summary['wall_s']:.2f} s (compile {summary['compile_s']:.2f} s)")
    for w in summary.get("warnings") or ():
        print(f"jaxyield: warning: {w}", file=sys.stderr)
    if failed_write:
        print(f"jaxyield: error: {failed_write}", file=sys.stderr)
        return 1
    msg = res.failure_message()
    if msg:
        print(f"jaxyield: error: {msg}", file=sys.stderr)
        return 1
    return 0


def _run(a):
    from ._runtime import enable_compilation_cache

    from .models import check_applies

    model = _resolve(a)
    kw = _kwargs(a, model)
    check_applies(model, kw)
    _check_out_file("--out", a.out, (".npz", ".csv"))
    if not a.no_cache:
        enable_compilation_cache(a.cache_dir)
    res = model.run(a.gdot, a.annealing, **kw)
    s = res.summary()
    kind = "homogeneous" if a.homogeneous else "banded"
    label = f"{model.name} gdot={s['gdot']:g} {model.annealing}={s[model.annealing]:g} {kind} ({s['method']})"
    return _report(a, res, s, label)


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    text = str(message).splitlines()
    print(f"jaxyield: warning: {text[0] if text else category.__name__}", file=sys.stderr)


def main(argv=None):
    import warnings

    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        from .sweep import StoreWarning

        warnings.simplefilter("always", StoreWarning)
        return _main(argv)


def _main(argv):
    a = None
    try:
        a = _parser().parse_args(argv)
        _check_out_file("--plot", getattr(a, "plot", None), _IMAGES)
        if a.command == "run":
            return _run(a)
        if a.command == "phase-diagram":
            return _phase_diagram(a)
        if a.command == "plot":
            return _plot(a)
        if a.command == "stability":
            return _stability(a)
        if a.command == "fit":
            return _fit(a)
    except (_UsageError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"jaxyield: error: {msg}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --version and --help exit through argparse
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        resume = (f"; finished chunks are kept in {a.out}: rerun the same command to resume"
                  if a is not None and a.command == "phase-diagram" and a.out else "")
        print(f"jaxyield: interrupted{resume}", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
