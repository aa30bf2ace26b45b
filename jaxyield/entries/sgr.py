"""SGR's registry entries: one parent ("sgr", reached with protocol=...) and a model per
protocol, each with its own annealing parameter (age: tw, cool: alpha, quench: x0); what
runs, sweeps, fits, the stability analyses and the CLI know of them, and the renewal-curve
pieces the fits use."""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np

from .. import sgr
from ..fit._optim import peak_quantity
from ..models import Analysis, CurveFitSpec, Model, Option, OvershootFit, register
from ..observables import banding_std
from ..stability import sgr_ageing_stability, sgr_athermal_stability
from ._shared import ENSEMBLE_STEPPER_OPTIONS, ETA, ensemble_stability_options, figure

DEFAULT_PROTOCOL = "quench"

# SGR's homogeneous overshoot hardly depends on gdot and spans 0.06 (quench x0 = 10) to 1.43
# (x0 = 1.1), and 0.33 (cooling at alpha = 10^-0.5) to 1.34 (1e-3): steps of 0.1 up to 0.4,
# then 0.2, so both planes get 5-9 readable contours
OVERSHOOT_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4)
# ageing at x = 0.3 overshoots more: 0.04 (t_w = 1e2, gdot = 1e-4) .. 2.5 (t_w = 1e10, gdot = 0.1)
AGE_OVERSHOOT_LEVELS = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.6, 2.0, 2.4)

# the renewal curve's grid in overshoot fits: the athermal curves are smooth (peaks the same
# to 1e-4 relative at 0.01 and 0.0025); ageing's thermal survival at slow shear needs the finer one
FIT_DSTRAIN = {"age": 0.005, "cool": 0.01, "quench": 0.01}
FIT_STRAIN = {"age": 8.0, "cool": 8.0, "quench": 16.0}  # windows past the first peak over the fit ranges
CURVE_DSTRAIN = 0.005  # curve fits: the renewal's grid in strain (the data are interpolated on it)

# each protocol's fitted variable theta (grows with annealing) and its parameters from it
_THETA = {
    # ageing times 1 ... 1e20 (theta = log tw)
    "age": dict(to=np.log, back=np.exp, lo=math.log(1.0), hi=math.log(1e20),
                params=lambda th, f: dict(tw=jnp.exp(th), x=f["x"]),
                fixed=dict(x=(0.3, 0.0, 10.0, False))),
    # cooling rates 1e2 ... 1e-6 (theta = -log alpha); x0 of the equilibrium start
    "cool": dict(to=lambda v: -np.log(v), back=lambda th: np.exp(-th), lo=-math.log(1e2), hi=-math.log(1e-6),
                 params=lambda th, f: dict(alpha=jnp.exp(-th), x0=f["x0"]),
                 fixed=dict(x0=(5.0, 1.0, 1e6, True))),
    # quench temperatures 101 ... 1.01 (theta = -log(x0 - 1))
    "quench": dict(to=lambda v: -np.log(v - 1.0), back=lambda th: 1.0 + np.exp(-th), lo=-math.log(100.0),
                   hi=-math.log(0.01), params=lambda th, f: dict(x0=1.0 + jnp.exp(-th)), fixed={}),
}


def _peak_quantity(protocol):
    """One protocol's (peak - over * steady stress, found) of the renewal curve."""
    to_params = _THETA[protocol]["params"]
    du = FIT_DSTRAIN[protocol]
    n = int(round(FIT_STRAIN[protocol] / du)) + 1

    def q(gdot, theta, over, fixed):
        p = sgr.SGRParams(gdot=gdot, eta=fixed["eta"], tau0=fixed["tau0"], protocol=protocol,
                          **to_params(theta, fixed))
        strain = du * jnp.arange(n, dtype=jnp.float64)
        sig = sgr.homogeneous_curves(p, strain).stress
        # the steady stress converged to 1e-5 at 2001 points (exponential integration)
        return peak_quantity(strain, sig, sgr.steady_stress(p, n_points=2001), over)

    return q


def _overshoot_fit(protocol):
    t = _THETA[protocol]
    return OvershootFit(parameter=sgr.ANNEALING[protocol], to=t["to"], back=t["back"], lo=t["lo"], hi=t["hi"],
                        quantity=_peak_quantity(protocol),
                        fixed=dict(t["fixed"], eta=(ETA, 0.0, 1e6, True), tau0=(1.0, 0.0, 1e12, True)))


