"""Curve files for fits: every format a measured or written curve comes in is read whole,
and every bad file is refused in one line (CLI: exit 2)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield import fluidity as fl
from jaxyield.io import write_curves

STRAIN = np.linspace(0.0, 2.0, 201)
STRESS = 1.0 - np.exp(-STRAIN)  # a rising curve; the reader never looks at its shape


def _check_read(d, strain=STRAIN, stress=STRESS):
    assert d.strain.shape == strain.shape and d.stress.shape == (1, strain.size)
    np.testing.assert_allclose(d.strain, strain, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(d.stress[0], stress, rtol=1e-12, atol=1e-15)


def test_scientific_notation_keeps_its_first_row(tmp_path):
    """numpy's default format (1.000e+00), with and without a header: every row is data."""
    for header in ("", "strain,stress"):
        path = tmp_path / f"s{len(header)}.csv"
        np.savetxt(path, np.column_stack([STRAIN, STRESS]), delimiter=",", header=header, comments="")
        _check_read(jy.read_curve(path))


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16", "utf-16-le-bom", "utf-16-be-bom"])
def test_byte_order_marks(tmp_path, encoding):
    text = "strain,stress\n" + "\n".join(f"{a:.17g},{b:.17g}" for a, b in zip(STRAIN, STRESS)) + "\n"
    if encoding == "utf-16-le-bom":
        raw = b"\xff\xfe" + text.encode("utf-16-le")
    elif encoding == "utf-16-be-bom":
        raw = b"\xfe\xff" + text.encode("utf-16-be")
    else:
        raw = text.encode(encoding)
    path = tmp_path / "b.csv"
    path.write_bytes(raw)
    _check_read(jy.read_curve(path))


@pytest.mark.parametrize("sep", ["\t", ";"])
def test_decimal_commas_with_names_and_units(tmp_path, sep):
    rows = [f"strain{sep}stress", f"[-]{sep}[Pa]"]
    rows += [f"{a:.15g}{sep}{b:.15g}".replace(".", ",") for a, b in zip(STRAIN, STRESS)]
    path = tmp_path / "d.tsv"
    path.write_text("\n".join(rows) + "\n")
    d = jy.read_curve(path)
    np.testing.assert_allclose(d.stress[0], STRESS, rtol=1e-14)
    assert d.strain.size == STRAIN.size


def test_blank_separated_and_chosen_columns(tmp_path):
    t = 7.0 * STRAIN
    path = tmp_path / "w.txt"
    np.savetxt(path, np.column_stack([t, STRAIN, STRESS]), header="time strain stress")
    with pytest.raises(ValueError, match="3 columns; say which"):
        jy.read_curve(path)
    _check_read(jy.read_curve(path, columns=(1, 2)))


def _run_file(tmp_path, suffix, k=3, fail=None):
    """A curve file as ``run --out`` writes it: k seeds of a fluidity homogeneous curve
    scaled by 1 + 0.01 seed (seed ``fail``: NaN, as a failed seed is written)."""
    p = fl.fluidity_params(1e-3, 1e5)
    strain = np.linspace(0.0, 5.0, 51)
    base = np.asarray(fl.homogeneous_exact(p, jnp.asarray(strain)))
    stress = np.stack([base * (1 + 0.01 * i) for i in range(k)])
    status = np.zeros(k, int)
    if fail is not None:
        status[fail] = int(jy.Status.MAX_STEPS)
    res = type("R", (), dict(strain=strain, stress=stress, banding=0 * stress, status=status, model="fluidity"))
    path = tmp_path / f"run{suffix}"
    write_curves(path, res, dict(model="fluidity", gdot=1e-3, tw=1e5, homogeneous=False))
    return path, strain, stress


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_package_files_choose_their_seeds(tmp_path, suffix):
    path, strain, stress = _run_file(tmp_path, suffix)
    d = jy.read_curve(path)
    assert d.seeds == "mean of 3" and d.meta["gdot"] == 1e-3
    np.testing.assert_allclose(d.stress[0], stress.mean(axis=0), rtol=1e-14)
    d = jy.read_curve(path, seeds="all")
    assert d.stress.shape == (3, strain.size) and d.seeds == "all 3"
    np.testing.assert_allclose(d.stress, stress, rtol=1e-14)
    d = jy.read_curve(path, seeds=2)
    np.testing.assert_allclose(d.stress[0], stress[2], rtol=1e-14)
    with pytest.raises(ValueError, match=r"seeds must be an integer \[0, 2\]"):
        jy.read_curve(path, seeds=3)
    with pytest.raises(ValueError, match="seeds must be one of"):
        jy.read_curve(path, seeds="median")


def test_failed_seeds_are_left_out(tmp_path):
    path, strain, stress = _run_file(tmp_path, ".csv", fail=1)
    d = jy.read_curve(path)
    assert d.seeds == "mean of 2 (1 failed, left out)"
    np.testing.assert_allclose(d.stress[0], stress[[0, 2]].mean(axis=0), rtol=1e-14)
    with pytest.raises(ValueError, match="seed 1 failed"):
        jy.read_curve(path, seeds=1)


def test_a_header_naming_another_model_is_refused(tmp_path):
    path, _, _ = _run_file(tmp_path, ".csv")
    with pytest.raises(ValueError, match="written by model fluidity .* not epm"):
        jy.read_curve(path, model="epm")
    assert jy.read_curve(path, model="epm", check_header=False).stress.shape[0] == 1
    text = path.read_text().replace('"model": "fluidity"', '"model": "sgr", "protocol": "quench"')
    path.write_text(text)
    with pytest.raises(ValueError, match="written by protocol quench .* not age"):
        jy.read_curve(path, model="sgr", protocol="age")


@pytest.mark.parametrize("text, match", [
    ("", "no data rows"),
    ("strain,stress\n", "no data rows"),
    ("strain,stress\n0.1,0.2\n", "1 data row"),
    ("strain,stress\n0,0\n1,x\n", "not numbers"),
    ("0,0\n1,2\n0.5,1\n", r"strictly increasing \(data row 3"),
    ("0,0\n1,nan\n2,1\n", "non-finite values .* data row 2"),
    ("0,0\n1,-1\n2,1\n", "below -0.05 of the largest"),
    ("0,0\n1,0\n2,0\n", "zero everywhere"),
    ("0\n1\n", "column"),
    ("0,0\n1,2,3\n", "has 3 column"),
])
def test_curve_file_refusals(tmp_path, text, match):
    path = tmp_path / "d.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        jy.read_curve(path)


def test_cli_refuses_in_one_line(tmp_path, capsys):
    """A bad file and a file of another model: one line on stderr, exit 2, before any fit."""
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0\n1,nan\n2,1\n")
    run, _, _ = _run_file(tmp_path, ".csv")
    for args in (["--model", "fluidity", "--data", str(bad), "--gdot", "1e-3"],
                 ["--model", "epm", "--data", str(run)],
                 ["--model", "fluidity", "--data", str(run), "--seeds", "7"],
                 ["--model", "fluidity", "--data", str(run), "--noise", "-1"]):
        assert cli.main(["fit", "curve", "--free", "tw" if "fluidity" in args else "ltilde", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("jaxyield: error:") and len(err.splitlines()) == 1, err
    meta = json.loads(run.read_text().splitlines()[1][2:])
    assert meta["model"] == "fluidity"
