"""CLI contract (JSON keys, curve files, one-line errors) and observables on known curves."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import observables as ob
from jaxyield.cli import main

KEYS = {"model", "gdot", "tw", "peak_stress", "strain_at_peak", "steady_stress", "overshoot",
        "S_max", "B_max", "n_seeds", "n_steps", "wall_s", "compile_s"}


def test_json_and_out_file(capsys, tmp_path):
    out = tmp_path / "c.npz"
    rc = main(["run", "fluidity", "--gdot", "1e-2", "--tw", "1e6", "--grid", "48", "--seeds", "3",
               "--strain-max", "40", "--json", "--out", str(out)])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert KEYS <= set(d) and {"S_max_std", "B_max_std"} <= set(d)
    assert d["n_seeds"] == 3 and d["tw"] == 1e6 and d["model"] == "fluidity"
    f = np.load(out)
    assert f["stress"].shape == (3, f["strain"].shape[0]) and f["banding"].shape == f["stress"].shape
    meta = json.loads(str(f["meta"]))
    assert meta["gdot"] == 0.01 and "columns" in meta
    assert np.max(f["stress"]) == pytest.approx(d["peak_stress"], rel=0.05)


def test_homogeneous_csv(capsys, tmp_path):
    out = tmp_path / "h.csv"
    assert main(["run", "fluidity", "--gdot", "1e-3", "--tw", "1e9", "--homogeneous", "--json",
                 "--out", str(out)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_seeds"] == 1 and "S_max_std" not in d
    data = np.loadtxt(out, delimiter=",")
    p = jy.fluidity_params(1e-3, 1e9)
    np.testing.assert_allclose(data[:, 1], np.asarray(jy.homogeneous_exact(p, data[:, 0])), rtol=1e-6)


@pytest.mark.parametrize("args", [
    ["--gdot", "0", "--tw", "1e6"], ["--gdot", "-1e-3", "--tw", "1e6"],
    ["--gdot", "1e-3", "--tw", "-1"], ["--gdot", "1e-3", "--tw", "1e6", "--eta", "0"],
    ["--gdot", "nan", "--tw", "1e6"], ["--gdot", "1e-3", "--tw", "inf"],
    ["--gdot", "1e-3", "--tw", "1e6", "--frobnicate"], ["--gdot", "x", "--tw", "1"],
    ["--gdot", "1e-3", "--tw", "1e6", "--grid", "1"], ["--gdot", "1e-3", "--tw", "1e6", "--seeds", "0"],
    ["--gdot", "1e-3", "--tw", "1e6", "--method", "rk4"], ["--tw", "1e6"],
    ["--gdot", "1e-3", "--tw", "1e6", "--strain-max", "-2"], ["--gdot", "1e-3", "--tw", "1e6", "--l0", "-1"],
])
def test_bad_input_one_line_exit_2(capsys, args):
    assert main(["run", "fluidity", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxyield: error: ") and err.count("\n") == 1
    assert "Traceback" not in err


def test_console_script_exit_status():
    r = subprocess.run([sys.executable, "-m", "jaxyield", "run", "fluidity", "--gdot", "-1", "--tw", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "gdot" in r.stderr


def test_python_api_errors_name_the_argument():
    with pytest.raises(ValueError, match="gdot"):
        jy.fluidity_params(0.0, 1.0)
    with pytest.raises(ValueError, match="tw"):
        jy.run_fluidity(1e-3, float("nan"))
    with pytest.raises(ValueError, match="seeds"):
        jy.run_fluidity(1e-3, 1e6, seeds=0)


def test_observables_on_known_curves():
    strain = np.linspace(0, 10, 1001)
    # a triangle: rises with slope 2 to strain 4, falls with slope -3 to 1, then flat
    stress = np.where(strain < 4, 2 * strain, np.maximum(8 - 3 * (strain - 4), 1.0))
    # a kink is no parabola: its sampled value is the peak
    assert float(ob.peak_stress(stress)) == pytest.approx(8.0, abs=1e-12)
    assert float(ob.max_stress(stress)) == 8.0
    assert float(ob.s_max(strain, stress)) == pytest.approx(3.0)
    assert float(ob.steady_stress(stress)) == pytest.approx(1.0)
    assert float(ob.overshoot(stress)) == pytest.approx(7.0)
    assert float(ob.s_max(strain, strain)) == 0.0  # never falls
    # parabola peak between grid points is found exactly
    para = 5 - (strain - 3.337) ** 2
    assert float(ob.strain_at_peak(strain, para)) == pytest.approx(3.337, abs=1e-9)
    # broadcasting over seeds
    two = np.stack([stress, 2 * stress])
    np.testing.assert_allclose(np.asarray(ob.s_max(strain, two)), [3.0, 6.0])


def test_drop_in_one_save_tells_a_resolved_drop_from_a_step():
    """The triangle's drop of 7 over strain 7/3 spreads over 233 saves of 0.01 (share
    0.03/7 per save); a step of 7 within one save is all in it; a rising curve has no
    drop; the same in jax.numpy (jit) and over a batch."""
    strain = np.linspace(0, 10, 1001)
    tri = np.where(strain < 4, 2 * strain, np.maximum(8 - 3 * (strain - 4), 1.0))
    step = np.where(strain < 4.005, 2 * np.minimum(strain, 4.0), 1.0)
    share = np.asarray(ob.drop_in_one_save(strain, np.stack([tri, step, strain])))
    np.testing.assert_allclose(share, [0.03 / 7, 1.0, 0.0], rtol=1e-9, atol=1e-12)
    on_device = jax.jit(ob.drop_in_one_save)(jnp.asarray(strain), jnp.asarray(np.stack([tri, step])))
    np.testing.assert_allclose(np.asarray(on_device), share[:2], rtol=1e-12)
    # a drop that the save grid resolves: the share falls as the grid refines (about 1/n)
    for n in (11, 101, 1001):
        g = np.linspace(0, 1, n)
        assert abs(float(ob.drop_in_one_save(g, np.cos(np.pi * g))) - np.pi / 2 / (n - 1)) < 2.0 / (n - 1) ** 2


def test_banding_measures():
    g = np.array([[1.0, 2.0, 3.0, 2.0]])
    assert float(ob.banding_range(g, 2.0)[0]) == pytest.approx(1.0)
    assert float(ob.banding_variance(g, 2.0)[0]) == pytest.approx(np.var(g) / 4)
    assert float(ob.banding_std(g, 2.0)[0]) == pytest.approx(np.std(g) / 2)
