"""A model written only here, registered with one call, runs through every generic layer.

The model is a thixotropic Maxwell fluid: a Maxwell element whose relaxation time
tau0 (1 + lam e^-gamma) carries a structure lam that shear breaks down (lam0 at the start:
the annealing).  Its homogeneous start-up curve,

    d sigma / d gamma = G - sigma / (gdot tau0 (1 + lam0 e^-gamma)),   Sigma = sigma + eta gdot,

overshoots once lam0 is large, and settles at Sigma_ss = G gdot tau0 + eta gdot (the
structure gone).  Its "banded" variant is N independent streamlines whose lam0 scatter by
10% (a key per seed); B is their stress's relative spread.

The package is not touched: ``jy.run``, ``jy.phase_diagram`` (a store, then a resume),
the CLI's ``run``, ``phase-diagram`` and ``plot``, and ``fit overshoot`` all reach it
through the registry, and their numbers are checked against the closed forms (lam0 = 0 is
the plain Maxwell curve) and an independent fine-step integration.
"""

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield.models import Option

SUBSTEPS = 4  # RK4 substeps between saves


class MaxwellParams(eqx.Module):
    gdot: jax.Array
    lam0: jax.Array
    eta: jax.Array
    G: jax.Array = 1.0
    tau0: jax.Array = 1.0


def maxwell_params(gdot, lam0, eta=0.05):
    """Validated parameters (ValueError naming the bad one)."""
    for name, v, positive in (("gdot", gdot, True), ("lam0", lam0, False), ("eta", eta, False)):
        v = float(v)
        if not math.isfinite(v) or v < 0 or (positive and v == 0):
            raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'} (got {v!r})")
    f = lambda v: jnp.asarray(float(v), jnp.float64)
    return MaxwellParams(gdot=f(gdot), lam0=f(lam0), eta=f(eta), G=f(1.0), tau0=f(1.0))


def _sigma(p, lam0, strain):
    """Elastic stress at the strains (RK4 in strain, SUBSTEPS between saves)."""
    rate = lambda g, s: p.G - s / (p.gdot * p.tau0 * (1.0 + lam0 * jnp.exp(-g)))

    def save(s, pair):
        g0, g1 = pair
        h = (g1 - g0) / SUBSTEPS

        def sub(i, s):
            g = g0 + i * h
            k1 = rate(g, s)
            k2 = rate(g + h / 2, s + h / 2 * k1)
            k3 = rate(g + h / 2, s + h / 2 * k2)
            k4 = rate(g + h, s + h * k3)
            return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        s = jax.lax.fori_loop(0, SUBSTEPS, sub, s)
        return s, s

    _, rest = jax.lax.scan(save, jnp.zeros_like(lam0), (strain[:-1], strain[1:]))
    return jnp.concatenate([jnp.zeros_like(lam0)[None], rest])


def homogeneous_curve(p, strain):
    stress = _sigma(p, p.lam0, strain) + p.eta * p.gdot
    return jy.Curves(strain, stress, jnp.zeros_like(stress), jnp.int64(strain.shape[0]), jnp.int32(0))


def solve(p, key, strain, *, method="rk4", streamlines=8, homogeneous=False):
    lam = p.lam0 * (1.0 + 0.1 * jax.random.normal(key, (streamlines,)))
    sig = jax.vmap(lambda l: _sigma(p, l, strain))(lam)
    stress = jnp.mean(sig, 0) + p.eta * p.gdot
    banding = jnp.std(sig, 0) / jnp.maximum(jnp.mean(sig, 0), 1e-300)
    return jy.Curves(strain, stress, banding, jnp.int64(strain.shape[0]), jnp.int32(0))


def steady(p):
    return float(p.G * p.gdot * p.tau0 + p.eta * p.gdot)


def _peak_quantity(gdot, theta, over, fixed):
    """(peak - over * steady stress, found) of the homogeneous curve at lam0 = e^theta."""
    p = MaxwellParams(gdot=gdot, lam0=jnp.exp(theta), eta=fixed["eta"], G=jnp.float64(1.0),
                      tau0=jnp.float64(1.0))
    strain = 0.01 * jnp.arange(1201, dtype=jnp.float64)
    sig = homogeneous_curve(p, strain).stress
    return jy.fit.peak_quantity(strain, sig, p.G * p.gdot * p.tau0 + p.eta * p.gdot, over)


