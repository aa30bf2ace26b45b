"""Linear stability (jaxyield.stability): autodiff Jacobians against the SI's closed forms,
omega = -d_t Sigma where the SI derives it, and the linear prediction of B against
banded runs of the nonlinear model."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import fluidity as fl
from jaxyield import stability as st

CELLS = 48


def _state(gdot=3e-3, tw=1e7, sigma=2.3, tau=4.0e5, **kw):
    return fl.fluidity_params(gdot, tw, **kw), jnp.float64(sigma), jnp.float64(tau)


def test_local_jacobian_is_the_si_closed_form():
    """jacfwd of the model's local laws f, g against the hand derivatives of
    f = G gd - sigma/tau, g = 1 - |gd| tau/(1 + |gd| tau0), to 1e-10 relative."""
    p, s, t = _state(G=1.3, tau0=0.7)
    fg = lambda a: jnp.stack(fl.local_rates(a[0], a[1], a[2], p))
    J = np.asarray(jax.jacfwd(fg)(jnp.stack([p.gdot, s, t])))
    g, G, t0 = float(p.gdot), 1.3, 0.7
    s, t = float(s), float(t)
    want = np.array([[G, -1 / t, s / t**2], [-t / (1 + g * t0) ** 2, 0.0, -g / (1 + g * t0)]])
    np.testing.assert_allclose(J, want, rtol=1e-10, atol=1e-300)
    om, ratio = st.fluidity_si_omega(p, jnp.float64(s), jnp.float64(t))
    np.testing.assert_allclose(float(om), t / (1 + g * t0) ** 2 * (s / t**2) / G - g / (1 + g * t0), rtol=1e-10)
    np.testing.assert_allclose(float(ratio), -s / t**2 / G, rtol=1e-10)  # the SI takes its log: |.|


@pytest.mark.parametrize("m", [1, 3])
def test_mode_matrix_is_the_linearised_model(m):
    """jacfwd of the method-of-lines field along cos(m pi y) against the closed form: force
    balance d_gdot = -d_sigma/eta, and the zero-flux grid Laplacian's eigenvalue
    -4 N^2 sin^2(m pi/2N) on the tau diffusion; in (d_sigma, d_tau) and in (d_sigma, d_u)."""
    p, s, t = _state(eta=0.03, l0=0.02)
    A = np.asarray(st.fluidity_mode_matrix(p, s, t, m * math.pi, CELLS))
    g, eta, D = float(p.gdot), 0.03, 0.02**2
    s, t = float(s), float(t)
    lam = 4 * CELLS**2 * math.sin(m * math.pi / (2 * CELLS)) ** 2
    want = np.array([[-1 / eta - 1 / t, s / t**2], [t / (1 + g) ** 2 / eta, -g / (1 + g) - D * lam]])
    np.testing.assert_allclose(A, want, rtol=1e-10)
    Au = np.asarray(st.fluidity_mode_matrix(p, jnp.float64(s), jnp.float64(t), m * math.pi, CELLS, log_tau=True))
    # u = log tau: d_u = d_tau / tau, and d_t d_u = (d_t d_tau)/tau - (g/tau) d_u
    g_base = 1 - g * t / (1 + g)
    want_u = np.array([[want[0, 0], want[0, 1] * t], [want[1, 0] / t, want[1, 1] - g_base / t]])
    np.testing.assert_allclose(Au, want_u, rtol=1e-10, atol=1e-14)


def test_bad_wavenumber_is_refused():
    with pytest.raises(ValueError, match="k must be m\\*pi"):
        st.fluidity_stability(1e-3, 1e6, k=2.0, cells=CELLS)
    with pytest.raises(ValueError, match="tw"):
        st.fluidity_stability(1e-3, -1.0, cells=CELLS)


@pytest.fixture(scope="module")
def si_limit():
    """eta -> 0, l0 = 0, slow shear: where the SI derives omega = -d_t Sigma."""
    return st.fluidity_stability(1e-4, 1e8, eta=1e-4, l0=0.0, cells=CELLS)


def test_omega_is_minus_dSigma_dt_in_the_si_limit(si_limit):
    s = si_limit.summary()
    assert s["ok"] and s["omega_max"] > 0 and s["strain_omega_positive"] is not None
    assert s["rel_err_omega_vs_minus_dSigma_dt"] < 0.01, s
    # omega turns positive where the stress starts to fall (the peak), to a save interval
    assert abs(s["strain_omega_positive"] - s["strain_at_peak"]) <= 0.011
    # the linear system's growth over the drop is the SI's integrated form, exp(int omega dt)
    # times the eigenvector-spinning factor (-f_tau/f_gdot)(t)/(-f_tau/f_gdot)(t_peak), to 1%
    assert abs(s["log_growth_over_drop"] - s["log_growth_si_over_drop"]) < 0.01 * s["log_growth_si_over_drop"], s
    # and exceeds the bare exp(Delta Sigma) by that factor (about e^1.9 here): not negligible
    assert s["log_growth_over_drop"] > s["stress_drop"] + 1.0, s


def test_omega_departs_from_minus_dSigma_dt_with_diffusion():
    """With l0 kept the growing eigenvalue is -d_t Sigma - (l0 k)^2/tau0: at gdot = 1e-5
    (omega ~ 1e-5, as the damping pi^2 l0^2 = 1e-5) the SI's relation fails by O(1)."""
    s = st.fluidity_stability(1e-5, 1e9, cells=CELLS).summary()
    lam = 4 * CELLS**2 * math.sin(math.pi / (2 * CELLS)) ** 2 * 1e-6
    assert s["rel_err_omega_vs_minus_dSigma_dt"] > 0.3
    # the shift is the diffusion rate, to the eta correction's order
    r = st.fluidity_stability(1e-5, 1e9, cells=CELLS)
    pos = r.omega > 0
    shift = (r.minus_dSigma_dt - r.omega)[pos]
    np.testing.assert_allclose(shift, lam, rtol=0.05)


