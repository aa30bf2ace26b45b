"""The honest-failure contract at its edges: windows that miss the peak, inputs past what
the numerics resolve, flags a method does not read, outputs that cannot be written."""

import json
import os
import time

import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield.fluidity import default_strain_max, fluidity_params, homogeneous_exact, steady_value
from jaxyield.results import Curves, Run, Status

FL = ["run", "fluidity", "--homogeneous", "--gdot", "1e-2", "--tw", "1e4"]


def _one_error(capsys, argv, rc=2):
    got = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert got == rc and len(err) == 1 and err[0].startswith("jaxyield: error:"), (argv, got, err)
    return err[0]


@pytest.mark.parametrize("gdot", [1e-6, 1e-2, 10.0, 1e3])
@pytest.mark.parametrize("tw", [1e-3, 1e6, 1e14, 1e20])
def test_fluidity_default_window_holds_the_peak_and_its_drop(gdot, tw):
    """On the closed form: the default window ends past the peak, where at least 90% of the
    overshoot has relaxed (so S_max, read on the drop, is inside)."""
    from jaxyield._runtime import x64

    with x64():
        p = fluidity_params(gdot, tw)
        sm = default_strain_max(p)
        g = np.linspace(0.0, sm, 200_001)
        s = np.asarray(homogeneous_exact(p, g))
    i = int(np.argmax(s))
    assert i < g.size - 1, (gdot, tw, sm)
    steady = float(steady_value(p))
    over = s[i] - steady
    if over > 1e-6 * steady:
        assert s[-1] - steady <= 0.1 * over, (gdot, tw, sm, s[i], s[-1], steady)


def test_window_before_the_peak_at_high_rate_is_a_failure_and_the_default_is_not(capsys):
    """gdot = 10, t_w = 1e14 peaks at strain 317: a window of 310 ends on the rise."""
    argv = ["run", "fluidity", "--homogeneous", "--gdot", "10", "--tw", "1e14", "--json"]
    assert cli.main(argv) == 0
    ok = json.loads(capsys.readouterr().out)
    assert ok["status"] == "OK" and 316 < ok["strain_at_peak"] < 319 and ok["overshoot"] > 290
    assert cli.main(argv + ["--strain-max", "310"]) == 1
    cap = capsys.readouterr()
    short = json.loads(cap.out)
    assert short["status"] == "WINDOW" and short["overshoot"] is None and "WINDOW" in cap.err


@pytest.mark.parametrize("extra", [["--dstrain", "4", "--strain-max", "40"], ["--strain-max", "0.5"]])
def test_coarse_saves_or_a_short_window_are_not_reported_as_a_peak(capsys, extra):
    assert cli.main(FL + ["--tw", "1e8", "--json"] + extra) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "WINDOW" and d["ok"] is False and d["peak_stress"] is None