MAXWELL = jy.Model(
    name="maxwell", description="thixotropic Maxwell fluid (written in a test)",
    annealing="lam0", annealing_help="initial structure (>= 0)",
    params=maxwell_params, solve=solve, solve_homogeneous=homogeneous_curve,
    methods=("rk4",), homogeneous_methods=("curve",), deterministic=("curve",),
    banding=lambda profile, mean: jnp.std(profile) / mean, banding_name="stress_spread",
    banding_definition="B = std_n(sigma_n)/mean_n(sigma_n)",
    default_strain_max=lambda p: 12.0, dstrain=0.01, streamlines={"rk4": 8}, tail=0.2,
    options=(Option("eta", "solvent viscosity [G tau0] (>= 0), default 0.05"),),
    steady=steady,
    overshoot_fit=jy.OvershootFit(parameter="lam0", to=np.log, back=np.exp, lo=math.log(1.0),
                                  hi=math.log(1e4), quantity=_peak_quantity,
                                  fixed=dict(eta=(0.05, 0.0, 1e6, False))),
)


@pytest.fixture(scope="module", autouse=True)
def registered():
    jy.register(MAXWELL)
    yield
    jy.models.unregister("maxwell")


def _maxwell_exact(gdot, strain, eta=0.05):
    """lam0 = 0: the plain Maxwell start-up, Sigma = G gdot tau0 (1 - e^(-gamma/(gdot tau0))) + eta gdot."""
    return gdot * (1.0 - np.exp(-strain / gdot)) + eta * gdot


def _fine(gdot, lam0, strain_max, eta=0.05, h=1e-4):
    """Independent reference: explicit midpoint in numpy on a 1e-4 strain grid."""
    g = np.arange(0.0, strain_max + h / 2, h)
    s = np.zeros_like(g)
    rate = lambda gg, ss: 1.0 - ss / (gdot * (1.0 + lam0 * np.exp(-gg)))
    for i in range(g.size - 1):
        mid = s[i] + h / 2 * rate(g[i], s[i])
        s[i + 1] = s[i] + h * rate(g[i] + h / 2, mid)
    return g, s + eta * gdot


def test_registered_with_its_parent_names():
    assert "maxwell" in jy.model_names()
    assert jy.get_model("maxwell") is MAXWELL
    assert MAXWELL.physical == ("eta",)  # read off the params signature


def test_run_homogeneous_against_closed_form_and_fine_integration():
    r = jy.run("maxwell", 0.5, 0.0, homogeneous=True)
    assert r.model == "maxwell" and r.config["method"] == "curve"
    np.testing.assert_allclose(r.stress[0], _maxwell_exact(0.5, r.strain), rtol=1e-8)
    assert r.summary()["steady_stress"] == pytest.approx(0.5 + 0.05 * 0.5, rel=1e-12)  # the exact steady
    r = jy.run("maxwell", 0.5, 30.0, homogeneous=True, strain_max=6.0)
    g, ref = _fine(0.5, 30.0, 6.0)
    np.testing.assert_allclose(r.stress[0], np.interp(r.strain, g, ref), rtol=1e-6)
    s = r.summary()
    assert s["overshoot"] > 0.5 and s["peak_stress"] == pytest.approx(ref.max(), rel=1e-4)


def test_run_banded_seeds_and_refusals():
    r = jy.run("maxwell", 0.5, 30.0, seeds=3, seed=2, strain_max=6.0)
    assert r.stress.shape[0] == 3 and r.config["streamlines"] == 8 and r.banding_measure == "stress_spread"
    assert not np.allclose(r.stress[0], r.stress[1])  # a key per seed
    # the seeds scatter lam0 by 10%: their peaks spread about the homogeneous one
    hom = jy.run("maxwell", 0.5, 30.0, homogeneous=True, strain_max=6.0).summary()["peak_stress"]
    assert abs(np.mean(r.observables()["peak_stress"]) - hom) < 0.05 * hom
    with pytest.raises(ValueError, match="method must be one of rk4"):
        jy.run("maxwell", 0.5, 30.0, method="fast")
    with pytest.raises(ValueError, match="seeds"):
        jy.run("maxwell", 0.5, 30.0, homogeneous=True, seeds=2)  # a deterministic curve
    with pytest.raises(ValueError, match="gdot"):
        jy.run("maxwell", -1.0, 30.0)


