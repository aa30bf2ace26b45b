"""Phase diagrams (jaxyield.phase_diagram, the store, the CLI): against points run one by
one, across devices and Dask workers, through a kill and a resume."""

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield.sweep import SweepStore, parse_values

# the EPM sizes the other EPM tests use (shared compiled kernels where the shapes agree)
EPM = dict(streamlines=4, elements=500, strain_max=2.0)
GDOT, LTILDE, SEEDS = [1e-2, 1e-3], [0.1, 0.3], 2
CLI_EPM = ["phase-diagram", "epm", "--gdot", "1e-2,1e-3", "--ltilde", "0.1,0.3", "--seeds", "2",
           "--streamlines", "4", "--elements", "500", "--strain-max", "2", "--quiet"]
OBS = ("S_max", "B_max", "peak_stress", "strain_at_peak", "steady_stress", "overshoot", "drop_in_one_save")


@pytest.fixture(scope="module")
def epm_diagram():
    return jy.phase_diagram("epm", GDOT, ltilde=LTILDE, seeds=SEEDS, progress=False, **EPM)


def _load(path, ref):
    """A store's Dataset (coordinates ascending) on the reference's coordinate order."""
    return jy.load(path).sel(gdot=ref.gdot.values, ltilde=ref.ltilde.values)


def _cli(args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "jaxyield", *args], capture_output=True, text=True,
                          env=dict(os.environ, **(env or {})), **kw)


def test_epm_diagram_equals_points_run_one_by_one_bitwise(epm_diagram):
    ds = epm_diagram
    assert dict(ds.sizes) == {"gdot": 2, "ltilde": 2, "seed": 2}
    assert ds.attrs["n_computed"] == 8 and ds.attrs["w"] == 0.05 and ds.attrs["jaxyield_version"]
    for g in GDOT:
        for l in LTILDE:
            run = jy.run("epm", g, l, seeds=SEEDS, **EPM)
            o = run.observables()
            cell = ds.sel(gdot=g, ltilde=l)
            for k in OBS:
                # the fast stepper runs batch members one after another: same code, same bits
                np.testing.assert_array_equal(cell[k].values, o[k], err_msg=k)
            np.testing.assert_array_equal(cell.n_steps.values, run.n_steps)
            hom = jy.run("epm", g, l, homogeneous=True, strain_max=EPM["strain_max"], dstrain=0.005)
            # the master equation on the save grid: its overshoot within interpolation error
            assert abs(float(cell.overshoot_hom) - hom.observables()["overshoot"][0]) < 2e-3
    assert (ds.status == 0).all() and int(ds.n_failed.sum()) == 0


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_fluidity_diagram_equals_points_to_rounding():
    """Lockstep vmap over members of other parameters: XLA vectorises differently than over
    one point's seeds, so results agree to rounding (1e-13 at the start), amplified by the
    banding instability in a brittle drop; the ductile point agrees closely, and every
    member takes the same steps."""
    kw = dict(streamlines=48)
    ds = jy.phase_diagram("fluidity", [1e-2], tw=[1e3, 1e8], seeds=3, progress=False, **kw)
    for tw, rtol in ((1e3, 1e-7), (1e8, 1e-3)):
        run = jy.run("fluidity", 1e-2, tw, seeds=3, **kw)
        o = run.observables()
        cell = ds.sel(gdot=1e-2, tw=tw)
        for k in OBS:
            np.testing.assert_allclose(cell[k].values, o[k], rtol=rtol, atol=1e-9, err_msg=f"{k} tw={tw}")
        np.testing.assert_array_equal(cell.n_steps.values, run.n_steps)
        hom = jy.run("fluidity", 1e-2, tw, homogeneous=True)
        np.testing.assert_allclose(float(cell.overshoot_hom), hom.observables()["overshoot"][0], rtol=1e-6)
    # the brittle point bands, the ductile one does not
    assert ds.B_max.sel(tw=1e8).min() > 10 * ds.B_max.sel(tw=1e3).max()


