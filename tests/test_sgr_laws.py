"""The SGR preparation laws of the trap depth E (jaxyield.sgr.trap_law and TrapLaw.start)
against closed forms, direct simulations of independent elements and known asymptotics.

Before shear l = 0 and elements are independent: an element in a trap of depth E hops at
rate r = exp(-E/x) (tau0 = 1) and lands in a fresh trap E ~ rho = Exp(1) (x_g = 1).

Statistics.  Every test draws with a fixed seed.  Kolmogorov-Smirnov (KS) tests run at
significance alpha = 1e-3: for n samples from a continuous law F, P(sqrt(n) D_n > c)
-> 2 sum_k (-1)^(k-1) exp(-2 k^2 c^2) ~ 2 exp(-2 c^2), so c = sqrt(ln(2/alpha)/2) = 1.9495
(KS_C); the finite-n correction (Stephens: sqrt(n) + 0.12 + 0.11/sqrt(n)) changes c by
< 0.1% at n >= 20000.  Two-sample KS with sizes n, m: c * sqrt((n + m)/(n m)).  Means are
compared with 4 standard errors (two-sided P ~ 6e-5 for a correct law).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import numpy as np
import pytest

from jaxyield import sgr
from jaxyield._runtime import x64

ALPHA = 1e-3
KS_C = math.sqrt(math.log(2.0 / ALPHA) / 2.0)   # 1.9495
Z_MEAN = 4.0

# trap_law compiled once per protocol and n_times (static); new parameter values reuse it
_law = eqx.filter_jit(sgr.trap_law)


# --------------------------------------------------------------------------- helpers

def ks_stat(samples, cdf):
    """One-sample KS statistic sup_E |F_n(E) - F(E)| for a continuous CDF ``cdf``."""
    s = np.sort(np.asarray(samples, dtype=np.float64))
    n = s.size
    F = cdf(s)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - F), np.max(F - (i - 1) / n)))


def ks2_stat(a, b):
    """Two-sample KS statistic sup |F_a - F_b|."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    v = np.concatenate([a, b])
    return float(np.max(np.abs(np.searchsorted(a, v, "right") / a.size - np.searchsorted(b, v, "right") / b.size)))


def tabulated_cdf(law):
    """CDF of a TabulatedTraps law: cumulative masses at the edges, linear in between
    (what its inverse-transform sampler draws from)."""
    edges = np.asarray(law.edges)
    cum = np.concatenate([[0.0], np.cumsum(np.asarray(law.mass))])
    return lambda e: np.interp(e, edges, cum)


def exp_cdf(rate):
    return lambda e: -np.expm1(-rate * e)


def exp_cdf_gap(a, b):
    """sup_E |F_a(E) - F_b(E)| for Exp(a), Exp(b) CDFs, a != b: at E* = ln(b/a)/(b - a)."""
    e = math.log(b / a) / (b - a)
    return abs(math.exp(-a * e) - math.exp(-b * e))


def simulate_ageing(rng, K, x, tw):
    """Exact event-driven ageing of K independent elements for a time tw at temperature x:
    E ~ rho at t = 0; an element waits Exp(rate exp(-E/x)) (memoryless, so the first wait
    from t = 0 is exact too), then draws a fresh E ~ rho; stop at tw.  Returns E at tw."""
    E = rng.exponential(1.0, K)
    t = np.zeros(K)
    active = np.arange(K)
    while active.size:
        t_next = t[active] + rng.exponential(1.0, active.size) * np.exp(E[active] / x)
        active = active[t_next < tw]                 # those that hop before tw
        t[active] = t_next[t_next < tw]
        E[active] = rng.exponential(1.0, active.size)
    return E


def simulate_cooling(rng, K, x0, alpha):
    """Exact cooling of K independent elements from equilibrium at x0 (E ~ Exp(1 - 1/x0)),
    x(t) = x0 - alpha t until t = x0/alpha, by thinning: the rate exp(-E/x(t)) <= 1, so
    candidate events come at rate 1 and each is accepted (a hop: fresh E ~ rho) with
    probability exp(-E/x(t)) at the candidate's time.  Returns E at the end."""
    T = x0 / alpha
    E = rng.exponential(1.0 / (1.0 - 1.0 / x0), K)
    t = np.zeros(K)
    active = np.arange(K)
    while active.size:
        t_next = t[active] + rng.exponential(1.0, active.size)
        keep = t_next < T
        active, t_next = active[keep], t_next[keep]
        t[active] = t_next
        hop = rng.random(active.size) < np.exp(-E[active] / (x0 - alpha * t_next))
        E[active[hop]] = rng.exponential(1.0, int(hop.sum()))
    return E


