"""Property-based checks of the input contract (hypothesis): whatever numbers, strings
and ranges a user passes, the CLI answers with one error line and exit status 2, or with
a run whose JSON is strict and whose ``ok`` is true only where every observable is a
finite number read off a resolved peak; the parameter constructors raise ValueError or
return finite parameters."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxyield as jy
from jaxyield import cli

# numbers at and past every edge, and things that are not numbers
EDGES = ["0", "-1", "1e-300", "1e-12", "1e-3", "0.5", "1", "10", "1e3", "1e12", "1e20", "1e300", "nan", "inf",
         "-inf", "x", "", "1e", "0x10", "1,2", "1:2:3", " 7 "]
# about half the draws are plain positive numbers over 40 decades, so that many examples run
positive = st.floats(-20.0, 20.0).map(lambda e: f"{10.0 ** e:.6g}")
number = st.one_of(positive, positive, positive, st.sampled_from(EDGES),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr), st.text(max_size=6))
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
OBSERVABLES = ("peak_stress", "strain_at_peak", "steady_stress", "overshoot", "S_max", "B_max")


def _strict(text):
    def bad(token):
        raise ValueError(f"non-strict JSON token {token}")
    return json.loads(text, parse_constant=bad)


def _check_answer(rc, cap):
    assert "Traceback" not in cap.err
    if rc == 2:
        lines = cap.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("jaxyield: error:"), cap.err
        return None
    assert rc in (0, 1), (rc, cap.err)
    d = _strict(cap.out)
    if d["ok"]:
        assert rc == 0 and d["status"] == "OK"
        for k in OBSERVABLES:
            assert isinstance(d[k], float) and math.isfinite(d[k]), (k, d[k])
    else:
        assert rc == 1 and d["status"] != "OK"
    return d


@SETTINGS
@given(gdot=number, tw=number, extra=st.lists(st.tuples(
    st.sampled_from(["--strain-max", "--dstrain", "--eta", "--l0", "--delta", "--rtol", "--max-steps"]), number),
    max_size=2))
def test_cli_run_answers_by_the_contract(capsys, gdot, tw, extra):
    argv = ["run", "fluidity", "--homogeneous", "--gdot", gdot, "--tw", tw, "--json"]
    for flag, v in extra:
        argv += [flag, v]
    d = _check_answer(cli.main(argv), capsys.readouterr())
    if d is not None and d["ok"]:
        _check_against_closed_form(d)


def _check_against_closed_form(d):
    """An ok homogeneous fluidity run reports the closed form's own peak (its first and
    only maximum, found here on a grid out to where the curve has long fallen)."""
    from jaxyield._runtime import x64
    from jaxyield.fluidity import fluidity_params, homogeneous_exact, steady_value

    with x64():
        p = fluidity_params(d["gdot"], d["tw"], eta=d["eta"], l0=d["l0"], delta=d["delta"])
        top = max(4.0 * d["strain_at_peak"], 50.0)
        g = np.linspace(0.0, top, 400_001)
        s = np.asarray(homogeneous_exact(p, g))
        steady = float(steady_value(p))
    i = int(np.argmax(s))
    if s[i] - steady <= 1e-6 * steady:  # no overshoot: the plateau
        assert d["peak_stress"] == pytest.approx(steady, rel=1e-3)
        return
    assert d["peak_stress"] == pytest.approx(float(s[i]), rel=1e-3), (d, float(s[i]), g[i])
    assert d["strain_at_peak"] == pytest.approx(float(g[i]), rel=2e-2, abs=0.05)


@SETTINGS
@given(model=st.sampled_from(["fluidity", "epm", "sgr"]), args=st.lists(st.tuples(
    st.sampled_from(["--gdot", "--tw", "--ltilde", "--x0", "--alpha", "--protocol", "--seeds", "--streamlines",
                     "--elements", "--method", "--strain-max", "--dt", "--w", "--chunk"]),
    st.one_of(number, st.sampled_from(["fast", "paper", "master", "age", "cool", "quench"]))), max_size=5),
       out=st.sampled_from([None, "/nonexistent/dir/f.npz", "/", "f.txt"]))
def test_cli_parser_refuses_in_one_line_or_runs(capsys, monkeypatch, model, args, out):
    """Arbitrary flag sets, stopped where the model's runner would start (every input
    validated): every refusal is one line with exit 2."""
    import dataclasses

    from jaxyield.models import _REGISTRY

    ran = []

    def stop(*a, **kw):
        ran.append(a)
        raise KeyboardInterrupt  # cli.main answers 130: nothing is computed

    for name, m in list(_REGISTRY.items()):
        monkeypatch.setitem(_REGISTRY, name, dataclasses.replace(m, runner=stop))
    argv = ["run", model]
    for flag, v in args:
        argv += [flag, v]
    if out:
        argv += ["--out", out]
    rc = cli.main(argv)
    cap = capsys.readouterr()
    if ran:  # accepted as far as the run (what a run answers: the test above)
        assert rc == 130
        return
    assert rc == 2, (argv, rc, cap.err)
    _check_answer(rc, cap)


@SETTINGS
@given(values=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                                 st.integers(-10, 10 ** 30)), min_size=3, max_size=3),
       model=st.sampled_from(["fluidity", "epm", "sgr-quench", "sgr-age", "sgr-cool"]))
def test_parameter_constructors_raise_or_give_finite_parameters(values, model):
    m = jy.get_model(model)
    gdot, ann, eta = values
    try:
        p = m.params(gdot, ann, eta=eta)
    except ValueError as e:
        assert str(e) and "\n" not in str(e)
        return
    for f in ("gdot", m.annealing, "eta"):
        assert np.isfinite(float(getattr(p, f)))


ranges = st.one_of(
    st.tuples(number, number, st.one_of(st.integers(-3, 20_000).map(str), number)).map(":".join),
    st.lists(number, min_size=0, max_size=4).map(",".join), number)


@SETTINGS
@given(text=ranges)
def test_ranges_parse_or_are_refused_in_one_line(text):
    from jaxyield.sweep import parse_values

    try:
        v = parse_values("gdot", text)
    except ValueError as e:
        assert str(e) and "\n" not in str(e)
        return
    assert v.ndim == 1 and 1 <= v.size <= 10_000 and np.all(np.isfinite(v)) and np.all(v > 0)
    assert len({f"{x:.12g}" for x in v}) == v.size or ":" in text  # a list repeats no value


@SETTINGS
@given(gdot=ranges, tw=ranges, seeds=number)
def test_cli_phase_diagram_refuses_in_one_line_or_plans(capsys, monkeypatch, tmp_path, gdot, tw, seeds):
    """Arbitrary ranges on the phase-diagram command, stopped where it would start running:
    each refusal is one line with exit status 2."""
    from jaxyield.sweep import execute as sweep

    planned = []

    def stop(plan, *a, **kw):
        planned.append(plan)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_execute", stop)
    rc = cli.main(["phase-diagram", "fluidity", "--gdot", gdot, "--tw", tw, "--seeds", seeds, "--quiet",
                   "--out", str(tmp_path / "pd")])
    cap = capsys.readouterr()
    if planned:
        assert rc == 130
        return
    _check_answer(rc, cap)
    assert rc == 2
