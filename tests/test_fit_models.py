"""Overshoot fits of the EPM (ltilde, master equation) and SGR (tw, alpha, x0, renewal
curve): the differentiable first peak, SGR's steady stress against closed forms, forward-
mode gradients against central differences, fits checked by an independent evaluation at
the fitted value, and refusals."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli, fit, sgr
from jaxyield.entries import epm as epm_entry
from jaxyield.entries import sgr as sgr_entry
from jaxyield._epm_master import master_equation_curve
from jaxyield._runtime import x64
from jaxyield.observables import first_peak


def test_first_peak_of_a_sampled_parabola_and_of_a_rising_curve():
    """A parabola's vertex is found exactly from any grid (the refinement is exact for it),
    the first of two maxima is taken, and a monotone curve reports found False."""
    u = np.linspace(0.0, 3.0, 301)
    s = 2.0 - (u - 1.2345) ** 2 + 3.0 * np.exp(-((u - 2.5) / 0.1) ** 2)  # a second, higher peak
    peak, at, found = first_peak(u, s)
    assert found and abs(at - 1.2345) < 1e-6 and abs(peak - 2.0) < 1e-9
    assert not first_peak(u, u)[2]


@pytest.mark.parametrize("g", [1e-2, 1.0])
def test_athermal_steady_stress_against_a_quadrature(g):
    """x = 0: a reborn element lives for strain T = sqrt(2E) + Exp(g) (E ~ Exp(1)), so
    sigma = <T^2>/(2<T>): a sum over a fine grid in sqrt(2E), independent of the closed form."""
    s = np.linspace(0, 12, 400001)
    w = s * np.exp(-s**2 / 2) * (s[1] - s[0])
    ET, ET2 = (w * s).sum() + g, (w * (s**2 + 2 * s * g + 2 * g * g)).sum()
    with x64():
        got = float(sgr.steady_stress(sgr.sgr_params(g, 3.0, protocol="quench")))
    assert abs(got - (ET2 / (2 * ET) + 0.05 * g)) < 1e-8


def test_thermal_steady_stress_against_the_renewal_curve_and_the_athermal_limit():
    """x = 0.3: the renewal-reward quadrature against the renewal curve's long-strain end
    (independent schemes; measured 6e-5 apart at gdot = 1e-2), and x -> 0 against x = 0."""
    with x64():
        p = sgr.sgr_params(1e-2, 1e6, protocol="age", x=0.3)
        end = float(sgr.homogeneous_curves(p, jnp.asarray(0.01 * np.arange(1201))).stress[-1])
        ss = float(sgr.steady_stress(p))
        cold = float(sgr.steady_stress(sgr.sgr_params(1e-2, 1e6, protocol="age", x=1e-3)))
        zero = float(sgr.steady_stress(sgr.sgr_params(1e-2, 3.0, protocol="quench")))
    assert abs(ss - end) < 3e-4 * end
    assert abs(cold - zero) < 5e-4 * zero and 0.02 < (zero - ss) / zero < 0.1


def test_athermal_renewal_curve_is_smooth_and_converged():
    """Cells of uniform E make the x = 0 curve smooth: one interior local maximum (a
    staircase survival gave hundreds), the first peak the same on grids 0.01 and 0.0025."""
    with x64():
        p = sgr.sgr_params(1e-3, 1.1, protocol="quench")
        peaks = []
        for du in (0.01, 0.0025):
            u = du * np.arange(int(round(6.0 / du)) + 1)
            s = np.asarray(sgr.homogeneous_curves(p, jnp.asarray(u)).stress)
            d = np.diff(s)
            assert ((d[:-1] > 0) & (d[1:] <= 0)).sum() == 1
            peaks.append(first_peak(u, s)[0])
    assert abs(peaks[0] - peaks[1]) < 1e-4 * peaks[1]


def _fd_check(spec, g, theta, over):
    fx = spec.check_fixed({})
    q = lambda th: spec.quantity(jnp.float64(g), th, jnp.float64(over), fx)[0]
    with x64():
        _, d = jax.jvp(q, (jnp.float64(theta),), (jnp.float64(1.0),))
        h = 1e-4
        fd = (float(q(jnp.float64(theta + h))) - float(q(jnp.float64(theta - h)))) / (2 * h)
    return float(d), fd


def test_epm_peak_gradient_against_central_differences():
    d, fd = _fd_check(jy.get_model("epm").overshoot_fit, 1e-3, -np.log(0.1), 1.0)
    assert d > 0 and abs(d - fd) < 1e-5 * abs(fd)


@pytest.mark.slow
@pytest.mark.parametrize("protocol, theta", [("quench", -np.log(0.5)), ("cool", -np.log(1e-2)), ("age", np.log(1e6))])
def test_sgr_peak_gradients_against_central_differences(protocol, theta):
    d, fd = _fd_check(jy.get_model("sgr").variant(protocol).overshoot_fit, 1e-2, theta, 1.0)
    assert d > 0 and abs(d - fd) < 1e-5 * abs(fd)


def _epm_peak_fine(gdot, ltilde):
    """The first peak of a master-equation curve on a 4x finer grid (n_per_lc = 4000)."""
    with x64():
        u, s = master_equation_curve(gdot, ltilde, epm_entry.FIT_STRAIN, n_per_lc=4000)
        return float(first_peak(u, s)[0])


@pytest.mark.slow  # 25-35 s of compiling; the EPM peak's gradient is checked in the default suite
def test_epm_fit_through_the_cli(capsys):
    """ltilde giving peak 1.2 at two rates (the CLI's JSON): met to 1e-6 in <= 30
    iterations; the peak at the fitted ltilde on a 4x finer grid within the master
    equation's O(h^2); a faster rate needs less annealing; refusals exit 2."""
    assert cli.main(["fit", "overshoot", "--model", "epm", "--gdot", "1e-3,1e-1", "--target", "1.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "epm" and out["parameter"] == "ltilde" and out["converged"] == [True, True]
    assert max(out["iterations"]) <= 30
    for g, lt, a in zip(out["gdot"], out["value"], out["achieved"]):
        assert abs(a - 1.2) <= 1e-6 * 1.2
        assert abs(_epm_peak_fine(g, lt) - 1.2) < 2e-5
    assert out["value"][1] > out["value"][0]
    for args, match in ((["--target", "2.0"], "not reached"),     # above what ltilde >= 5e-3 reaches
                        (["--target", "1.2", "--G", "2"], "unknown parameter"),
                        (["--target", "1.2", "--protocol", "age"], "protocol")):
        assert cli.main(["fit", "overshoot", "--model", "epm", "--gdot", "1e-3"] + args) == 2
        assert match in capsys.readouterr().err
    for args, match in ((["--protocol", "heat"], "protocol"), (["--protocol", "quench", "--x", "0.3"], "unknown"),
                        (["--protocol", "cool", "--x0", "0.5"], "x0")):  # refused before any compilation
        assert cli.main(["fit", "overshoot", "--model", "sgr", "--gdot", "1e-2", "--target", "1.0"] + args) == 2
        assert match in capsys.readouterr().err


@pytest.mark.slow
def test_sgr_quench_fit_against_the_renewal_curve(capsys):
    """x0 giving overshoot 1.0 at gdot = 1e-2: met to 1e-6; the renewal curve at the fitted
    x0 on a 4x finer grid, minus the closed-form steady stress, within 5e-4; CLI JSON."""
    assert cli.main(["fit", "overshoot", "--model", "sgr", "--protocol", "quench", "--gdot", "1e-2",
                     "--target", "1.0", "--quantity", "overshoot", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "sgr" and out["protocol"] == "quench" and out["parameter"] == "x0"
    assert out["converged"] and abs(out["achieved"] - 1.0) <= 1e-6 and out["iterations"] <= 30
    with x64():
        p = sgr.sgr_params(1e-2, out["value"], protocol="quench")
        u = 0.0025 * np.arange(int(round(sgr_entry.FIT_STRAIN["quench"] / 0.0025)) + 1)
        peak = first_peak(u, np.asarray(sgr.homogeneous_curves(p, jnp.asarray(u)).stress))[0]
        over = peak - float(sgr.steady_stress(p))
    assert abs(over - 1.0) < 5e-4


@pytest.mark.slow
@pytest.mark.parametrize("protocol, target, quantity", [("cool", 1.5, "peak"), ("age", 1.0, "overshoot")])
def test_sgr_cool_and_age_fits(protocol, target, quantity):
    """A row of two rates for cooling (alpha) and ageing (tw), each checked on a finer grid."""
    r = jy.fit_overshoot("sgr", [1e-3, 1e-1], target, quantity=quantity, protocol=protocol)
    assert r.converged.all() and r.iterations.max() <= 30
    assert np.all(np.abs(r.achieved - target) <= 1e-6 * target)
    name = sgr.ANNEALING[protocol]
    for g, v in zip(r.gdot, r.value):
        with x64():
            p = sgr.sgr_params(g, v, protocol=protocol)
            u = 0.0025 * np.arange(int(round(sgr_entry.FIT_STRAIN[protocol] / 0.0025)) + 1)
            q = first_peak(u, np.asarray(sgr.homogeneous_curves(p, jnp.asarray(u)).stress))[0]
            q -= float(sgr.steady_stress(p)) if quantity == "overshoot" else 0.0
        assert abs(q - target) < 3e-3 * target, (name, g, v, q)


def _epm_data(noise, key=0):
    """200 points of a master-equation curve on a 4x finer grid than the fits' (an
    independent discretisation), gdot = 1e-3, ltilde = 0.12, with additive noise."""
    with x64():
        u, s = master_equation_curve(1e-3, 0.12, 4.0, eta=0.05, tau0=1.0, n_per_lc=4000)
    strain = np.linspace(0.02, 4.0, 200)
    clean = np.interp(strain, np.asarray(u), np.asarray(s))
    return strain, clean + noise * np.random.default_rng(key).standard_normal(strain.size)


@pytest.mark.slow  # 21 s of its own compiles; the fluidity curve fits stay in the 10-minute suite
def test_epm_curve_fit_recovers_ltilde():
    """Without noise ltilde to the grids' O(h^2) (measured 2e-5 relative); with noise 0.005
    within 3 of its reported standard deviations, and the residual at the noise level."""
    r = fit.fit_curve(*_epm_data(0.0), model="epm", free=("ltilde",), gdot=1e-3)
    assert r.converged and abs(r.values["ltilde"] / 0.12 - 1) < 1e-4 and r.rms_residual < 1e-5
    for key in range(2):
        r = fit.fit_curve(*_epm_data(0.005, key), model="epm", free=("ltilde",), gdot=1e-3)
        assert r.converged and abs(r.rms_residual - 0.005) < 0.001
        assert abs(r.values["ltilde"] - 0.12) < 3 * r.std["ltilde"] and r.rel_std["ltilde"] < 0.01


@pytest.mark.slow
def test_epm_curve_fit_two_parameters():
    r = fit.fit_curve(*_epm_data(0.005), model="epm", free=("ltilde", "tau0"), gdot=1e-3)
    assert r.converged
    for k, v in (("ltilde", 0.12), ("tau0", 1.0)):
        assert abs(r.values[k] - v) < 3 * r.std[k], (k, r.values[k], r.std[k])


def _sgr_age_data(noise, key=0):
    """SGR ageing (tw = 1e5, x = 0.3, gdot = 1e-2) from the cohort form (steps in time: an
    independent discretisation of the renewal curve the fit uses), 200 points to strain 4."""
    with x64():
        p = sgr.sgr_params(1e-2, 1e5, protocol="age")
        du = 0.005
        L = int(round(4.0 / du)) + 1
        s = np.asarray(jax.jit(lambda q: sgr.cohort_curve(q, L, du, n_cells=512))(p)) + 0.05 * 1e-2
    strain = np.linspace(0.02, 4.0, 200)
    return strain, np.interp(strain, du * np.arange(L), s) + noise * np.random.default_rng(key).standard_normal(200)


@pytest.mark.slow
def test_sgr_age_curve_fit_recovers_tw_and_x():
    """Two free parameters (tw, x) from noisy data (0.005) of an independent discretisation:
    each within 3 of its reported standard deviations, the residual at the noise level."""
    r = fit.fit_curve(*_sgr_age_data(0.005), model="sgr", protocol="age", free=("tw", "x"), gdot=1e-2)
    assert r.converged and abs(r.rms_residual - 0.005) < 0.001 and r.protocol == "age"
    for k, v in (("tw", 1e5), ("x", 0.3)):
        assert abs(r.values[k] - v) < 3 * r.std[k] and r.rel_std[k] < 0.05, (k, r.values[k], r.std[k])
    assert r.summary()["protocol"] == "age"


def test_sgr_curve_fit_refusals(tmp_path):
    data = tmp_path / "d.csv"
    data.write_text("strain,stress\n0.1,0.1\n0.2,0.2\n0.3,0.29\n")
    base = ["fit", "curve", "--data", str(data), "--gdot", "1e-2"]
    for bad in (["--model", "epm", "--protocol", "age", "--free", "ltilde"],
                ["--model", "sgr", "--protocol", "age", "--free", "x0"],
                ["--model", "sgr", "--protocol", "bogus", "--free", "x0"],
                ["--model", "sgr", "--free", "tw"]):   # quench (the default) has no tw
        assert cli.main(base + bad) == 2
