"""Thermal fluidity model (Eqs. 1-2 of the paper) under imposed mean shear rate.

    d_t sigma = G gdot - sigma / tau
    d_t tau   = 1 - |gdot| tau / (1 + |gdot| tau0) + (l0^2 / tau0) d_y^2 tau
    gdot(y)   = gdot_mean + (mean_y sigma - sigma(y)) / eta         (force balance)
    Sigma     = mean_y sigma + eta gdot_mean

Units G = tau0 = Ly = 1 by default.  Start: sigma = 0, tau = tw.

Three integrators, each a kernel returning :class:`jaxyield.Curves` on the saved strain
grid (uniform from 0, possibly padded by repeats of its last value):

* :func:`solve_homogeneous` -- banding forbidden, a 0-D ODE in (sigma, log tau) with
  diffrax (adaptive Tsit5, explicit: the system is not stiff, see there);
  :func:`homogeneous_exact` is its closed form.
* :func:`solve_banded` with ``method="fast"`` -- method of lines on N cells, the noise as
  the additive SDE term (delta/sqrt 12) cos(pi y) dW on sigma.  Its force-balance
  fluctuation mode (rate G/eta) is eliminated adiabatically; the slow (sigma, log tau)
  SDE is integrated in diffrax with adaptive steps by Kvaerno5 (the default) or
  drift-implicit Euler-Maruyama (``scheme="euler"``), with an O(N) structured linear solver.
* :func:`solve_banded` with ``method="paper"`` -- the published scheme: explicit Euler,
  Dt = 0.01, after every step sigma += r delta sqrt(Dt) cos(pi y), r ~ U(-1/2, 1/2).

Each integrates one run; batches over seeds or parameters come from ``jax.vmap``.
The kernels need float64 (they refuse otherwise); :func:`run_fluidity` scopes it itself.
"""

from __future__ import annotations

import math
import warnings

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _validate as V
from . import observables as obs
from ._flow import force_balance, total_stress
from ._runtime import as_f64 as _f64
from ._runtime import check_strain, compiled, require_x64, save_grid
from ._brownian import DyadicBrownianPath
from ._structured import StageChord, StructuredSolver
from .results import Curves, make_curves, solver_status, trim

TAU_FLOOR = 1e-3  # [tau0]: the least tw accepted (tau = 0 is singular: sigma/tau)
STREAMLINES = {"fast": 300, "paper": 3000}  # default cells across the gap, per method
DSTRAIN = 0.01     # default save spacing in strain
CAPACITY = 8193    # default save-grid length: holds every default window of Fig. 3's range


class FluidityParams(eqx.Module):
    """Parameters of one fluidity run (all array leaves: jit/vmap/grad pass through).

    gdot: imposed mean shear rate [1/tau0]; tw: sample age at the start of shear [tau0];
    eta: solvent viscosity [G tau0]; l0: mesoscopic length [Ly]; delta: noise amplitude
    relative to gdot (the paper's delta = 0.01 gdot is delta=0.01 here); G, tau0: modulus
    and microscopic time.
    """

    gdot: jax.Array = eqx.field(converter=_f64)
    tw: jax.Array = eqx.field(converter=_f64)
    eta: jax.Array = eqx.field(converter=_f64, default=0.05)
    l0: jax.Array = eqx.field(converter=_f64, default=1e-3)
    delta: jax.Array = eqx.field(converter=_f64, default=0.01)
    G: jax.Array = eqx.field(converter=_f64, default=1.0)
    tau0: jax.Array = eqx.field(converter=_f64, default=1.0)


def fluidity_params(gdot, tw, eta=0.05, l0=1e-3, delta=0.01, G=1.0, tau0=1.0):
    """Validated :class:`FluidityParams` (ValueError naming any bad argument; traced
    values pass through, checked when they run)."""
    tau0 = V.param("tau0", tau0, lo=0, lo_open=True)
    return FluidityParams(
        # beyond these rates the closed form's 1/a = (1 + gdot tau0)/gdot over- or
        # underflows in its square (and no window of 2e6 saves holds a peak near 1e6)
        gdot=V.param("gdot", gdot, lo=GDOT_MIN, hi=GDOT_MAX),
        tw=V.param("tw", tw, lo=TAU_FLOOR * tau0),
        eta=V.param("eta", eta, lo=0, lo_open=True),
        l0=V.param("l0", l0, lo=0),
        delta=V.param("delta", delta, lo=0, hi=1.0),  # a seed perturbation, relative to gdot
        G=V.param("G", G, lo=0, lo_open=True),
        tau0=tau0,
    )


