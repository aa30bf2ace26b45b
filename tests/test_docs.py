"""The documentation is executed and checked against the code it describes.

- every ```python block of the README and of the docs pages runs, a page's blocks in order
  in one namespace, in a fresh working directory (the costlier pages in `make test-slow`);
- every ``jaxyield ...`` line of a ```bash block parses with the CLI's own parser, every
  ``python scripts/X.py`` (or benchmarks/, experiments/, tools/) names a script and every ``make T`` a Makefile target;
- the generated pages (CLI and API reference, benchmarks) equal what their sources give;
- the README stays short, with install, Python and CLI on its first screen.
"""

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted(p for p in (ROOT / "docs").rglob("*.md") if "notebooks" not in p.parts)
FENCE = re.compile(r"^(?P<indent>[ ]*)```(?P<lang>[\w+-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```[ ]*$", re.M | re.S)



# the folders of runnable files outside the package
HOMES = ("scripts", "benchmarks", "experiments", "tools")

def blocks(path, lang):
    """The bodies of the ```lang fenced blocks of a markdown file, dedented, in order."""
    text = path.read_text(encoding="utf-8")
    out = []
    for m in FENCE.finditer(text):
        if m.group("lang") != lang:
            continue
        n = len(m.group("indent"))
        out.append("".join(line[n:] if line[:n].strip() == "" else line for line in
                           m.group("body").splitlines(keepends=True)))
    return out


def _rel(p):
    return str(p.relative_to(ROOT))


WITH_PYTHON = [p for p in PAGES if blocks(p, "python")]
# The README's and the guide pages' examples run in `make test` (about 80 s on one core, most
# of it compiling); the model, stability and fitting pages' compile kernels of their own
# (about 85 s more) and run in `make test-slow`.
SLOW_PAGES = {"docs/models/epm.md", "docs/models/sgr.md", "docs/stability.md", "docs/fitting.md"}


def test_fences_are_found(tmp_path):
    assert blocks(ROOT / "README.md", "python"), "the README has no python example"
    assert len(WITH_PYTHON) >= 5, [_rel(p) for p in WITH_PYTHON]
    sample = tmp_path / "sample.md"
    sample.write_text("text\n\n  ```python\n  x = 1\n    y = 2\n  ```\n\n```bash\nls\n```\n")
    assert blocks(sample, "python") == ["x = 1\n  y = 2\n"] and blocks(sample, "bash") == ["ls\n"]


@pytest.mark.parametrize("page", [pytest.param(p, marks=pytest.mark.slow) if _rel(p) in SLOW_PAGES else p
                                  for p in WITH_PYTHON], ids=[_rel(p) for p in WITH_PYTHON])
def test_python_blocks_run(page, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__"}
    for i, src in enumerate(blocks(page, "python")):
        try:
            exec(compile(src, f"{_rel(page)} (python block {i + 1})", "exec"), namespace)
        finally:
            plt.close("all")


def _make_targets():
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([\w-]+):", text, re.M))


def _shell_lines():
    for page in PAGES:
        for body in blocks(page, "bash"):
            for line in body.replace("\\\n", " ").splitlines():
                line = line.split(" #")[0].strip()
                if line and not line.startswith("#"):
                    yield page, line


def test_shell_lines_name_real_commands():
    from jaxyield.cli import _parser, _UsageError

    parser, targets, bad, n = _parser(), _make_targets(), [], 0
    for page, line in _shell_lines():
        for cmd in re.split(r"\s*(?:&&|\|\||;)\s*", line):
            words = shlex.split(cmd)
            while words and re.match(r"^\w+=", words[0]):  # VAR=value prefixes
                words = words[1:]
            if not words:
                continue
            if words[0] == "jaxyield":
                n += 1
                if words[1:2] == ["--version"] or "--help" in words or "-h" in words:
                    continue
                try:
                    parser.parse_args(words[1:])
                except (_UsageError, SystemExit) as e:
                    bad.append(f"{_rel(page)}: {cmd}: {e}")
            elif words[0] in ("python", ".venv/bin/python", "python3") and len(words) > 1 \
                    and words[1].split("/")[0] in HOMES:
                n += 1
                if not (ROOT / words[1]).is_file():
                    bad.append(f"{_rel(page)}: {cmd}: no such script")
            elif words[0] == "make":
                n += 1
                missing = [t for t in words[1:] if not t.startswith("-") and "=" not in t and t not in targets]
                if missing:
                    bad.append(f"{_rel(page)}: {cmd}: no target {missing}")
    assert n > 30, n  # the docs show commands, and this test reads them
    assert not bad, "\n".join(bad)


def test_generated_pages_are_current():
    spec = importlib.util.spec_from_file_location("docs_pages", ROOT / "tools" / "docs_pages.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, make in mod.PAGES.items():
        want = make().rstrip() + "\n"
        have = (ROOT / "docs" / name).read_text(encoding="utf-8")
        assert have == want, f"docs/{name} is out of date: run python tools/docs_pages.py"


def test_api_page_lists_every_public_name():
    import jaxyield as jy

    listed = set(re.findall(r"^::: jaxyield\.(\w+)$", (ROOT / "docs" / "api.md").read_text(), re.M))
    assert listed == set(jy.__all__) - {"__version__"}


def test_cli_reference_lists_every_flag():
    import argparse

    from jaxyield.cli import _parser

    page = (ROOT / "docs" / "cli.md").read_text()
    seen = 0

    def walk(p):
        nonlocal seen
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for child in a.choices.values():
                    walk(child)
            for s in a.option_strings:
                if s.startswith("--") and s != "--help":
                    seen += 1
                    assert f"`{s}`" in page, s

    walk(_parser())
    assert seen > 100


def test_readme_is_short_and_starts_with_what_a_newcomer_needs():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 250, len(lines)
    first = "\n".join(lines[:70])
    assert "pip install" in first and "make demo" in first and "make test" in first
    assert "```python" in first and re.search(r"^jaxyield \w", first, re.M)


def test_docs_links_point_at_files():
    """Relative links of the README resolve (mkdocs --strict checks the site's own)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [l for l in links if not re.match(r"^[a-z]+:", l)]
    assert local
    assert not [l for l in local if not (ROOT / l).exists()]


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="the docs extra is not installed")
@pytest.mark.slow
def test_site_builds_without_warnings(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "--site-dir",
                        str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "index.html").exists()


def test_cited_tests_and_scripts_exist():
    """Every test the docs cite (tests/f.py::name, and ::name or `test_name` after it on the
    same line) is a test function of that file, and every cited script exists."""
    token = re.compile(r"tests/(test_\w+\.py)(?:::(\w+))?|::(test_\w+)|`(test_\w+)`"
                       r"|((?:scripts|benchmarks|experiments|tools)/\w+\.py)")
    bad, n = [], 0
    for page in PAGES:
        for line in page.read_text(encoding="utf-8").splitlines():
            current = None
            for m in token.finditer(line):
                f, name, cont, bare, script = m.groups()
                if script:
                    n += 1
                    if not (ROOT / script).is_file():
                        bad.append(f"{_rel(page)}: {script}")
                    continue
                if f:
                    current = f
                    if not (ROOT / "tests" / f).is_file():
                        bad.append(f"{_rel(page)}: tests/{f}")
                        current = None
                        continue
                name = name or cont or bare
                if name and current:
                    n += 1
                    src = (ROOT / "tests" / current).read_text(encoding="utf-8")
                    if not re.search(rf"^def {name}\(", src, re.M):
                        bad.append(f"{_rel(page)}: tests/{current}::{name}")
    assert n > 100, n
    assert not bad, "\n".join(bad)
