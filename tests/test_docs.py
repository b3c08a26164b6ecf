"""The runnable examples in docstrings and in README.md keep working."""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES_WITH_EXAMPLES = ["imatcher_core.matcher.layer", "imatcher_dcp", "imatcher_rpmnet"]


@pytest.mark.parametrize("name", MODULES_WITH_EXAMPLES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0


def test_readme_layer_example():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## The layer in ten lines\s+```python\n(.*?)```", text, re.S)
    assert block is not None
    namespace: dict = {}
    exec(compile(block.group(1), "README.md", "exec"), namespace)
    assert namespace["out"].scores.shape == (2, 700, 800)
    assert namespace["loss_input"].shape == (2, 701, 801)


def test_readme_points_at_files_that_exist():
    text = (ROOT / "README.md").read_text()
    found = re.findall(r"`([\w./*<>-]+(?:/|\.md))`", text)
    paths = {p for p in found if p == "CHANGELOG.md" or p.split("/")[0] in ("imatcher_core", "adapters", "benchmarks")}
    assert {"benchmarks/README.md", "CHANGELOG.md", "adapters/*/README.md"} <= paths
    for path in paths:
        assert list(ROOT.glob(path.replace("<name>", "*").rstrip("/"))), f"README.md names {path}, which does not exist"
    assert len(text.splitlines()) <= 140  # a front page: details live in the adapter and benchmark READMEs


def test_changelog_points_at_files_that_exist():
    text = (ROOT / "CHANGELOG.md").read_text()
    found = re.findall(r"`([\w./*<>-]+(?:/|\.md|\.py|\.sh))`", text)
    paths = {p for p in found if p.split("/")[0] in ("imatcher_core", "adapters", "benchmarks", "tests", "docs")}
    assert "imatcher_core/experiments/moved.py" in paths
    for path in paths:
        assert list(ROOT.glob(path.replace("<name>", "*").rstrip("/"))), f"CHANGELOG.md names {path}, missing"
    assert text.startswith("# Changelog\n\n## Unreleased\n")
