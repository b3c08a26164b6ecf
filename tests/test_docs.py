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
