"""Fixtures for the LoGDesc adapter tests: the stand-in ``models`` package on sys.path (isolated)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

STANDIN = Path(__file__).parent / "standin"
_TOP_LEVEL = ("models",)


@pytest.fixture
def logdesc_standin() -> Iterator[ModuleType]:
    """The stand-in ``models.LoGDesc_reg`` module (``LoGDesc_reg``, ``log_optimal_transport``, ``make_batch``)."""
    saved_path = list(sys.path)
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _TOP_LEVEL}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(STANDIN))
    try:
        yield importlib.import_module("models.LoGDesc_reg")
    finally:
        sys.path[:] = saved_path
        for k in [k for k in sys.modules if k.split(".")[0] in _TOP_LEVEL]:
            del sys.modules[k]
        sys.modules.update(saved)
