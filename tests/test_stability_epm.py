"""The athermal EPM's slow-shear linear analysis (jaxyield.stability.epm_stability): the
autodiff slope against the SI's closed form, the slow-shear curve against the master
equation, the noise variance against sampling, and the realisation-wise linear response
against banded runs of the ensemble (paper scheme) with the same keys."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from jaxyield import cli
from jaxyield import stability as st
from jaxyield._epm_master import master_equation_curve
from jaxyield._runtime import x64

LC = math.sqrt(2.0)


def test_autodiff_slope_is_the_si_closed_form():
    """d Sigma/d gamma = 1 - l_c P0(l_c - gamma) (SI), and the peak where it vanishes."""
    with x64():
        g = jnp.linspace(0.0, LC * 0.999, 301)
        S, d1, d2 = (np.asarray(a) for a in st.epm._slow_slopes(g, 0.1, 1.0, 1.0))
    want = 1.0 - LC * norm.pdf(LC - np.asarray(g), scale=0.1)
    assert np.max(np.abs(d1 - want)) < 1e-12
    gp, _ = st.epm_slow_peak(0.1)
    assert abs(1.0 - LC * norm.pdf(LC - gp, scale=0.1)) < 1e-12 and 1.1 < gp < LC


def test_slow_curve_is_the_master_equation_in_slow_shear():
    """Before the peak the master equation at gdot tau0 = 1e-5 is the slow-shear curve to
    O(gdot tau0 + h^2) (elements overshoot l_c by ~gdot tau0 before they yield)."""
    with x64():
        u, s = (np.asarray(a) for a in master_equation_curve(1e-5, 0.1, 1.3, eta=0.0))
        slow = np.asarray(st.epm_slow_curve(jnp.asarray(u), 0.1))
    assert np.max(np.abs(s - slow)) < 2e-4


def test_noise_variance_against_sampling():
    """Var of one element's share of sigma_n against 4e6 samples (5 standard errors)."""
    rng = np.random.default_rng(0)
    l0 = 0.3 * rng.standard_normal(4_000_000)
    for gamma in (0.0, 0.8, 1.1):
        lp = np.where(np.abs(l0) < LC, l0, 0.0)
        s = lp - LC * ((l0 > LC - gamma) & (l0 < LC))
        v = s.var()
        se = np.sqrt((np.mean((s - s.mean()) ** 4) - v * v) / s.size)
        with x64():
            got = float(st.epm._slow_noise_var(jnp.float64(gamma), 0.3))
        assert abs(got - v) < 5 * se, (gamma, got, v, se)


@pytest.fixture(scope="module")
def banded():
    return st.epm_stability(1e-2, 0.1, streamlines=8, elements=1000, seeds=2, banded=True)


def test_linear_response_follows_the_banded_runs(banded):
    """Each realisation's linear response against its banded run (same key; w = 0.05 kicks
    and the paper's Dt are what the theory leaves out): the rms dgamma within 10% from
    strain 0.2 to 0.15 before the peak (measured <= 3%; 12% at 0.1 before it, where the
    yields' nonlinearity starts), per streamline correlated > 0.95 at strain 0.8; the
    SI's frozen dgamma(0) within 15% early on."""
    r = banded
    s = r.measured_strain
    meas = r.rms(r.measured_dgamma)
    lin = np.interp(s, r.strain, r.rms(r.dgamma_linear))
    win = (s > 0.2) & (s < r.strain_peak - 0.15)
    assert np.all(np.abs(meas[win] / lin[win] - 1.0) < 0.1), np.max(np.abs(meas[win] / lin[win] - 1.0))
    j, jl = np.searchsorted(s, 0.8), np.searchsorted(r.strain, s[np.searchsorted(s, 0.8)])
    a, b = r.measured_dgamma[:, :, j].ravel(), r.dgamma_linear[:, :, jl].ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.95
    early = (s > 0.2) & (s < 0.6)
    si = np.interp(s, r.strain, r.dgamma_si)
    assert np.all(np.abs(meas[early] / si[early] - 1.0) < 0.15)
    out = r.summary()
    assert out["holds_until_linear"] is not None and out["distance_to_peak_linear"] < 0.15
    # the summary's checks are these comparisons (window: strain 0.2 to 0.15 before the peak)
    assert out["rel_err_measured_vs_linear"] < 0.1 and out["rel_err_measured_vs_si"] < 0.15, out
    assert out["rel_err_linear_vs_si"] < 0.25, out  # 16 realisations' rms: ~18% sampling error
    # and each can fail: a prediction 1.5x too large reads as a 1/3 error
    wrong = dataclasses.replace(r, dgamma_si=1.5 * r.dgamma_si).summary()
    assert wrong["rel_err_measured_vs_si"] > 0.3 and wrong["rel_err_linear_vs_si"] > 0.25
    assert not any(k.startswith("omega_over") for k in out)  # athermal: omega = -d_t Sigma/(eta gdot) by definition
    assert out["measured_B_max"] > 10 and out["predicted_B_capped"]


def test_cli_stability_epm_json_and_refusals(capsys, tmp_path):
    assert cli.main(["stability", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--streamlines", "4",
                     "--elements", "200", "--seeds", "1", "--json", "--plot", str(tmp_path / "e.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("model", "gdot", "ltilde", "omega_max", "strain_omega_positive", "rel_err_linear_vs_si",
              "rel_err_measured_vs_si", "predicted_B_max", "measured_B_max", "wall_s"):
        assert k in out
    assert out["model"] == "epm" and out["measured_B_max"] is None and out["ok"] is True
    assert (tmp_path / "e.png").stat().st_size > 10_000
    base = ["stability", "epm", "--gdot", "1e-2"]
    for bad in (["--ltilde", "0"], ["--ltilde", "x"], ["--ltilde", "0.1", "--elements", "3"],
                ["--ltilde", "0.1", "--gdot", "-1"]):
        assert cli.main(base + bad) == 2


@pytest.mark.slow
def test_figure_script_quick(tmp_path):
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, os.path.join(root, "scripts", "fig_stability_epm.py"), "--quick", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, MPLBACKEND="Agg"))
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads((tmp_path / "stability_epm.json").read_text())
    assert len(out["points"]) == 2 and all(p["measured_B_max"] > 1 for p in out["points"])
    assert (tmp_path / "stability_epm.png").stat().st_size > 10_000
