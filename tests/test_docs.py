"""The README and docs/ against the tree: CI runs the README's test command, every link and
every test or benchmark a rerun command names exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    run = [line.strip() for line in ci if re.match(r"\s*python3? -m pytest\b", line)]
    assert len(run) == 1, f".ci/run should run pytest once, found {run}"
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```sh\n(.*?)```", readme, flags=re.S)
    lines = {line.strip() for block in blocks for line in block.splitlines()}
    assert run[0] in lines, f"README.md has no line {run[0]!r} in a sh block"


def test_ci_installs_as_the_readme_says_into_a_fresh_venv_from_the_lock():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```sh\n(.*?)```", readme, flags=re.S)
    lines = {line.strip() for block in blocks for line in block.splitlines()}
    install = [line.strip().replace(" -q ", " ") for line in ci.splitlines()
               if re.match(r"\s*python3 -m pip install\b", line)]
    assert install == ["python3 -m pip install -c constraints.txt -e '.[test]'"], install
    assert install[0] in lines, f"README.md has no line {install[0]!r} in a sh block"
    assert "python3 -m venv .venv" in ci and ". .venv/bin/activate" in ci
    assert ci.index("python3 -m venv") < ci.index("python3 -m pip install")
    pins = re.findall(r"^[A-Za-z0-9][\w.-]*==\S+", (ROOT / "constraints.txt").read_text(), re.M)
    assert any(p.startswith("pytest==") for p in pins) and any(p.startswith("numpy==") for p in pins)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_relative_links_point_at_files(doc: Path):
    text = doc.read_text(encoding="utf-8")
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target:
            continue
        assert (doc.parent / target).exists(), f"{doc.name}: link to missing {target}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_named_tests_and_benchmarks_exist(doc: Path):
    text = doc.read_text(encoding="utf-8")
    for path in set(re.findall(r"\btests/[\w/]+\.py\b", text)):
        assert (ROOT / path).is_file(), f"{doc.name} names {path}, which does not exist"
