"""One interface for every model: the registry, Curves and Run, status codes, compile
reuse, float64 scoping, bad input.  Sizes are small so compiled kernels are shared."""

import functools
import json
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield.cli import main, read_curves

# the sizes of tests/test_fluidity_banded.py and tests/test_epm_ensemble.py, so that the
# compiled kernels are shared (the save grid has one length for every window)
FL = dict(streamlines=48, seeds=3, strain_max=40.0)  # as tests/test_fluidity_banded.py: one compiled run
EP = dict(streamlines=4, elements=500, seeds=2, strain_max=1.6)
FL_GRID = np.asarray(jy.strain_grid(6.0, 0.1))   # kernels below are compiled once per grid
EP_GRID = np.asarray(jy.strain_grid(1.0, 0.05))


@functools.lru_cache(maxsize=None)
def fl_kernel(method):
    return jax.jit(lambda q, k, s: jy.solve_banded(q, k, s, streamlines=6, method=method))


@functools.lru_cache(maxsize=None)
def ep_kernel(method):
    return jy.epm_jit(lambda q, k, s: jy.solve_epm(q, k, s, streamlines=3, elements=200, method=method))


def test_registry_entries_are_complete_and_run_by_name():
    assert set(jy.model_names()) >= {"fluidity", "epm"}
    value = dict(ltilde=0.1, tw=1e4, alpha=0.1, x0=2.0)
    models = [jy.get_model(n) for n in jy.model_names()]
    models = [v for m in models for v in ([m.variant(x) for x in m.variants] if m.variant_option else [m])]
    assert {m.name for m in models} >= {"fluidity", "epm", "sgr-age", "sgr-cool", "sgr-quench"}
    for m in models:
        assert m.methods and m.homogeneous_methods and m.annealing and callable(m.banding)
        p = m.params(1e-2, value[m.annealing])
        assert float(getattr(p, m.annealing)) == value[m.annealing]
        assert m.default_strain_max(p) > 0 and m.streamlines[m.methods[0]] >= 1
        grid = m.strain(p)
        assert grid[0] == 0 and np.allclose(np.diff(grid), m.dstrain)
        # the deterministic homogeneous kernel: Curves on the given grid, and differentiable
        # in gdot (traced only, no compile; tests/test_fluidity_homogeneous.py and
        # test_epm_master.py check the gradients against finite differences)
        with jax.enable_x64(True):
            peak = lambda g: jnp.max(m.solve_homogeneous(eqx.tree_at(lambda q: q.gdot, p, g),
                                                         jnp.asarray(grid[:200])).stress)
            out = jax.eval_shape(lambda g: m.solve_homogeneous(eqx.tree_at(lambda q: q.gdot, p, g),
                                                               jnp.asarray(grid[:200])), 1e-2)
            assert isinstance(out, jy.Curves) and out.stress.shape == (200,)
            assert jax.eval_shape(jax.grad(peak), 1e-2).shape == ()
    with pytest.raises(ValueError, match="model must be one of"):
        jy.get_model("sgr-not-yet")


def test_kernels_return_curves_with_one_treedef():
    """Curves are arrays only: results of new parameter values pass into one jitted
    function without recompiling it."""
    with jax.enable_x64(True):
        p1, p2 = jy.epm_params(1e-2, 0.1), jy.epm_params(2e-2, 0.3, eta=0.04)
        strain = jnp.asarray(jy.get_model("epm").strain(p1, strain_max=1.0))
        c1 = jy.master_curves(p1, strain)
        c2 = jy.master_curves(p2, strain)
        assert isinstance(c1, jy.Curves)
        assert jax.tree_util.tree_structure(c1) == jax.tree_util.tree_structure(c2)
        f = jax.jit(lambda c: jnp.max(c.stress))
        f(c1)
        with jy.count_compilations() as n:
            f(c2)
        assert n[0] == 0


