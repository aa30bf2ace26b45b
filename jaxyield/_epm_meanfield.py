"""Homogeneous athermal EPM with the coupling kicks, deterministic (M -> infinity) limit.

Master equation for the one-element density P(l, t) (units G = tau0 = E = 1 by default,
l_c = sqrt(2)):

    dP/dt + gdot dP/dl = -r(l) P + Y delta(l) + (Q * P)(l) - 3 Y P(l),
    r = 1/tau0 for |l| > l_c else 0,   Y = int r P dl,
    Q(s) = int r(l') P(l') [delta(s - 2 w l') + 2 delta(s + w l')] dl'   (mass 3 Y, mean 0),

i.e. every yield of size l' kicks one random element by +2 w l' and two by -w l'.
Sigma = int l P dl + eta*gdot, P0 = N(0, ltilde^2).  w = 0 is the plain master equation
(``jaxyield._epm_master``).

Method (one step of length dt, uniform l-grid l_k = k dl with dl = gdot*dt, l = 0 a node):

1. Advection: exact shift by one cell (the top cell keeps what would leave the grid).
2. Yield, exact for the rigid advection inside the step: an element now at l_k swept
   [l_k - dl, l_k] during the step and spent tau_k = dt * |that segment in |l| > l_c|/dl
   above threshold, so it survives with exp(-tau_k/tau0) (no threshold staircase: the
   crossing cell decays by its exact fraction; done per half step).  The yielded mass is
   reborn at the mean strain travelled since its (truncated-exponential) yield time, put on
   cells 0 and 1 by linear weights, and released at the mean yield position (kick size).
3. Kicks (Lie split, at the end of the step): the yielded masses m_k at release positions
   x_k are deposited as shifts 2 w x_k (weight 1) and -w x_k (weight 2) onto the shift grid
   with linear ("cloud in cell") weights, which keep Q's mass 3 sum m and first moment 0
   exactly; then P <- exp(K) P, K P = Q (*) P - 3 sum(m) P, exactly exponentiated in Fourier
   space (zero-padded FFT; any number of kicks per step).  Mass and int l P are conserved
   to round-off (mass kicked off the grid, < 1e-10 here, is returned as ``lost``).

Error: with w = 0 the scheme is exact on the lattice except for the O(dl^2) linear
deposition of the reborn mass (and the sampling of P0): vs the renewal solution
``master_equation_curve`` the max error is ~47 dl^2 (9e-5 at dl = l_c/1000).  With w > 0
the error is FIRST order in dt (measured, not derived: the kick/yield split; a mid-step
Strang placement of the kicks was tried and was 2.5x worse): at gdot = 1e-2, ltilde = 0.1,
|Sigma(dt) - Sigma(dt/2)| = 3.7e-4 (max, at the first drop) and 6e-5 (strain > 2) for
dt = 0.1, halving with dt; ltilde = 0.0562 (sharper drop): 1.5e-3 max.  S_max changes by
0.005 (ltilde 0.1) .. 0.025 (0.0562) from dt = 0.1 to 0.05; peak, steady Sigma and the
decay per period by < 3e-4.

Cost: strain_max/dl steps of three real FFTs of 8192 points (dl = 1e-3): gdot = 1e-2,
dt = 0.1, strain 20 is 20000 steps, ~5 s on one core (dt = 0.05: ~4x).

gdot, dt, w, tau0, strain_max, dstrain fix the grids (static, Python floats); ltilde and eta
may be traced.  Requires float64 (``jax.config.update("jax_enable_x64", True)``).
"""

from __future__ import annotations

import math
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["kick_operator", "meanfield_curve", "meanfield_solve", "renewal_oscillations"]


def _check_pos(name, v):
    try:
        v = float(v)
    except (TypeError, jax.errors.ConcretizationTypeError) as e:
        raise ValueError(f"{name} must be a concrete Python number (it fixes the grid)") from e
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {v}")
    return v