def check_law_against_simulation(E, law, drawn, wrong):
    """E: directly simulated depths; law: the TabulatedTraps law that should describe them;
    drawn: law.sample(...) of the same size; wrong: the law for an annealing parameter off
    by a factor 2, which the same checks must reject (power)."""
    n = E.size
    crit = KS_C / math.sqrt(n)
    D = ks_stat(E, tabulated_cdf(law))
    assert D < crit, f"KS D = {D:.4g} >= {crit:.4g} (alpha = {ALPHA})"
    se = E.std(ddof=1) / math.sqrt(n)
    mean = float(law.mean())
    assert abs(E.mean() - mean) < Z_MEAN * se, f"simulated mean {E.mean():.5g} vs law {mean:.5g} (se {se:.2g})"
    # the law's own sampler against the simulation: two-sample KS
    D2 = ks2_stat(E, np.asarray(drawn))
    assert D2 < KS_C * math.sqrt(2.0 / n), f"two-sample KS D = {D2:.4g}"
    # power: a factor 2 in tw or alpha moves the mean by ~20 se (0.15 ... 0.35 against
    # se ~ 0.01 at n = 30000), far past the 4 se band, and the CDF by > 2 crit, so by the
    # triangle inequality D_wrong >= gap - D > crit whenever the correct test passes
    assert abs(E.mean() - float(wrong.mean())) > Z_MEAN * se
    assert ks_stat(E, tabulated_cdf(wrong)) > crit


# --------------------------------------------------------------------------- 1. quench

@pytest.mark.parametrize("x0,seed", [(1.01, 11), (1.1, 12), (3.0, 13)])
def test_quench_law_is_equilibrium_at_x0(x0, seed):
    """E ~ P_eq(E) ~ rho(E) e^{E/x0} = Exp(1 - 1/x0).

    Power: for the wrong law Exp(b), D_wrong >= gap - D_true with gap = sup|F_a - F_b|;
    D_true < crit with probability 1 - alpha, so gap > 2 crit makes the rejection certain
    at that level.  x0 -> 1.03 x0 changes the rate by 0.03/(1.03 (x0 - 1)), 1.5% at x0 = 3,
    a gap ~ 1.5%/e = 0.0053; with n = 1e6 crit = 0.00195, 2 crit = 0.0039 < gap (with
    n = 5e4 the test could not see a 3% error at x0 = 3, hence the larger n: drawing and
    sorting 1e6 exponentials takes ~0.1 s)."""
    n = 1_000_000
    rate = 1.0 - 1.0 / x0
    with x64():
        law = sgr.trap_law(sgr.sgr_params(1e-3, x0, protocol="quench"))
        assert isinstance(law, sgr.ExponentialTraps)
        E = np.asarray(law.sample(jax.random.PRNGKey(seed), (n,)))
        mean = float(law.mean())
    assert E.dtype == np.float64 and E.shape == (n,) and E.min() >= 0
    assert mean == pytest.approx(1.0 / rate, rel=1e-12)
    crit = KS_C / math.sqrt(n)
    D = ks_stat(E, exp_cdf(rate))
    assert D < crit, f"KS D = {D:.4g} >= {crit:.4g}"
    wrong = 1.0 - 1.0 / (1.03 * x0)
    assert exp_cdf_gap(rate, wrong) > 2 * crit          # the design has power (see docstring)
    assert ks_stat(E, exp_cdf(wrong)) > crit


def test_delta_seeded_start_follows_the_sin_profile():
    """TrapLaw.start: l0 = 0, thresholds sqrt(2 E (1 + delta sin 2 pi y_n)), y_n = (n+1/2)/N,
    float32, flattened row (streamline) by row.  With E ~ Exp(a): the row mean of the
    threshold is sqrt(pi g / (2 a)), g = 1 + delta sin(2 pi y_n), its variance
    g (2 - pi/2)/a, so with m = 5000 per row the standard error is 0.74% of the mean; the
    profile (amplitude ~ delta/2 = 15%) is ~20 se, and the 20 rows are checked at 4.5 se
    (Bonferroni: 20 * 6.8e-6 ~ 1.4e-4 family-wise)."""
    N, m, delta, x0 = 20, 5000, 0.3, 3.0
    a = 1.0 - 1.0 / x0
    with x64():
        p = sgr.sgr_params(1e-3, x0, protocol="quench", delta=delta)
        l0, thr = sgr.sgr_law(p).start(jax.random.PRNGKey(5), N, m)
    l0, thr = np.asarray(l0), np.asarray(thr)
    assert l0.shape == thr.shape == (N * m,)
    assert l0.dtype == np.float32 and thr.dtype == np.float32
    assert np.all(l0 == 0) and np.all(np.isfinite(thr)) and thr.min() >= 0
    rows = thr.astype(np.float64).reshape(N, m).mean(axis=1)
    g = 1.0 + delta * np.sin(2 * np.pi * (np.arange(N) + 0.5) / N)
    se = np.sqrt(g * (2.0 - np.pi / 2) / a / m)
    z = (rows - np.sqrt(np.pi * g / (2 * a))) / se
    assert np.max(np.abs(z)) < 4.5, z
    z_flat = (rows - np.sqrt(np.pi / (2 * a))) / se     # power: an unseeded start is rejected
    assert np.max(np.abs(z_flat)) > 10


