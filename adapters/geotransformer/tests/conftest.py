"""Fixtures for the GeoTransformer adapter tests: the stand-in on sys.path (isolated per test)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from imatcher_core.plugin.testing import isolated_import_path, load_module

STANDIN = Path(__file__).parent / "standin"
EXPERIMENT = STANDIN / "experiments" / "geotransformer.standin"


def load_standin() -> ModuleType:
    """The stand-in experiment ``model`` module (call inside :func:`isolated_import_path`)."""
    model = load_module(EXPERIMENT / "model.py", "imatcher_test_geotr_standin_model")
    model.loss = load_module(EXPERIMENT / "loss.py", "imatcher_test_geotr_standin_loss")
    return model


@pytest.fixture
def geotr_standin() -> Iterator[ModuleType]:
    """The stand-in experiment ``model`` module (``GeoTransformer``, ``make_cfg``, ``make_batch``,
    plus ``FineMatchingLoss`` as ``.loss``), with the stand-in ``geotransformer`` package importable."""
    with isolated_import_path(STANDIN, ("geotransformer",)):
        yield load_standin()