@lru_cache(maxsize=32)
def _setup(gdot, dt, w, tau0, strain_max, dstrain, margin):
    """Static grids and per-cell yield tables (numpy)."""
    L = math.sqrt(2.0)
    if not (0.0 <= w < 0.5):
        raise ValueError(f"w must be in [0, 0.5), got {w}")
    n_save = max(1, round(dstrain / (gdot * dt)))
    dl = dstrain / n_save  # strain per step, = gdot * dt_eff
    dt_eff = dl / gdot
    if dt_eff > 0.5 * tau0 + 1e-12:
        raise ValueError(f"dt = {dt_eff} too large: need dt <= tau0/2 (default tau0/10)")
    n_out = math.ceil(strain_max / dstrain - 1e-9)
    if n_out < 1:
        raise ValueError("strain_max must be at least dstrain")
    k_lo = -math.ceil((L + margin) / dl)
    k_hi = math.ceil((L + margin) / dl)
    N = k_hi - k_lo + 1
    if N > 2_000_000:
        raise ValueError(f"l-grid of {N} cells too large (dl = gdot*dt = {dl}); raise dt")
    k = np.arange(k_lo, k_hi + 1)
    l = k * dl
    # time interval [ts, te] spent above threshold while sweeping [l - dl, l] in the step:
    # up (l >= L) at the END of the step, down (l <= -L) at the START
    a = l - dl
    up = np.clip(l - np.maximum(a, L), 0.0, dl) / gdot
    dn = np.clip(np.minimum(l, -L) - a, 0.0, dl) / gdot
    ts = np.where(up > 0.0, dt_eff - up, 0.0)
    te = np.where(up > 0.0, dt_eff, dn)
    i0 = -k_lo                                           # index of l = 0
    halves = {}
    for name, (h0, h1) in (("a", (0.0, 0.5 * dt_eff)), ("b", (0.5 * dt_eff, dt_eff))):
        s0 = np.maximum(ts, h0)
        tau = np.maximum(np.minimum(te, h1) - s0, 0.0)
        z = tau / tau0
        # mean time from s0 to the yield, truncated exponential on [0, tau]
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = np.where(z > 1e-8, tau0 - tau * np.exp(-z) / -np.expm1(-z), 0.5 * tau)
        rho = gdot * (dt_eff - (s0 + mu))                # strain travelled since rebirth
        rho = np.where(tau > 0.0, rho, 0.0)
        halves[name] = {"surv": np.exp(-z), "rf": np.clip(rho / dl, 0.0, 1.0), "x": l - rho,
                            "above": tau > 0.0}
    # kick shifts of the yields of both halves (source vector [m_a, m_b], length 2N) on the
    # shift grid s_j = j dl, |j| <= S
    x2 = np.concatenate([halves["a"]["x"], halves["b"]["x"]])
    ab2 = np.concatenate([halves["a"]["above"], halves["b"]["above"]])
    sh = np.stack([2.0 * w * x2, -w * x2]) / dl          # (2, 2N) in cells
    wt = np.array([1.0, 2.0])[:, None] * np.ones((1, 2 * N))
    S = int(np.ceil(np.max(np.abs(np.where(ab2, sh, 0.0))))) + 1
    fl = np.floor(sh)
    fr = sh - fl
    idx = np.concatenate([fl.ravel(), (fl + 1).ravel()]).astype(np.int64)
    wts = np.concatenate([(wt * (1.0 - fr)).ravel(), (wt * fr).ravel()])
    src = np.concatenate([np.tile(np.arange(2 * N), 2)] * 2)
    keep = ab2[src] & (wts != 0.0)
    nq = 2 * S + 1
    nfft = 1 << math.ceil(math.log2(N + 4 * nq))     # room for several kicks
    idx = idx % nfft                                      # circular shift kernel
    return {"L": L, "dl": dl, "dt": dt_eff, "n_save": n_save, "n_out": n_out, "N": N, "l": l, "i0": i0,
                "surv_a": halves["a"]["surv"], "surv_b": halves["b"]["surv"],
                "rf_a": halves["a"]["rf"], "rf_b": halves["b"]["rf"],
                "x_a": halves["a"]["x"], "x_b": halves["b"]["x"],
                "q_idx": idx[keep], "q_src": src[keep], "q_w": wts[keep], "S": S, "nq": nq, "nfft": nfft}