def test_no_recompilation_for_new_parameter_values():
    """Second calls with new values of every parameter, seed and window compile nothing
    (the save grid has a fixed length; observables of host arrays run in numpy)."""
    calls = [
        (lambda **kw: jy.run_fluidity(**kw).summary(),
         dict(gdot=1e-2, tw=1e4, **FL), dict(gdot=3e-2, tw=1e6, eta=0.04, l0=2e-3, delta=0.02, seed=5,
                                             streamlines=48, seeds=3, strain_max=15.0)),
        (lambda **kw: jy.run_fluidity(homogeneous=True, **kw).summary(),
         dict(gdot=1e-3, tw=1e9), dict(gdot=1e-4, tw=1e11, eta=0.03)),
        (lambda **kw: jy.run_epm(**kw).summary(),
         dict(gdot=1e-2, ltilde=0.1, **EP), dict(gdot=3e-2, ltilde=0.3, w=0.02, eta=0.04, seed=9,
                                                 streamlines=4, elements=500, seeds=2, strain_max=2.0)),
        (lambda **kw: jy.run_epm(method="paper", **kw).summary(),
         dict(gdot=5e-2, ltilde=0.1, **EP), dict(gdot=3e-2, ltilde=0.2, w=0.03, eta=0.06, seed=2,
                                                 streamlines=4, elements=500, seeds=2, strain_max=1.4)),
        (lambda **kw: jy.run_epm(homogeneous=True, **kw).summary(),
         dict(gdot=1e-2, ltilde=0.1), dict(gdot=1e-4, ltilde=0.5, eta=0.02)),
    ]
    for fn, first, second in calls:
        a = fn(**first)
        with jy.count_compilations() as n:
            b = fn(**second)
        assert n[0] == 0, (first, n[0])
        assert b["compile_s"] == 0.0 and a["ok"] and b["ok"]
        assert b["gdot"] == second["gdot"]


def test_status_codes_and_honest_summaries(capsys):
    r = jy.run_epm(1e-2, 0.1, max_steps=50, **EP)
    assert list(r.status) == [jy.Status.MAX_STEPS] * 2
    s = r.summary()
    assert s["n_failed"] == 2 and s["failures"] == {"MAX_STEPS": 2} and not s["ok"]
    assert s["S_max"] is None and s["peak_stress"] is None  # no mean over failed seeds
    assert "step cap" in r.failure_message()
    # the CLI prints valid JSON (null, not NaN) and exits 1 naming the cause
    rc = main(["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--streamlines", "4", "--elements", "500",
               "--seeds", "2", "--strain-max", "1.6", "--max-steps", "50", "--json", "--no-cache"])
    out, err = capsys.readouterr()
    assert rc == 1
    d = json.loads(out)  # strict: NaN would not parse as an object with null
    assert d["S_max"] is None and d["status"] == "MAX_STEPS"
    assert err.count("\n") == 1 and "MAX_STEPS" in err and "step cap" in err
    # a homogeneous fluidity run stopped by its step cap: MAX_STEPS, not a number
    h = jy.run_fluidity(1e-2, 1e6, homogeneous=True, max_steps=3)
    assert h.status[0] == jy.Status.MAX_STEPS and h.summary()["overshoot"] is None


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_nonfinite_state_sets_status_in_every_method():
    """A kernel fed a state that turns non-finite reports NONFINITE (never OK)."""
    with jax.enable_x64(True):
        key = jax.random.PRNGKey(0)
        bad_fl = jy.FluidityParams(gdot=1e-2, tw=1e6, delta=jnp.inf)
        c = fl_kernel("paper")(bad_fl, key, FL_GRID)
        assert int(c.status) == jy.Status.NONFINITE
        # the adaptive solver rejects every step of a non-finite state until its step cap
        # (a small cap here: the default 200000 takes ~20 s to exhaust)
        fast = jax.jit(lambda q, k, s: jy.solve_banded(q, k, s, streamlines=6, max_steps=2000))
        c = fast(bad_fl, key, FL_GRID)
        assert int(c.status) in (jy.Status.NONFINITE, jy.Status.SOLVER_FAILED, jy.Status.MAX_STEPS)
        bad_ep = jy.EPMParams(gdot=1e-2, ltilde=jnp.nan)
        for method in ("fast", "paper"):
            c = ep_kernel(method)(bad_ep, key, EP_GRID)
            assert int(c.status) == jy.Status.NONFINITE, method
        c = jax.jit(jy.master_curves)(bad_ep, jnp.asarray(EP_GRID))  # traced: no Python-side check
        assert int(c.status) == jy.Status.NONFINITE


