"""Fixtures for the LoGDesc adapter tests: the stand-in ``models`` package on sys.path (isolated)."""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"


@pytest.fixture
def logdesc_standin() -> Iterator[ModuleType]:
    """The stand-in ``models.LoGDesc_reg`` module (``LoGDesc_reg``, ``log_optimal_transport``, ``make_batch``)."""
    with isolated_import_path(STANDIN, ("models",)):
        yield importlib.import_module("models.LoGDesc_reg")