def _kick(P, m, c, w_on):
    """One step of kicks, exactly exponentiated: P <- exp(K) P, K P = Q(m) (*) P - 3 sum(m) P,
    evaluated in Fourier space (circular on nfft cells; the zero padding >> the kick range,
    so mass pushed off the grid lands in the padding and is returned as ``lost``).
    m: yielded masses per cell, (2N,): [first-half yields (released at x_a), second-half
    yields (released at x_b)]."""
    if not w_on:
        return P, jnp.zeros((), P.dtype)
    N, nfft = c["N"], c["nfft"]
    Q = jnp.zeros(nfft, P.dtype).at[c["q_idx"]].add(m[c["q_src"]] * c["q_w"])
    Qh = jnp.fft.rfft(Q)  # Q index j = shift j mod nfft, see _setup
    out = jnp.fft.irfft(jnp.fft.rfft(P, nfft) * jnp.exp(Qh - 3.0 * jnp.sum(m)), nfft)
    return out[:N], jnp.sum(out[N:])


def kick_operator(P, m, *, gdot, dt=None, w=0.05, tau0=1.0, margin=1.0):
    """Apply one kick step to cell masses P given yielded masses m (both on the module's
    l-grid for these gdot, dt, released at the first-half positions x_a of ``_grid``; only
    cells above threshold count); returns (P_new, lost).  For tests of conservation."""
    c = _grid(gdot, dt, w, tau0, 1.0, None, margin)
    m = jnp.concatenate([jnp.asarray(m), jnp.zeros_like(jnp.asarray(m))])
    return _kick(jnp.asarray(P), m, _jnp_tables(c), w > 0.0)


def _grid(gdot, dt, w, tau0, strain_max, dstrain, margin):
    gdot = _check_pos("gdot", gdot)
    tau0 = _check_pos("tau0", tau0)
    dt = 0.1 * tau0 if dt is None else _check_pos("dt", dt)
    if dt > 0.5 * tau0:
        raise ValueError(f"dt = {dt} too large: need dt <= tau0/2 (default tau0/10)")
    dstrain = gdot * dt if dstrain is None else _check_pos("dstrain", dstrain)
    strain_max = _check_pos("strain_max", strain_max)
    margin = _check_pos("margin", margin)
    try:
        w = float(w)
    except (TypeError, jax.errors.ConcretizationTypeError) as e:
        raise ValueError("w must be a concrete Python number (it fixes the shift grid)") from e
    return _setup(gdot, dt, w, tau0, strain_max, dstrain, margin)


def _jnp_tables(c):
    return {k: (jnp.asarray(v) if isinstance(v, np.ndarray) else v) for k, v in c.items()}


def grid_info(gdot, *, dt=None, w=0.05, tau0=1.0, margin=1.0):
    """(l, dl, dt_eff) of the l-grid used for these parameters."""
    c = _grid(gdot, dt, w, tau0, 1.0, None, margin)
    return c["l"], c["dl"], c["dt"]


@partial(jax.jit, static_argnums=(2, 3))
def _run(ltilde, eta_gdot, key, w_on):
    c = _jnp_tables(_CACHE[key])
    l = c["l"]
    P0 = jnp.exp(-0.5 * (l / ltilde) ** 2)
    P0 = P0 / jnp.sum(P0)
    sa, sb, rfa, rfb, i0 = c["surv_a"], c["surv_b"], c["rf_a"], c["rf_b"], c["i0"]

    def reborn(P, m, rf):
        return P.at[i0].add(jnp.sum(m * (1.0 - rf))).at[i0 + 1].add(jnp.sum(m * rf))

    def step(carry, _):
        P, lost = carry
        top = P[-1]
        P = jnp.concatenate([jnp.zeros((1,), P.dtype), P[:-1]])
        P = P.at[-1].add(top)
        m_a = P * (1.0 - sa)                        # yields, first half of the step
        P = reborn(P * sa, m_a, rfa)
        m_b = P * (1.0 - sb)                        # yields, second half
        P = reborn(P * sb, m_b, rfb)
        P, lo = _kick(P, jnp.concatenate([m_a, m_b]), c, w_on)   # their kicks, at step end
        return (P, lost + lo), None

    def save(carry, _):
        carry, _ = lax.scan(step, carry, None, length=c["n_save"])
        P = carry[0]
        return carry, (jnp.sum(l * P), jnp.sum(P))

    (P, lost), (sig, mass) = lax.scan(save, (P0, jnp.zeros((), P0.dtype)), None,
                                      length=c["n_out"])
    sig = jnp.concatenate([jnp.sum(l * P0)[None], sig])
    mass = jnp.concatenate([jnp.ones((1,), P0.dtype), mass])
    return sig + eta_gdot, sig, mass, lost, P