@pytest.mark.parametrize("call, match", [
    (lambda: jy.run_epm(1e-2, 0.1, chunk=-1, method="paper", **EP), "chunk"),
    (lambda: jy.run_epm(1e-2, 0.1, chunk=0, method="paper", **EP), "chunk"),
    (lambda: jy.run_fluidity(1e-2, 1e-4), "tw"),
    (lambda: jy.run_fluidity(1e-2, 0.0), "tw"),
    (lambda: jy.run_epm(1e-2, 0.1, eta=0.01, method="paper", **EP), r"dt must be < 2 eta/G = 0\.02"),
    (lambda: jy.run_fluidity(1e-2, 1e6, method="paper", dt=0.2, **FL), r"dt must be < 2 eta/G"),
    (lambda: jy.run_epm(1e-2, 0.1, method="bogus"), "method"),
    (lambda: jy.run_fluidity(1e-2, 1e6, streamlines=10, grid=12), "alias"),
])
def test_bad_input_is_a_clear_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_non_uniform_strain_refused():
    with jax.enable_x64(True):
        p = jy.epm_params(1e-2, 0.1)
        key = jax.random.PRNGKey(0)
        for bad in (np.array([0.0, 0.1, 0.3, 0.4]), np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.2, 0.1])):
            with pytest.raises(ValueError, match="strain"):
                jy.solve_epm(p, key, bad, streamlines=2, elements=10)
            with pytest.raises(ValueError, match="strain"):
                jy.solve_banded(jy.fluidity_params(1e-2, 1e6), key, bad, streamlines=4)
        # padding by repeats of the last value is the documented exception
        ok = np.array([0.0, 0.1, 0.2, 0.2, 0.2])
        assert jy.get_model("epm").solve_homogeneous(p, jnp.asarray(ok)).stress.shape == (5,)


def test_master_is_the_default_homogeneous_method_and_accepted_by_name():
    a = jy.run_epm(1e-2, 0.1, homogeneous=True)
    b = jy.run_epm(1e-2, 0.1, homogeneous=True, method="master")
    np.testing.assert_array_equal(a.stress, b.stress)
    assert a.config["method"] == "master"


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_padded_save_grid_gives_the_same_curves_as_an_exact_grid():
    """A run on a padded save grid equals the unpadded run at every real point."""
    with jax.enable_x64(True):
        p = jy.fluidity_params(1e-2, 1e8)
        key = jax.random.PRNGKey(3)
        exact = FL_GRID
        padded = np.concatenate([exact, np.full(7, exact[-1])])
        for method in ("fast", "paper"):
            a, b = fl_kernel(method)(p, key, exact), fl_kernel(method)(p, key, padded)
            np.testing.assert_allclose(b.stress[: exact.size], a.stress, rtol=1e-12, atol=0)
            np.testing.assert_allclose(b.banding[: exact.size], a.banding, rtol=1e-9, atol=1e-12)
            np.testing.assert_array_equal(b.stress[exact.size:], b.stress[exact.size - 1])
        pe = jy.epm_params(2e-2, 0.1)
        e_exact = EP_GRID
        e_pad = np.concatenate([e_exact, np.full(5, e_exact[-1])])
        for method in ("fast", "paper"):
            a, b = ep_kernel(method)(pe, key, e_exact), ep_kernel(method)(pe, key, e_pad)
            np.testing.assert_array_equal(b.stress[: e_exact.size], a.stress)
            assert int(b.n_steps) == int(a.n_steps)


def test_run_result_views(tmp_path):
    r = jy.run_fluidity(1e-2, 1e4, **FL)
    assert isinstance(r, jy.Run) and r.n_seeds == 3 and r.stress.shape == (3, r.strain.size)
    ds = r.to_xarray()
    assert ds.stress.dims == ("seed", "strain") and ds.attrs["model"] == "fluidity"
    assert ds.attrs["jaxyield_version"] == jy.__version__ and float(ds.attrs["tw"]) == 1e4
    np.testing.assert_allclose(ds.S_max.values, r.observables()["S_max"])
    # --out files read back as plain data
    out = tmp_path / "c.npz"
    assert main(["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--streamlines", "4", "--elements",
                 "500", "--strain-max", "1.6", "--seeds", "2", "--json", "--out", str(out)]) == 0
    arrays, meta = read_curves(out)
    assert arrays["stress"].shape == (2, arrays["strain"].size) and meta["model"] == "epm"
    assert list(arrays["status"]) == [0, 0] and "var_n" in meta["columns"]