@pytest.mark.slow  # a fresh process compiling for two devices (25-35 s); tests/test_sweep_pool.py checks the pool's logic
def test_two_host_devices_give_the_same_numbers(epm_diagram, tmp_path):
    r = _cli(CLI_EPM + ["--devices", "2", "--json", "--out", str(tmp_path / "d2")],
             env={"XLA_FLAGS": ""}, timeout=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ds = _load(tmp_path / "d2", epm_diagram)
    # members split over two devices: equal to rounding (summation order), not bitwise
    np.testing.assert_allclose(ds.S_max.values, epm_diagram.S_max.values, rtol=1e-12)
    np.testing.assert_allclose(ds.B_max.values, epm_diagram.B_max.values, rtol=1e-12)
    np.testing.assert_allclose(out["S_max"], epm_diagram.S_max.mean("seed").values, rtol=1e-12)
    assert out["n_computed"] == 8
    np.testing.assert_array_equal(ds.n_steps.values, epm_diagram.n_steps.values)


def test_dask_local_cluster_gives_the_same_numbers(epm_diagram, tmp_path):
    pytest.importorskip("dask.distributed")
    ds = jy.phase_diagram("epm", GDOT, ltilde=LTILDE, seeds=SEEDS, progress=False, workers=2,
                          store=tmp_path / "dask", **EPM)
    assert ds.attrs["scheduler"].startswith("tcp://")
    for k in OBS:
        np.testing.assert_array_equal(ds[k].values, epm_diagram[k].values, err_msg=k)
    assert len(os.listdir(tmp_path / "dask" / "chunks")) >= 2  # results landed in the store


def test_killed_sweep_resumes_without_recomputing(epm_diagram, tmp_path):
    store = tmp_path / "killed"
    args = CLI_EPM + ["--devices", "1", "--chunk-size", "1", "--out", str(store)]
    p = subprocess.Popen([sys.executable, "-m", "jaxyield", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    chunks = store / "chunks"
    deadline = time.time() + 180
    while time.time() < deadline and p.poll() is None:
        if chunks.is_dir() and any(f.startswith("banded-") for f in os.listdir(chunks)):
            break
        time.sleep(0.02)
    time.sleep(random.Random(7).uniform(0.0, 0.3))
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = SweepStore.open(store).records("banded")  # every file left behind reads whole
    n_done = len(done["key"])
    assert n_done >= 1
    r = _cli(args + ["--json"], timeout=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["n_reused"] == n_done and out["n_computed"] == 8 - n_done
    ds = _load(store, epm_diagram)
    for k in OBS:
        np.testing.assert_array_equal(ds[k].values, epm_diagram[k].values, err_msg=k)
    # a third run computes nothing
    again = jy.phase_diagram("epm", GDOT, ltilde=LTILDE, seeds=SEEDS, progress=False, store=store, **EPM)
    assert again.attrs["n_computed"] == 0 and again.attrs["n_reused"] == 8


def test_memory_budget_chunks_and_no_recompilation(epm_diagram):
    # a budget that holds one member a chunk: chunked, not crashed; same numbers
    per, fixed = jy.get_model("epm").member_bytes("fast", 4, dict(elements=500), 2049)
    with jy.count_compilations() as n:
        ds = jy.phase_diagram("epm", GDOT, ltilde=LTILDE, seeds=SEEDS, progress=False,
                              memory_budget=fixed + 1.5 * per, chunk_size=8, **EPM)
    assert ds.attrs["chunk_size"] == 1 and ds.attrs["n_chunks"] == 8
    # one banded kernel of chunk size 1 (and one homogeneous solve) for all eight chunks
    assert n[0] <= 2
    np.testing.assert_array_equal(ds.S_max.values, epm_diagram.S_max.values)
    # new points of the same sweep shape: nothing compiles
    with jy.count_compilations() as n:
        jy.phase_diagram("epm", [3e-3, 2e-2], ltilde=[0.2, 0.15], seeds=SEEDS, progress=False, **EPM)
    assert n[0] == 0
    with pytest.raises(ValueError, match="memory_budget"):
        jy.phase_diagram("epm", GDOT, ltilde=LTILDE, memory_budget=2e6, progress=False,
                         streamlines=20, elements=80_000)


def test_failed_members_are_recorded_not_averaged(epm_diagram, tmp_path):
    steps = epm_diagram.n_steps.values
    cap = int((steps.min() + steps.max()) // 2)  # some members run out of steps
    args = CLI_EPM + ["--devices", "1", "--max-steps", str(cap), "--json", "--out", str(tmp_path / "f")]
    import contextlib
    import io

    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        rc = cli.main(args)
    assert rc == 1
    assert "MAX_STEPS" in err.getvalue() and len(err.getvalue().strip().splitlines()) == 1
    ds = _load(tmp_path / "f", epm_diagram)
    failed = ds.status.values == jy.Status.MAX_STEPS
    assert failed.any() and (~failed).any()
    assert np.array_equal(failed, steps > cap - 1) or np.array_equal(failed, steps >= cap)
    assert np.isnan(ds.S_max.values[failed]).all() and np.isfinite(ds.S_max.values[~failed]).all()
    assert (ds.n_failed.values == failed.sum(-1)).all()
    out = json.loads(buf.getvalue())
    means = ds.S_max.mean("seed").values  # over the good seeds; null where none is good
    for got, want in zip(np.ravel(np.array(out["S_max"], dtype=float)), means.ravel()):
        assert (np.isnan(want) and np.isnan(got)) or got == pytest.approx(want)
    np.testing.assert_array_equal(ds.S_max.values[~failed], epm_diagram.S_max.values[~failed])


@pytest.mark.parametrize("args, message", [
    (["--gdot", "1e-1:1e-5:0"], "count n"),
    (["--gdot", "1e-1:1e-5"], "a:b:n"),
    (["--gdot", "a:b:3"], "must be a number"),
    (["--gdot=-1e-3,1e-2"], "gdot must be in"),
    (["--ltilde", "0.1,0.1"], "must not repeat"),
    (["--seeds", "0"], "seeds"),
    (["--memory-budget", "10"], "memory_budget"),
    (["--method", "rk4"], "method must be one of"),
])
def test_cli_bad_input_one_line_exit_2(args, message, capsys, tmp_path):
    base = ["phase-diagram", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--quiet", "--out", str(tmp_path / "x")]
    rc = cli.main(base + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err


def test_cli_unknown_model_and_annealing_name(capsys, tmp_path):
    for args in (["phase-diagram", "sgr-typo", "--gdot", "1e-2", "--x0", "1", "--out", str(tmp_path)],
                 ["phase-diagram", "fluidity", "--gdot", "1e-2", "--ltilde", "0.1", "--out", str(tmp_path)]):
        rc = cli.main(args)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, err


def test_store_refuses_other_settings(epm_diagram, tmp_path, capsys):
    store = tmp_path / "s"
    jy.phase_diagram("epm", [1e-2], ltilde=[0.3], seeds=1, progress=False, store=store, **EPM)
    with pytest.raises(ValueError, match="w: stored 0.05, now 0.1"):
        jy.phase_diagram("epm", [1e-2], ltilde=[0.3], seeds=1, progress=False, store=store, w=0.1, **EPM)
    rc = cli.main(["phase-diagram", "epm", "--gdot", "1e-2", "--ltilde", "0.3", "--seeds", "2",
                   "--streamlines", "4", "--elements", "500", "--strain-max", "2", "--quiet", "--out", str(store)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "seeds: stored 1, now 2" in err[0]
    # the store is plain data: no pickle anywhere
    for f in os.listdir(store / "chunks"):
        with np.load(store / "chunks" / f, allow_pickle=False) as z:
            assert all(z[k].dtype != object for k in z.files)


def test_store_written_before_drop_in_one_save_still_loads(epm_diagram, tmp_path):
    store = tmp_path / "old"
    ds = jy.phase_diagram("epm", [1e-2], ltilde=LTILDE, seeds=1, progress=False, store=store, **EPM)
    files = sorted(f for f in os.listdir(store / "chunks") if f.startswith("banded-"))
    with np.load(store / "chunks" / files[0], allow_pickle=False) as z:  # as a store written before the observable existed
        old = {k: z[k] for k in z.files if k != "drop_in_one_save"}
        stripped = set(np.ravel(z["annealing"]).tolist())
    np.savez(store / "chunks" / files[0], **old)
    back = jy.load(store)
    for l in LTILDE:
        cell, ref = back.sel(gdot=1e-2, ltilde=l), ds.sel(gdot=1e-2, ltilde=l)
        np.testing.assert_array_equal(cell.S_max.values, ref.S_max.values)
        if l in stripped:
            assert np.isnan(cell.drop_in_one_save.values).all()
        else:
            np.testing.assert_array_equal(cell.drop_in_one_save.values, ref.drop_in_one_save.values)
    assert stripped


def test_plot_marks_drops_within_one_save(epm_diagram):
    from jaxyield.plotting import phase_diagram_figure, unresolved_drops

    ds = epm_diagram.copy(deep=True)
    share = np.full(ds.drop_in_one_save.shape, 0.1)
    share[1, 0, :] = [0.9, 0.7]    # one point resolved by one save in both seeds
    share[0, 1, :] = [0.9, np.nan]  # a failed seed is left out of the mean
    ds["drop_in_one_save"] = (ds.drop_in_one_save.dims, share)
    want = np.zeros((2, 2), bool)
    want[1, 0] = want[0, 1] = True
    np.testing.assert_array_equal(unresolved_drops(ds), want)
    fig = phase_diagram_figure(ds)
    marks = [ln for ax in fig.axes[:4] for ln in ax.lines if ln.get_marker() == "x"]
    assert len(marks) == 2 and all(len(ln.get_xdata()) == 2 for ln in marks)
    assert not unresolved_drops(epm_diagram.drop_vars("drop_in_one_save")).any()
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_parse_values_ranges_and_lists():
    np.testing.assert_allclose(parse_values("gdot", "1e-5:1e-1:5"), [1e-5, 1e-4, 1e-3, 1e-2, 1e-1])
    np.testing.assert_allclose(parse_values("tw", "1e2,1e4"), [1e2, 1e4])
    np.testing.assert_allclose(parse_values("tw", "3:3:1"), [3.0])
    from jaxyield.sweep.plan import _values

    np.testing.assert_allclose(_values("gdot", "1e-3:1e-1:3"), [1e-3, 1e-2, 1e-1])  # the API takes strings too


def test_plot_draws_both_maps(epm_diagram, tmp_path):
    from jaxyield.plotting import phase_diagram_figure

    fig = phase_diagram_figure(epm_diagram)
    meshes = [c for ax in fig.axes[:4] for c in ax.collections if hasattr(c, "get_array")]
    assert len(fig.axes) == 4  # two maps, two colour bars
    assert any(np.ma.count(m.get_array()) == 4 for m in meshes)
    import matplotlib.pyplot as plt

    plt.close(fig)


def _synthetic(m=4.5, slope=-1.0, noise=0.0, seeds=6):
    """A Dataset whose log B_max is linear in log t_w and crosses 10 at t_w* = (10^m / gdot)^(-1/slope)."""
    import xarray as xr

    gdot = np.geomspace(1e-5, 1e-1, 5)
    tw = np.geomspace(1e2, 1e14, 13)
    star = 10.0 ** ((np.log10(gdot) - m) / slope)
    rng = np.random.default_rng(3)
    logb = 1.0 + 0.8 * (np.log10(tw)[None, :, None] - np.log10(star)[:, None, None]) \
        + noise * rng.standard_normal((5, 13, seeds))
    ds = xr.Dataset({"B_max": (("gdot", "tw", "seed"), 10.0 ** logb)},
                    coords=dict(gdot=gdot, tw=tw, seed=np.arange(seeds)), attrs=dict(annealing="tw"))
    return ds, star


def test_crossover_recovers_a_known_line():
    ds, star = _synthetic()
    np.testing.assert_allclose(jy.crossover(ds, level=10.0), star, rtol=1e-10)
    fit = jy.fit_crossover(ds, gdot_max=1.0, n_boot=50)
    assert fit["m"] == pytest.approx(4.5, abs=1e-10) and fit["slope"] == pytest.approx(-1.0, abs=1e-10)
    assert fit["m_std"] == pytest.approx(0.0, abs=1e-10)  # identical seeds: no spread
    # a line of another slope is fitted as such; m is then the mean of log10(gdot t_w*)
    ds2, star2 = _synthetic(m=4.0, slope=-0.5)
    assert jy.fit_crossover(ds2, gdot_max=1.0, n_boot=10)["slope"] == pytest.approx(-0.5, abs=1e-9)


def test_crossover_bootstrap_error_matches_the_seed_scatter():
    # noise sigma on log10 B of each seed, slope 0.8 per decade: a row's crossover
    # log10 t_w has std sigma / (0.8 sqrt(S)); m averages 5 rows of it
    sigma, seeds = 0.2, 8
    ds, _ = _synthetic(noise=sigma, seeds=seeds)
    fit = jy.fit_crossover(ds, gdot_max=1.0, n_boot=400, seed=1)
    expected = sigma / 0.8 / np.sqrt(seeds) / np.sqrt(5)
    assert 0.6 * expected < fit["m_std"] < 1.6 * expected
    assert abs(fit["m"] - 4.5) < 4 * expected


def test_homogeneous_only_diagram(epm_diagram):
    ds = jy.phase_diagram("epm", GDOT, ltilde=LTILDE, banded=False, progress=False, **EPM)
    np.testing.assert_array_equal(ds.overshoot_hom.values, epm_diagram.overshoot_hom.values)
    assert np.isnan(ds.S_max.values).all() and (ds.status == -1).all() and int(ds.n_failed.sum()) == 0


def test_pairs_run_only_those_cells(epm_diagram):
    """pairs: the chosen cells equal the full grid's (same keys, same bits); the others are
    not run; a pair off the grid is refused in one line."""
    pairs = [(GDOT[0], LTILDE[1]), (GDOT[1], LTILDE[0])]
    ds = jy.phase_diagram("epm", GDOT, ltilde=LTILDE, seeds=SEEDS, pairs=pairs, progress=False, **EPM)
    assert ds.attrs["n_computed"] == 2 * SEEDS
    for g in GDOT:
        for l in LTILDE:
            cell, ref = ds.sel(gdot=g, ltilde=l), epm_diagram.sel(gdot=g, ltilde=l)
            if (g, l) in pairs:
                np.testing.assert_array_equal(cell.S_max.values, ref.S_max.values)
                np.testing.assert_array_equal(cell.overshoot_hom.values, ref.overshoot_hom.values)
                assert int(cell.n_done) == SEEDS
            else:
                assert (cell.status == -1).all() and np.isnan(cell.S_max.values).all() and int(cell.n_done) == 0
    with pytest.raises(ValueError, match="pairs: .* is not a cell of the grid"):
        jy.phase_diagram("epm", GDOT, ltilde=LTILDE, pairs=[(GDOT[0], 0.2)], progress=False, **EPM)
    with pytest.raises(ValueError, match="pairs must be"):
        jy.phase_diagram("epm", GDOT, ltilde=LTILDE, pairs=[(GDOT[0],)], progress=False, **EPM)
