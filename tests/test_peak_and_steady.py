"""The one definition of a curve's peak (its first maximum) and of the steady state (exact
for deterministic homogeneous curves, measured and flagged otherwise), checked against
closed forms and constructed curves."""

import numpy as np
import pytest

import jaxyield as jy
from jaxyield import observables as ob


def test_epm_master_overshoot_is_peak_minus_renewal_steady_state_in_any_window():
    """Fig. 5's quantity at its best-annealed slow corner: the master equation's curve keeps
    oscillating (its tail mean is no steady state), so the overshoot is its first peak
    minus the exact renewal steady state, the same for a 3- and a 30-strain window."""
    exact = jy.steady_stress_renewal(1e-4, eta=0.05)
    out = {}
    for window in (3.0, 30.0):
        s = jy.run_epm(1e-4, 0.0562, homogeneous=True, strain_max=window).summary()
        assert s["steady_stress"] == pytest.approx(exact, abs=1e-12)
        assert s["steady_source"] == "exact" and s["steady_settled"] and s["peak_found"]
        out[window] = s
    # the renewal curve's first peak, from its own solve on a grid 10x finer
    g, sig = (np.asarray(a) for a in jy.master_equation_curve(1e-4, 0.0562, 3.0, eta=0.05, n_per_lc=10_000))
    assert out[3.0]["overshoot"] == pytest.approx(float(sig.max()) - exact, abs=1e-3)
    assert out[3.0]["overshoot"] == pytest.approx(out[30.0]["overshoot"], abs=1e-9)
    # the old definition (the mean of the window's last 30%) is off by far more than that
    g3 = g[g <= 3.0]
    tail = sig[g <= 3.0][g3 >= 2.1].mean()
    assert abs((sig.max() - tail) - out[3.0]["overshoot"]) > 0.1


def test_fluidity_homogeneous_steady_state_is_the_closed_form_and_the_label_what_ran():
    s = jy.run_fluidity(1e-3, 1e9, homogeneous=True).summary()
    assert s["steady_stress"] == pytest.approx(1.0 + 1e-3 + 0.05 * 1e-3, rel=1e-12)
    assert s["method"] == "adaptive-tsit5" == jy.get_model("fluidity").homogeneous_methods[0]
    p = jy.fluidity_params(1e-3, 1e9)
    strain = np.linspace(0.0, 40.0, 40001)
    exact = np.asarray(jy.homogeneous_exact(p, strain))
    assert s["peak_stress"] == pytest.approx(float(exact.max()), rel=1e-6)


def test_peak_is_the_first_maximum_and_the_global_one_has_its_own_name():
    """Two maxima, the later one higher (as the EPM's weakly annealed curves): the peak is
    the first (window-independent), max_stress the second; a vertex between grid points is
    found to round-off; noise below PEAK_RTOL does not end the rise."""
    u = np.linspace(0.0, 6.0, 601)
    s = 1.0 - (u - 1.2345) ** 2 / 4 + 3.0 * np.exp(-((u - 4.0) / 0.3) ** 2)
    assert float(ob.max_stress(s)) > float(ob.peak_stress(s))
    pk, at, found = ob.peak(u, s)
    assert found and at == pytest.approx(1.2345, abs=1e-9) and pk == pytest.approx(1.0, abs=1e-12)
    for n in (200, 300, 601):
        assert float(ob.peak_stress(s[:n])) == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(0)
    rising = 1.0 - np.exp(-u) + 2e-4 * rng.standard_normal(u.size)   # rises to its window's end
    pk, at, found = ob.peak(u, rising)
    assert not found and at > 5.0 and pk == pytest.approx(float(rising.max()), abs=1e-3)
    # batches: the same per row, in numpy and jax.numpy
    import jax.numpy as jnp
    both = np.stack([s, rising])
    np.testing.assert_allclose(np.asarray(ob.peak_stress(jnp.asarray(both))), ob.peak_stress(both), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(ob.peak_index(jnp.asarray(both))[1]), [True, False])