# --------------------------------------------------------------------------- strain grid

def strain_grid(strain_max, dstrain=0.01):
    """Saved strain points 0, dstrain, ..., strain_max (numpy float64, static shape)."""
    strain_max = V.number("strain_max", strain_max, lo=0, lo_open=True)
    dstrain = V.number("dstrain", dstrain, lo=0, lo_open=True)
    n = max(2, int(math.ceil(strain_max / dstrain - 1e-9)))
    return np.linspace(0.0, n * dstrain, n + 1)


GDOT_MIN, GDOT_MAX = 1e-12, 1e6  # the shear rates the model accepts [1/tau0]


def default_strain_max(p: FluidityParams):
    """A strain window past the homogeneous peak and its decay: 1.5 gamma_peak + 10, the
    peak found on the closed form over a range widened until it holds the peak (an old
    sample sheared fast peaks at strains of hundreds and more)."""
    top = 200.0
    for _ in range(40):
        g = np.linspace(0.0, top, 20001)
        s = np.asarray(homogeneous_exact(p, jnp.asarray(g)))
        i = int(np.argmax(s))
        if i < g.size - 1:
            return float(1.5 * g[i] + 10.0)
        top *= 4.0
    raise ValueError(f"tw={float(p.tw):g} with gdot={float(p.gdot):g}: the homogeneous peak lies beyond strain "
                     f"{top / 4:.3g}; no window holds it")


# --------------------------------------------------------------------------- homogeneous

def homogeneous_exact(p: FluidityParams, strain):
    """Closed-form homogeneous Sigma(gamma) [G].

    With a = gdot/(1 + gdot tau0), A = 1/a, B = tw - A:  tau = A + B exp(-a t) and
    sigma = G gdot [A^2 (1 - e^{-at}) + B t e^{-at}] / (A + B e^{-at}).
    """
    require_x64("homogeneous_exact")
    t = strain / p.gdot
    a = p.gdot / (1.0 + p.gdot * p.tau0)
    A = 1.0 / a
    B = p.tw - A
    e = jnp.exp(-a * t)
    sigma = p.G * p.gdot * (-(A**2) * jnp.expm1(-a * t) + B * t * e) / (A + B * e)
    return sigma + p.eta * p.gdot


def homogeneous_tau_exact(p: FluidityParams, strain):
    """Closed-form homogeneous tau(gamma) = A + (tw - A) exp(-a t) [tau0]."""
    require_x64("homogeneous_tau_exact")
    a = p.gdot / (1.0 + p.gdot * p.tau0)
    return 1.0 / a + (p.tw - 1.0 / a) * jnp.exp(-a * strain / p.gdot)


def steady_stress_exact(p: FluidityParams):
    """Homogeneous steady state Sigma_ss = G (1 + gdot tau0) + eta gdot [G]."""
    return p.G * (1.0 + p.gdot * p.tau0) + p.eta * p.gdot


def steady_value(p: FluidityParams):
    """:func:`steady_stress_exact` as a float [G]: the long-time stress of the homogeneous
    curve, whose decay from the peak of an old sample outlasts any short window."""
    return float(p.G * (1.0 + float(p.gdot) * float(p.tau0)) + float(p.eta) * float(p.gdot))


def _homog_vf(t, y, p):
    sigma, u = y  # u = log tau: keeps the ageing term exact in float32 at tau ~ 1e12
    rate = jnp.exp(-u)
    a = p.gdot / (1.0 + p.gdot * p.tau0)
    return (p.G * p.gdot - sigma * rate, rate - a)


# The homogeneous system is not stiff: its rates, 1/tau and gdot/(1 + gdot tau0), are at
# most ~gdot once the stress matters (tau >= 1/gdot on the way down from tw), so an
# explicit solver is right: Tsit5 against Kvaerno5 at rtol 1e-10 (six points gdot
# 1e-5 ... 1, tw 1e-3 ... 1e30): errors against the closed form 50-300x smaller,
# warm solves 1 ms against 8-130 ms.  The step is capped at a strain of DSTRAIN_MAX: on
# the loading ramp of an old sample (sigma = G gdot t exactly, tau ~ tw) the error
# estimate vanishes and an uncapped step would jump past the peak.
DSTRAIN_MAX = 1.0


