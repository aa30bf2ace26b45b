"""The EPM's registry entry: what runs, sweeps, fits, the stability analysis and the CLI
know of it, and the differentiable master-equation pieces its fits use."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .. import epm
from .._epm_master import master_equation_curve, steady_stress_renewal
from ..fit._optim import peak_quantity
from ..models import Analysis, CurveFitSpec, Model, Option, OvershootFit, register
from ..observables import banding_variance
from ..stability import epm_stability
from ._shared import ENSEMBLE_STEPPER_OPTIONS, ETA, ensemble_stability_options, figure

FIT_STRAIN = 3.0  # the overshoot fit's window: the first peak lies before l_c + a few 1/k (l_c = sqrt 2)


def _peak_quantity(gdot, theta, over, fixed):
    """(peak - over * steady stress, found) of the master-equation curve at
    ltilde = exp(-theta) (theta grows with annealing)."""
    strain, sig = master_equation_curve(gdot, jnp.exp(-theta), FIT_STRAIN, eta=fixed["eta"], tau0=fixed["tau0"])
    return peak_quantity(strain, sig, steady_stress_renewal(gdot, eta=fixed["eta"], tau0=fixed["tau0"]), over)


def curve(values, strain, cap):
    """Homogeneous EPM Sigma [G] (the master equation, solved to the static strain ``cap``)
    at the strains, for the parameter dict (gdot, ltilde, eta, tau0); differentiable."""
    u, sig = master_equation_curve(values["gdot"], values["ltilde"], cap, eta=values["eta"], tau0=values["tau0"])
    out = jnp.interp(strain, u, sig)
    return out, jnp.all(jnp.isfinite(out))


def _curve(strain, method=None):
    cap = float(np.ceil(float(np.max(strain)) + 1e-9))
    return (lambda v, s: curve(v, s, cap)), cap


MODEL = register(Model(
    name="epm", description="athermal elastoplastic ensemble",
    annealing="ltilde", annealing_help="width of the initial strain distribution (> 0; annealing is 1/ltilde)",
    params=epm.epm_params, solve=epm.solve_epm, solve_homogeneous=epm.master_curves,
    runner=epm.runner, methods=("fast", "paper"), homogeneous_methods=epm.HOMOGENEOUS_METHODS,
    banding=banding_variance, banding_name="banding_variance",
    banding_definition="B = var_n(gdot_n)/gdot^2",
    default_strain_max=epm.default_epm_strain_max, dstrain=epm.DSTRAIN,
    streamlines=dict(fast=20, paper=20), tail=0.3, physical=("eta", "w"),
    annealing_units="1 (strain)", capacity=epm.CAPACITY, lockstep=lambda method: method != "fast",
    member_bytes=epm.member_bytes, cost=epm.run_cost,
    compiler_options=lambda method: epm.FAST_COMPILER_OPTIONS if method == "fast" else None,
    homogeneous_options=epm.master_options,
    overshoot_levels=tuple(round(0.05 * k, 2) for k in range(1, 12)), steady=epm.steady_value,
    check=epm.check_sweep, resolve=epm.resolve_sweep_options, recorded_options=("queue",),
    annealing_axis=(r"annealing $1/\tilde l$", True),
    options=(
        Option("eta", f"solvent viscosity [G tau0] (> 0), default {ETA}"),
        Option("w", "coupling strength (0 .. 0.5), default 0.05"),
        Option("elements", "elements per streamline M (>= 1), default 80000", kind="int", default=80_000),
        Option("dstrain", "save spacing in strain (default 0.005; master equation: its own grid)"),
    ) + ENSEMBLE_STEPPER_OPTIONS, deterministic=("master", "meanfield"),
    overshoot_fit=OvershootFit(
        # ltilde from 0.6 (barely annealed) to 5e-3 (deeply annealed); theta = -log ltilde.  Above
        # ~0.65 the first peak rises again (at gdot = 1e-4): the mass that starts above threshold
        # resets to l = 0 at once and reaches l_c as one pulse, so the peak is not monotone there.
        parameter="ltilde", to=lambda v: -np.log(v), back=lambda th: np.exp(-th), lo=-math.log(0.6),
        hi=-math.log(5e-3), quantity=_peak_quantity, fixed=dict(eta=(ETA, 0.0, 1e6, True), tau0=(1.0, 0.0, 1e12, True))),
    curve_fit=CurveFitSpec(
        bounds=dict(ltilde=(1e-3, 3.0), eta=(1e-6, 10.0), tau0=(1e-6, 1e6), gdot=(1e-12, 10.0)),
        defaults=dict(eta=ETA, tau0=1.0), start=dict(ltilde=0.1), scan=("ltilde", np.logspace(-2.5, 0.4, 30)),
        curve=_curve),
    stability=Analysis(
        fn=epm_stability, help="athermal EPM: slow-shear dgamma = dgamma(0)/d_gamma Sigma, autodiff slopes",
        options=ensemble_stability_options((Option("eta", f"solvent viscosity (default {ETA})"),
                                            Option("w", "coupling strength of the banded runs (default 0.05)"))),
        banded_only=("dt",), figure=figure("epm_stability_figure"),
        report=("strain_at_peak", "strain_at_peak_master", "dgamma0", "omega_max", "strain_omega_positive",
                "predicted_B_max", "measured_B_max", "holds_until_si", "holds_until_linear", "wall_s"),
        title=lambda s: (f"epm stability gdot={s['gdot']:g} ltilde={s['ltilde']:g} "
                         f"(N={s['streamlines']}, M={s['elements']})")),
))
