"""The athermal SGR's quasi-static analysis (jaxyield.stability.sgr_stability): the renewal
moments against a Monte Carlo of independent elements, the seed response by autodiff
against central differences, and the prediction against banded runs (paper scheme)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli, sgr
from jaxyield import stability as st
from jaxyield._runtime import x64


def test_renewal_moments_against_independent_elements():
    """<l> and <l^2> of an element sheared homogeneously (quench x0 = 1.5, gdot tau0 = 1e-3):
    each element's yields are at cumulative sums of sqrt(2E) + Exp(gdot tau0) strain (E from
    the quench's law, then from rho), simulated for 2e5 elements; within 5 standard errors."""
    g, x0, n = 1e-3, 1.5, 200_000
    rng = np.random.default_rng(1)
    E0 = rng.exponential(1.0 / (1.0 - 1.0 / x0), n)
    t = np.sqrt(2 * E0) + rng.exponential(g, n)
    at = np.array([0.5, 1.5, 3.0, 5.0])
    last = np.zeros((at.size, n))
    for _ in range(60):  # enough generations to pass strain 5
        for i, u in enumerate(at):
            last[i] = np.where(t <= u, t, last[i])
        t = t + np.sqrt(2 * rng.exponential(1.0, n)) + rng.exponential(g, n)
    l = at[:, None] - last
    with x64():
        du = 0.0025
        L = int(round(5.0 / du)) + 1
        m1, m2 = (np.asarray(a) for a in sgr.renewal_moments(sgr.sgr_params(g, x0, protocol="quench"), L, du))
    idx = np.round(at / du).astype(int)
    for i, j in enumerate(idx):
        se1 = l[i].std() / np.sqrt(n)
        se2 = (l[i] ** 2).std() / np.sqrt(n)
        assert abs(m1[j] - l[i].mean()) < 5 * se1 + 2e-4, (at[i], m1[j], l[i].mean(), se1)
        assert abs(m2[j] - (l[i] ** 2).mean()) < 5 * se2 + 5e-4, (at[i], m2[j], (l[i] ** 2).mean(), se2)


def test_seed_response_by_autodiff_against_central_differences():
    with x64():
        p = sgr.sgr_params(1e-2, 1.5, protocol="quench")
        f = jax.jit(lambda s: sgr.renewal_moments(p, 801, 0.005, scale=s)[0])
        _, d = jax.jvp(f, (jnp.float64(0.0),), (jnp.float64(1.0),))
        h = 1e-5
        fd = (np.asarray(f(jnp.float64(h))) - np.asarray(f(jnp.float64(-h)))) / (2 * h)
    d = np.asarray(d)
    assert np.max(np.abs(d - fd)) < 1e-5 * np.max(np.abs(fd)) and np.max(np.abs(fd)) > 0.01


def test_sampled_forcing_against_the_renewal_moments():
    """The linear response's forcing (each run's own elements in homogeneous shear, no seed:
    quench x0 = 1.5, gdot tau0 = 1e-3) against the renewal moments, an independent route:
    the mean element strain over 1000 x 200 elements within 5 standard errors, the variance
    of the streamline means over the 1000 streamlines within 4 of its relative standard
    error sqrt(2/999) of Var(l)/M; and a window longer than the sampled yields is flagged."""
    n, m, du = 1000, 200, 0.0025
    with x64():
        p = sgr.sgr_params(1e-3, 1.5, protocol="quench", delta=0.0)
        L = int(round(3.0 / du)) + 1
        m1, m2 = (np.asarray(a) for a in sgr.renewal_moments(p, L, du))
        at = np.array([0.5, 1.5, 3.0])
        idx = np.round(at / du).astype(int)
        F, short = jax.jit(lambda k: st.sgr._sgr_streamline_forcing(p, k, n, m, jnp.asarray(at), 32))(jax.random.PRNGKey(3))
        _, short2 = st.sgr._sgr_streamline_forcing(p, jax.random.PRNGKey(3), 4, 50, jnp.asarray(at), 2)
    F = np.asarray(F)
    assert float(short) == 0.0 and float(short2) > 0.1  # 40% of the elements yield twice by strain 3
    var_l = m2[idx] - m1[idx] ** 2
    mean_l = at + F.mean(axis=0)
    assert np.all(np.abs(mean_l - m1[idx]) < 5 * np.sqrt(var_l / (n * m))), (mean_l, m1[idx])
    ratio = F.var(axis=0, ddof=1) / (var_l / m)
    assert np.all(np.abs(ratio - 1) < 4 * np.sqrt(2 / (n - 1))), ratio