def homogeneous_controller(p, rtol, atol):
    """The adaptive step control of the homogeneous solves: PID, steps <= DSTRAIN_MAX strain."""
    return dfx.PIDController(rtol=rtol, atol=atol, dtmax=DSTRAIN_MAX / p.gdot)


HOMOGENEOUS_SOLVERS = {"tsit5": dfx.Tsit5, "kvaerno5": dfx.Kvaerno5}
HOMOGENEOUS_METHOD = "adaptive-tsit5"  # the label of the default homogeneous solve (what runs)


def solve_homogeneous(p: FluidityParams, strain, *, rtol=1e-10, atol=1e-10, dtype=jnp.float64,
                      max_steps=100_000, solver="tsit5"):
    """Homogeneous ("banding forbidden") run: adaptive Tsit5 on (sigma, log tau), steps
    of at most DSTRAIN_MAX strain.  Returns :class:`jaxyield.Curves` (banding 0) on the
    saved strains ``strain``.  solver: "tsit5" (default) or "kvaerno5" (implicit, kept for
    comparison, see benchmarks/bench_fluidity.py).

    float32 is safe here (the log-tau variable keeps 1/tau at 1e-12 exact): the peak
    agrees with float64 to ~1e-5 relative with rtol >= 1e-6.
    """
    if dtype == jnp.float64:
        require_x64("solve_homogeneous(dtype=float64)")
    if solver not in HOMOGENEOUS_SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(HOMOGENEOUS_SOLVERS)} (got {solver!r})")
    check_strain(strain)
    strain = jnp.asarray(strain, dtype)
    pc = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), p)
    y0 = (jnp.zeros((), dtype), jnp.log(pc.tw).astype(dtype))
    ts = strain / pc.gdot
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_homog_vf), HOMOGENEOUS_SOLVERS[solver](), ts[0], ts[-1], None, y0, args=pc,
        saveat=dfx.SaveAt(ts=ts), stepsize_controller=homogeneous_controller(pc, rtol, atol),
        max_steps=max_steps, throw=False,
    )
    stress = sol.ys[0] + pc.eta * pc.gdot
    return make_curves(strain, stress, jnp.zeros_like(stress), sol.stats["num_steps"],
                       solver_status(sol.result))


# --------------------------------------------------------------------------- banded

def _cells(n):
    return (jnp.arange(n, dtype=jnp.float64) + 0.5) / n


def _laplacian_zero_flux(f, n):
    pad = jnp.concatenate([f[:1], f, f[-1:]])
    return (pad[2:] - 2.0 * f + pad[:-2]) * n**2


def local_rates(gd, sigma, tau, p):
    """The model's local laws in the SI's form (f, g) = (d_t sigma [G/tau0], d_t tau
    without diffusion [1]) at local shear rate gd [1/tau0]: f = G gd - sigma/tau,
    g = 1 - |gd| tau / (1 + |gd| tau0).  Elementwise; jacfwd gives the SI's f_gdot, g_tau..."""
    agd = jnp.abs(gd)
    return p.G * gd - sigma / tau, 1.0 - agd * tau / (1.0 + agd * p.tau0)


def _banded_vf(t, y, p):
    sigma, tau = y[0], y[1]
    n = sigma.shape[0]
    gd = force_balance(sigma, p.gdot, p.eta)
    dsigma, g = local_rates(gd, sigma, tau, p)
    dtau = g + (p.l0**2 / p.tau0) * _laplacian_zero_flux(tau, n)
    return jnp.stack([dsigma, dtau])


# Gauss-Hermite rule for averages over a standard normal X: E f(X) ~ sum_k w_k f(x_k).
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(20)
_GH_W = _GH_W / _GH_W.sum()


def _fast_mode_std(p, phi, tau):
    """Std of the noise-driven shear-rate fluctuation -zeta*phi/eta in each cell.

    zeta, the cos(pi y) amplitude of the sigma noise, is an Ornstein-Uhlenbeck process
    relaxing at kappa = G/eta + 1/tau (force balance plus the cell's own Maxwell decay)
    with stationary variance c^2 / (2 kappa).  The sampled path of zeta
    (:func:`_fast_mode_path`) relaxes at G/eta alone: it is one amplitude for every cell,
    drawn before the solve, when no tau is known.  They differ by (1/tau)/(G/eta): in a
    cell flowing at rate gd, 1/tau relaxes to gd/(1 + gd tau0), so the difference is
    eta gd/(1 + gd tau0), 0.5% at gd = 0.1 and below eta/tau0 = 5% in any band."""
    kappa = p.G / p.eta + 1.0 / tau
    return jnp.abs(phi) * _noise_amplitude(p) / (jnp.sqrt(2.0 * kappa) * p.eta)


