"""The package's layout: every subpackage installs, generic modules never branch on a
model's or protocol's name (a model's facts live in its registry entry), and scripts/
holds only the demo and the figure scripts."""

import re
import tomllib
from pathlib import Path

import jaxyield as jy

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxyield"

# a model's own modules (its physics and its registry entry) may name it; nothing else
OWN = {"fluidity.py", "epm.py", "_epm_master.py", "_epm_meanfield.py", "_ensemble.py", "_ensemble_fast.py",
       "_structured.py"}
OWN_DIRS = {"entries", "sgr", "_native"}


def test_every_subpackage_is_installed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PKG.rglob("__init__.py")}
    assert found == listed, (found - listed, listed - found)


def _generic_modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if rel.parts[0] in OWN_DIRS or (len(rel.parts) == 1 and rel.name in OWN):
            continue
        yield rel, path.read_text()


def test_no_model_or_protocol_name_comparisons_in_generic_modules():
    """No ``== "epm"``, ``in ("age", ...)``, ``{"quench": ...}`` or ``startswith("sgr")`` in
    generic code (stability/epm.py and the like are analyses of one model: their own)."""
    names = set(jy.model_names())
    for m in jy.models._REGISTRY.values():
        names |= {m.name, m.variant_value} - {""}
    alt = "|".join(sorted(map(re.escape, names)))
    pattern = re.compile(rf"""(==|!=|\bin\s*\(|startswith\()\s*["']({alt})["']|["']({alt})["']\s*:(?!\S)""")
    bad = []
    for rel, text in _generic_modules():
        if rel.parts[0] == "stability" and rel.stem != "__init__":
            continue  # each module is one model's analysis
        for i, line in enumerate(text.splitlines(), 1):
            if pattern.search(line.split("#")[0]):
                bad.append(f"jaxyield/{rel}:{i}: {line.strip()}")
    assert not bad, "\n".join(bad)


def test_scripts_are_figures_and_the_demo():
    names = sorted(p.name for p in (ROOT / "scripts").glob("*.py"))
    assert names and all(n == "demo.py" or n.startswith("fig") for n in names), names
