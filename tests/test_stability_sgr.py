"""The athermal SGR's quasi-static analysis (jaxyield.stability.sgr_stability): the renewal
moments against a Monte Carlo of independent elements, the seed response by autodiff
against central differences, and the prediction against banded runs (paper scheme)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


@pytest.fixture(scope="module")
def banded():  # 15 s (the paper scheme's compile): with its test in the slow set
    return st.sgr_stability(1e-2, 1.5, protocol="quench", streamlines=16, elements=1000, seeds=2, banded=True)


@pytest.mark.slow
def test_quasistatic_prediction_follows_the_banded_runs(banded):
    """The rms strain heterogeneity of 2 x 16 streamlines (rms se ~13%) against the
    quasi-static prediction (sampling noise and seed) from where it reaches 1e-4 to 0.4
    before the peak: the mean ratio within 20%, every save within a factor 2; the seed
    alone is far below (the noise of M = 1000 elements dominates delta = 1e-3)."""
    r = banded
    s = r.measured_strain
    meas = r.rms(r.measured_dgamma)
    pred = np.interp(s, r.strain, r.dgamma_quasistatic())
    win = (pred >= 1e-4) & (s < r.strain_peak - 0.4)
    assert win.sum() > 20
    ratio = meas[win] / pred[win]
    assert abs(ratio.mean() - 1.0) < 0.2 and np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    seed = np.interp(s, r.strain, r.dgamma_seed)
    assert np.all(seed[win] < 0.1 * pred[win])
    out = r.summary()
    assert out["measured_B_max"] > 3 and out["predicted_B_capped"]
    assert abs(out["omega_over_minus_dSigma_dt"] - 2000.0) < 1e-9


def test_cli_stability_sgr_json_and_refusals(capsys, tmp_path):
    assert cli.main(["stability", "sgr", "--protocol", "cool", "--gdot", "1e-2", "--alpha", "1e-2",
                     "--elements", "100", "--streamlines", "4", "--json", "--plot", str(tmp_path / "s.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("model", "protocol", "gdot", "alpha", "omega_max", "strain_omega_positive",
              "rel_err_omega_vs_minus_dSigma_dt", "predicted_B_max", "measured_B_max", "wall_s"):
        assert k in out
    assert out["model"] == "sgr" and out["protocol"] == "cool" and out["measured_B_max"] is None
    assert (tmp_path / "s.png").stat().st_size > 10_000
    base = ["stability", "sgr", "--gdot", "1e-2"]
    for bad in (["--protocol", "age", "--x0", "2"], ["--protocol", "quench"], ["--protocol", "quench", "--x0", "0.9"],
                ["--protocol", "quench", "--x0", "2", "--alpha", "1"], ["--protocol", "cool"]):
        assert cli.main(base + bad) == 2
