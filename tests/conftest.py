"""Shared fixtures: dtypes with their tolerances, a seeded generator, the shared data folder."""

from __future__ import annotations

from pathlib import Path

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
