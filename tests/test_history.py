"""The project speaks of itself, not of how it came to be: no tracked text file (code, tests,
scripts, notebooks, README, docs pages and data) narrates development (work sessions, issue
numbers, temporary paths, dated logs). History lives in git and CHANGELOG.md, whose release
dates are its own; benchmark files carry the date of their run."""

import os
import re
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WHERE = ("jaxyield/", "tests/", "scripts/", "notebooks/", "docs/", ".ci/", "Makefile", "pyproject.toml",
         "README.md", "CHANGELOG.md", "mkdocs.yml", "LICENSE", ".gitignore")
TEXT = (".py", ".cc", ".ipynb", ".toml", ".cfg", ".txt", ".md", ".json", ".jsonl", ".yml", ".yaml",
        "Makefile", "run", "LICENSE", ".gitignore")
# where a date is the point: release dates, and the date a benchmark ran
DATES_BELONG = ("CHANGELOG.md", "docs/benchmarks.md")
PATTERNS = {
    "a work session": re.compile(r"\b[Ss]essions? (?:\d+|one|two|three)\b|\b(?:this|last|next|earlier) session\b"),
    "an issue number": re.compile(r"\b[Ii]ssues? #?\d+\b"),
    "a temporary path": re.compile(r"(?<![\w.])/tmp/"),
    "a dated log entry": re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b"),
}


def _tracked():
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        files = out.split()
    except (OSError, subprocess.CalledProcessError):  # not a checkout: every file below the folders
        files = [os.path.relpath(os.path.join(d, f), ROOT) for w in WHERE
                 for d, _, fs in os.walk(os.path.join(ROOT, w)) for f in fs]
    return [f for f in files if f.startswith(WHERE) and f.endswith(TEXT) and f != "tests/test_history.py"]


def test_no_tracked_file_narrates_development():
    hits = []
    files = _tracked()
    assert len(files) > 50, files  # the walk found the tree
    for name in files:
        with open(os.path.join(ROOT, name), encoding="utf-8", errors="replace") as fh:
            for i, line in enumerate(fh, 1):
                for what, pat in PATTERNS.items():
                    if what == "a dated log entry" and (name in DATES_BELONG or (
                            name.startswith("docs/bench_") and name.endswith((".json", ".jsonl")))):
                        continue
                    if pat.search(line):
                        hits.append(f"{name}:{i}: {what}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits[:40])


def test_the_patterns_catch_what_they_name():
    caught = {what: bool(pat.search(text)) for (what, pat), text in zip(PATTERNS.items(), (
        "the default before session 14", "as issue 36 asks", "python x.py --out /tmp/run", "measured 2026-12-16"))}
    assert all(caught.values()), caught
    assert not any(p.search("a session of work; tissue 5; tmp_path/tmp; version 2.0") for p in PATTERNS.values())
