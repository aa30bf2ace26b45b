"""SGR through the shared ensemble core: the EPM as a special case (bitwise), the
deterministic homogeneous curve against the ensemble and against closed forms, known SGR
facts, the registry and the CLI.  Sizes are small; the EPM kernel sizes are the suite's
usual ones (N = 4, M = 500) so compiled code is shared where it can be."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import _ensemble, epm, sgr
from jaxyield import observables as obs
from jaxyield._runtime import save_grid, x64
from jaxyield.cli import main
from jaxyield.results import Curves

N, M = 4, 500


class _FixedTraps(_ensemble.YieldLaw):
    """SGR's per-element law with every E = E0 and l ~ N(0, ltilde^2): the EPM (l_c = sqrt(2 E0))."""

    ltilde: jax.Array
    lc: jax.Array

    def start(self, key, n, m):
        l0 = (self.ltilde * jax.random.normal(key, (n * m,), dtype=jnp.float64)).astype(jnp.float32)
        return l0, jnp.full((n * m,), self.lc, jnp.float32)

    def reborn(self, key, rows):
        return jnp.full(rows.shape, self.lc, jnp.float32)


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_per_element_thresholds_all_equal_are_the_epm(method):
    """The per-element-threshold path of the core (what SGR uses) with every threshold
    sqrt(2E), E = 1, reborn at the same depth, is the EPM's uniform path to the bit."""
    with x64():
        p = epm.epm_params(1e-2, 0.1)
        strain = jnp.asarray(save_grid(2.0, 0.01, 2)[0])
        key = jax.random.PRNGKey(3)
        law = _FixedTraps(p.ltilde, p.lc)
        if method == "fast":
            run = lambda lw: _ensemble.fast_solver(N, M, False, ())(p, lw, key, strain)
            ours, ref = (jax.tree_util.tree_map(np.asarray, _ensemble.epm_jit(run)(lw)) for lw in (law, epm.epm_law(p)))
        else:
            run = lambda lw: _ensemble.solve_paper(p, lw, key, strain, N, M, False, 0.05, 512)[0]
            ours, ref = (jax.tree_util.tree_map(np.asarray, jax.jit(run)(lw)) for lw in (law, epm.epm_law(p)))
        assert np.all(ref.status == 0)
        np.testing.assert_array_equal(ours.stress, ref.stress)
        np.testing.assert_array_equal(ours.banding, ref.banding)
        assert ref.stress.max() > 1.1  # past the peak: yields, rebirths and kicks exercised


def test_reborn_thresholds_follow_rho():
    """A reborn element's threshold is sqrt(2E), E ~ rho = Exp(1): KS test at 1e-3."""
    law = sgr.TrapLaw(sgr.ExponentialTraps(jnp.asarray(0.5)), jnp.asarray(0.0))
    with x64():
        thr = np.sort(np.asarray(law.reborn(jax.random.PRNGKey(0), jnp.zeros(20000, jnp.int32)), float))
    E = thr**2 / 2
    cdf = 1 - np.exp(-E)
    n = E.size
    d = max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n))
    assert d < 1.95 / np.sqrt(n)


@pytest.fixture(scope="module")
def hom_fn():
    return jax.jit(sgr.homogeneous_curves, static_argnums=2)


def test_deterministic_curve_matches_homogeneous_ensemble(hom_fn):
    """The renewal curve against the homogeneous ensemble (w = 0: no kicks, the same
    convention as the EPM's master equation), within 4 standard errors of the seed mean
    plus the renewal's cell discretisation (measured: 2e-4 from 2048 to 8192 cells)."""
    with x64():
        p = sgr.sgr_params(1e-2, 1.5, protocol="quench", w=0.0)
        strain = jnp.asarray(save_grid(4.0, 0.005, 2)[0])
        det = np.asarray(hom_fn(p, strain, sgr.N_CELLS).stress)
    r = jy.run("sgr", 1e-2, 1.5, protocol="quench", homogeneous=True, method="fast", streamlines=N,
               elements=5000, seeds=6, w=0.0, strain_max=4.0)
    assert r.ok.all()
    mean, se = r.stress.mean(0), r.stress.std(0, ddof=1) / np.sqrt(r.n_seeds)
    d = np.interp(r.strain, np.asarray(strain), det) - mean
    at = r.strain > 0.3  # before, every element has l = strain exactly: nothing to sample
    assert np.all(np.abs(d[at]) < 4 * se[at] + 5e-4), np.max(np.abs(d[at]) / (se[at] + 1e-4))
    assert det.max() > 1.25 and abs(det.max() - mean.max()) < 0.01


