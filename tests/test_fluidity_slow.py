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