@pytest.fixture(scope="module")
def banded():  # 15 s (the paper scheme's compile): with its test in the slow set
    return st.sgr_stability(1e-2, 1.5, protocol="quench", streamlines=16, elements=1000, seeds=2, banded=True)


def _follows(r, prediction, before):
    """The banded runs' rms dgamma against ``prediction`` from where it reaches 1e-4 to
    ``before`` the peak: the mean ratio within 20%, every save within a factor 2."""
    s = r.measured_strain
    meas = r.rms(r.measured_dgamma)
    pred = np.interp(s, r.strain, prediction)
    win = (pred >= 1e-4) & (s < r.strain_peak - before)
    assert win.sum() > 20
    ratio = meas[win] / pred[win]
    assert abs(ratio.mean() - 1.0) < 0.2 and np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    return s, pred, win


@pytest.mark.slow
def test_quasistatic_prediction_follows_the_banded_runs(banded):
    """The rms strain heterogeneity of 2 x 16 streamlines (rms se ~13%) against the
    quasi-static prediction (sampling noise and seed) from where it reaches 1e-4 to 0.4
    before the peak: the mean ratio within 20%, every save within a factor 2; the seed
    alone is far below (the noise of M = 1000 elements dominates delta = 1e-3); the linear
    response to the runs' own elements follows them too, streamline by streamline."""
    r = banded
    s, pred, win = _follows(r, r.dgamma_quasistatic(), before=0.4)
    seed = np.interp(s, r.strain, r.dgamma_seed)
    assert np.all(seed[win] < 0.1 * pred[win])
    # the linear response to each run's own elements: the same rms, and streamline by
    # streamline (measured correlation 0.96 at strain 0.5, 0.93 at 1.0; 32 streamlines)
    _follows(r, r.rms(r.dgamma_linear), before=0.4)
    for g in (0.5, 1.0):
        a = r.measured_dgamma[:, :, np.argmin(np.abs(r.measured_strain - g))].ravel()
        b = r.dgamma_linear[:, :, np.argmin(np.abs(r.strain - g))].ravel()
        assert np.corrcoef(a, b)[0, 1] > 0.8
    out = r.summary()
    assert out["measured_B_max"] > 3 and out["predicted_B_capped"]
    assert out["rel_err_measured_vs_quasistatic"] < 1.0 and out["rel_err_linear_vs_quasistatic"] < 1.0, out
    wrong = dataclasses.replace(r, dgamma_noise=3.0 * r.dgamma_noise, dgamma_seed=3.0 * r.dgamma_seed).summary()
    assert wrong["rel_err_measured_vs_quasistatic"] > 0.5


