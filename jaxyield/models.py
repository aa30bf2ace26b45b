"""The model registry: everything generic code (sweeps, the CLI, stability, fits) needs to
address a model by name, without a branch per model.

    m = jaxyield.get_model("epm")
    p = m.params(1e-3, 0.1)                          # validated parameter Module
    curves = m.solve(p, key, strain, method="fast")  # kernel -> Curves (pure, jit/vmap)
    hom = m.solve_homogeneous(p, strain)             # deterministic homogeneous curve
    run = m.run(1e-3, 0.1, seeds=4)                  # high level -> Run
    jaxyield.run("epm", 1e-3, 0.1, seeds=4)          # the same

A third model is one more :func:`register` call with its own :class:`Model`.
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
class Model:
    """One registered model.

    name; annealing: the name of its annealing parameter ("tw", "ltilde", ...) and
    annealing_help; params(gdot, annealing, **physical): validated parameter Module;
    solve(params, key, strain, *, method, streamlines, **options) -> Curves, the kernel;
    solve_homogeneous(params, strain) -> Curves, the deterministic homogeneous curve
    (differentiable in the parameters); run(gdot, annealing, **kw) -> Run;
    methods: banded methods, the default first; homogeneous_methods: the default first
    (the deterministic one); banding: the degree-of-banding measure of a shear-rate
    profile, banding_name its name; default_strain_max(params) -> float and dstrain: the
    default save window and spacing; streamlines: default y-resolution per method;
    tail: the fraction of the window averaged for the steady state; physical: the
    physical parameters' names (besides gdot and the annealing one); options: CLI options."""

    name: str
    description: str
    annealing: str
    annealing_help: str
    params: Callable
    solve: Callable
    solve_homogeneous: Callable
    run: Callable
    methods: tuple
    homogeneous_methods: tuple
    banding: Callable
    banding_name: str
    default_strain_max: Callable
    dstrain: float
    streamlines: dict
    tail: float
    physical: tuple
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
    # any default that depends on the machine made explicit (SGR ageing: the yield queue),
    # so that a store is never resumed with other physics
    resolve: Callable = lambda params, method, options: options
    annealing_axis: tuple = ("annealing", False)
    # settings(params) -> {name: float}: the physical parameters a sweep records and passes
    # back to params() (default: every field but gdot and the annealing one)
    variant_option: str = ""
    variants: tuple = ()
    settings: Callable = None
    # the homogeneous methods that give one deterministic curve (no streamlines, elements
    # or seeds)
    deterministic: tuple = ()

    def variant(self, value):
        """The registered model this one stands for at ``variant_option`` = value (SGR:
        protocol age -> "sgr-age"); a model without variants is itself."""
        if not self.variant_option:
            return self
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


_REGISTRY: dict = {}

# the settings of the streamline-ensemble steppers (EPM and SGR)
_PAPER = ("paper", "ensemble")
_ENSEMBLE_STEPPER_OPTIONS = (
    Option("dt", "paper scheme's time step [tau0] (default 0.05; must be < 2 eta/G)", default=0.05, methods=_PAPER),
    Option("h_max", "fast method's longest step [tau0] (default 10)", default=10.0, methods=("fast",)),
    Option("dl_max", "fast method's most strain of a streamline per step (default 0.01)", default=0.01,
           methods=("fast",)),
    Option("lag_max", "fast method's most stress-jump strain per step that the rates miss (default 0.0025; SGR ageing on the native queue 1e-3)",
           methods=("fast",)),
    Option("predict", "fast method's weight of the last step in the predicted jump rate, 0 <= p < 1 (0: off; "
           "default 0.3)", default=0.3, methods=("fast",)),
    Option("chunk", "paper scheme's yields per inner iteration (default 512)", kind="int", default=512,
           methods=_PAPER),
    Option("max_steps", "fast method's cap on steps (default 2000000)", kind="int", default=2_000_000,
           methods=("fast",)),
)


def register(model: Model):
    """Add (or replace) a model in the registry; returns it."""
    _REGISTRY[model.name] = model
    return model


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
    return any(name == f"{p.name}-{v}" for p in _REGISTRY.values() for v in p.variants)


def run(model, gdot, annealing, **kw):
    """Run any registered model at one (gdot, annealing value): ``run("fluidity", 1e-3,
    1e9, seeds=4)``, ``run("sgr", 1e-3, 1.5, protocol="quench")``.  Keyword options are
    the model's ``run`` options; one that the chosen method does not read is refused."""
    m = get_model(model, kw)
    check_applies(m, kw)
    return m.run(gdot, annealing, **kw)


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