@pytest.mark.parametrize("argv, words", [
    (FL + ["--strain-max", "1e-6"], "strain_max must be at least two save spacings"),
    (FL + ["--dstrain", "100"], "strain_max must be at least two save spacings"),
    (FL + ["--method", "paper"], "method must be one of adaptive-tsit5"),
    (["run", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--method", "paper", "--rtol", "1e-6"], "rtol"),
    (["run", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--method", "paper", "--scheme", "euler"], "scheme"),
    (["run", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--dt", "0.01"], "dt (--dt) does not apply to method fast"),
    (FL + ["--streamlines", "10"], "a deterministic curve"),
    (FL + ["--seeds", "3"], "deterministic"),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--dt", "0.01"], "method fast"),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--method", "paper", "--h-max", "1"], "h_max"),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--method", "paper", "--max-steps", "9"], "max_steps"),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--homogeneous", "--elements", "100"], "deterministic"),
    (["run", "sgr", "--protocol", "quench", "--gdot", "1e-2", "--x0", "1.5", "--homogeneous", "--elements", "9"],
     "deterministic"),
    (["stability", "fluidity", "--gdot", "1e-2", "--tw", "1e6", "--seeds", "2"], "--banded"),
    (["stability", "epm", "--gdot", "1e-2", "--ltilde", "0.1", "--dt", "0.01"], "--banded"),
    (["run", "sgr", "--protocol", "age", "--gdot", "1e-2", "--tw", "1e300", "--homogeneous"], "tw must be <="),
    (["run", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--delta", "1e300"], "delta must be in"),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "1e6", "--homogeneous"], "ltilde must be <="),
    (["run", "epm", "--gdot", "1e-2", "--ltilde", "1e6"], "saved points"),
    (["phase-diagram", "fluidity", "--gdot", "1e-5:1e-1:10000", "--tw", "1e2:1e12:10000", "--out", "x"],
     "at most 100000 points"),
])
def test_refused_before_any_computing_in_one_line(capsys, tmp_path, argv, words):
    t0 = time.perf_counter()
    line = _one_error(capsys, [a.replace("x", str(tmp_path / "pd")) if a == "x" else a for a in argv])
    assert words in line, line
    assert time.perf_counter() - t0 < 20.0  # refused, not planned or computed first


def test_output_paths_are_checked_before_the_run(capsys, tmp_path):
    (tmp_path / "afile").write_text("x")
    for out, words in ((tmp_path / "missing" / "f.npz", "does not exist"), (tmp_path, "is a folder"),
                       (tmp_path / "f.txt", ".npz or .csv")):
        assert words in _one_error(capsys, FL + ["--out", str(out)])
    assert "a file is in the way" in _one_error(capsys, [
        "phase-diagram", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--out", str(tmp_path / "afile")])
    assert "a file is in the way" in _one_error(capsys, [
        "phase-diagram", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--out", str(tmp_path / "afile" / "pd")])
    assert "does not exist" in _one_error(capsys, [
        "stability", "fluidity", "--gdot", "1e-2", "--tw", "1e6", "--plot", str(tmp_path / "no" / "x.png")])


@pytest.mark.skipif(os.geteuid() == 0, reason="permissions do not bind root")
def test_unwritable_store_is_refused(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert "permission" in _one_error(capsys, [
            "phase-diagram", "fluidity", "--gdot", "1e-2", "--tw", "1e4", "--out", str(ro / "pd")]).lower()
    finally:
        ro.chmod(0o700)


def test_plot_to_a_missing_folder_is_one_line(capsys, tmp_path):
    store = tmp_path / "pd"
    jy.phase_diagram("fluidity", [1e-2], tw=[1e4], banded=False, progress=False, store=store)
    assert "does not exist" in _one_error(capsys, ["plot", str(store), "--out", str(tmp_path / "no" / "x.png")])


def test_failed_seeds_are_written_as_nan_with_their_status(tmp_path):
    from jaxyield._runtime import x64

    with x64():
        p = fluidity_params(1e-2, 1e4)
    u = np.linspace(0.0, 20.0, 201)
    good = 1.0 - np.exp(-u)
    stress = np.stack([good, np.where(u > 5, np.inf, good)])
    curves = Curves(u, stress, np.zeros_like(stress), np.array([10, 10]), np.array([0, Status.NONFINITE], np.int32))
    run = Run("fluidity", p, curves, config={}, wall_s=0.0, compile_s=0.0, tail=0.1, reported=("gdot", "tw"),
              banding_measure="banding_range")
    for name in ("c.csv", "c.npz"):
        path = tmp_path / name
        cli.write_curves(path, run, run.summary())
        arrays, meta = cli.read_curves(path)
        np.testing.assert_array_equal(arrays["stress"][0], good)
        assert np.isnan(arrays["stress"][1]).all() and not np.isinf(arrays["stress"]).any()
        assert meta["seed_status"] == ["OK", "NONFINITE"]
    assert "inf" not in (tmp_path / "c.csv").read_text().lower().replace("info", "")


def test_sgr_ageing_up_to_its_limit_still_ages():
    """Below the refused range the peak keeps growing with t_w (the grid holds the law)."""
    from jaxyield.sgr import AGE_MARGIN, TAIL

    top = float(np.exp((TAIL - AGE_MARGIN) / 0.3))
    peaks = [jy.run("sgr", 1e-2, tw, protocol="age", homogeneous=True).summary()["peak_stress"]
             for tw in (top / 1e8, top / 1e4, top)]
    assert peaks[0] < peaks[1] < peaks[2], peaks
    with pytest.raises(ValueError, match="tw must be <="):
        jy.sgr_params(1e-2, top * 1.01, protocol="age")


def test_declared_option_defaults_are_the_ones_the_runs_use():
    """Option.default (what a sweep drops as "not given") equals the model runner's own
    default, or the fast stepper's FAST_DEFAULTS where the signature says None."""
    import inspect

    from jaxyield import epm, fluidity, sgr

    modules = {"fluidity": fluidity, "epm": epm, "sgr-quench": sgr, "sgr-age": sgr, "sgr-cool": sgr}
    checked = 0
    for name, module in modules.items():
        m = jy.get_model(name)
        sig = inspect.signature(m.runner).parameters
        for opt in m.options:
            if opt.default is None:
                continue
            own = sig[opt.name].default if opt.name in sig else None
            used = own if own is not None else getattr(module, "FAST_DEFAULTS", {})[opt.name]
            assert used == opt.default, (name, opt.name, used, opt.default)
            checked += 1
    assert checked >= 20