def test_version_flag(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"jaxyield {jy.__version__}"


def test_import_sets_nothing_global_and_runs_scope_float64():
    """In a fresh process: importing jaxyield leaves x64 off and the warnings filters
    alone; a run computes in float64 anyway (tau = 1e12 kept exactly) and leaves both so."""
    code = textwrap.dedent("""
        import warnings, jax
        before = list(warnings.filters)
        import jaxyield as jy, numpy as np
        assert not jax.config.jax_enable_x64
        r = jy.run_fluidity(1e-3, 1e12, homogeneous=True, strain_max=8.0)
        p = jy.fluidity_params(1e-3, 1e12)
        assert float(p.tw) == 1e12 and r.stress.dtype == np.float64
        # the closed form in numpy float64
        t = r.strain / 1e-3; a = 1e-3 / (1 + 1e-3); A = 1 / a; B = 1e12 - A; e = np.exp(-a * t)
        exact = 1e-3 * (-(A**2) * np.expm1(-a * t) + B * t * e) / (A + B * e) + 0.05e-3
        # float32 (eps 1.2e-7) could not get within 1e-8 relative
        assert np.max(np.abs(r.stress - exact)) < 1e-8 * np.max(exact), np.max(np.abs(r.stress - exact))
        e = jy.run_epm(1e-2, 0.1, homogeneous=True, strain_max=2.0)
        assert e.stress.dtype == np.float64
        assert not jax.config.jax_enable_x64
        assert list(warnings.filters) == before, "a warnings filter was installed"
        print("OK")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-2000:]


def test_mean_shear_rate_is_the_imposed_one_in_the_banded_fluidity_methods():
    """Elastic regime (tw = 1e12: sigma/tau negligible) with strong noise (delta = gdot), so
    the cells shear at different rates (B ~ 1): the mean stress still rises exactly as
    G gdot t, which holds only if mean_y gdot(y) = gdot at every instant."""
    with jax.enable_x64(True):
        p = jy.fluidity_params(1e-2, 1e12, delta=1.0)
        for method in ("fast", "paper"):
            c = fl_kernel(method)(p, jax.random.PRNGKey(1), FL_GRID)
            sigma_mean = np.asarray(c.stress) - 0.05 * 1e-2
            assert np.median(np.asarray(c.banding)[1:]) > 0.3, method  # the cells differ
            np.testing.assert_allclose(sigma_mean, FL_GRID, rtol=1e-6, atol=1e-9, err_msg=method)


def test_a_program_with_a_host_callback_compiles_with_the_disk_cache_on():
    """jax.export cannot serialise a host callback; with the persistent cache on (as in this
    suite and the CLI) compiled() then keeps no disk copy of the trace and compiles as
    usual (it raised NotImplementedError before, seen in a banded fluidity stability run)."""
    from jaxyield import _runtime

    assert jax.config.jax_compilation_cache_dir  # the export path is the one taken

    def fn(x):
        jax.debug.callback(lambda v: None, x)
        return (2.0 * x,)

    exe, _ = _runtime.compiled("test-host-callback", (), fn, jnp.arange(3.0), out=lambda leaves: leaves)
    np.testing.assert_allclose(np.asarray(exe(jnp.arange(3.0))[0]), [0.0, 2.0, 4.0])


def test_one_default_protocol_at_every_layer(capsys):
    """SGR without a protocol is the registry's default (quench) in jy.run, run_sgr, the
    CLI's run and the registry lookup alike, and the results agree bit for bit."""
    assert jy.get_model("sgr").variant(None).name == f"sgr-{jy.get_model('sgr').variant_default}" == "sgr-quench"
    a = jy.run("sgr", 1e-2, 2.0, homogeneous=True)
    b = jy.run_sgr(1e-2, 2.0, homogeneous=True)
    c = jy.run("sgr", 1e-2, 2.0, homogeneous=True, protocol="quench")
    assert a.config["protocol"] == "quench"
    np.testing.assert_array_equal(a.stress, b.stress)
    np.testing.assert_array_equal(a.stress, c.stress)
    assert main(["run", "sgr", "--gdot", "1e-2", "--x0", "2", "--homogeneous", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["protocol"] == "quench" and d["peak_stress"] == pytest.approx(a.summary()["peak_stress"], rel=1e-12)
