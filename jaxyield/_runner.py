"""One run skeleton for every model: validate, solve through the model's methods, time it,
and wrap the curves as a :class:`jaxyield.Run` with the registry's tail, banding measure
and reported parameters.

A model's ``runner`` hook (its own methods: the EPM's master equation, SGR's yield queue)
gets the validated parameter Module and settings and returns a :class:`Solved`; a model
without one runs through :func:`generic_runner`, which needs only its ``solve`` and
``solve_homogeneous``.
"""

from __future__ import annotations

import dataclasses
import inspect
import time

import jax
import numpy as np

from . import _validate as V
from ._runtime import compiled, save_grid, x64
from .results import Curves, Run, trim


@dataclasses.dataclass
class Solved:
    """What a runner returns: the curves (numpy, seeds first, trimmed to the window), the
    run's settings, the compile seconds and, for a deterministic curve whose long-time
    stress is known, that stress (``steady``), where it comes from and whether it settled."""

    curves: Curves
    config: dict
    compile_s: float
    steady: float = None
    steady_settled: bool = None
    steady_source: str = "exact"


_COMMON = ("homogeneous", "method", "seeds", "seed", "strain_max", "dstrain", "streamlines")


def run_point(model, gdot, annealing, *, homogeneous=False, method=None, seeds=1, seed=0, strain_max=None,
              dstrain=None, streamlines=None, **options):
    """Run ``model`` at one (gdot, annealing value) over ``seeds`` realisations (keys
    split from ``seed``) and return a :class:`jaxyield.Run`, float64 inside whatever the
    global JAX setting.  strain_max: the window (default: the model's for these
    parameters); dstrain: the save spacing (default: the model's); streamlines: the
    y-resolution (default: the method's); options: the physical parameters (params'
    keyword arguments) and the model's options.  ValueError naming a bad or unknown one."""
    from .models import check_applies

    runner = model.runner or generic_runner
    named = {n for n, q in inspect.signature(runner).parameters.items()
             if q.kind not in (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)}
    accepted = named - {"model", "p"} - set(_COMMON)
    unknown = sorted(set(options) - set(model.physical) - accepted - {o.name for o in model.options})
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(unknown)} for model {model.name!r}; allowed: "
                         + ", ".join(sorted(set(_COMMON) | set(model.physical) | accepted
                                            | {o.name for o in model.options})))
    check_applies(model, dict(options, homogeneous=homogeneous, method=method, seeds=seeds, streamlines=streamlines))
    physical = {k: options.pop(k) for k in model.physical if k in options and options[k] is not None}
    with x64():
        p = model.params(gdot, annealing, **physical)
        allowed = model.homogeneous_methods if homogeneous else model.methods
        method = allowed[0] if method is None else V.choice("method", method, allowed)
        seeds = V.integer("seeds", seeds, lo=1, hi=100_000)
        seed = V.integer("seed", seed, lo=0, hi=2**31 - 1)
        if dstrain is not None:
            dstrain = V.number("dstrain", dstrain, lo=0, lo_open=True)
        strain_max = (float(model.default_strain_max(p)) if strain_max is None
                      else V.number("strain_max", strain_max, lo=0, lo_open=True))
        t0 = time.perf_counter()
        out = runner(model, p, homogeneous=bool(homogeneous), method=method, seeds=seeds, seed=seed,
                     strain_max=strain_max, dstrain=dstrain, streamlines=streamlines, **options)
        wall = time.perf_counter() - t0
        return Run(model.family, p, out.curves, config=out.config, wall_s=wall, compile_s=out.compile_s,
                   tail=model.tail, reported=model.report_names(p), banding_measure=model.banding_name,
                   steady=out.steady, steady_settled=out.steady_settled, steady_source=out.steady_source)


def keys_for(seed, seeds):
    """The seeds' keys: ``seeds`` keys split from PRNGKey(seed)."""
    return jax.random.split(jax.random.PRNGKey(seed), seeds)