def test_athermal_steady_stress_matches_closed_form(hom_fn):
    """At x = 0 a reborn element lives for strain sqrt(2E) + Exp(gdot tau0) (E ~ Exp(1)),
    so the steady sigma = <T^2>/(2<T>) in strain: a quadrature independent of the renewal."""
    g = 1e-2
    s = np.linspace(0, 12, 400001)
    w = s * np.exp(-s**2 / 2) * (s[1] - s[0])
    ET, ET2 = (w * s).sum() + g, (w * (s**2 + 2 * s * g + 2 * g * g)).sum()
    with x64():
        p = sgr.sgr_params(g, 3.0, protocol="quench")
        strain = jnp.asarray(save_grid(12.0, 0.005, 2)[0])
        end = float(hom_fn(p, strain, sgr.N_CELLS).stress[-1])
    assert abs(end - (ET2 / (2 * ET) + 0.05 * g)) < 2e-5


def test_known_sgr_facts_yield_stress_and_newtonian_flow(hom_fn):
    """x < 1: a yield stress (the steady stress barely falls from gdot = 1e-2 to 1e-3);
    x = 3 > 2: Newtonian at small gdot, sigma = gdot <tau^2>/<tau> = 2 gdot (rho-averages
    of tau = e^{E/x}: 1/(1 - 2/x) and 1/(1 - 1/x)), plus the solvent eta gdot."""
    with x64():
        strain = jnp.asarray(save_grid(10.0, 0.005, 2)[0])
        end = lambda g, x: float(hom_fn(sgr.sgr_params(g, 1e6, protocol="age", x=x), strain, sgr.N_CELLS).stress[-1])
        glass = [end(g, 0.3) - 0.05 * g for g in (1e-2, 1e-3)]
        assert glass[1] > 0.8 * glass[0] > 0.3
        g = 1e-4
        strain = jnp.asarray(save_grid(0.01, 0.00001, 2)[0])
        newt = float(hom_fn(sgr.sgr_params(g, 0.0, protocol="age", x=3.0), strain, sgr.N_CELLS).stress[-1])
    assert abs(newt - 0.05 * g - 2 * g) < 0.02 * 2 * g


def test_homogeneous_curve_is_differentiable(hom_fn):
    """d(peak)/d(x0) by autodiff against a central difference (the fits will use it)."""
    with x64():
        strain = jnp.asarray(save_grid(6.0, 0.005, 2)[0])

        def peak(x0):
            p = sgr.SGRParams(gdot=1e-2, x0=x0, protocol="quench")
            return jnp.max(sgr.homogeneous_curves(p, strain).stress)

        # jitted: run eagerly, the backward pass compiles some 130 small programs (8 s)
        g = float(jax.jit(jax.grad(peak))(2.0))
        pk = jax.jit(peak)
        fd = (float(pk(2.0 + 1e-4)) - float(pk(2.0 - 1e-4))) / 2e-4
    assert g < 0 and abs(g - fd) < 2e-3 * abs(fd)


