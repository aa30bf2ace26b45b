"""Homogeneous athermal EPM master equation (jaxyield._epm_master) against closed forms,
the exact renewal steady state, an independent Monte-Carlo of independent elements, its own
refinement in n_per_lc, and finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxyield._epm_master import (
    hann_mean,
    master_equation_curve,
    master_equation_solve,
    peak_stress_refined,
    steady_stress_renewal,
)

LC = math.sqrt(2.0)  # E = G = 1
SLOW = dict(gdot=1e-4, ltilde=0.0562)  # Fig. 4a/4c: strongest annealing, slowest shear
NS = (250, 500, 1000, 2000)


@pytest.fixture(scope="module")
def slow_runs():
    """Solutions at gdot = 1e-4, ltilde = 0.0562 over the elastic rise and the first drop,
    for several resolutions n_per_lc."""
    out = {}
    for n in NS:
        r = master_equation_solve(SLOW["gdot"], SLOW["ltilde"], 2.0, n_per_lc=n)
        out[n] = {k: np.asarray(v) for k, v in r.items()}
    return out


def _monte_carlo(gdot, ltilde, strains, M, seed, tau0=1.0):
    """Independent elements with exact exponential waiting times (no time step): each
    element's yield strains follow from its start l0 and Exp(k) budgets of strain spent above
    threshold, k = 1/(gdot tau0).  Returns, at each strain, the mean local strain with its
    standard error and the fraction above threshold with its standard error."""
    rng = np.random.default_rng(seed)
    k = 1.0 / (gdot * tau0)
    strains = np.asarray(strains, dtype=float)
    l0 = rng.normal(0.0, ltilde, M)
    W = rng.exponential(1.0 / k, M)
    low = np.maximum(-LC - l0, 0.0)  # strain an element starting below -l_c spends there
    # first yield: at W if it starts above threshold and W runs out before it leaves the
    # lower region; otherwise after reaching +l_c with the rest of the budget
    Y = np.where(l0 >= LC, W, np.where(W < low, W, (LC - l0) + (W - low)))
    last = np.full((len(strains), M), np.nan)
    while True:
        active = Y <= strains[-1]
        if not active.any():
            break
        for a, q in enumerate(strains):
            hit = Y <= q
            last[a, hit] = Y[hit]
        Y = np.where(active, Y + LC + rng.exponential(1.0 / k, M), Y)  # reborn at l = 0
    l = np.where(np.isnan(last), l0[None, :] + strains[:, None], strains[:, None] - last)
    above = (np.abs(l) > LC).mean(axis=1)
    return (l.mean(axis=1), l.std(axis=1) / np.sqrt(M),
            above, np.sqrt(np.maximum(above * (1 - above), 1.0 / M) / M))


def test_elastic_before_threshold():
    """No element can reach threshold yet: Sigma = G gamma + eta gdot."""
    s, gdot, eta = SLOW["ltilde"], SLOW["gdot"], 0.05
    g, S = map(np.asarray, master_equation_curve(gdot, s, 2.0, eta=eta, n_per_lc=500))
    early = g < LC - 8 * s
    assert early.sum() > 200
    np.testing.assert_allclose(S[early], g[early] + eta * gdot, rtol=0, atol=1e-10)
    assert S[g > LC].max() < 1.0  # and it has left the elastic line after threshold
    # another modulus (l_c = sqrt(2/G) = 1), rate and viscosity
    G, gdot, eta, s = 2.0, 1e-2, 0.03, 0.05
    g, S = map(np.asarray, master_equation_curve(gdot, s, 0.6, eta=eta, G=G, n_per_lc=100))
    early = g < 1.0 - 8 * s
    assert early.sum() > 50
    np.testing.assert_allclose(S[early], G * g[early] + eta * gdot, rtol=0, atol=1e-10)


def test_steady_state_matches_renewal():
    """Long-time steady state = renewal result (l_c^2/2 + l_c g + g^2)/(l_c + g) + eta gdot.

    The homogeneous curve oscillates persistently (period ~ l_c in strain, hardly damped at
    slow shear), so the steady state is defined as the Hann-weighted mean of Sigma over the
    second half of the run (strain 20 .. 40, ~14 periods), which suppresses an oscillation of
    N periods as ~1/N^3.  Run in one vmapped call over gdot."""
    gdots = jnp.array([1e-1, 1e-2, 1e-4])
    run = jax.jit(jax.vmap(lambda gd: master_equation_curve(gd, 0.2, 40.0, n_per_lc=200)))
    g, S = run(gdots)
    g = np.asarray(g[0])
    for i, gd in enumerate(np.asarray(gdots)):
        ss = float(hann_mean(g, S[i], 20.0))
        exact = steady_stress_renewal(float(gd))
        assert abs(ss / exact - 1) < 2e-4, (gd, ss, exact)
    # the three steady states differ by more than the tolerance (the g-dependence is tested)
    assert steady_stress_renewal(1e-1) / steady_stress_renewal(1e-4) - 1 > 3e-2


@pytest.mark.parametrize("gdot,ltilde", [(1e-2, 0.2), (1e-3, 0.562)])
def test_against_monte_carlo(gdot, ltilde):
    """Direct simulation of 400k independent elements (numpy, fixed seed).  The second case
    has 1.2% of the elements above threshold at the start (the "sharp cohort")."""
    eta = 0.05
    r = master_equation_solve(gdot, ltilde, 4.5, n_per_lc=500)
    g, sig, above = (np.asarray(r[k]) for k in ("strain", "sigma", "above"))
    S = np.asarray(master_equation_curve(gdot, ltilde, 4.5, eta=eta, n_per_lc=500)[1])
    idx = np.searchsorted(g, [0.8, 1.3, 1.6, 2.2, 2.9, 3.5, 4.2])
    mean, se, frac, fse = _monte_carlo(gdot, ltilde, g[idx], M=400_000, seed=12345)
    assert np.all(np.abs(S[idx] - (mean + eta * gdot)) < 4 * se), (S[idx] - mean) / se
    assert np.all(np.abs(above[idx] - frac) < 4 * fse + 1e-6), (above[idx] - frac) / fse
    assert np.all(np.abs(sig[idx] - mean) < 4 * se)


def test_convergence_and_no_artificial_drop(slow_runs):
    """Refining n_per_lc at gdot = 1e-4 (k = 1/(gdot tau0) = 1e4, so k h = 5 ... 57): the
    error falls (second order), S_max = max -dSigma/dgamma converges, and it equals the
    slow-shear limit of SI Eq. (sigma' = 1 - l_c P0(l_c - gamma)): l_c/(sqrt(2 pi) ltilde) - 1.
    A discretisation that turned the fast yield into discrete drops would show a staircase:
    many local maxima of -dSigma/dgamma and a grid-dependent S_max."""
    ref = slow_runs[NS[-1]]
    errs, mass_errs = [], []
    for n in NS[:-1]:
        r = slow_runs[n]
        step = NS[-1] // n
        m = min(len(r["sigma"]), len(ref["sigma"][::step]))
        np.testing.assert_allclose(r["strain"][:m], ref["strain"][::step][:m], rtol=1e-12)
        errs.append(np.abs(r["sigma"][:m] - ref["sigma"][::step][:m]).max())
        mass_errs.append(np.abs(r["mass"] - 1).max())
    assert errs[1] < errs[0] / 2.5 and errs[2] < errs[1] / 2.5, errs
    assert mass_errs[1] < mass_errs[0] / 2.5 and mass_errs[2] < mass_errs[1] / 2.5, mass_errs
    assert errs[-1] < 1e-3

    def smax(r):
        return np.max(-np.diff(r["sigma"]) / np.diff(r["strain"]))

    s = {n: smax(slow_runs[n]) for n in NS}
    assert abs(s[1000] / s[2000] - 1) < 0.02, s
    slow_limit = LC / (math.sqrt(2 * math.pi) * SLOW["ltilde"]) - 1
    assert abs(s[2000] / slow_limit - 1) < 0.01, (s, slow_limit)

    # the first drop (from the peak to the first minimum) is one smooth fall
    for n in (1000, 2000):
        g, S = slow_runs[n]["strain"], slow_runs[n]["sigma"]
        ip = np.argmax(S)
        it = ip + np.argmin(S[ip:])
        assert np.all(np.diff(S[ip:it + 1]) < 0)
        slope = -np.diff(S[ip:it + 1]) / np.diff(g[ip:it + 1])
        peaks = np.sum((slope[1:-1] > slope[:-2]) & (slope[1:-1] > slope[2:]))
        assert peaks == 1, peaks


def test_peak_stress_gradient_matches_finite_difference():
    """d(peak Sigma)/d ltilde and d/d gdot by reverse mode vs central differences."""
    gdot, s = 1e-3, 0.1

    def peak(gd, lt):
        return peak_stress_refined(master_equation_curve(gd, lt, 2.0, n_per_lc=500)[1])

    val, (dg, ds) = jax.jit(jax.value_and_grad(peak, argnums=(0, 1)))(gdot, s)
    eg, es = 1e-3 * gdot, 1e-4 * s
    fd_g = (peak(gdot + eg, s) - peak(gdot - eg, s)) / (2 * eg)
    fd_s = (peak(gdot, s + es) - peak(gdot, s - es)) / (2 * es)
    assert np.isfinite(float(val)) and 1.0 < float(val) < 1.5
    assert abs(float(ds) / float(fd_s) - 1) < 1e-3, (ds, fd_s)
    assert abs(float(dg) / float(fd_g) - 1) < 1e-3, (dg, fd_g)
    assert float(ds) < 0  # better annealed (smaller ltilde) -> higher peak


@pytest.mark.parametrize("k", [3.0, 300.0])
def test_sharp_cohort_cascade_against_monte_carlo(k):
    """The closed-form cascade used for the mass that starts above threshold: a unit mass
    yielding at rate k per strain from g = 0, each reborn element travelling l_c and then
    yielding at rate k again.  Compared with a direct simulation of that renewal."""
    from jaxyield._epm_master import _sharp_cohort

    n = 50
    g = jnp.arange(0, 6 * n + 1, dtype=jnp.float64) * (LC / n)  # strain 0 .. 6 l_c
    sig, mass, _ = jax.jit(_sharp_cohort, static_argnums=(2, 3))(g, k, LC, n)
    sig, mass, g = np.asarray(sig), np.asarray(mass), np.asarray(g)
    np.testing.assert_allclose(mass, -np.expm1(-k * g), rtol=0, atol=1e-12)

    rng = np.random.default_rng(7)
    M = 200_000
    idx = np.array([10, 45, 70, 120, 160, 230, 290])
    q = g[idx]
    Y = rng.exponential(1 / k, M)
    last = np.full((len(q), M), np.nan)
    while (Y <= q[-1]).any():
        for a, qq in enumerate(q):
            hit = Y <= qq
            last[a, hit] = Y[hit]
        Y = Y + LC + rng.exponential(1 / k, M)
    l = np.where(np.isnan(last), 0.0, q[:, None] - last)  # not yet reborn: not counted
    se = l.std(axis=1) / np.sqrt(M)
    assert np.all(np.abs(sig[idx] - l.mean(axis=1)) < 4 * se + 1e-12), (sig[idx] - l.mean(1)) / se