def _slow_vf(t, y, args):
    """Drift of the slow variables (s, u = log tau) after eliminating the fast mode.

    sigma = s + zeta*phi: s carries no noise, and tau's rejuvenation is averaged over
    the fast fluctuation, E_X h(gdot_s + std*X) with h(x) = |x|/(1 + |x| tau0).
    With delta = 0 this is exactly the fluidity model in (sigma, log tau)."""
    p, phi = args[0], args[1]
    s, u = y[0], y[1]
    n = s.shape[0]
    rate = jnp.exp(-u)
    tau = jnp.exp(u)
    gd = force_balance(s, p.gdot, p.eta)
    x = gd[:, None] + _fast_mode_std(p, phi, tau)[:, None] * _GH_X
    rejuv = (jnp.abs(x) / (1.0 + jnp.abs(x) * p.tau0)) @ _GH_W
    ds = p.G * gd - s * rate
    du = rate * (1.0 + (p.l0**2 / p.tau0) * _laplacian_zero_flux(tau, n)) - rejuv
    return jnp.stack([ds, du])


def _slow_diffusion(t, y, args):
    """Seed noise on log tau: the strain the fast mode leaves behind, int dgdot dt =
    -(c/G) phi W, acts on u through the slope of the rejuvenation term,
    d/dgdot [gdot/(1 + gdot tau0)] = 1/(1 + gdot tau0)^2 at the imposed rate (0.83 at
    gdot = 0.1: without it B_max comes out 10-30% high there).
    Taken at the mean rate, which is what every cell shears at before banding sets in,
    so the noise stays additive."""
    p, phi = args[0], args[1]
    slope = 1.0 / (1.0 + p.gdot * p.tau0) ** 2
    return jnp.stack([jnp.zeros_like(phi), phi * _noise_amplitude(p) * slope / p.G])


def readout(y, p):
    """(Sigma, B) of a (2, N) state (sigma, tau): B = (gdot_max - gdot_min)/gdot."""
    sigma = y[0]
    return total_stress(sigma, p.gdot, p.eta), obs.banding_range(force_balance(sigma, p.gdot, p.eta), p.gdot)


def _initial_state(p, n, log_tau=False):
    tau = jnp.log(p.tw) if log_tau else p.tw
    return jnp.stack([jnp.zeros((n,)), jnp.full((n,), 1.0) * tau])


def _noise_amplitude(p):
    # per unit time: variance of r*delta*sqrt(Dt) kicks is delta^2 Dt / 12
    return p.delta * p.gdot / jnp.sqrt(12.0)


def _fast_mode_path(p, key, ts):
    """Exact OU samples of the fast cos-mode amplitude zeta at the saved times, relaxing
    at G/eta (the cells' 1/tau left out: see :func:`_fast_mode_std`)."""
    kappa = p.G / p.eta
    v = _noise_amplitude(p) ** 2 / (2.0 * kappa)
    decay = jnp.exp(-kappa * jnp.diff(ts))
    xi = jax.random.normal(key, ts.shape, dtype=ts.dtype)

    def step(z, inp):
        a, x = inp
        z = a * z + jnp.sqrt(v * (1.0 - a**2)) * x
        return z, z

    z0 = jnp.sqrt(v) * xi[0]
    _, zs = jax.lax.scan(step, z0, (decay, xi[1:]))
    return jnp.concatenate([z0[None], zs])


BROWNIAN_DEPTH = 30
_SCHEMES = {"euler": (dfx.ImplicitEuler, 1.5), "kvaerno5": (dfx.Kvaerno5, 5.0)}


