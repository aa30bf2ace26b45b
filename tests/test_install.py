"""The package as pip builds it (slow: each build sets up pip's isolated build environment):
the wheel carries the compiled kernel and runs it with no compiler anywhere on PATH, the
pure-XLA build installs without one, and a missing compiler is an install error that says
what to do."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

RUN = """
import jaxyield, jaxyield._native as n
assert jaxyield.__file__.startswith({where!r}), jaxyield.__file__
r = jaxyield.run("sgr", 1e-2, 1e3, protocol="age", streamlines=4, elements=500, strain_max=0.2)
print("queue", r.config["queue"], "installed", n.installed())
"""


def _wheel(tmp_path, name, **env):
    """pip wheel of a fresh copy of the source files (no build folder of an earlier build)."""
    src, out = tmp_path / f"src-{name}", tmp_path / name
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(out)],
                       env=dict(os.environ, **env), capture_output=True, text=True, timeout=900)
    return r, sorted(out.glob("*.whl"))


def _run_from(tmp_path, wheel):
    """Unpack the wheel and run ageing from it, outside the source tree, with a PATH that
    holds only the interpreter (no compiler to call) and an empty home."""
    site, home = tmp_path / "site", tmp_path / "home"
    home.mkdir()
    zipfile.ZipFile(wheel).extractall(site)
    env = dict(PATH=os.path.dirname(sys.executable), HOME=str(home), PYTHONPATH=str(site),
               OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", RUN.format(where=str(site))], cwd=home, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert not any(home.iterdir()), list(home.iterdir())  # nothing written to the home
    return r


def test_the_wheel_carries_the_kernel_and_runs_it_without_a_compiler(tmp_path):
    r, wheels = _wheel(tmp_path, "native")
    assert r.returncode == 0 and len(wheels) == 1, r.stderr[-3000:]
    assert "-cp310-abi3-" in wheels[0].name, wheels[0].name  # one wheel for every Python >= 3.10
    names = zipfile.ZipFile(wheels[0]).namelist()
    assert any(n.startswith("jaxyield/_native/_kernels") and n.endswith(".so") for n in names), names
    out = _run_from(tmp_path, wheels[0])
    assert "queue native installed True" in out.stdout, out.stdout


def test_the_pure_xla_build_installs_without_the_kernel_and_says_so(tmp_path):
    r, wheels = _wheel(tmp_path, "pure", JAXYIELD_NATIVE="0", CC="/nonexistent/cc", CXX="/nonexistent/c++")
    assert r.returncode == 0 and len(wheels) == 1, r.stderr[-3000:]
    assert wheels[0].name.endswith("py3-none-any.whl")
    assert not any(n.endswith(".so") for n in zipfile.ZipFile(wheels[0]).namelist())
    out = _run_from(tmp_path, wheels[0])
    assert "queue xla installed False" in out.stdout, out.stdout
    assert out.stderr.count("installed without its native kernel (JAXYIELD_NATIVE=0 at install)") == 1, out.stderr


def test_a_build_without_a_compiler_fails_at_install_with_what_to_do(tmp_path):
    r, wheels = _wheel(tmp_path, "nocc", CC="/nonexistent/cc", CXX="/nonexistent/c++")
    assert r.returncode != 0 and not wheels
    text = r.stdout + r.stderr
    assert "jaxyield: building the native kernel" in text and "/nonexistent/c" in text, text[-3000:]
    assert "JAXYIELD_NATIVE=0 pip install" in text
