"""scripts/fig_sgr_planes.py end to end at a tiny size, and ``jaxyield plot`` on its store."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow  # 33 s of a subprocess's compiles: kept out of the 10-minute suite
def test_quick_plane_script_and_cli_plot(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "fig_sgr_planes.py"), "--protocol", "quench", "--quick",
           "--elements", "200", "--streamlines", "4", "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, MPLBACKEND="Agg"))
    assert r.returncode == 0, r.stderr[-2000:]
    png, js = out / "sgr_quench_plane.png", out / "sgr_quench_plane.json"
    assert png.stat().st_size > 10_000
    res = json.loads(js.read_text())
    s, b, hom = np.array(res["S_max"], float), np.array(res["B_max"], float), np.array(res["overshoot_hom"], float)
    assert s.shape == b.shape == hom.shape == (3, 3)
    assert res["n_failed"] == 0 and np.isfinite(s).all() and (b > 0).all()
    # the deeper quench (x0 = 1.1) overshoots more than the shallow one (x0 = 10), at every rate
    assert res["x0"] == [1.1, 2.0, 10.0] and (hom[:, 0] > hom[:, -1]).all()
    # the registry's contour levels fall inside the homogeneous overshoot's range
    assert sum(hom.min() < v < hom.max() for v in res["levels"]) >= 5

    import jaxyield as jy
    from jaxyield.cli import main

    ds = jy.load(out / "sgr_quench_plane")
    assert dict(ds.sizes) == dict(gdot=3, x0=3, seed=1) and ds.attrs["model"] == "sgr-quench"
    np.testing.assert_allclose(ds.B_max.mean("seed").values, b)
    assert main(["plot", str(out / "sgr_quench_plane"), "--out", str(tmp_path / "cli.png")]) == 0
    assert (tmp_path / "cli.png").stat().st_size > 10_000


@pytest.mark.slow  # outside the 10-minute suite; make test-slow runs it
def test_si_figure_script_ageing_panel_d(tmp_path):
    """scripts/fig_sgr.py for ageing, panel d only, tiny: it writes its figure with our
    stepper, and runs only the caption's (gdot, t_w) pairs (gdot t_w fixed), in one call
    (phase_diagram's pairs), not the grid of all pairs."""
    out = tmp_path / "out"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "fig_sgr.py"), "--protocol", "age", "--quick",
           "--panels", "d", "--elements", "100", "--streamlines", "4", "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ, MPLBACKEND="Agg"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "sgr_age.png").stat().st_size > 10_000
    res = json.loads((out / "sgr_age.json").read_text())
    assert res["panels"] == ["d"] and "method fast" in res["caption"]

    import jaxyield as jy

    ds = jy.load(out / "sgr_age_d")  # one store, one call: the three pairs of the 3 x 3 grid
    assert ds.sizes["gdot"] == ds.sizes["tw"] == 3 and int(ds.n_failed.sum()) == 0
    on_pairs = np.isclose(ds.gdot.values[:, None] * ds.tw.values[None, :], 10.0)
    np.testing.assert_array_equal(ds.n_done.values, on_pairs.astype(int))
    assert np.all(np.isfinite(ds.S_max.values[on_pairs])) and np.all(np.isnan(ds.S_max.values[~on_pairs]))