def test_cli_stability_sgr_json_and_refusals(capsys, tmp_path):
    assert cli.main(["stability", "sgr", "--protocol", "cool", "--gdot", "1e-2", "--alpha", "1e-2",
                     "--elements", "100", "--streamlines", "4", "--json", "--plot", str(tmp_path / "s.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("model", "protocol", "gdot", "alpha", "omega_max", "strain_omega_positive",
              "rel_err_linear_vs_quasistatic", "predicted_B_max", "measured_B_max", "wall_s"):
        assert k in out
    assert out["model"] == "sgr" and out["protocol"] == "cool" and out["measured_B_max"] is None
    assert out["ok"] is True and out["failure"] is None
    assert (tmp_path / "s.png").stat().st_size > 10_000
    base = ["stability", "sgr", "--gdot", "1e-2"]
    for bad in (["--protocol", "bogus", "--x0", "2"], ["--protocol", "quench"], ["--protocol", "quench", "--x0", "0.9"],
                ["--protocol", "quench", "--x0", "2", "--alpha", "1"], ["--protocol", "cool"]):
        assert cli.main(base + bad) == 2


def test_a_new_window_compiles_nothing_and_the_padding_changes_no_point():
    """The analysis runs on strain grids padded to a few lengths (the renewal moments go on
    further, the linear runs repeat the last strain): new alphas, whose default windows
    differ, compile nothing; and a window cut short is the longer window's first points
    (the last one aside, where d Sigma/d gamma is one-sided), so the padding changes no point."""
    kw = dict(protocol="cool", elements=100, streamlines=4)   # the CLI tests' sizes: one kernel
    a = st.sgr_stability(1e-2, 1e-2, **kw)
    with jy.count_compilations() as n:
        others = [st.sgr_stability(1e-2, al, **kw) for al in (3e-2, 1.0)]
    assert n[0] == 0
    assert len({len(r.strain) for r in [a] + others}) == 3    # three windows, one compiled grid
    short = st.sgr_stability(1e-2, 1e-2, strain_max=2.0, **kw)
    T = len(short.strain)
    assert T < len(a.strain)
    np.testing.assert_array_equal(short.strain, a.strain[:T])
    for k in ("Sigma", "dSeed", "var_l", "dgamma_seed_linear"):
        np.testing.assert_array_equal(getattr(short, k), getattr(a, k)[..., :T], err_msg=k)
    np.testing.assert_array_equal(short.dSigma[:-1], a.dSigma[:T - 1])
    np.testing.assert_array_equal(short.dgamma_linear, a.dgamma_linear[..., :T])
    np.testing.assert_array_equal(short.banding_linear[:, :-1], a.banding_linear[:, :T - 1])


def test_a_failed_analysis_says_so(capsys, monkeypatch):
    """A non-finite curve in the analysis gives ok False, the cause in the summary, and from
    the CLI one line on stderr with exit status 1 (never numbers that look like a result)."""
    import dataclasses

    entry = jy.get_model("sgr-cool")
    real = entry.stability.fn

    def broken(*args, **kw):
        r = real(*args, **kw)
        return dataclasses.replace(r, banding_linear=np.where(r.strain > 0.5, np.nan, r.banding_linear))

    # the CLI reaches the analysis through the registry entry
    monkeypatch.setitem(jy.models._REGISTRY, "sgr-cool",
                        dataclasses.replace(entry, stability=dataclasses.replace(entry.stability, fn=broken)))
    code = cli.main(["stability", "sgr", "--protocol", "cool", "--gdot", "1e-2", "--alpha", "1e-2",
                     "--elements", "100", "--streamlines", "4", "--json"])
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert code == 1 and out["ok"] is False and out["failure"] == "non-finite banding_linear"
    assert cap.err.count("\n") == 1 and "linear analysis failed (non-finite banding_linear)" in cap.err


# ------------------------------------------------------------------ thermal ageing (cohort form)

def test_cohort_form_converges_to_the_renewal_curve():
    """The cohort form (steps in time, any rate history) against the renewal curve (steps
    in strain, steady shear only) at x = 0.3, t_w = 1e4, gdot = 1e-2: two independent
    discretisations; the gap shrinks as the step is halved and is below 2e-3 of the peak."""
    with x64():
        p = sgr.sgr_params(1e-2, 1e4, protocol="age")
        ref = None
        errs = []
        for du in (0.04, 0.02):
            L = int(round(3.0 / du)) + 1
            coh = np.asarray(jax.jit(lambda q: sgr.cohort_curve(q, L, du, n_cells=256))(p))
            ren = np.asarray(sgr.renewal_moments(p, L, du, second=False)[0])
            errs.append(np.max(np.abs(coh - ren)) / ren.max())
            ref = ren
    assert ref.max() > 1.4 and errs[1] < 2e-3 and errs[1] < 0.6 * errs[0], errs


def _two_streamlines(p, L, du, eps, n_cells, lam=0.0):
    """Fully nonlinear: two deterministic cohort streamlines seeded +eps and -eps under force
    balance sigma_1 + eta gdot_1 = sigma_2 + eta gdot_2, total strain 2 du a step (Newton
    on the split), coupled as a mode of eigenvalue lam: after each step streamline 1's
    elastic strain moves by w lam (Y_1 - Y_2) / (2 G) and 2's by the opposite, Y the stress
    each step's yields release; returns (gdot_1 - gdot_2) / (2 eps) a step."""
    init, step, stress = sgr.cohort_solver(p, L, n_cells)
    dt = du / p.gdot
    moved = lambda s, d: dataclasses.replace(s, gamma=s.gamma + d)

    def body(carry, j):
        a, b = carry

        def advance(d1):
            s1, s2 = step(a, j, d1, dt), step(b, j, 2 * du - d1, dt)
            y1 = stress(moved(a, d1)) - stress(s1)
            y2 = stress(moved(b, 2 * du - d1)) - stress(s2)
            kick = p.w * lam * (y1 - y2) / (2 * p.G)
            return moved(s1, kick), moved(s2, -kick)

        def gap(d1):
            s1, s2 = advance(d1)
            return stress(s1) - stress(s2) + p.eta * (2 * d1 - 2 * du) / dt

        d1 = jnp.asarray(du, jnp.float64)
        for _ in range(4):
            g, dg = jax.jvp(gap, (d1,), (jnp.ones((), jnp.float64),))
            d1 = d1 - g / dg
        return advance(d1), (d1 - du) / dt / eps

    _, r = jax.lax.scan(body, (init(eps), init(-eps)), jnp.arange(L - 1))
    return r


def test_tangent_with_force_balance_equals_two_nonlinear_streamlines():
    """The seed's response of the tangent (jax.linearize of the step, force balance solved
    each step) against two nonlinear streamlines seeded +-1e-6 under force balance, through
    the peak and the drop (where the response has grown 1e4-fold): within 1e-4, without
    coupling and with the coupling of a mode lam = 4 (w lam = 0.2, which moves the response
    by more than a percent)."""
    with x64():
        p = sgr.sgr_params(1e-2, 1e4, protocol="age")
        L, du, nc = 61, 0.05, 128
        keys = jax.random.split(jax.random.PRNGKey(0), 2)
        lin = jax.jit(lambda q, k, lam: st.sgr_ageing._sgr_thermal_linear(q, L, du, nc, 1000.0, k, lam, jnp.full(2, lam)))
        two = jax.jit(lambda q, lam: _two_streamlines(q, L, du, 1e-6, nc, lam))
        R = {}
        for lam in (0.0, 4.0):
            sig, dd_seed, dd_noise = lin(p, keys, lam)
            R[lam] = np.asarray(dd_seed) / (du / p.gdot)
            R2 = np.asarray(two(p, lam))
            assert np.all(np.isfinite(np.asarray(dd_noise))) and np.asarray(dd_noise).shape == (2, L - 1)
            assert np.max(np.abs(R[lam])) > 1e4 * np.abs(R[lam][0])
            err = np.max(np.abs(R[lam] - R2)) / np.max(np.abs(R2))
            assert err < 1e-4, (lam, err)
    assert np.max(np.abs(R[4.0] - R[0.0])) > 1e-2 * np.max(np.abs(R[0.0]))


def test_coupling_eigenvalues_cover_the_modes():
    """The seed's lam is mode 1's; with K = N - 1 realisations each non-zero mode is taken
    once, so their mean lam is 2N/(N - 1) (the sum of cos(2 pi k/N) over k = 1..N-1 is -1);
    with K = 16 < 19 the stratified mean is within 5% of it."""
    n = 20
    seed, lam = st.coupling_eigenvalues(n, n - 1)
    assert seed == pytest.approx(2 - 2 * np.cos(2 * np.pi / n), rel=1e-14)
    np.testing.assert_allclose(np.sort(lam), np.sort(2 - 2 * np.cos(2 * np.pi * np.arange(1, n) / n)), rtol=1e-14)
    assert np.mean(lam) == pytest.approx(2 * n / (n - 1), rel=1e-12)
    assert abs(np.mean(st.coupling_eigenvalues(n, 16)[1]) / (2 * n / (n - 1)) - 1) < 0.05


@pytest.fixture(scope="module")
def ageing_banded():  # the paper scheme at x = 0.3 (40 s): slow
    return st.sgr_stability(1e-2, 1e4, protocol="age", streamlines=16, elements=1000, seeds=4, banded=True)


@pytest.mark.slow
def test_linear_noise_prediction_follows_the_banded_runs(ageing_banded):
    """The rms strain heterogeneity of 4 x 16 thermal streamlines (rms se ~9%) against the
    linear prediction (seed and the linear noise approximation, 16 realisations: se ~18%)
    from where it reaches 1e-4 to 0.2 before the peak: the mean ratio within 20%, every save
    within a factor 2; the omega over the drop exceeds -d_t Sigma several-fold."""
    r = ageing_banded
    _follows(r, r.dgamma_linear(), before=0.2)
    out = r.summary()
    assert out["omega_over_minus_dSigma_dt"] > 3 and out["log_growth_over_drop"] > 3
    assert out["measured_B_max"] > 1


def test_ageing_analysis_compiles_once_for_windows_of_one_padded_length():
    """The cohort-form tangent runs on a padded number of strain steps (causal in time):
    another tw and window compile nothing, and a shorter window of the same padded length
    gives the longer one's first points, noise realisations included."""
    kw = dict(protocol="age", dstrain=0.05, n_cells=64, noise_samples=4)   # notebook 05's small pass
    a = st.sgr_stability(1e-2, 1e4, strain_max=3.5, **kw)
    with jy.count_compilations() as n:
        b = st.sgr_stability(1e-2, 1e6, strain_max=4.0, **kw)
        short = st.sgr_stability(1e-2, 1e4, strain_max=3.3, **kw)
    assert n[0] == 0 and len(b.strain) > len(a.strain) > len(short.strain)
    T = len(short.strain)
    for k in ("strain", "Sigma", "response", "dgamma_seed", "dgamma_noise"):
        np.testing.assert_array_equal(getattr(short, k), getattr(a, k)[:T], err_msg=k)
    assert b.summary()["peak_stress"] > a.summary()["peak_stress"]   # older: the higher peak


def test_ageing_prediction_states_its_own_sampling_error():
    """The noise part of the prediction is an rms over noise_samples realisations: across
    independent noise keys its relative scatter is the stated 1/sqrt(2K) (12 keys: the
    scatter's own error is ~21%, so within a factor 1.6 either way)."""
    kw = dict(protocol="age", dstrain=0.05, n_cells=64, noise_samples=4)   # the compile of the test above
    runs = [st.sgr_stability(1e-2, 1e4, strain_max=3.5, seed=s, **kw) for s in range(12)]
    se = runs[0].summary()["predicted_noise_rel_se"]
    assert se == pytest.approx(1 / np.sqrt(8))
    for q in (1.0, 1.5):
        v = np.array([np.interp(q, r.strain, r.dgamma_noise) for r in runs])
        assert se / 1.6 < v.std(ddof=1) / v.mean() < 1.6 * se, (q, v)


def test_cli_stability_sgr_age_refusals():
    base = ["stability", "sgr", "--gdot", "1e-2", "--protocol", "age"]
    for bad in (["--tw", "1e4", "--x0", "2"], [], ["--tw", "-1"], ["--tw", "1e4", "--x", "0"],
                ["--tw", "1e4", "--alpha", "1"], ["--tw", "1e4", "--noise-samples", "1"],
                ["--tw", "1e4", "--noise-samples", "many"]):
        assert cli.main(base + bad) == 2
    assert cli.main(["stability", "sgr", "--gdot", "1e-2", "--protocol", "quench", "--x0", "2", "--tw", "1"]) == 2
    assert cli.main(["stability", "sgr", "--gdot", "1e-2", "--protocol", "quench", "--x0", "2",
                     "--noise-samples", "64"]) == 2


@pytest.mark.slow
def test_ageing_stability_script_smoke(tmp_path):
    """scripts/fig_stability_sgr_age.py --quick writes its figures and JSON (20 s)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "fig_stability_sgr_age.py"
    spec = importlib.util.spec_from_file_location("fig_stability_sgr_age", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--quick", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "stability_sgr_age.json").read_text())
    assert out["slope_log_growth_vs_drop"] > 1 and len(out["grid"]) == 4
    for name in ("stability_sgr_age.png", "stability_sgr_age_lsa.png"):
        assert (tmp_path / name).stat().st_size > 10_000