def _register_builtin():
    from . import epm, fluidity, sgr

    register(Model(
        name="fluidity", description="thermal fluidity model (paper Eqs. 1-2)",
        annealing="tw", annealing_help="sample age before shear [tau0] (>= 1e-3)",
        params=fluidity.fluidity_params, solve=fluidity.solve_banded,
        solve_homogeneous=fluidity.homogeneous_curves, run=fluidity.run_fluidity,
        methods=("fast", "paper"), homogeneous_methods=(fluidity.HOMOGENEOUS_METHOD,),
        banding=obs.banding_range, banding_name="banding_range",
        default_strain_max=fluidity.default_strain_max, dstrain=fluidity.DSTRAIN,
        streamlines=dict(fluidity.STREAMLINES), tail=0.1, physical=("eta", "l0", "delta"),
        annealing_units="tau0", capacity=fluidity.CAPACITY, lockstep=lambda method: True,
        member_bytes=fluidity.member_bytes, cost=fluidity.run_cost,
        overshoot_levels=tuple(range(2, 41, 2)), steady=fluidity.steady_value, check=fluidity.check_sweep,
        deterministic=(fluidity.HOMOGENEOUS_METHOD,),
        annealing_axis=(r"sample age $t_w$ [$\tau_0$]", False),
        options=(
            Option("grid", "alias of --streamlines (cells across the gap)", kind="int"),
            Option("eta", "solvent viscosity [G tau0] (> 0), default 0.05"),
            Option("l0", "mesoscopic length [Ly] (>= 0), default 1e-3"),
            Option("delta", "noise amplitude / gdot (0 .. 1), default 0.01"),
            Option("rtol", "step tolerance of the fast / homogeneous solver (default 1e-5 / 1e-10)",
                   methods=("fast", fluidity.HOMOGENEOUS_METHOD)),
            Option("scheme", "fast method's integrator: kvaerno5 (default) or euler", kind="str",
                   default="kvaerno5", methods=("fast",)),
            Option("max_steps", "cap on adaptive solver steps (default 200000)", kind="int", default=200_000,
                   methods=("fast", fluidity.HOMOGENEOUS_METHOD)),
            Option("dt", "paper scheme's time step [tau0] (default 0.01)", default=0.01, methods=("paper",)),
            Option("dstrain", "save spacing in strain (default 0.01)"),
        )))
    register(Model(
        name="epm", description="athermal elastoplastic ensemble",
        annealing="ltilde", annealing_help="width of the initial strain distribution (> 0; annealing is 1/ltilde)",
        params=epm.epm_params, solve=epm.solve_epm, solve_homogeneous=epm.master_curves,
        run=epm.run_epm, methods=("fast", "paper"), homogeneous_methods=epm.HOMOGENEOUS_METHODS,
        banding=obs.banding_variance, banding_name="banding_variance",
        default_strain_max=epm.default_epm_strain_max, dstrain=epm.DSTRAIN,
        streamlines=dict(fast=20, paper=20), tail=0.3, physical=("eta", "w"),
        annealing_units="1 (strain)", capacity=epm.CAPACITY, lockstep=lambda method: method != "fast",
        member_bytes=epm.member_bytes, cost=epm.run_cost,
        compiler_options=lambda method: epm.FAST_COMPILER_OPTIONS if method == "fast" else None,
        homogeneous_options=epm.master_options,
        overshoot_levels=tuple(round(0.05 * k, 2) for k in range(1, 12)), steady=epm.steady_value,
        check=epm.check_sweep,
        annealing_axis=(r"annealing $1/\tilde l$", True),
        options=(
            Option("eta", "solvent viscosity [G tau0] (> 0), default 0.05"),
            Option("w", "coupling strength (0 .. 0.5), default 0.05"),
            Option("elements", "elements per streamline M (>= 1), default 80000", kind="int", default=80_000),
            Option("dstrain", "save spacing in strain (default 0.005; master equation: its own grid)"),
        ) + _ENSEMBLE_STEPPER_OPTIONS, deterministic=("master", "meanfield")))

    _register_sgr(sgr)


# SGR's homogeneous overshoot hardly depends on gdot and spans 0.06 (quench x0 = 10) to 1.43
# (x0 = 1.1), and 0.33 (cooling at alpha = 10^-0.5) to 1.34 (1e-3): steps of 0.1 up to 0.4,
# then 0.2, so both planes get 5-9 readable contours
SGR_OVERSHOOT_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4)
# ageing at x = 0.3 overshoots more: 0.04 (t_w = 1e2, gdot = 1e-4) .. 2.5 (t_w = 1e10, gdot = 0.1)
SGR_AGE_OVERSHOOT_LEVELS = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.6, 2.0, 2.4)


