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
    jaxyield fit curve --model fluidity|epm|sgr [--protocol age|cool|quench] --data FILE --free tw,eta [--gdot G] [--fixed k=v,...] [--method exact|ode] [--seeds mean|all|I] [--noise S]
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

import sys

import numpy as np

from ._cli_parser import (  # noqa: F401  (_parser, _UsageError: the docs tools and tests walk the parser)
    _UsageError, _as_number, _fit_fixed, _flag, _int_arg, _number_arg, _parser, _resolve)
from .io import read_curves, write_curves  # noqa: F401  (the CLI's file format, importable from here)


def _set_devices(a):
    """Force CPU host devices before JAX starts its backend (XLA reads the flag then)."""
    from ._runtime import use_host_devices

    if a.devices is None and (a.scheduler is not None or a.workers is not None):
        return None
    n = None if a.devices is None else int(_int_arg("devices", a.devices, lo=1))
    use_host_devices(n)
    return n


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
    from .fit.overshoot import _fitted
    from .io import read_curve

    m = _fitted(a.model, a.protocol, "curve_fit", "fit curve")
    if a.seeds not in ("mean", "all") and not a.seeds.isdigit():
        raise ValueError(f"--seeds must be mean, all or a seed's index (got {a.seeds!r})")
    seeds = a.seeds if a.seeds in ("mean", "all") else int(a.seeds)
    columns = None if a.columns is None else tuple(_int_arg("columns", c, lo=0) for c in a.columns.split(","))
    paths = [x.strip() for x in a.data.split(",") if x.strip()]
    read = [read_curve(p, seeds=seeds, columns=columns, model=m.family, protocol=m.variant_value or None,
                       check_header=not a.ignore_header) for p in paths]
    if len(read) > 1 or a.per_curve:
        return _fit_curves(a, paths, read)
    data = read[0]
    free = tuple(x.strip() for x in a.free.split(",") if x.strip())
    fixed = _pairs("fixed", a.fixed)
    if a.gdot is not None:
        fixed["gdot"] = _number_arg("gdot", a.gdot)
    elif "gdot" not in free and "gdot" not in fixed and (data.meta or {}).get("gdot") is None:
        raise ValueError("give --gdot (the data's shear rate), or name gdot in --free with --init gdot=...")
    noise = None if a.noise is None else _number_arg("noise", a.noise)
    if a.posterior:
        return _fit_posterior(a, data, free, fixed, noise)
    if a.out:
        raise ValueError("--out applies to --posterior (the draws)")
    r = fit_curve(data=data, model=a.model, free=free, init=_pairs("init", a.init),
                  max_iter=_int_arg("max-iter", a.max_iter, lo=1), protocol=a.protocol, method=a.method,
                  noise=noise, **fixed)
    s = r.summary()
    from .plotting import curve_fit_figure

    if not _figure_and_json(a, curve_fit_figure, r, s):
        print(f"{r.model} curve fit to {a.data} ({r.strain.size} points, {data.seeds}): rms residual "
              f"{r.rms_residual:.4g} (noise {'unknown' if r.noise is None else format(r.noise, '.3g')}, "
              f"{r.noise_source}), R^2 {r.r2:.6f}, "
              f"{r.iterations} iterations{'' if r.converged else ', NOT converged'}")
        for k in r.free:
            sd = "std not defined" if r.std[k] is None else f"+- {r.std[k]:.3g}"
            print(f"  {k:6s} {r.values[k]:.8g} {sd}")
    return _fit_exit(r.converged, r.warnings, a)


