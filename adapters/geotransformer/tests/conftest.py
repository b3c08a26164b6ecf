"""Fixtures for the GeoTransformer adapter tests: the stand-in on sys.path (isolated per test)."""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from imatcher_core.plugin.testing import isolated_import_path

STANDIN = Path(__file__).parent / "standin"
EXPERIMENT = STANDIN / "experiments" / "geotransformer.standin"


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_standin() -> ModuleType:
    """The stand-in experiment ``model`` module (call inside :func:`isolated_import_path`)."""
    model = _load(EXPERIMENT / "model.py", "imatcher_test_geotr_standin_model")
    model.loss = _load(EXPERIMENT / "loss.py", "imatcher_test_geotr_standin_loss")
    return model


@pytest.fixture
def geotr_standin() -> Iterator[ModuleType]:
    """The stand-in experiment ``model`` module (``GeoTransformer``, ``make_cfg``, ``make_batch``,
    plus ``FineMatchingLoss`` as ``.loss``), with the stand-in ``geotransformer`` package importable."""
    with isolated_import_path(STANDIN, ("geotransformer",)):
        yield load_standin()
