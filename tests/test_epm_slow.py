"""Long accuracy runs (make test-slow): our EPM scheme against the paper's in distribution."""

import numpy as np
import pytest

import jaxyield as jy
from jaxyield.compare import z_score

pytestmark = pytest.mark.slow


# the paper's Dt = 0.05 itself moves Sigma by ~1e-3 near the peak (measured: peak 1.2544 at
# Dt = 0.05, 1.2531 at 0.0125, gdot = 1e-3), where the seed scatter is ~1e-4: a bias floor
DT_BIAS = 1.5e-3


@pytest.mark.parametrize("gdot,lt,k,sm", [
    (1e-2, 0.0562, 10, 3.0),   # brittle
    (1e-2, 0.421, 10, 4.0),    # ductile
    (1e-3, 0.0562, 6, 3.0),    # brittle, paper scheme 60000 steps a run
])
def test_fast_matches_paper_scheme_in_distribution(gdot, lt, k, sm):
    """Independent seeds, M = 2000: means of S_max, log10 B_max and of Sigma at every saved
    strain agree within sampling error (z < 3.5 for the scalars; < 4.5 over the ~600
    strains of the curve, a max over many correlated comparisons, with the paper scheme's
    own Dt bias as a floor on the error).  Its B is Dt-biased too (it falls as Dt does);
    the B_max tolerance covers that here."""
    kw = dict(elements=2000, seeds=k, strain_max=sm)
    fast = jy.run_epm(gdot, lt, seed=1, method="fast", **kw)
    paper = jy.run_epm(gdot, lt, seed=2, method="paper", **kw)
    of, op = fast.observables(), paper.observables()
    assert z_score(np.asarray(of["S_max"])[:, None], np.asarray(op["S_max"])[:, None])[0] < 3.5
    lb = lambda o: np.log10(np.asarray(o["B_max"]))[:, None]
    assert z_score(lb(of), lb(op))[0] < 3.5
    z = z_score(np.asarray(fast.stress), np.asarray(paper.stress), DT_BIAS)[1:]
    assert np.max(z) < 4.5, (np.max(z), float(fast.strain[1 + np.argmax(z)]))
    assert np.all(fast.ok) and np.all(paper.ok)


def test_fast_long_and_short_steps_agree_in_banded_flow():
    """The fast method's step is set by accuracy, not stability, in banded flow too:
    the defaults (h_max 10, dl_max 0.01, jumps predicted) against h_max = 0.25, dl_max = 5e-4, independent
    seeds, M = 2000: S_max, log10 B_max and Sigma at every strain agree within sampling error."""
    kw = dict(elements=2000, seeds=10, strain_max=3.0)
    a = jy.run_epm(3e-3, 0.0562, seed=1, **kw)
    b = jy.run_epm(3e-3, 0.0562, seed=2, h_max=0.25, dl_max=5e-4, **kw)
    assert np.all(a.ok) and np.all(b.ok)
    assert int(np.max(a.n_steps)) < int(np.min(b.n_steps)) / 2
    oa, ob = a.observables(), b.observables()
    assert z_score(oa["S_max"][:, None], ob["S_max"][:, None])[0] < 3.5
    lb = lambda o: np.log10(o["B_max"])[:, None]
    assert z_score(lb(oa), lb(ob))[0] < 3.5
    z = z_score(a.stress, b.stress)[1:]
    assert np.max(z) < 4.5, (np.max(z), float(a.strain[1 + np.argmax(z)]))