# --------------------------------------------------------------------------- 2-3. direct simulations

@pytest.mark.parametrize("x,tw,seed", [(0.3, 10.0, 21), (0.3, 1000.0, 22), (0.7, 100.0, 23)])
def test_aged_law_matches_direct_simulation(x, tw, seed):
    K = 30_000
    E = simulate_ageing(np.random.default_rng(seed), K, x, tw)
    with x64():
        law = _law(sgr.sgr_params(1e-3, tw, protocol="age", x=x))
        wrong = _law(sgr.sgr_params(1e-3, 2 * tw, protocol="age", x=x))
        drawn = law.sample(jax.random.PRNGKey(seed), (K,))
    check_law_against_simulation(E, law, drawn, wrong)


@pytest.mark.parametrize("alpha,seed", [(1.0, 31), (0.2, 32)])
def test_cooled_law_matches_direct_simulation(alpha, seed):
    K, x0 = 30_000, 5.0
    E = simulate_cooling(np.random.default_rng(seed), K, x0, alpha)
    with x64():
        law = _law(sgr.sgr_params(1e-3, alpha, protocol="cool", x0=x0))
        wrong = _law(sgr.sgr_params(1e-3, 2 * alpha, protocol="cool", x0=x0))
        drawn = law.sample(jax.random.PRNGKey(seed), (K,))
    check_law_against_simulation(E, law, drawn, wrong)


# --------------------------------------------------------------------------- 4. time steps, mass

@pytest.mark.parametrize("protocol,kw", [("cool", dict(alpha=1e-3)), ("age", dict(tw=1e10, x=0.3))])
def test_trap_law_time_step_convergence_and_mass(protocol, kw):
    with x64():
        p = sgr.sgr_params(1e-3, protocol=protocol, **kw)
        coarse = _law(p)                                  # n_times = 2048, the default
        fine = _law(p, n_times=4096)
        rough = _law(p, n_times=16)                       # huge steps: the scheme still conserves mass
        m_coarse, m_fine = float(coarse.mean()), float(fine.mean())
    assert sgr.N_TIMES == 2048
    assert abs(m_coarse - m_fine) < 1e-3 * abs(m_fine), (m_coarse, m_fine)
    assert np.max(np.abs(tabulated_cdf(coarse)(np.asarray(fine.edges)) - np.cumsum(np.r_[0.0, fine.mass]))) < 1e-3
    for law in (coarse, fine, rough):
        mass = np.asarray(law.mass)
        assert mass.min() >= 0
        assert abs(mass.sum() - 1.0) < 1e-10               # the initial law's tail beyond the grid is e^-40


# --------------------------------------------------------------------------- 5. ageing asymptotics

def test_ageing_deepens_traps_like_x_ln_tw():
    """In the glass (x < 1) the hop rate decays as Y(t) ~ t^{x-1}, and in E' = E - x ln t the
    law converges to a t-independent shape (lifetimes tau = e^{E/x} scale with t).  Hence
    <E>(t) = x ln t + c(x) + o(1): verified numerically first (<E>(1e10) - <E>(1e6) = 2.76305
    against x ln 1e4 = 2.76310 at x = 0.3), so the relation is true and the 20% band holds
    with a wide margin; the tighter 1e-3 below is what the law actually achieves (its
    residual is ~2e-5 relative: finite-tw corrections plus the grids)."""
    x = 0.3
    with x64():
        means = [float(_law(sgr.sgr_params(1e-3, tw, protocol="age", x=x)).mean())
                 for tw in (1e2, 1e4, 1e6, 1e8, 1e10)]
    assert np.all(np.diff(means) > 0)                     # ageing only deepens
    growth, expected = means[4] - means[2], x * math.log(1e4)
    assert abs(growth - expected) < 0.2 * expected
    assert abs(growth - expected) < 1e-3 * expected