def curve(values, strain, protocol, L):
    """Homogeneous SGR Sigma [G] (the renewal curve on L points of CURVE_DSTRAIN) at the
    strains, for the parameter dict of ``protocol``; differentiable."""
    kw = {k: values[k] for k in sgr.PROTOCOL_PARAMS[protocol]}
    p = sgr.SGRParams(gdot=values["gdot"], eta=values["eta"], tau0=values["tau0"], protocol=protocol, **kw)
    u = CURVE_DSTRAIN * jnp.arange(L, dtype=jnp.float64)
    sig = p.G * sgr.renewal_moments(p, L, CURVE_DSTRAIN, second=False)[0] + p.eta * p.gdot
    out = jnp.interp(strain, u, sig)
    return out, jnp.all(jnp.isfinite(out))


def _curve(protocol, strain, method=None):
    L = int(np.ceil(float(np.max(strain)) / CURVE_DSTRAIN + 1e-9)) + 1
    return (lambda v, s: curve(v, s, protocol, L)), L


_CURVE = {  # each protocol's curve-fit bounds (x0 > 1 in log space from just above 1), defaults and scan
    "age": (dict(tw=(1e-2, 1e20), x=(1e-3, 3.0)), dict(x=0.3), ("tw", np.logspace(0.0, 16.0, 33))),
    "cool": (dict(alpha=(1e-6, 1e2), x0=(1.01, 100.0)), dict(x0=5.0), ("alpha", np.logspace(-5.0, 1.5, 27))),
    "quench": (dict(x0=(1.001, 1000.0)), {}, ("x0", 1.0 + np.logspace(-2.0, 2.0, 30))),
}


def _curve_fit(protocol):
    bounds, defaults, scan = _CURVE[protocol]
    return CurveFitSpec(bounds=dict(bounds, eta=(1e-6, 10.0), tau0=(1e-6, 1e6), gdot=(1e-12, 10.0)),
                        defaults=dict(defaults, eta=ETA, tau0=1.0), start=dict(tw=1e6, alpha=1e-2, x0=2.0),
                        scan=scan, curve=functools.partial(_curve, protocol))


_COMMON_STABILITY = (Option("eta", f"solvent viscosity (default {ETA})"),
                     Option("w", "coupling strength (default 0.05)"),
                     Option("delta", "seed amplitude of the trap depths (default 1e-3)"),
                     Option("strain_max", "window (default: the renewal curve's peak + 0.3)"))
_ATHERMAL_REPORT = ("strain_at_peak", "omega_max", "strain_omega_positive", "predicted_B_at_peak", "predicted_B_max",
                    "measured_B_max", "holds_until_quasistatic", "holds_until_linear", "distance_to_peak_linear",
                    "wall_s")


def _stability(protocol):
    title = lambda s: f"sgr stability ({protocol}) gdot={s['gdot']:g} (N={s['streamlines']}, M={s['elements']})"
    if protocol == "age":
        return Analysis(
            fn=sgr_ageing_stability, help="SGR ageing: the tangent of the cohort form along steady shear",
            options=ensemble_stability_options(
                (Option("x", "noise temperature of ageing and shear (default 0.3)"),) + _COMMON_STABILITY
                + (Option("noise_samples", "realisations of the linear noise approximation (default 16; its rms "
                          "has a relative error of about 1/sqrt(2K))", kind="int"),)),
            banded_only=("dt", "seeds"), figure=figure("sgr_stability_figure"), title=title,
            report=("strain_at_peak", "omega_over_minus_dSigma_dt", "stress_drop", "log_growth_over_drop",
                    "predicted_B_at_peak", "predicted_B_max", "measured_B_max", "holds_until_linear", "wall_s"))
    own = (Option("x0", "equilibrium temperature of the start (default 5)"),) if protocol == "cool" else ()
    return Analysis(fn=functools.partial(sgr_athermal_stability, protocol=protocol), help="SGR athermal: quasi-static force balance on the renewal curve",
                    options=ensemble_stability_options(own + _COMMON_STABILITY), banded_only=("dt",),
                    figure=figure("sgr_stability_figure"), title=title, report=_ATHERMAL_REPORT)


