"""Shared fixtures: dtypes with their tolerances, a seeded generator, the shared data folder, benchmark scripts."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture
def tol(dtype) -> float:
    return 1e-5 if dtype == torch.float32 else 1e-10


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def tudl_models_dir() -> Path:
    path = SHARED_DATA / "tudl" / "models"
    if not (path / "models_info.json").exists():
        pytest.skip("../shared/data/tudl/models is not available")
    return path


@pytest.fixture(scope="session")
def load_benchmark() -> Callable[[str], ModuleType]:
    """Import a script of ``benchmarks/`` by its path there (``"cpu_preset/summarize_runs.py"``) as a module."""

    def load(relative: str) -> ModuleType:
        path = REPO_ROOT / "benchmarks" / relative
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None, f"cannot load {path}"
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