def _solve_fast(p, key, strain, n, rtol, dstrain_max, max_steps, scheme="kvaerno5"):
    """Two-scale scheme.  The force-balance mode of the sigma noise relaxes at G/eta,
    thousands of times faster than anything else; it is eliminated adiabatically
    (its exact OU statistics enter tau's rejuvenation and B), and the slow (s, log tau)
    SDE is integrated with adaptive steps by an L-stable implicit method: Kvaerno5 (ESDIRK,
    5th order in the drift; the additive noise enters each stage linearly), or
    drift-implicit Euler-Maruyama with scheme="euler"."""
    ts = strain / p.gdot
    phi = jnp.cos(jnp.pi * _cells(n))
    k_slow, k_fast = jax.random.split(key)
    zs = _fast_mode_path(p, k_fast, ts)
    # Resolved to 2**-30 of the window (1e-7 strain in a window of 100), far below any step.
    bm = DyadicBrownianPath(ts[0], ts[-1], k_slow, depth=BROWNIAN_DEPTH)
    terms = dfx.MultiTerm(dfx.ODETerm(_slow_vf), dfx.ControlTerm(_slow_diffusion, bm))
    root = dfx.with_stepsize_controller_tols(StageChord)(linear_solver=StructuredSolver())
    solver_cls, order = _SCHEMES[scheme]
    ctrl = dfx.PIDController(rtol=rtol, atol=rtol, dtmax=dstrain_max / p.gdot, error_order=order)
    dt_save = ts[1] - ts[0]

    def save(t, y, args):
        q, ph = args[0], args[1]
        k = jnp.clip(jnp.round((t - ts[0]) / dt_save).astype(jnp.int32), 0, ts.shape[0] - 1)
        return readout(jnp.stack([y[0] + zs[k] * ph, y[1]]), q)

    with warnings.catch_warnings():
        # Additive noise: Ito and Stratonovich coincide, so diffrax's warning does not apply.
        warnings.filterwarnings("ignore", message=".*(ImplicitEuler|Kvaerno5). is not marked as converging")
        sol = dfx.diffeqsolve(
            terms, solver_cls(root_finder=root), ts[0], ts[-1], 1e-3 / p.gdot,
            _initial_state(p, n, log_tau=True), args=(p, phi), saveat=dfx.SaveAt(ts=ts, fn=save),
            stepsize_controller=ctrl, max_steps=max_steps, throw=False,
        )
    stress, banding = sol.ys
    return make_curves(strain, stress, banding, sol.stats["num_steps"], solver_status(sol.result))


def _solve_paper(p, key, strain, n, dt):
    """Explicit Euler at step ~dt (adjusted so a whole number of steps lands on each
    saved strain), with the paper's per-step uniform kick.  Padding intervals of the
    save grid (repeated strains) take no steps."""
    dt_save = (strain[1] - strain[0]) / p.gdot
    n_inner = jnp.maximum(jnp.round(dt_save / dt), 1).astype(jnp.int32)
    h = dt_save / n_inner
    phi = jnp.cos(jnp.pi * _cells(n))
    kick = jnp.stack([p.delta * p.gdot * jnp.sqrt(h) * phi, jnp.zeros_like(phi)])

    def step(i, carry):
        y, k = carry
        r = jax.random.uniform(jax.random.fold_in(k, i), dtype=jnp.float64) - 0.5
        return y + h * _banded_vf(None, y, p) + r * kick, k

    def save(y, inp):
        k, real = inp
        y, _ = jax.lax.fori_loop(0, jnp.where(real, n_inner, 0), step, (y, k))
        return y, readout(y, p)

    y0 = _initial_state(p, n)
    keys = jax.random.split(key, strain.shape[0] - 1)
    real = jnp.diff(strain) > 0
    _, (stress, banding) = jax.lax.scan(save, y0, (keys, real))
    s0, b0 = readout(y0, p)
    stress = jnp.concatenate([s0[None], stress])
    banding = jnp.concatenate([b0[None], banding])
    n_steps = n_inner.astype(jnp.int64) * jnp.sum(real, dtype=jnp.int64)
    return make_curves(strain, stress, banding, n_steps)


def check_paper_stability(p, n, dt):
    """ValueError if the explicit scheme is unstable at this step (checked when the
    parameters are concrete): the force-balance mode is multiplied by 1 - G dt/eta a step
    (|.| < 1 needs dt < 2 eta/G) and the explicit tau diffusion needs dt l0^2 4 N^2/tau0 < 2."""
    try:
        G, eta, l0, tau0, dt = (float(v) for v in (p.G, p.eta, p.l0, p.tau0, dt))
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return
    if G * dt / eta >= 2.0:
        raise ValueError(f"dt must be < 2 eta/G = {2 * eta / G:g} for the paper scheme's explicit force "
                         f"balance (got dt={dt:g}, eta={eta:g}); use method='fast' or a smaller dt")
    if 4.0 * dt * l0**2 * n**2 / tau0 >= 2.0:
        raise ValueError(f"dt must be < tau0/(2 l0^2 N^2) = {tau0 / (2 * l0**2 * n**2):g} for the paper "
                         f"scheme's explicit tau diffusion on N={n} cells (got dt={dt:g}); use fewer "
                         "streamlines, a smaller dt or method='fast'")