def _settings(names, annealing, p):
    return {n: float(getattr(p, n)) for n in names + ("tau0",) if n != annealing}


_COMMON = (
    Option("eta", f"solvent viscosity [G tau0] (> 0), default {ETA}"),
    Option("w", "coupling strength (0 .. 0.5), default 0.05"),
    Option("delta", "seed amplitude of the trap depths (0 .. 0.5), default 1e-3"),
    Option("elements", "elements per streamline M (>= 1), default 80000", kind="int", default=80_000),
    Option("dstrain", "save spacing in strain (default 0.005)"),
) + ENSEMBLE_STEPPER_OPTIONS
_OWN = dict(age=(Option("x", "noise temperature during ageing and shear (>= 0), default 0.3"),),
            cool=(Option("x0", "equilibration temperature before cooling (> 1), default 5"),),
            quench=())
_HELP = dict(tw="ageing time before shear [tau0] (>= 0)", alpha="cooling rate [1/tau0] (> 0)",
             x0="equilibration temperature before the quench (> 1)")
_UNITS = dict(tw="tau0", alpha="1/tau0", x0="x_g")
_AXES = dict(tw=(r"sample age $t_w$ [$\tau_0$]", False), alpha=(r"cooling rate $\alpha$", False),
             x0=(r"quench temperature $x_0$", False))

VARIANTS = {}
for _protocol in sgr.PROTOCOLS:
    _ann = sgr.ANNEALING[_protocol]
    VARIANTS[_protocol] = register(Model(
        name=f"sgr-{_protocol}", description=f"soft glassy rheology, protocol {_protocol}",
        annealing=_ann, annealing_help=_HELP[_ann],
        params=functools.partial(sgr.sgr_params, protocol=_protocol), solve=sgr.solve_sgr,
        solve_homogeneous=sgr.homogeneous_curves, runner=sgr.runner, parent="sgr", variant_value=_protocol,
        reported=functools.partial(lambda protocol, p: sgr.reported(protocol), _protocol),
        methods=("fast", "paper"), homogeneous_methods=sgr.HOMOGENEOUS_METHODS,
        banding=banding_std, banding_name="banding_std",
        default_strain_max=sgr.default_strain_max, dstrain=sgr.DSTRAIN,
        streamlines=dict(fast=20, paper=20), tail=0.3,
        physical=tuple(n for n in sgr.PROTOCOL_PARAMS[_protocol] if n != _ann) + ("eta", "w", "delta"),
        annealing_units=_UNITS[_ann], capacity=sgr.CAPACITY, lockstep=lambda method: method != "fast",
        member_bytes=sgr.member_bytes, cost=sgr.run_cost,
        compiler_options=lambda method: sgr.FAST_COMPILER_OPTIONS if method == "fast" else None,
        overshoot_levels=AGE_OVERSHOOT_LEVELS if _protocol == "age" else OVERSHOOT_LEVELS,
        steady=sgr.steady_value, check=sgr.check_sweep, resolve=sgr.resolve_sweep_options, recorded_options=("queue",),
        deterministic=("renewal",), annealing_axis=_AXES[_ann], options=_OWN[_protocol] + _COMMON,
        settings=functools.partial(_settings, sgr.reported(_protocol)[1:], _ann),
        overshoot_fit=_overshoot_fit(_protocol), curve_fit=_curve_fit(_protocol), stability=_stability(_protocol)))

MODEL = register(Model(
    name="sgr", description="soft glassy rheology (SI section 2): --protocol age|cool|quench",
    annealing="protocol parameter", annealing_help="tw (age), alpha (cool) or x0 (quench)",
    params=sgr.sgr_params, solve=sgr.solve_sgr, solve_homogeneous=sgr.homogeneous_curves,
    methods=("fast", "paper"), homogeneous_methods=sgr.HOMOGENEOUS_METHODS,
    banding=banding_std, banding_name="banding_std", default_strain_max=sgr.default_strain_max,
    dstrain=sgr.DSTRAIN, streamlines=dict(fast=20, paper=20), tail=0.3, physical=("eta", "w", "delta"),
    variant_option="protocol", variants=sgr.PROTOCOLS, variant_default=DEFAULT_PROTOCOL))