def bucket(seeds):
    """The batch a sequential stepper compiles for ``seeds`` members: the next power of two
    from 2 (1 and 2 seeds share one program, 3 and 4 the next, ...), so that a user
    changing the seed count reuses a compiled program."""
    return max(2, 1 << max(0, int(seeds) - 1).bit_length())


def run_seeds(kind, static, solve_one, p, keys, strain, batch, compiler_options=None, sequential=False):
    """Every seed of one state point through one compiled kernel: ``solve_one(p, key,
    strain) -> Curves`` vmapped over keys in batches of ``batch`` (the last padded by
    repeating its key), compiled once per (kind, static, shapes).  sequential (members run
    one after another under vmap: the fast ensemble steppers): one batch of
    :func:`bucket` (seeds) members, the padding members given a save grid of zeros, on
    which they take no step (they cost only drawing their initial state).  Returns
    (Curves of numpy arrays over the len(keys) seeds, compile seconds)."""
    import jax.numpy as jnp

    seeds = keys.shape[0]
    if sequential:
        size = bucket(seeds)
        padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], size - seeds, 0)])
        grids = jnp.stack([jnp.asarray(strain)] * seeds + [jnp.zeros_like(jnp.asarray(strain))] * (size - seeds))
        fn = jax.vmap(solve_one, in_axes=(None, 0, 0))
        exe, comp = compiled(kind, static + ("bucket",), fn, p, padded, grids, out=lambda leaves: Curves(*leaves),
                             compiler_options=compiler_options)
        run = jax.tree_util.tree_map(np.asarray, exe(p, padded, grids))
        return jax.tree_util.tree_map(lambda a: a[:seeds], run), comp
    n_batches = -(-seeds // batch)
    padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], n_batches * batch - seeds, 0)])
    fn = jax.vmap(solve_one, in_axes=(None, 0, None))
    exe, comp = compiled(kind, static, fn, p, padded[:batch], strain, out=lambda leaves: Curves(*leaves),
                         compiler_options=compiler_options)
    runs = [jax.tree_util.tree_map(np.asarray, exe(p, padded[i * batch:(i + 1) * batch], strain))
            for i in range(n_batches)]
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a)[:seeds], *runs), comp


def deterministic_curve(kind, static, fn, p, strain, t_real):
    """One deterministic curve ``fn(p, strain) -> Curves`` compiled once per (kind,
    static, shapes), as a batch of one seed trimmed to the window; (Curves, compile s)."""
    exe, comp = compiled(kind, static, fn, p, strain, out=lambda leaves: Curves(*leaves))
    c = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], exe(p, strain))
    return trim(c, t_real), comp


def generic_runner(model, p, *, homogeneous, method, seeds, seed, strain_max, dstrain, streamlines, **options):
    """A model's methods through its registry entry alone: a deterministic homogeneous
    method through ``solve_homogeneous``, any other through ``solve`` vmapped over the
    seeds' keys (``homogeneous=True`` passed on for a homogeneous ensemble)."""
    strain, t_real = save_grid(strain_max, model.dstrain if dstrain is None else dstrain, model.capacity)
    if method in model.deterministic:
        hopt = model.homogeneous_options(strain_max)
        curves, comp = deterministic_curve(f"{model.name}-{method}", tuple(sorted(hopt.items())),
                                           lambda q, s: model.solve_homogeneous(q, s, **hopt), p, strain, t_real)
        return Solved(curves, dict(homogeneous=True, method=method, streamlines=1), comp,
                      steady=None if model.steady is None else model.steady(p))
    n = V.integer("streamlines", model.streamlines.get(method, 1) if streamlines is None else streamlines,
                  lo=1, hi=100_000)
    extra = dict(options, homogeneous=True) if homogeneous else dict(options)
    one = lambda q, k, s: model.solve(q, k, s, method=method, streamlines=n, **extra)
    curves, comp = run_seeds(f"{model.name}-{method}", (n, homogeneous) + tuple(sorted(options.items())), one, p,
                             keys_for(seed, seeds), strain, seeds, model.compiler_options(method))
    return Solved(trim(curves, t_real), dict(homogeneous=homogeneous, method=method, streamlines=n), comp)