@pytest.mark.slow
def test_linear_prediction_of_banding_against_banded_runs():
    """Small-noise banded runs (our fast scheme, 48 cells, 32 seeds) against the linear
    system's noise-driven prediction along the base state: the mean B on the noise floor
    before the peak (many nearly independent saves: a tight test of the noise amplitude and
    the fast mode's relaxation), and the mean B^2 where the mode grows (half-way up and at
    the predicted maximum), each within 4 sampling standard errors."""
    gdot, tw, k = 1e-2, 1e5, 32
    r = st.fluidity_stability(gdot, tw, cells=CELLS, banded=True, seeds=k, seed=3, streamlines=CELLS)
    B = np.asarray(r.measured.banding)
    assert np.all(r.measured.ok)
    ip = r.i_peak
    floor = slice(int(0.2 * ip), int(0.8 * ip))
    mean, se = B[:, floor].mean(), B[:, floor].std(ddof=1) / np.sqrt(B[:, floor].size / 10)  # saves ~10 apart independent
    assert abs(mean - r.banding[floor].mean()) < 4 * se, (mean, r.banding[floor].mean(), se)
    top = int(np.argmax(r.banding))
    half = ip + int(np.argmin(np.abs(np.log(r.banding[ip:top] / r.banding[top]) - np.log(0.5))))
    for i in (half, top):
        b2 = B[:, i] ** 2
        want = r.banding[i] ** 2 * np.pi / 2  # E B^2 = (pi/2) (E B)^2 for a Gaussian amplitude
        assert abs(b2.mean() - want) < 4 * b2.std(ddof=1) / np.sqrt(k), (r.strain[i], b2.mean(), want)
    s = r.summary()
    assert s["measured_B_max"] > 10 * r.banding[floor].mean()  # it did grow


def test_hard_case_old_sample_stays_finite_and_caps_the_prediction():
    """tw = 1e16 at gdot = 3e-5 (the mode grows by ~e^12 over the drop; Kvaerno5's default
    root finder stalled here): the solve finishes, every number is finite, and the predicted
    B stops at the cap (the linear theory's validity is B << 1) with the flag set."""
    r = st.fluidity_stability(3e-5, 1e16, cells=CELLS)
    s = r.summary()
    assert s["ok"] and s["predicted_B_capped"] and s["predicted_B_max"] == pytest.approx(st.B_CAP)
    assert np.all(np.isfinite(r.Sigma)) and np.all(np.isfinite(r.banding)) and np.all(np.isfinite(r.omega))
    assert s["n_steps"] < 5000


def test_cli_stability_json_and_plot(tmp_path, capsys):
    import json

    from jaxyield import cli

    png = tmp_path / "s.png"
    assert cli.main(["stability", "fluidity", "--gdot", "1e-3", "--tw", "1e6", "--cells", str(CELLS), "--json",
                     "--plot", str(png), "--no-cache"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("model", "gdot", "tw", "omega_max", "strain_omega_positive", "rel_err_omega_vs_minus_dSigma_dt",
              "predicted_B_max", "measured_B_max", "wall_s"):
        assert k in out
    assert out["model"] == "fluidity" and out["measured_B_max"] is None and png.stat().st_size > 1000
    assert cli.main(["stability", "fluidity", "--gdot", "1e-3", "--tw", "1e6", "--k", "1.0"]) == 2
    assert "k must be" in capsys.readouterr().err


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_diffusive_cutoff_prediction():
    """The linear theory's cutoff for old samples (tw = 1e16, l0 = 1e-3): predicted B_max
    reaches 10 only above gdot ~ 6.4e-6, below the measured 6.7e-6 of Fig. 3's cutoff rows
    by less than their half-decade spacing, and near the damping rate pi^2 l0^2."""
    c = st.diffusive_cutoff(1e16, gdot_lo=1e-6, gdot_hi=1e-4, cells=CELLS, tol=0.02)
    assert 3e-6 < c["gdot_cutoff"] < 1.2e-5, c
    assert 0.3 < c["gdot_cutoff"] / c["D_k2"] < 1.2
