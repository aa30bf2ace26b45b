"""The fluidity model's registry entry: what runs, sweeps, fits, the stability analysis and
the CLI know of it, and the differentiable pieces its fits use (the homogeneous peak by
diffrax's event handling, the curve in closed form and by the ODE)."""

from __future__ import annotations

import math

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .. import fluidity as fl
from ..models import Analysis, CurveFitSpec, Model, Option, OvershootFit, register
from ..observables import banding_range
from ..stability import fluidity_stability
from ._shared import ETA, figure

RTOL_ODE = 1e-12   # the fits' solves: the peak to ~1e-9 relative (against the closed form)
STRAIN_CAP = 400.0  # the peak is searched up to this strain (it lies at ~1.5 log(gdot tw) + O(1))


def _fl_vf(t, y, p):
    sigma, u = y
    f, g = fl.local_rates(p.gdot, sigma, jnp.exp(u), p)
    return (f, g * jnp.exp(-u))


def _fl_y0(p):
    return (jnp.zeros((), jnp.float64), jnp.log(p.tw))


# The homogeneous system is not stiff (see jaxyield.fluidity.solve_homogeneous): Tsit5
# against Kvaerno5 (Chord root finder) gave peaks 1e-11 instead of 1e-9 from the closed
# form, 10x faster solves, half the compile time of a curve fit (docs/fitting.md), with the
# same step cap as the model's solve (fl.DSTRAIN_MAX strain).
_SOLVER = dfx.Tsit5()
DSTRAIN_MAX = fl.DSTRAIN_MAX


def _controller(p):
    return fl.homogeneous_controller(p, RTOL_ODE, RTOL_ODE)


def fluidity_peak(p: fl.FluidityParams):
    """(peak Sigma [G], strain at peak, found) of the homogeneous run: the first
    downcrossing of d_t Sigma = f(sigma, tau), located by diffrax's event handling (Newton
    on the dense solution).  Forward-mode differentiable (jax.jvp / jax.jacfwd: the solve
    uses diffrax's ForwardMode) in every leaf of p; the peak's derivative is exact by the
    envelope theorem (d_t Sigma = 0 there, so the event time's own derivative drops out).
    found False: no overshoot (the stress never falls before STRAIN_CAP, or its peak is
    within 1e-9 of the steady stress, round-off)."""
    cond = lambda t, y, args, **kw: _fl_vf(t, y, args)[0]
    ev = dfx.Event(cond, root_finder=optx.Newton(rtol=1e-13, atol=1e-13), direction=False)
    t_cap = STRAIN_CAP / p.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_fl_vf), _SOLVER, 0.0, t_cap, None, _fl_y0(p), args=p,
        saveat=dfx.SaveAt(t1=True), stepsize_controller=_controller(p),
        max_steps=20_000, event=ev, throw=False, adjoint=dfx.ForwardMode())
    t = jax.lax.stop_gradient(sol.ts[-1])
    peak = sol.ys[0][-1] + p.eta * p.gdot
    # near the steady state d_t Sigma is round-off and can cross zero: an overshoot is one
    # that stands above the steady stress by more than that
    ss = fl.steady_stress_exact(p)
    found = (sol.result == dfx.RESULTS.event_occurred) & (t < t_cap) & (peak - ss > 1e-9 * ss)
    return peak, p.gdot * t, jax.lax.stop_gradient(found)


def _peak_quantity(gdot, theta, over, fixed):
    """(peak - over * steady stress, found): over = 0 the peak, 1 the overshoot [G]."""
    p = fl.FluidityParams(gdot=gdot, tw=jnp.exp(theta), **fixed)
    peak, _, found = fluidity_peak(p)
    return peak - over * fl.steady_stress_exact(p), found | (over == 0)


def curve_ode(values, strain):
    """Homogeneous Sigma [G] at the strains (increasing from 0 or more), for the parameter
    dict ``values`` (gdot, tw, eta, G, tau0): diffrax Tsit5, ForwardMode (forward-mode
    differentiable, so jacfwd and its Hessian pass through)."""
    p = fl.FluidityParams(gdot=values["gdot"], tw=values["tw"], eta=values["eta"], G=values["G"],
                          tau0=values["tau0"])
    ts = strain / p.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_fl_vf), _SOLVER, 0.0, ts[-1], None, _fl_y0(p), args=p, saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=_controller(p), max_steps=20_000, throw=False,
        adjoint=dfx.ForwardMode())
    return sol.ys[0] + p.eta * p.gdot, sol.result == dfx.RESULTS.successful


def curve_exact(values, strain):
    """Homogeneous Sigma [G] at the strains from the closed form
    (:func:`jaxyield.fluidity.homogeneous_exact`), for the parameter dict of curve_ode."""
    p = fl.FluidityParams(gdot=values["gdot"], tw=values["tw"], eta=values["eta"], G=values["G"],
                          tau0=values["tau0"])
    out = fl.homogeneous_exact(p, strain)
    return out, jnp.all(jnp.isfinite(out))