def test_phase_diagram_store_and_resume(tmp_path):
    kw = dict(lam0=[0.01, 30.0], seeds=2, strain_max=6.0, progress=False, store=str(tmp_path / "pd"))
    ds = jy.phase_diagram("maxwell", [0.2, 0.5], **kw)
    assert ds.attrs["n_computed"] > 0 and ds.attrs["n_reused"] == 0
    assert ds.S_max.shape == (2, 2, 2)
    # lam0 = 0.01 barely overshoots, lam0 = 30 does (the homogeneous overshoot measured
    # from the exact steady stress)
    oh = ds.overshoot_hom.values
    assert np.all(oh[:, 1] > 0.1) and np.all(np.abs(oh[:, 0]) < 0.02 * oh[:, 1])
    again = jy.phase_diagram("maxwell", [0.2, 0.5], **kw)
    assert again.attrs["n_computed"] == 0 and again.attrs["n_reused"] > 0
    np.testing.assert_array_equal(again.S_max.values, ds.S_max.values)
    assert jy.load(str(tmp_path / "pd")).attrs["model"] == "maxwell"


def test_cli_run_phase_diagram_plot(capsys, tmp_path):
    assert cli.main(["run", "maxwell", "--gdot", "0.5", "--lam0", "0", "--homogeneous", "--json",
                     "--out", str(tmp_path / "c.csv")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["model"] == "maxwell" and d["steady_stress"] == pytest.approx(0.525, rel=1e-12)
    arrays, meta = cli.read_curves(tmp_path / "c.csv")
    assert "std_n(sigma_n)" in meta["columns"]
    np.testing.assert_allclose(arrays["stress"][0], _maxwell_exact(0.5, arrays["strain"]), rtol=1e-8)
    assert cli.main(["run", "maxwell", "--gdot", "0.5", "--lam0", "30", "--eta", "-1"]) == 2
    assert "eta" in capsys.readouterr().err
    out = str(tmp_path / "pd")
    assert cli.main(["phase-diagram", "maxwell", "--gdot", "0.2,0.5", "--lam0", "0.01,30", "--strain-max", "6",
                     "--out", out, "--quiet", "--json", "--devices", "1"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["annealing"] == "lam0" and len(d["S_max"]) == 2
    assert cli.main(["plot", out]) == 0
    assert (tmp_path / "pd" / "phase_diagram.png").stat().st_size > 10_000


def test_cli_phase_diagram_without_a_store(capsys):
    """phase-diagram, like jy.phase_diagram(store=None), runs without --out and keeps nothing."""
    assert cli.main(["phase-diagram", "maxwell", "--gdot", "0.5", "--lam0", "0.01,30", "--strain-max", "6",
                     "--quiet", "--json", "--devices", "1"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["store"] is None and len(d["S_max"]) == 1 and len(d["S_max"][0]) == 2


def test_fit_overshoot_hits_the_target():
    target = 1.0
    r = jy.fit_overshoot("maxwell", [0.2, 0.5], target, quantity="peak")
    assert r.parameter == "lam0" and r.converged.all()
    # the fitted lam0 run independently gives the target peak
    for g, lam0 in zip(r.gdot, r.value):
        ref = _fine(g, lam0, 12.0)[1].max()
        assert ref == pytest.approx(target, rel=1e-4)
    with pytest.raises(ValueError, match="not reached"):
        jy.fit_overshoot("maxwell", [0.5], 1e6)


def test_cli_fit_overshoot(capsys):
    assert cli.main(["fit", "overshoot", "--model", "maxwell", "--gdot", "0.5", "--target", "1.0", "--json",
                     "--eta", "0.05"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["parameter"] == "lam0" and d["converged"] and abs(d["achieved"] - 1.0) <= 1e-6
    assert cli.main(["fit", "overshoot", "--model", "maxwell", "--gdot", "0.5", "--target", "1", "--x", "1"]) == 2
    assert "x" in capsys.readouterr().err
