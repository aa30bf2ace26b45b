"""Long accuracy runs (make test-slow): fast scheme against the paper's in distribution."""

import numpy as np
import pytest

import jaxyield as jy

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("gdot,tw", [(1e-2, 1e6), (1e-2, 1e12), (1e-3, 1e12)])
def test_fast_matches_paper_scheme_in_distribution(gdot, tw):
    """Different noise paths by construction, so compare means over K seeds: the
    difference must lie within 3 standard errors (from both samples' scatter)."""
    k, grid = 10, 100
    p = jy.fluidity_params(gdot, tw)
    sm = jy.default_strain_max(p)
    fast = jy.run_fluidity(gdot, tw, grid=grid, seeds=k, seed=1, strain_max=sm)
    paper = jy.run_fluidity(gdot, tw, grid=grid, seeds=k, seed=2, method="paper", strain_max=sm)
    for name, f in (("S_max", np.asarray), ("B_max", np.log10)):
        a = f(np.asarray(fast.observables()[name]))
        b = f(np.asarray(paper.observables()[name]))
        se = np.sqrt(a.var(ddof=1) / k + b.var(ddof=1) / k)
        assert abs(a.mean() - b.mean()) <= 3 * se + 1e-3 * abs(b.mean()), (name, a.mean(), b.mean(), se)
    # mean curves agree to within the seed scatter of the paper's curves
    diff = np.abs(np.asarray(fast.stress).mean(0) - np.asarray(paper.stress).mean(0))
    scatter = np.asarray(paper.stress).std(0, ddof=1) + np.asarray(fast.stress).std(0, ddof=1)
    assert np.all(diff <= 3 * scatter / np.sqrt(k) + 0.01 * np.max(np.asarray(paper.stress)))


def test_large_noise_matches_paper_scheme_converged_in_dt():
    """SI Fig. 4 regime (delta = gdot): the noise-driven fluctuations reach gdot and act on
    tau through |gdot|.  Ours (fast mode eliminated with exact OU statistics) against the
    paper's explicit scheme at Dt = 0.0025, where its own O(Dt) variance error is ~2.5%."""
    import jax

    gdot, tw, k = 1e-3, 1e12, 4
    p = jy.fluidity_params(gdot, tw, delta=1.0)
    strain = jy.strain_grid(28.0)
    fast = jy.run_fluidity(gdot, tw, delta=1.0, grid=100, seeds=k, strain_max=28.0)
    keys = jax.random.split(jax.random.PRNGKey(3), k)
    ref = jax.jit(jax.vmap(lambda q: jy.solve_banded(p, q, strain, grid=100, method="paper",
                                                     dt=0.0025)))(keys)
    drop = lambda s: strain[np.argmin(np.diff(np.asarray(s), axis=-1), axis=-1)]
    assert abs(drop(fast.stress).mean() - drop(ref.stress).mean()) < 0.25
    assert float(np.mean(fast.observables()["peak_stress"])) == pytest.approx(
        float(np.mean(ref.observables()["peak_stress"])), rel=0.01)
    lb = lambda r: np.log10(np.asarray(r.observables()["B_max"])).mean()
    assert abs(lb(fast) - lb(ref)) < 0.05


def test_fast_scheme_converges_pathwise_with_the_noise_on():
    """Noise on (delta = gdot, so the cells differ and band), one fixed Brownian path: as
    the step cap dstrain_max falls, Sigma(gamma) and B(gamma) converge to the solution of
    the same path at dstrain_max = 0.002, through the brittle drop.  (The cap, not rtol,
    sets the pathwise error here: the embedded error estimate sees the drift only, and
    rtol 1e-3 ... 1e-6 all took 80-110 steps.)  Measured: errors 0.042, 0.0052, 0.0010 in
    Sigma at caps 0.08, 0.025, 0.008 (order ~1.6); the default cap 0.25 gave 0.018."""
    import jax

    gdot, tw = 1e-2, 1e9
    p = jy.fluidity_params(gdot, tw, delta=1.0)
    strain = jy.strain_grid(14.0, 0.02)
    key = jax.random.PRNGKey(5)
    f = jax.jit(lambda q, d: jy.solve_banded(q, key, strain, streamlines=16, rtol=1e-6, dstrain_max=d),
                static_argnums=1)
    ref = f(p, 0.002)
    S, B = np.asarray(ref.stress), np.asarray(ref.banding)
    assert int(ref.status) == jy.Status.OK and B.max() > 100.0  # it bands
    caps = (0.08, 0.025, 0.008)
    errs = []
    for d in caps:
        c = f(p, d)
        assert int(c.status) == jy.Status.OK
        errs.append((np.abs(np.asarray(c.stress) - S).max(), np.abs(np.log(np.asarray(c.banding)[1:] / B[1:])).max()))
    es, eb = np.array(errs).T
    assert np.all(np.diff(es) < 0) and np.all(np.diff(eb) < 0), errs
    order = np.polyfit(np.log(caps), np.log(es), 1)[0]
    assert order > 0.8 and es[-1] < 2e-3 * S.max() and eb[-1] < 1e-2, (order, errs)
