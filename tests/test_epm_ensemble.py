"""EPM ensemble (paper scheme): sampling, conservation, force balance, limits, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxyield import _ensemble, epm
from jaxyield._epm_master import master_equation_curve
from jaxyield.cli import main


def test_geometric_clock_matches_bernoulli_trials():
    """K ~ Geometric(p): mean 1/p and variance (1-p)/p^2, within 4 standard errors."""
    p, n = 0.05, 400_000
    k = np.asarray(epm._geometric(jax.random.PRNGKey(0), (n,), p)).astype(float)
    assert k.min() >= 1
    mean, var = 1 / p, (1 - p) / p**2
    assert abs(k.mean() - mean) < 4 * np.sqrt(var / n)
    # variance of the sample variance ~ (mu4 - var^2)/n; for the geometric mu4 ~ 9 var^2
    assert abs(k.var() - var) < 4 * np.sqrt(8 * var**2 / n)
    # P(K = 1) = p
    assert abs(np.mean(k == 1) - p) < 4 * np.sqrt(p * (1 - p) / n)


def _state_with_yields(p, n=5, m=64, seed=1):
    key = jax.random.PRNGKey(seed)
    s = epm.epm_init(p, key, n, m, 0.05)
    l = np.asarray(s.l_rel).copy()
    l[:, :7] = 1.6 * np.sign(np.random.default_rng(seed).normal(size=(n, 7)))  # above threshold
    clock = np.asarray(s.clock).copy()
    clock[:, :7] = 1  # yield at the next step
    l = jnp.asarray(l, jnp.float32)
    return epm.EPMState(l, jnp.asarray(clock), s.gamma, jnp.sum(l, axis=1, dtype=jnp.float64), s.key)


def test_yields_reset_and_coupling_conserves_total_stress():
    p = epm.epm_params(1e-2, 0.1, w=0.05)
    s = _state_with_yields(p)
    dt = 0.05
    gd = np.asarray(_ensemble._gdot_profile(p, s, False))
    l_before = np.asarray(s.l_rel, float) + np.asarray(s.gamma)[:, None] + gd[:, None] * dt
    s1, ok = epm.paper_step(p, s, dt)
    assert bool(ok)
    l_after = np.asarray(s1.l_rel, float) + np.asarray(s1.gamma)[:, None]
    yielded = np.abs(l_before) > float(p.lc)
    yielded &= np.asarray(s.clock) - 1 <= 0
    assert yielded[:, :7].all()
    # total strain changes only by the reset sizes: the (-1, +2, -1) kicks sum to zero
    np.testing.assert_allclose(l_after.sum() - l_before.sum(), -l_before[yielded].sum(), atol=2e-5)
    # every yielded element is back at l = 0, up to the kicks (each |w l (2)| <= 0.17) that
    # landed on it; elements neither yielded nor kicked only moved with their streamline
    assert np.max(np.abs(l_after[yielded])) < 3 * 2 * 0.05 * 1.7
    moved = np.abs(l_after - l_before) > 1e-6
    assert moved.sum() <= yielded.sum() * 4  # 1 reset + at most 3 kicks per yield
    # the float64 streamline sums track the float32 elements
    np.testing.assert_allclose(np.asarray(s1.lsum), np.asarray(s1.l_rel, float).sum(axis=1), atol=1e-4)


def test_force_balance_to_round_off():
    p = epm.epm_params(1e-3, 0.1, eta=0.05)
    s = _state_with_yields(p)
    gd = _ensemble._gdot_profile(p, s, False)
    sig = _ensemble._sigma(p, s)
    total = sig + p.eta * gd
    assert float(jnp.max(total) - jnp.min(total)) < 1e-13
    assert abs(float(jnp.mean(gd)) - 1e-3) < 1e-15


STRAIN = 3.0


# the paper-scheme variant (25 s) runs with the slow tests, to keep `make test` within budget
@pytest.mark.parametrize("method", [pytest.param("ensemble", marks=pytest.mark.slow), "fast"])
def test_homogeneous_ensemble_equals_master_equation(method):
    """No coupling (w = 0): the homogeneous ensemble's mean Sigma equals the master
    equation within 4 standard errors of the seed mean (plus the O(Dt) difference of
    the paper's discrete-time yielding, ~1e-3 here; the fast method is continuous-time)."""
    gdot, lt, k = 1e-2, 0.2, 6
    res = epm.run_epm(gdot, lt, homogeneous=True, method=method, w=0.0, streamlines=8,
                      elements=4000, seeds=k, strain_max=STRAIN, dstrain=0.02)
    g_me, s_me = master_equation_curve(gdot, lt, 3.2, n_per_lc=400)
    me = np.interp(np.asarray(res.strain), np.asarray(g_me), np.asarray(s_me))
    mean = np.asarray(res.stress).mean(0)
    se = np.asarray(res.stress).std(0, ddof=1) / np.sqrt(k)
    bad = np.abs(mean - me) > 4 * se + (2e-3 if method == "ensemble" else 2e-4)
    assert not bad.any(), (np.asarray(res.strain)[bad], (mean - me)[bad], se[bad])


def test_vmap_equals_loop_and_determinism():
    p = epm.epm_params(1e-2, 0.1)
    strain = jnp.linspace(0.0, 2.0, 41)
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    one = jax.jit(lambda k: epm.solve_epm(p, k, strain, method="paper", streamlines=4, elements=500))
    batch = jax.jit(jax.vmap(lambda k: epm.solve_epm(p, k, strain, method="paper", streamlines=4, elements=500)))(keys)
    for i in range(3):
        r = one(keys[i])
        np.testing.assert_array_equal(np.asarray(r.stress), np.asarray(batch.stress[i]))
        np.testing.assert_array_equal(np.asarray(r.banding), np.asarray(batch.banding[i]))
    assert not np.allclose(np.asarray(batch.stress[0]), np.asarray(batch.stress[1]))


def test_no_recompilation_for_new_parameter_values():
    kw = dict(streamlines=4, elements=500, seeds=2, strain_max=STRAIN)
    a = epm.run_epm(1e-2, 0.1, **kw)
    b = epm.run_epm(3e-2, 0.3, eta=0.03, w=0.02, **kw)
    assert b.compile_s == 0.0
    assert not np.allclose(np.asarray(a.stress), np.asarray(b.stress))


@pytest.mark.parametrize("gdot,lt,n,m,method", [
    (1e-2, 0.02, 4, 500, "paper"),   # near-delta start: one huge avalanche
    (1e-2, 0.02, 4, 500, "fast"),
    # a single streamline (force balance is trivial), few elements; the paper scheme's run
    # (8 seeds, 20 s) in make test-slow, ours in the 10-minute suite
    pytest.param(1e-2, 0.1, 1, 100, "paper", marks=pytest.mark.slow),
    (1e-2, 0.1, 1, 100, "fast"),
    (1e-5, 0.1, 4, 500, "fast"),     # slowest shear: 1e5 tau0 per unit strain
])
def test_hard_cases_run_clean(gdot, lt, n, m, method):
    # with N*M = 100 elements the yield sampling, not the start, sets the peak's scatter:
    # enough seeds to measure it
    seeds = 8 if n * m <= 100 else 2
    res = epm.run_epm(gdot, lt, streamlines=n, elements=m, seeds=seeds, strain_max=STRAIN,
                      method=method)
    s = res.summary()
    assert s["ok"] and np.all(np.isfinite(np.asarray(res.stress)))
    # elastic start: Sigma rises by exactly the strain before any element can yield
    # (Sigma(0) is the finite-M mean of the initial strains)
    early = np.asarray(res.strain) < 1.414 - 6 * lt
    sig = np.asarray(res.stress)
    np.testing.assert_allclose((sig - sig[:, :1])[:, early],
                               np.broadcast_to(np.asarray(res.strain)[early], (seeds, early.sum())), atol=1e-5)
    assert np.all(res.status == 0) and s["n_failed"] == 0
    # bounds from the deterministic homogeneous curve: no higher peak than it, up to 5 se of
    # a run's stress there (the initial mean's lt/sqrt(NM), or the seeds' measured scatter
    # at the homogeneous peak where there are enough of them), and the stress does come
    # down after it
    hom = epm.run_epm(gdot, lt, homogeneous=True, strain_max=STRAIN)
    peak_hom = float(np.max(hom.stress))
    se = lt / np.sqrt(n * m)
    if seeds >= 8:
        at_peak = np.argmin(np.abs(np.asarray(res.strain) - float(np.asarray(hom.strain)[np.argmax(hom.stress)])))
        se = max(se, float(np.std(sig[:, at_peak], ddof=1)))
    assert np.all(sig.max(1) < peak_hom + 5 * se + 5e-3), (sig.max(1), peak_hom, se)
    late = sig[:, np.asarray(res.strain) > STRAIN - 0.5]
    assert np.all(late.mean(1) > 0.5) and np.all(late.mean(1) < peak_hom - 0.1)
    if n == 1:
        assert np.all(np.asarray(res.banding) == 0.0)
    else:
        # athermal: the banded drop is steeper than the homogeneous one, and bands form
        # (at slow shear an avalanche can fall between two saves, so one seed suffices)
        # (at the near-delta start both drops fall within one save, so S_max is the grid's
        # one-save drop and scatters by some 10% between seeds: compared within 3 se)
        o = res.observables()
        s_max = np.asarray(o["S_max"])
        assert np.mean(s_max) > float(hom.observables()["S_max"][0]) - 3 * np.std(s_max, ddof=1) / np.sqrt(seeds)
        assert np.max(o["B_max"]) > 10.0


@pytest.mark.parametrize("args", [
    ["--gdot", "0", "--ltilde", "0.1"], ["--gdot", "1e-3", "--ltilde", "0"],
    ["--gdot", "1e-3", "--ltilde", "0.1", "--elements", "0"],
    ["--gdot", "1e-3", "--ltilde", "0.1", "--streamlines", "-2"],
    ["--gdot", "1e-3", "--ltilde", "inf"], ["--gdot", "1e-3", "--ltilde", "0.1", "--w", "-1"],
    ["--gdot", "1e-3", "--ltilde", "0.1", "--method", "rk4"],
    ["--gdot", "1e-3", "--ltilde", "0.1", "--bogus"],
    ["--gdot", "1e-3", "--ltilde", "0.1", "--method", "ensemble"],  # ensemble needs --homogeneous
])
def test_epm_bad_input_one_line_exit_2(capsys, args):
    assert main(["run", "epm", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxyield: error: ") and err.count("\n") == 1


def test_batch_larger_than_memory_budget_is_split():
    """With a budget of two runs, 5 seeds run as 3 batches of 2 (one padded) and give the
    same curves as one batch of 5."""
    assert epm.batch_size(5, 1, 2) == 2 and epm.batch_size(5, 1, 100) == 5
    assert epm.batch_size(7, 1, 3) == 3 and epm.batch_size(1, 10, 1) == 1
    kw = dict(streamlines=4, elements=500, seeds=5, strain_max=1.0, seed=3, method="paper")
    whole = epm.run_epm(1e-2, 0.1, **kw)
    split = epm.run_epm(1e-2, 0.1, memory_budget=2 * 5 * 8 * 4 * 500, **kw)
    assert split.stress.shape == whole.stress.shape == (5, whole.strain.shape[0])
    np.testing.assert_array_equal(np.asarray(split.stress), np.asarray(whole.stress))
    with pytest.raises(ValueError, match="memory_budget"):
        epm.run_epm(1e-2, 0.1, memory_budget=10.0, **kw)


def test_seed_counts_share_compiled_programs_by_bucket():
    """The fast stepper compiles one program per power-of-two bucket of seeds (1 and 2 share
    one, 3 and 4 the next): a seed count in a bucket already compiled reuses it, and the
    runs padded to the bucket (members on a save grid of zeros) are the same each time."""
    from jaxyield._runner import bucket

    assert [bucket(s) for s in (1, 2, 3, 4, 5, 8, 9, 50)] == [2, 2, 4, 4, 8, 8, 16, 64]
    kw = dict(streamlines=4, elements=500, strain_max=1.0, seed=7)
    two = epm.run_epm(1e-2, 0.1, seeds=2, **kw)
    one = epm.run_epm(1e-2, 0.1, seeds=1, **kw)
    assert one.compile_s == 0.0 and np.all(np.asarray(one.n_steps) > 0)
    again = epm.run_epm(1e-2, 0.1, seeds=1, **kw)
    np.testing.assert_array_equal(np.asarray(one.stress), np.asarray(again.stress))
    assert two.stress.shape[0] == 2 and one.stress.shape[0] == 1