def _curve(strain, method=None):
    """(curve(values, strain) -> (Sigma, ok), its static key): the closed form, or the ODE."""
    return (curve_ode, "ode") if method == "ode" else (curve_exact, "exact")


MODEL = register(Model(
    name="fluidity", description="thermal fluidity model (paper Eqs. 1-2)",
    annealing="tw", annealing_help="sample age before shear [tau0] (>= 1e-3)",
    params=fl.fluidity_params, solve=fl.solve_banded,
    solve_homogeneous=fl.homogeneous_curves, runner=fl.runner,
    homogeneous_options=lambda strain_max: dict(exact=True),
    methods=("fast", "paper"), homogeneous_methods=(fl.HOMOGENEOUS_METHOD,),
    banding=banding_range, banding_name="banding_range",
    banding_definition="B = (gdot_max - gdot_min)/gdot",
    default_strain_max=fl.default_strain_max, dstrain=fl.DSTRAIN,
    streamlines=dict(fl.STREAMLINES), tail=0.1, physical=("eta", "l0", "delta"),
    annealing_units="tau0", capacity=fl.CAPACITY, lockstep=lambda method: True,
    member_bytes=fl.member_bytes, cost=fl.run_cost,
    overshoot_levels=tuple(range(2, 41, 2)), steady=fl.steady_value, check=fl.check_sweep,
    deterministic=(fl.HOMOGENEOUS_METHOD,),
    annealing_axis=(r"sample age $t_w$ [$\tau_0$]", False),
    options=(
        Option("grid", "alias of --streamlines (cells across the gap)", kind="int"),
        Option("eta", "solvent viscosity [G tau0] (> 0), default 0.05"),
        Option("l0", "mesoscopic length [Ly] (>= 0), default 1e-3"),
        Option("delta", "noise amplitude / gdot (0 .. 1), default 0.01"),
        Option("rtol", "step tolerance of the fast / homogeneous solver (default 1e-5 / 1e-10)",
               methods=("fast", fl.HOMOGENEOUS_METHOD)),
        Option("scheme", "fast method's integrator: kvaerno5 (default) or euler", kind="str",
               default="kvaerno5", methods=("fast",)),
        Option("max_steps", "cap on adaptive solver steps (default 200000)", kind="int", default=200_000,
               methods=("fast", fl.HOMOGENEOUS_METHOD)),
        Option("dt", "paper scheme's time step [tau0] (default 0.01)", default=0.01, methods=("paper",)),
        Option("dstrain", "save spacing in strain (default 0.01)"),
    ),
    overshoot_fit=OvershootFit(
        parameter="tw", to=np.log, back=np.exp, lo=math.log(1.0), hi=math.log(1e30), quantity=_peak_quantity,
        fixed=dict(eta=(ETA, 0.0, 1e6, True), l0=(1e-3, 0.0, 1e3, False), delta=(0.01, 0.0, 1e3, False),
                   G=(1.0, 0.0, 1e12, True), tau0=(1.0, 0.0, 1e12, True))),
    curve_fit=CurveFitSpec(
        bounds=dict(tw=(1e-3, 1e30), eta=(1e-6, 10.0), G=(1e-6, 1e6), tau0=(1e-6, 1e6), gdot=(1e-12, 10.0)),
        defaults=dict(eta=ETA, G=1.0, tau0=1.0), start=dict(tw=1e6),
        scan=("tw", np.logspace(0.0, 20.0, 41)), curve=_curve, methods=("exact", "ode")),
    stability=Analysis(
        fn=fluidity_stability, help="fluidity model: autodiff Jacobians along the homogeneous run",
        options=(
            Option("k", "the mode's wavenumber, m*pi (default pi)"),
            Option("eta", "solvent viscosity (default 0.05)"),
            Option("l0", "diffusion length of tau (default 1e-3)"),
            Option("delta", "noise amplitude relative to gdot (default 0.01)"),
            Option("cells", "grid of the model's vector field (default 300)", kind="int"),
            Option("strain_max", "strain window (default: the model's)"),
            Option("banded", "also run the banded model for the measured B_max", kind="flag"),
            Option("seeds", "banded realisations (default 4)", kind="int"),
            Option("seed", "base random seed of the banded runs (default 0)", kind="int"),
            Option("streamlines", "cells of the banded runs (default 300)", kind="int")),
        banded_only=("seeds", "seed", "streamlines"), figure=figure("stability_figure"),
        report=("omega_max", "strain_omega_positive", "rel_err_omega_vs_minus_dSigma_dt",
                "rel_err_omega_si_vs_minus_dSigma_dt", "stress_drop", "log_growth_over_drop",
                "log_growth_si_over_drop", "predicted_B_max", "measured_B_max", "wall_s"),
        title=lambda s: f"fluidity stability gdot={s['gdot']:g} tw={s['tw']:g} k={s['k']:.4g} ({s['cells']} cells)",
        failure="the base-state solve: non-finite or step cap"),
))
