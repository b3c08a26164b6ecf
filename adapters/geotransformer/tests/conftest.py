"""Fixtures for the GeoTransformer adapter tests: the stand-in on sys.path (isolated per test)."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

STANDIN = Path(__file__).parent / "standin"
EXPERIMENT = STANDIN / "experiments" / "geotransformer.standin"
_TOP_LEVEL = ("geotransformer",)


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def geotr_standin() -> Iterator[ModuleType]:
    """The stand-in experiment ``model`` module (``GeoTransformer``, ``make_cfg``, ``make_batch``,
    plus ``FineMatchingLoss`` as ``.loss``), with the stand-in ``geotransformer`` package importable."""
    saved_path = list(sys.path)
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _TOP_LEVEL}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(STANDIN))
    try:
        model = _load(EXPERIMENT / "model.py", "imatcher_test_geotr_standin_model")
        model.loss = _load(EXPERIMENT / "loss.py", "imatcher_test_geotr_standin_loss")
        yield model
    finally:
        sys.path[:] = saved_path
        for k in [k for k in sys.modules if k.split(".")[0] in _TOP_LEVEL]:
            del sys.modules[k]
        sys.modules.update(saved)