def _fit_curves(a, paths, read):
    from .fit import fit_curves
    from .plotting import curves_fit_figure

    for flag, given in (("--posterior", a.posterior), ("--noise", a.noise), ("--out", a.out)):
        if given:
            raise ValueError(f"{flag} applies to one curve (got {len(paths)} files)")
    free = tuple(x.strip() for x in a.free.split(",") if x.strip())
    per = tuple(x.strip() for x in (a.per_curve or "").split(",") if x.strip())
    fixed = _pairs("fixed", a.fixed)
    gd = [None] * len(read)
    if a.gdot is not None:
        gd = [_number_arg("gdot", g) for g in a.gdot.split(",")]
        if len(gd) == 1:
            gd = gd * len(read)
        if len(gd) != len(read):
            raise ValueError(f"--gdot must give one rate, or one a file ({len(read)}; got {len(gd)})")
    curves = []
    for p, d, g in zip(paths, read, gd):
        if g is None and "gdot" not in free and (d.meta or {}).get("gdot") is None:
            raise ValueError(f"give --gdot (one rate a file): {p} has no jaxyield header naming it")
        curves.append(dict(fixed, data=d, **({} if g is None else dict(gdot=g))))
    r = fit_curves(curves, model=a.model, free=free, per_curve=per, protocol=a.protocol, method=a.method,
                   init=_pairs("init", a.init), max_iter=_int_arg("max-iter", a.max_iter, lo=1))
    s = dict(r.summary(), data=paths)
    if not _figure_and_json(a, curves_fit_figure, r, s):
        print(f"{r.model} joint fit of {len(paths)} curves: {r.iterations} iterations"
              f"{'' if r.converged else ', NOT converged'}")
        for k in r.names:
            v = r.values[k] if k in r.values else r.per_curve[int(k.split('[')[1][:-1])][k.split('[')[0]]
            sd = "std not defined" if r.std[k] is None else f"+- {r.std[k]:.3g}"
            print(f"  {k:8s} {v:.8g} {sd}")
    return _fit_exit(r.converged, r.warnings, a)


def _fit_exit(converged, warnings, a, what="fit"):
    """A fit's exit status: 1 where it did not converge, or has warnings (each printed on
    stderr) and --accept-warnings is not given; else 0."""
    if not converged:
        print("jaxyield: error: the curve fit did not converge (see iterations; try --init or fewer --free)",
              file=sys.stderr)
        return 1
    if warnings:
        for w in warnings:
            print(f"jaxyield: warning: {w}", file=sys.stderr)
        if not a.accept_warnings:
            print(f"jaxyield: error: the {what} is doubtful (warnings above; --accept-warnings exits 0)",
                  file=sys.stderr)
            return 1
    return 0


def _fit_posterior(a, data, free, fixed, noise):
    from .fit.posterior import fit_posterior
    from .plotting import posterior_figure

    if a.out and not a.out.endswith(".nc"):
        raise ValueError(f"--out must name a .nc file (got {a.out!r})")
    p = fit_posterior(data=data, model=a.model, free=free, init=_pairs("init", a.init), protocol=a.protocol,
                      method=a.method, noise=noise, chains=_int_arg("chains", a.chains, lo=1),
                      draws=_int_arg("draws", a.draws, lo=10), warmup=_int_arg("warmup", a.warmup, lo=10),
                      key=_int_arg("key", a.key, lo=0), **fixed)
    if a.out:
        p.to_netcdf(a.out)
    s = p.summary()
    if not _figure_and_json(a, posterior_figure, p, s):
        print(f"{p.model} posterior for {a.data}: {p.n_chains} chains x {p.n_draws} draws, "
              f"{p.divergences} divergences, {p.wall_s:.1f} s")
        for k, row in p.table.items():
            lap = p.laplace.std.get(k)
            print(f"  {k:6s} {row['mean']:.6g} sd {row['sd']:.3g}  90% [{row['q05']:.6g}, {row['q95']:.6g}]  "
                  f"R-hat {row['rhat']:.3f}  ESS {row['ess']:.0f}"
                  + ("" if k not in p.free else f"  (Laplace {p.laplace.values[k]:.6g} sd "
                     f"{'n/a' if lap is None else format(lap, '.3g')})"))
    return _fit_exit(True, p.laplace.warnings + p.warnings, a, "posterior")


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