def test_measured_steady_state_is_flagged_where_the_tail_still_moves():
    """A curve relaxing as exp(-u/5) from an overshoot of 1: settled in a window of 60
    (the tail's halves differ by 1e-3 of the overshoot), not in a window of 8."""
    for window, settled in ((60.0, True), (8.0, False)):
        u = np.linspace(0.0, window, int(window * 100) + 1)
        s = np.where(u < 1.0, 2.0 * u, 1.0 + np.exp(-(u - 1.0) / 5.0))
        o = ob.summarize(u, s, np.zeros_like(s), tail=0.3)
        assert bool(o["steady_settled"]) is settled, (window, float(ob.steady_drift(s, 0.3)))
    drift = float(ob.steady_drift(s, 0.3))
    assert drift < 0 and abs(drift) > ob.SETTLE_RTOL * float(o["overshoot"])


def test_a_run_whose_window_ends_before_the_peak_is_not_ok():
    """Fluidity at gdot = 1e-3, t_w = 1e9 peaks at strain ~13: a window of 5 ends on the
    rise.  The run is WINDOW, the values read at the peak are None, the others stay."""
    r = jy.run_fluidity(1e-3, 1e9, homogeneous=True, strain_max=5.0)
    s = r.summary()
    assert s["status"] == "WINDOW" and s["ok"] is False and s["failures"] == {"WINDOW": 1}
    for k in ("peak_stress", "strain_at_peak", "overshoot", "S_max", "B_max", "peak_found"):
        assert s[k] is None, k
    assert s["max_stress"] == pytest.approx(float(r.stress[0, -1]), rel=1e-12)
    assert s["steady_stress"] is not None and "WINDOW" in r.failure_message()
    # the same point with the model's window resolves it
    full = jy.run_fluidity(1e-3, 1e9, homogeneous=True).summary()
    assert full["status"] == "OK" and full["strain_at_peak"] > 5.0


def test_a_curve_without_overshoot_is_resolved_and_saves_too_coarse_are_not():
    u = np.linspace(0.0, 40.0, 4001)
    plateau = 1.0 - np.exp(-u)  # rises to its steady state, never falls
    assert bool(ob.peak_resolved(plateau)) and not bool(ob.peak_index(plateau)[1])
    assert not bool(ob.peak_resolved(plateau[:150]))  # cut on the rise
    over = 1.0 + 0.5 * u * np.exp(-u / 2.0)
    assert bool(ob.peak_resolved(over))
    coarse = over[::1000]  # saves every strain 10: the overshoot at 2 is stepped over
    assert not bool(ob.peak_resolved(coarse))


def test_sweep_homogeneous_overshoot_uses_the_exact_steady_state():
    ds = jy.phase_diagram("epm", [1e-4, 1e-2], ltilde=[0.0562, 0.3], banded=False, progress=False)
    for i, g in enumerate(ds.gdot.values):
        exact = jy.steady_stress_renewal(float(g), eta=0.05)
        np.testing.assert_allclose(ds.steady_stress_hom.values[i], exact, rtol=1e-12)
        np.testing.assert_allclose(ds.overshoot_hom.values[i], ds.peak_stress_hom.values[i] - exact, rtol=1e-12)
    assert np.all(ds.steady_settled_hom.values == 1) and np.all(ds.peak_found_hom.values == 1)


def test_a_drop_within_one_save_is_not_refined_as_a_parabola():
    """A brittle failure: the stress rises smoothly and falls by a third within one save.
    The peak is the sampled maximum, not the vertex of a parabola through the drop (which
    would stand 4% above every saved point)."""
    u = np.linspace(0.0, 2.0, 201)
    s = np.where(u <= 1.0, 1.3 - 0.05 * (u - 1.05) ** 2 / 0.05, 0.85)
    assert float(ob.peak_stress(s)) == float(s.max())
    smooth = 1.3 - (u - 1.0234) ** 2
    assert float(ob.peak_stress(smooth)) == pytest.approx(1.3, abs=1e-12)


def test_cli_run_reports_a_window_before_the_peak_as_a_failure(capsys):
    import json

    from jaxyield.cli import main

    assert main(["run", "fluidity", "--gdot", "1e-3", "--tw", "1e9", "--homogeneous", "--strain-max", "5",
                 "--json"]) == 1
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert d["status"] == "WINDOW" and d["peak_stress"] is None and d["steady_source"] == "exact"
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxyield: error: 1 of 1 seed(s) failed: the window ends before")