def solve_banded(p: FluidityParams, key, strain, *, method="fast", streamlines=None, grid=None,
                 rtol=1e-5, dstrain_max=0.25, max_steps=200_000, dt=0.01, scheme="kvaerno5"):
    """Banding-allowed run for one key on ``streamlines`` cells across the gap (cell
    centres, zero-flux walls; default 300 for method="fast", 3000 for "paper", as in
    :func:`run_fluidity`; ``grid`` is an alias).  Returns :class:`jaxyield.Curves`.

    method="fast": the fast force-balance mode eliminated adiabatically (exact OU
    statistics), the slow (sigma, log tau) SDE by ``scheme`` ("kvaerno5" or "euler")
    with adaptive steps (PID control at tolerance ``rtol``, at most ``dstrain_max``
    strain a step), an O(N) structured linear solver for the Newton (chord) iterations.
    method="paper": explicit Euler with time step ``dt`` (0.01 in the paper; refused
    where it is unstable, see :func:`check_paper_stability`).
    Not jitted itself: wrap in ``jax.jit``/``jax.vmap`` (``run_fluidity`` does).
    """
    require_x64("solve_banded")
    n = _streamlines(method, streamlines, grid)
    check_strain(strain)
    strain = jnp.asarray(strain, jnp.float64)
    if method == "fast":
        V.choice("scheme", scheme, tuple(_SCHEMES))
        return _solve_fast(p, key, strain, n, rtol, dstrain_max, max_steps, scheme)
    check_paper_stability(p, n, dt)
    return _solve_paper(p, key, strain, n, dt)


def _streamlines(method, streamlines, grid):
    V.choice("method", method, tuple(STREAMLINES))
    if streamlines is not None and grid is not None and streamlines != grid:
        raise ValueError(f"streamlines and its alias grid disagree ({streamlines} vs {grid})")
    n = streamlines if streamlines is not None else grid
    return V.integer("streamlines", STREAMLINES[method] if n is None else n, lo=2, hi=100_000)


def homogeneous_curves(p: FluidityParams, strain, *, rtol=1e-10, max_steps=100_000, exact=False):
    """The registry's deterministic homogeneous kernel: :func:`solve_homogeneous`, or with
    ``exact=True`` the closed form :func:`homogeneous_exact` on the same grid (no steps;
    what sweeps run: the ODE agrees with it to ~1e-9 and costs 50 ms a member)."""
    if exact:
        check_strain(strain)
        stress = homogeneous_exact(p, jnp.asarray(strain, jnp.float64))
        return make_curves(strain, stress, jnp.zeros_like(stress), 0)
    return solve_homogeneous(p, strain, rtol=rtol, atol=rtol, max_steps=max_steps)


# --------------------------------------------------------------------------- sweeps

def member_bytes(method, streamlines, options, capacity):
    """Memory of one member of a vmapped batch [bytes], and the part paid once per device:
    the (sigma, tau) state and ~30 solver copies of it (Kvaerno5 stages, Newton, error
    estimate), the saved curves and the fast-mode path over the save grid."""
    return 8 * (64 * streamlines + 6 * capacity), 0


def check_sweep(p, method, streamlines, options):
    """ValueError where a sweep's settings cannot run (checked once, before tracing)."""
    _streamlines(method, streamlines, None)
    if "scheme" in options:
        V.choice("scheme", options["scheme"], tuple(_SCHEMES))
    if method == "paper":
        check_paper_stability(p, streamlines, V.number("dt", options.get("dt", 0.01), lo=0, lo_open=True))
    if "rtol" in options:
        V.number("rtol", options["rtol"], lo=1e-12, hi=1e-1)
    if "max_steps" in options:
        V.integer("max_steps", options["max_steps"], lo=1, hi=10**9)


