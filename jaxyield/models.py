"""The model registry: everything generic code (sweeps, the CLI, stability, fits) needs to
address a model by name, without a branch per model.

    m = jaxyield.get_model("epm")
    p = m.params(1e-3, 0.1)                          # validated parameter Module
    curves = m.solve(p, key, strain, method="fast")  # kernel -> Curves (pure, jit/vmap)
    hom = m.solve_homogeneous(p, strain)             # deterministic homogeneous curve
    run = m.run(1e-3, 0.1, seeds=4)                  # high level -> Run
    jaxyield.run("epm", 1e-3, 0.1, seeds=4)          # the same

A new model is one more :func:`register` call with its own :class:`Model` (the built-in
ones: :mod:`jaxyield.entries`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from . import observables as obs


@dataclasses.dataclass(frozen=True)
class Option:
    """A model parameter or setting as the CLI and validation see it.  ``kind``: "float",
    "int", "str" or "flag"; ``default``: the value used when it is not given (None: the
    model chooses, e.g. per method); ``methods``: the methods (banded or homogeneous) whose
    stepper reads it (empty: every method); giving it to another is refused
    (:func:`check_applies`)."""

    name: str
    help: str
    kind: str = "float"
    default: object = None
    methods: tuple = ()


@dataclasses.dataclass(frozen=True)
class OvershootFit:
    """How :func:`jaxyield.fit_overshoot` fits a model's annealing parameter: its name, the
    fitted variable theta = to(value) and back(theta) (theta grows with annealing, so the
    peak grows with it), theta's search range [lo, hi], ``quantity(gdot, theta, over,
    fixed) -> (peak - over * steady stress, found)`` (every argument may be traced; the
    Module is built directly, so that no run-time range check enters the fit's loop), and ``fixed``:
    the other parameters, name -> (default, lo, hi, lo_open)."""

    parameter: str
    to: Callable
    back: Callable
    lo: float
    hi: float
    quantity: Callable
    fixed: dict

    def value_range(self):
        a, b = float(self.back(self.lo)), float(self.back(self.hi))
        return min(a, b), max(a, b)

    def check_fixed(self, given, model=""):
        """The fixed parameters (defaults completed) as float64 scalars: ValueError naming
        any unknown or out-of-range one."""
        import jax.numpy as jnp

        from . import _validate as V

        bad = sorted(set(given) - set(self.fixed))
        if bad:
            raise ValueError(f"unknown parameter(s) {', '.join(bad)} for {model} (allowed: {', '.join(self.fixed)})")
        out = {}
        for k, (default, lo, hi, lo_open) in self.fixed.items():
            v = given.get(k)
            out[k] = jnp.float64(default if v is None else V.number(k, v, lo=lo, hi=hi, lo_open=lo_open))
        return out


@dataclasses.dataclass(frozen=True)
class CurveFitSpec:
    """How :func:`jaxyield.fit_curve` fits a model's homogeneous curve: ``bounds`` name ->
    (lo, hi) of every parameter that may be free (each fitted in log space within them),
    ``defaults`` of those not given, ``start`` of free ones without a default, ``scan``
    (name, values): the parameter a free start is scanned for, and ``curve(strain,
    method) -> (fn(values, strain) -> (Sigma, ok), static key)``, forward-mode
    differentiable in the values; ``methods``: the curve's methods, the default first
    (empty: one)."""

    bounds: dict
    defaults: dict
    scan: tuple
    curve: Callable
    start: dict = dataclasses.field(default_factory=dict)
    methods: tuple = ()


@dataclasses.dataclass(frozen=True)
class Analysis:
    """A model's linear stability analysis as generic code sees it: ``fn(gdot, annealing,
    **options) -> result`` (with ``summary()``), ``options`` its command-line flags
    (:class:`Option`; ``int`` ones parsed as integers, ``lo`` their least value),
    ``banded_only`` the names that only its banded runs read, ``figure(result, path)``,
    ``report`` the summary keys the CLI prints under ``title(summary)``, and the cause
    named when the analysis fails."""

    fn: Callable
    help: str
    options: tuple
    figure: Callable
    report: tuple
    title: Callable
    banded_only: tuple = ()
    failure: str = "non-finite or step cap"


@dataclasses.dataclass(frozen=True)
class Model:
    """One registered model: everything generic code (runs, sweeps, fits, stability, the
    CLI) needs, so that a new model is one :func:`register` call.

    name; annealing: the name of its annealing parameter ("tw", "ltilde", ...) and
    annealing_help; params(gdot, annealing, **physical): validated parameter Module;
    solve(params, key, strain, *, method, streamlines, **options) -> Curves, the kernel;
    solve_homogeneous(params, strain) -> Curves, the deterministic homogeneous curve
    (differentiable in the parameters); methods: banded methods, the default first;
    homogeneous_methods: the default first; deterministic: those of them that give one
    curve with no seeds; banding: the degree-of-banding measure of a shear-rate profile,
    banding_name its name and banding_definition its formula; default_strain_max(params)
    -> float and dstrain: the default save window and spacing; streamlines: default
    y-resolution per method; tail: the fraction of the window averaged for the steady
    state; physical: the physical parameters' names (default: params' keyword arguments);
    options: CLI options.  ``runner``: the model's own dispatch of a run's methods (see
    :func:`jaxyield._runner.run_point`; None: the generic one through solve and
    solve_homogeneous).  ``overshoot_fit``, ``curve_fit``, ``stability``: what the fits
    and the stability analysis need (None: the model has none)."""

    name: str
    annealing: str
    params: Callable
    solve: Callable
    methods: tuple
    default_strain_max: Callable
    description: str = ""
    annealing_help: str = ""
    solve_homogeneous: Callable = None
    homogeneous_methods: tuple = ()
    deterministic: tuple = ()
    banding: Callable = obs.banding_std
    banding_name: str = "banding_std"
    banding_definition: str = "B = std_n(gdot_n)/gdot"
    dstrain: float = 0.01
    streamlines: dict = dataclasses.field(default_factory=dict)
    tail: float = 0.1
    physical: tuple = None
    options: tuple = ()
    annealing_units: str = ""
    capacity: int = 2049
    lockstep: Callable = lambda method: True
    member_bytes: Callable = lambda method, streamlines, options, capacity: (64 * capacity, 0)
    cost: Callable = lambda params, strain_max: strain_max
    compiler_options: Callable = lambda method: None
    homogeneous_options: Callable = lambda strain_max: {}
    overshoot_levels: tuple = ()
    # steady(params) -> float: the exact long-time stress of the deterministic homogeneous
    # curve, used for its steady_stress and overshoot in place of the tail mean, which no
    # short window gives (the EPM's curve oscillates, an old fluidity sample and SGR's deep
    # quenches settle long after their peak); None: the tail mean
    steady: Callable = None
    check: Callable = lambda params, method, streamlines, options: None
    # resolve(params, method, options) -> options: the options a sweep stores and runs, with
    # every default that sets the physics made explicit (SGR: the fast method's step
    # settings), so that a store is never resumed with other physics
    resolve: Callable = lambda params, method, options: options
    # options that say which implementation ran without changing the law (SGR ageing's
    # yield queue): resolved by each process that runs a chunk, recorded per run as
    # ``ran_<name>``, and not part of a store's settings
    recorded_options: tuple = ()
    # (label, inverted) of the annealing axis in phase-diagram plots (None: the parameter's
    # name, increasing)
    annealing_axis: tuple = None
    # settings(params) -> {name: float}: the physical parameters a sweep records and passes
    # back to params() (default: every field that params() takes as a keyword)
    settings: Callable = None
    # reported(params) -> names: the parameters a run's summary reports (default: gdot,
    # the annealing parameter and the physical ones)
    reported: Callable = None
    runner: Callable = None
    overshoot_fit: OvershootFit = None
    curve_fit: CurveFitSpec = None
    stability: Analysis = None
    # a model with variants (SGR's protocols): the option that picks one, its values, the
    # value meant when none is given; a variant names its parent and its value
    variant_option: str = ""
    variants: tuple = ()
    variant_default: str = None
    parent: str = ""
    variant_value: str = ""

    def __post_init__(self):
        if self.physical is None:
            import inspect

            names = tuple(inspect.signature(self.params).parameters)[2:]
            object.__setattr__(self, "physical", names)
        if self.annealing_axis is None:
            object.__setattr__(self, "annealing_axis", (self.annealing, False))

    @property
    def family(self):
        """The name a user addresses (a variant's parent)."""
        return self.parent or self.name

    def variant(self, value):
        """The registered model this one stands for at ``variant_option`` = value (SGR:
        protocol age -> "sgr-age"; None: the default variant); a model without variants is
        itself."""
        if not self.variant_option:
            return self
        if value is None:
            value = self.variant_default
        if value is None:
            raise ValueError(f"model {self.name} needs {self.variant_option} (one of {', '.join(self.variants)})")
        if value not in self.variants:
            raise ValueError(f"{self.variant_option} must be one of {', '.join(self.variants)} (got {value!r})")
        return get_model(f"{self.name}-{value}")

    def strain(self, params, strain_max=None, dstrain=None):
        """The default save grid for ``params`` (numpy): uniform from 0 past strain_max."""
        from ._runtime import save_grid

        sm = self.default_strain_max(params) if strain_max is None else float(strain_max)
        grid, t = save_grid(sm, self.dstrain if dstrain is None else dstrain, 2)
        return grid[:t]

    def run(self, gdot, annealing, **kw):
        """A run at one (gdot, annealing value) -> :class:`jaxyield.Run` (see
        :func:`jaxyield.run`)."""
        from ._runner import run_point

        return run_point(self, gdot, annealing, **kw)

    def report_names(self, params):
        """The parameters a run's summary reports."""
        if self.reported is not None:
            return tuple(self.reported(params))
        return ("gdot", self.annealing) + tuple(self.physical)


_REGISTRY: dict = {}

def register(model: Model):
    """Add (or replace) a model in the registry; returns it."""
    _REGISTRY[model.name] = model
    return model


def unregister(name):
    """Remove a model (and its variants) from the registry."""
    m = _REGISTRY.pop(name)
    for v in m.variants:
        _REGISTRY.pop(f"{name}-{v}", None)


def get_model(name, options=None) -> Model:
    """The registered model called ``name`` (ValueError naming the known ones otherwise).
    A model with variants (SGR's protocols) is resolved by popping its variant option
    from the dict ``options``, when one is given: ``get_model("sgr", {"protocol": "age"})``
    is the model "sgr-age"."""
    if isinstance(name, Model):
        m = name
    else:
        try:
            m = _REGISTRY[name]
        except (KeyError, TypeError):
            raise ValueError(f"model must be one of {', '.join(model_names())} (got {name!r})") from None
    if options is not None and m.variant_option:
        m = m.variant(options.pop(m.variant_option, None))
    return m


def model_names():
    """The names a user addresses (variants are reached through their parent)."""
    return tuple(sorted(n for n, m in _REGISTRY.items() if not _is_variant(n)))


def _is_variant(name):
    return bool(_REGISTRY[name].parent)


def run(model, gdot, annealing, **kw):
    """Run any registered model at one (gdot, annealing value) and return a
    :class:`jaxyield.Run`: ``run("fluidity", 1e-3, 1e9, seeds=4)``, ``run("sgr", 1e-3, 1.5,
    protocol="quench")`` (a model with variants without its option: the default one).
    Keyword options: homogeneous, method, seeds, seed, strain_max, dstrain, streamlines,
    the physical parameters and the model's options; one that the chosen method does not
    read is refused (see :func:`jaxyield._runner.run_point`)."""
    return get_model(model, kw).run(gdot, annealing, **kw)


def resolved_method(model, method, homogeneous):
    """The method a run uses: ``method``, or the model's default for banded or homogeneous
    runs (ValueError for a method the variant does not have)."""
    allowed = model.homogeneous_methods if homogeneous else model.methods
    if method is None:
        return allowed[0]
    if method not in allowed:
        kind = "homogeneous" if homogeneous else "banded"
        raise ValueError(f"method must be one of {', '.join(allowed)} for {kind} {model.name} runs (got {method!r})")
    return method


def check_applies(model, kw, *, method=None, homogeneous=None):
    """ValueError where ``kw`` (the options given to a run or sweep) holds one that the
    resolved method does not read: a step size of another scheme, ensemble sizes or seeds
    for a deterministic curve.  ``method``/``homogeneous`` default to those in ``kw``."""
    homogeneous = bool(kw.get("homogeneous", False)) if homogeneous is None else homogeneous
    method = resolved_method(model, kw.get("method") if method is None else method, homogeneous)
    flag = lambda name: "--" + name.replace("_", "-")
    where = f"method {method}" + (" (homogeneous)" if homogeneous else "")
    for opt in model.options:
        if opt.methods and method not in opt.methods and kw.get(opt.name) not in (None, False):
            raise ValueError(f"{opt.name} ({flag(opt.name)}) does not apply to {where}; it is read by method "
                             f"{' or '.join(m for m in opt.methods if m in model.methods + model.homogeneous_methods)}")
    if method in model.deterministic:
        for name in ("streamlines", "elements", "grid"):
            if kw.get(name) is not None:
                raise ValueError(f"{name} ({flag(name)}) does not apply to {where}: a deterministic curve "
                                 "has no streamlines or elements")
        if kw.get("seeds") is not None and int(float(kw["seeds"])) > 1:
            raise ValueError(f"seeds ({flag('seeds')}) > 1 does not apply to {where}: the curve is deterministic")
    return method