def test_registry_and_phase_diagram_need_no_branch_per_model():
    m = jy.get_model("sgr", {"protocol": "cool"})
    assert m.name == "sgr-cool" and m.annealing == "alpha"
    assert "sgr" in jy.model_names() and "sgr-cool" not in jy.model_names()
    ds = jy.phase_diagram("sgr", [1e-2], alpha=[1e-2, 1.0], protocol="cool", seeds=1, streamlines=N,
                          elements=M, strain_max=4.0, progress=False)
    assert ds.S_max.dims == ("gdot", "alpha", "seed") and int(ds.n_failed.sum()) == 0
    # better annealed (slower cooling): the larger homogeneous overshoot
    assert float(ds.overshoot_hom[0, 0]) > float(ds.overshoot_hom[0, 1]) > 0


def test_vmap_equals_loop_and_same_key_same_result():
    with x64():
        strain = jnp.asarray(save_grid(2.5, 0.01, 2)[0])
        ps = [sgr.sgr_params(1e-2, x0, protocol="quench") for x0 in (1.5, 3.0)]
        keys = jax.random.split(jax.random.PRNGKey(1), 2)
        one = lambda p, k: sgr.solve_sgr(p, k, strain, streamlines=N, elements=M)
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)
        many = _ensemble.epm_jit(jax.vmap(one))(batch, keys)
        for i, p in enumerate(ps):
            single = _ensemble.epm_jit(one)(p, keys[i])
            np.testing.assert_array_equal(np.asarray(single.stress), np.asarray(many.stress[i]))
        again = _ensemble.epm_jit(one)(ps[0], keys[0])
        np.testing.assert_array_equal(np.asarray(again.stress), np.asarray(many.stress[0]))


