"""Gradient-based overshoot fits (jaxyield.fit): the differentiable peak against the
closed form, its gradients against central finite differences, the L-BFGS fit against the
closed form at the fitted parameter, and refusals."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield import fit
from jaxyield import fluidity as fl
from jaxyield.entries import fluidity as fe


def _params(gdot, log_tw, eta=0.05):
    return fl.FluidityParams(gdot=gdot, tw=jnp.exp(log_tw), eta=eta)


_peak = jax.jit(lambda g, lt, eta: fe.fluidity_peak(_params(g, lt, eta))[0])


def _closed_form_peak(gdot, tw, eta=0.05, strain0=None):
    """Newton on d Sigma / d strain of the closed-form homogeneous curve."""
    p = fl.FluidityParams(gdot=gdot, tw=tw, eta=eta)
    d1 = jax.grad(lambda x: fl.homogeneous_exact(p, x))
    d2 = jax.grad(d1)
    x = strain0
    if x is None:
        grid = np.linspace(0.0, 200.0, 200001)
        x = float(grid[np.argmax(np.asarray(fl.homogeneous_exact(p, jnp.asarray(grid))))])
    for _ in range(30):
        x = x - float(d1(x)) / float(d2(x))
    return float(fl.homogeneous_exact(p, jnp.float64(x))), x


@pytest.mark.parametrize("gdot, tw", [(1e-3, 1e6), (1e-5, 1e14), (1e-1, 3e4)])
def test_peak_is_the_closed_form_peak(gdot, tw):
    peak, strain, found = jax.jit(fe.fluidity_peak)(fl.FluidityParams(gdot=gdot, tw=tw))
    want, x = _closed_form_peak(gdot, tw)
    assert bool(found)
    assert abs(float(peak) - want) < 5e-9 * want, (float(peak), want)  # ODE rtol 1e-12
    assert abs(float(strain) - x) < 1e-5, (float(strain), x)


def test_peak_at_the_range_edges():
    """Old samples on a long loading ramp (sigma = G gdot t exactly: a zero error estimate,
    so an uncapped explicit step jumped past the peak and reported none at tw = 1e30,
    gdot = 1e-2), young ones (tw = 1e-3), and tau0 far from 1: found exactly where the
    closed form has an overshoot, at its peak (the max over a 1e-3 strain grid, whose
    own error is ~1e-8)."""
    g, tw, t0 = np.array([(1e-2, 1e30, 1.0), (1e-1, 1e20, 1.0), (1e-6, 1e30, 1e-3), (1.0, 1e30, 1e3),
                          (1e-3, 1e-3, 1.0), (1e-4, 1e12, 1e3)]).T
    f = jax.jit(jax.vmap(lambda a, b, c: fe.fluidity_peak(fl.FluidityParams(gdot=a, tw=b, tau0=c))))
    peak, _, found = (np.asarray(x) for x in f(jnp.asarray(g), jnp.asarray(tw), jnp.asarray(t0)))
    grid = jnp.linspace(0.0, 400.0, 400001)
    for i in range(g.size):
        p = fl.FluidityParams(gdot=g[i], tw=tw[i], tau0=t0[i])
        y = np.asarray(fl.homogeneous_exact(p, grid))
        k = int(np.argmax(y))
        has = 0 < k < y.size - 1 and y[k] - float(fl.steady_stress_exact(p)) > 1e-6 * y[k]
        assert bool(found[i]) == has, (g[i], tw[i], t0[i])
        if has:
            assert abs(peak[i] - y[k]) < 1e-7 * y[k], (g[i], tw[i], t0[i], peak[i], y[k])


def test_no_overshoot_is_flagged():
    """tw below the steady tau (1 + 1/gdot): the stress rises monotonically, no peak."""
    _, _, found = jax.jit(fe.fluidity_peak)(fl.FluidityParams(gdot=1e-2, tw=10.0))
    assert not bool(found)


_peak_jvp = jax.jit(lambda x, v: jax.jvp(lambda a: fe.fluidity_peak(_params(a[0], a[1], a[2]))[0], (x,), (v,))[1])


@pytest.mark.parametrize("arg", [1, 2])
def test_peak_gradients_against_finite_differences(arg):
    """d peak / d log tw and d peak / d eta by forward mode through the event solve (the
    event time's own derivative drops out at the peak) against central differences."""
    x = np.array([1e-3, np.log(1e7), 0.05])
    h = 1e-4 * (1.0 if arg == 1 else 0.05)
    e = np.eye(3)[arg]
    dpeak = float(_peak_jvp(jnp.asarray(x), jnp.asarray(e)))
    fd = (float(_peak(*(x + h * e))) - float(_peak(*(x - h * e)))) / (2 * h)
    assert abs(dpeak - fd) < 1e-5 * abs(fd), (dpeak, fd)


@pytest.mark.slow
def test_reverse_mode_through_forward_grad_and_vmap():
    """jax.grad of forward_grad(f) (what optax differentiates) against central differences,
    and grad of a vmapped sum equals vmap of grad."""
    q = fit.forward_grad(lambda lt, g: fe.fluidity_peak(_params(g, lt))[0])
    lt = jnp.log(jnp.array([1e6, 1e8, 1e10]))
    g = jnp.array([1e-3, 1e-2, 1e-4])
    grads = jax.jit(jax.vmap(jax.grad(q)))(lt, g)
    summed = jax.jit(jax.grad(lambda a: jnp.sum(jax.vmap(q)(a, g))))(lt)
    h = 1e-4
    fd = [(float(_peak(gg, a + h, 0.05)) - float(_peak(gg, a - h, 0.05))) / (2 * h) for a, gg in zip(lt, g)]
    np.testing.assert_allclose(np.asarray(grads), fd, rtol=1e-5)
    # the same solve compiled two ways (per member, a vmapped sum): round-off only
    np.testing.assert_allclose(np.asarray(summed), np.asarray(grads), rtol=1e-10)


@pytest.fixture(scope="module")
def row():
    return jy.fit_overshoot("fluidity", [1e-4, 1e-2], 5.0)


def test_fit_reaches_the_target_and_the_closed_form_agrees(row):
    assert row.converged.all() and row.iterations.max() <= 30
    assert np.all(np.abs(row.achieved - 5.0) <= 1e-6 * 5.0)
    for g, tw in zip(row.gdot, row.value):
        want, _ = _closed_form_peak(g, tw)
        assert abs(want - 5.0) < 2e-6 * 5.0, (g, tw, want)
    # at low gdot the peak is a function of gdot tw (the SI's scaling)
    assert abs(np.log(row.gdot[0] * row.value[0] / (row.gdot[1] * row.value[1]))) < 0.1


def test_fit_overshoot_quantity():
    r = jy.fit_overshoot("fluidity", 1e-3, 2.0, quantity="overshoot")
    assert r.converged.all()
    p = fl.FluidityParams(gdot=1e-3, tw=float(r.value[0]))
    want, _ = _closed_form_peak(1e-3, float(r.value[0]))
    assert abs(want - float(fl.steady_stress_exact(p)) - 2.0) < 1e-5


@pytest.mark.parametrize("kw, match", [
    (dict(target=0.5), "not reached"),            # below the steady stress
    (dict(target=1e4), "not reached"),            # above what tw <= 1e30 reaches
    (dict(target=5.0, quantity="height"), "quantity"),
    (dict(target=5.0, ltilde=0.1), "unknown parameter"),
    (dict(target=-1.0), "target"),
])
def test_fit_refusals(kw, match):
    with pytest.raises(ValueError, match=match):
        jy.fit_overshoot("fluidity", [1e-4, 1e-2], **kw)


def test_cli_fit_overshoot(capsys):
    assert cli.main(["fit", "overshoot", "--model", "fluidity", "--gdot", "1e-4,1e-2", "--target", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("model", "gdot", "quantity", "target", "parameter", "value", "achieved", "iterations", "wall_s"):
        assert k in out
    assert out["parameter"] == "tw" and out["converged"] == [True, True]
    assert cli.main(["fit", "overshoot", "--model", "fluidity", "--gdot", "1e-3", "--target", "0.5"]) == 2
    assert cli.main(["fit", "overshoot", "--model", "fluidity", "--gdot", "1e-3", "--target", "x"]) == 2
    assert "not reached" in capsys.readouterr().err
    assert cli.main(["fit", "overshoot", "--model", "nope", "--gdot", "1e-3", "--target", "5"]) == 2


@pytest.mark.parametrize("method", ["exact", pytest.param("ode", marks=pytest.mark.slow)])
def test_curve_fit_recovers_known_parameters(method):
    """A synthetic homogeneous curve of known tw, G, tau0 (200 points) from a route
    independent of the fit's: the closed form for the ODE fit, the model's own solve
    (rtol 1e-12) for the closed-form fit.  Recovered to 1e-5 without noise; with Gaussian
    noise (std 0.01, fixed keys) each within 3 of its reported standard deviations (from
    the Hessian of the loss), which are themselves about right (the noisy fit's spread
    over 3 keys is of that order)."""
    true = dict(gdot=1e-3, tw=3e6, G=1.2, tau0=0.8, eta=0.05)
    strain = 0.1 * np.arange(1, 201)
    p = fl.FluidityParams(**true)
    if method == "ode":
        clean = np.asarray(fl.homogeneous_exact(p, jnp.asarray(strain)))
    else:
        grid = jnp.asarray(np.concatenate([[0.0], strain]))
        clean = np.asarray(jy.solve_homogeneous(p, grid, rtol=1e-12, atol=1e-12).stress)[1:]
    r = fit.fit_curve(strain, clean, free=("tw", "G", "tau0"), gdot=1e-3, method=method)
    assert r.method == method and r.summary()["method"] == method
    assert r.converged and r.rms_residual < 1e-6  # one route (rtol 1e-12) against the other
    for k in ("tw", "G", "tau0"):
        assert abs(r.values[k] / true[k] - 1) < 1e-5, (k, r.values[k])
    for key in range(3):
        noisy = clean + 0.01 * np.random.default_rng(key).standard_normal(strain.size)
        r = fit.fit_curve(strain, noisy, free=("tw", "G", "tau0"), gdot=1e-3, method=method)
        assert r.converged and abs(r.rms_residual - 0.01) < 0.002
        for k in ("tw", "G", "tau0"):
            assert abs(r.values[k] - true[k]) < 3 * r.std[k], (key, k, r.values[k], r.std[k])
        assert 0.0005 < r.rel_std["tw"] < 0.02 and r.rel_std["G"] < 1e-3


@pytest.mark.slow
def test_ode_curve_is_the_closed_form_with_its_derivatives():
    """The two curves a fluidity fit can use: values and forward-mode derivatives in every
    parameter (what the fit's gradient and Hessian take) agree to the ODE's tolerance."""
    v = dict(gdot=1e-3, tw=3e6, G=1.2, tau0=0.8, eta=0.05)
    strain = jnp.linspace(0.05, 20.0, 50)
    names = tuple(v)

    def both(x):
        vals = dict(zip(names, x))
        return fe.curve_ode(vals, strain)[0], fe.curve_exact(vals, strain)[0]

    x = jnp.asarray([v[k] for k in names])
    ode, exact = both(x)
    np.testing.assert_allclose(np.asarray(ode), np.asarray(exact), rtol=1e-9)
    j_ode, j_exact = jax.jacfwd(both)(x)
    scale = np.max(np.abs(np.asarray(j_exact)), axis=0)
    assert np.all(np.abs(np.asarray(j_ode - j_exact)) <= 1e-7 * scale), np.max(np.abs(np.asarray(j_ode - j_exact)) / scale)


def test_curve_fit_refusals():
    s = np.linspace(0.1, 5, 20)
    with pytest.raises(ValueError, match="unknown"):
        fit.fit_curve(s, s, free=("tw", "ltilde"), gdot=1e-3)
    with pytest.raises(ValueError, match="gdot must be given"):
        fit.fit_curve(s, s, free=("tw",))
    with pytest.raises(ValueError, match="method must be one of"):
        fit.fit_curve(s, s, free=("tw",), gdot=1e-3, method="rk4")
    with pytest.raises(ValueError, match="method applies to models with curve methods only"):
        fit.fit_curve(s, s, model="epm", free=("ltilde",), gdot=1e-3, method="ode")
    with pytest.raises(ValueError, match="more data points"):
        fit.fit_curve(s[:2], s[:2], free=("tw", "G"), gdot=1e-3)
    assert cli.main(["fit", "curve", "--model", "fluidity", "--data", "/nonexistent.csv", "--free", "tw",
                     "--gdot", "1e-3"]) == 2


def _fit_curve_args(tmp_path):
    """CLI arguments of a tw fit to a closed-form curve, written as a CSV into tmp_path."""
    strain = 0.1 * np.arange(1, 101)
    stress = np.asarray(fl.homogeneous_exact(fl.FluidityParams(gdot=1e-3, tw=1e6), jnp.asarray(strain)))
    data = tmp_path / "c.csv"
    np.savetxt(data, np.column_stack([strain, stress]), delimiter=",", header="strain,stress", comments="")
    return ["fit", "curve", "--model", "fluidity", "--data", str(data), "--free", "tw", "--gdot", "1e-3", "--no-cache"]


def test_cli_fit_curve_fluidity_methods(tmp_path, capsys):
    """fit curve --model fluidity on a closed-form CSV: the default method (exact) recovers
    tw and says so; an unknown method is refused with exit 2."""
    base = _fit_curve_args(tmp_path)
    assert cli.main(base + ["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "exact" and out["converged"] and abs(out["values"]["tw"] / 1e6 - 1) < 1e-8
    assert cli.main(base + ["--method", "rk4"]) == 2
    assert "method must be one of exact, ode" in capsys.readouterr().err


@pytest.mark.slow  # 13 s of compiling the ODE route's fit (its accuracy: test_curve_fit_recovers_known_parameters[ode])
def test_cli_fit_curve_by_the_ode(tmp_path, capsys):
    """fit curve --method ode on the closed-form CSV recovers tw and says it used the ODE."""
    assert cli.main(_fit_curve_args(tmp_path) + ["--method", "ode", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "ode" and out["converged"] and abs(out["values"]["tw"] / 1e6 - 1) < 1e-6


STRAIN100 = 0.1 * np.arange(1, 101)  # the grid of _fit_curve_args: the fits below share its compiled tw fit


def _closed_form(strain=STRAIN100, **kw):
    p = fl.FluidityParams(**dict(dict(gdot=1e-3, tw=1e6), **kw))
    return np.asarray(fl.homogeneous_exact(p, jnp.asarray(strain)))


def test_uncertainties_are_refused_where_the_hessian_is_not_positive_definite():
    """The std rule on hand-made Hessians: positive definite gives s2 H^-1; indefinite,
    singular and non-finite give no std and say why; a parameter on its bound has none and
    the others come from their own block; a correlation beyond 0.999 is named."""
    from jaxyield.fit.curve import _uncertainties

    free, vals, bounds = ("a", "b"), dict(a=1.0, b=2.0), dict(a=(1e-3, 1e3), b=(1e-3, 1e3))
    mid = np.array([0.5, 0.5])
    H = np.array([[4.0, 1.0], [1.0, 2.0]])
    sd, corr, w = _uncertainties(H, 0.5, mid, free, vals, bounds)
    cov = 0.5 * np.linalg.inv(H)
    np.testing.assert_allclose(sd, np.sqrt(np.diag(cov)), rtol=1e-14)
    np.testing.assert_allclose(corr[0, 1], cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]), rtol=1e-14)
    assert w == []
    for bad in (np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[1.0, 1.0], [1.0, 1.0]]),
                np.array([[1.0, np.nan], [np.nan, 1.0]]), -np.eye(2)):
        sd, corr, w = _uncertainties(bad, 0.5, mid, free, vals, bounds)
        assert np.all(np.isnan(sd)) and corr is None and len(w) == 1 and "not positive definite" in w[0]
    sd, corr, w = _uncertainties(H, 0.5, np.array([0.5, 1 - 1e-4]), free, vals, bounds)
    assert np.isnan(sd[1]) and sd[0] == pytest.approx(np.sqrt(0.5 / 4.0), rel=1e-14)
    assert len(w) == 1 and "b = 2 is on its upper bound (1000)" in w[0]
    sd, corr, w = _uncertainties(np.diag([4.0, 0.1]), 0.5, mid, free, vals, bounds)
    assert sd[1] == pytest.approx(np.sqrt(5.0)) and len(w) == 1 and "b is barely determined" in w[0]
    near = np.array([[1.0, -0.99999], [-0.99999, 1.0]])
    sd, corr, w = _uncertainties(near, 1e-8, mid, free, vals, bounds)
    assert np.all(np.isfinite(sd)) and len(w) == 1 and "correlated at" in w[0]


def test_noise_level_from_second_differences_and_replicates():
    """The noise estimates against the known sigma = 0.02 over 64 fixed keys: the mean of
    each estimate within 4 standard errors of sigma (+1% for the median's small-sample bias
    and the curve's own curvature, which the closed form's 0.1 strain spacing leaves at
    about 1e-3 of a second difference)."""
    from jaxyield.fit.curve import _noise_level

    clean = _closed_form()
    one, rep = [], []
    for key in range(64):
        z = np.random.default_rng(key).standard_normal((4, clean.size))
        n1, src1 = _noise_level(STRAIN100, (clean + 0.02 * z[0])[None])
        n4, src4 = _noise_level(STRAIN100, clean + 0.02 * z)
        one.append(n1), rep.append(n4)
    assert src1 == "second differences" and src4 == "replicates"
    for est in (np.asarray(one), np.asarray(rep)):
        se = est.std(ddof=1) / np.sqrt(est.size)
        assert abs(est.mean() - 0.02) < 4 * se + 2e-4, (est.mean(), se)


def test_fit_warnings_bound_misfit_and_a_clean_fit():
    """A curve 1e8 times too soft drives G to its lower bound 1e-6 (the loss is convex in
    log G on the way: warned, no std); a curve with a bump the model cannot make is far
    above its noise level (warned); the closed form with Gaussian noise gives no warning,
    and its noise estimate is about the noise's."""
    clean = _closed_form()
    r = fit.fit_curve(STRAIN100, 1e-8 * clean, free=("G",), gdot=1e-3, tw=1e6)
    assert r.std["G"] is None and any("G = 1e-06 is on its lower bound" in w for w in r.warnings), r.warnings
    assert r.converged and not r.ok and r.summary()["std"]["G"] is None
    bump = clean + 0.05 * np.exp(-((STRAIN100 - 6.0) / 0.5) ** 2)
    r = fit.fit_curve(STRAIN100, bump, free=("tw",), gdot=1e-3)
    assert r.converged and any("misses the data's shape" in w for w in r.warnings), r.warnings
    noisy = clean + 0.01 * np.random.default_rng(5).standard_normal(clean.size)
    r = fit.fit_curve(STRAIN100, noisy, free=("tw",), gdot=1e-3)
    assert r.ok and r.warnings == [] and r.noise_source == "second differences"
    assert 0.006 < r.noise < 0.014 and abs(r.values["tw"] / 1e6 - 1) < 3 * r.rel_std["tw"]
    s = r.summary()
    assert s["warnings"] == [] and s["ok"] and "optimiser's criterion" in s["converged_means"]
    r = fit.fit_curve(STRAIN100[[10, 40, 70]], clean[[10, 40, 70]], free=("tw",), gdot=1e-3)
    assert r.noise is None and any("too few to estimate their noise" in w for w in r.warnings), r.warnings


def test_replicates_fit_as_their_mean():
    """Least squares over R replicates at common strains has the minimiser of the fit to
    their mean; the replicates' scatter is the noise level."""
    clean = _closed_form()
    reps = clean + 0.01 * np.random.default_rng(11).standard_normal((4, clean.size))
    r4 = fit.fit_curve(STRAIN100, reps, free=("tw",), gdot=1e-3)
    r1 = fit.fit_curve(STRAIN100, reps.mean(axis=0), free=("tw",), gdot=1e-3)
    assert r4.noise_source == "replicates" and r4.summary()["n_replicates"] == 4
    assert abs(r4.values["tw"] / r1.values["tw"] - 1) < 1e-7
    assert 0.008 < r4.noise < 0.012


def test_cli_fit_curve_exits_1_on_warnings(tmp_path, capsys):
    """A fit with warnings: the JSON lists them with std null, stderr names them, exit 1;
    --accept-warnings exits 0."""
    data = tmp_path / "soft.csv"
    np.savetxt(data, np.column_stack([STRAIN100, 1e-8 * _closed_form()]), delimiter=",")
    args = ["fit", "curve", "--model", "fluidity", "--data", str(data), "--free", "G", "--gdot", "1e-3",
            "--fixed", "tw=1e6", "--no-cache", "--json"]
    assert cli.main(args) == 1
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["std"]["G"] is None and out["warnings"] and not out["ok"] and out["converged"]
    assert "warning: G = 1e-06 is on its lower bound" in cap.err and "--accept-warnings" in cap.err
    assert cli.main(args + ["--accept-warnings"]) == 0


def _three_rates():
    """Curves at gdot 1e-3, 1e-2, 1e-1 of samples aged 1e6, 1e5, 1e4 (G = 1.2 shared),
    100 points each, noise 0.01 (fixed keys)."""
    out = []
    for i, (g, tw) in enumerate([(1e-3, 1e6), (1e-2, 1e5), (1e-1, 1e4)]):
        y = _closed_form(gdot=g, tw=tw, G=1.2)
        out.append(dict(strain=STRAIN100, stress=y + 0.01 * np.random.default_rng(20 + i).standard_normal(y.size),
                        gdot=g))
    return out


def test_joint_fit_of_curves_at_three_rates():
    """With G known, the joint fit separates into one fit a curve: the per-curve t_w equal
    the single fits' (1e-6), their std too once s^2 is pooled (1e-4).  With G shared and free, every value lies within 3 sigma of
    the truth, and G's sigma is the single fits' over about sqrt(3) (within 25%: three
    curves' worth of data, each about as informative)."""
    curves = _three_rates()
    j = jy.fit_curves(curves, free=("tw",), per_curve=("tw",))
    s2_joint = sum(100 * r**2 for r in j.rms_residual) / (300 - 3)
    for i, c in enumerate(curves):
        s = fit.fit_curve(c["strain"], c["stress"], free=("tw",), gdot=c["gdot"])
        assert abs(j.per_curve[i]["tw"] / s.values["tw"] - 1) < 1e-6, (i, j.per_curve[i], s.values)
        # the same Hessian block; only s^2 is pooled over the three curves
        ratio = np.sqrt(s2_joint / (100 * s.rms_residual**2 / 99))
        assert abs(j.std[f"tw[{i}]"] / s.std["tw"] / ratio - 1) < 1e-4, (i, j.std, s.std)
    j = jy.fit_curves(curves, free=("tw", "G"), per_curve=("tw",))
    assert j.ok, j.warnings
    assert abs(j.values["G"] - 1.2) < 3 * j.std["G"]
    for i, tw in enumerate([1e6, 1e5, 1e4]):
        assert abs(j.per_curve[i]["tw"] - tw) < 3 * j.std[f"tw[{i}]"], (i, j.per_curve[i])
    singles = [fit.fit_curve(c["strain"], c["stress"], free=("tw", "G"), gdot=c["gdot"]).std["G"] for c in curves]
    assert abs(j.std["G"] * np.sqrt(3) / np.mean(singles) - 1) < 0.25, (j.std["G"], singles)
    s = j.summary()
    assert s["n_curves"] == 3 and s["per_curve_free"] == ["tw"] and s["names"] == ["G", "tw[0]", "tw[1]", "tw[2]"]


def test_joint_fit_refusals():
    curves = _three_rates()
    for kw, match in [(dict(curves=[]), "non-empty list"),
                      (dict(curves=curves, free=("tw",), per_curve=("G",)), "per_curve must name free"),
                      (dict(curves=[dict(strain=STRAIN100, stress=STRAIN100)], free=("tw",)), "needs gdot"),
                      (dict(curves=curves, free=("tw",), per_curve=("tw",), init=dict(tw=[1e5, 1e6])),
                       "one value a curve"),
                      (dict(curves=[dict(curves[0], tw=1e6)], free=("tw",)), "is free"),
                      (dict(curves=[dict(stress=STRAIN100, gdot=1e-3)], free=("tw",)), "must give strain and stress")]:
        with pytest.raises(ValueError, match=match):
            jy.fit_curves(**kw)


def test_cli_joint_fit_of_several_files(tmp_path, capsys):
    """fit curve --data A,B,C --per-curve tw --gdot g1,g2,g3: the joint fit of the API (the
    same values), JSON with every curve's own t_w; refusals exit 2 in one line."""
    curves = _three_rates()
    paths = []
    for i, c in enumerate(curves):
        paths.append(str(tmp_path / f"c{i}.csv"))
        np.savetxt(paths[-1], np.column_stack([c["strain"], c["stress"]]), delimiter=",")
    base = ["fit", "curve", "--model", "fluidity", "--data", ",".join(paths), "--free", "tw,G", "--per-curve", "tw",
            "--no-cache"]
    assert cli.main(base + ["--gdot", "1e-3,1e-2,1e-1", "--json", "--plot", str(tmp_path / "j.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    j = jy.fit_curves(curves, free=("tw", "G"), per_curve=("tw",))
    assert out["n_curves"] == 3 and out["ok"] and abs(out["values"]["G"] / j.values["G"] - 1) < 1e-9
    assert [c["tw"] for c in out["per_curve"]] == pytest.approx([c["tw"] for c in j.per_curve], rel=1e-9)
    for bad in (["--gdot", "1e-3,1e-2"], ["--gdot", "1e-3,1e-2,1e-1", "--posterior"], []):
        assert cli.main(base + bad) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("jaxyield: error:") and len(err.splitlines()) == 1, err