@pytest.mark.parametrize("x", [0.3, 0.5])
def test_ageing_scaling_constant(x):
    """The constant c(x) in <E> = x ln t + c(x): with Y(t) ~ C t^{x-1} (renewal theory: the
    survival of a fresh element is ~ Gamma(1+x) t^{-x}, so C = sin(pi x)/(pi Gamma(1+x))),
    P(E', t) -> C e^{-E'} int_0^1 (1-u)^{x-1} exp(-u e^{-E'/x}) du; with w = e^{-E'/x} the
    E'-integral is a Gamma integral and u ~ Beta(1-x, x), giving
    <E'> = x (psi(1-x) - psi(x) - psi(1)) = x (gamma_Euler + pi cot(pi x))
    (0.85791 at x = 0.3, 0.28861 at x = 0.5).  The law at tw = 1e10 gives 0.85784 and
    0.28819; the corrections decay like powers of tw (x = 0.5: 0.2% of c, so 2e-3 absolute
    is the bound)."""
    tw = 1e10
    with x64():
        mean = float(_law(sgr.sgr_params(1e-3, tw, protocol="age", x=x)).mean())
    c = x * (np.euler_gamma + math.pi / math.tan(math.pi * x))
    assert abs(mean - x * math.log(tw) - c) < 2e-3, (mean - x * math.log(tw), c)


def test_ergodic_ageing_reaches_equilibrium():
    """Contrast (x > 1): ageing at x equilibrates, to P_eq = Exp(1 - 1/x), the quench law at
    x0 = x; the unrelaxed mass (lifetimes > tw) is ~ tw^{-(x-1)} = 1e-10 at x = 2, tw = 1e10."""
    x = 2.0
    with x64():
        aged = _law(sgr.sgr_params(1e-3, 1e10, protocol="age", x=x))
        eq = sgr.trap_law(sgr.sgr_params(1e-3, x, protocol="quench"))
        m_aged, m_eq = float(aged.mean()), float(eq.mean())
    assert m_aged == pytest.approx(m_eq, rel=1e-3)
    edges = np.asarray(aged.edges)
    assert np.max(np.abs(tabulated_cdf(aged)(edges) - exp_cdf(float(eq.rate))(edges))) < 1e-4


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("kwargs,match", [
    (dict(annealing=1.0, protocol="quench"), r"^x0 must be in \(1"),
    (dict(annealing=0.5, protocol="quench"), r"^x0 must be in \(1"),
    (dict(protocol="cool", alpha=1.0, x0=1.0), r"^x0 must be in \(1"),
    (dict(annealing=0.0, protocol="cool"), r"^alpha must be in \(0"),
    (dict(annealing=-1.0, protocol="cool"), r"^alpha must be in \(0"),
    (dict(annealing=-1.0, protocol="age"), r"^tw must be in \[0"),
    (dict(protocol="age", tw=10.0, x=-0.1), r"^x must be in \[0"),
    (dict(protocol="age", tw=float("nan")), r"^tw must be finite"),
    (dict(annealing=1.0, protocol="anneal"), r"^protocol must be one of"),
    (dict(protocol="quench", x0=2.0, alpha=1.0), r"^alpha does not apply to protocol quench"),
    (dict(protocol="quench", x0=2.0, x=0.3), r"^x does not apply to protocol quench"),
    (dict(protocol="cool", alpha=1.0, tw=5.0), r"^tw does not apply to protocol cool"),
    (dict(protocol="age", tw=10.0, x0=2.0), r"^x0 does not apply to protocol age"),
    (dict(protocol="age"), r"^protocol age needs tw"),
    (dict(annealing=2.0, protocol="quench", x0=2.0), r"^give x0 once"),
])
def test_sgr_params_rejects_bad_input(kwargs, match):
    with x64(), pytest.raises(ValueError, match=match) as info:
        sgr.sgr_params(1e-3, **kwargs)
    assert "\n" not in str(info.value)


def test_sgr_params_accepts_boundaries():
    with x64():
        p = sgr.sgr_params(1e-3, 0.0, protocol="age", x=0.0)
        assert float(p.tw) == 0.0 and float(p.x) == 0.0 and p.annealing == 0.0
        assert float(sgr.sgr_params(1e-3, 1e-3, protocol="cool").x0) == 5.0   # default x0
        assert float(sgr.sgr_params(1e-3, 1.0 + 1e-9, protocol="quench").x0) > 1.0