@pytest.mark.parametrize("args, text", [
    (["--protocol", "quench", "--x0", "1.5", "--alpha", "0.1"], "--alpha does not apply to protocol quench"),
    (["--protocol", "cool", "--alpha", "0"], "alpha must be in"),
    (["--protocol", "quench", "--x0", "1"], "x0 must be in"),
    (["--protocol", "age", "--tw", "-1"], "tw must be in"),
    (["--protocol", "age", "--tw", "10", "--x", "-0.1"], "x must be in"),
    (["--protocol", "melt", "--x0", "2"], "protocol must be one of"),
    (["--protocol", "age"], "protocol age needs --tw"),
    (["--protocol", "age", "--tw", "10", "--method", "rk4"], "method must be one of"),
])
def test_cli_bad_input_one_line_exit_2(args, text, capsys):
    assert main(["run", "sgr", "--gdot", "1e-2", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0]


def test_cli_json_keys(capsys):
    assert main(["run", "sgr", "--protocol", "cool", "--gdot", "1e-2", "--alpha", "0.1", "--homogeneous", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["protocol"] == "cool" and d["alpha"] == 0.1 and d["x0"] == 5.0 and d["method"] == "renewal"
    assert "tw" not in d and d["overshoot"] > 0 and d["n_failed"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("protocol, value, queue", [("quench", 1.5, None), ("cool", 1e-2, None), ("age", 1e4, None),
                                                    ("age", 1e4, "xla")])
def test_fast_against_paper_in_distribution(protocol, value, queue):
    """Ours against the paper's scheme (Dt = 0.05) at one point per protocol (age at
    x = 0.3, with the default (native on the CPU) and with the XLA thermal queue, both at
    ageing's default step settings): the seed means of the peak
    stress, its strain and S_max agree within 4 combined standard errors (the paper's B
    saturates in a brittle drop, see DESIGN: not compared)."""
    kw = dict(protocol=protocol, streamlines=8, elements=4000, seeds=8, strain_max=4.0)
    fast = jy.run("sgr", 1e-2, value, method="fast", **kw, **({} if queue is None else dict(queue=queue)))
    paper = jy.run("sgr", 1e-2, value, method="paper", **kw)
    assert fast.ok.all() and paper.ok.all()
    of, op = fast.observables(), paper.observables()
    for name in ("peak_stress", "strain_at_peak", "S_max"):
        a, b = of[name], op[name]
        se = np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        assert abs(a.mean() - b.mean()) < 4 * se + 1e-3 * abs(b.mean()), (name, a.mean(), b.mean(), se)


def _thermal_against_renewal(x, dt, elements, seeds, slack, gdot=1e-2):
    """The paper scheme's homogeneous thermal ensemble (w = 0) against the renewal curve.
    slack: the paper scheme's O(Dt) bias (a yield probability r Dt a step is a rate
    -log(1 - r Dt)/Dt, 2.6% fast at Dt = 0.05 where r = 1) plus the renewal's cells."""
    r = jy.run("sgr", gdot, 1e3, protocol="age", x=x, homogeneous=True, method="paper", dt=dt, streamlines=4,
               elements=elements, seeds=seeds, w=0.0, strain_max=2.5)
    assert r.ok.all()
    with x64():
        p = sgr.sgr_params(gdot, 1e3, protocol="age", x=x)
        det = np.asarray(jax.jit(sgr.homogeneous_curves)(p, jnp.asarray(r.strain)).stress)
    mean, se = r.stress.mean(0), r.stress.std(0, ddof=1) / np.sqrt(seeds)
    at = r.strain > 0.3
    d = np.abs(det - mean)[at]
    assert np.all(d < 4 * se[at] + slack), np.max(d - 4 * se[at])
    return det


@pytest.mark.slow
def test_thermal_paper_scheme_against_renewal():
    """Ageing at x = 0.3 sheared at x = 0.3: the paper scheme's ensemble against the
    deterministic curve."""
    det = _thermal_against_renewal(0.3, 0.05, 2000, 4, 6e-3, gdot=3e-2)
    assert det.max() > 1.15  # an overshoot: aged


def test_x_to_zero_in_the_deterministic_curve():
    """x = 1e-3 against x = 0 in the deterministic curve (the athermal limit is continuous)."""
    with x64():
        strain = jnp.asarray(save_grid(4.0, 0.005, 2)[0])
        hom = jax.jit(sgr.homogeneous_curves)
        curve = lambda x: np.asarray(hom(sgr.sgr_params(1e-2, 1e3, protocol="age", x=x), strain).stress)
        assert np.max(np.abs(curve(1e-3) - curve(0.0))) < 1e-3


@pytest.mark.slow
def test_thermal_paper_scheme_converges_to_renewal_as_dt_falls():
    _thermal_against_renewal(0.3, 0.0125, 5000, 6, 1.5e-3)


def _fast_ageing_against_renewal(seeds, **kw):
    """Our stepper's homogeneous ensemble at x = 0.3, t_w = 1e3, gdot = 1e-2, w = 0
    (independent elements): (strain, seed mean, its se, the deterministic renewal curve)."""
    r = jy.run("sgr", 1e-2, 1e3, protocol="age", x=0.3, homogeneous=True, method="fast", seeds=seeds, w=0.0, **kw)
    assert r.ok.all()
    with x64():
        p = sgr.sgr_params(1e-2, 1e3, protocol="age", x=0.3)
        det = np.asarray(jax.jit(sgr.homogeneous_curves)(p, jnp.asarray(r.strain)).stress)
    return r.strain, r.stress.mean(0), r.stress.std(0, ddof=1) / np.sqrt(seeds), det


@pytest.mark.slow
def test_thermal_fast_against_renewal():
    """Our stepper at x = 0.3 (homogeneous, w = 0: independent elements) against the
    deterministic curve: within 4 standard errors plus 0.1% (the reference's accuracy and
    the stepper's measured residual, README, SGR)."""
    strain, mean, se, det = _fast_ageing_against_renewal(8, streamlines=4, elements=5000, strain_max=2.5)
    at = strain > 0.3
    assert np.all(np.abs(det - mean)[at] < 4 * se[at] + 1e-3 * det[at]), np.max(np.abs(det - mean)[at] - 4 * se[at])
    assert det.max() > 1.15


@pytest.mark.slow  # 20-30 s, most of it compiling the banded thermal stepper; the thermal queue's
# code is the same banded or not, and the homogeneous thermal tests run it in the 10-minute suite
def test_thermal_fast_banded_long_steps_stay_finite():
    """Banded ageing with our stepper at long steps (many yields a step, so the queue is
    sorted and chunks read past its end): every run ok, stress and B finite, and B above its
    floor (the sin seed grows)."""
    r = jy.run("sgr", 1e-2, 1e4, protocol="age", x=0.3, method="fast", streamlines=8, elements=1000,
               seeds=2, strain_max=3.0, dl_max=0.01)
    assert r.ok.all(), r.status
    assert np.all(np.isfinite(r.stress)) and np.all(np.isfinite(r.banding))
    assert np.all(r.observables()["B_max"] > 1.0)


@pytest.mark.slow  # about 40 s
def test_ageing_default_window_holds_the_drop_of_an_old_sample():
    """An old (brittle) sample run over the wide window 3 + 2 sqrt(2 <E>): its S_max and
    B_max come at least one strain before the default window (peak + 2) ends, and both
    are those of the same run cut at that window."""
    p = sgr.sgr_params(1e-2, 1e8, protocol="age", x=0.3)
    with x64():
        wide = 3.0 + 2.0 * np.sqrt(2.0 * float(sgr.trap_law(p).mean()))
    window = sgr.default_strain_max(p)
    assert window < wide - 2
    r = jy.run("sgr", 1e-2, 1e8, protocol="age", x=0.3, streamlines=20, elements=2000, seeds=2, strain_max=wide)
    assert r.ok.all(), r.status
    strain, stress, band = r.strain, np.atleast_2d(r.stress), np.atleast_2d(r.banding)
    for k in range(stress.shape[0]):
        slope = -np.diff(stress[k]) / np.diff(strain)
        assert slope.max() > 2 and band[k].max() > 10          # brittle
        assert strain[np.argmax(slope) + 1] < window - 1 and strain[np.argmax(band[k])] < window - 1
        cut = strain <= window
        assert slope[cut[1:]].max() == slope.max() and band[k][cut].max() == band[k].max()


@pytest.mark.slow
def test_thermal_fast_in_time_order_against_renewal():
    """Long steps (dl_max = 0.01, many yields a step), where processing the yield queue out
    of time order showed most (N = 20, M = 2000, homogeneous, w = 0: Sigma 0.36% low at the
    peak, about 15 standard errors of 128 seeds): through the peak and the drop, the mean
    within 3.5 se plus the reference's own accuracy (3e-4)."""
    strain, mean, se, det = _fast_ageing_against_renewal(128, streamlines=20, elements=2000, strain_max=2.4,
                                                         seed=100, dl_max=0.01)
    at = strain > 0.2
    excess = np.abs(det - mean)[at] - 3.5 * se[at] - 3e-4 * det[at]
    assert np.all(excess < 0), (np.max(excess), strain[at][np.argmax(excess)])


@pytest.mark.slow
def test_thermal_fast_at_small_x_is_the_athermal_stepper():
    """x = 1e-3 (ageing at that x leaves E ~ rho) through the thermal path against x = 0
    from E ~ rho (quench from x0 = 1e4) through the athermal one, both banded with our
    stepper: peak, its strain and S_max within 4 combined standard errors (12 seeds: S_max
    of this ductile start is a max over noise, heavy-tailed over seeds, and 6 seeds' se
    was measured too small by 2-3x)."""
    kw = dict(method="fast", streamlines=8, elements=2000, seeds=12, strain_max=3.0)
    hot = jy.run("sgr", 1e-2, 1.0, protocol="age", x=1e-3, **kw)
    cold = jy.run("sgr", 1e-2, 1e4, protocol="quench", **kw)
    assert hot.ok.all() and cold.ok.all()
    oh, oc = hot.observables(), cold.observables()
    for name in ("peak_stress", "strain_at_peak", "S_max"):
        a, b = oh[name], oc[name]
        se = np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        assert abs(a.mean() - b.mean()) < 4 * se + 2e-3 * abs(b.mean()), (name, a.mean(), b.mean(), se)


def test_hard_cases_laws_and_curves(hom_fn):
    """x0 = 1.01 (a broad equilibrium law, mean depth 101), t_w = 1e12, alpha = 1e-4: the
    laws stay normalised and converged in their time steps, and the deterministic curve
    peaks inside the default window; eta = 0.01 is refused by the paper scheme at its
    default Dt = 0.05 (one line naming the limit) and runs with ours."""
    with x64():
        for p in (sgr.sgr_params(1e-3, 1e12, protocol="age", x=0.3), sgr.sgr_params(1e-3, 1e-4, protocol="cool")):
            law, fine = sgr.trap_law(p), sgr.trap_law(p, n_times=2 * sgr.N_TIMES)
            assert abs(float(jnp.sum(law.mass)) - 1) < 1e-10 and bool(jnp.all(law.mass >= 0))
            assert abs(float(law.mean()) / float(fine.mean()) - 1) < 1e-3
        # ageing's asymptote <E> = x ln t_w + x (euler_gamma + pi cot(pi x)) holds at 1e12
        age = float(sgr.trap_law(sgr.sgr_params(1e-3, 1e12, protocol="age", x=0.3)).mean())
        assert abs(age - 0.3 * (np.log(1e12) + np.euler_gamma + np.pi / np.tan(0.3 * np.pi))) < 5e-3
        p = sgr.sgr_params(1e-2, 1.01, protocol="quench")
        window = sgr.default_strain_max(p)
        strain = jnp.asarray(save_grid(window, 0.01, 2)[0])
        stress = np.asarray(hom_fn(p, strain, sgr.N_CELLS).stress)
    assert np.all(np.isfinite(stress)) and 15 < window < 40
    assert 0.2 * window < strain[np.argmax(stress)] < 0.8 * window  # peak and drop inside
    with pytest.raises(ValueError, match=r"dt must be < 2 eta/G = 0\.02"):
        jy.run("sgr", 1e-2, 1.5, protocol="quench", eta=0.01, method="paper", streamlines=N, elements=M)
    r = jy.run("sgr", 1e-2, 1.5, protocol="quench", eta=0.01, streamlines=N, elements=M, strain_max=3.0)
    assert r.ok.all() and np.all(np.isfinite(r.stress))


def test_default_windows_end_past_the_peak_for_every_protocol(hom_fn):
    """Each protocol's default window is min(wide, peak + max(3, peak)) (athermal) or
    min(wide, peak + 2) (ageing), wide = 3 + 2 sqrt(2 <E>), peak the first peak of the
    deterministic curve found here on its own grid (0.005 over the wide window); an old
    sample's window is much shorter than the wide one."""
    cases = [sgr.sgr_params(1e-2, 1e6, protocol="age", x=0.3), sgr.sgr_params(1e-2, 1.5, protocol="quench"),
             sgr.sgr_params(1e-2, 1e-2, protocol="cool")]
    with x64():
        for p in cases:
            wide = 3.0 + 2.0 * np.sqrt(2.0 * float(sgr.trap_law(p).mean()))
            strain = jnp.asarray(save_grid(wide, 0.005, 2)[0])
            stress = np.asarray(hom_fn(p, strain, sgr.N_CELLS).stress)
            i = next(j for j in range(1, stress.size - 1) if stress[j] >= stress[j - 1] and stress[j] > stress[j + 1])
            peak = float(strain[i])
            want = min(wide, peak + (2.0 if p.protocol == "age" else max(3.0, peak)))
            assert abs(sgr.default_strain_max(p) - want) < 0.02, (p.protocol, sgr.default_strain_max(p), want)
            if p.protocol == "age":
                assert want < 0.7 * wide


def test_sweep_cost_follows_the_thermal_hops():
    """The sweep's cost order: ageing's cost is the window times (gdot tau0)^(-x), so slow
    shear ranks first at a like window and the registry uses it; the athermal protocols'
    is the window."""
    slow, fast = (sgr.sgr_params(g, 1e4, protocol="age", x=0.3) for g in (1e-4, 1e-2))
    assert sgr.run_cost(slow, 3.0) / sgr.run_cost(fast, 3.0) == pytest.approx(100 ** 0.3, rel=1e-12)
    assert sgr.run_cost(sgr.sgr_params(1e-4, 1.5, protocol="quench"), 3.0) == 3.0
    assert jy.get_model("sgr", {"protocol": "age"}).cost(slow, 3.0) == sgr.run_cost(slow, 3.0)


def test_homogeneous_overshoot_uses_the_exact_steady_stress_whatever_the_window(hom_fn):
    """A deep quench (x0 = 1.1) settles long after its peak and drop: at the end of its
    default window the tail mean is still far above the steady stress.  The homogeneous
    observables take the exact limit sgr.steady_stress instead, so the overshoot is the
    same on the default window and on one twice as long, in the sweep and in jy.run."""
    kw = dict(protocol="quench", banded=False, progress=False, x0=[1.1, 3.0], dstrain=0.01)
    short = jy.phase_diagram("sgr", [1e-2], **kw)
    long = jy.phase_diagram("sgr", [1e-2], strain_max=2 * float(short.strain_max.max()), **kw)
    with x64():
        p = sgr.sgr_params(1e-2, 1.1, protocol="quench")
        exact = float(sgr.steady_stress(p))
        strain = jnp.asarray(save_grid(float(short.strain_max[0, 0]), 0.01, 2)[0])
        stress = np.asarray(hom_fn(p, strain, sgr.N_CELLS).stress)
    tail = stress[-int(0.3 * stress.size):].mean()
    assert tail - exact > 0.2 * (stress.max() - exact)  # the tail mean would be wrong here
    np.testing.assert_allclose(short.steady_stress_hom.values, exact, rtol=1e-12)
    np.testing.assert_allclose(short.overshoot_hom.values, long.overshoot_hom.values, rtol=1e-9)
    assert abs(float(short.overshoot_hom[0, 0]) - (float(obs.peak_stress(stress)) - exact)) < 1e-9
    r = jy.run("sgr", 1e-2, 1.1, protocol="quench", homogeneous=True, dstrain=0.01)
    assert abs(r.summary()["overshoot"] - float(short.overshoot_hom[0, 0])) < 1e-9


_FALLBACK = """
import jaxyield as jy
from jaxyield import sgr
r = jy.run("sgr", 1e-2, 1e3, protocol="age", streamlines=4, elements=500, strain_max=0.2)
assert r.finished.all() and r.config["queue"] == "xla", r.config
# the same step settings as on the native queue, recorded in the run's config
assert {k: r.config[k] for k in sgr.AGE_FAST_DEFAULTS} == sgr.AGE_FAST_DEFAULTS, r.config
p = sgr.sgr_params(1e-2, 1e3, protocol="age", x=0.3)
assert sgr.fast_config(p, {}) == dict(sgr.AGE_FAST_DEFAULTS, queue="xla")
try:
    jy.run("sgr", 1e-2, 1e3, protocol="age", queue="native", streamlines=4, elements=500, strain_max=0.2)
except ValueError as e:
    assert "queue='native' is unavailable here" in str(e), e
else:
    raise AssertionError("queue='native' ran without the kernel")
print("fallback ok")
"""


@pytest.mark.slow
def test_ageing_falls_back_to_the_xla_queue_without_the_kernel():
    """Where the native kernel is unavailable (here: turned off in a fresh process), ageing's
    default runs the XLA queue with the same step settings, and asking for native is a clear
    ValueError.  (The default suite checks the same choice in this process:
    tests/test_native.py::test_auto_takes_the_xla_queue_off_the_cpu.)"""
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAXYIELD_NATIVE="0")
    out = subprocess.run([sys.executable, "-c", _FALLBACK], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "fallback ok" in out.stdout, out.stderr[-2000:]