_CACHE = {}


def meanfield_solve(gdot, ltilde, strain_max, *, w=0.05, eta=0.05, tau0=1.0, dt=None,
                    dstrain=0.005, margin=1.0):
    """Dict with strain, Sigma, sigma (= int l P), mass (int P, should stay 1), lost (mass
    kicked off the grid), P (final cell masses), l (grid), dl, dt (effective)."""
    if not jax.config.jax_enable_x64:
        raise ValueError("meanfield_curve needs float64: jax.config.update('jax_enable_x64', True)")
    c = _grid(gdot, dt, w, tau0, strain_max, dstrain, margin)
    key = (float(gdot), c["dl"], float(w), float(tau0), c["n_out"], c["n_save"], c["N"])
    _CACHE[key] = c
    Sig, sig, mass, lost, P = _run(jnp.asarray(ltilde, jnp.float64),
                                   jnp.asarray(eta, jnp.float64) * float(gdot), key, float(w) > 0.0)
    strain = jnp.arange(c["n_out"] + 1) * (c["n_save"] * c["dl"])
    return {"strain": strain, "Sigma": Sig, "sigma": sig, "mass": mass, "lost": lost, "P": P,
                "l": c["l"], "dl": c["dl"], "dt": c["dt"]}


def meanfield_curve(gdot, ltilde, strain_max, *, w=0.05, eta=0.05, tau0=1.0, dt=None,
                    dstrain=0.005):
    """Sigma(strain) of the deterministic homogeneous EPM with coupling kicks of size w.

    gdot, w, tau0, dt, dstrain, strain_max are static (they fix the grids); ltilde, eta may
    be traced.  dt defaults to tau0/10 and is adjusted down so that dstrain is a whole number
    of steps (l-grid dl = gdot*dt).  Returns (strain, Sigma) on strain = i*dstrain,
    i = 0 .. ceil(strain_max/dstrain).  Raises ValueError for non-positive / non-finite
    sizes, w outside [0, 0.5), dt > tau0/2, or a grid over 2e6 cells.  See the module
    docstring for the method and its error."""
    r = meanfield_solve(gdot, ltilde, strain_max, w=w, eta=eta, tau0=tau0, dt=dt,
                        dstrain=dstrain)
    return r["strain"], r["Sigma"]


def renewal_oscillations(strain, stress, gdot, *, floor=1e-3, ss_periods=4, tau0=1.0, start=None):
    """The ringing of a homogeneous EPM curve after its first peak (numpy): the first peak
    (searched before 2 l_c) and its strain, the half peak-to-trough amplitude in each whole
    renewal period P = l_c + gdot tau0 after it, their decay factor a period (exp of the
    slope of log amplitude over the periods 1, 2, ... while the amplitude exceeds 3 floor,
    the curve's noise floor; NaN with fewer than two), the steady stress (the mean over the
    last ss_periods periods), the overshoot and S_max = max(-d Sigma/d gamma, 0).  start:
    the strain the periods count from (default: the first peak's)."""
    g, s = np.asarray(strain, float), np.asarray(stress, float)
    lc = math.sqrt(2.0)
    P = lc + gdot * tau0
    i0 = int(np.argmax(np.where(g < 2.0 * lc, s, -np.inf)))
    g0 = g[i0] if start is None else float(start)
    amps, k = [], 0
    while g0 + (k + 1) * P <= g[-1] + 1e-12:
        m = (g >= g0 + k * P) & (g < g0 + (k + 1) * P)
        amps.append(0.5 * float(s[m].max() - s[m].min()))
        k += 1
    amps = np.array(amps)
    used = []
    for k in range(1, len(amps)):
        if amps[k] <= 3.0 * floor:
            break
        used.append(k)
    decay = (float(math.exp(np.polyfit(np.array(used, float), np.log(amps[used]), 1)[0])) if len(used) >= 2
             else float("nan"))
    steady = float(np.mean(s[g >= g[-1] - ss_periods * P]))
    return dict(peak=float(s[i0]), strain_at_peak=float(g[i0]), steady=steady, overshoot=float(s[i0]) - steady,
                amps=amps, decay=decay, decay_windows=len(used),
                S_max=float(max(0.0, np.max(-np.diff(s) / np.diff(g)))))