def _sgr_settings(names, annealing, p):
    return {n: float(getattr(p, n)) for n in names + ("tau0",) if n != annealing}


def _register_sgr(sgr):
    """SGR: one parent ("sgr", reached with protocol=...) and a model per protocol, each
    with its own annealing parameter (age: tw, cool: alpha, quench: x0)."""
    import functools

    common = (
        Option("eta", "solvent viscosity [G tau0] (> 0), default 0.05"),
        Option("w", "coupling strength (0 .. 0.5), default 0.05"),
        Option("delta", "seed amplitude of the trap depths (0 .. 0.5), default 1e-3"),
        Option("elements", "elements per streamline M (>= 1), default 80000", kind="int", default=80_000),
        Option("dstrain", "save spacing in strain (default 0.005)"),
    ) + _ENSEMBLE_STEPPER_OPTIONS
    own = dict(age=(Option("x", "noise temperature during ageing and shear (>= 0), default 0.3"),
                    Option("queue", "fast method's thermal yield queue: auto (default: native where it builds, "
                           "else xla), native (C++, 1.7-1.8x faster a run) or xla", kind="str",
                           methods=("fast",))),
               cool=(Option("x0", "equilibration temperature before cooling (> 1), default 5"),),
               quench=())
    helps = dict(tw="ageing time before shear [tau0] (>= 0)", alpha="cooling rate [1/tau0] (> 0)",
                 x0="equilibration temperature before the quench (> 1)")
    units = dict(tw="tau0", alpha="1/tau0", x0="x_g")
    axes = dict(tw=(r"sample age $t_w$ [$\tau_0$]", False), alpha=(r"cooling rate $\alpha$", False),
                x0=(r"quench temperature $x_0$", False))
    for protocol in sgr.PROTOCOLS:
        ann = sgr.ANNEALING[protocol]
        register(Model(
            name=f"sgr-{protocol}", description=f"soft glassy rheology, protocol {protocol}",
            annealing=ann, annealing_help=helps[ann],
            params=functools.partial(sgr.sgr_params, protocol=protocol), solve=sgr.solve_sgr,
            solve_homogeneous=sgr.homogeneous_curves, run=functools.partial(sgr.run_sgr, protocol=protocol),
            methods=("fast", "paper"), homogeneous_methods=("renewal", "fast", "paper"),
            banding=obs.banding_std, banding_name="banding_std",
            default_strain_max=sgr.default_strain_max, dstrain=sgr.DSTRAIN,
            streamlines=dict(fast=20, paper=20), tail=0.3,
            physical=dict(age=("x",), cool=("x0",), quench=())[protocol] + ("eta", "w", "delta"),
            annealing_units=units[ann], capacity=sgr.CAPACITY, lockstep=lambda method: method != "fast",
            member_bytes=sgr.member_bytes, cost=sgr.run_cost,
            compiler_options=lambda method: sgr.FAST_COMPILER_OPTIONS if method == "fast" else None,
            overshoot_levels=SGR_AGE_OVERSHOOT_LEVELS if protocol == "age" else SGR_OVERSHOOT_LEVELS,
            steady=sgr.steady_value, check=sgr.check_sweep, resolve=sgr.resolve_sweep_options,
            deterministic=("renewal",),
            annealing_axis=axes[ann], options=own[protocol] + common,
            settings=functools.partial(_sgr_settings, sgr.reported(protocol)[1:], ann)))
    register(Model(
        name="sgr", description="soft glassy rheology (SI section 2): --protocol age|cool|quench",
        annealing="protocol parameter", annealing_help="tw (age), alpha (cool) or x0 (quench)",
        params=sgr.sgr_params, solve=sgr.solve_sgr, solve_homogeneous=sgr.homogeneous_curves,
        run=sgr.run_sgr, methods=("fast", "paper"), homogeneous_methods=("renewal", "fast", "paper"),
        banding=obs.banding_std, banding_name="banding_std", default_strain_max=sgr.default_strain_max,
        dstrain=sgr.DSTRAIN, streamlines=dict(fast=20, paper=20), tail=0.3, physical=("eta", "w", "delta"),
        variant_option="protocol", variants=sgr.PROTOCOLS))