def run_cost(p, strain_max):
    """Relative cost of one banded run of the fast method (for ordering a sweep): its
    strain window.  The step cap (a quarter strain a step) sets most of the step count:
    over 5 gdot x 6 tw of Fig. 3's plane, banded steps correlate with the window at 0.98
    and with the homogeneous solve's steps at 0.06 (sweeps with chunk_size=1, N = 100)."""
    return float(strain_max)


# --------------------------------------------------------------------------- high level

REPORTED = ("gdot", "tw", "eta", "l0", "delta")


def run_fluidity(gdot, tw, **kw):
    """Run the fluidity model at one (gdot, tw) over ``seeds`` noise realisations and
    return a :class:`jaxyield.Run` (float64 inside, whatever the global JAX setting):
    ``jaxyield.run("fluidity", gdot, tw, **kw)``.

    homogeneous=True solves the 0-D problem (one curve, no noise; method
    HOMOGENEOUS_METHOD, the only one).  Otherwise the banding variant, method "fast"
    (default) or "paper", on ``streamlines`` cells (alias ``grid``; default 300 for
    method="fast", 3000 for "paper"), all seeds (default 1, keys from ``seed``, default 0)
    in one vmapped call.  eta, l0, delta: the physical parameters (default 0.05, 1e-3,
    0.01).  strain_max defaults to 1.5x the homogeneous peak strain + 10; curves are saved
    every ``dstrain`` (default 0.01).  rtol: the fast method's step tolerance (default
    1e-5) or the homogeneous solve's (default 1e-10); max_steps caps the adaptive solvers'
    steps (default 200000; a seed that hits it comes back with status MAX_STEPS); scheme:
    the fast method's integrator (kvaerno5, default, or euler); dt: the paper scheme's step
    (default 0.01).  An option the chosen method does not read is refused.  New parameter
    values, seeds and windows (up to the save-grid capacity) reuse the compiled kernel.
    """
    from .models import run

    return run("fluidity", gdot, tw, **kw)


def runner(model, p, *, homogeneous, method, seeds, seed, strain_max, dstrain, streamlines, grid=None, rtol=None,
           max_steps=200_000, scheme="kvaerno5", dt=0.01):
    """The fluidity model's methods for :func:`jaxyield._runner.run_point`."""
    from ._runner import Solved, keys_for

    max_steps = V.integer("max_steps", max_steps, lo=1, hi=10**9)
    dstrain = DSTRAIN if dstrain is None else dstrain
    strain, t_real = save_grid(strain_max, dstrain, CAPACITY)
    if homogeneous:
        rtol = 1e-10 if rtol is None else V.number("rtol", rtol, lo=1e-14, hi=1e-1)
        cfg = dict(homogeneous=True, method=HOMOGENEOUS_METHOD, streamlines=1, rtol=rtol)
        fn = lambda q, s: homogeneous_curves(q, s, rtol=rtol, max_steps=max_steps)
        exe, comp = compiled("fl-hom", (rtol, max_steps), fn, p, strain, out=lambda leaves: Curves(*leaves))
        run = jax.tree_util.tree_map(lambda a: a[None], exe(p, strain))
    else:
        n = _streamlines(method, streamlines, grid)
        rtol = 1e-5 if rtol is None else V.number("rtol", rtol, lo=1e-12, hi=1e-1)
        V.choice("scheme", scheme, tuple(_SCHEMES))
        fast = method == "fast"
        if not fast:
            dt = V.number("dt", dt, lo=0, lo_open=True)
            check_paper_stability(p, n, dt)
        cfg = dict(homogeneous=False, method=method, streamlines=n, rtol=rtol if fast else None,
                   scheme=scheme if fast else None, dt=None if fast else dt)
        keys = keys_for(seed, seeds)
        one = lambda q, k, s: solve_banded(q, k, s, streamlines=n, method=method, rtol=rtol,
                                           max_steps=max_steps, scheme=scheme, dt=dt)
        fn = jax.vmap(one, in_axes=(None, 0, None))
        exe, comp = compiled("fl-band", (n, method, rtol, max_steps, scheme, dt), fn, p, keys, strain,
                             out=lambda leaves: Curves(*leaves))
        run = exe(p, keys, strain)
    run = jax.block_until_ready(run)
    return Solved(trim(jax.tree_util.tree_map(np.asarray, run), t_real), cfg, comp,
                  steady=steady_value(p) if homogeneous else None)


