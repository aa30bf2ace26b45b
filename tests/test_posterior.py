"""Posterior sampling of curve fits (NUTS, BlackJAX): against the Laplace (Hessian)
intervals where the posterior is near Gaussian, coverage of the known parameters over
repeated synthetic data sets (slow), the netCDF layout, the CLI and its refusals."""

import json
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield import fluidity as fl

pytest.importorskip("blackjax")

STRAIN = 0.1 * np.arange(1, 101)
TRUE = dict(gdot=1e-3, tw=3e6, G=1.2)
SIGMA = 0.01
CLEAN = None


def _data(key):
    global CLEAN
    if CLEAN is None:
        CLEAN = np.asarray(fl.homogeneous_exact(fl.FluidityParams(**TRUE), jnp.asarray(STRAIN)))
    return CLEAN + SIGMA * np.random.default_rng(key).standard_normal(STRAIN.size)


# one sampler configuration for the fast tests: compiled once
KW = dict(free=("tw", "G"), gdot=1e-3, chains=4, draws=400, warmup=400)


@pytest.fixture(scope="module")
def post():
    return jy.fit_posterior(STRAIN, _data(3), **KW)


def test_posterior_agrees_with_the_laplace_intervals(post):
    """(tw, G) from 100 points with noise 0.01: the posterior is near Gaussian in the logs,
    so its mean and sd of each log match the point fit's value and its Hessian sd: the mean
    within 4 Monte Carlo errors (sd / sqrt(ESS)) plus a tenth of an sd (the mean and the
    mode differ by the skew), the sd within 4 of its own relative error 1/sqrt(2 ESS) plus
    5% (the Laplace s^2 uses n - k degrees of freedom, the posterior samples sigma)."""
    lap = post.laplace
    assert post.ok and post.divergences == 0, post.warnings
    for k in post.free:
        row = post.table[k]
        assert row["rhat"] < 1.01 and row["ess"] > 200, row
        mc = row["log_sd"] / np.sqrt(row["ess"])
        assert abs(row["log_mean"] - np.log(lap.values[k])) < 4 * mc + 0.1 * row["log_sd"], (k, row)
        assert abs(row["log_sd"] / lap.rel_std[k] - 1) < 4 / np.sqrt(2 * row["ess"]) + 0.05, (k, row, lap.rel_std)
    s = post.table["sigma"]
    assert s["q05"] < SIGMA < s["q95"] and post.priors["sigma"][0].startswith("Jeffreys")


def test_posterior_saves_as_arviz_groups_in_netcdf(post, tmp_path):
    import xarray as xr

    path = post.to_netcdf(tmp_path / "p.nc")
    tree = xr.open_datatree(path, engine="h5netcdf")
    assert set(tree.children) == {"posterior", "sample_stats", "observed_data"}
    tw = tree["posterior"]["tw"]
    assert tw.dims == ("chain", "draw") and tw.shape == (4, 400)
    np.testing.assert_array_equal(tw.values, post.draws["tw"])
    np.testing.assert_array_equal(tree["observed_data"]["stress"].values, post.stress)
    curves = post.predictive(50)
    assert curves.shape == (50, STRAIN.size)
    assert np.sqrt(np.mean((np.median(curves, axis=0) - CLEAN) ** 2)) < SIGMA


def test_cli_posterior(tmp_path, capsys):
    data = tmp_path / "c.csv"
    np.savetxt(data, np.column_stack([STRAIN, _data(3)]), delimiter=",", header="strain,stress", comments="")
    base = ["fit", "curve", "--model", "fluidity", "--data", str(data), "--free", "tw,G", "--gdot", "1e-3",
            "--posterior", "--chains", "4", "--draws", "400", "--warmup", "400", "--no-cache"]
    out = tmp_path / "p.nc"
    assert cli.main(base + ["--json", "--out", str(out), "--plot", str(tmp_path / "p.png")]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["ok"] and set(s["posterior"]) == {"tw", "G", "sigma"} and out.exists()
    assert s["noise_model"] == "independent Gaussian, sigma sampled" and s["chains"] == 4
    for bad in (["--out", str(tmp_path / "p.txt")], ["--chains", "0"], ["--draws", "x"]):
        assert cli.main(base + bad) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("jaxyield: error:") and len(err.splitlines()) == 1, err


def test_without_blackjax_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "blackjax", None)
    with pytest.raises(ValueError, match=r"needs BlackJAX: pip install 'jaxyield\[posterior\]'"):
        jy.fit_posterior(STRAIN, _data(3), **KW)


@pytest.mark.slow
def test_credible_intervals_cover_the_truth_at_their_rate():
    """20 synthetic data sets (fixed keys 100..119) of known tw, G and noise: each 90%
    interval holds its true value in at least 14 of the 20 (P(X <= 13) = 0.24% for
    Binomial(20, 0.9), so the three checks together fail by chance with under 1%; an
    interval that covers 60% of the time fails with probability 0.75).  Given noise too:
    the same data with sigma known sample no sigma and cover tw and G as well."""
    hits = dict(tw=0, G=0, sigma=0)
    known = dict(tw=0, G=0)
    for key in range(100, 120):
        y = _data(key)
        p = jy.fit_posterior(STRAIN, y, key=key, **KW)
        assert p.divergences == 0 and all(r["rhat"] < 1.02 for r in p.table.values())
        truth = dict(TRUE, sigma=SIGMA)
        for k in hits:
            hits[k] += p.table[k]["q05"] < truth[k] < p.table[k]["q95"]
        q = jy.fit_posterior(STRAIN, y, key=key, noise=SIGMA, **KW)
        assert "sigma" not in q.draws and q.noise == SIGMA
        for k in known:
            known[k] += q.table[k]["q05"] < truth[k] < q.table[k]["q95"]
    assert all(v >= 14 for v in hits.values()), hits
    assert all(v >= 14 for v in known.values()), known
